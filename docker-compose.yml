# The scaled topology (docs/deployment.md): two API processes, a reflection worker, a Chroma server, PostgreSQL
# and Redis (arq job queue + event pub/sub). Every service has a health check and its data in a named volume.
#   SEVLN_API_KEYS='robot-secret-of-at-least-32-chars:robot,viewer-secret-of-at-least-32-chars:viewer,admin-secret-of-at-least-32-chars:admin' docker compose up --build
# The APIs listen on 127.0.0.1:8001 and 127.0.0.1:8002 (put a load balancer in front of both).
# SIGTERM (docker compose stop/down): an API drains in-flight requests for SEVLN_SHUTDOWN_GRACE_S (15 s) and its
# worker hands running jobs back; stop_grace_period (compose's default is 10 s) leaves room for both before SIGKILL.
# The embedded default in one container instead (SQLite + Chroma files in the sevln-data volume):
#   SEVLN_API_KEYS=... docker compose --profile embedded up --build sevln
x-sevln-env: &sevln-env
  SEVLN_API_KEYS: ${SEVLN_API_KEYS:?set SEVLN_API_KEYS to key:role or key:role@fleet entries (robot, viewer, admin, operator)}
  SEVLN_REQUIRE_KEYS: "true"  # never open mode (everyone admin) in a container
  SEVLN_DATABASE_URL: postgresql+psycopg://sevln:${POSTGRES_PASSWORD:-sevln}@postgres:5432/sevln
  SEVLN_CHROMA_URL: http://chroma:8000
  SEVLN_QUEUE_URL: redis://redis:6379/0
  SEVLN_EVENTS_URL: redis://redis:6379/0
  SEVLN_LLM_BASE_URL: ${SEVLN_LLM_BASE_URL:-}
  SEVLN_LLM_MODEL: ${SEVLN_LLM_MODEL:-}
  SEVLN_LLM_API_KEY: ${SEVLN_LLM_API_KEY:-}

x-sevln-build: &sevln-build
  context: .
  args:
    TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}

services:
  api:
    build: *sevln-build
    image: sevln:latest
    command: ["sevln", "serve"]
    environment:
      <<: *sevln-env
      SEVLN_EMBEDDED_WORKER: "false"
    stop_grace_period: 30s  # > SEVLN_SHUTDOWN_GRACE_S (15 s) of draining, plus closing
    ports:
      - "127.0.0.1:8001-8002:8000"
    deploy:
      replicas: 2
    depends_on:
      postgres: { condition: service_healthy }
      redis: { condition: service_healthy }
      chroma: { condition: service_healthy }
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s
    restart: unless-stopped

  worker:
    build: *sevln-build
    image: sevln:latest
    command: ["sevln", "worker"]
    environment: *sevln-env
    stop_grace_period: 30s  # running jobs are cancelled and handed back at once; closing needs a few seconds
    depends_on:
      postgres: { condition: service_healthy }
      redis: { condition: service_healthy }
      chroma: { condition: service_healthy }
    healthcheck:  # arq refreshes this key while the worker runs
      test: ["CMD", "python", "-c", "import os, sys, redis; sys.exit(0 if redis.Redis.from_url(os.environ['SEVLN_QUEUE_URL']).exists('sevln:reflection:health-check') else 1)"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 90s
    restart: unless-stopped

  chroma:  # the Chroma server from the same chromadb package the service uses (`chroma run`)
    build: *sevln-build
    image: sevln:latest
    command: ["chroma", "run", "--path", "/data/chroma", "--host", "0.0.0.0", "--port", "8000"]
    volumes:
      - chroma-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v2/heartbeat', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 30s
    restart: unless-stopped

  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: sevln
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-sevln}
      POSTGRES_DB: sevln
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sevln -d sevln"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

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

  sevln:  # the embedded default in one container (profile `embedded`)
    profiles: ["embedded"]
    build: *sevln-build
    image: sevln:latest
    ports:
      - "127.0.0.1:${SEVLN_PORT:-8000}:8000"
    environment:
      SEVLN_API_KEYS: ${SEVLN_API_KEYS:?set SEVLN_API_KEYS to key:role or key:role@fleet entries (robot, viewer, admin, operator)}
      SEVLN_REQUIRE_KEYS: "true"
      SEVLN_LLM_BASE_URL: ${SEVLN_LLM_BASE_URL:-}
      SEVLN_LLM_MODEL: ${SEVLN_LLM_MODEL:-}
      SEVLN_LLM_API_KEY: ${SEVLN_LLM_API_KEY:-}
      SEVLN_DATA_DIR: /shared-data
    # > SEVLN_SHUTDOWN_GRACE_S (15 s) of draining, plus the embedded worker handing its job back (it waits at
    # most 30 s for a database write in flight; normally it takes milliseconds)
    stop_grace_period: 60s
    volumes:
      - sevln-data:/data
      - ${SEVLN_DATA_DIR:-./var/no-data}:/shared-data:ro
    restart: unless-stopped

volumes:
  sevln-data:
  chroma-data:
  postgres-data:
  redis-data:
