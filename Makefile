# vdgns: every command a user needs. `make help` lists them.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The torch requirement installed first; the default is the CPU build this machine has on disk.
# On a CUDA machine: make install TORCH="torch==2.5.1 --index-url https://download.pytorch.org/whl/cu124"
TORCH ?= torch==2.13.0
PRESET ?= paper
MODEL ?= vdgns
PORT ?= 5000
ARGS ?=

.DEFAULT_GOAL := help
.PHONY: help install data fit demo paper ui mlflow-server test test-slow lint format bench bench-data bench-gpu clean

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  \033[36m%-14s\033[0m %s\n", $$1, $$2}'
	@echo "  variables: PRESET=$(PRESET) TORCH='$(TORCH)' ARGS='$(ARGS)'"

install: $(VENV)/.installed ## create .venv and install vdgns with its dependencies (TORCH=... to choose torch)

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install $(TORCH)
	$(BIN)/python -m pip install -e ".[dev]"
	touch $@

data: install ## make the data set of PRESET (paper by default; PRESET=tiny for seconds) under data/PRESET
	$(BIN)/python -m data_gen --preset $(PRESET) $(ARGS)

fit: install ## train MODEL (vdgns|baseline) on PRESET: python -m vdgns.fit --model MODEL --preset PRESET ARGS
	$(BIN)/python -m vdgns.fit --model $(MODEL) --preset $(PRESET) $(ARGS)

demo: install ## from scratch: tiny data, train VDGNS and baseline briefly, evaluate, compare (minutes)
	$(MAKE) --no-print-directory data PRESET=tiny ARGS=
	$(BIN)/python -m vdgns.fit --model vdgns --preset tiny --mlflow.experiment vdgns-demo $(ARGS)
	$(BIN)/python -m vdgns.fit --model baseline --preset tiny --mlflow.experiment vdgns-demo $(ARGS)
	$(BIN)/python -m vdgns.compare --mlflow.experiment vdgns-demo
	@echo; echo "Browse the runs: make ui   (then open http://127.0.0.1:$(PORT), experiment vdgns-demo)"

paper: install ## the full reproduction: paper data, both models with the paper's settings, comparison (long on CPU)
	$(MAKE) --no-print-directory data PRESET=paper ARGS=
	$(BIN)/python -m vdgns.fit --model vdgns --preset paper $(ARGS)
	$(BIN)/python -m vdgns.fit --model baseline --preset paper $(ARGS)
	$(BIN)/python -m vdgns.compare --mlflow.experiment vdgns
	@echo; echo "Browse the runs: make ui   (then open http://127.0.0.1:$(PORT))"

ui: install ## open the MLflow UI on the default store (sqlite:///mlflow.db) at http://127.0.0.1:PORT
	$(BIN)/mlflow ui --backend-store-uri sqlite:///mlflow.db --host 127.0.0.1 --port $(PORT)

mlflow-server: install ## a shared tracking server on loopback (SQLite backend, artifacts in ./mlartifacts)
	$(BIN)/mlflow server --host 127.0.0.1 --port $(PORT) \
	  --backend-store-uri sqlite:///mlflow-server.db --artifacts-destination ./mlartifacts
	# teams: --backend-store-uri postgresql://USER:PASS@HOST/DB --artifacts-destination s3://BUCKET/PATH

test: install ## run the default test suite (excludes slow tests)
	$(BIN)/python -m pytest $(ARGS)

test-slow: install ## run only the slow tests
	$(BIN)/python -m pytest -m slow $(ARGS)

lint: install ## ruff check and format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install ## ruff format and autofix
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: install ## time graphs, training vs the matmul floor, rollouts (benchmarks.learner ARGS), then bench-data
	$(BIN)/python -m benchmarks.learner $(ARGS)
	$(BIN)/python -m benchmarks.generation $(filter --quick,$(ARGS))

bench-data: install ## time the paper data set end to end against one trajectory per launch
	$(BIN)/python -m benchmarks.generation $(ARGS)

bench-gpu: install ## on a CUDA machine: GPU training/rollout speed beside the CPU, Taichi on CUDA
	$(BIN)/python -m benchmarks.gpu $(ARGS)

clean: ## remove caches (never data/, mlflow.db or checkpoints)
	rm -rf .pytest_cache .ruff_cache build *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
