# The two commands of the README: `make run` (the paper workflow) and `make test`. Each installs the project into .venv first
# when pyproject.toml is newer than the last install (and is near-instant otherwise).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint assets bench clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@echo "Installing lever-flow and its pinned dependencies into $(VENV) (a few minutes the first time)..."
	@$(BIN)/python -m pip install -qq --disable-pip-version-check -e '.[dev,team]'
	@touch $@

run: $(STAMP)
	$(BIN)/lever-flow run workflows/paper.yaml

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

assets: $(STAMP)
	$(BIN)/python -m envs.urdf
	$(BIN)/python -m envs.mjcf

bench: $(STAMP)
	$(BIN)/python benchmarks/env_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
