# dsmnet_ros: `make demo` (set up + main job) and `make test` (set up + tests). See README.md.
SHELL := /bin/bash
.DEFAULT_GOAL := help
ENV := . launch_scripts/env.sh &&

.PHONY: help setup demo test bench clean
help:
	@echo "make demo   - set up .venv + install/, then run the refiner demo on embedded data"
	@echo "make test   - set up, then run the test suite (loopback DDS)"
	@echo "make bench  - run the benchmark scripts (figures go to docs/)"
	@echo "make clean  - remove build/, install/, log/ (keeps .venv)"

setup:
	@bash launch_scripts/bootstrap.sh

demo: setup
	@$(ENV) python launch_scripts/demo.py $(DEMO_ARGS)

test: setup
	@bash launch_scripts/run_tests.sh $(PYTEST_ARGS)

bench: setup
	@$(ENV) for b in benchmarks/bench_*.py; do echo "== $$b"; python "$$b" || exit 1; done

clean:
	rm -rf build install log
