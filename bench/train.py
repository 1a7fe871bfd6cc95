"""Benchmark: training speed at the paper size and the loader's rate.

Prints, for the paper configuration (640x192 RGB pairs, batch 32 windows of one pair):
forward + backward + Adam step samples/s in fp32 and bf16 autocast, peak resident memory
of each (measured in a child process, so the two peaks are separate), and the shard
loader's pairs/s with 2 workers over 640x192 labels. Target: the loader delivers at least
10x what a training step consumes. `--device cuda` measures the same on a GPU (fp32, bf16
and fp16 autocast), with peak CUDA memory.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def step_rate(batch: int, precision: str, steps: int, device: str, threads: int) -> dict:
    """Median seconds per optimiser step on random data of the paper's shapes -> samples/s and peak memory."""
    import torch

    from trainer.config import from_dict
    from trainer.models import DeepVIO
    from trainer.train import Context, optimise

    if threads:
        torch.set_num_threads(threads)
    cfg = from_dict({"precision": precision, "device": device, "batch_size": batch})
    ctx = Context(0, 1, torch.device(device))
    model = DeepVIO(cfg.model).to(ctx.device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scaler = torch.amp.GradScaler(ctx.device.type, enabled=precision == "fp16")
    H, W = cfg.model.height, cfg.model.width
    g = torch.Generator().manual_seed(0)
    data = dict(
        frames=torch.randn(batch, 1, 6, H, W, generator=g),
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
    return {"precision": precision, "batch": batch, "s_per_step": seconds, "samples_per_s": batch / seconds,
            "peak_gib": peak, "steps": steps, "device": device}  # fmt: skip


def rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def measured_in_child(batch: int, precision: str, steps: int, device: str, threads: int) -> dict:
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); from bench.train import step_rate; "
        "print(json.dumps(step_rate(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), sys.argv[5], int(sys.argv[6]))))"
    )
    args = [sys.executable, "-c", code, str(ROOT), str(batch), precision, str(steps), device, str(threads)]
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def bench_labels(root: Path, frames: int) -> Path:
    """640x192 RGB labels of a rendered KITTI-like sequence (made once, reused)."""
    labels = root / "labels"
    if (labels / "manifest.json").is_file():
        return labels
    from click.testing import CliRunner

    from labelgen.cli import main
    from labelgen.synth.config import SynthConfig
    from labelgen.synth.sequence import render_sequence

    render_sequence(SynthConfig.preset("kitti", frames=frames, seed=4, colour=True), root / "data" / "s", workers=2)
    args = ["synthetic", "--root", str(root / "data"), "--out", str(labels), "--colour", "-j", "2"]
    result = CliRunner().invoke(main, [*args, "--shard-size", "20"])
    if result.exit_code:
        raise RuntimeError(result.output)
    return labels


def loader_rate(labels: Path, batch: int, workers: int, batches: int) -> float:
    """pairs/s delivered by the training loader (shuffle buffer, repeat) with `workers` processes."""
    import torch
    from torch.utils.data import DataLoader

    from labelgen.shards import find_shards
    from trainer.data import DataConfig, ShardWindows

    data = DataConfig(window=1, workers=workers, val_fraction=0.0)
    ds = ShardWindows(find_shards([labels]), data, (640, 192), split="train", shuffle=True, repeat=True)
    loader = iter(DataLoader(ds, batch_size=batch, num_workers=workers, generator=torch.Generator().manual_seed(0)))
    next(loader)  # workers started and buffers filled
    start = time.perf_counter()
    for _ in range(batches):
        next(loader)
    return batches * batch / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=2, help="timed steps per precision (after one warm-up)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precisions", default="", help="comma list [cpu: fp32,bf16; cuda: fp32,bf16,fp16]")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--data", type=Path, default=ROOT / "datasets" / "synthetic" / "bench_trainer")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--loader-only", action="store_true", help="skip the training steps")
    args = parser.parse_args()
    precisions = args.precisions.split(",") if args.precisions else (
        ["fp32", "bf16"] if args.device == "cpu" else ["fp32", "bf16", "fp16"]
    )  # fmt: skip
    rows = (
        []
        if args.loader_only
        else [measured_in_child(args.batch, p, args.steps, args.device, args.threads) for p in precisions]
    )
    for r in rows:
        print(f"{r['device']} {r['precision']}: batch {r['batch']} at 640x192, {r['s_per_step']:.2f} s/step, "
              f"{r['samples_per_s']:.2f} samples/s, peak memory {r['peak_gib']:.2f} GiB")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        labels = bench_labels(args.data if args.data else Path(tmp), frames=81)
        loader = loader_rate(labels, args.batch, workers=2, batches=8)
    print(f"loader, 2 workers, 640x192 RGB: {loader:.1f} pairs/s")
    if not rows:
        return
    fastest = max(r["samples_per_s"] for r in rows)
    ratio = loader / fastest
    verdict = "met" if ratio >= 10 else "MISSED"
    print(f"loader: {ratio:.1f}x the fastest training step ({fastest:.2f} samples/s); target >= 10x: {verdict}")
    if args.json:
        print(json.dumps({"steps": rows, "loader_pairs_per_s": loader, "loader_ratio": ratio}))


if __name__ == "__main__":
    main()
