# polysense: `make demo` and `make test` each set everything up on a fresh Debian machine (system packages
# when run as root, a .venv at the repo root with torch 2.13.0 CPU, bpy 5.0.1 and the project's extras)
# and are cheap to rerun once set up.

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.polysense-setup
DEBS   := libegl1 libgl1 libgl1-mesa-dri libllvm19 libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 \
          libxcb1 libxext6 libsm6 libxxf86vm1
DEMO   ?= out/demo

.PHONY: setup system-deps demo test test-quick fuzz lint addon templates bench checkpoint figures heldout compare clean-demo multisensor

setup: $(STAMP)

system-deps:
	@missing=$$(for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian packages: $$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else echo "warning: missing Debian packages (install them as root): $$missing"; fi; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "polysense needs Python 3.11 (bpy 5.0.1)"'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[render,model,scale,dev,baselines]'
	@touch $(STAMP)

demo: setup
	$(PY) -m polysense.demo.run_demo --out $(DEMO)

test: setup
	$(PY) -m pytest -q

# The quick loop: everything but the tests marked slow (tests/conftest.py), under two minutes on 2 cores.
test-quick: setup
	$(PY) -m pytest -q -m "not slow"

# Issue 22's long fuzz run: every reader of user files under >= 100,000 mutated inputs (tests/fuzz, Hypothesis,
# deterministic), ~1 h on 2 cores; `make test` runs the same suite's quick form. The statistics it prints are
# what docs/reliability.md reports. Real-world meshes join the seeds when ../shared/assets exists.
REAL_ASSETS ?= $(shell test -d ../shared/assets && cd ../shared/assets && pwd)
fuzz: setup
	POLYSENSE_FUZZ=long POLYSENSE_REAL_ASSETS=$(REAL_ASSETS) $(PY) -m pytest -q -s -p no:cacheprovider \
	  --hypothesis-show-statistics tests/fuzz

LINTED := core generator model addon bench demo cli tests blend_templates
lint: setup
	$(PY) -m ruff format --check $(LINTED)
	$(PY) -m ruff check $(LINTED)

addon: setup
	$(PY) addon/build_extension.py --out dist/

templates: setup
	$(PY) blend_templates/build_templates.py

bench: setup
	$(PY) -m polysense.cli bench all

# The shipped checkpoint's whole recipe (docs/model_training.md), 2 CPU cores, each step resumable:
# 1. release 0.2's weights: 450 objects (~6 min), the `cpu` preset (9,000 steps, ~70 min);
# 2. the same 450 objects rendered at 128² (~40 min) and 4,028 new ones at 64² (seed 100, ~62 min);
# 3. the `cpu_shared` preset fine-tuned from step 1 on both (3,000 steps, 2-6 views, ~45 min);
# 4. the orbit-pose network (pose-free cameras) on 5,000 objects of data/train5k + data/train128 (7,000 steps, ~74 min);
# 5. its second stage with the pair elevation-difference head, from step 4's weights (5,000 steps, ~55 min);
# 6. its third stage with sharper soft labels, from step 5's weights (4,000 steps, ~75 min on one thread).
# The training curves in docs/training/ are the runs' own files, copied.
TRAIN_GEN := --views 8 --samples 32 --sensors rgb depth normal mask points --points.near-surface-count 0 \
  --points.uniform-count 0 --no-write-glb
checkpoint: setup
	$(PY) -m polysense.cli generate --out data/train --count 450 --resolution 64 --seed 0 $(TRAIN_GEN)
	$(PY) -m polysense.cli train --preset cpu --data-roots data/train --run-dir runs/cpu
	mkdir -p docs/training && cp runs/cpu/curve.csv runs/cpu/curve.png runs/cpu/train_config.json docs/training/
	$(PY) -m polysense.cli generate --out data/train128 --count 450 --resolution 128 --seed 0 $(TRAIN_GEN)
	$(PY) -m polysense.cli generate --out data/train5k --count 4028 --resolution 64 --seed 100 \
	  --geometry-backend pyrender $(TRAIN_GEN)
	$(PY) -m polysense.cli train --preset cpu_shared --data-roots data/train5k data/train128 --run-dir runs/shared \
	  --init-from runs/cpu/model.safetensors --export model/checkpoints/polysense_small.safetensors
	mkdir -p docs/training/shared && cp runs/shared/curve.csv runs/shared/curve.png runs/shared/train_config.json \
	  runs/shared/summary.json docs/training/shared/
	$(PY) -m polysense.cli generate --out data/train5k --count 5000 --resolution 64 --seed 100 \
	  --geometry-backend pyrender $(TRAIN_GEN)
	$(PY) -m polysense.cli train-pose --data-roots data/train5k data/train128 --run-dir runs/orbit_pose
	mkdir -p docs/training/orbit_pose && cp runs/orbit_pose/curve.json docs/training/orbit_pose/
	$(PY) -m polysense.cli train-pose --data-roots data/train5k data/train128 --run-dir runs/orbit_pose_ft \
	  --init-from runs/orbit_pose/orbit_pose.safetensors --steps 5000 --lr 3e-4 --warmup 100 --seed 1 \
	  --model.elevation-delta-bins 20
	mkdir -p docs/training/orbit_pose_ft && cp runs/orbit_pose_ft/curve.json docs/training/orbit_pose_ft/
	$(PY) -m polysense.cli train-pose --data-roots data/train5k data/train128 --run-dir runs/orbit_pose_s3 \
	  --init-from runs/orbit_pose_ft/orbit_pose.safetensors --steps 4000 --lr 2e-4 --warmup 100 --seed 2 \
	  --azimuth-sigma-deg 6 --elevation-sigma-deg 3 --elevation-delta-sigma-deg 2 --model.elevation-delta-bins 20 \
	  --export model/checkpoints/orbit_pose.safetensors
	mkdir -p docs/training/orbit_pose_s3 && cp runs/orbit_pose_s3/curve.json docs/training/orbit_pose_s3/

# The held-out check of this release (docs/eval_test3/PROTOCOL.md, committed before the split existed): data/test3
# (27 objects, seed 43), every method of polysense compare, then polysense eval pose-free and with ground-truth
# poses, and each view step's change with its standard error; generation and compare resume; ~40 min on 2 cores.
# Release 0.1's held-out splits (data/test, data/test2) and their evaluations run at commit b9c4d27.
HELDOUT_GEN := --views 8 --resolution 128 --no-write-glb
heldout: setup
	$(PY) -m polysense.cli generate --out data/test3 --count 27 --seed 43 $(HELDOUT_GEN)
	$(PY) -m polysense.cli compare --dataset data/test3 --out docs/eval_test3/compare
	$(PY) -m polysense.cli eval --dataset data/test3 --split all --out docs/eval_test3/eval
	$(PY) -m polysense.cli eval --dataset data/test3 --split all --oracle-poses --out docs/eval_test3/eval_oracle
	for f in eval eval_oracle; do for s in --strict ""; do \
	  $(PY) docs/probes/eval_view_steps.py $$s docs/eval_test3/$$f/eval.json; \
	  $(PY) docs/probes/eval_view_steps.py $$s --by-family docs/eval_test3/$$f/eval.json; done; done > docs/eval_test3/view_steps.txt

# Multi-sensor inputs, measured (docs/multisensor.md): 158 procedural objects with polarization and LiDAR at 64²
# (seed 50, the fixed exposure the set was rendered with; ~40 min), then the same 300-step fine-tune of the 64²
# checkpoint three times -- RGB only, + DoLP / AoLP, + sparse LiDAR depth (~6 min each) -- scored on the set's
# held-out split, glass and metal objects apart. 2 CPU cores.
SENS_TUNE := --preset cpu --data-roots data/sens_train --init-from model/checkpoints/polysense_small.safetensors \
  --steps 300 --lr 3e-4 --warmup-steps 30 --val-every 0 --ckpt-every 100
multisensor: setup
	$(PY) -m polysense.cli generate --out data/sens_train --count 158 --views 8 --resolution 64 --samples 32 \
	  --sensors rgb depth normal mask polarization lidar points --points.near-surface-count 0 \
	  --points.uniform-count 0 --no-write-glb --seed 50 --cycles.exposure fixed
	$(PY) -m polysense.cli train $(SENS_TUNE) --run-dir runs/sens_rgb
	$(PY) -m polysense.cli train $(SENS_TUNE) --run-dir runs/sens_pol --data.sensors polarization
	$(PY) -m polysense.cli train $(SENS_TUNE) --run-dir runs/sens_lidar --data.sensors lidar
	$(PY) docs/probes/multisensor_eval.py data/sens_train runs/sens_rgb runs/sens_pol runs/sens_lidar \
	  --out docs/multisensor_eval.md

# polysense compare (issue 19): every method on a freshly generated split (9 objects, seed 7, ~1 min) at 1/2/4/8
# views -> docs/compare/ (compare.md, accuracy_vs_time.png, fscore_vs_views.png, ~8 min), then the stability
# suite's quick form (13 conditions x 2 objects, generated from seed 11 into data/stability) ->
# docs/compare/stability/ (stability.md, failure_rates.png). Both resume per object; 2 CPU cores.
compare: setup
	$(PY) -m polysense.cli generate --out data/compare --count 9 --views 8 --resolution 128 --seed 7 \
	  --no-write-glb --sensors rgb depth normal mask
	$(PY) -m polysense.cli compare --dataset data/compare --views 1 2 4 8 --out docs/compare
	$(PY) -m polysense.cli compare --suite stability --quick --out docs/compare/stability

# README / docs figures from the demo's output (run `make demo` first).
figures: setup
	$(PY) -m polysense.demo.dataset_figure $(DEMO)/dataset --objects 4 --out docs/dataset_example.png
	$(PY) -m polysense.demo.demo_reconstruct $(DEMO)/dataset $(DEMO)/reconstruction --figure docs/demo_reconstruction.png
	$(PY) -m polysense.demo.render_readme_figure $(DEMO)/reconstruction --out docs/addon_render.png

clean-demo:
	rm -rf $(DEMO)
