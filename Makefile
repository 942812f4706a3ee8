# make test / make run work on a machine that has only Python: .venv is
# created when missing and (re)installed whenever pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test run lint typecheck pytest docs bench clean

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

# The site, warnings as errors and every cross-reference resolved (-n, nitpicky);
# the notebooks are executed by myst-nb (their figures come from the inline
# backend, hence no MPLBACKEND here).
docs: $(STAMP)
	rm -rf docs/_build docs/generated docs/jupyter_execute
	env -u MPLBACKEND OPENBLAS_NUM_THREADS=1 $(BIN)/python -m sphinx -n -W --keep-going -b html \
		-d docs/_build/doctrees docs docs/_build/html
	@echo "docs: open docs/_build/html/index.html"

test: lint typecheck pytest docs

run: $(STAMP)
	$(BIN)/stackopt reproduce --out results

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_lq.py
	$(BIN)/python benchmarks/bench_sweep.py
	$(BIN)/python benchmarks/bench_backends.py
	$(BIN)/python benchmarks/bench_search.py
	$(BIN)/python benchmarks/bench_pipeline.py
	$(BIN)/python benchmarks/bench_feedback.py
	@echo "bench_bilevel compares with an earlier tree: python benchmarks/bench_bilevel.py --before DIR"
	@echo "bench_blvpy times one start against BLVPY in a Python >= 3.12 venv it makes: python benchmarks/bench_blvpy.py"

clean:
	rm -rf $(VENV) results .pytest_cache .mypy_cache .ruff_cache docs/_build docs/generated \
		docs/jupyter_execute docs/examples/*.ipynb
