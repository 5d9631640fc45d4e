# Set-up and entry points. `make demo` and `make test` work on a fresh clone: they create .venv,
# install the project with its extras and the Debian packages it needs (when run as root), then run.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
# open3d needs libusb; off-screen rendering needs Mesa EGL/GL (legacy visualizer) and Vulkan (Filament); LightGBM needs libgomp.
DEB_PACKAGES := libusb-1.0-0 libgomp1 libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libvulkan1 mesa-vulkan-drivers
STAMP  := $(VENV)/.installed
# torch build: auto (CPU unless an NVIDIA GPU answers nvidia-smi) | cpu | gpu | none; see tools/setup_env.py
TORCH  ?= auto
PYTEST_ARGS ?=

.PHONY: all setup system-packages test test-all demo bench clean help table1 real browser test-browser

help:
	@echo "make demo      run the whole pipeline on sample_data/ and print where the report is"
	@echo "make test      run the fast test suite (set-up included)"
	@echo "make test-all  also the slow cases"
	@echo "make bench     run every lt-bench case (lt-bench --all)"
	@echo "make test-browser  install Debian chromium (as root) and load the report in it headless"
	@echo "make table1    the paper's Table 1 on the 14-campaign benchmark preset (about 1.5 h on 2 cores)"
	@echo "make real      import, segment, transfer and score the real frames in ../shared/data -> docs/results/real_frames.md"

setup: $(STAMP)

system-packages:
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing Debian packages:$$missing"; \
	    (apt-get install -y -q --no-install-recommends $$missing >/dev/null 2>&1 || \
	     (apt-get update -q >/dev/null && apt-get install -y -q --no-install-recommends $$missing >/dev/null)) || \
	     { echo "error: apt-get could not install:$$missing"; exit 1; }; \
	  else \
	    echo "error: missing Debian packages:$$missing"; \
	    echo "       install them with: sudo apt-get install$$missing"; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml tools/setup_env.py
	@$(MAKE) --no-print-directory system-packages
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PY) tools/setup_env.py --torch $(TORCH)
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n 2 $(PYTEST_ARGS)

test-all: $(STAMP)
	$(PY) -m pytest -q -n 2 $(PYTEST_ARGS)

demo: $(STAMP)
	$(VENV)/bin/lt-pipeline sample_data/demo.toml

# The paper's Table 1 on the benchmark preset (14 campaigns; about 1.5 h on 2 cores): table1_out/.
table1: $(STAMP)
	$(VENV)/bin/lt-pipeline sample_data/table1.toml

# The real-data scorecard (lt-evaluate --boxes) on KITTI 000000-000002 and the nuScenes keyframe in
# ../shared/data: work files in real_out/ (git-ignored), the result page docs/results/real_frames.md.
real: $(STAMP)
	$(PY) -m tools.real_frames

bench: $(STAMP)
	$(VENV)/bin/lt-bench --all

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info demo_out

# The report's browser test (tests/test_report_browser.py) needs Debian's chromium; without it the
# test skips and says so. `make browser` installs it (as root), `make test-browser` also runs the test.
browser:
	@command -v chromium >/dev/null 2>&1 || $(MAKE) --no-print-directory system-packages DEB_PACKAGES=chromium

test-browser: $(STAMP) browser
	$(PY) -m pytest -q tests/test_report_browser.py $(PYTEST_ARGS)
