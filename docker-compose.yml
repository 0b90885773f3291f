# Production-shaped stack: Redis (broker), PostgreSQL (job store), MinIO (S3 blob store), the API and one worker
# per stage, plus a webhook-delivery worker. `docker compose up --build`, then the API is on http://localhost:8000.
x-app-env: &app-env
  REDIS_URL: redis://redis:6379/0
  DATABASE_URL: postgresql+psycopg://p3d:p3d@postgres:5432/puppeteer3d
  S3_ENDPOINT_URL: http://minio:9000
  S3_BUCKET: puppeteer3d
  S3_ACCESS_KEY_ID: p3d-minio
  S3_SECRET_ACCESS_KEY: p3d-minio-secret
  PUPPETEER3D_DATA_DIR: /tmp/puppeteer3d

x-app-depends: &app-depends
  redis: {condition: service_healthy}
  postgres: {condition: service_healthy}
  minio: {condition: service_healthy}

x-app-build: &app-build
  context: .
  additional_contexts:
    base: service:base

services:
  redis:
    image: redis:7.4-alpine
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    healthcheck: {test: ["CMD", "redis-cli", "ping"], interval: 5s, timeout: 3s, retries: 10}
    volumes: [redis-data:/data]

  postgres:
    image: postgres:16-alpine
    environment: {POSTGRES_USER: p3d, POSTGRES_PASSWORD: p3d, POSTGRES_DB: puppeteer3d}
    healthcheck: {test: ["CMD-SHELL", "pg_isready -U p3d -d puppeteer3d"], interval: 5s, timeout: 3s, retries: 10}
    volumes: [postgres-data:/var/lib/postgresql/data]

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment: {MINIO_ROOT_USER: p3d-minio, MINIO_ROOT_PASSWORD: p3d-minio-secret}
    healthcheck: {test: ["CMD", "mc", "ready", "local"], interval: 5s, timeout: 3s, retries: 10}
    volumes: [minio-data:/data]

  base:
    image: puppeteer3d-base:latest
    build: {context: ., dockerfile: docker/Dockerfile.base}
    entrypoint: ["true"]
    restart: "no"

  api:
    restart: unless-stopped  # a crashed or OOM-killed process comes back; its jobs are redelivered
    build: {<<: *app-build, dockerfile: docker/Dockerfile.api}
    # one HTTP server process per core (the rate limit is shared through Redis)
    environment: {<<: *app-env, P3D_API_PROCESSES: "2"}
    ports: ["8000:8000"]
    depends_on: *app-depends

  worker-skeleton:
    restart: unless-stopped
    build: {<<: *app-build, dockerfile: docker/Dockerfile.worker-skeleton}
    environment: *app-env
    depends_on: *app-depends

  worker-skin:
    restart: unless-stopped
    build: {<<: *app-build, dockerfile: docker/Dockerfile.worker-skin}
    environment: *app-env
    depends_on: *app-depends

  worker-animate:
    restart: unless-stopped
    build: {<<: *app-build, dockerfile: docker/Dockerfile.worker-animate}
    environment: *app-env
    depends_on: *app-depends

  # webhook deliveries (signed, retried with backoff): a thread-pool worker on the 'webhooks' queue
  worker-webhooks:
    restart: unless-stopped
    build: {<<: *app-build, dockerfile: docker/Dockerfile.worker-skeleton}
    entrypoint: ["puppeteer3d", "worker", "--queue", "webhooks", "--pool", "threads", "--concurrency", "4"]
    healthcheck:
      test: ["CMD-SHELL", "celery -A workers.tasks inspect ping -d webhooks@$$HOSTNAME"]
      interval: 30s
      timeout: 15s
      retries: 3
    environment: *app-env
    depends_on: *app-depends

volumes:
  redis-data:
  postgres-data:
  minio-data:
