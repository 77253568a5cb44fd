# TwinLoop: `make run` (the main job) and `make test` work on a fresh clone: both bootstrap .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cksum pyproject.toml | cut -d' ' -f1)

.PHONY: setup run run-inprocess test lint bench quick clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --progress-bar off -e '.[dev]'
	rm -f $(VENV)/.installed-* && touch $(STAMP)

setup: $(STAMP)

# The main job: the paper's experiment (Online vs DT k=1) on the paper scenario, over the local stack
# (every RSU, vehicle host, the PT, the twin and the orchestrator as its own process; embedded Zenoh router).
run: setup
	$(BIN)/twinloop experiment --engine services --scenario paper --methods online,dt-k1 --seeds 1 --out runs/main

# The same experiment in one process per run (identical results, faster).
run-inprocess: setup
	$(BIN)/twinloop experiment --scenario paper --methods online,dt-k1 --seeds 1 --out runs/main-inprocess

# A two-minute look at all ten methods of Table I on a 1/20-length grid.
quick: setup
	$(BIN)/twinloop experiment --scenario reference --methods all --time-scale 0.05 --out runs/quick

lint: setup
	$(BIN)/ruff check src tests

test: setup lint
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/twinloop bench

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
