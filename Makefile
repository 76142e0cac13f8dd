# Each target installs what it needs first (a virtual environment with pinned versions).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# --no-compile: byte-compiling every installed module took 29 of the install's 45 s here; Python compiles the
# modules a command imports on their first import instead (once: the .pyc files are written into the venv).
PIP    := pip install --quiet --no-compile
# An environment that sets PYTHONDONTWRITEBYTECODE would have every process compile every module it imports, each
# time: the tests start a few hundred (builds, pools, cluster workers), and generating tiny took 22.6-24.8 s that
# way against 14.4-16.8 s with the .pyc files written (`aatrack build tiny --until synth`, fresh roots).
unexport PYTHONDONTWRITEBYTECODE

.PHONY: venv dataset test bench sweep clean ray

venv: $(STAMP)

$(STAMP): requirements.txt requirements-nodeps.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m $(PIP) --upgrade pip
	$(PY) -m $(PIP) -r requirements.txt
	$(PY) -m $(PIP) --no-deps -r requirements-nodeps.txt
	$(PY) -m $(PIP) --no-deps --no-build-isolation -e .
	touch $(STAMP)

## Generate the default sequences, run every build stage on them, then the data-quality checks
## (a failed check is reported in build/<seq>/quality.txt; `aatrack check` itself exits 1 on it).
dataset: venv
	$(VENV)/bin/aatrack build seq0 seq1 --until tracks --jobs 2
	$(VENV)/bin/aatrack check seq0 seq1 --jobs 2 || echo "make dataset: some quality checks failed, see build/seq0/quality.txt and build/seq1/quality.txt"

## Eight randomized generated variants (scene family, flight, camera), each built and checked against its truth:
## build/sweep/report.{md,json,png}. A failing variant does not stop the others.
sweep: venv
	$(VENV)/bin/aatrack sweep 8

## The test suite (what CI runs). The toolkits' loaders that read the exports live in their own venv; the
## cluster test needs Ray (`make ray`).
test: venv ray .venv-toolkits/.installed
	$(PY) -m pytest -q tests

## Ray into .venv, for `--ray` (a cluster build or tracker run); `make dataset` does not need it.
ray: $(VENV)/.ray-installed

$(VENV)/.ray-installed: requirements-ray.txt $(STAMP)
	$(PY) -m $(PIP) -r requirements-ray.txt
	touch $@

.venv-toolkits/.installed: requirements-toolkits.txt
	test -x .venv-toolkits/bin/python || $(PYTHON) -m venv .venv-toolkits
	.venv-toolkits/bin/python -m $(PIP) -r requirements-toolkits.txt
	touch $@

## Benchmarks: writes bench/out/results.json and bench/out/results.md.
## The OpenCV peers (CSRT, KCF) need opencv-contrib, whose cv2 clashes with the headless build: own venv.
## Most of its time is COLMAP's defaults with exhaustive matching on 300 frames of two sequences (sfm_vs_exhaustive,
## stopped once they take 30 times ours, BENCH_EXHAUSTIVE_MAX_RATIO: hours on 2 cores; BENCH_SFM_FRAMES=60 for a
## quick one) and mapping every frame of them (sfm_mapping, 30 min).
bench: venv .venv-peers/.installed
	$(PY) -m bench.run

.venv-peers/.installed: requirements-peers.txt
	test -x .venv-peers/bin/python || $(PYTHON) -m venv .venv-peers
	.venv-peers/bin/python -m $(PIP) -r requirements-peers.txt
	touch $@

clean:
	rm -rf build bench/out .venv-peers .venv-toolkits
