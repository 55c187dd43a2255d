# The mentalsim data factory on a cluster: PostgreSQL, a shared Redis, workers, a trainer, the
# API (MENTALSIM_API_KEY must be set: MENTALSIM_API_KEY=... docker compose up -d) and the
# dashboard at http://127.0.0.1:8001.
#   docker compose up -d                      # one worker
#   docker compose up -d --scale worker=8     # eight workers (one core each)
# Workers on other machines join the same pool with `mentalsim worker` and the same
# REDIS_URL and DATABASE_URL. Settings come from the environment (mentalsim/settings.py).

x-mentalsim: &mentalsim
  image: mentalsim:latest  # scripts/docker-build builds it with no registry (docs/benchmarks.md)
  build:
    context: .
    args:
      BASE: "${BASE:-python:3.11-slim}"  # scripts/docker-base's: BASE=mentalsim-base:bookworm
  environment: &environment
    DATABASE_URL: postgresql://mentalsim:mentalsim@postgres:5432/mentalsim
    REDIS_URL: redis://redis:6379/0
    MENTALSIM_TASK_SOFT_LIMIT: "3000"
    MENTALSIM_TASK_HARD_LIMIT: "3600"
    MENTALSIM_LOAD_THRESHOLD: "${MENTALSIM_LOAD_THRESHOLD:-50}"
    MENTALSIM_WINDOW: "${MENTALSIM_WINDOW:-}"
  restart: unless-stopped

services:
  redis:
    image: redis:7
    command: redis-server --appendonly yes --save ""
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: mentalsim
      POSTGRES_PASSWORD: mentalsim
      POSTGRES_DB: mentalsim
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "mentalsim"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  migrate:
    <<: *mentalsim
    command: mentalsim migrate
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  worker:
    <<: *mentalsim
    command: mentalsim worker --concurrency 1
    depends_on:
      redis:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "mentalsim", "status", "--check-worker"]  # this container's worker reports
      interval: 30s
      timeout: 10s
      retries: 3
    # longer than the hard time limit of a task: a stopped worker finishes its job first
    stop_grace_period: 65m

  api:
    <<: *mentalsim
    command: mentalsim api
    environment:
      <<: *environment
      MENTALSIM_API_HOST: 0.0.0.0
      MENTALSIM_API_PORT: "8000"
      MENTALSIM_API_WORKERS: "2"
      MENTALSIM_API_KEY: "${MENTALSIM_API_KEY:?set MENTALSIM_API_KEY for the API}"
      # Host names it answers (else 400): the host's port, and `api` from the other containers
      MENTALSIM_API_ALLOWED_HOSTS: "${MENTALSIM_API_ALLOWED_HOSTS:-127.0.0.1,localhost,api}"
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 3

  dashboard:  # read only: learning curve, preferences, Table 2, factory, models (docs/dashboard.md)
    <<: *mentalsim
    command: mentalsim dashboard
    environment:
      <<: *environment
      MENTALSIM_DASHBOARD_HOST: 0.0.0.0
      MENTALSIM_DASHBOARD_PORT: "8001"
    ports:
      - "127.0.0.1:8001:8001"
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/api/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 3

  trainer:  # one per cluster: retrains after each batch of the trained campaigns (Algorithm 4)
    <<: *mentalsim
    command: mentalsim trainer
    depends_on:
      redis:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

volumes:
  redis-data:
  postgres-data:
