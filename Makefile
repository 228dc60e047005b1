# The commands of the README: `make serve`, `make test` and `make test-fast`. Each sets up .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: serve test test-fast lint setup clean

$(STAMP): pyproject.toml clients/python/pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e 'clients/python[gym]'  # pgs_client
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
	$(BIN)/python -m pytest $(PYTEST_ARGS)

## While developing: ruff, then the suite without the slow and the browser tests (under a minute, both backends).
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow and not browser" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
