# make test   creates .venv, installs the package with its test and torch extras, runs pytest
# make test-fast  the same without the slow tests (training subprocesses, TPU compile): the edit loop
# make train  trains DRS-VPT on the embedded synthetic scenes (configs/mix.py:synthetic, ~20 min)
# make train-long  the same task for up to 2 hours (configs/mix.py:synthetic_long), resumable
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# torch 2.13.0 (CPU build) lies on this kind of machine's disk; installing it first keeps the
# torch extra from pulling a multi-GB CUDA build.
TORCH ?= torch==2.13.0

.PHONY: install test test-fast train train-long demo demo-features bench device-check clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[test,torch,data]"
	touch $(STAMP)

# pytest exits 5 when it collects no tests; that is not a failure of the suite.
test: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m pytest -n 2 --dist worksteal --durations=25 tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest: no tests collected"; exit 0; fi; exit $$rc

test-fast: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m pytest -n 2 --dist worksteal -m "not slow" tests

train: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m drs_vpt_jax.train --config configs/mix.py:synthetic \
	    --workdir out/train_synthetic

# About 1 h 40 min on 2 CPU cores (the last 1,500 steps with near starts) and a 20-minute head
# refit (configs/mix.py:synthetic_long); rerun in the same workdir to resume. In the background: nohup make train-long > out/train_long.log 2>&1 &
train-long: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m drs_vpt_jax.train --config configs/mix.py:synthetic_long \
	    --workdir out/train_long

# A rig of rendered streets calibrated by the classical mode and its self-check (out/demo).
demo: $(STAMP)
	$(PY) -m drs_vpt_jax.calib.demo --out out/demo

# The feature-metric refinement on a synthetic feature pyramid (out/align_demo).
demo-features: $(STAMP)
	$(PY) -m drs_vpt_jax.align.demo --out=out/align_demo

# benchmarks/device_learn.sh's dry run on CPU, on the GPU image's package set (out/device_check).
device-check: $(STAMP)
	bash benchmarks/device_check.sh

bench: $(STAMP)
	$(PY) benchmarks/align.py

clean:
	rm -rf $(VENV) out .pytest_cache
