# handpipe — `make demo` runs the whole pipeline on sample_data/, `make test` runs the suite.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
HP := $(VENV)/bin/handpipe
DEMO := demo
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench sample-data install sysdeps clean help

help:
	@echo "make demo         create .venv if needed, install, run every stage on sample_data/ into $(DEMO)/"
	@echo "make test         run the test suite"
	@echo "make lint         ruff (config in pyproject.toml)"
	@echo "make bench        run the benchmarks in bench/"
	@echo "make sample-data  regenerate sample_data/ (deterministic)"

# Open3D's wheel links libusb-1.0 (Debian: libusb-1.0-0). Install it when we can, else say how.
sysdeps:
	@if ! /sbin/ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing libusb-1.0-0 (needed by Open3D)"; \
	    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)) \
	      || { echo "error: could not install libusb-1.0-0; run: sudo apt-get install libusb-1.0-0" >&2; exit 1; }; \
	  else \
	    echo "error: Open3D needs the system library libusb-1.0 — run: sudo apt-get install libusb-1.0-0 (Debian/Ubuntu)" >&2; exit 1; \
	  fi; \
	fi

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip setuptools wheel

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

install: sysdeps $(STAMP)

test: install
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check pipeline stages schemas tests bench sample_data

bench: install
	@set -e; for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b; done

sample-data: install
	$(PY) sample_data/make_sample_data.py

# The whole pipeline on the simulated session in sample_data/ (5 subjects x 14 grasps).
demo: install
	@rm -rf $(DEMO)
	$(HP) ingest glove sample_data/glove --out $(DEMO)
	$(HP) ingest rgbd sample_data/rgbd --out $(DEMO)
	$(HP) hands list
	$(HP) fit retarget --in $(DEMO) --robot dexmart --align-fingers
	$(HP) fit retarget --in $(DEMO) --robot dexco
	$(HP) fit synergies --in $(DEMO) --group-by object --phase hold --name grasps
	$(HP) fit shm --in $(DEMO) --phase hold --name grasps
	$(HP) fit synergies --in $(DEMO) --name frames
	$(HP) fit compare-synergies $(DEMO)/synergies/grasps $(DEMO)/synergies/frames
	$(HP) fit synergies --in $(DEMO) --table retarget/dexmart --group-by object --name retarget-dexmart
	$(HP) fit compare-synergies $(DEMO)/synergies/grasps $(DEMO)/synergies/retarget-dexmart --retarget-onto dexmart --align-fingers
	$(HP) fit workspace --out $(DEMO) --robot dexmart
	$(HP) report card --in $(DEMO)
	$(HP) report --in $(DEMO) --robot dexmart --html $(DEMO)/report/html
	@echo
	@echo "dataset:  $(DEMO)/   (every stage run is recorded in $(DEMO)/manifest.json)"
	@echo "Rerun:    rerun $(DEMO)/report/handpipe.rrd"
	@echo "report:   $(DEMO)/report/html/index.html"

clean:
	rm -rf $(DEMO) build dist *.egg-info
