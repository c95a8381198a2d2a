# Every target sets up its own environment first (a venv in .venv, torch pinned, libusb for open3d).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SETUP := $(VENV)/.setup-done

# Demo and data locations
DEMO_OUT ?= out/demo
WORKERS ?= 2

.PHONY: setup test test-fast demo clean

$(SETUP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV) $(PYTHON)
	@touch $@

setup: $(SETUP)

test: $(SETUP)
	$(PY) -m pytest -q

test-fast: $(SETUP)
	$(PY) -m pytest -q -m "not slow"

clean:
	rm -rf out runs .pytest_cache
