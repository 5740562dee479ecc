# handpipe — `make demo` runs the whole pipeline on sample_data/, `make test` runs the suite.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
HP := $(VENV)/bin/handpipe
DEMO := demo
DEMO_SYNC := $(DEMO)-sync
KPDEMO := $(DEMO)-keypoints
STAMP := $(VENV)/.installed
# Every install comes from uv.lock (exact versions and hashes), made and read by this pinned uv, which is
# bootstrapped with pip into .uv/. `make lock` re-resolves after a pyproject change, `make lock-upgrade`
# moves every pin to the newest release the ranges allow, `make test-latest` tries those without locking.
UV_VERSION := 0.13.15
UVDIR := .uv
UV := $(UVDIR)/bin/uv
LATEST := .venv-latest
export UV_PROJECT_ENVIRONMENT := $(VENV)
# use the machine's Python, never one that uv would download
export UV_PYTHON_DOWNLOADS := never

.PHONY: demo test lint test-latest test-lowest bench bench-retarget peer-venv sample-data install sysdeps lock lock-upgrade clean help

help:
	@echo "make demo          create .venv from uv.lock if needed, run every stage on sample_data/ into $(DEMO)/"
	@echo "make test          run the test suite (in .venv, installed from uv.lock)"
	@echo "make lint          ruff over the code, tests and benchmarks (config in pyproject.toml)"
	@echo "make test-latest   the suite in $(LATEST) with the newest versions pyproject.toml allows (early warning)"
	@echo "make test-lowest   the same with the oldest versions the lower bounds allow"
	@echo "make bench         run the benchmarks in bench/"
	@echo "make peer-venv     create $(PEER)/ with dex-retargeting (the retargeting benchmark's peer; make install leaves it alone)"
	@echo "make bench-retarget handpipe vs dex-retargeting on every mode, 10,000 frames (peer rows skipped without $(PEER)/)"
	@echo "make lock          update uv.lock after a change to pyproject.toml (keeps the other pins)"
	@echo "make lock-upgrade  re-pin every dependency to the newest allowed release"
	@echo "make sample-data   regenerate sample_data/ (deterministic)"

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

$(UV):
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || \
	  { echo "error: handpipe needs Python >= 3.11, found: $$($(PYTHON) --version 2>&1); run e.g. make PYTHON=python3.12" >&2; exit 1; }
	$(PYTHON) -m venv $(UVDIR)
	$(UVDIR)/bin/python -m pip install -q --disable-pip-version-check "uv==$(UV_VERSION)"

# --locked: refuse to install when uv.lock no longer matches pyproject.toml (run `make lock`).
# --compile-bytecode: write every package's .pyc at install time, as pip does; uv does not by default, and
# where PYTHONDONTWRITEBYTECODE is set (containers, CI) Python would then compile typer, rich, pandas ...
# from source in every process: 0.1-1 s of start-up per command (bench/bench_startup.py).
# A new .venv takes ~2.9 GB (Open3D 0.9, Rerun 0.5, pyarrow, OpenCV, scipy ...): say so before the install runs
# out of space half-way (uv hard-links from its cache when both share a disk, so the cache adds little).
NEED_MB := 3300
$(STAMP): pyproject.toml uv.lock Makefile | $(UV)
	@if [ ! -d $(VENV) ]; then \
	  free=$$(df -Pm . | awk 'NR==2 {print $$4}'); \
	  if [ -n "$$free" ] && [ "$$free" -lt $(NEED_MB) ]; then \
	    echo "error: creating $(VENV) needs about $(NEED_MB) MB free on the disk of $$(pwd), found $$free MB; free some space and run make again" >&2; exit 1; \
	  fi; \
	fi
	$(UV) sync --locked --extra test --python $(PYTHON) --compile-bytecode
	@touch $(STAMP)

# handpipe's own modules too (an edited file is recompiled in memory until the next install)
install: sysdeps $(STAMP)
	@$(PY) -m compileall -q pipeline stages schemas

lock: | $(UV)
	$(UV) lock --python $(PYTHON)

lock-upgrade: | $(UV)
	$(UV) lock --upgrade --python $(PYTHON)

# A throw-away venv with the newest releases the version ranges allow, then the suite; .ci/test_latest.py
# prints which packages are newer than uv.lock and which tests fail with them. Not part of .ci/run.
test-latest: sysdeps | $(UV)
	rm -rf $(LATEST)
	$(UV) venv -q --python $(PYTHON) $(LATEST)
	$(UV) pip install -q --python $(LATEST)/bin/python --resolution highest --compile-bytecode -e '.[test]'
	$(LATEST)/bin/python .ci/test_latest.py

