# docker compose up                      api, worker, postgres, redis, minio (+ one-shot migrate)
# docker compose up --scale worker=4     more workers: any number share postgres, redis and minio
# BCSERVE_API_KEYS is required: the API binds 0.0.0.0 inside its container.
# Artifacts live in an S3-compatible bucket (minio here; AWS S3, R2, Ceph work the same), so
# workers need no shared disk and may run on other machines. When a worker dies mid-job, the
# job reaper every worker runs re-sends its job within a minute; it resumes from a checkpoint.
x-bcserve: &bcserve
  build: .
  image: bcserve:latest
  environment: &env
    BCSERVE_DATABASE_URL: postgresql+psycopg://bcserve:bcserve@postgres:5432/bcserve
    BCSERVE_BROKER_URL: redis://redis:6379/0
    BCSERVE_RESULT_BACKEND_URL: redis://redis:6379/1
    BCSERVE_ARTIFACT_URL: s3://bcserve/artifacts?endpoint_url=http://minio:9000&region=us-east-1
    AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-bcserve}
    AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-bcserve-secret}
    BCSERVE_API_KEYS: ${BCSERVE_API_KEYS:?set BCSERVE_API_KEYS, e.g. adminkey:admin,readkey:read}
    BCSERVE_HOST: 0.0.0.0
  # /data (the image's VOLUME) holds only each container's own temporary files.

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: bcserve
      POSTGRES_PASSWORD: bcserve
      POSTGRES_DB: bcserve
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U bcserve"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20

  minio:
    image: minio/minio:latest
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-bcserve}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-bcserve-secret}
    volumes:
      - miniodata:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 20

  bucket:  # one-shot: the artifact bucket
    image: minio/mc:latest
    entrypoint: ["/bin/sh", "-c"]
    command:
      - mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD"
        && mc mb --ignore-existing local/bcserve
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-bcserve}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-bcserve-secret}
    restart: "no"
    depends_on:
      minio: {condition: service_healthy}

  migrate:
    <<: *bcserve
    command: ["bcserve", "migrate"]
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  api:
    <<: *bcserve
    command: ["bcserve", "api", "--host", "0.0.0.0", "--port", "8000"]
    ports: ["8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      bucket: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      retries: 10

  worker:
    <<: *bcserve
    # All queues (train, evaluate, collect). For workers that only evaluate, so a short
    # evaluation never waits behind a long training, add a service with
    #   command: ["bcserve", "worker", "--queues", "evaluate,collect"]
    command: ["bcserve", "worker"]
    stop_grace_period: 60s
    depends_on:
      migrate: {condition: service_completed_successfully}
      bucket: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

volumes:
  pgdata:
  redisdata:
  miniodata:
