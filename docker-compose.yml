# docker compose up                      api, worker, postgres, redis (+ one-shot migrate)
# docker compose up --scale worker=4     more workers
# BCSERVE_API_KEYS is required: the API binds 0.0.0.0 inside its container.
x-bcserve: &bcserve
  build: .
  image: bcserve:latest
  environment: &env
    BCSERVE_DATABASE_URL: postgresql+psycopg://bcserve:bcserve@postgres:5432/bcserve
    BCSERVE_BROKER_URL: redis://redis:6379/0
    BCSERVE_RESULT_BACKEND_URL: redis://redis:6379/1
    BCSERVE_ARTIFACT_URL: file:///data/artifacts
    BCSERVE_API_KEYS: ${BCSERVE_API_KEYS:?set BCSERVE_API_KEYS, e.g. adminkey:admin,readkey:read}
    BCSERVE_HOST: 0.0.0.0
  volumes:
    - artifacts:/data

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
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      retries: 10

  worker:
    <<: *bcserve
    command: ["bcserve", "worker"]
    stop_grace_period: 60s
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

volumes:
  pgdata:
  redisdata:
  artifacts:
