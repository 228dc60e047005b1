# The service image: API, worker and migrations all run `pgs`. Slim base, non-root user,
# dependencies from pyproject.toml (installed editable so that `migrations/` beside the
# package is found, as in a clone).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --create-home --uid 10001 pgs
WORKDIR /app

COPY pyproject.toml README.md ./
COPY service ./service
COPY migrations ./migrations
COPY alembic.ini ./
RUN pip install -e . && chown -R pgs:pgs /app

USER pgs
EXPOSE 8000
# Inside a container the API must listen beyond loopback; docker-compose.yml sets PGS_HOST.
CMD ["pgs", "serve", "--workers", "0"]
