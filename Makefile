# hyperkin_ros: build, test and demo in a self-contained ROS 2 Jazzy venv.
#   make demo | make test     (both run the idempotent `make setup` first)
#   scripts/env.sh CMD ...    runs any command in the environment
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
.DEFAULT_GOAL := setup

PYTHON ?= python3
VENV   := .venv
ENV    := scripts/env.sh
LOCK   := requirements/lock.txt
CMAKE_FIX := $(abspath cmake/fix_opt_python.cmake)

STAMP_VENV := $(VENV)/.hyperkin-lock.stamp
STAMP_WS   := build/.hyperkin-workspace.stamp
SOURCES    := build/.hyperkin-sources

MSG_SRCS := $(wildcard hyperkin_msgs/msg/*.msg) hyperkin_msgs/CMakeLists.txt hyperkin_msgs/package.xml
PKG_SRCS := package.xml setup.py setup.cfg resource/hyperkin_ros $(CMAKE_FIX)

COLCON_ARGS := --symlink-install --base-paths . hyperkin_msgs \
	--cmake-args -DCMAKE_PROJECT_INCLUDE=$(CMAKE_FIX) \
	-DPython3_EXECUTABLE=$(abspath $(VENV))/bin/python -DBUILD_TESTING=OFF

# A fresh ROS domain per test run (1..101, from the shell's PID) and localhost-only
# discovery, so parallel runs and stale nodes do not cross-talk.
ROS_ISOLATION = export ROS_DOMAIN_ID=$${HYPERKIN_ROS_DOMAIN_ID:-$$(( $$$$ % 101 + 1 ))} \
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; echo "ROS_DOMAIN_ID=$$ROS_DOMAIN_ID (localhost only)"

.PHONY: setup test lint demo bench soak lock clean distclean FORCE

setup: $(STAMP_WS)

# 1. the venv, re-synced whenever the lock changes
$(STAMP_VENV): $(LOCK)
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -r $(LOCK)
	touch $@

# The list of package files (not their contents: --symlink-install links them).
# Rewritten only when a file is added or removed, so the build below reruns then.
$(SOURCES): FORCE
	@mkdir -p build
	@find hyperkin_ros config launch -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null \
	  | LC_ALL=C sort > $@.tmp || true
	@if cmp -s $@.tmp $@; then rm -f $@.tmp; else mv -f $@.tmp $@; fi

# 2. the colcon workspace (hyperkin_msgs + hyperkin_ros) and the console scripts on
#    the venv's PATH (editable install; pip -e skips data_files, the share lookups
#    find install/hyperkin_ros through AMENT_PREFIX_PATH)
$(STAMP_WS): $(STAMP_VENV) $(MSG_SRCS) $(PKG_SRCS) $(SOURCES)
	HYPERKIN_ENV_NO_WORKSPACE=1 $(ENV) colcon build $(COLCON_ARGS)
	$(ENV) python -m pip install --quiet --no-deps --no-build-isolation --use-pep517 -e .
	$(ENV) python -c "import rclpy, hyperkin_msgs.msg; print('setup ok: rclpy + hyperkin_msgs import')"
	touch $@

test: setup lint
	$(ROS_ISOLATION); $(ENV) python -m pytest test -q

# Lint with ruff (pinned in the lock, config in ruff.toml); needs only the venv.
lint: $(STAMP_VENV)
	$(ENV) ruff check hyperkin_ros test benchmarks scripts launch
	$(ENV) ruff format --check --quiet hyperkin_ros test benchmarks scripts launch

demo: setup
	$(ROS_ISOLATION); $(ENV) hyperkin_demo $(ARGS)

bench: setup
	@shopt -s nullglob; files=(benchmarks/[!_]*.py); \
	if [ $${#files[@]} -eq 0 ]; then echo "no benchmarks/*.py"; exit 0; fi; \
	$(ROS_ISOLATION); for f in "$${files[@]}"; do echo "== $$f"; $(ENV) python "$$f"; done

# The long soak of issue 7 (CI runs a 20 s version inside the tests): node at 1 kHz for
# SOAK_MINUTES minutes; prints RSS start/end/slope, backlog, latency p99 per window, loss.
SOAK_MINUTES ?= 10
soak: setup
	$(ROS_ISOLATION); $(ENV) python benchmarks/soak.py --minutes $(SOAK_MINUTES)

# Regenerate requirements/lock.txt from requirements/*.in (needs the registry).
lock:
	$(PYTHON) scripts/lock.py

clean:
	rm -rf build install log *.egg-info .pytest_cache

distclean: clean
	rm -rf $(VENV) .hypothesis
