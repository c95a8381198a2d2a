# Every target sets up its own environment first (a venv in .venv, torch pinned, libusb for open3d).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
SETUP := $(VENV)/.setup-done

GTREFINE := $(VENV)/bin/gtrefine
CDMODELS := $(VENV)/bin/cdmodels

# Demo: a corpus of synthetic drifting streets (gtrefine synth-corpus: 00 and 01 for training, 02
# and 03 held out). Street 00's ground truth is built four ways and scored against the truth; the
# models train on 360-degree v2 ground truth of the training streets (anchors DEMO_ANCHORS), choose
# their checkpoints on street 02 and are reported on street 03, which chose nothing.
DEMO_OUT ?= out/demo
DEMO_FRAMES ?= 40
DEMO_FRAME ?= 20
DEMO_ANCHORS ?= 10:30
WORKERS ?= 2
DEMO_ROOT := $(DEMO_OUT)/kitti
DEMO_GT := $(DEMO_OUT)/gt
DEMO_MODEL_GT := $(DEMO_OUT)/gt360
# The last street synth-corpus writes: an out/demo from before street 03 is made again.
DEMO_CORPUS = $(DEMO_ROOT)/sequences/$(DEMO_TEST)/poses.txt
DEMO_TRAIN := 00 01
DEMO_VAL := 02
DEMO_TEST := 03
# Threads of the demo's trainings: 2 on a quiet 2-core machine; 1 where other jobs share the cores.
DEMO_THREADS ?= 2
# CPU runs that visibly learn (make cpu-vae, make cpu-teacher; not part of make test): a larger corpus.
CPU_OUT ?= out/cpu
CPU_ROOT := $(CPU_OUT)/corpus
CPU_GT := $(CPU_OUT)/gt
CPU_SEQS := 00 01 02 03 04
# Threads of the CPU trainings: 2 on a quiet 2-core machine; 1 where other jobs share the cores.
CPU_THREADS ?= 2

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

DEMO_SCAN_TEST := $(DEMO_ROOT)/sequences/$(DEMO_TEST)/velodyne/$(shell printf %06d $(DEMO_FRAME)).bin

.PHONY: setup lint format test test-fast demo demo-loop demo-loop-map demo-gt demo-model-gt demo-vae demo-teacher cpu-corpus cpu-vae cpu-teacher clean train-vae eval-vae train-teacher eval-table2

$(SETUP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV) $(PYTHON)
	@touch $@

setup: $(SETUP)

