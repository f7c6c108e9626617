# twin-pipeline: `make demo` runs the bundled sample end to end, `make test` runs every check.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
DEMO   ?= demo

.PHONY: demo test lint schemas bench clean system-deps test-system-deps train-model

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

system-deps:
	bash scripts/system-deps.sh

test-system-deps:
	bash scripts/system-deps.sh --test

# The Khronos glTF Validator (npm), pinned by tools/node/package-lock.json.
tools/node/node_modules/.package-lock.json: tools/node/package-lock.json
	npm ci --prefix tools/node --no-audit --no-fund --loglevel=error

demo: system-deps $(VENV)/.installed
	$(BIN)/twin sample $(DEMO)
	$(BIN)/twin run $(DEMO)/workflow.yaml
	@echo "the twin is in $(DEMO)/out/twin (tileset.json, buildings.geojson, tiles/*.glb); run record: $(DEMO)/out/manifest.json"

lint: $(VENV)/.installed
	$(BIN)/ruff check pipeline tests bench
	$(BIN)/ruff format --check pipeline tests bench

schemas: $(VENV)/.installed
	$(BIN)/twin schema --write

test: test-system-deps $(VENV)/.installed tools/node/node_modules/.package-lock.json
	$(BIN)/twin schema --check
	$(MAKE) lint
	$(BIN)/python -m pytest -q

# Retrain the bundled segmentation model (PyTorch from the train extra; see docs/segmentation.md).
train-model: $(VENV)/.installed
	$(BIN)/pip install -q -e '.[train]'
	PYTHON=$(BIN)/python bash scripts/train_model.sh

bench: $(VENV)/.installed
	$(BIN)/python bench/run.py --extents 200,400,800 --gsd 0.1

clean:
	rm -rf $(DEMO) out .pytest_cache
