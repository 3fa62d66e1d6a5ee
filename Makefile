PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench clean chromium postgresql

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/settle demo

# the dashboard's browser tests drive Debian's Chromium (Playwright cannot download browsers here)
chromium:
	@test -x /usr/bin/chromium || (apt-get update && apt-get install -y chromium)

# the shared job store's tests start a real PostgreSQL server from Debian's package
postgresql:
	@ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || (apt-get update && apt-get install -y postgresql)

test: $(STAMP) chromium postgresql
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q --durations=25

bench: $(STAMP)
	$(BIN)/settle bench --json

clean:
	rm -rf $(VENV) runs .pytest_cache
