# make run / make test each do all their own set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= config/sim.toml

.PHONY: run test check bench wheel-smoke clean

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

# What a lab installs: the wheel built from the committed tree (git archive HEAD), installed
# non-editable with the epics extra into a fresh venv, run from outside the checkout
# (.ci/wheel_smoke.py: --version, identify, config check, the daemon answering status and
# tracking paper-triangle, the IOC's command). Everything it makes is under out/wheel-smoke.
SMOKE := $(CURDIR)/out/wheel-smoke
wheel-smoke:
	rm -rf $(SMOKE) && mkdir -p $(SMOKE)/src $(SMOKE)/work
	git archive HEAD | tar -x -C $(SMOKE)/src
	$(PYTHON) -m venv $(SMOKE)/venv
	$(SMOKE)/venv/bin/python -m pip install --quiet --upgrade pip
	$(SMOKE)/venv/bin/python -m pip wheel --quiet --no-deps -w $(SMOKE)/dist $(SMOKE)/src
	$(SMOKE)/venv/bin/python -m pip install --quiet "$$(ls $(SMOKE)/dist/stagehil-*.whl)[epics]"
	cd $(SMOKE)/work && $(SMOKE)/venv/bin/python $(CURDIR)/.ci/wheel_smoke.py $(CURDIR) $(SMOKE)/work

# The fast tier (under two minutes on two cores): every test that needs neither a daemon nor
# the session's freshly identified stage model (tests/conftest.py marks them by their fixtures).
# Four workers on two cores: much of the tier waits (serial timeouts, subprocesses starting).
# A module's tests go to one worker (loadscope), so its module fixtures are made once, not per
# worker: 204 s of CPU instead of 240.
check: $(STAMP)
	$(BIN)/python -m pytest -n 4 --dist loadscope -m "not model and not daemon and not slow"

bench: $(STAMP)
	$(BIN)/python bench/core.py --out bench/results/core.json
	$(BIN)/python bench/controllers.py --out bench/results/controllers.json

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
