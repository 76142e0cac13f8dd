# Each target installs what it needs first (a virtual environment with pinned versions).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: venv dataset test bench clean

venv: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

## Generate the default sequences and run every build stage on them.
dataset: venv
	$(VENV)/bin/aatrack build seq0 seq1

## The test suite (what CI runs).
test: venv
	$(PY) -m pytest -q tests

## Benchmarks: writes bench/out/results.json and bench/out/results.md.
bench: venv
	$(PY) -m bench.run

clean:
	rm -rf build bench/out
