# Fresh-machine entry points (see README).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PHYSREG_DATA_DIR ?= ./data
export PHYSREG_DATA_DIR

.PHONY: setup run test verify bench reliability clean

$(BIN)/physreg: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(BIN)/physreg

setup: $(BIN)/physreg

# venv, install, build the demo suite if absent, serve on 127.0.0.1:8000 (SQLite + embedded worker)
run: setup
	$(BIN)/physreg serve

# everything the tests need, then the whole test suite
test: setup
	$(BIN)/python -m pytest -q

verify: setup
	$(BIN)/physreg verify

# faults injected, mixed load at a fresh and a grown database, inputs tried -> RELIABILITY.md (about 10 min)
reliability: setup
	$(BIN)/python -m benchmarks.reliability --out RELIABILITY.md

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
