# barkid with PostgreSQL as the system of record: three replicas behind one port (docs/scaling.md).
#   echo "POSTGRES_PASSWORD=$(openssl rand -hex 24)" > .env
#   docker compose up -d                       # BARKID_REPLICAS=1 for a single process
#   docker compose exec barkid barkid keys create --role admin
# `proxy` (Caddy) is the one published port; it spreads requests over the `barkid` replicas.
# The replicas share one /data volume: the stored photos and staged bulk uploads (a bulk job may
# be finished by another replica than the one that took the upload) and the FAISS index files
# (each replica keeps its index in memory, caught up by the index change log; a file found behind
# is caught up or rebuilt). On several hosts this volume must be a shared file system; object
# storage for the photos is described in docs/scaling.md, not built. Back up both volumes.
name: barkid

services:
  postgres:
    image: postgres:17
    environment:
      POSTGRES_DB: barkid
      POSTGRES_USER: barkid
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD, e.g. in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U barkid -d barkid"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 30s
    restart: unless-stopped

  barkid:
    build: .
    image: barkid:latest
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      # Hex passwords need no URL escaping; set BARKID_DATABASE_URL itself for another database.
      BARKID_DATABASE_URL: ${BARKID_DATABASE_URL:-postgresql+psycopg://barkid:${POSTGRES_PASSWORD}@postgres:5432/barkid}
      BARKID_DEMO_IF_EMPTY: ${BARKID_DEMO_IF_EMPTY:-false}
    deploy:
      replicas: ${BARKID_REPLICAS:-3}
    expose:
      - "8000"
    volumes:
      - barkid-data:/data
    restart: unless-stopped

  proxy:
    image: caddy:2.8
    depends_on:
      - barkid
    ports:
      - "${BARKID_PORT:-8000}:8000"
    volumes:
      - ./deploy/Caddyfile:/etc/caddy/Caddyfile:ro
    restart: unless-stopped

volumes:
  postgres-data:
  barkid-data:
