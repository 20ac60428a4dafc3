# Every target here is what CI or the README runs. `make help` lists them.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
SKIMO := $(VENV)/bin/skimo
# The CPU build of torch (an unpinned torch pulls a multi-GB CUDA build).
TORCH_SPEC ?= torch==2.13.0
QUICK_DIR ?= quickstart

.PHONY: help install system-deps quickstart test test-slow test-all lint format typecheck docs bench clean

help:
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/'

system-deps: ## Debian packages for offscreen rendering (EGL on Mesa) and the native kernels (a C compiler); skipped when present
	@if ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so'; then \
		echo "system-deps: Mesa EGL present"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; \
	else \
		echo "system-deps: install Mesa EGL for offscreen rendering: sudo apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"; \
	fi
	@if command -v cc >/dev/null || command -v gcc >/dev/null || command -v clang >/dev/null; then \
		echo "system-deps: C compiler present (native kernels, docs/install.md)"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc libc6-dev >/dev/null || echo "system-deps: no gcc; the native kernels fall back to PyTorch"; \
	else \
		echo "system-deps: no C compiler: the native kernels fall back to PyTorch (sudo apt-get install gcc)"; \
	fi

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

install: $(PY) system-deps ## Create .venv and install skimo with its dev tools
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e '.[dev,hdf5]'

quickstart: install ## Install, then the whole Maze pipeline on a tiny budget: data, pretrain, train, eval with video
	$(SKIMO) data fetch maze --source generate --episodes 300 --jobs 2 --data-dir $(QUICK_DIR)/data --force
	$(SKIMO) data info maze --data-dir $(QUICK_DIR)/data
	$(SKIMO) pretrain --preset maze --preset debug --steps 200 --data-dir $(QUICK_DIR)/data --runs-dir $(QUICK_DIR)/runs
	$(SKIMO) train --preset maze --preset debug --runs-dir $(QUICK_DIR)/runs
	$(SKIMO) eval "$$(ls -d $(QUICK_DIR)/runs/maze/*-train-seed0 | tail -n 1)" --episodes 1 --render-offscreen
	@echo "quickstart: data in $(QUICK_DIR)/data/maze; runs (metrics, checkpoints, MCAP for Foxglove, plots, eval/ with MP4) in $(QUICK_DIR)/runs/maze/"

test: ## The default test suite (no slow tests); what CI runs
	$(PY) -m pytest -m "not slow" -q

test-slow: ## Only the slow tests
	$(PY) -m pytest -m slow -q

test-all: ## Every test
	$(PY) -m pytest -q

lint: ## ruff lint + format check
	$(VENV)/bin/ruff check src tests benchmarks docs/analysis
	$(VENV)/bin/ruff format --check src tests benchmarks docs/analysis

format:
	$(VENV)/bin/ruff format src tests benchmarks
	$(VENV)/bin/ruff check --fix src tests benchmarks

typecheck:
	$(VENV)/bin/mypy

docs: ## Regenerate docs/presets.md from the schema
	$(PY) -m skimo_cli.presets.docgen > docs/presets.md

bench: ## Benchmarks (print a table, write JSON under benchmarks/results/)
	$(PY) benchmarks/maze.py
	$(PY) benchmarks/kitchen.py
	$(PY) benchmarks/native.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache $(QUICK_DIR)
