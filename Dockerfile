# The service image: API, worker and migrations all run `pgs`. Slim base, non-root user, and
# exactly the packages of uv.lock, as `make` installs them (without the dev group): the image
# runs the tested set. The project is installed editable so that `migrations/` beside the
# package is found, as in a clone.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    UV_NO_CACHE=1 UV_LINK_MODE=copy UV_COMPILE_BYTECODE=1 UV_PROJECT_ENVIRONMENT=/app/.venv PATH=/app/.venv/bin:$PATH
# The Makefile's UV_VERSION: the one uv that reads uv.lock ([tool.uv] required-version).
RUN pip install uv==0.13.15 && useradd --create-home --uid 10001 pgs
WORKDIR /app

# The locked dependencies first, in a layer of their own: a code change does not reinstall them.
COPY pyproject.toml uv.lock README.md ./
COPY clients/python/pyproject.toml ./clients/python/
RUN uv sync --frozen --no-dev --no-install-project
COPY service ./service
COPY migrations ./migrations
COPY alembic.ini ./
RUN uv sync --frozen --no-dev && chown -R pgs:pgs /app

USER pgs
EXPOSE 8000
# Inside a container the API must listen beyond loopback; docker-compose.yml sets PGS_HOST.
CMD ["pgs", "serve", "--workers", "0"]
