# The two commands of the README: `make sim` (the main job) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: sim test experiment bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/swarm sim --out out/sim

JS := tests/js/node_modules/.installed

$(JS): tests/js/package.json tests/js/package-lock.json
	npm ci --prefix tests/js --no-audit --no-fund --silent
	touch $(JS)

test: $(STAMP) $(JS)
	$(BIN)/python -m pytest -q

experiment: $(STAMP)
	$(BIN)/swarm experiment fig6b --out out/fig6b --trajectories
	$(BIN)/swarm experiment fig6c --out out/fig6c --trajectories

bench: $(STAMP)
	$(BIN)/python bench/agent_step.py
	$(BIN)/python bench/reproduction.py
	$(BIN)/python bench/bus.py
	$(BIN)/python bench/recorder.py

clean:
	rm -rf $(VENV) out
