# Set-up is automatic: every target creates .venv and installs the project (with its test and
# bench extras) when that has not been done yet, so a fresh machine with Python 3.11 needs only
# `make demo` or `make test`.  The install ends with `chronofleet compile`, which stores the planners'
# machine code in numba's cache once (30-60 s), so that no later plan, demo or test waits for it.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo check test bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/chronofleet compile
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/chronofleet demo

# ruff (bug-finding rules only, see pyproject.toml) on the whole tree, mypy on chronofleet.shared: seconds
check: $(STAMP)
	$(BIN)/ruff check --quiet .
	mkdir -p build/typecheck && ln -sfn ../.. build/typecheck/chronofleet
	$(BIN)/mypy

test: check
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m chronofleet.bench.planning
	$(BIN)/python -m chronofleet.bench.slow_robots

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis .mypy_cache .ruff_cache
