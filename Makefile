# Offline-RL homework kit. Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DATASET ?= pointmaze-medium-stitch-v0
SEEDS  ?= 0 1 2

.PHONY: setup demo test datasets check-seeds bench clean

setup: $(STAMP)

# torch first, pinned, so that no dependency can pull a CUDA build; then the kit in editable mode.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: setup
	$(PY) -m offrl.demo --dataset $(DATASET) --out results/demo

test: setup
	$(PY) -m pytest

datasets: setup
	$(PY) datasets/make_pointmaze_stitch.py --out datasets

# The demo's claim over several seeds (outside the test suite): results/seeds/summary.json
check-seeds: setup
	$(PY) -m offrl.demo --dataset $(DATASET) --out results/seeds --seeds $(SEEDS) --no-plots

bench: setup
	$(PY) -m offrl.bench

clean:
	rm -rf results dist build
