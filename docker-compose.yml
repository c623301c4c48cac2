# Faisceau with Redis and separate workers:
#   docker compose up --build                  # redis + api (port 8000) + one worker
#   docker compose up --scale worker=4         # four workers on the same queue
name: faisceau

x-faisceau: &faisceau
  build:
    context: .
    args:
      EXTRAS: ${FAISCEAU_EXTRAS:-}
  image: faisceau:latest
  environment:
    FAISCEAU_REDIS_URL: redis://redis:6379/0
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    <<: *faisceau
    command: ["python", "-m", "service"]
    # The API listens on 0.0.0.0 here, so it needs keys: comma-separated, plain or
    # sha256:<hex>; e.g. FAISCEAU_API_KEYS=$(openssl rand -hex 24) docker compose up
    environment:
      FAISCEAU_REDIS_URL: redis://redis:6379/0
      FAISCEAU_API_KEYS: ${FAISCEAU_API_KEYS:?set FAISCEAU_API_KEYS to the API keys}
    ports:
      - "8000:8000"

  worker:
    <<: *faisceau
    command: ["python", "-m", "worker"]
    # A job's step loops use every CPU by default; with several workers on one host, cap
    # each job, e.g. FAISCEAU_MAX_THREADS_PER_JOB=1 docker compose up --scale worker=4
    environment:
      FAISCEAU_REDIS_URL: redis://redis:6379/0
      FAISCEAU_MAX_THREADS_PER_JOB: ${FAISCEAU_MAX_THREADS_PER_JOB:-0}
    # Workers serve no HTTP: the image's /v1/health check applies to the api only.
    healthcheck:
      disable: true
    stop_grace_period: 30s

volumes:
  redis-data:
