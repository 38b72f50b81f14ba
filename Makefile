# The two set-up commands of the README: `make demo` and `make test`.
# Each one installs everything it needs on a fresh Debian/Ubuntu machine (system packages
# included), into a virtual environment in .venv, then runs.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# Shared libraries that the wheels load but do not ship: libusb-1.0-0, libegl1 and libgl1 (libGL,
# and through it libX11 and libxcb) for Open3D's wheel, libgl1 for pymeshlab's too, libgomp1 for
# numba's OpenMP threading layer. FFmpeg's libraries ship inside PyAV's wheel.
SYSTEM_PACKAGES := libusb-1.0-0 libegl1 libgl1 libgomp1
# chromium: the test that renders WS/report.html in a real headless browser (test only).
TEST_SYSTEM_PACKAGES := chromium

.PHONY: demo test system venv lint lock clean

system:
	@missing=""; for p in $(SYSTEM_PACKAGES) $(EXTRA_SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

# `$(call pip,ARGS)`: pip -q ARGS in the venv; stops make when pip fails (its whole log is shown),
# else shows its output less the "WARNING: Location ... is ignored" lines (find-links folders named
# by some machines' pip configuration that do not exist there).
define pip
	@echo "pip $(1)"
	@$(PY) -m pip -q $(1) >$(VENV)/pip.log 2>&1 || { cat $(VENV)/pip.log; exit 1; }
	@grep -v "^WARNING: Location" $(VENV)/pip.log || true
endef

# The dependencies come from requirements.lock (exact versions and their hashes: what the tests
# passed with), resolved for Linux x86_64, CPython 3.11. On another machine (an ARM laptop) it
# cannot apply (open3d-cpu has x86_64 wheels only): there the ranges of pyproject.toml are used.
LOCKED := $(shell [ "$$(uname -s)-$$(uname -m)" = Linux-x86_64 ] && echo yes)

$(STAMP): pyproject.toml requirements.lock
	$(MAKE) system
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(call pip,install --upgrade pip)
ifeq ($(LOCKED),yes)
	$(call pip,install --require-hashes -r requirements.lock)
	$(call pip,install --no-deps -e .)
else
	@echo "not Linux x86_64: requirements.lock does not apply here, installing the newest versions pyproject.toml allows"
	$(call pip,install -e '.[test]')
endif
	$(PY) -c "import sfm_face, pycolmap, cv2, open3d, numba, typer, pytest"
	touch $(STAMP)

venv: $(STAMP)

## The main job: render the embedded sample and reconstruct it (see README).
demo: $(STAMP)
	$(VENV)/bin/sfm-face demo -o work/demo

## The tests: lint, then pytest (what .ci/run runs) on TEST_WORKERS processes (pytest-xdist; a test file
## stays on one worker; the shared fixtures are built once, tests/conftest.py). TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(MAKE) system EXTRA_SYSTEM_PACKAGES="$(TEST_SYSTEM_PACKAGES)"
	$(VENV)/bin/ruff check sfm_face tests scripts
	$(PY) -m pytest -q --durations=15 -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check sfm_face tests scripts

## Recompile requirements.lock from pyproject.toml (runtime dependencies + the test extra) for Linux
## x86_64 (glibc >= 2.35), CPython 3.11, with uv in a throwaway venv. Keeps the pins it has (adds or
## drops what pyproject.toml changed); `make lock LOCK_ARGS=--upgrade` moves every pin to the newest
## release (run scripts/check_drift.sh first), `LOCK_ARGS="-c FILE"` pins to FILE (a `pip freeze --all`).
UV_VERSION ?= 0.13.15
LOCK_ARGS  ?=
lock:
	@set -e; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	$(PYTHON) -m venv "$$tmp/uv"; \
	"$$tmp/uv/bin/python" -m pip install -q uv==$(UV_VERSION) 2>&1 | grep -v "^WARNING: Location" || true; \
	test -x "$$tmp/uv/bin/uv"; \
	if [ -f requirements.lock ]; then cp requirements.lock "$$tmp/requirements.lock"; fi; \
	"$$tmp/uv/bin/uv" pip compile pyproject.toml --extra test --generate-hashes --no-header \
	  --python-version 3.11 --python-platform x86_64-manylinux_2_35 $(LOCK_ARGS) -o "$$tmp/requirements.lock"; \
	{ echo "# The exact versions (and their hashes) that make venv/test/demo install: sfm-face's runtime"; \
	  echo "# dependencies plus its test extra, resolved for Linux x86_64 (manylinux_2_35: glibc >= 2.35,"; \
	  echo "# Debian 12 / Ubuntu 22.04 or newer), CPython 3.11. By hand: pip install --require-hashes -r"; \
	  echo "# requirements.lock, then pip install --no-deps . (other platforms: pip install ., docs/install.md)."; \
	  echo "# Regenerate: make lock (keeps these pins, follows pyproject.toml), make lock LOCK_ARGS=--upgrade"; \
	  echo "# (newest releases; check them first with scripts/check_drift.sh). Written by uv $(UV_VERSION):"; \
	  echo "#   uv pip compile pyproject.toml --extra test --generate-hashes --python-version 3.11 \\"; \
	  echo "#     --python-platform x86_64-manylinux_2_35$(if $(LOCK_ARGS), $(LOCK_ARGS))"; \
	  cat "$$tmp/requirements.lock"; } > requirements.lock
	@echo "requirements.lock: $$(grep -c '^[A-Za-z0-9]' requirements.lock) packages"

clean:
	rm -rf $(VENV) work .pytest_cache
