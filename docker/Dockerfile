# CPU images of the product. Targets:
#   api     the HTTP API (`pano3d serve --api-only`), workers and Redis run beside it
#   worker  a Celery worker on the cpu queue
#   cli     (default) the library and the `pano3d` command
# docker-compose.yml builds api and worker from the repository root:
#   docker build -f docker/Dockerfile --target api -t pano3d-api .
# The web page's JavaScript and the offline API docs (tools/web), for the api target.
FROM node:20-slim AS web
WORKDIR /web
COPY tools/web/package.json tools/web/package-lock.json ./
RUN npm ci --ignore-scripts --no-audit --no-fund

FROM python:3.11-slim AS base
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY pipeline pipeline
COPY models models
COPY service service
COPY worker worker
COPY api api
# torch's CPU wheels (PyPI's Linux wheels are the CUDA build, several GB larger).
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu .
# Celery warns when a worker runs as root, and nothing here needs root.
RUN useradd --create-home --uid 1000 pano3d && mkdir /data && chown pano3d /data
USER pano3d
ENV PANO3D_DATA_DIR=/data PYTHONUNBUFFERED=1
# The shipped library's retrieval templates, in the image (~/.cache/pano3d of user
# pano3d), so no job renders them (50-150 s on 2 cores).
RUN pano3d cache

FROM base AS api
COPY --from=web /web/node_modules /opt/pano3d-web/node_modules
ENV PANO3D_WEB_MODULES=/opt/pano3d-web/node_modules
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]
ENTRYPOINT ["pano3d", "serve", "--api-only"]
CMD ["--host", "0.0.0.0", "--port", "8000"]

FROM base AS worker
# One job at a time per container (prefetch 1: a long job never holds a second one back).
ENTRYPOINT ["celery", "-A", "worker.celery_app", "worker", "--without-gossip", "--without-mingle", "--prefetch-multiplier", "1"]
CMD ["-Q", "cpu", "-c", "1", "-n", "cpu@%h", "-l", "INFO"]

FROM base AS cli
ENTRYPOINT ["pano3d"]
CMD ["info"]
