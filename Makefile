# The two commands a newcomer needs: `make run` and `make test`.
# Both create .venv on first use and (re)install when pyproject.toml or the node lock file changes.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test lint install clean bench

$(STAMP): pyproject.toml tools/gltf-validate/package-lock.json tools/web/package-lock.json
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@# Bytecode of the project's own modules, as `pip install .` writes it for site-packages: an
	@# editable install leaves it to the first import, which PYTHONDONTWRITEBYTECODE=1 skips,
	@# so every process would compile them again (0.2 - 0.3 s of each start; stale files are ignored).
	$(BIN)/python -m compileall -q pipeline models worker api service > /dev/null
	@# The shipped library's retrieval templates, so no job renders them (50-150 s on 2 cores).
	$(BIN)/pano3d cache
	@# The Khronos glTF-Validator for tests/test_export.py (skipped silently without npm).
	@if command -v npm >/dev/null 2>&1; then npm install --prefix tools/gltf-validate --no-audit --no-fund; fi
	@# The page's JavaScript and the offline API docs (three.js, Spark, Swagger UI, ReDoc), served
	@# by the API from tools/web/node_modules; without npm the page works without its 3D viewer.
	@if command -v npm >/dev/null 2>&1; then npm install --prefix tools/web --no-audit --no-fund --ignore-scripts; \
		else echo "npm not found: the web page will have no 3D viewer and /docs no Swagger UI"; fi
	@touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/pano3d serve $(SERVE_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# Lint, format and type checks (settings in pyproject.toml); `ruff format .` fixes the format.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/crop_bench.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
