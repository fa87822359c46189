# dist-recon: the README's two commands are `make demo` and `make test`.
SHELL := /bin/bash
PY_BOOT ?= $(shell for p in python3.12 /root/.pyenv/versions/3.12.*/bin/python3.12 python3; do command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null && { command -v $$p; break; }; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-all bench demo clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@# Open3D's wheel links against libusb-1.0 at import time.
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi
	@test -x $(PY) || $(PY_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

test: setup
	$(PY) -m pytest -m "not slow" -n 2 --timeout=600

test-all: setup
	$(PY) -m pytest -n 2 --timeout=1800

bench: setup
	$(VENV)/bin/dist-bench renderer --out bench_out

demo: setup
	@if [ -f models/chair/specs.json ]; then \
		$(VENV)/bin/dist-recon examples/demo; \
	else \
		echo "make demo: the pipeline is here but the shipped chair prior (models/chair) is not yet;"; \
		echo "  with your own prior: $(VENV)/bin/dist-recon examples/demo prior_dir=<folder in DeepSDF layout>"; \
	fi

clean:
	rm -rf $(VENV) bench_out .pytest_cache
