# casstereo developer targets. Every tool runs from the virtualenv by path
# ($(VENV)/bin/...), so nothing needs to be sourced or activated.
#
#   make venv   create/refresh the virtualenv (fast when nothing changed)
#   make test   run the test suite
#   make demo   run the end-to-end demo into out/demo
#   make clean  remove build, colcon and demo outputs (keeps the venv)
#   make distclean  clean, and remove the virtualenv too
#
# VENV may point elsewhere, e.g. `make venv VENV=/tmp/casstereo-venv`.

PYTHON ?= python3
VENV ?= .venv
VENV_ABS := $(abspath $(VENV))
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.casstereo-installed

# Files whose change calls for a reinstall: the pins, the packaging, and
# the data files that setup.py copies into $(VENV)/share and $(VENV)/lib.
INSTALL_INPUTS := requirements.txt setup.py setup.cfg package.xml \
	$(wildcard resource/* launchers/* config/*.yaml launch/*.py bags/*/*)

# The pip-installed ROS 2 packages keep their ament index in the venv.
export AMENT_PREFIX_PATH := $(VENV_ABS)

.PHONY: venv test demo clean distclean

venv: $(STAMP)

$(STAMP): $(INSTALL_INPUTS)
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --upgrade pip
	$(VPY) -m pip install -r requirements.txt
	$(VPY) -m pip install --no-deps --no-build-isolation -e .
	@# setuptools' editable wheels leave data_files out, so put the ament
	@# marker, package.xml and config/launch files into $(VENV)/share and
	@# the launchers into $(VENV)/lib/casstereo_ros too (what `pip install .`
	@# would do): get_package_share_directory and `ros2 run` work.
	$(VPY) -W ignore setup.py -q install_data --install-dir=$(VENV_ABS)
	touch $@

test: venv
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST $(VPY) -m pytest -q --durations=15 test

demo: venv
	$(VENV)/bin/casstereo demo --out out/demo

clean:
	rm -rf out build install log dist .pytest_cache *.egg-info
	for d in $(wildcard casstereo_core casstereo_ros test launch); do \
		find $$d -name __pycache__ -type d -prune -exec rm -rf {} +; \
	done

distclean: clean
	rm -rf $(VENV)
