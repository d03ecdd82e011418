# Offline-RL homework kit. Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DATASET ?= pointmaze-medium-stitch-v0
SEEDS  ?= 0 1 2

.PHONY: setup demo test datasets reference-curves bench clean release release-check student-zip grade batch gradescope calibrate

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

# The demo over seeds 0 1 2 (exits 1 unless the claim holds on every seed); its curves become the
# reference curves that notebooks and `python -m offrl.compare` plot against.
reference-curves: setup
	$(PY) -m offrl.demo --dataset $(DATASET) --out results/reference --seeds $(SEEDS)
	cp results/reference/curves.json notebooks/reference_curves.json

# The student files in assignment/ are generated from solutions/ (the single source).
release: setup
	$(PY) tools/release.py release

# Fails when the committed stubs differ from what `make release` writes or a solution line leaks.
release-check: setup
	$(PY) tools/release.py check

student-zip: setup
	$(PY) tools/release.py zip --zip dist/student-release.zip

# Grading. SUBMISSION is a folder or zip holding filtered_bc.py, awr.py and iql.py.
SUBMISSION ?= solutions
RESULTS ?= results/results.json
SUBMISSIONS ?= submissions
JOBS ?= 2
grade: setup
	$(PY) -m autograder grade $(SUBMISSION) --out $(RESULTS)

batch: setup
	$(PY) -m autograder batch $(SUBMISSIONS) --jobs $(JOBS) --out results/gradebook.csv

gradescope: setup
	$(PY) -m autograder gradescope --out dist/gradescope-autograder.zip

# Part 4's thresholds from the reference over seeds 0 1 2 (writes autograder/thresholds.json).
calibrate: setup
	$(PY) -m autograder calibrate --seeds $(SEEDS)

bench: setup
	$(PY) -m offrl.bench
	$(PY) -m autograder.bench

clean:
	rm -rf results dist build
