# aerotri: the README's commands. `make test` is what CI runs (.ci/run).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test lint typecheck pytest bench demo serve clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

lint: install
	$(BIN)/ruff check api cli service workers tests bench
	$(BIN)/ruff format --check api cli service workers tests bench
	$(BIN)/lint-imports

typecheck: install
	$(BIN)/mypy

# pytest exits 5 when it collected no test; make treats that (like any non-zero) as failure.
pytest: install
	$(BIN)/pytest

test: lint typecheck pytest

# Benchmarks print ratios against named baselines (several minutes; not part of `make test`).
bench: install
	$(BIN)/python bench/core.py
	$(BIN)/python bench/interior.py
	$(BIN)/python bench/bundle.py --images 50 200 1000 --runs 3
	$(BIN)/python bench/pipeline.py --runs 3

demo:
	@echo "make demo arrives with issue 6 (the service); see README.md." && exit 1

serve:
	@echo "make serve arrives with issue 6 (the service); see README.md." && exit 1

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
