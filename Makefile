# handpipe — `make demo` runs the whole pipeline on sample_data/, `make test` runs the suite.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
HP := $(VENV)/bin/handpipe
DEMO := demo
STAMP := $(VENV)/.installed

.PHONY: demo test bench sample-data install sysdeps clean help

help:
	@echo "make demo         create .venv if needed, install, run every stage on sample_data/ into $(DEMO)/"
	@echo "make test         run the test suite"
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

bench: install
	@set -e; for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b; done

sample-data: install
	$(PY) sample_data/make_sample_data.py

demo: install
	@rm -rf $(DEMO)
	$(HP) ingest glove sample_data/glove --out $(DEMO)
	$(HP) report card --in $(DEMO)
	@echo
	@echo "dataset: $(DEMO)/ (manifest: $(DEMO)/manifest.json)"

clean:
	rm -rf $(DEMO) build dist *.egg-info
