# make test / make run work on a machine that has only Python: .venv is
# created when missing and (re)installed whenever pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test run lint typecheck pytest bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check stackopt problems tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy stackopt

pytest: $(STAMP)
	STACKOPT_REQUIRE_ALL=1 MPLBACKEND=Agg OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest

test: lint typecheck pytest

run: $(STAMP)
	$(BIN)/stackopt reproduce --out results

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_lq.py
	$(BIN)/python benchmarks/bench_sweep.py
	$(BIN)/python benchmarks/bench_backends.py
	$(BIN)/python benchmarks/bench_search.py

clean:
	rm -rf $(VENV) results .pytest_cache .mypy_cache .ruff_cache
