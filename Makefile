# Every target creates .venv and installs the package (editable) on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

TASK ?= rendezvous
ALGO ?= hepn
SEED ?= 0
STEPS ?=
PYTEST_ARGS ?=

.PHONY: install test train eval bench clean

install: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS)

train: $(STAMP)
	$(PY) -m sb3_hepn train --task $(TASK) --algo $(ALGO) --seed $(SEED) $(if $(STEPS),--steps $(STEPS),)

bench: $(STAMP)
	$(PY) -m benchmarks.env_throughput

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
