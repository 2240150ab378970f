# Two commands: `make serve` and `make test`. Everything else is installed from pyproject.toml.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test bench clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/activate pyproject.toml
	$(BIN)/pip install -q -e '.[dev,dask]'
	touch $@

# The service on $(HOST):$(PORT) with embedded defaults: SQLite job store and data under ./sparsebtf-data.
serve: $(VENV)/.installed
	$(BIN)/sparsebtf serve --host $(HOST) --port $(PORT)

# Lint and format checks, then the suite (tests/ and the library's docstring examples).
# The console's browser tests drive Debian's Chromium (Playwright's own browser download is not used).
CHROMIUM := $(shell command -v chromium || command -v chromium-browser)

test: $(VENV)/.installed
	@if [ -z "$(CHROMIUM)" ] && [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; fi
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q

bench: $(VENV)/.installed
	$(BIN)/python bench/encode.py

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
