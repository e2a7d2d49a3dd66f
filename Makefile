# Shortcuts for developers; the README's two commands need nothing but Python.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: venv test lint validate bench reproduce quick

venv:
	python3 -m venv $(VENV) && $(VENV)/bin/pip install -q -c constraints.txt -e ".[test,bench]"

test:
	$(PY) -m pytest -q

lint:
	$(VENV)/bin/ruff check kalmanbc tests benchmarks examples validation
	$(VENV)/bin/ruff format --check kalmanbc tests benchmarks examples validation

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
