# The only build entry. Every target does its own set-up from a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
M03    := $(VENV)/bin/m03
STAMP  := $(VENV)/.installed
FMU_DIR := build/fmu
PYTEST_ARGS ?=

.PHONY: setup fmu shim can-utils demo demo-plant test test-all bench reliability clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

# Generates C from the CasADi models and builds the FMI 2.0 and 3.0 Co-Simulation FMUs.
fmu: setup
	$(M03) build-fmu --out $(FMU_DIR)

# The SocketCAN LD_PRELOAD library (can_emulator/socketcan_shim), built next to its source.
shim: setup
	$(PY) -m can_emulator.shim build

# can-utils (candump, cansend, cangen, canbusload) for the preload library's tests: installed when
# missing and this runs as root with apt-get; otherwise those tests skip, naming the reason.
can-utils:
	@command -v candump >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    (apt-get update -qq && apt-get install -y -qq can-utils >/dev/null) || \
	      echo "can-utils could not be installed: its tests will be skipped"; \
	  else echo "can-utils not installed (needs root + apt-get): its tests will be skipped"; fi; }

# The closed loop: the M03 FMU behind six emulated AK80-9s and the sensor nodes on the lockstep
# bus, the controller (m03_ctrl, squat-stand) in its own process, fmpy stepping the FMU.
demo: fmu
	$(M03) cosim --wiring can_emulator/wirings/m03.toml --fmu $(FMU_DIR)/m03_fmi3.fmu \
	    --duration 6 --out results/demo

# The plant alone, open loop (setpoint trajectories straight into the FMU, no bus).
demo-plant: fmu
	$(M03) demo --fmu-dir $(FMU_DIR) --out results/demo-plant

test: fmu shim can-utils
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

test-all: fmu shim can-utils
	$(PY) -m pytest $(PYTEST_ARGS)

bench: fmu shim
	@set -e; for b in tests/bench/bench_*.py; do echo "== $$b"; $(PY) $$b --fmu-dir $(FMU_DIR); done

# Reliability figures: a 1-hour simulated lockstep squat co-simulation with the master's and the
# controller's memory sampled (about an hour of wall time), then the fault campaign.
reliability: fmu
	nice $(PY) tests/reliability/long_run.py --fmu-dir $(FMU_DIR) --out results/reliability
	nice $(PY) tests/reliability/fault_campaign.py --fmu-dir $(FMU_DIR) --out results/fault_campaign

clean:
	rm -rf build results
