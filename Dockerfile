# Runtime image of the barkid service: onnxruntime, OpenCV, FAISS, SQLite. No torch (training and
# export only). Build: docker build -t barkid .   Run: docker run -p 8000:8000 -v barkid-data:/data barkid
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    BARKID_DATA_DIR=/data
WORKDIR /srv/barkid

# Dependencies first, so that a code change does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p app indexer models migrations && touch app/__init__.py indexer/__init__.py \
        models/__init__.py migrations/__init__.py \
    && pip install --no-cache-dir . && pip uninstall -y barkid

COPY app ./app
COPY indexer ./indexer
COPY models ./models
COPY migrations ./migrations
RUN pip install --no-cache-dir --no-deps . \
    && useradd --system --uid 10001 barkid && mkdir -p /data && chown barkid /data

USER barkid
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK CMD python -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8000/healthz')" || exit 1
CMD ["barkid", "serve", "--host", "0.0.0.0", "--port", "8000", "--demo-if-empty"]
