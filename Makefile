# shlight: two commands for users (`make demo`, `make test`), plus extension/bench/test-all for developers.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.shlight-requirements-stamp

#: the other Blender LTS releases the suite runs on, each in its own environment (.venv-4.2, .venv-4.5) built
#: from requirements-<version>.txt; `make test` is 5.0.1 in .venv
OTHER_BLENDERS := 4.2 4.5

.PHONY: setup sysdeps test demo extension bench clean test-all $(addprefix setup-,$(OTHER_BLENDERS)) \
	$(addprefix test-,$(OTHER_BLENDERS))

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

# make test-4.2 / make test-4.5: the same suite under that Blender LTS (bpy wheel) in .venv-<version>
.venv-%/.shlight-requirements-stamp: requirements-%.txt
	@test -x .venv-$*/bin/python || $(PYTHON) -m venv .venv-$*
	.venv-$*/bin/python -m pip install -q -r requirements-$*.txt
	@touch $@

define other_blender
setup-$(1): sysdeps .venv-$(1)/.shlight-requirements-stamp
test-$(1): setup-$(1)
	.venv-$(1)/bin/python -m pytest blender_tests
endef
$(foreach v,$(OTHER_BLENDERS),$(eval $(call other_blender,$(v))))

# every supported Blender, one after the other (each suite runs even when an earlier one failed)
test-all:
	@status=0; for t in test $(addprefix test-,$(OTHER_BLENDERS)); do \
	  echo "== make $$t"; $(MAKE) --no-print-directory $$t || status=1; done; exit $$status

demo: setup
	$(PY) docs/examples/demo.py --out out

extension: setup
	$(PY) tools/build_extension.py --out dist

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf out dist build/wheels .pytest_cache  # the environments stay (.venv, .venv-4.2, .venv-4.5)
