# warpgrasp: the README's quick start.  `make serve` | `make test`
# Both create .venv when missing, install (quick when nothing changed: a stamp keyed on the
# dependency files), and install the Debian packages the stack needs when they are missing.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
HOST ?= 127.0.0.1
PORT ?= 8000
# The PyTorch build checked on the project's machines; override for another platform or CUDA.
TORCH_SPEC ?= torch==2.14.1 torchvision==0.29.1
EXTRAS ?= dev,hf,realsense,sim,sam,ray
DEPS_HASH := $(shell cat pyproject.toml Makefile | sha1sum | cut -c1-12)
STAMP := $(VENV)/.installed-$(EXTRAS)-$(DEPS_HASH)

.PHONY: serve test fast lint format typecheck unit install system-deps test-deps zoo bench clean

serve: install
	$(VENV)/bin/warpgrasp serve --host $(HOST) --port $(PORT)

test: install lint typecheck unit

install: system-deps $(STAMP)

# open3d needs libusb-1.0 at import time; Debian's package provides it.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0; \
	fi

# The viewer tests render pages in headless Chromium (Debian's package); without it they skip
# and say why, so a machine without root still runs everything else.
test-deps:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  echo "installing Debian package chromium (viewer tests)"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  ( $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq chromium ) \
	    || echo "could not install chromium: the viewer's browser tests will skip"; \
	fi

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_SPEC)
	$(PY) -m pip install -q -e '.[$(EXTRAS)]'
	@rm -f $(VENV)/.installed-*
	@touch $@

lint: install
	$(VENV)/bin/ruff check warpgrasp tests bench
	$(VENV)/bin/ruff format --check warpgrasp tests bench

format: install
	$(VENV)/bin/ruff format warpgrasp tests bench
	$(VENV)/bin/ruff check --fix warpgrasp tests bench

typecheck: install
	$(VENV)/bin/mypy

# with coverage of warpgrasp/ (servers and CLI subprocesses included): below 85% fails
unit: install test-deps
	$(VENV)/bin/pytest --cov=warpgrasp --cov-report=term --cov-fail-under=85

# The fast tier: fakes at the seams (stub pipeline behind the real app, scripted transports),
# no servers or subprocesses, under a minute. `make test` runs it and the end-to-end tier.
fast: install
	$(VENV)/bin/pytest -m "not slow and not e2e"

# Rebuild the bundled category models from procedural meshes (deterministic).
zoo: install
	$(PY) -m warpgrasp.models.zoo.build

bench: install
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build *.egg-info
