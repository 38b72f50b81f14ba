# The two set-up commands of the README: `make demo` and `make test`.
# Each one installs everything it needs on a fresh Debian/Ubuntu machine (system packages
# included), into a virtual environment in .venv, then runs.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# libusb-1.0-0 and libgomp1: needed by Open3D's wheel; ffmpeg libraries ship inside PyAV's wheel.
SYSTEM_PACKAGES := libusb-1.0-0 libgomp1 libgl1
# chromium: the test that renders WS/report.html in a real headless browser (test only).
TEST_SYSTEM_PACKAGES := chromium

.PHONY: demo test system venv lint clean

system:
	@missing=""; for p in $(SYSTEM_PACKAGES) $(EXTRA_SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) system
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -m pip install -q -e '.[test]' 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -c "import sfm_face, pycolmap, cv2, open3d, numba, typer, pytest"
	touch $(STAMP)

venv: $(STAMP)

## The main job: render the embedded sample and reconstruct it (see README).
demo: $(STAMP)
	$(VENV)/bin/sfm-face demo -o work/demo

## The tests: lint, then pytest (what .ci/run runs).
test: $(STAMP)
	$(MAKE) system EXTRA_SYSTEM_PACKAGES="$(TEST_SYSTEM_PACKAGES)"
	$(VENV)/bin/ruff check sfm_face tests scripts
	$(PY) -m pytest -q --durations=15

lint: $(STAMP)
	$(VENV)/bin/ruff check sfm_face tests scripts

clean:
	rm -rf $(VENV) work .pytest_cache
