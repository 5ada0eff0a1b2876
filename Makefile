# make run / make test each do all their own set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= config/sim.toml

.PHONY: run test check bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

MODEL  := models/sim-kp.json

# The stage model (KP hysteresis, dynamics, tuned controllers): identified and tuned once on
# the simulated stage. pyproject.toml is a prerequisite of the install, not of the model.
$(MODEL): | $(STAMP)
	$(BIN)/stagehil identify --config $(CONFIG)
	$(BIN)/stagehil tune --config $(CONFIG)

# The daemon on the simulated stage, in the foreground (Ctrl-C or SIGTERM ends it).
run: $(STAMP) $(MODEL)
	$(BIN)/stagehil run --config $(CONFIG)

# The whole suite (about ten minutes on two cores): it identifies and tunes a stage model of its
# own in the background and runs daemons in subprocesses, on ports the system picks, so it can
# run while `make run` serves.
test: $(STAMP)
	@command -v systemd-analyze >/dev/null 2>&1 || { apt-get install -y --no-install-recommends systemd >/dev/null 2>&1 || echo "systemd-analyze not available: unit-file checks will be skipped"; }
	$(BIN)/python -m pytest

# The fast tier (under two minutes on two cores): every test that needs neither a daemon nor
# the session's freshly identified stage model (tests/conftest.py marks them by their fixtures).
check: $(STAMP)
	$(BIN)/python -m pytest -m "not model and not daemon and not slow"

bench: $(STAMP)
	$(BIN)/python bench/core.py --out bench/results/core.json
	$(BIN)/python bench/controllers.py --out bench/results/controllers.json

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
