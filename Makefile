# One command for set-up, one for the tests. Both install what they need themselves.
VENV ?= .venv
PYTHON := $(VENV)/bin/python
STAMP := $(VENV)/.ctrl_world_setup
SETUP_INPUTS := scripts/setup.sh requirements.txt setup.py setup.cfg package.xml

# Every test run stays on loopback and on its own ROS domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 90 + 10 )))
export ROS_DOMAIN_ID
# Headless offscreen rendering for the simulator (override with osmesa where EGL is absent).
MUJOCO_GL ?= egl
export MUJOCO_GL

.PHONY: setup test lint demo clean

setup: $(STAMP)

$(STAMP): $(SETUP_INPUTS)
	bash scripts/setup.sh

test: $(STAMP)
	@echo "ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) ROS_AUTOMATIC_DISCOVERY_RANGE=$(ROS_AUTOMATIC_DISCOVERY_RANGE)"
	$(PYTHON) -m pytest $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo 'pytest collected no tests: that is a failure'; fi; \
	  exit $$rc

# The virtual robot on the shipped default model, driven by a scripted client for a few
# seconds; records the episode and exports mp4 + contact sheet (paths are printed).
demo: $(STAMP)
	$(PYTHON) -m ctrl_world_ros.ros.demo $(DEMO_ARGS)

lint: $(STAMP)
	$(PYTHON) -m pytest test/test_flake8.py test/test_pep257.py

clean:
	rm -rf $(VENV) build *.egg-info
