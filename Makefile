# The only build entry. Every target does its own set-up from a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
M03    := $(VENV)/bin/m03
STAMP  := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
FMU_DIR := build/fmu
PYTEST_ARGS ?=

.PHONY: setup test-setup fmu demo-fmu shim native can-utils demo demo-plant report walk test test-all bench reliability clean

# The package and its dependencies. (--no-compile: no .pyc of every installed module up front —
# what is imported compiles on first use — which is ~10 s of a fresh machine's set-up here.)
setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --no-compile -e .
	touch $@

# ... and the test-only peers (MuJoCo, Pinocchio, libcosim, TMotorCANControl, pythonfmu...):
# the tests and benchmarks need them, the co-simulation does not.
test-setup: $(TEST_STAMP)

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	touch $@

# Generates C from the CasADi models and builds the FMI 2.0 and 3.0 Co-Simulation FMUs.
fmu: setup
	$(M03) build-fmu --out $(FMU_DIR)

# The one FMU the demo runs (build-fmu skips what is up to date, so `make fmu` adds the rest).
demo-fmu: setup
	$(M03) build-fmu --out $(FMU_DIR) --model m03 --fmi 3

# The bus's compiled per-frame code: the exact frame length (CRC-15, bit stuffing) in C, and the
# Cython-compiled bus model (can_emulator/compiled.py), next to their sources.
native: setup
	$(PY) -m can_emulator.native build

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
# bus, the controller (m03_ctrl) in its own process, fmpy stepping the FMU: the paper's squat-stand
# Case 3 (virtual leg, K_l = D_l = 2) with the 3 kg payload (m03_ctrl/experiments/squat.toml).
# --cpu auto: master and controller on one CPU (lockstep runs them in turn; see COSIM.md).
demo: demo-fmu native
	$(PY) -m m03_ctrl.experiments.run m03_ctrl/experiments/squat.toml --only case3_payload \
	    --flat --fmu $(FMU_DIR)/m03_fmi3.fmu --cpu auto --out results/demo

# Section 5 reproduced: the squat-stand experiments (4 cases x without/with the payload) and the
# walking experiments as sweeps on a Dask LocalCluster, then the reproduction report
# (results/report/report.md + figures).
report: fmu native
	$(M03) sweep m03_ctrl/experiments/squat.toml --out results/section5/squat
	$(M03) sweep m03_ctrl/experiments/walk.toml --out results/section5/walk
	$(M03) report results/section5 --out results/report

# The plant alone, open loop (setpoint trajectories straight into the FMU, no bus).
demo-plant: fmu
	$(M03) demo --fmu-dir $(FMU_DIR) --out results/demo-plant

test: test-setup fmu shim native can-utils
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

test-all: test-setup fmu shim native can-utils
	$(PY) -m pytest $(PYTEST_ARGS)

bench: test-setup fmu shim native
	@set -e; for b in tests/bench/bench_*.py; do echo "== $$b"; $(PY) $$b --fmu-dir $(FMU_DIR); done

# Reliability figures: a 1-hour simulated lockstep squat co-simulation with the master's and the
# controller's memory sampled (about an hour of wall time), then the fault campaign.
reliability: test-setup fmu native
	nice $(PY) tests/reliability/long_run.py --fmu-dir $(FMU_DIR) --out results/reliability
	nice $(PY) tests/reliability/fault_campaign.py --fmu-dir $(FMU_DIR) --out results/fault_campaign

clean:
	rm -rf build results

# Walking experiments (m03_ctrl/walking.py, m03_ctrl/README.md "Walking"): 20 steps forward at
# 0.15 m/s and 20 steps back-and-forth, each a run folder; the claims (steps from the FMU's
# contacts, COM velocity at the steps' ends, leg errors) and Figures 12-13 by m03_ctrl.walk_report.
.PHONY: walk
WALK_CTRL := {python} -m m03_ctrl --interface {interface} --channel {channel} --task walk \
    --steps 20 --velocity 0.15 --duration {duration} --log {log}
walk: fmu native
	$(M03) cosim --wiring can_emulator/wirings/m03.toml --fmu $(FMU_DIR)/m03_fmi3.fmu \
	    --duration 13 --out results/walk_forward --controller $(WALK_CTRL)
	$(M03) cosim --wiring can_emulator/wirings/m03.toml --fmu $(FMU_DIR)/m03_fmi3.fmu \
	    --duration 13 --out results/walk_back_and_forth --controller $(WALK_CTRL) --back-and-forth
	$(PY) -m m03_ctrl.walk_report results/walk_forward results/walk_back_and_forth \
	    > results/walk_claims.json
	@echo "walking claims: results/walk_claims.json"