# Format and lint at 100 columns with sorted imports (ruff, configured in pyproject.toml).
lint: $(SETUP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .

format: $(SETUP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: $(SETUP)
	$(PY) -m pytest -q

test-fast: $(SETUP)
	$(PY) -m pytest -q -m "not slow"

demo: demo-gt demo-loop demo-vae demo-teacher

# A small loop street (out and back, pipelines/gtrefine/demo-loop-street.toml): its poses refined
# with loop closures (v3, pipelines/gtrefine/demo-loop.toml) and without (demo-loop-no-loops.toml),
# and the tracks against the truth: the ATE table and $(DEMO_LOOP)/trajectory/trajectory.png (truth,
# dataset, v3 without and with loops). make demo-loop-map adds the maps of the dataset's, refined and
# true poses compared region by region (not in the demo: about 40 s more CPU time).
DEMO_LOOP := $(DEMO_OUT)/loop
DEMO_LOOP_ROOT := $(DEMO_LOOP)/kitti
DEMO_LOOP_SCANS ?= 70
DEMO_NO_LOOPS := $(DEMO_LOOP)/no-loops
demo-loop: $(SETUP)
	$(GTREFINE) synth $(DEMO_LOOP_ROOT) --scans $(DEMO_LOOP_SCANS) --seed 0 \
		--config pipelines/gtrefine/demo-loop-street.toml --overwrite > /dev/null
	rm -rf $(DEMO_LOOP)/poses $(DEMO_NO_LOOPS)
	$(GTREFINE) poses --root $(DEMO_LOOP_ROOT) --seq 00 --out $(DEMO_LOOP) --workers $(WORKERS) \
		--config pipelines/gtrefine/demo-loop.toml --quiet > /dev/null
	$(GTREFINE) poses --root $(DEMO_LOOP_ROOT) --seq 00 --out $(DEMO_NO_LOOPS) --workers $(WORKERS) \
		--config pipelines/gtrefine/demo-loop-no-loops.toml --quiet > /dev/null
	$(GTREFINE) trajectory --root $(DEMO_LOOP_ROOT) --seq 00 --out $(DEMO_LOOP)/trajectory \
		--poses v3-no-loops=$(DEMO_NO_LOOPS)/poses/00/poses_refined.txt --poses v3-loops=$(DEMO_LOOP)/poses/00/poses_refined.txt

demo-loop-map: demo-loop
	for v in v1 v3 oracle; do \
		$(GTREFINE) map --root $(DEMO_LOOP_ROOT) --seq 00 --variant $$v --out $(DEMO_LOOP) --quiet || exit 1; done
	$(GTREFINE) map --root $(DEMO_LOOP_ROOT) --seq 00 --variant v3 --out $(DEMO_NO_LOOPS) --quiet
	$(GTREFINE) quality $(DEMO_LOOP) --seq 00 --map v1 --map v3-no-loops=$(DEMO_NO_LOOPS)/map/v3/sequences/00 \
		--map v3-loops=$(DEMO_LOOP)/map/v3/sequences/00 --map oracle --quiet

# A short CPU run of a small VAE on the demo's v2 shards, ending with its Table 1.
demo-vae: demo-model-gt
	rm -rf $(DEMO_OUT)/vae
	OMP_NUM_THREADS=$(DEMO_THREADS) $(CDMODELS) train-vae --config pipelines/vae/demo.toml --data $(DEMO_MODEL_GT) --device cpu --out $(DEMO_OUT)/vae
	OMP_NUM_THREADS=$(DEMO_THREADS) $(CDMODELS) eval-vae --ckpt $(DEMO_OUT)/vae/checkpoints/best.pt --data $(DEMO_MODEL_GT) --seq $(DEMO_TEST) \
		--num-frames 10 --device cpu --json $(DEMO_OUT)/vae/table1.json

# A small teacher trained briefly on CPU on the v2 ground truth of the demo's training streets,
# scored from the scan alone on the held-out street (scan scaffold, 360-degree reference, 20 m
# sphere), and one held-out scan completed and rendered from above (scan, completion, target).
# Table 2 (v1- and v2-trained teachers) is make eval-table2.
demo-teacher: demo-model-gt
	rm -rf $(DEMO_OUT)/teacher
	OMP_NUM_THREADS=$(DEMO_THREADS) $(CDMODELS) train-teacher --config pipelines/teacher/demo.toml --name v2 --data $(DEMO_MODEL_GT) \
		--root $(DEMO_ROOT) --device cpu --out $(DEMO_OUT)/teacher/v2
	OMP_NUM_THREADS=$(DEMO_THREADS) $(CDMODELS) eval-teacher --ckpt $(DEMO_OUT)/teacher/v2/checkpoints/best.pt --name v2 \
		--data $(DEMO_MODEL_GT) --root $(DEMO_ROOT) --seq $(DEMO_TEST) --scaffold scan --num-frames 5 --device cpu \
		--json $(DEMO_OUT)/teacher/eval_scan_v2.json
	OMP_NUM_THREADS=$(DEMO_THREADS) $(CDMODELS) complete --ckpt $(DEMO_OUT)/teacher/v2/checkpoints/best.pt --scan $(DEMO_SCAN_TEST) \
		--target $(DEMO_MODEL_GT)/v2/$(DEMO_TEST) --frame $(DEMO_FRAME) --device cpu --out $(DEMO_OUT)/teacher/completion.ply \
		--png $(DEMO_OUT)/teacher/completion_bev.png

# The models' ground truth: 360 degrees (no camera frustum), so that it covers what the scan sees.
demo-model-gt: $(DEMO_CORPUS)
	$(GTREFINE) build --root $(DEMO_ROOT) $(foreach s,$(DEMO_TRAIN) $(DEMO_VAL) $(DEMO_TEST),--seq $(s)) --out $(DEMO_MODEL_GT) \
		--variant v2 --config pipelines/gtrefine/corpus.toml --frames $(DEMO_ANCHORS) --workers $(WORKERS) --quiet

$(DEMO_CORPUS): $(SETUP)
	$(GTREFINE) synth-corpus $(DEMO_ROOT) --train 2 --val 2 --scans $(DEMO_FRAMES) --seed 0 --overwrite

demo-gt: $(DEMO_CORPUS)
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
	$(GTREFINE) view $(DEMO_GT) --seq 00 --name v1,v2,v3,oracle --rrd $(DEMO_OUT)/view.rrd --quiet

# The corpus of the CPU runs: three training streets and one held out, 360-degree v2 ground truth.
cpu-corpus: $(SETUP)
	test -f $(CPU_ROOT)/sequences/04/poses.txt || $(GTREFINE) synth-corpus $(CPU_ROOT) --train 3 --val 2 --scans 40 --seed 0 --overwrite
	$(GTREFINE) build --root $(CPU_ROOT) $(foreach s,$(CPU_SEQS),--seq $(s)) --out $(CPU_GT) --variant v2 \
		--config pipelines/gtrefine/corpus.toml --workers $(WORKERS) --quiet

# A small VAE that learns on 2 CPU cores in under 20 minutes, its checkpoint chosen on the held-out
# street 03; Table 1 on the held-out street 04, which chose nothing.
cpu-vae: cpu-corpus
	rm -rf $(CPU_OUT)/vae
	OMP_NUM_THREADS=$(CPU_THREADS) $(CDMODELS) train-vae --config pipelines/vae/cpu.toml --data $(CPU_GT) --device cpu --out $(CPU_OUT)/vae
	OMP_NUM_THREADS=$(CPU_THREADS) $(CDMODELS) eval-vae --ckpt $(CPU_OUT)/vae/checkpoints/best.pt --data $(CPU_GT) --seq 04 \
		--num-frames 20 --device cpu --json $(CPU_OUT)/vae/table1.json

# A small teacher, its mixed-scaffold fine-tune (scan views on the Chamfer of their x0), and both
# scored from the scan alone on the held-out street 04 (03 chooses the checkpoints), in one step and
# in 4 DDIM steps from the noised scan scaffold; then on LiDiff's protocol against street 04's static
# map (gtrefine map, v1).
cpu-teacher: cpu-corpus
	rm -rf $(CPU_OUT)/teacher $(CPU_OUT)/teacher-mixed $(CPU_OUT)/eval
	OMP_NUM_THREADS=2 $(CDMODELS) train-teacher --config pipelines/teacher/cpu.toml --name v2 --data $(CPU_GT) \
		--root $(CPU_ROOT) --device cpu --out $(CPU_OUT)/teacher
	OMP_NUM_THREADS=2 $(CDMODELS) train-teacher --config pipelines/teacher/cpu-mixed.toml --name v2 --data $(CPU_GT) \
		--root $(CPU_ROOT) --device cpu --init $(CPU_OUT)/teacher/checkpoints/best.pt --out $(CPU_OUT)/teacher-mixed
	for run in teacher teacher-mixed; do for k in 1 4; do \
		OMP_NUM_THREADS=2 $(CDMODELS) eval-teacher --ckpt $(CPU_OUT)/$$run/checkpoints/best.pt --name v2 --data $(CPU_GT) \
			--root $(CPU_ROOT) --seq 04 --scaffold scan --num-frames 10 --steps $$k --device cpu \
			--json $(CPU_OUT)/eval/$$run-steps$$k.json || exit 1; \
	done; done
	$(GTREFINE) map --root $(CPU_ROOT) --seq 04 --variant v1 --out $(CPU_OUT) --quiet
	for run in teacher teacher-mixed; do \
		OMP_NUM_THREADS=2 $(CDMODELS) eval-teacher --ckpt $(CPU_OUT)/$$run/checkpoints/best.pt --name v2 --data $(CPU_GT) \
			--root $(CPU_ROOT) --seq 04 --scaffold scan --num-frames 10 --device cpu --protocol lidiff \
			--map $(CPU_OUT)/map/v1/sequences/04 --json $(CPU_OUT)/eval/$$run-lidiff.json || exit 1; \
	done

train-vae: $(SETUP)
	$(CDMODELS) train-vae --config $(or $(CONFIG),pipelines/vae/paper.toml) --data $(DATA) --device $(DEVICE) $(VAE_ARGS)

eval-vae: $(SETUP)
	$(CDMODELS) eval-vae --ckpt $(CKPT) --data $(DATA) --seq $(SEQ) --num-frames $(FRAMES) --device $(DEVICE) \
		--json $(CKPT:.pt=-table1-$(SEQ).json) $(VAE_ARGS)

train-teacher: $(SETUP)
	$(CDMODELS) train-teacher --config $(or $(CONFIG),pipelines/teacher/paper.toml) --name $(GT) --data "$(DATA)" \
		--root "$(ROOT)" --device $(DEVICE) $(TEACHER_ARGS)

# The paper's Table 2 (each checkpoint against the v1 and v2 references), under the target and the scan scaffold.
eval-table2: $(SETUP)
	$(CDMODELS) table2 --ckpt $(CKPT_V1) --ckpt $(CKPT_V2) --name v1 --name v2 --scaffold target --scaffold scan \
		--data "$(DATA)" --root "$(ROOT)" --seq $(SEQ) --num-frames $(FRAMES) --device $(DEVICE) --out $(TABLE2_OUT)

clean:
	rm -rf out runs .pytest_cache
