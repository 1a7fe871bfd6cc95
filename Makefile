# The user-facing verbs. Each target sets up .venv (and the Debian libraries
# open3d needs) on first use; stamps keep a second run from reinstalling.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# A CPU build of torch; pip takes it from local disk where it lies there.
TORCH_SPEC ?= torch==2.13.0
DATA ?= datasets/synthetic
REALDATA ?= $(wildcard ../shared/realdata)

.PHONY: all setup test fuzz demo demo-labels demo-seeds synth-labels train-synth train train-labels eval ablation lint bench clean

all: test

$(VENV)/.system-deps: scripts/system-deps.sh
	@mkdir -p $(VENV)
	bash scripts/system-deps.sh
	@touch $@

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(PY) $(VENV)/.system-deps
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[dev,ray]"
	@touch $@

setup: $(VENV)/.installed

test: setup
	$(PY) -m pytest -q

# The parsers' long fuzz run (tests/test_fuzz.py; the suite runs a few examples a parser): 100000 random and
# mutated inputs a parser (FUZZ_EXAMPLES), the count each one tried printed at the end. Hours on 2 cores.
FUZZ_EXAMPLES ?= 100000
fuzz: setup
	HYPOTHESIS_PROFILE=long FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) DEEPVIO_REALDATA="$${DEEPVIO_REALDATA:-$(abspath $(REALDATA))}" \
		$(PY) -m pytest -q -p no:cacheprovider tests/test_fuzz.py --hypothesis-show-statistics

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The main job on the embedded synthetic default: render KITTI-like streets (exact ground truth), label
# them, train the small network and, with the same budget, an IMU-only network, evaluate both online on
# the held-out and validation streets against the baselines (trainer.evaluate) and check that VIO-U
# beats each of DEMO_BASELINES in t_rel.
# Training streets draw their IMU biases, top speed and camera-IMU extrinsic from ranges (each from its
# own seed) and drive at all speeds up to it ('varied', stop-and-go); the validation street has its own
# draw and chooses every setting; the held-out street, only reported, has a gyro bias twice the largest training magnitude in another direction and a speed
# profile (standing, then a steady ramp to 12 m/s) that no training street drives.
DEMO_LABELS ?= labels/demo
DEMO_RUNS ?= runs/demo
DEMO_CAMERA := --width 640 --height 192 --fx 370 --fy 370 --cx 320 --cy 95
DEMO_DRAW := --gyro-bias random:0.004 --accel-bias random:0.1 --extrinsic-jitter 1,0.02
DEMO_HELDOUT := --gyro-bias=-0.005,0.006,-0.003 --accel-bias=-0.12,0.1,0.08 --speed 12 --speed-profile ramp
# what the demo's VIO-U must beat (t_rel over the held-out and validation streets; docs/results.md)
DEMO_BASELINES := IMU-only,strapdown,gyro-const-speed,constant-velocity
DEMO_EVAL = $(VENV)/bin/trainer eval --labels $(DEMO_LABELS) --seq heldout,valstreet --truth $(DATA)
demo-labels: setup
	$(VENV)/bin/labelgen synth --out $(DATA)/street_a $(DEMO_CAMERA) --frames 600 --seed 1 $(DEMO_DRAW) \
		--speed random:12-18 --speed-profile varied -j 2
	$(VENV)/bin/labelgen synth --out $(DATA)/street_b $(DEMO_CAMERA) --frames 300 --seed 3 $(DEMO_DRAW) \
		--speed random:10-16 --speed-profile stop-and-go -j 2
	$(VENV)/bin/labelgen synth --out $(DATA)/valstreet $(DEMO_CAMERA) --frames 320 --seed 4 $(DEMO_DRAW) \
		--speed random:5-15 --speed-profile stop-and-go -j 2
	$(VENV)/bin/labelgen synth --out $(DATA)/heldout $(DEMO_CAMERA) --frames 320 --seed 2 $(DEMO_HELDOUT) -j 2
	$(VENV)/bin/labelgen synthetic --root $(DATA) --seq street_a,street_b,valstreet,heldout --out $(DEMO_LABELS) \
		--width 320 --height 128 -j 2

