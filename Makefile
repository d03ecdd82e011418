# Offline-RL homework kit. Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DATASET ?= offrl/pointmaze-medium-stitch-v0
SEEDS  ?= 0 1 2

NOTEBOOKS_ENV := PATH=$(CURDIR)/$(VENV)/bin:$$PATH

.PHONY: test-quick help notebooks notebooks-release setup demo demo-all test datasets hopper-datasets hopper-curves reference-curves finetune-curves finetune-checkpoint dynamics-study bench bench-quick throughput clean release release-check student-zip grade reference-submission batch gradescope protect calibrate candidates selection q-peak constraints lint

## Create .venv and install the CPU torch and the kit, every package pinned by constraints.txt.
setup: $(STAMP)

## This list: each target and what it does (`make TARGET VARIABLE=value`).
help:
	@awk '/^## /{doc = substr($$0, 4); next} /^[a-z][a-z0-9_-]*:([^=]|$$)/ && doc {sub(/:.*/, ""); \
	  printf "  %-20s %s\n", $$0, doc; doc = ""}' $(firstword $(MAKEFILE_LIST))

# torch first, the CPU build from PyTorch's CPU index, so that no dependency can pull a CUDA build (alone:
# its dependencies come with the kit's, from the default index); then the kit in editable mode.
# constraints.txt pins every installed package (`make constraints` rewrites it).
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -c constraints.txt --no-deps torch==2.13.0 --extra-index-url $(TORCH_INDEX)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev,notebooks,cluster]"
	touch $(STAMP)

