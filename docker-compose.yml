# The production shape: PostgreSQL + Redis + an S3-compatible object store (MinIO) for the artifacts, a one-shot
# migration and bucket creation, the API, long-job workers (scale them with `docker compose up --scale worker=4`,
# on any number of machines pointing at the same database, broker and object store: nothing is shared through a
# volume; each container materialises bundles into its own scratch directory), a short-queue worker that also
# runs the sweeper's beat, and Flower (profile "monitoring").
# Secrets come from the environment (.env): the settings refuse placeholder values when RFF_ENV=production.
x-rff: &rff
  build: .
  image: rff:latest
  environment: &rff-env
    RFF_ENV: production
    RFF_DATABASE_URL: postgresql+psycopg://rff:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/rff
    RFF_BROKER_URL: redis://redis:6379/0
    RFF_ARTIFACT_URL: s3://rff-artifacts/artifacts
    RFF_ARTIFACT_S3_ENDPOINT_URL: http://minio:9000
    RFF_ARTIFACT_S3_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-rff}
    RFF_ARTIFACT_S3_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8+ characters)}
    RFF_ARTIFACT_S3_REGION: us-east-1
    RFF_SCRATCH_DIR: /data/scratch
    RFF_SECRET_KEY: ${RFF_SECRET_KEY:?set RFF_SECRET_KEY (32+ characters)}
    RFF_BOOTSTRAP_ADMIN_KEY: ${RFF_BOOTSTRAP_ADMIN_KEY:-}
    RFF_LOG_ORIGIN: ${RFF_LOG_ORIGIN:-rff.localhost/audit-log}
    RFF_WORKER_THREADS: ${RFF_WORKER_THREADS:-2}
  depends_on:
    migrate:
      condition: service_completed_successfully
    minio-init:
      condition: service_completed_successfully
    redis:
      condition: service_healthy

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: rff
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: rff
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U rff -d rff"]
      interval: 2s
      retries: 30

  redis:
    image: redis:7
    # kombu keeps its bindings in Redis keys: eviction would silently drop them.
    command: ["redis-server", "--maxmemory-policy", "noeviction", "--appendonly", "yes"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      retries: 30

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-rff}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8+ characters)}
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      retries: 30

  # One-shot: the artifact bucket (idempotent).
  minio-init:
    image: minio/mc:latest
    entrypoint: ["sh", "-c", "mc alias set rff http://minio:9000 \"$$MINIO_ROOT_USER\" \"$$MINIO_ROOT_PASSWORD\"
      && mc mb --ignore-existing rff/rff-artifacts"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-rff}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8+ characters)}
    depends_on:
      minio:
        condition: service_healthy
    restart: "no"

  migrate:
    <<: *rff
    command: ["rff-service", "migrate"]
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    <<: *rff
    # Two server processes, each on its own SO_REUSEPORT listener (service/api_server.py); scale out with more
    # containers behind a load balancer.
    command: ["rff-service", "api", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    environment:
      <<: *rff-env
      # Only the API signs the audit log's checkpoints: the workers never hold this key.
      RFF_LOG_SIGNING_KEY: ${RFF_LOG_SIGNING_KEY:?set RFF_LOG_SIGNING_KEY (rff-service generate-log-key prints one)}
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8000/readyz')"]
      interval: 5s
      retries: 12

  worker:
    <<: *rff
    # One job per process; acks_late + prefetch 1 are set in worker/app.py.
    command: ["celery", "-A", "worker.app", "worker", "--pool", "prefork", "--concurrency", "1", "-Q", "rff.long",
              "--loglevel", "INFO"]
    stop_grace_period: 60s

  worker-short:
    <<: *rff
    command: ["celery", "-A", "worker.app", "worker", "--pool", "prefork", "--concurrency", "1", "-Q", "rff.short",
              "--beat", "--schedule", "/tmp/celerybeat-schedule", "--loglevel", "INFO"]

  flower:
    <<: *rff
    profiles: ["monitoring"]
    command: ["celery", "-A", "worker.app", "flower", "--port=5555"]
    ports:
      - "5555:5555"

volumes:
  pgdata:
  objects:
