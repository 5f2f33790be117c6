# vkd: one-command set-up, demo and tests. Every target installs what it needs (idempotent).
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
WS     := ros2_ws
# pytest-xdist workers of `make test`; each takes whole test files (--dist loadfile) in the order tests/conftest.py
# sets (longest first; --no-loadscope-reorder keeps it), each with its own ROS domain
TEST_WORKERS ?= 3
PKGS   := vkd_env vkd_policy vkd_train
PKG_META := $(foreach p,$(PKGS),$(WS)/src/$(p)/package.xml $(WS)/src/$(p)/setup.py $(WS)/src/$(p)/setup.cfg)

# Stamps: a second `make setup` only compares timestamps (seconds, no network).
DEPS_STAMP  := $(VENV)/.vkd-deps
BUILD_STAMP := $(WS)/install/.vkd-build
SHIM_STAMP  := $(VENV)/.vkd-shim

.PHONY: help setup demo test test-fast clean distclean

help:
	@echo "make demo   - set up if needed, then run the main vkd pipeline"
	@echo "make test   - set up if needed, then run the test suite"
	@echo "make setup  - create .venv, install pinned dependencies, build the ROS 2 workspace"
	@echo "afterwards: source .venv/bin/activate   (puts vkd, ros2 and the workspace on your path)"

setup: $(DEPS_STAMP) $(BUILD_STAMP) $(SHIM_STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(DEPS_STAMP): requirements.txt $(PKG_META) | $(PY)
	$(PY) -m pip install --quiet --progress-bar off -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation $(foreach p,$(PKGS),-e $(WS)/src/$(p))
	touch $@

$(BUILD_STAMP): $(DEPS_STAMP) $(PKG_META)
	cd $(WS) && ../$(VENV)/bin/colcon --log-base log build --symlink-install
	touch $@

$(SHIM_STAMP): tools/ros2 tools/activate_hook.sh $(DEPS_STAMP)
	bash tools/install_shim.sh $(VENV)
	touch $@

demo: setup
	bash -c 'source $(VENV)/bin/activate && vkd demo'

test: setup
	bash -c 'source $(VENV)/bin/activate && python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder tests'

test-fast: setup
	bash -c 'source $(VENV)/bin/activate && python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not slow" tests'

clean:
	rm -rf $(WS)/build $(WS)/install $(WS)/log

distclean: clean
	rm -rf $(VENV)
