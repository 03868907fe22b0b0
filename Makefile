# Fresh-machine entry points (see README).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PHYSREG_DATA_DIR ?= ./data
export PHYSREG_DATA_DIR

.PHONY: setup run test verify bench clean ci-reference ci-baseline table1 speed-accuracy stability fluid-speed reliability scale-out scoring-speed

# docker/install.sh is also the image's install step (docker/Dockerfile), so the two cannot drift
$(BIN)/physreg: pyproject.toml
	PY=$(PY) sh docker/install.sh $(VENV) dev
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

# CI scoring gate: reference methods scored over HTTP by a live service (benchmarks/ci_reference.py)
ci-reference: setup
	$(BIN)/python -m benchmarks.ci_reference $(ARGS)

# the same run, rewriting benchmarks/baselines/pelvis-quick.json (commit it on its own, reviewed)
ci-baseline: setup
	$(BIN)/python -m benchmarks.ci_reference --update-baseline $(ARGS)

# experiments: JSON + PNG/Markdown under results/ (ARGS="--suite pelvis-quick" for speed)
table1: setup
	$(BIN)/python -m benchmarks.experiments.table1 $(ARGS)

speed-accuracy: setup
	$(BIN)/python -m benchmarks.experiments.speed_accuracy $(ARGS)

stability: setup
	$(BIN)/python -m benchmarks.experiments.stability $(ARGS)

fluid-speed: setup
	$(BIN)/python -m benchmarks.fluid_speed $(ARGS)

# faults injected, mixed load at a fresh and a grown database, inputs tried -> RELIABILITY.md (about 10 min)
reliability: setup
	$(BIN)/python -m benchmarks.reliability --out RELIABILITY.md

# 2 Celery workers + API on PostgreSQL/Redis: exactly-once, 1 vs 2 workers, build-suite --distributed 1 vs 2
scale-out: setup
	$(BIN)/python -m benchmarks.scale_out $(ARGS)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# scoring speed: numpy path vs compiled kernels per 2.46 M-voxel upload, then 20 uploads/s for 60 s -> results/scoring_speed.json
scoring-speed: setup
	$(BIN)/python -m benchmarks.scoring_speed $(ARGS)
	$(BIN)/python -m benchmarks.scoring_speed --sustained $(ARGS)
