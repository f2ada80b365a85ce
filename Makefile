# The two commands: `make demo` and `make test`. Both set up .venv from nothing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: demo test test-fast lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The install compiles the MuJoCo plugin library (twin/physics/native/, scikit-build-core + CMake): a
# change to its sources rebuilds it.
NATIVE_SOURCES := $(wildcard twin/physics/native/*.cc twin/physics/native/*.h) twin/physics/native/CMakeLists.txt

$(VENV)/.installed: $(BIN)/python pyproject.toml $(NATIVE_SOURCES)
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: $(BIN)/python pyproject.toml $(NATIVE_SOURCES)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/twin run scenarios/paper_curve_1obs.toml --out runs/paper_curve_1obs

# Every test: the quick ones on both cores (pytest-xdist), then the slow ones (full closed loops,
# studies, Ray, memory over many runs) one at a time, as they measure or spread work themselves.
test: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -m "not slow" -n 2
	$(BIN)/python -m pytest -q -m slow

# The quick loop: every test not marked slow, on both cores: under 3 minutes here.
test-fast: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -m "not slow" -n 2

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The performance figures of the README, each side by side with its reference in one process:
# NMPC solvers, physics paths, closed-loop real-time factors, Table 2's wall time, Nc = 1/5/25,
# memory over many runs, the learning environment's steps/s beside twin run; each run's wall time
# over its physics and solves, the camera's frame, the physics step's fidelity at coarser steps,
# how cost grows with the work, and studies on 1 and 2 workers and on Ray.
bench: $(VENV)/.installed
	$(BIN)/python bench/bench_nmpc.py
	$(BIN)/python bench/bench_physics.py
	$(BIN)/python bench/bench_physics.py --integrator rk4
	$(BIN)/python bench/bench_sensors.py
	$(BIN)/python bench/bench_sensors.py --solver ipopt
	$(BIN)/python bench/bench_realistic.py
	$(BIN)/python bench/bench_loop.py
	$(BIN)/python bench/bench_recording.py
	$(BIN)/python bench/bench_memory.py
	$(BIN)/python bench/bench_env.py
	$(BIN)/python bench/bench_limit.py
	$(BIN)/python bench/bench_camera.py
	$(BIN)/python bench/bench_camera.py --setup 5
	$(BIN)/python bench/bench_timestep.py
	$(BIN)/python bench/bench_scaling.py
	$(BIN)/python bench/bench_study_scaling.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
