# barkid with PostgreSQL as the system of record (docs/operations.md#deployment).
#   echo "POSTGRES_PASSWORD=$(openssl rand -hex 24)" > .env
#   docker compose up -d
#   docker compose exec barkid barkid keys create --role admin
# The service's /data volume keeps what is not in the database: the stored photos, the FAISS
# index (rebuilt from the database when lost) and staged bulk uploads. Back up both volumes.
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
    ports:
      - "${BARKID_PORT:-8000}:8000"
    volumes:
      - barkid-data:/data
    restart: unless-stopped

volumes:
  postgres-data:
  barkid-data:
