# Every target creates .venv and installs the package (editable) on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

TASK ?= rendezvous
ALGO ?= hepn
SEED ?= 0
STEPS ?=
PRESET ?=
PYTEST_ARGS ?=

MODEL ?=
EPISODES ?= 20
BENCH_ARGS ?= --workers 1  # e.g. --only-tasks pursuit --only-n-agents 4 (a part of the grid)

.PHONY: install test test-benchmarks lint format train eval bench clean

install: $(STAMP)

$(STAMP): setup.cfg pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[test,ray]'
	touch $(STAMP)

# the library's tests; the benchmark harness and the prototype C++ edge kernel (a 44 s build) are in test-benchmarks
test: $(STAMP)
	$(PY) -m pytest -q --ignore=tests/benchmarks $(PYTEST_ARGS)

test-benchmarks: $(STAMP)
	$(PY) -m pytest -q tests/benchmarks $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

train: $(STAMP)
	$(PY) -m sb3_hepn train --task $(TASK) --algo $(ALGO) --seed $(SEED) $(if $(STEPS),--steps $(STEPS),) $(if $(PRESET),--preset $(PRESET),)

eval: $(STAMP)
	@test -n "$(MODEL)" || (echo "usage: make eval MODEL=runs/<task>/<algo>_seed<k>/model.zip [EPISODES=20]" && exit 2)
	$(PY) -m sb3_hepn eval --model $(MODEL) --episodes $(EPISODES)

bench: $(STAMP)
	$(PY) -m benchmarks.learning --grid benchmarks/grid.yml --out results/grid $(BENCH_ARGS)
	$(PY) -m benchmarks.learning --grid benchmarks/grid_guided.yml --out results/grid_guided $(BENCH_ARGS)

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
