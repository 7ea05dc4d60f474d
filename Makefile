# shlight: two commands for users (`make demo`, `make test`), plus extension/bench for developers.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.shlight-requirements-stamp

.PHONY: setup sysdeps test demo extension bench clean

# Mesa EGL + llvmpipe: Blender's gpu module needs them in background mode.
sysdeps:
	@dpkg -s libegl1 libgl1-mesa-dri >/dev/null 2>&1 || { \
	  echo "installing libegl1 libgl1-mesa-dri (headless GPU for Blender)"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libegl1 libgl1-mesa-dri; }

$(STAMP): requirements.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.txt
	@touch $(STAMP)

setup: sysdeps $(STAMP)

test: setup
	$(PY) -m pytest blender_tests

demo: setup
	$(PY) docs/examples/demo.py --out out

extension: setup
	$(PY) tools/build_extension.py --out dist

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf out dist build/wheels .pytest_cache
