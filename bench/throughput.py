"""Benchmark: labelling throughput at KITTI resolution (-j 1 vs -j 2) and shard streaming speed.

Targets (2-core machine, default settings): >= 6 pairs/s with -j 2, parallel
efficiency (pairs/s at -j 2 / -j 1) >= 0.8 x 2; >= 300 pairs/s decoded on
one core for both shard formats. Prints MB per pair on disk for both.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from labelgen.config import load_config
from labelgen.run import label_dataset
from labelgen.shards import find_shards, iter_records
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import render_sequence

ROOT = Path(__file__).resolve().parent.parent


def label_rate(data: Path, out: Path, workers: int, fmt: str, shard_size: int, image_codec: str | None = None) -> float:
    """pairs/s of labelling the rendered sequence through the KITTI reader (as real KITTI would be:
    odometry layout plus raw oxts IMU, no synthetic ground truth to score)."""
    cfg = load_config(None, {"format": fmt, "shard_size": shard_size, "image_codec": image_codec})
    start = time.perf_counter()
    summary = label_dataset(
        "kitti", data / "s", out, sequences=["00"], reader_options={"raw_root": data / "s" / "raw"}, config=cfg,
        workers=workers,
    )  # fmt: skip
    seconds = time.perf_counter() - start
    return summary.rows[0]["pairs"] / seconds


def stream_rate(folder: Path) -> tuple[float, float]:
    """(records/s decoded on one core, MB per pair on disk) of the shards in folder."""
    shards = find_shards([folder])
    size = sum(p.stat().st_size for p in shards)
    rates = []
    for _ in range(3):
        start, n = time.perf_counter(), 0
        for shard in shards:
            for _record in iter_records(shard):
                n += 1
        rates.append(n / (time.perf_counter() - start))
    return statistics.median(rates), size / n / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=61, help="frames of the KITTI-like sequence (pairs + 1)")
    args = parser.parse_args()
    data = ROOT / "datasets" / "synthetic" / "bench_throughput"
    cfg = SynthConfig.preset("kitti", frames=args.frames, seed=3)
    if not (data / "s" / "meta.json").is_file():
        render_sequence(cfg, data / "s", workers=2)
    pairs = args.frames - 1
    print(f"labelling {pairs} pairs at {cfg.width}x{cfg.height} (default settings, one thread per worker)")
    with tempfile.TemporaryDirectory() as tmp:
        rates = {}
        for workers in (1, 2):
            out = Path(tmp) / f"j{workers}"
            rates[workers] = label_rate(data, out, workers, "mcap", shard_size=max(1, pairs // 4))
            print(f"  -j {workers}: {rates[workers]:.2f} pairs/s")
        efficiency = rates[2] / rates[1] / 2
        print(
            f"  parallel efficiency (j2 / j1 / 2): {efficiency:.2f}   target >= 0.8; -j 2 target >= 6 pairs/s: "
            f"{'met' if rates[2] >= 6 else 'MISSED'}"
        )
        folders = {("mcap", "raw"): Path(tmp) / "j2"}  # the defaults
        for fmt, codec in (("mcap", "png"), ("npz", "raw"), ("npz", "png")):
            folders[fmt, codec] = Path(tmp) / f"{fmt}-{codec}"
            label_rate(data, folders[fmt, codec], 2, fmt, max(1, pairs // 4), image_codec=codec)
        for (fmt, codec), folder in folders.items():
            rate, mb = stream_rate(folder)
            print(
                f"  streaming {fmt} with {codec} images: {rate:.0f} pairs/s decoded on one core (target >= 300), "
                f"{mb:.2f} MB per pair"
            )


if __name__ == "__main__":
    main()
