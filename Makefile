# Everything a fresh machine needs: `make demo` (set up + run the default scenario) and
# `make test` (set up + run the whole suite). The virtual environment lives in .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The CPU build of torch; an unpinned torch pulls a multi-GB CUDA build.
TORCH_PIN := torch==2.13.0

.PHONY: setup demo test bench study results-doc clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH_PIN)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: setup
	$(BIN)/sumo-uasmpc run configs/default.yaml --out runs/demo --force

test: setup
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/planner.py
	$(BIN)/python benchmarks/closed_loop.py
	$(BIN)/python benchmarks/predictor.py
	$(BIN)/python benchmarks/sweep.py

# The study that fits on this machine (configs/sweeps/study_core.yaml, about 40 minutes with
# 2 workers) and docs/results.md's tables from it. With DATA=<dataset folder> (`sumo-uasmpc
# dataset`, docs/learned_predictors.md) the ECE-by-alpha curves are recomputed too; without,
# the committed docs/results/ece_alpha.json is kept.
STUDY_OUT ?= sweeps/study_core
ALPHAS := 0.25,0.3333333333333333,0.5,1,2,3,4,5
study: setup
	[ -d scenarios/standard ] || $(BIN)/sumo-uasmpc generate --suite configs/suites/standard.yaml --out scenarios/standard
	$(BIN)/sumo-uasmpc sweep configs/sweeps/study_core.yaml --workers 2 --out $(STUDY_OUT)
	cp $(STUDY_OUT)/results.parquet docs/results/results.parquet
	if [ -n "$(DATA)" ]; then for h in 3 8; do OMP_NUM_THREADS=1 $(BIN)/sumo-uasmpc evaluate --data $(DATA) \
	  --horizon $$h --out $(STUDY_OUT)/prediction_$$h --ece-alpha docs/results/ece_alpha.json --alphas $(ALPHAS) \
	  || exit 1; done; fi
	$(MAKE) results-doc

results-doc: setup
	$(BIN)/sumo-uasmpc report docs/results --out docs/results/report --doc docs/results.md --ece docs/results/ece_alpha.json

clean:
	rm -rf $(VENV) runs .pytest_cache
