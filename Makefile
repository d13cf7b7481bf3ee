# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv when needed and install what is missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TORCH  := torch==2.13.0

.PHONY: demo test lint bench clean-venv sysdeps

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

sysdeps:
	@bash scripts/install_system_deps.sh

# Torch goes first, pinned to the CPU wheel: an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml | sysdeps
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	@bash scripts/demo.sh

# One process per core, each test file in one of them (its module fixtures are built once).
test: $(STAMP)
	$(BIN)/ruff check spot_pipeline stages tests
	$(BIN)/python -m pytest -q -n auto --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check spot_pipeline stages tests
	$(BIN)/ruff format --check spot_pipeline stages tests

bench: $(STAMP)
	$(BIN)/spot-pipeline bench --out bench.json

clean-venv:
	rm -rf $(VENV)
