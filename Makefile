# Everything a fresh machine needs: `make demo` (set up + run the default scenario) and
# `make test` (set up + run the whole suite). The virtual environment lives in .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The CPU build of torch; an unpinned torch pulls a multi-GB CUDA build.
TORCH_PIN := torch==2.13.0

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH_PIN)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: setup
	$(BIN)/sumo-uasmpc run configs/default.yaml --out runs/demo

test: setup
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/planner.py
	$(BIN)/python benchmarks/closed_loop.py
	$(BIN)/python benchmarks/predictor.py
	$(BIN)/python benchmarks/sweep.py

clean:
	rm -rf $(VENV) runs .pytest_cache
