# Shortcuts for developers; the README's two commands need nothing but Python.
# `make ci` is what CI runs (.ci/run); lint, numbers, smoke and lowest are its steps (.ci/steps).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: venv test lint numbers smoke lowest ci validate bench reproduce quick

venv:
	python3 -m venv $(VENV) && $(VENV)/bin/pip install -q -c constraints.txt -e ".[test,bench]"

test:
	$(PY) -m pytest -q

lint numbers smoke lowest:
	VENV=$(VENV) .ci/steps $@

ci:
	.ci/run

validate:
	$(VENV)/bin/kalmanbc validate

bench:
	$(PY) benchmarks/filter_speed.py --json
	$(PY) benchmarks/policy_speed.py --json
	$(PY) benchmarks/collect_speed.py --json

quick:
	$(VENV)/bin/kalmanbc reproduce --quick

reproduce:
	$(VENV)/bin/kalmanbc reproduce
