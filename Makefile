# The two set-up commands of README.md: `make demo` and `make test`.
# Each creates the virtual environment it needs from pyproject.toml.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo lint test bench clean

# setup.py builds the maze simulator's C loop: editing it must reinstall.
$(VENV)/.installed: pyproject.toml setup.py sim_fallback/maze/_plainstep.c
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	$(PY) -m evohil demo $(DEMO_ARGS)

# ruff with the rules of pyproject.toml's [tool.ruff]
lint: $(VENV)/.installed
	$(PY) -m ruff check .

# Two pytest-xdist workers, one per core of the machines we test on; PYTEST_WORKERS=0 runs in one process.
PYTEST_WORKERS ?= 2

test: $(VENV)/.installed
	$(PY) -m pytest -n $(PYTEST_WORKERS) $(PYTEST_ARGS)

bench: $(VENV)/.installed
	$(PY) -m pip install --quiet -e '.[test,bench]'
	mkdir -p out
	$(PY) bench/sim_trial.py --json out/sim_trial.json
	$(PY) bench/api_roundtrip.py --json out/api_roundtrip.json
	$(PY) bench/robot_path_before_after.py --before 62277aa --json out/robot_path_before_after.json
	$(PY) bench/big_run_lease_latency.py --json out/big_run_lease_latency.json
	$(PY) bench/api_fuzz.py --json out/api_fuzz.json
	$(PY) bench/surrogate_predict.py --json out/surrogate_predict.json
	$(PY) bench/surrogate.py --json out/surrogate.json --plot docs/surrogate.png
	$(PY) bench/cmaes_server.py --json out/cmaes_server.json
	$(PY) bench/asguard_trial.py --json out/asguard_trial.json
	$(PY) bench/asguard_can_link.py --json out/asguard_can_link.json
	$(PY) bench/asguard_surrogate.py --seeds 10 --first-seed 21 --budget 200 --json out/asguard_surrogate.json --plot docs/asguard_surrogate.png
	$(PY) bench/asguard_gaits.py --json out/asguard_gaits.json --plot docs/asguard_gaits.png
	$(PY) bench/biped.py --json out/biped.json --plot docs/biped.png
	$(PY) bench/steady_state_server.py --json out/steady_state_server.json
	$(PY) bench/noise.py --seeds 20 --budgets 100 200 400 --drift-seeds 20 --drift-variant smoothed_race_lwr --json out/noise.json --plot docs/noise.png

clean:
	rm -rf $(VENV) *.egg-info out
