# syntax=docker/dockerfile:1.7
# ToothSeg service image: the same image runs the API (`toothseg serve`) and the Celery
# workers (`celery -A toothseg_worker worker`).  Build from the repository root:
#   docker build -f docker/Dockerfile -t toothseg:latest .
FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY toothseg ./toothseg
COPY toothseg_jobs ./toothseg_jobs
COPY toothseg_service ./toothseg_service
COPY toothseg_worker ./toothseg_worker
COPY models ./models
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install ".[server]"

FROM python:3.11-slim-bookworm AS runtime
LABEL org.opencontainers.image.title="toothseg" \
      org.opencontainers.image.description="Tooth segmentation of intraoral scans (API + workers)"
# the model is baked into the package (toothseg_models); pin it by checksum at run time
# with TOOTHSEG_MODEL_SHA256 if you build with your own models/ directory
ENV PATH="/opt/venv/bin:$PATH" \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=2 \
    TOOTHSEG_HOST=0.0.0.0 \
    TOOTHSEG_PORT=8000 \
    TOOTHSEG_DATA_DIR=/data \
    TOOTHSEG_ONNX_THREADS=2
RUN groupadd --system --gid 10001 toothseg \
    && useradd --system --uid 10001 --gid toothseg --home-dir /home/toothseg --create-home toothseg \
    && mkdir -p /data && chown toothseg:toothseg /data
COPY --from=build /opt/venv /opt/venv
# fail the build unless a model is baked in (models/*.onnx, shipped as toothseg_models)
RUN python -c "from toothseg.auto.inference import default_model_path as p; m = p(); assert m, 'no model in models/'; print('model:', m)"
USER 10001:10001
WORKDIR /home/toothseg
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/livez', timeout=2).status == 200 else 1)"]
CMD ["toothseg", "serve"]
