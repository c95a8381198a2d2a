# Every target sets up its own environment first (a venv in .venv, torch pinned, libusb for open3d).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SETUP := $(VENV)/.setup-done

# Demo and data locations
DEMO_OUT ?= out/demo
WORKERS ?= 2

# VAE: DATA is a gtrefine output folder (holding <variant>/<seq>/), CKPT a train-vae checkpoint;
# VAE_ARGS adds options, e.g. VAE_ARGS="--out runs/vae-paper --resume".
DATA ?= out/gt
CONFIG ?= pipelines/vae/paper.toml
DEVICE ?= auto
CKPT ?= runs/latest/checkpoints/best.pt
SEQ ?= 08
FRAMES ?= 50
VAE_ARGS ?=

.PHONY: setup test test-fast demo clean train-vae eval-vae

$(SETUP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV) $(PYTHON)
	@touch $@

setup: $(SETUP)

test: $(SETUP)
	$(PY) -m pytest -q

test-fast: $(SETUP)
	$(PY) -m pytest -q -m "not slow"

train-vae: $(SETUP)
	$(PY) -m cdmodels.cli train-vae --config $(CONFIG) --data $(DATA) --device $(DEVICE) $(VAE_ARGS)

eval-vae: $(SETUP)
	$(PY) -m cdmodels.cli eval-vae --ckpt $(CKPT) --data $(DATA) --seq $(SEQ) --frames $(FRAMES) --device $(DEVICE) \
		--json $(CKPT:.pt=-table1-$(SEQ).json) $(VAE_ARGS)

clean:
	rm -rf out runs .pytest_cache
