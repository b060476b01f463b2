# The two commands the README opens with: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint typecheck install clean

# '.[dev]' pulls every device SDK extra ([ur], [oak], [serial]) too: `make install`, `make demo`
# and `make test` get the whole station. An analysis-only install is `pip install .`.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/station demo

test: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/ruff check --quiet .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q

# every benchmark (tests/benchmarks/bench_*.py; `run_all.py NAME` runs a subset): tables with ratios
bench: $(STAMP)
	$(BIN)/python tests/benchmarks/run_all.py

# the static checks of `make test` alone
lint: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/ruff check --quiet .
	$(BIN)/mypy

# mypy as configured in pyproject.toml (strict on calib/ and the station/ and drivers/ modules its strict
# override lists, basic elsewhere)
typecheck: $(STAMP)
	$(BIN)/mypy

clean:
	rm -rf $(VENV) build *.egg-info
