# Set-up is two commands: `make demo` and `make test`. Each creates .venv if missing and installs into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	$(BIN)/pip install -q -e '.[all]'
	touch $(STAMP)

install: $(STAMP)

# DEMO_ARGS=--full: the full CPU recipes as written and more episodes, into demo_out/full (an hour or more);
# DEMO_ARGS=--dry-run prints the stages' commands only.
demo: $(STAMP)
	$(BIN)/python -m workbench.demo $(DEMO_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check workbench tests

clean:
	rm -rf demo_out .pytest_cache
