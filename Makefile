# The two commands of the README: `make sim` (the main job) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# one-time builds live outside the clone, so a fresh clone (CI) reuses them
CACHE ?= $(or $(XDG_CACHE_HOME),$(HOME)/.cache)/bayesian-rendezvous
CARGO ?= $(shell command -v cargo 2>/dev/null || echo $(HOME)/.cargo/bin/cargo)
MCAP_CHECK_DIR := $(CACHE)/mcap-check
MCAP_CHECK := $(MCAP_CHECK_DIR)/release/swarm-mcap-check

.PHONY: sim test experiment bench clean mcap-check

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/swarm sim --out out/sim

# Foxglove's Rust MCAP reader, the recording tests' independent cross-check (cargo only rebuilds what changed)
mcap-check:
	$(CARGO) build --release --locked --quiet --manifest-path tests/mcap_rs/Cargo.toml --target-dir $(MCAP_CHECK_DIR)

test: $(STAMP) mcap-check
	SWARM_MCAP_CHECK=$(MCAP_CHECK) $(BIN)/python -m pytest -q

experiment: $(STAMP)
	$(BIN)/swarm experiment fig6b --out out/fig6b --trajectories
	$(BIN)/swarm experiment fig6c --out out/fig6c --trajectories

bench: $(STAMP)
	$(BIN)/python bench/agent_step.py
	$(BIN)/python bench/reproduction.py
	$(BIN)/python bench/bus.py
	$(BIN)/python bench/recorder.py
	$(BIN)/python bench/real.py

clean:
	rm -rf $(VENV) out
