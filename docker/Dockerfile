# CPU image of the product: the library, the CLI and (later) the service.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY pipeline pipeline
COPY models models
COPY worker worker
COPY api api
RUN pip install --no-cache-dir .
ENTRYPOINT ["pano3d"]
CMD ["info"]