## Rewrite constraints.txt from the installed set (after a dependency changes in pyproject.toml).
# The whole installed set, pinned: run after changing a dependency in pyproject.toml (and `make setup`).
constraints:
	{ echo '# Every package of the kit'\''s environment, pinned (make constraints writes this file; make setup uses it).'; \
	  $(PY) -m pip freeze --exclude-editable | sed 's/+cpu$$//'; } > constraints.txt

## ruff over the kit, the reference files, the tools and the tests.
# ruff over the kit, the reference files, the tools and the tests; the generated stubs are checked by the tests.
lint: setup
	$(PY) -m ruff check .

## BC, filtered BC, AWR and IQL on the stitching maze into results/demo/ (exits 1 unless IQL wins).
demo: setup
	$(PY) -m offrl.demo --dataset $(DATASET) --out results/demo

## Every method on both embedded datasets, one seed, into results/demo-all/.
# Every method of the kit on both embedded datasets, one seed each, and the table of their final scores.
DATASETS ?= offrl/pointmaze-medium-stitch-v0 offrl/pointmaze-medium-routes-v0
demo-all: setup
	$(PY) -m offrl.demo --algos all --datasets $(DATASETS) --out results/demo-all

## Every test, over one pytest-xdist worker per core.
# Test files spread over one pytest-xdist worker per core (TEST_JOBS=1: one after another), handed out in
# collection order (tests/conftest.py puts the longest first); a file's tests stay together, so its module
# fixtures are built once. (A third worker on 2 cores, to use the cores while the fresh install's test waits
# on the package indexes, made the whole run slower: `time make test TEST_JOBS=3` against `time make test`.)
TEST_JOBS ?= auto
TEST_WORKERS = $(if $(filter 1,$(TEST_JOBS)),,-n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder)
test: setup
	$(PY) -m pytest --durations=15 $(TEST_WORKERS)

## The edit loop: every test but those marked slow (training, whole gradings, installs, notebooks).
test-quick: setup
	$(PY) -m pytest -m "not slow" --durations=10 $(TEST_WORKERS)

## Regenerate the embedded datasets from datasets/make_*.py.
datasets: setup
	$(PY) datasets/make_pointmaze_stitch.py --out datasets
	$(PY) datasets/make_pointmaze_routes.py --out datasets
	$(PY) datasets/make_pointmaze_gap.py --out datasets

## Hopper-v5's medium and medium-replay datasets, from the kit's online agent (AWAC from scratch).
# Trains AWAC from scratch on Hopper-v5 in the online loop (results/hopper-agent/: snapshots, buffer), then
# writes offrl/hopper-medium-v0 and offrl/hopper-medium-replay-v0 with their reference scores and summaries.
hopper-datasets: setup
	$(PY) datasets/make_hopper.py train --out results/hopper-agent
	$(PY) datasets/make_hopper.py datasets --run results/hopper-agent --out datasets

## BC, filtered BC, AWR, IQL and CQL on the Hopper datasets over SEEDS: their reference curves.
# The five methods on both Hopper datasets (notebooks/reference_curves_hopper-*.json), the table beside
# CORL's D4RL scores in the README (`make release` rewrites it).
HOPPER_DATASETS ?= offrl/hopper-medium-v0 offrl/hopper-medium-replay-v0
hopper-curves: setup
	$(PY) -m offrl.demo --algos cql iql awr filtered_bc bc --datasets $(HOPPER_DATASETS) --out results/hopper-reference --seeds $(SEEDS) --eval-episodes 10 --save-reference

## Every method on both datasets over SEEDS: the reference curves the notebooks plot against.
# Every method on both datasets over seeds 0 1 2 (exits 1 unless each dataset's claim holds on every seed);
# the curves become the reference curves that notebooks and `python -m offrl.compare` plot against
# (notebooks/reference_curves.json for the stitching maze, reference_curves_<dataset>.json for the others).
# REFERENCE_ALGOS="bcq mopo combo": those methods only, their curves replacing theirs in the reference files.
REFERENCE_ALGOS ?= all
reference-curves: setup
	$(PY) -m offrl.demo --algos $(REFERENCE_ALGOS) --datasets $(DATASETS) --out results/reference --seeds $(SEEDS) --save-reference

## IQL, CQL and AWAC fine-tuned online after offline training: notebooks/reference_finetune.json.
# IQL, CQL and AWAC pre-trained offline, then fine-tuned online, on the gap and routes datasets over SEEDS
# (IQL also from scratch on the gap); exits 1 unless fine-tuning beats offline and scratch IQL on every seed.
# Writes notebooks/reference_finetune.json, which notebook 6 and the handout's section 11 read.
finetune-curves: setup
	$(PY) -m offrl.finetune_demo --seeds $(SEEDS) --out results/finetune-reference --save-reference

## The offline IQL run shipped beside the gap dataset (notebook 6 and part 11 start from it).
# The offline IQL run that notebook 6 and part 11 fine-tune (seed 0 on the gap dataset), shipped beside the
# data: its config, networks and curve, without its rollouts.
GAP_CHECKPOINT := datasets/offrl/pointmaze-medium-gap-v0/iql-offline
finetune-checkpoint: setup
	$(PY) -m offrl.train --algo iql --dataset offrl/pointmaze-medium-gap-v0 --seed 0 --threads 1 --out $(GAP_CHECKPOINT) --no-progress
	rm -f $(GAP_CHECKPOINT)/rollouts.npz

## The student files in assignment/ and the handout's tables, from solutions/ (HINTS=minimal).
# The student files in assignment/ are generated from solutions/ (the single source).
release: setup
	$(PY) tools/release.py release --hints $(or $(HINTS),full)

## Fail on drift between solutions/ and assignment/, a stale table or a leaked solution line.
# Fails when the committed stubs differ from what `make release` writes or a solution line leaks.
release-check: setup
	$(PY) tools/release.py check --hints $(or $(HINTS),full)

## dist/student-release.zip: infrastructure, stubs, public tests, handout, dataset (HINTS= too).
student-zip: setup
	$(NOTEBOOKS_ENV) $(PY) tools/release.py zip --hints $(or $(HINTS),full) --zip dist/student-release.zip

# Grading. SUBMISSION is a folder or zip holding filtered_bc.py, awr.py and iql.py.
# `make grade` alone grades the reference: its files and the source notebooks (part 6), copied together
REFERENCE_SUBMISSION ?= results/reference-submission
SUBMISSION ?= $(REFERENCE_SUBMISSION)
RESULTS ?= results/results.json
SUBMISSIONS ?= submissions
JOBS ?= 2
## Grade SUBMISSION (a folder or zip; alone: the reference) into RESULTS.
grade: setup $(if $(filter $(REFERENCE_SUBMISSION),$(SUBMISSION)),reference-submission)
	$(PY) -m autograder grade $(SUBMISSION) --out $(RESULTS)

## results/reference-submission/: the reference files and the source notebooks, as a submission.
reference-submission:
	rm -rf $(REFERENCE_SUBMISSION) && mkdir -p $(REFERENCE_SUBMISSION)
	cp solutions/*.py notebooks/source/offrl/*.ipynb $(REFERENCE_SUBMISSION)/

## Grade every submission in SUBMISSIONS, JOBS at a time, into results/gradebook.csv.
batch: setup
	$(PY) -m autograder batch $(SUBMISSIONS) --jobs $(JOBS) --out results/gradebook.csv

## dist/gradescope-autograder.zip (setup.sh, run_autograder, the hidden tests).
gradescope: setup
	$(PY) -m autograder gradescope --out dist/gradescope-autograder.zip

## As root, close the kit's files to the graded children (to grade without bubblewrap).
# As root, on a machine that grades without bubblewrap (a container): the kit's files closed to the children's
# uids, which the grader proves before it grades. It changes this checkout's permissions (root's alone).
protect: setup
	$(PY) -m autograder protect

## The dynamics ensemble's errors against the simulator: notebooks/reference_dynamics.json.
# The dynamics ensemble on each maze dataset over seeds 0-2 and its uncertainty against the simulator's
# one-step error per cell (notebooks/reference_dynamics.json, read by the README's generated table).
dynamics-study: setup
	$(PY) -m offrl.dynamics --study --seeds 0 1 2 --save-reference

## The learning checks' thresholds from the reference: autograder/thresholds.json.
# The learning checks' thresholds (4a-4c, 10d, 11e) from the reference over seeds 0-9, its pass rate on seeds 10-19
# (writes autograder/thresholds.json; `$(PY) -m autograder calibrate --parts 10d` redoes one).
calibrate: setup
	$(PY) -m autograder calibrate

# Offline selection (HOMEWORK.md section 10, notebook 5). candidates: the public set of the full routes and the
# grader's hidden one; selection: every criterion of the public set, FQE with the reference
# (candidates/criteria.json); q-peak: CQL's Q-peak study (notebooks/cql_q_peak.json).
## Section 10's candidate policies: the public set and the grader's hidden one.
candidates: setup
	$(PY) tools/make_candidates.py
	$(PY) tools/make_candidates.py --hidden

## Every offline criterion on the public candidates: candidates/criteria.json.
selection: setup
	$(PY) -m offrl.selection --out datasets/offrl/pointmaze-medium-routes-v0/candidates/criteria.json

## CQL's Q-peak study: notebooks/cql_q_peak.json.
q-peak: setup
	$(PY) tools/cql_q_peak.py

## nbgrader's student notebooks (no solutions, no hidden tests) in notebooks/release/offrl/.
# nbgrader: the student notebooks (no solutions, no hidden tests) in notebooks/release/offrl/.
notebooks-release: setup
	cd notebooks && $(NOTEBOOKS_ENV) nbgrader generate_assignment offrl --force

## Run the source notebooks (NOTEBOOKS: some by name) with the reference files into NOTEBOOKS_OUT.
# Run the source notebooks top to bottom with the reference files (full mode; OFFRL_QUICK=1 for CI's quick
# mode) into results/notebooks/ (or NOTEBOOKS_OUT), figures included: every one, or those NOTEBOOKS names
# (`make notebooks NOTEBOOKS="02_stitching.ipynb 03_knobs.ipynb"`). After execution, each cell's stream outputs
# are merged and a progress bar keeps only its last state (nbconvert's coalescer, as Jupyter shows them).
NOTEBOOKS_OUT ?= results/notebooks
NOTEBOOKS ?= $(sort $(notdir $(wildcard notebooks/source/offrl/*.ipynb)))
notebooks: setup
	rm -rf $(NOTEBOOKS_OUT) && mkdir -p $(NOTEBOOKS_OUT) && \
		cp $(addprefix notebooks/source/offrl/,$(NOTEBOOKS)) $(NOTEBOOKS_OUT)/
	cd $(NOTEBOOKS_OUT) && $(NOTEBOOKS_ENV) OFFRL_IMPL=$(CURDIR)/solutions jupyter nbconvert --execute --to notebook \
		--inplace --ExecutePreprocessor.timeout=3600 \
		--NotebookExporter.preprocessors='["nbconvert.preprocessors.CoalesceStreamsPreprocessor"]' $(NOTEBOOKS)

## Every method's steps/s on one thread: benchmarks/throughput.json, the handout's run-times table.
# Every method's steps/s at the kit's size on one thread, idle: the handout's run-times table (`make release`).
throughput: setup
	$(PY) -m offrl.bench --hidden 128 --threads 1 --load 0 --workers --out benchmarks/throughput.json

## Training, evaluation and grading speed, and BENCH_COMMANDS' wall times: docs/benchmarks.md.
# Every method's steps/s (2x128 and 2x256, 1 and 2 torch threads, idle and while 2 processes keep the cores busy),
# the most steps/s one core's matrix products allow IQL, one evaluation, IQL in 1 to 4 processes at once, the
# kit's IQL update against a CORL-shaped one, full gradings of the reference and the stubs, a class of
# BENCH_BATCH, and the wall time of `make` of each of BENCH_COMMANDS (`make bench BENCH_COMMANDS="demo grade
# notebooks test"`). The page is stamped with the date, the CPU and its thread count; the JSON behind it stays
# in results/ (bench.json, iql_versus_corl.json, grading_bench.json).
BENCH_BATCH ?= 20
BENCH_COMMANDS ?= demo grade
BENCH_PAGE ?= docs/benchmarks.md
BENCH_ARGS ?=
CORL_ARGS ?=
bench: setup
	$(PY) -m offrl.bench $(BENCH_ARGS)
	$(PY) tools/iql_versus_corl.py $(CORL_ARGS)
	$(PY) -m autograder.bench --batch $(BENCH_BATCH) $(foreach c,$(BENCH_COMMANDS),--time "make $(c)") --page $(BENCH_PAGE)

## The same page from a shorter run: one network size, short timings, no class, no timed commands.
bench-quick:
	$(MAKE) bench BENCH_ARGS="--steps 200 --hidden 128 --workers 1 2 3 --worker-seconds 5" \
	  CORL_ARGS="--hidden 128 --rounds 3" BENCH_BATCH=0 BENCH_COMMANDS=

## Remove results/, dist/ and build/.
clean:
	rm -rf results dist build
