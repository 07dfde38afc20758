# Set-up and the two everyday jobs. `make demo` and `make test` each install what they
# need on a fresh Debian machine (system packages when run as root, then a venv).
VENV ?= .venv
PY := $(VENV)/bin/python
APT_PACKAGES := xvfb xdotool libegl1 libgl1-mesa-dri iproute2 ffmpeg tmux openssl
export MUJOCO_GL ?= egl

.PHONY: demo test system-deps venv bench lint

system-deps:
	@if ! dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
		$$SUDO apt-get update && $$SUDO apt-get install -y --no-install-recommends $(APT_PACKAGES); \
	fi

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[test,bench]'
	touch $@

# LeRobot (and torch) only for the tests and the export: the demo does not need them.
$(VENV)/.lerobot: $(VENV)/.installed
	$(PY) -m pip install -e '.[test,bench,lerobot]'
	touch $@

venv: $(VENV)/.installed

demo: system-deps venv
	$(VENV)/bin/teledemo launch launch.yaml --set input.device=scripted --episodes 3 --data data

test: system-deps venv $(VENV)/.lerobot
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

bench: system-deps venv
	$(VENV)/bin/teledemo bench rig
