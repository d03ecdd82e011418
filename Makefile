# Offline-RL homework kit. Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DATASET ?= offrl/pointmaze-medium-stitch-v0
SEEDS  ?= 0 1 2

NOTEBOOKS_ENV := PATH=$(CURDIR)/$(VENV)/bin:$$PATH

.PHONY: notebooks notebooks-release setup demo test datasets reference-curves bench clean release release-check student-zip grade batch gradescope calibrate

setup: $(STAMP)

# torch first, pinned, so that no dependency can pull a CUDA build; then the kit in editable mode.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev,notebooks]"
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
	$(NOTEBOOKS_ENV) $(PY) tools/release.py zip --zip dist/student-release.zip

# Grading. SUBMISSION is a folder or zip holding filtered_bc.py, awr.py and iql.py.
SUBMISSION ?= solutions
RESULTS ?= results/results.json
SUBMISSIONS ?= submissions
JOBS ?= 2
BENCH_BATCH ?= 20
grade: setup
	$(PY) -m autograder grade $(SUBMISSION) --out $(RESULTS)

batch: setup
	$(PY) -m autograder batch $(SUBMISSIONS) --jobs $(JOBS) --out results/gradebook.csv

gradescope: setup
	$(PY) -m autograder gradescope --out dist/gradescope-autograder.zip

# Part 4's thresholds from the reference over seeds 0-9, its pass rate on seeds 10-19 (writes autograder/thresholds.json).
calibrate: setup
	$(PY) -m autograder calibrate

# nbgrader: the student notebooks (no solutions, no hidden tests) in notebooks/release/offrl/.
notebooks-release: setup
	cd notebooks && $(NOTEBOOKS_ENV) nbgrader generate_assignment offrl --force

# Run every source notebook top to bottom with the reference files (full mode; OFFRL_QUICK=1 for CI's
# quick mode) into results/notebooks/, figures included.
notebooks: setup
	rm -rf results/notebooks && mkdir -p results/notebooks && cp notebooks/source/offrl/*.ipynb results/notebooks/
	cd results/notebooks && $(NOTEBOOKS_ENV) OFFRL_IMPL=$(CURDIR)/solutions jupyter nbconvert --execute --to notebook \
		--inplace --ExecutePreprocessor.timeout=3600 *.ipynb

bench: setup
	$(PY) -m offrl.bench
	$(PY) -m autograder.bench --batch $(BENCH_BATCH)

clean:
	rm -rf results dist build
