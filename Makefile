# Quick start: `make demo` runs the main job end to end; `make test` runs the test suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo stop test test-lerobot lint bench install lock clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# The lock file pins every package (what is tested); the project itself goes on top, unresolved.
$(STAMP): $(BIN)/python pyproject.toml requirements.lock
	$(BIN)/pip install --quiet -r requirements.lock
	$(BIN)/pip install --quiet --no-deps -e .
	touch $(STAMP)

# Re-pin after a dependency change: resolve pyproject's ranges in a fresh environment, within the
# current pins where they still fit, and freeze the result.
lock:
	rm -rf .venv-lock && $(PYTHON) -m venv .venv-lock
	.venv-lock/bin/pip install --quiet -c requirements.lock -e ".[test]"
	{ sed -n '1,3p' requirements.lock; .venv-lock/bin/pip freeze --exclude-editable; } > requirements.lock.new
	mv requirements.lock.new requirements.lock && rm -rf .venv-lock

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
	$(BIN)/python bench/generate.py --cluster
	$(BIN)/python bench/generation_profile.py --cases greedy:iiwa_bimanual,rrt:iiwa_bimanual

clean:
	rm -rf $(VENV)
