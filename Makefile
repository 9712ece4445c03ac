# Quick start: `make demo` runs the main job end to end; `make test` runs the test suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo stop test test-lerobot lint bench install clean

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

# Opt-in: LeRobot's own loader reads an export (tests/test_export.py). LeRobot 0.4.4 is the last
# release for Python 3.11 and needs torch < 2.11: a separate environment, several GB.
test-lerobot: $(STAMP)
	test -x .venv-lerobot/bin/python || { $(PYTHON) -m venv .venv-lerobot && .venv-lerobot/bin/pip install --quiet "lerobot==0.4.4"; }
	$(BIN)/python -m pytest -m lerobot tests/test_export.py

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
