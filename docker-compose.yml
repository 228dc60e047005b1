# Scaled deployment: PostgreSQL, a one-shot migration, an API with several processes, and
# workers that scale with `docker compose up --scale worker=N`. See docs/deployment.md.
name: policy-gradient-service

x-pgs-env: &pgs-env
  PGS_DATABASE_URL: postgresql+psycopg://pgs:pgs@postgres:5432/pgs
  PGS_LOG_LEVEL: info
  PGS_LOG_FORMAT: json
  PGS_AUTH: required  # every /v1 request needs a key: docker compose run --rm api pgs keys create NAME

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: pgs
      POSTGRES_PASSWORD: pgs
      POSTGRES_DB: pgs
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U pgs -d pgs"]
      interval: 2s
      timeout: 3s
      retries: 30

  migrate:
    build: .
    command: ["pgs", "migrate"]
    environment: *pgs-env
    depends_on:
      postgres:
        condition: service_healthy

  api:
    build: .
    command: ["pgs", "serve", "--workers", "0", "--api-processes", "4"]
    environment:
      <<: *pgs-env
      PGS_HOST: 0.0.0.0
      PGS_PORT: "8000"
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 5s
      timeout: 3s
      retries: 10

  worker:
    build: .
    command: ["pgs", "worker", "--concurrency", "2", "--no-migrate"]
    environment: *pgs-env
    stop_grace_period: 10s
    depends_on:
      migrate:
        condition: service_completed_successfully

volumes:
  pgdata:
