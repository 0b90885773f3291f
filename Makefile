# Two entry points (see README): `make demo` sets up and runs a rig job through the service on the bundled
# example; `make test` sets up and runs the whole test suite. Both are idempotent and reuse what is installed.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BLENDER_VENV := .venv-blender
APT_PACKAGES := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri chromium
NODE_DIR := services/assets/node

.PHONY: setup demo test system-packages python node blender

setup: system-packages python node

system-packages:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi

$(VENV)/.installed: pyproject.toml docker/requirements.lock
	[ -x $(VENV)/bin/python ] || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip==26.0.1 || true
	# torch first, from the CPU wheel; every later step installs with --no-deps so nothing re-resolves it.
	$(VENV)/bin/pip install -q torch==2.13.0
	$(VENV)/bin/pip install -q --no-deps -r docker/requirements.lock
	$(VENV)/bin/pip install -q --no-deps --no-build-isolation -e .
	touch $@

python: $(VENV)/.installed

$(NODE_DIR)/node_modules/.installed: $(NODE_DIR)/package.json $(NODE_DIR)/package-lock.json
	cd $(NODE_DIR) && npm ci --silent --no-audit --no-fund
	touch $@

node: $(NODE_DIR)/node_modules/.installed

# Blender's Python module needs numpy<2, so it lives in its own venv; only the Blender import test uses it.
$(BLENDER_VENV)/.installed: tests/blender/requirements.txt
	[ -x $(BLENDER_VENV)/bin/python ] || $(PY) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install -q -r tests/blender/requirements.txt
	touch $@

blender: $(BLENDER_VENV)/.installed

demo: setup
	$(VENV)/bin/puppeteer3d demo

test: setup blender
	$(VENV)/bin/python -m pytest -q
