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
# Large clouds arrive whole over shared memory (config/fastdds_large_data.xml; Fast DDS 2.14 reads this name only).
export FASTRTPS_DEFAULT_PROFILES_FILE ?= $(CURDIR)/config/fastdds_large_data.xml

# `make test-compat`: the tests that need no rclpy, in a venv with Ubuntu 24.04's numpy (python3-numpy 1.26.4) and
# the other pins relaxed where they demand numpy 2 (map-closures 2.2 -> 2.0.2); no ROS wheels in it. Under build/ (ignored).
COMPAT := build/venv-compat
COMPAT_NUMPY ?= 1.26.4
ROS_TESTS := rclpy|RosClient|NodeProcess|run_node_to_exit|sensor_msgs|lpr_ros\.live|lpr_ros\.node|lpr_ros\.player|lpr_ros\.demo

.PHONY: all setup sysdeps test test-compat demo bench soak lint clean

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

$(COMPAT)/.installed: requirements.txt
	@test -x $(COMPAT)/bin/python || $(PYTHON) -m venv $(COMPAT)
	grep -v -E '^(numpy|ros-jazzy-)' requirements.txt | sed 's/^map-closures==.*/map-closures==2.0.2/' > $(COMPAT)/requirements.txt
	echo "numpy==$(COMPAT_NUMPY)" > $(COMPAT)/constraints.txt
	$(COMPAT)/bin/pip install --quiet --disable-pip-version-check -r $(COMPAT)/requirements.txt -c $(COMPAT)/constraints.txt
	@touch $@

test-compat: $(COMPAT)/.installed sysdeps
	$(COMPAT)/bin/python -c "import numpy, sys; assert numpy.__version__ == '$(COMPAT_NUMPY)', numpy.__version__; print('numpy', numpy.__version__, 'python', sys.version.split()[0])"
	$(COMPAT)/bin/python -m pytest -q $$(grep -L -E '$(ROS_TESTS)' test/test_*.py)

demo: $(STAMP) sysdeps
	$(BIN)/python -m lpr_ros.demo --out $(DEMO_DIR)

bench: $(STAMP) sysdeps
	$(BIN)/lpr bench

# Robustness figures for the README (about 25 minutes): fuzz, overload, kill -9 during saves, a 100k-keyframe
# restart, large clouds over DDS. Each prints its own JSON line or table.
soak: $(STAMP) sysdeps
	$(BIN)/python -m lpr_ros.benchmarks.soak fuzz --messages 10000 --live 500
	$(BIN)/python -m lpr_ros.benchmarks.soak overload --minutes 5 --factor 3
	$(BIN)/python -m lpr_ros.benchmarks.database soak --runs 50
	$(BIN)/python -m lpr_ros.benchmarks.soak restart --keyframes 100000
	$(BIN)/python -m lpr_ros.benchmarks.transport --scans 300

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build install log $(DEMO_DIR) .pytest_cache
