#!/usr/bin/env bash
# The GPU check, unattended, at most 8 minutes on one H100 from a clean checkout: sets up .venv with a
# CUDA torch build when there is none (make setup TORCH_SPEC=torch), then prints the paper preset's
# training steps/s and pairs/s in fp32 and bf16 with peak CUDA memory, the loader's pairs/s alone with
# the training run's workers, whether the loader or the GPU is the bottleneck (bench/train.py), and the
# inference ms per frame at batch 1 with the online state carried (bench/latency.py).
# `bench/gpu.sh --device cpu`: the same steps with the small network at 128x64 on tiny frames (a dry run).
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=cuda
if [[ "${1:-}" == "--device" ]]; then DEVICE=${2:?--device needs cpu or cuda}; fi
PY=${PY:-.venv/bin/python}
if [[ ! -x "$PY" ]]; then make setup TORCH_SPEC="${TORCH_SPEC:-torch}"; fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [[ "$DEVICE" == cpu ]]; then
    SIZE=(--tiny) STEPS=1 CALLS=3 LIMIT=300 DATA=${BENCH_DATA:-$(mktemp -d)}
else
    SIZE=() STEPS=10 CALLS=50 LIMIT=60 DATA=${BENCH_DATA:-datasets/synthetic/bench_trainer}
    "$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device visible to torch'; print(torch.cuda.get_device_name(0))"
fi
timeout 360 "$PY" bench/train.py --device "$DEVICE" "${SIZE[@]}" --steps "$STEPS" --precisions fp32,bf16 --data "$DATA"
timeout "$LIMIT" "$PY" bench/latency.py --device "$DEVICE" "${SIZE[@]}" --calls "$CALLS"
