# Runtime image of the barkid service: onnxruntime, OpenCV, FAISS, SQLite and PostgreSQL (psycopg 3,
# the `postgres` extra). No torch (training and export only). It serves an empty database; nothing
# is enrolled and no key is written unless asked (docs/operations.md#deployment).
#   docker build -t barkid .
#   docker compose up -d                                  (with PostgreSQL: compose.yaml)
#   docker run -p 8000:8000 -v barkid-data:/data barkid   (SQLite in the volume)
#   docker run -p 8000:8000 -e BARKID_DEMO_IF_EMPTY=1 barkid   (the synthetic demo forest and key)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    BARKID_DATA_DIR=/data
WORKDIR /srv/barkid

# Dependencies first, so that a code change does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p app indexer models migrations && touch app/__init__.py indexer/__init__.py \
        models/__init__.py migrations/__init__.py \
    && pip install --no-cache-dir '.[postgres]' && pip uninstall -y barkid

COPY app ./app
COPY indexer ./indexer
COPY models ./models
COPY migrations ./migrations
# The data dir belongs to the service user alone (0700); a named volume mounted there starts
# with this owner and mode.
RUN pip install --no-cache-dir --no-deps . && rm -rf build ./*.egg-info \
    && groupadd --system --gid 10001 barkid \
    && useradd --system --uid 10001 --gid barkid --home-dir /nonexistent --shell /usr/sbin/nologin barkid \
    && install -d -o barkid -g barkid -m 0700 /data

USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000
# Liveness (/healthz: the process answers, so start-up — migrations, an index rebuild, a demo —
# is over), not readiness: /readyz is 503 on a database without a vocabulary, which a restart
# does not mend. The start period covers an index rebuild or the demo forest on a small machine.
HEALTHCHECK --interval=15s --timeout=5s --start-period=5m --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
CMD ["barkid", "serve", "--host", "0.0.0.0", "--port", "8000"]
