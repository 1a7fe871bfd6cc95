"""Benchmark: training speed at the paper size, the loader's rate, and which of the two limits a run.

Prints, for the paper preset (640x192 RGB pairs, batch 32 windows of one pair): forward + backward +
Adam steps/s and pairs/s in fp32 and bf16 autocast (fp16 too when asked), the peak memory of each
(CUDA's allocator peak on a GPU, resident memory on a CPU; measured in a child process each, so the
peaks are separate), the shard loader's pairs/s alone with the run's workers (trainer.train.resolve_workers)
over 640x192 labels, and whether the loader or the device is the bottleneck. `--tiny`: the small network
at 128x64 on a few tiny frames, a dry run of every step (bench/gpu.sh --device cpu).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def step_rate(batch: int, precision: str, steps: int, device: str, threads: int, tiny: bool = False) -> dict:
    """Median seconds per optimiser step on random data of the preset's shapes -> steps/s, pairs/s, peak memory."""
    import torch

    from trainer.config import from_dict
    from trainer.device import Context
    from trainer.models import DeepVIO
    from trainer.train import optimise

    if threads:
        torch.set_num_threads(threads)
    settings = {"precision": precision, "device": device, "batch_size": batch}
    cfg = from_dict(settings | (TINY if tiny else {"model": {"in_channels": 6}}))
    ctx = Context(0, 1, torch.device(device))
    model = DeepVIO(cfg.model).to(ctx.device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scaler = torch.amp.GradScaler(ctx.device.type, enabled=precision == "fp16")
    H, W, C = cfg.model.height, cfg.model.width, cfg.model.channels
    g = torch.Generator().manual_seed(0)
    data = dict(
        frames=torch.randn(batch, 1, C, H, W, generator=g),
        imu=torch.randn(batch, 1, 11, 6, generator=g),
        imu_valid=torch.ones(batch, 1, dtype=torch.bool),
        flow=torch.randn(batch, 1, 2, H, W, generator=g),
        flow_valid=torch.ones(batch, 1, H, W, dtype=torch.bool),
        se3=0.1 * torch.randn(batch, 1, 6, generator=g),
        valid_pair=torch.ones(batch, 1, dtype=torch.bool),
    )
    data = {k: v.to(ctx.device) for k, v in data.items()}
    times = []
    for k in range(steps + 1):  # the first step warms up
        if ctx.device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        optimise(model, data, cfg, ctx, optimizer, scaler)  # the training loop's own step
        if ctx.device.type == "cuda":
            torch.cuda.synchronize()
        if k:
            times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    peak = torch.cuda.max_memory_allocated() / 2**30 if ctx.device.type == "cuda" else rss_gib()
    return {"precision": precision, "batch": batch, "s_per_step": seconds, "steps_per_s": 1 / seconds,
            "samples_per_s": batch / seconds, "peak_gib": peak, "steps": steps, "device": device,
            "size": f"{W}x{H}"}  # fmt: skip


# the dry run's network: the small preset at 128x64 (grey pairs)
TINY = {"preset": "small", "model": {"height": 64, "width": 128, "in_channels": 2}}


def rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def measured_in_child(batch: int, precision: str, steps: int, device: str, threads: int, tiny: bool) -> dict:
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); from bench.train import step_rate; a = sys.argv; "
        "print(json.dumps(step_rate(int(a[2]), a[3], int(a[4]), a[5], int(a[6]), a[7] == '1')))"
    )
    args = [sys.executable, "-c", code, str(ROOT), str(batch), precision, str(steps), device, str(threads)]
    args.append("1" if tiny else "0")
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def bench_labels(root: Path, frames: int, tiny: bool, workers: int) -> Path:
    """640x192 RGB labels of a rendered KITTI-like street (128x64 grey with tiny), made once under root."""
    from click.testing import CliRunner

    from labelgen.cli import main

    labels = root / ("labels-tiny" if tiny else "labels")
    if (labels / "manifest.json").is_file():
        return labels
    data, cores = root / ("data-tiny" if tiny else "data"), ["-j", str(workers)]
    size = ["--width", "128", "--height", "64"] if tiny else ["--width", "640", "--height", "192"]
    camera = ["--width", "496", "--height", "150"] if tiny else [*size, "--colour"]  # SGBM needs the width
    render = ["synth", "--out", str(data / "s"), "--frames", str(frames), *camera, *cores]
    label = ["synthetic", "--root", str(data), "--out", str(labels), "--shard-size", "20", *size, *cores]
    for args in (render, [*label, "--grey" if tiny else "--colour"]):
        result = CliRunner().invoke(main, args)
        if result.exit_code:
            raise RuntimeError(f"labelgen {' '.join(args)}: {result.output}") from result.exception
    return labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=0, help="windows per step [default: 32; 2 with --tiny]")
    parser.add_argument("--steps", type=int, default=2, help="timed steps per precision (after one warm-up)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precisions", default="fp32,bf16", help="comma list of fp32, bf16, fp16 (CUDA)")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--tiny", action="store_true", help="the small network at 128x64: a dry run")
    parser.add_argument("--workers", type=int, default=-1, help="loader workers [default: as training on the device]")
    parser.add_argument("--batches", type=int, default=8, help="loader batches timed")
    parser.add_argument("--data", type=Path, default=ROOT / "datasets" / "synthetic" / "bench_trainer")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--loader-only", action="store_true", help="skip the training steps")
    args = parser.parse_args()
    import torch

    from bench.loader import loader_rate
    from trainer.device import resolve_workers

    batch = args.batch or (2 if args.tiny else 32)
    precisions = [] if args.loader_only else args.precisions.split(",")
    rows = [measured_in_child(batch, p, args.steps, args.device, args.threads, args.tiny) for p in precisions]
    for r in rows:
        print(f"train {r['device']} {r['precision']}: batch {r['batch']} at {r['size']}, "
              f"{r['steps_per_s']:.3f} steps/s, {r['samples_per_s']:.2f} pairs/s, "
              f"peak memory {r['peak_gib']:.2f} GiB")  # fmt: skip
    workers = resolve_workers(args.workers, torch.device(args.device))
    cores = len(os.sched_getaffinity(0))
    labels = bench_labels(args.data, frames=6 if args.tiny else 41, tiny=args.tiny, workers=max(1, min(cores, 16)))
    size = (128, 64) if args.tiny else (640, 192)
    loader = loader_rate(labels, batch, workers, args.batches, size=size)[0]
    per = loader / max(workers, 1)
    print(f"loader alone: {workers} workers at {size[0]}x{size[1]}: {loader:.1f} pairs/s ({per:.1f} per worker)")
    if not rows:
        return
    fastest = max(rows, key=lambda r: r["samples_per_s"])
    ratio = loader / fastest["samples_per_s"]
    limit = "the loader" if ratio < 1 else args.device
    print(f"bottleneck: {limit} (the loader delivers {ratio:.2f}x the pairs/s of the fastest step, "
          f"{fastest['precision']} at {fastest['samples_per_s']:.2f} pairs/s)")  # fmt: skip
    if args.json:
        summary = {"steps": rows, "loader_pairs_per_s": loader, "loader_workers": workers, "loader_ratio": ratio}
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
