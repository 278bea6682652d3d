# fmpc-shield: `make demo` and `make test` each create .venv and install what they need.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
OUT     ?= out
# pytest-xdist workers for make test (auto: one per core; 0 runs in this process)
WORKERS ?= auto

.PHONY: demo test test-fast bench lint lint-imports format docs clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# CPU build of torch first: an unpinned torch pulls a multi-gigabyte CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	# rllib, torchrl and video: the integration examples that tests/examples/ runs;
	# baselines: the alternatives (tests/filters/baselines/)
	$(BIN)/python -m pip install -q -e ".[rl,dev,cluster,docs,rllib,torchrl,video,baselines]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python scripts/reproduce_paper.py --out $(OUT)/paper

# A test file per worker: a module's fixtures are built once (--dist loadfile).
test: $(STAMP) lint-imports
	$(BIN)/python -m pytest -n $(WORKERS) --dist loadfile

test-fast: $(STAMP)
	$(BIN)/python -m pytest -n $(WORKERS) --dist loadfile -m "not slow"

bench: $(STAMP)
	$(BIN)/python scripts/bench.py --out $(OUT)/bench

lint: $(STAMP) lint-imports
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The import layers and no cycles (pyproject.toml [tool.importlinter]), on an installed copy.
lint-imports: $(STAMP)
	$(BIN)/python scripts/lint_imports.py

# The documentation site, strictly (a warning fails), into site/ (not committed).
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) $(OUT) site build .pytest_cache .ruff_cache .hypothesis
