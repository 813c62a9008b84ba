PY ?= python3
# Tests run on two xdist workers (the CI machine has 2 cores).
PYTEST_ARGS ?= -n 2

.PHONY: install demo test bench

install:
	bash scripts/install.sh

# Main job: install, then generate the built-in data, train the cascade (cpu_quick), evaluate, draw an overlay.
demo: install
	$(PY) -m kspecpose.cli.main demo

test: install
	$(PY) -m pytest $(PYTEST_ARGS)

bench: install
	$(PY) benchmarks/run_all.py --quick
