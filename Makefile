# bop_oneviewall: set-up, tests, evaluation, demo, benchmarks.
# All targets use the project's virtual environment (.venv), made by `make setup`.
SHELL := /bin/bash
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PYTHON := $(BIN)/python
CLI := $(BIN)/bop-oneviewall

DATASET ?= lmo
SPLIT ?= test
BOP_PATH ?= $(if $(wildcard ../shared/data/bop/$(DATASET)),../shared/data/bop,$(HOME)/bop_datasets)
# detections: the BOP default CNOS file under $(BOP_PATH)/detections/ (cnos-fastsam_<dataset>-<split>_<id>.json);
# the simulated CNOS file of ../shared for its LM-O split
DETECTIONS ?= $(firstword $(wildcard ../shared/data/bop/detections/sim-cnos_$(DATASET)-$(SPLIT).json) $(wildcard $(BOP_PATH)/detections/cnos-fastsam_$(DATASET)-$(SPLIT)*.json) $(BOP_PATH)/detections/cnos-fastsam_$(DATASET)-$(SPLIT).json)
# references: the real LINEMOD single frames when they are at hand for LINEMOD datasets, else 'auto'
# (the most visible instance of each object in train / train_pbr / val, never an evaluated image)
LINEMOD_REFS := ../shared/data/references/linemod_real
REFERENCES ?= $(if $(and $(filter lm lmo,$(DATASET)),$(wildcard $(LINEMOD_REFS))),$(LINEMOD_REFS),auto)
MODE ?= standard
METHOD ?= oneviewall
OUT ?= results/$(DATASET)
RESULTS ?=
PYTEST_ARGS ?=

.PHONY: setup test test-fast eval eval-all demo regress bench bench-speed bench-eval bench-render bench-gpu bench-scale mini clean help \
        results scorer-agreement bench-eval-scaling

help:
	@echo "make setup            virtual env + torch 2.13.0 (pip's default wheel for this platform) + this package [test,ray]"
	@echo "make test-fast        the fast lane while developing: every test not marked slow (under a minute)"
	@echo "make test             the full suite (what CI runs), then the float-sensitive tests on other kernels"
	@echo "make eval DATASET=lmo run the method on a BOP dataset and score it (RESULTS=FILE.csv: score that CSV only)"
	@echo "make eval-all         run and score every dataset under BOP_PATH (DATASETS=lmo,tless,... or bop19) -> OUT_ALL/"
	@echo "                      eval_all.md (AR, VSD, MSSD, MSPD, ADD(-S), time/image, BOP19 average) + submission/ CSVs"
	@echo "make demo             generate the mini-split, run + eval on it (no downloads)"
	@echo "make regress          regression check of AR against results/regression_baseline.json"
	@echo "make bench            per-detection latency of the three modes, top-K batching, inference mode vs no_grad"
	@echo "make bench-speed      time per image / detection and CPU time per detection: main against this tree, side by side"
	@echo "make bench-eval       BOP19 scoring speed on the LM-O dev split (beside the official toolkit in"
	@echo "                      \$$BOP_TOOLKIT_DIR when set: interleaved runs, the ratio)"
	@echo "make bench-render     renderer speed (640x480 LM-O models)"
	@echo "make bench-gpu        learned pipeline latency / peak memory on CUDA (N = 14, 78, 240)"
	@echo "make bench-scale      images/s of the run: 1 vs 2 workers, Ray vs local, default vs --threads 1, idle and loaded"
	@echo "make results          regenerate every table and figure the README quotes (clean commit; STEPS=..., ALLOW_DIRTY=1)"
	@echo "                      (make eval ... WORKERS=N ENGINE=local|ray ADDRESS=host:port THREADS=N)"

$(PYTHON):
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null

setup: $(PYTHON)
	$(BIN)/pip install "torch==2.13.0"
	$(BIN)/pip install -e ".[test,ray]"
	@echo "setup done: activate with 'source $(VENV)/bin/activate'"

# The float-sensitive tests run a second time on other kernel paths than the machine's best (torch's
# generic CPU kernels, numpy without its AVX2 / AVX-512 dispatch on x86-64): a test that holds only on
# one CPU's vector path fails here, not on a user's machine.
OTHER_KERNELS := ATEN_CPU_CAPABILITY=default $(if $(filter x86_64,$(shell uname -m)),NPY_DISABLE_CPU_FEATURES="AVX512F AVX512_SKX X86_V4 AVX2 FMA3 X86_V3",)
test:
	$(PYTHON) -m pytest -q $(PYTEST_ARGS)
	$(OTHER_KERNELS) $(PYTHON) -m pytest -q -m float_sensitive -p no:cacheprovider $(PYTEST_ARGS)

# the fast lane while developing: the tests not marked slow (end-to-end runs, spawned processes, the
# official toolkit, the Ray cluster, the soak test stay in make test)
test-fast:
	$(PYTHON) -m pytest -q -m "not slow" -p no:cacheprovider $(PYTEST_ARGS)

