# Every target sets up its own environment first (a venv in .venv, torch pinned, libusb for open3d).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SETUP := $(VENV)/.setup-done

GTREFINE := $(VENV)/bin/gtrefine
CDMODELS := $(VENV)/bin/cdmodels

# Demo: a synthetic drifting street, its ground truth built four ways, scored against the truth.
DEMO_OUT ?= out/demo
DEMO_FRAMES ?= 40
DEMO_FRAME ?= 20
WORKERS ?= 2
DEMO_ROOT := $(DEMO_OUT)/kitti
DEMO_GT := $(DEMO_OUT)/gt

# VAE: DATA is a gtrefine output folder (holding <variant>/<seq>/), CKPT a train-vae checkpoint;
# VAE_ARGS adds options, e.g. VAE_ARGS="--out runs/vae-paper --resume".
DATA ?= out/gt
CONFIG ?= pipelines/vae/paper.toml
DEVICE ?= auto
CKPT ?= runs/latest/checkpoints/best.pt
SEQ ?= 08
FRAMES ?= 50
VAE_ARGS ?=

.PHONY: setup test test-fast demo demo-gt demo-vae clean train-vae eval-vae

$(SETUP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV) $(PYTHON)
	@touch $@

setup: $(SETUP)

test: $(SETUP)
	$(PY) -m pytest -q

test-fast: $(SETUP)
	$(PY) -m pytest -q -m "not slow"

demo: demo-gt demo-vae

# A short CPU run of a small VAE on the demo's v2 shards, ending with its Table 1.
demo-vae: demo-gt
	rm -rf $(DEMO_OUT)/vae
	OMP_NUM_THREADS=1 $(CDMODELS) train-vae --config pipelines/vae/demo.toml --data $(DEMO_GT) --device cpu --out $(DEMO_OUT)/vae
	OMP_NUM_THREADS=1 $(CDMODELS) eval-vae --ckpt $(DEMO_OUT)/vae/checkpoints/best.pt --data $(DEMO_GT) --seq 00 \
		--frames 10 --device cpu --json $(DEMO_OUT)/vae/table1.json

demo-gt: $(SETUP)
	$(GTREFINE) synth $(DEMO_ROOT) --seq 00 --frames $(DEMO_FRAMES) --seed 0 --overwrite
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v1 --workers $(WORKERS)
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v2 --workers $(WORKERS)
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v3 --workers $(WORKERS)
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v1 --name oracle \
		--poses $(DEMO_ROOT)/sequences/00/poses_true.txt --workers $(WORKERS)
	$(GTREFINE) inspect $(DEMO_GT) --seq 00 --variant v2
	$(GTREFINE) inspect $(DEMO_GT) --seq 00 --variant v3
	$(GTREFINE) score $(DEMO_GT) --root $(DEMO_ROOT) --seq 00
	$(GTREFINE) render $(DEMO_GT) --seq 00 --frame $(DEMO_FRAME) --names v1,v2,v3,oracle --png $(DEMO_GT)/bev_v1_v2_v3_oracle.png

train-vae: $(SETUP)
	$(CDMODELS) train-vae --config $(CONFIG) --data $(DATA) --device $(DEVICE) $(VAE_ARGS)

eval-vae: $(SETUP)
	$(CDMODELS) eval-vae --ckpt $(CKPT) --data $(DATA) --seq $(SEQ) --frames $(FRAMES) --device $(DEVICE) \
		--json $(CKPT:.pt=-table1-$(SEQ).json) $(VAE_ARGS)

clean:
	rm -rf out runs .pytest_cache
