# The two commands a newcomer needs: `make run` and `make test`.
# Both create .venv on first use and (re)install when pyproject.toml or the node lock file changes.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test install clean bench

$(STAMP): pyproject.toml tools/gltf-validate/package-lock.json
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@# The Khronos glTF-Validator for tests/test_export.py (skipped silently without npm).
	@if command -v npm >/dev/null 2>&1; then npm install --prefix tools/gltf-validate --no-audit --no-fund; fi
	@touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/pano3d serve $(SERVE_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python bench/crop_bench.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