eval:
	@$(PYTHON) -m bop_toolkit_adapter.eval.driver --dataset $(DATASET) --split $(SPLIT) \
	  --bop-path "$(BOP_PATH)" --detections "$(DETECTIONS)" --references "$(REFERENCES)" \
	  --mode $(MODE) --method $(METHOD) --out "$(OUT)" $(if $(RESULTS),--results "$(RESULTS)",) \
  $(if $(IMAGES),--images $(IMAGES),) $(if $(MAX_IMAGES),--max-images $(MAX_IMAGES),) $(if $(THREADS),--threads $(THREADS),) \
  $(if $(WORKERS),--workers $(WORKERS),) $(if $(ENGINE),--engine $(ENGINE),) $(if $(ADDRESS),--address $(ADDRESS),) \
  $(if $(NUM_WORKERS),--num-workers $(NUM_WORKERS),) $(if $(GPUS_PER_WORKER),--gpus-per-worker $(GPUS_PER_WORKER),) \
  $(if $(TASK),--task $(TASK),)

# every dataset under BOP_PATH (or DATASETS=a,b / bop19), each run and scored as `make eval`, one table
# and one folder of leaderboard CSVs; detections: DETECTIONS_DIR (default $(BOP_PATH)/detections), the
# BOP 2023 default CNOS file of each dataset (cnos-fastsam_<dataset>-<split>*.json, else the simulated
# sim-cnos_<dataset>-<split>.json of ../shared); DETECTIONS=gt = oracle; REFERENCES given = every dataset's
DETECTIONS_PATTERN ?= cnos-fastsam_{dataset}-{split}*.json,sim-cnos_{dataset}-{split}.json
EVAL_ALL_BOP_PATH ?= $(if $(filter command line environment,$(origin BOP_PATH)),$(BOP_PATH),$(if $(wildcard ../shared/data/bop),../shared/data/bop,$(HOME)/bop_datasets))
OUT_ALL ?= results/eval-all
eval-all:
	@$(CLI) eval-all --bop-path "$(EVAL_ALL_BOP_PATH)" --split $(SPLIT) --mode $(MODE) --method $(METHOD) --out "$(OUT_ALL)" \
  --detections-pattern "$(DETECTIONS_PATTERN)" $(if $(DATASETS),--datasets $(DATASETS),) $(if $(DETECTIONS_DIR),--detections-dir "$(DETECTIONS_DIR)",) \
  $(if $(filter gt,$(DETECTIONS)),--detections gt,) $(if $(filter command line environment,$(origin REFERENCES)),--references "$(REFERENCES)",) \
  $(if $(wildcard $(LINEMOD_REFS)),--lm-references $(LINEMOD_REFS),) \
  $(if $(IMAGES),--images $(IMAGES),) $(if $(MAX_IMAGES),--max-images $(MAX_IMAGES),) $(if $(THREADS),--threads $(THREADS),) \
  $(if $(WORKERS),--workers $(WORKERS),) $(if $(ENGINE),--engine $(ENGINE),) $(if $(ADDRESS),--address $(ADDRESS),) \
  $(if $(NUM_WORKERS),--num-workers $(NUM_WORKERS),) $(if $(GPUS_PER_WORKER),--gpus-per-worker $(GPUS_PER_WORKER),) \
  $(if $(REDO),--redo,)

mini:
	$(CLI) make-mini --out work_dirs/mini --seed 0

demo:
	$(CLI) make-mini --out work_dirs/mini --seed 0
	$(PYTHON) -m bop_toolkit_adapter.eval.driver --dataset mini --bop-path work_dirs/mini \
	  --detections work_dirs/mini/detections/sim-cnos_mini-test.json --references auto --mode lightweight \
	  --method oneviewall --out work_dirs/demo --no-resume --threads 1
	@echo "demo: results, scores and overlays in work_dirs/demo/ (eval.md)"

regress:
	$(PYTHON) -m bop_toolkit_adapter.regress

bench:
	$(PYTHON) benchmarks/bench_pipeline.py
	$(PYTHON) benchmarks/bench_topk.py
	$(PYTHON) benchmarks/bench_grad_mode.py

bench-speed:
	nice -n 10 $(PYTHON) benchmarks/bench_speed.py --base $(or $(BASE),main) --workers 2
	nice -n 10 $(PYTHON) benchmarks/bench_cpu_ab.py --base work_dirs/base-$$(git rev-parse $(or $(BASE),main) | cut -c1-10)

bench-eval:
	$(PYTHON) benchmarks/bench_eval.py

bench-render:
	$(PYTHON) benchmarks/bench_render.py

bench-gpu:
	$(PYTHON) benchmarks/bench_gpu.py --device cuda

bench-scale:
	$(PYTHON) benchmarks/bench_scale.py $(if $(MAX_IMAGES),--max-images $(MAX_IMAGES),)

# every table and figure the README quotes, from a clean commit (STEPS=lmo-dev,agreement,bench; ALLOW_DIRTY=1)
STEPS ?= lmo-dev,agreement,bench
results:
	$(PYTHON) results/make_results.py --steps $(STEPS) $(if $(WORKERS),--workers $(WORKERS),) $(if $(ALLOW_DIRTY),--allow-dirty,)

scorer-agreement:
	$(PYTHON) benchmarks/scorer_agreement.py --out results/scorer_agreement.md

bench-eval-scaling:
	$(PYTHON) benchmarks/bench_eval_scaling.py

clean:
	rm -rf work_dirs .pytest_cache