# The IMU-only baseline: LSTM-IMU trained on its own with the demo's budget and IMU inputs.
DEMO_IMU_ONLY := --set model.use_vision=false --set model.status_update=false

demo: demo-labels
	$(VENV)/bin/labelgen inspect $(DEMO_LABELS) --seq street_a --png $(DEMO_RUNS)/pairs --pairs 0,100,200 \
		--plot $(DEMO_RUNS)/label_trajectory.png
	$(VENV)/bin/trainer train --config demo --labels $(DEMO_LABELS) --out $(DEMO_RUNS)/train
	$(VENV)/bin/trainer train --config demo --labels $(DEMO_LABELS) --out $(DEMO_RUNS)/imu-only $(DEMO_IMU_ONLY)
	$(DEMO_EVAL) --ckpt VIO-U=$(DEMO_RUNS)/train/best.pt --ckpt IMU-only=$(DEMO_RUNS)/imu-only/best.pt \
		--out $(DEMO_RUNS)/eval --expect-better $(DEMO_BASELINES)

# The demo's headline figures over 3 seeds (seed 0 is the demo's own run): mean and spread per method;
# fails when any seed misses any baseline (the IMU-only network is the demo's, seed 0).
demo-seeds: demo
	for s in 1 2; do $(VENV)/bin/trainer train --config demo --labels $(DEMO_LABELS) \
		--out $(DEMO_RUNS)/seed$$s --set seed=$$s || exit 1; done
	$(DEMO_EVAL) --ckpt seed0=$(DEMO_RUNS)/train/best.pt --ckpt seed1=$(DEMO_RUNS)/seed1/best.pt \
		--ckpt seed2=$(DEMO_RUNS)/seed2/best.pt --ckpt IMU-only=$(DEMO_RUNS)/imu-only/best.pt \
		--out $(DEMO_RUNS)/seeds --expect-better $(DEMO_BASELINES)
	$(PY) bench/seeds.py $(DEMO_RUNS)/seeds/metrics.json

# The longer synthetic recipe: four more training streets (other seeds, speed profiles, movers and IMU draws)
# beside the demo's two, 4000 steps (trainer/configs/synth-long.yaml). Evaluated online on the demo's
# held-out and validation streets (no training street shares their seeds or draws).
SYNTH_LABELS ?= labels/synth
SYNTH_RUNS ?= runs/synth
synth-labels: demo-labels
	$(VENV)/bin/labelgen synth --out $(DATA)/street_c $(DEMO_CAMERA) --frames 400 --seed 11 $(DEMO_DRAW) \
		--speed random:4-10 --speed-profile stop-and-go --moving 4 -j 2
	$(VENV)/bin/labelgen synth --out $(DATA)/street_d $(DEMO_CAMERA) --frames 400 --seed 12 $(DEMO_DRAW) \
		--speed random:10-16 --moving 2 -j 2
	$(VENV)/bin/labelgen synth --out $(DATA)/street_e $(DEMO_CAMERA) --frames 400 --seed 13 $(DEMO_DRAW) \
		--speed random:6-14 --speed-profile stop-and-go --moving 5 -j 2
	$(VENV)/bin/labelgen synth --out $(DATA)/street_f $(DEMO_CAMERA) --frames 400 --seed 14 $(DEMO_DRAW) \
		--speed random:5-15 --moving 3 -j 2
	$(VENV)/bin/labelgen synthetic --root $(DATA) --seq street_c,street_d,street_e,street_f \
		--out $(SYNTH_LABELS) --width 320 --height 128 -j 2

train-synth: synth-labels
	$(VENV)/bin/trainer train --config synth-long --labels $(DEMO_LABELS) --labels $(SYNTH_LABELS) \
		--out $(SYNTH_RUNS)/train
	$(VENV)/bin/trainer train --config synth-long --labels $(DEMO_LABELS) --labels $(SYNTH_LABELS) \
		--out $(SYNTH_RUNS)/imu-only $(DEMO_IMU_ONLY)
	$(DEMO_EVAL) --ckpt VIO-U=$(SYNTH_RUNS)/train/best.pt --ckpt IMU-only=$(SYNTH_RUNS)/imu-only/best.pt \
		--out $(SYNTH_RUNS)/eval --expect-better $(DEMO_BASELINES)
	$(PY) bench/targets.py $(SYNTH_RUNS)/eval/metrics.json --seq heldout --t-rel 2 --r-rel 0.8

