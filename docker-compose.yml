# The service with docker compose: the API, a CPU worker, Redis with its append-only
# file on, and an S3-compatible store (SeaweedFS). docs/service.md ("Deploying with
# docker compose") explains every setting; the README lists them.
#
#   pano3d keys create --name alice | tee /dev/stderr | tail -n 1 >> docker/keys.txt   # per client
#   docker compose up -d                                             # CPU
#   docker compose --profile gpu up -d                               # and a GPU worker
#
# The GPU worker reads the learned models' folders (docs/models.md) from the `models`
# volume, read-only; fill it once from a folder of fetched weights:
#   docker run --rm -v pano3d_models:/models -v "$PWD/weights:/src:ro" alpine cp -r /src/. /models
#
# Secrets and addresses come from the environment or a .env file next to this one:
# set PANO3D_S3_SECRET_KEY (and PANO3D_S3_ACCESS_KEY) before exposing anything.
name: pano3d

x-service-env: &service-env
  PANO3D_REDIS_URL: redis://redis:6379/0
  PANO3D_DATA_DIR: /data
  PANO3D_STORAGE: s3
  PANO3D_S3_BUCKET: ${PANO3D_S3_BUCKET:-pano3d}
  PANO3D_S3_ENDPOINT_URL: http://s3:8333
  # Presigned download URLs are signed for this address, as clients reach the store.
  PANO3D_S3_PUBLIC_ENDPOINT_URL: ${PANO3D_S3_PUBLIC_ENDPOINT_URL:-http://localhost:8333}
  PANO3D_S3_CREATE_BUCKET: "true"
  AWS_ACCESS_KEY_ID: ${PANO3D_S3_ACCESS_KEY:-pano3d}
  AWS_SECRET_ACCESS_KEY: ${PANO3D_S3_SECRET_KEY:-change-me}
  PANO3D_JOB_TIME_LIMIT: ${PANO3D_JOB_TIME_LIMIT:-3600}
  PANO3D_LEASE_TTL: ${PANO3D_LEASE_TTL:-30}

x-worker-health: &worker-health
  # The worker's heartbeat key in Redis (worker.lifecycle), named after its node.
  test: ["CMD", "python", "-c", "import os, redis, sys; h = os.environ['HOSTNAME']; sys.exit(not redis.Redis.from_url(os.environ['PANO3D_REDIS_URL']).exists('pano3d:worker:cpu@' + h, 'pano3d:worker:gpu@' + h))"]
  interval: 15s
  timeout: 5s
  retries: 3
  start_period: 60s

services:
  api:
    build: {context: ., dockerfile: docker/Dockerfile, target: api}
    image: pano3d-api
    environment:
      <<: *service-env
      PANO3D_KEYS_FILE: /run/secrets/pano3d_keys
      PANO3D_MAX_BODY_BYTES: ${PANO3D_MAX_BODY_BYTES:-104857600}
      PANO3D_RATE_LIMIT: ${PANO3D_RATE_LIMIT:-20}
      PANO3D_MAX_ACTIVE_JOBS: ${PANO3D_MAX_ACTIVE_JOBS:-8}
      PANO3D_CORS_ORIGINS: ${PANO3D_CORS_ORIGINS:-}
    # API processes sharing the port (docs/service.md, "Concurrency"): about one per core
    # the API is to have.
    command: ["--host", "0.0.0.0", "--port", "8000", "--api-workers", "${PANO3D_API_WORKERS:-1}"]
    secrets: [pano3d_keys]
    ports: ["${PANO3D_API_PORT:-8000}:8000"]
    depends_on:
      redis: {condition: service_healthy}
      s3: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    restart: unless-stopped

  worker:
    build: {context: ., dockerfile: docker/Dockerfile, target: worker}
    image: pano3d-worker
    environment: *service-env
    # Shared by every worker: a job whose worker died resumes from its checkpoints.
    volumes: ["work:/data"]
    depends_on:
      redis: {condition: service_healthy}
      s3: {condition: service_healthy}
    healthcheck: *worker-health
    # A warm shutdown lets the running job reach its next checkpoint or be requeued.
    stop_grace_period: 60s
    restart: unless-stopped

  worker-gpu:
    profiles: [gpu]
    build: {context: ., dockerfile: docker/Dockerfile.gpu}
    image: pano3d-worker-gpu
    environment:
      <<: *service-env
      # Loaded once per pool process after the fork, kept warm between jobs.
      PANO3D_WARM_BACKENDS: ${PANO3D_WARM_BACKENDS:-segment.grounded-sam,depth.depth-anything}
    # PANO3D_MODELS_DIR=/models is the image's (docker/Dockerfile.gpu).
    volumes: ["work:/data", "models:/models:ro"]
    depends_on:
      redis: {condition: service_healthy}
      s3: {condition: service_healthy}
    healthcheck: *worker-health
    stop_grace_period: 60s
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

  redis:
    image: redis:7.4-alpine
    # appendonly + everysec: job records, event streams and queued messages survive a
    # restart, losing at most the last second; noeviction: Celery's bookkeeping keys
    # must never be evicted.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--maxmemory-policy", "noeviction"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  s3:
    # SeaweedFS: Apache-2.0, actively maintained, one container for the whole store
    # (master, volume, filer and the S3 gateway with multipart and presigned URLs).
    image: chrislusf/seaweedfs:3.85
    environment:
      S3_ACCESS_KEY: ${PANO3D_S3_ACCESS_KEY:-pano3d}
      S3_SECRET_KEY: ${PANO3D_S3_SECRET_KEY:-change-me}
    # The gateway's one identity is written from the environment at start.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        printf '{"identities":[{"name":"pano3d","credentials":[{"accessKey":"%s","secretKey":"%s"}],"actions":["Admin","Read","Write","List","Tagging"]}]}'
        "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY" > /tmp/s3.json &&
        exec weed server -dir=/data -s3 -s3.port=8333 -s3.config=/tmp/s3.json -master.volumeSizeLimitMB=1024
    ports: ["${PANO3D_S3_PORT:-8333}:8333"]
    volumes: ["s3-data:/data"]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8333/healthz"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

secrets:
  pano3d_keys:
    file: ./docker/keys.txt

volumes:
  redis-data:
  s3-data:
  work:
  models:
