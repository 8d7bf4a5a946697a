# The two commands of the README:
#   make demo   - set up everything, then run the whole story on the simulated robot
#   make test   - set up everything, then run the test suite
# Set-up is idempotent: a venv in .venv with the pinned CPU torch wheel first
# (a looser requirement can pull a multi-GB CUDA build), then edgecomp with
# all extras; Debian tools the tests drive (mbpoll, socat, can-utils, chromium) when
# they are missing and apt-get is available.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
TORCH  := torch==2.13.0

.PHONY: demo test setup system-deps clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

system-deps:
	@missing=""; for t in mbpoll socat slcan_attach chromium; do command -v $$t >/dev/null 2>&1 || missing="$$missing $$t"; done; \
	if [ -n "$$missing" ]; then \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages for:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mbpoll socat can-utils chromium >/dev/null; \
	  else \
	    echo "warning: missing$$missing; install Debian packages mbpoll socat can-utils chromium (tests that drive them will fail or skip)"; \
	  fi; \
	fi

demo: setup
	$(BIN)/edgecomp demo --out-dir out/demo --force

test: setup system-deps
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) out .pytest_cache
