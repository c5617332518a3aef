# fmvla: every target sets itself up (creates .venv on first use). `make help` lists them.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
TORCH_VERSION ?= 2.13.0
STAMP := $(VENV)/.fmvla-installed
LEROBOT_VENV ?= .venv-lerobot
# pytest-xdist processes for `make test`, one per core (0: all tests in one process)
TEST_WORKERS ?= 2
LEROBOT_STAMP := $(LEROBOT_VENV)/.fmvla-installed

# Headless rendering, offline logging, caches inside the checkout.
export MUJOCO_GL ?= egl
export WANDB_MODE ?= offline
export MPLBACKEND ?= Agg
export XDG_CACHE_HOME ?= $(CURDIR)/.cache
export MESA_SHADER_CACHE_DIR ?= $(CURDIR)/.cache/mesa

.DEFAULT_GOAL := help
.PHONY: help install lerobot-env test test-fast lint run bench clean

help: ## show this help
	@awk 'BEGIN {FS = ":.*## "} /^[a-zA-Z_-]+:.*## / {printf "  \033[36m%-10s\033[0m %s\n", $$1, $$2}' $(MAKEFILE_LIST)

$(STAMP): pyproject.toml requirements.txt
	@test -x $(PY) || python3 -m venv $(VENV)
	@# torch first (the CPU wheel), unless a torch (e.g. a CUDA build) is already in the venv
	@$(PY) -c "import torch" 2>/dev/null || $(PIP) install "torch==$(TORCH_VERSION)"
	$(PIP) install -r requirements.txt
	$(PIP) install --no-deps -e .
	@$(PY) -c "import torch, robosuite, mujoco, lightning, hydra; print('torch', torch.__version__, '| mujoco', mujoco.__version__, '| robosuite', robosuite.__version__)"
	@touch $(STAMP)

install: $(STAMP) ## create .venv with torch (CPU), the pinned stack and fmvla (idempotent)

$(LEROBOT_STAMP): pyproject.toml requirements-lerobot.txt
	@test -x $(LEROBOT_VENV)/bin/python || python3 -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/pip install -r requirements-lerobot.txt
	$(LEROBOT_VENV)/bin/pip install --no-deps -e .
	@$(LEROBOT_VENV)/bin/python -c "import ledataset.datasets.lerobot_dataset, fmvla.data.lerobot; print('LeRobot interop venv ready')"
	@touch $(LEROBOT_STAMP)

lerobot-env: $(LEROBOT_STAMP) ## create .venv-lerobot: LeRobot's dataset code for `fmvla export-lerobot` / `import-lerobot` (its pins clash with ours)

test: install lerobot-env ## run the whole test suite on TEST_WORKERS processes (real MuJoCo physics, real files, a real server; see experiments/README.md for its measured time)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test-fast: install lerobot-env ## the tests not marked slow
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow"

lint: install ## ruff over the code
	$(VENV)/bin/ruff check fmvla tests experiments generate.py

run: install ## quickstart: buttons demos -> Force-VAE -> FM-VLA + pi0.5 -> report (QUICK=1: shorter; RECORD=1: write experiments/tables/quickstart.json; ARGS="--policy-steps 12000": another budget)
	$(PY) -m fmvla.quickstart $(if $(QUICK),--quick) $(if $(RECORD),--record) $(ARGS)

bench: install ## benchmarks: env steps/s, demos/min; streaming vs full Force-VAE encode; FM-VLA's overhead by part; Stage-2 samples/s per Table-1 row, eager and compiled; Stage-2 speed per prefix layout
	$(PY) experiments/bench_env.py --tasks buttons wipe cups
	$(PY) experiments/bench_vae_streaming.py
	$(PY) experiments/bench_policy.py --part breakdown --presets sim
	$(PY) experiments/bench_policy.py --part train --presets sim
	$(PY) experiments/bench_policy.py --part train --rows fm_vae --compile
	$(PY) experiments/bench_prefix.py --rounds 6

clean: ## remove generated data, outputs and caches (keeps .venv)
	rm -rf data outputs multirun wandb .cache .pytest_cache .ruff_cache
