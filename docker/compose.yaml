# ToothSeg scale-out stack: API + Celery workers + Redis, sharing one storage volume.
#   docker compose -f docker/compose.yaml up --build --scale worker=2
# Then: curl -F file=@examples/lower_jaw.ply -H "Authorization: Bearer $KEY" localhost:8000/v1/jobs
name: toothseg

x-toothseg-env: &toothseg-env
  TOOTHSEG_BROKER_URL: redis://redis:6379/0
  TOOTHSEG_DATA_DIR: /data
  TOOTHSEG_AUTH_ENABLED: "${TOOTHSEG_AUTH_ENABLED:-true}"
  # sha256 hex digests of the API keys: python -m toothseg_service.auth hash-key KEY
  TOOTHSEG_API_KEYS: "${TOOTHSEG_API_KEYS:?set TOOTHSEG_API_KEYS to the sha256 digest(s) of your API key(s)}"
  TOOTHSEG_OPEN_HEALTH: "true"
  TOOTHSEG_RESULT_TTL_S: "86400"
  TOOTHSEG_MAX_UPLOAD_BYTES: "209715200"
  TOOTHSEG_MAX_QUEUE_DEPTH: "200"
  TOOTHSEG_CALLBACK_ALLOWLIST: "${TOOTHSEG_CALLBACK_ALLOWLIST:-}"
  TOOTHSEG_CALLBACK_SECRET: "${TOOTHSEG_CALLBACK_SECRET:-}"
  TOOTHSEG_TASK_SOFT_TIME_LIMIT_S: "300"
  TOOTHSEG_TASK_TIME_LIMIT_S: "360"
  TOOTHSEG_VISIBILITY_TIMEOUT_S: "420"
  TOOTHSEG_MAX_MEMORY_PER_CHILD_KB: "2000000"
  TOOTHSEG_ONNX_THREADS: "2"

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--save", "60", "1"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: toothseg:latest
    command: ["toothseg", "serve"]
    environment:
      <<: *toothseg-env
      TOOTHSEG_HOST: 0.0.0.0
      TOOTHSEG_PORT: "8000"
    ports:
      - "8000:8000"
    volumes:
      - toothseg-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3).status == 200 else 1)"]
      interval: 15s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped

  worker:
    image: toothseg:latest
    command: ["celery", "-A", "toothseg_worker", "worker", "--loglevel=INFO", "--concurrency=2", "-Q", "toothseg"]
    environment:
      <<: *toothseg-env
    volumes:
      - toothseg-data:/data
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    healthcheck:
      # CMD-SHELL: the shell expands $HOSTNAME (the container's, which is the worker's node
      # name celery@%h); the exec form would pass "celery@$HOSTNAME" literally and never pass.
      # $$ is compose's escape for a literal $.
      test: ["CMD-SHELL", "celery -A toothseg_worker inspect ping --timeout 5 -d \"celery@$$HOSTNAME\""]
      interval: 30s
      timeout: 10s
      start_period: 30s
      retries: 3
    stop_grace_period: 6m
    restart: unless-stopped

volumes:
  toothseg-data:
  redis-data:
