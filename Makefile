# Shortcuts for developers; the README's two commands need nothing but Python.
# `make ci` is what CI runs (.ci/run); lint, numbers, smoke and lowest are its steps (.ci/steps).
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: venv test fast lint numbers smoke lowest ci validate bench reproduce quick mutants

venv:
	python3 -m venv $(VENV) && $(VENV)/bin/pip install -q -c constraints.txt -e ".[test,bench]"

test:
	$(PY) -m pytest -q

# The fast loop (docs/testing.md): everything but the tests marked slow.
fast:
	$(PY) -m pytest -q -n 2 -m "not slow"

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
	$(PY) benchmarks/online_speed.py --json

quick:
	$(VENV)/bin/kalmanbc reproduce --quick

reproduce:
	$(VENV)/bin/kalmanbc reproduce

# Mutation testing (docs/testing.md), not part of CI: mutmut over the reference filter, the
# dataset schema, the calibrators and the file helpers (pyproject.toml's [tool.mutmut]), then the
# score and the surviving mutants. Needs the mutants extra: pip install -e ".[mutants]". Two children
# (two cores) at normal priority, as estimated there from one child's run; at nice 19 mutmut starves.
mutants:
	$(VENV)/bin/mutmut run --max-children 2 < /dev/null
	$(PY) tools/mutation_report.py