# The same with the OLDEST versions the lower bounds allow: checks that pyproject's lower bounds are true.
test-lowest: sysdeps | $(UV)
	rm -rf .venv-lowest
	$(UV) venv -q --python $(PYTHON) .venv-lowest
	$(UV) pip install -q --python .venv-lowest/bin/python --resolution lowest-direct --compile-bytecode -e '.[test]'
	.venv-lowest/bin/python .ci/test_latest.py

test: install
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check pipeline stages schemas tests bench sample_data

bench: install
	@set -e; for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b; done

# The retargeting benchmark's peer, dex-retargeting, in its own venv: it is no dependency of handpipe, and
# `make install` (an exact uv sync) would remove it from .venv.  torch first, pinned to a CPU build (dex-retargeting
# imports torch without declaring it, and a plain `pip install torch` can pull a multi-GB CUDA build); then
# dex-retargeting with torch held where it is.  Without a local CPU wheel, point pip at one, e.g.
# make peer-venv PEER_PIP_ARGS="--index-url URL-OF-A-CPU-TORCH-INDEX".
PEER := .venv-peer
PEER_PYTHON ?= python3.11
PEER_TORCH ?= 2.13.0+cpu
PEER_DEX ?= 0.5.0
PEER_PIP_ARGS ?=
peer-venv: $(PEER)/.installed

$(PEER)/.installed:
	$(PEER_PYTHON) -m venv $(PEER)
	$(PEER)/bin/pip install -q $(PEER_PIP_ARGS) "torch==$(PEER_TORCH)"
	echo "torch==$(PEER_TORCH)" > $(PEER)/constraints.txt
	$(PEER)/bin/pip install -q -c $(PEER)/constraints.txt "dex_retargeting==$(PEER_DEX)"
	$(PEER)/bin/python -c "import torch, dex_retargeting.optimizer"
	@touch $@

# handpipe from .venv, dex-retargeting from $(PEER)/ (each in a fresh process per mode); ~4 min on a 2-core host at load 3
bench-retarget: install
	$(PY) bench/bench_retarget.py

sample-data: install
	$(PY) sample_data/make_sample_data.py

# The whole pipeline on the simulated session in sample_data/ (5 subjects x 14 grasps).
demo: install
	@rm -rf $(DEMO) $(KPDEMO)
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
	@# glove calibration from the camera (docs/calibration.md): the synchronised session of sample_data/sync/
	@rm -rf $(DEMO_SYNC)
	$(HP) ingest glove sample_data/sync/glove --out $(DEMO_SYNC)
	$(HP) ingest rgbd sample_data/sync/rgbd --out $(DEMO_SYNC)
	$(HP) fit sync --in $(DEMO_SYNC) --no-drift  # 35 s of motion: too short to see a clock drift
	$(HP) fit glove-calibration --in $(DEMO_SYNC)
	$(HP) ingest glove sample_data/sync/glove --out $(DEMO_SYNC)/recalibrated --calibration $(DEMO_SYNC)/glove_calibration/S1.json
	@# keypoint path: a tracker's 3D keypoints of the simulator's true hand (2 mm noise) -> joint angles -> synergies
	$(HP) simulate --out $(KPDEMO)/session --subjects 2 --grasps cylinder_d40:hold,sphere_d55:handle,pen:write --no-rgbd --keypoints
	$(HP) ingest glove $(KPDEMO)/session/glove --out $(KPDEMO)
	$(HP) ingest keypoints $(KPDEMO)/session/keypoints --out $(KPDEMO)
	$(HP) fit hand-model --in $(KPDEMO)
	$(HP) fit synergies --in $(KPDEMO) --table hand_model --name keypoints
	$(HP) fit synergies --in $(KPDEMO) --name glove
	$(HP) fit compare-synergies $(KPDEMO)/synergies/glove $(KPDEMO)/synergies/keypoints
	$(HP) report --in $(KPDEMO)
	@echo
	@echo "dataset:  $(DEMO)/   (every stage run is recorded in $(DEMO)/manifest.json)"
	@echo "Rerun:    rerun $(DEMO)/report/handpipe.rrd"
	@echo "report:   $(DEMO)/report/html/index.html"
	@echo "glove calibrated from the camera: $(DEMO_SYNC)/glove_calibration/ (re-ingested: $(DEMO_SYNC)/recalibrated/)"
	@echo "keypoints: $(KPDEMO)/ (rerun $(KPDEMO)/report/handpipe.rrd: keypoint skeleton beside the glove's)"

clean:
	rm -rf $(DEMO) $(DEMO_SYNC) $(KPDEMO) $(LATEST) .venv-lowest build dist *.egg-info
