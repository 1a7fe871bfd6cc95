# The user-facing verbs. Each target sets up .venv (and the Debian libraries
# open3d needs) on first use; stamps keep a second run from reinstalling.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# A CPU build of torch; pip takes it from local disk where it lies there.
TORCH_SPEC ?= torch==2.13.0
DATA ?= datasets/synthetic
REALDATA ?= $(wildcard ../shared/realdata)

.PHONY: all setup test demo lint bench clean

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
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $@

setup: $(VENV)/.installed

test: setup
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The main job on the embedded synthetic default: render a KITTI-like street
# (exact ground truth), label it, and look at the labels.
DEMO_LABELS ?= labels/demo
DEMO_RUNS ?= runs/demo
demo: setup
	$(VENV)/bin/labelgen synth --out $(DATA)/demo_kitti --frames 130 --seed 0 -j 2
	$(VENV)/bin/labelgen synthetic --root $(DATA) --seq demo_kitti --out $(DEMO_LABELS) -j 2
	$(VENV)/bin/labelgen inspect $(DEMO_LABELS) --png $(DEMO_RUNS)/pairs --pairs 0,40,80,120 \
		--plot $(DEMO_RUNS)/trajectory.png
	$(VENV)/bin/labelgen export-poses $(DEMO_LABELS) --out $(DEMO_RUNS)/demo_kitti_labels.txt
	@echo "synthetic data: $(DATA)/demo_kitti   labels: $(DEMO_LABELS)   pictures and plot: $(DEMO_RUNS)"

bench: setup
	$(PY) bench/render.py
	$(PY) bench/throughput.py
	DEEPVIO_REALDATA="$${DEEPVIO_REALDATA:-$(abspath $(REALDATA))}" $(PY) bench/label_accuracy.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
