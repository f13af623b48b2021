# The README's two commands: `make demo` (the main job) and `make test` (the tests).
# Both set everything up from a fresh clone: Debian libraries, .venv with the pinned requirements, the package.

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo_out

# DDS stays on this machine (no multicast discovery on the network) and in a domain of this run's own.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 80 + 10 )))

.PHONY: all setup sysdeps test demo bench lint clean

all: test

setup: $(STAMP)

# open3d needs libusb-1.0; the colcon layout test needs Debian's colcon and its ROS plugin.
sysdeps:
	@bash scripts/sysdeps.sh

$(STAMP): requirements.txt setup.py | sysdeps
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -r requirements.txt
	$(BIN)/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

test: $(STAMP) sysdeps
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q test

demo: $(STAMP) sysdeps
	$(BIN)/python -m lpr_ros.demo --out $(DEMO_DIR)

bench: $(STAMP) sysdeps
	$(BIN)/lpr bench

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build install log $(DEMO_DIR) .pytest_cache
