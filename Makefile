# Offline-RL homework kit. Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DATASET ?= offrl/pointmaze-medium-stitch-v0
SEEDS  ?= 0 1 2

NOTEBOOKS_ENV := PATH=$(CURDIR)/$(VENV)/bin:$$PATH

.PHONY: notebooks notebooks-release setup demo demo-all test datasets reference-curves finetune-curves finetune-checkpoint dynamics-study bench throughput clean release release-check student-zip grade reference-submission batch gradescope protect calibrate candidates selection q-peak constraints lint

setup: $(STAMP)

# torch first, the CPU build from PyTorch's CPU index, so that no dependency can pull a CUDA build (alone:
# its dependencies come with the kit's, from the default index); then the kit in editable mode.
# constraints.txt pins every installed package (`make constraints` rewrites it).
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt --no-deps torch==2.13.0 --extra-index-url $(TORCH_INDEX)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev,notebooks]"
	touch $(STAMP)

# The whole installed set, pinned: run after changing a dependency in pyproject.toml (and `make setup`).
constraints:
	{ echo '# Every package of the kit'\''s environment, pinned (make constraints writes this file; make setup uses it).'; \
	  $(PY) -m pip freeze --exclude-editable | sed 's/+cpu$$//'; } > constraints.txt

# ruff over the kit, the reference files, the tools and the tests; the generated stubs are checked by the tests.
lint: setup
	$(PY) -m ruff check .

demo: setup
	$(PY) -m offrl.demo --dataset $(DATASET) --out results/demo

# Every method of the kit on both embedded datasets, one seed each, and the table of their final scores.
DATASETS ?= offrl/pointmaze-medium-stitch-v0 offrl/pointmaze-medium-routes-v0
demo-all: setup
	$(PY) -m offrl.demo --algos all --datasets $(DATASETS) --out results/demo-all

# Test files spread over one pytest-xdist worker per core (TEST_JOBS=1: one after another), handed out in
# collection order (tests/conftest.py puts the longest first); a file's tests stay together, so its module
# fixtures are built once. (A third worker on 2 cores, to use the cores while the fresh install's test waits
# on the package indexes, made the whole run slower: 978 s against 916 s.)
TEST_JOBS ?= auto
test: setup
	$(PY) -m pytest --durations=15 $(if $(filter 1,$(TEST_JOBS)),,-n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder)

datasets: setup
	$(PY) datasets/make_pointmaze_stitch.py --out datasets
	$(PY) datasets/make_pointmaze_routes.py --out datasets
	$(PY) datasets/make_pointmaze_gap.py --out datasets

# Every method on both datasets over seeds 0 1 2 (exits 1 unless each dataset's claim holds on every seed);
# the curves become the reference curves that notebooks and `python -m offrl.compare` plot against
# (notebooks/reference_curves.json for the stitching maze, reference_curves_<dataset>.json for the others).
# REFERENCE_ALGOS="bcq mopo combo": those methods only, their curves replacing theirs in the reference files.
REFERENCE_ALGOS ?= all
reference-curves: setup
	$(PY) -m offrl.demo --algos $(REFERENCE_ALGOS) --datasets $(DATASETS) --out results/reference --seeds $(SEEDS) --save-reference

# IQL, CQL and AWAC pre-trained offline, then fine-tuned online, on the gap and routes datasets over SEEDS
# (IQL also from scratch on the gap); exits 1 unless fine-tuning beats offline and scratch IQL on every seed.
# Writes notebooks/reference_finetune.json, which notebook 6 and the handout's section 11 read.
finetune-curves: setup
	$(PY) -m offrl.finetune_demo --seeds $(SEEDS) --out results/finetune-reference --save-reference

# The offline IQL run that notebook 6 and part 11 fine-tune (seed 0 on the gap dataset), shipped beside the
# data: its config, networks and curve, without its rollouts.
GAP_CHECKPOINT := datasets/offrl/pointmaze-medium-gap-v0/iql-offline
finetune-checkpoint: setup
	$(PY) -m offrl.train --algo iql --dataset offrl/pointmaze-medium-gap-v0 --seed 0 --threads 1 --out $(GAP_CHECKPOINT) --no-progress
	rm -f $(GAP_CHECKPOINT)/rollouts.npz

# The student files in assignment/ are generated from solutions/ (the single source).
release: setup
	$(PY) tools/release.py release --hints $(or $(HINTS),full)

# Fails when the committed stubs differ from what `make release` writes or a solution line leaks.
release-check: setup
	$(PY) tools/release.py check --hints $(or $(HINTS),full)

student-zip: setup
	$(NOTEBOOKS_ENV) $(PY) tools/release.py zip --hints $(or $(HINTS),full) --zip dist/student-release.zip

# Grading. SUBMISSION is a folder or zip holding filtered_bc.py, awr.py and iql.py.
# `make grade` alone grades the reference: its files and the source notebooks (part 6), copied together
REFERENCE_SUBMISSION ?= results/reference-submission
SUBMISSION ?= $(REFERENCE_SUBMISSION)
RESULTS ?= results/results.json
SUBMISSIONS ?= submissions
JOBS ?= 2
BENCH_BATCH ?= 20
grade: setup $(if $(filter $(REFERENCE_SUBMISSION),$(SUBMISSION)),reference-submission)
	$(PY) -m autograder grade $(SUBMISSION) --out $(RESULTS)

reference-submission:
	rm -rf $(REFERENCE_SUBMISSION) && mkdir -p $(REFERENCE_SUBMISSION)
	cp solutions/*.py notebooks/source/offrl/*.ipynb $(REFERENCE_SUBMISSION)/

batch: setup
	$(PY) -m autograder batch $(SUBMISSIONS) --jobs $(JOBS) --out results/gradebook.csv

gradescope: setup
	$(PY) -m autograder gradescope --out dist/gradescope-autograder.zip

# As root, on a machine that grades without bubblewrap (a container): the kit's files closed to the children's
# uids, which the grader proves before it grades. It changes this checkout's permissions (root's alone).
protect: setup
	$(PY) -m autograder protect

# The dynamics ensemble on each maze dataset over seeds 0-2 and its uncertainty against the simulator's
# one-step error per cell (notebooks/reference_dynamics.json, read by the README's generated table).
dynamics-study: setup
	$(PY) -m offrl.dynamics --study --seeds 0 1 2 --save-reference

# The learning checks' thresholds (4a-4c, 10d, 11e) from the reference over seeds 0-9, its pass rate on seeds 10-19
# (writes autograder/thresholds.json; `$(PY) -m autograder calibrate --parts 10d` redoes one).
calibrate: setup
	$(PY) -m autograder calibrate

# Offline selection (HOMEWORK.md section 10, notebook 5). candidates: the public set of the full routes and the
# grader's hidden one (about 9 minutes); selection: every criterion of the public set, FQE with the reference
# (about 3 minutes; candidates/criteria.json); q-peak: CQL's Q-peak study (about 25 minutes;
# notebooks/cql_q_peak.json).
candidates: setup
	$(PY) tools/make_candidates.py
	$(PY) tools/make_candidates.py --hidden

selection: setup
	$(PY) -m offrl.selection --out datasets/offrl/pointmaze-medium-routes-v0/candidates/criteria.json

q-peak: setup
	$(PY) tools/cql_q_peak.py

# nbgrader: the student notebooks (no solutions, no hidden tests) in notebooks/release/offrl/.
notebooks-release: setup
	cd notebooks && $(NOTEBOOKS_ENV) nbgrader generate_assignment offrl --force

# Run every source notebook top to bottom with the reference files (full mode; OFFRL_QUICK=1 for CI's
# quick mode) into results/notebooks/ (or NOTEBOOKS_OUT), figures included. After execution, each cell's
# stream outputs are merged and a progress bar keeps only its last state (nbconvert's coalescer, as Jupyter
# shows them).
NOTEBOOKS_OUT ?= results/notebooks
notebooks: setup
	rm -rf $(NOTEBOOKS_OUT) && mkdir -p $(NOTEBOOKS_OUT) && cp notebooks/source/offrl/*.ipynb $(NOTEBOOKS_OUT)/
	cd $(NOTEBOOKS_OUT) && $(NOTEBOOKS_ENV) OFFRL_IMPL=$(CURDIR)/solutions jupyter nbconvert --execute --to notebook \
		--inplace --ExecutePreprocessor.timeout=3600 \
		--NotebookExporter.preprocessors='["nbconvert.preprocessors.CoalesceStreamsPreprocessor"]' *.ipynb

# Every method's steps/s at the kit's size on one thread, idle: the handout's run-times table (`make release`).
throughput: setup
	$(PY) -m offrl.bench --hidden 128 --threads 1 --load 0 --out benchmarks/throughput.json

bench: setup
	$(PY) -m offrl.bench
	$(PY) tools/iql_versus_corl.py
	$(PY) -m autograder.bench --batch $(BENCH_BATCH)

clean:
	rm -rf results dist build
