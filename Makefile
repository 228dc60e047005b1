# The commands of the README: `make serve`, `make test` and `make test-fast`. Each sets up .venv
# first, with exactly the packages of uv.lock (docs/deployment.md, "Reproducible installs").
PYTHON     ?= python3
VENV       := .venv
BIN        := $(VENV)/bin
STAMP      := $(VENV)/.installed-stamp
# uv itself, pinned: the one version that writes and reads uv.lock ([tool.uv] required-version).
UV_VERSION := 0.13.15
UV_VENV    := .venv-uv
UV         := $(UV_VENV)/bin/uv
OLDEST     := .venv-oldest
FAST       := -m "not slow and not browser"
# Every core (pytest-xdist): each worker process has its own PostgreSQL database and temp files.
XDIST      ?= -n auto
# The suite writes bytecode caches even where PYTHONDONTWRITEBYTECODE is set (as on CI's machines):
# pytest's controller, its workers and every `pgs serve` a test starts would otherwise each compile
# service/ and rewrite the asserts of tests/ and of pytest's plugins anew. Collecting the suite took
# 9.5 s of CPU per process without the caches and 4.5 s with them, here. The caches are
# __pycache__ folders, in .venv and beside the sources (.gitignore).
PYTEST     := env -u PYTHONDONTWRITEBYTECODE $(BIN)/python -m pytest

.PHONY: serve test test-fast test-oldest lint lock setup clean

$(UV):
	@test -x $(UV_VENV)/bin/python || $(PYTHON) -m venv $(UV_VENV)
	$(UV_VENV)/bin/python -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)

# --locked: refuse to install when uv.lock no longer matches pyproject.toml (run `make lock`);
# sync is exact: a package that is not in the lock is removed from .venv. --compile-bytecode:
# where PYTHONDONTWRITEBYTECODE is set (as on CI's machines) every `pgs` process the suite starts
# would otherwise compile its imports anew: `pgs --help` 3.0 s -> 1.2 s here.
$(STAMP): uv.lock pyproject.toml clients/python/pyproject.toml | $(UV)
	$(UV) sync --locked --quiet --compile-bytecode --python $(PYTHON)
	@touch $(STAMP)

setup: $(STAMP)

## Start the service: API on 127.0.0.1:8000 and one worker, SQLite file ./pgs.db, migrations applied.
serve: $(STAMP)
	$(BIN)/pgs serve

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports  # the layers: [tool.importlinter] in pyproject.toml

## Lint, type-check, and run the whole suite on SQLite and on PostgreSQL (PGS_TEST_BACKENDS to narrow it).
test: lint
	$(PYTEST) $(XDIST) $(PYTEST_ARGS)

## While developing: ruff, then the suite without the slow and the browser tests (both backends).
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(PYTEST) $(XDIST) $(FAST) $(PYTEST_ARGS)

## Refresh uv.lock to the newest releases pyproject.toml allows, after changing a dependency or
## to take new releases; commit it with the change, after `make test` passes on it.
lock: $(UV)
	$(UV) lock --upgrade

## The lower bounds are true: the fast suite on the oldest release of every direct dependency
## that pyproject.toml allows (their own dependencies at the newest they allow), in .venv-oldest.
test-oldest: $(UV)
	@test -x $(OLDEST)/bin/python || $(UV) venv --quiet --python $(PYTHON) $(OLDEST)
	$(UV) pip compile --quiet pyproject.toml clients/python/pyproject.toml --extra gym --group dev \
	    --no-emit-package pgs-client --resolution lowest-direct --python $(PYTHON) -o $(OLDEST)/requirements.txt
	$(UV) pip sync --quiet --compile-bytecode --python $(OLDEST)/bin/python $(OLDEST)/requirements.txt
	$(UV) pip install --quiet --python $(OLDEST)/bin/python --no-deps -e . -e clients/python
	env -u PYTHONDONTWRITEBYTECODE $(OLDEST)/bin/python -m pytest $(XDIST) $(FAST) -p no:cacheprovider $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) $(UV_VENV) $(OLDEST) .pytest_cache .mypy_cache .ruff_cache
