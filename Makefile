# Quick start: `make demo` runs the main job end to end; `make test` runs the test suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo stop test lint bench install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m api.demo_client --home factory-data --port 8000 --num-demos 4 --seed 0

stop: $(STAMP)
	$(BIN)/python -m api.demo_client --home factory-data --stop

test: $(STAMP)
	$(BIN)/python -m pytest

# The same checks `make test` runs in tests/test_architecture.py, alone and faster.
lint: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/contact_step.py
	$(BIN)/python bench/planners.py --seeds 50
	$(BIN)/python bench/fidelity.py --seeds 12
	$(BIN)/python bench/generate.py

clean:
	rm -rf $(VENV)
