#!/usr/bin/env bash
# GPU check, at most ~5 minutes on one CUDA GPU: training samples/s at the paper size (batch 32,
# 640x192) in fp32 and with bf16 / fp16 autocast, peak CUDA memory, the loader's rate, and the
# inference latency at batch 1. Run from the repository root after `make setup` with a CUDA torch
# build (make setup TORCH_SPEC=torch).
set -euo pipefail
PY=${PY:-.venv/bin/python}
"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device visible to torch'; print(torch.cuda.get_device_name(0))"
timeout 240 "$PY" bench/train.py --device cuda --steps 5
timeout 60 "$PY" bench/latency.py --device cuda
