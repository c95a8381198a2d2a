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
# VAE_ARGS adds options, e.g. VAE_ARGS="--out runs/vae-paper --resume". CONFIG defaults to the
# model's paper config (pipelines/vae/paper.toml, pipelines/teacher/paper.toml).
DATA ?= out/gt
CONFIG ?=
DEVICE ?= auto
CKPT ?= runs/latest/checkpoints/best.pt
SEQ ?= 08
FRAMES ?= 50
VAE_ARGS ?=

# Teacher: ROOT is the SemanticKITTI root (the partial scans), GT the ground truth trained on (v1, v2, v3);
# CKPT_V1 / CKPT_V2 are teachers trained on v1 and v2 for Table 2, written to TABLE2_OUT;
# TEACHER_ARGS adds options, e.g. TEACHER_ARGS="--out runs/teacher-v2 --resume" or "--init CKPT".
ROOT ?= $(SEMANTICKITTI_ROOT)
GT ?= v2
CKPT_V1 ?= runs/teacher-v1/checkpoints/best.pt
CKPT_V2 ?= runs/teacher-v2/checkpoints/best.pt
TABLE2_OUT ?= out/table2
TEACHER_ARGS ?=
DEMO_SCAN := $(DEMO_ROOT)/sequences/00/velodyne/$(shell printf %06d $(DEMO_FRAME)).bin

.PHONY: setup test test-fast demo demo-gt demo-vae demo-teacher clean train-vae eval-vae train-teacher eval-table2

$(SETUP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV) $(PYTHON)
	@touch $@

setup: $(SETUP)

test: $(SETUP)
	$(PY) -m pytest -q

test-fast: $(SETUP)
	$(PY) -m pytest -q -m "not slow"

demo: demo-gt demo-vae demo-teacher

# A short CPU run of a small VAE on the demo's v2 shards, ending with its Table 1.
demo-vae: demo-gt
	rm -rf $(DEMO_OUT)/vae
	OMP_NUM_THREADS=1 $(CDMODELS) train-vae --config pipelines/vae/demo.toml --data $(DEMO_GT) --device cpu --out $(DEMO_OUT)/vae
	OMP_NUM_THREADS=1 $(CDMODELS) eval-vae --ckpt $(DEMO_OUT)/vae/checkpoints/best.pt --data $(DEMO_GT) --seq 00 \
		--frames 10 --device cpu --json $(DEMO_OUT)/vae/table1.json

# A small teacher trained briefly on CPU on the demo's v1 and on its v2 shards, their Table 2 under
# both scaffolds, and one completed scan rendered from above (scan, completion, target).
demo-teacher: demo-gt
	rm -rf $(DEMO_OUT)/teacher
	for gt in v1 v2; do \
		OMP_NUM_THREADS=1 $(CDMODELS) train-teacher --config pipelines/teacher/demo.toml --gt $$gt --data $(DEMO_GT) \
			--root $(DEMO_ROOT) --device cpu --out $(DEMO_OUT)/teacher/$$gt || exit 1; \
	done
	OMP_NUM_THREADS=1 $(CDMODELS) table2 --ckpt $(DEMO_OUT)/teacher/v1/checkpoints/best.pt \
		--ckpt $(DEMO_OUT)/teacher/v2/checkpoints/best.pt --gt v1 --gt v2 --scaffold target --scaffold scan \
		--data $(DEMO_GT) --root $(DEMO_ROOT) --seq 00 --frames 5 --device cpu --out $(DEMO_OUT)/teacher/table2
	OMP_NUM_THREADS=1 $(CDMODELS) complete --ckpt $(DEMO_OUT)/teacher/v2/checkpoints/best.pt --scan $(DEMO_SCAN) \
		--target $(DEMO_GT)/v2/00 --frame $(DEMO_FRAME) --device cpu --out $(DEMO_OUT)/teacher/completion.ply \
		--png $(DEMO_OUT)/teacher/completion_bev.png

demo-gt: $(SETUP)
	$(GTREFINE) synth $(DEMO_ROOT) --seq 00 --scans $(DEMO_FRAMES) --seed 0 --overwrite
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v1 --workers $(WORKERS)
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v2 --workers $(WORKERS)
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v3 --workers $(WORKERS)
	$(GTREFINE) build --root $(DEMO_ROOT) --seq 00 --out $(DEMO_GT) --variant v1 --name oracle \
		--poses $(DEMO_ROOT)/sequences/00/poses_true.txt --workers $(WORKERS)
	$(GTREFINE) inspect $(DEMO_GT) --seq 00 --name v2
	$(GTREFINE) inspect $(DEMO_GT) --seq 00 --name v3
	$(GTREFINE) score $(DEMO_GT) --root $(DEMO_ROOT) --seq 00
	$(GTREFINE) quality $(DEMO_GT) --seq 00 --quiet
	$(GTREFINE) render $(DEMO_GT) --seq 00 --frame $(DEMO_FRAME) --name v1,v2,v3,oracle --png $(DEMO_GT)/bev_v1_v2_v3_oracle.png

train-vae: $(SETUP)
	$(CDMODELS) train-vae --config $(or $(CONFIG),pipelines/vae/paper.toml) --data $(DATA) --device $(DEVICE) $(VAE_ARGS)

eval-vae: $(SETUP)
	$(CDMODELS) eval-vae --ckpt $(CKPT) --data $(DATA) --seq $(SEQ) --frames $(FRAMES) --device $(DEVICE) \
		--json $(CKPT:.pt=-table1-$(SEQ).json) $(VAE_ARGS)

train-teacher: $(SETUP)
	$(CDMODELS) train-teacher --config $(or $(CONFIG),pipelines/teacher/paper.toml) --gt $(GT) --data "$(DATA)" \
		--root "$(ROOT)" --device $(DEVICE) $(TEACHER_ARGS)

# The paper's Table 2 (each checkpoint against the v1 and v2 references), under the target and the scan scaffold.
eval-table2: $(SETUP)
	$(CDMODELS) table2 --ckpt $(CKPT_V1) --ckpt $(CKPT_V2) --gt v1 --gt v2 --scaffold target --scaffold scan \
		--data "$(DATA)" --root "$(ROOT)" --seq $(SEQ) --frames $(FRAMES) --device $(DEVICE) --out $(TABLE2_OUT)

clean:
	rm -rf out runs .pytest_cache
