# PhysReg Bench deployment: PostgreSQL, Redis, a one-shot migration, the API and scalable Celery workers.
#   export POSTGRES_PASSWORD=$(openssl rand -hex 24) REDIS_PASSWORD=$(openssl rand -hex 24)   # or docker/.env
#   docker compose -f docker/compose.yaml up --build -d
#   docker compose -f docker/compose.yaml up -d --scale worker=4
# Secrets come from the environment only (URL-safe: they are placed in connection URLs); compose refuses to
# start without them. Nothing secret is in this file or in the image.

x-app: &app
  image: physreg-bench:local
  build: {context: .., dockerfile: docker/Dockerfile}
  environment:
    PHYSREG_DATA_DIR: /data
    PHYSREG_DATABASE_URL: "postgresql+psycopg://physreg:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/physreg"
    PHYSREG_BROKER_URL: "redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD}@redis:6379/0"
    PHYSREG_ADMIN_TOKEN: "${PHYSREG_ADMIN_TOKEN:-}"     # empty: the /api/v1/admin routes are off
    PHYSREG_SUITE_SECRET: "${PHYSREG_SUITE_SECRET:-}"   # empty: the secret stored in the hidden bundles
    PHYSREG_LOG_JSON: "1"
  volumes: [physreg-data:/data]

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: physreg
      POSTGRES_DB: physreg
      POSTGRES_PASSWORD: "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}"
    volumes: [postgres-data:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U physreg -d physreg"]
      interval: 5s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  redis:
    image: redis:7
    environment:
      REDIS_PASSWORD: "${REDIS_PASSWORD:?set REDIS_PASSWORD}"
    # the broker's queue survives a restart (append-only file on the volume)
    command: ["sh", "-c", "exec redis-server --appendonly yes --requirepass \"$$REDIS_PASSWORD\""]
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  migrate:  # one-shot: wait for the database, alembic upgrade head, exit 0
    <<: *app
    command: ["migrate"]
    restart: "no"
    healthcheck: {disable: true}
    depends_on:
      postgres: {condition: service_healthy}

  api:
    <<: *app
    command: ["api"]
    ports: ["127.0.0.1:${PHYSREG_PORT:-8000}:8000"]
    restart: unless-stopped
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

  worker:  # scale with --scale worker=N; processes per container: PHYSREG_CELERY_CONCURRENCY
    <<: *app
    command: ["worker"]
    deploy: {replicas: 2}
    healthcheck: {disable: true}  # no HTTP port; a dead worker's submissions are retaken by the others' sweep
    restart: unless-stopped
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

volumes:
  physreg-data: {}
  postgres-data: {}
  redis-data: {}
