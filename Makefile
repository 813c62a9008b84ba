# scripts/install.sh makes the project virtual environment $(VENV) and every target runs its python.
# PYTHON=/path/to/python (on the command line or in the environment) uses that interpreter instead, installing into it.
VENV ?= .venv
PYTHON ?=
PY := $(if $(PYTHON),$(PYTHON),$(VENV)/bin/python)
# Tests run on two xdist workers (the CI machine has 2 cores).
PYTEST_ARGS ?= -n 2

.PHONY: install demo test bench

install:
	PYTHON="$(PYTHON)" VENV="$(VENV)" bash scripts/install.sh

# Main job: install, then generate the built-in data, train the cascade (cpu_quick), evaluate, draw an overlay.
demo: install
	$(PY) -m kspecpose.cli.main demo

test: install
	$(PY) -m pytest $(PYTEST_ARGS)

bench: install
	$(PY) benchmarks/run_all.py --quick
