# make run / make test each do all their own set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= config/sim.toml

.PHONY: run test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# Until the daemon exists, `make run` identifies the simulated stage and prints the result.
run: $(STAMP)
	$(BIN)/stagehil identify --config $(CONFIG)

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python bench/core.py --out bench/results/core.json
	$(BIN)/python bench/controllers.py --out bench/results/controllers.json

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
