# Set-up and the two everyday jobs. `make demo` and `make test` each install what they
# need on a fresh Debian machine (system packages when run as root, then a venv).
VENV ?= .venv
PY := $(VENV)/bin/python
# The newest LeRobot needs Python 3.12: its own venv, where the LeRobot-facing tests run again.
# python3.12 on the PATH, else pyenv's newest 3.12 (pyenv's shim for a version that is not
# selected does not run), as the real interpreter's path.
FIND_PYTHON312 := import sys; sys.version_info[:2] == (3, 12) and print(sys.executable)
PYTHON312 ?= $(or $(shell python3.12 -c '$(FIND_PYTHON312)' 2>/dev/null),$(shell \
	PYENV_VERSION=$$(pyenv versions --bare 2>/dev/null | grep '^3\.12' | tail -1) \
	python3 -c '$(FIND_PYTHON312)' 2>/dev/null),python3.12)
VENV312 ?= .venv312
APT_PACKAGES := xvfb xdotool libegl1 libgl1-mesa-dri iproute2 ffmpeg tmux openssl faketime
# The web console's tests drive Debian's Chromium (about 400 MB): only `make test` needs it.
TEST_APT_PACKAGES := $(APT_PACKAGES) chromium
export MUJOCO_GL ?= egl
# An editable install writes teledemo.egg-info into this checkout: installs into the two
# venvs (make -j2 test-deps) take turns at it rather than write it at once.
EDITABLE := flock .pip-install.lock

.PHONY: demo test test-fast test-deps system-deps test-system-deps venv bench lint-imports

define apt_install
	@if ! dpkg -s $(1) >/dev/null 2>&1; then \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
		$$SUDO apt-get update && $$SUDO apt-get install -y --no-install-recommends $(1); \
	fi
endef

system-deps:
	$(call apt_install,$(APT_PACKAGES))

test-system-deps:
	$(call apt_install,$(TEST_APT_PACKAGES))

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(EDITABLE) $(PY) -m pip install -e '.[test,bench]'
	touch $@

# LeRobot (and torch) only for the tests and the export: the demo does not need them.
$(VENV)/.lerobot: $(VENV)/.installed
	$(EDITABLE) $(PY) -m pip install -e '.[test,bench,lerobot]'
	touch $@

$(VENV312)/.installed: pyproject.toml
	@$(PYTHON312) -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null || \
		{ echo "make test needs Python 3.12 for the newest LeRobot: set PYTHON312=/path/to/python3.12" >&2; exit 1; }
	$(PYTHON312) -m venv $(VENV312)
	$(VENV312)/bin/python -m pip install --upgrade pip
	$(EDITABLE) $(VENV312)/bin/python -m pip install -e '.[test,bench,lerobot]'
	touch $@

venv: $(VENV)/.installed

demo: system-deps venv
	$(VENV)/bin/teledemo launch launch.yaml --set input.device=scripted --episodes 3 --data data

# The Debian packages and the two virtualenvs install side by side (each mostly waits on
# downloads and disk): about half the time of one after the other.
test-deps: test-system-deps venv $(VENV)/.lerobot $(VENV312)/.installed

test:
	$(MAKE) -j2 test-deps
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports --no-cache
	$(PY) -m pytest -q --durations=15
	$(VENV312)/bin/python -m pytest -q -m lerobot --durations=10

# The edit-test loop: the tests that start no process (no rig, browser or subprocess).
test-fast: venv
	$(PY) -m pytest -q -m "not slow" --durations=5

# A wrong import fails with the two modules' names (pyproject.toml: tool.importlinter).
lint-imports: venv
	$(VENV)/bin/lint-imports --no-cache

# make bench [BENCH=NAME]: one bench (default rig), with what the baselines need installed
# first: LeRobot in both venvs (the rig's baseline is LeRobot 0.7.1's recorder, in .venv312;
# the export and leader-follower benches measure against the LeRobot of their venv).
BENCH ?= rig
bench: system-deps $(VENV)/.lerobot $(VENV312)/.installed
	$(VENV)/bin/teledemo bench $(BENCH)