# The paper's ablation (Fig. 8) on the demo's labels: VO-F (vision only), VIO-N (no status update)
# and VIO-U trained with the same settings, evaluated in one table, with the Table IV robustness tests.
ablation: setup
	$(VENV)/bin/trainer train --config demo --labels $(DEMO_LABELS) --out $(DEMO_RUNS)/vo-f \
		--set model.use_imu=false --set model.status_update=false
	$(VENV)/bin/trainer train --config demo --labels $(DEMO_LABELS) --out $(DEMO_RUNS)/vio-n \
		--set model.status_update=false
	$(DEMO_EVAL) --ckpt VO-F=$(DEMO_RUNS)/vo-f/best.pt --ckpt VIO-N=$(DEMO_RUNS)/vio-n/best.pt \
		--ckpt VIO-U=$(DEMO_RUNS)/train/best.pt --out $(DEMO_RUNS)/ablation --robustness

# The paper's KITTI training (Adam, batch 32, 640x192, 200 epochs, 00-08 without 03).
LABELS ?= labels/kitti
SEQ ?= 00-02,04-08
EPOCHS ?= 200
DEVICE ?= auto
TRAIN_OUT ?= runs/train
TRAIN_ARGS ?=
# Without labels, say which labelgen command makes them (before the set-up, so a fresh clone hears it at once).
LABELS_HINT = $(if $(filter labels/kitti,$(LABELS)),labelgen kitti --seq 00-08 (reads datasets/kitti, see datasets/README.md),$(if \
	$(filter labels/euroc,$(LABELS)),labelgen euroc (reads datasets/euroc, see datasets/README.md),labelgen kitti|euroc|synthetic --out $(LABELS)))
train-labels:
	@test -e "$(LABELS)" || { echo "$(LABELS): no labels yet; make them first with: $(LABELS_HINT)" >&2; exit 1; }

train: train-labels setup
	$(VENV)/bin/trainer train --labels $(LABELS) --seq "$(SEQ)" --epochs $(EPOCHS) --device $(DEVICE) \
		--out $(TRAIN_OUT) $(TRAIN_ARGS)

# The paper's test sequences (09, 10): labels them into $(LABELS) unless they are there (labelgen skips
# finished shards; LABEL_ARGS: the options 00-08 were labelled with, e.g. --colour), then evaluates the
# run's best checkpoint on them online: the devkit table with APE/RPE, poses and plots in $(EVAL_OUT).
EVAL_SEQ ?= 09,10
EVAL_OUT ?= runs/eval
CKPT ?= $(TRAIN_OUT)/best.pt
LABEL_ARGS ?=
EVAL_ARGS ?=
eval: setup
	@test -e "$(CKPT)" || { echo "$(CKPT): no checkpoint yet; train first with: make train" >&2; exit 1; }
	$(VENV)/bin/labelgen $(if $(filter labels/euroc,$(LABELS)),euroc,kitti) --seq "$(EVAL_SEQ)" --out $(LABELS) \
		$(LABEL_ARGS)
	$(VENV)/bin/trainer eval --ckpt VIO-U=$(CKPT) --labels $(LABELS) --seq "$(EVAL_SEQ)" --device $(DEVICE) \
		--out $(EVAL_OUT) $(EVAL_ARGS)

# the labelling code before the per-core speed work: make bench prints the speed-up against it
SPEED_BASELINE ?= 5d8e4ae

bench: setup
	$(PY) bench/render.py
	$(PY) bench/profile_labelling.py --top 15 --baseline $(SPEED_BASELINE)
	$(PY) bench/throughput.py
	DEEPVIO_REALDATA="$${DEEPVIO_REALDATA:-$(abspath $(REALDATA))}" $(PY) bench/label_accuracy.py
	DEEPVIO_REALDATA="$${DEEPVIO_REALDATA:-$(abspath $(REALDATA))}" $(PY) bench/quality_gate.py
	$(PY) bench/train.py
	$(PY) bench/latency.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
