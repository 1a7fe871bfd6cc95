"""Benchmark: the training loader's pairs/s per worker on paper-size shards (640x192, grey and colour).

One worker's rate is the loader's whole work in one process with one thread, as a DataLoader worker
runs (num_workers=0: shard reading, decoding, windows, tensors, batching), by the wall clock and by
this process's CPU time (what an unshared core gives); where a pair's CPU time goes: MCAP reading with zstd and
CRCs, protobuf and image decoding (labelgen.shards.proto.decode), the tensors (trainer.data.window_tensors)
and the batching (default_collate). Target: at least 150 pairs/s per worker, so that 16 workers feed
the paper preset at the rate one H100 trains it. The shards are made once (labelgen synth, labelgen
synthetic at 640x192) under --data unless given with --labels.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET = 150.0  # pairs/s per worker


def paper_labels(root: Path, frames: int, colour: bool) -> Path:
    """640x192 labels (grey or colour pairs) of a rendered KITTI-like street, made once under root."""
    from click.testing import CliRunner

    from labelgen.cli import main

    labels = root / ("colour" if colour else "grey")
    if (labels / "manifest.json").is_file():
        return labels
    data = root / "data"
    if not (data / "s" / "meta.json").is_file():
        args = ["synth", "--out", str(data / "s"), "--frames", str(frames), "--colour"]
        result = CliRunner().invoke(main, [*args, "--width", "640", "--height", "192", "-j", "2"])
        if result.exit_code:
            raise RuntimeError(result.output)
    args = ["synthetic", "--root", str(data), "--out", str(labels), "--width", "640", "--height", "192", "-j", "2"]
    result = CliRunner().invoke(main, [*args, "--colour" if colour else "--grey"])
    if result.exit_code:
        raise RuntimeError(result.output)
    return labels


def loader_rate(
    labels: Path, batch: int, workers: int, batches: int, window: int = 1, size: tuple[int, int] = (640, 192)
) -> tuple[float, float]:
    """pairs/s the training loader (shuffle buffer, repeat, pinned batches on CUDA) delivers with `workers`
    processes (0: in this process, one worker's rate) at size (W, H): by the wall clock, and by this
    process's CPU time."""
    import torch
    from torch.utils.data import DataLoader

    from labelgen.shards import find_shards
    from trainer.data import DataConfig, ShardWindows

    data = DataConfig(window=window, workers=workers, val_fraction=0.0)
    ds = ShardWindows(find_shards([labels]), data, size, split="train", shuffle=True, repeat=True)
    generator, pin = torch.Generator().manual_seed(0), torch.cuda.is_available()
    loader = iter(DataLoader(ds, batch_size=batch, num_workers=workers, generator=generator, pin_memory=pin))
    next(loader)  # workers started and buffers filled
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(loader)
    pairs = batches * batch * window
    return pairs / (time.perf_counter() - start), pairs / (time.process_time() - cpu)


def breakdown(labels: Path, repeats: int = 3) -> dict[str, float]:
    """Median ms per pair of each part of the loader's work over every pair of the shards."""
    from mcap.reader import make_reader
    from torch.utils.data import default_collate

    from labelgen.shards import find_shards, proto
    from trainer.data import DataConfig, window_tensors

    shards, config = find_shards([labels]), DataConfig(window=1)
    parts: dict[str, list[float]] = {"read + zstd": [], "protobuf + images": [], "tensors": [], "batching": []}
    for _ in range(repeats):
        messages, records, tensors = [], [], []
        start = time.process_time()
        for path in shards:
            with open(path, "rb") as f:
                reader = make_reader(f, validate_crcs=True)
                messages += [m.data for _, _, m in reader.iter_messages(topics=["/labels"])]
        t1 = time.process_time()
        records = [proto.decode(m) for m in messages]
        t2 = time.process_time()
        tensors = [window_tensors([r], config, (640, 192)) for r in records]
        t3 = time.process_time()
        for k in range(0, len(tensors) - 31, 32):
            default_collate([{key: v for key, v in t.items() if key != "sequence"} for t in tensors[k : k + 32]])
        t4 = time.process_time()
        n, batched = len(records), max(32, len(tensors) // 32 * 32)
        spans = (t1 - start, t2 - t1, t3 - t2, t4 - t3)
        for name, seconds, count in zip(parts, spans, (n, n, n, batched), strict=True):
            parts[name].append(1000 * seconds / count)
    return {name: statistics.median(v) for name, v in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "datasets" / "synthetic" / "bench_loader")
    parser.add_argument("--labels", nargs="*", type=Path, default=[], help="label folders instead of the made ones")
    parser.add_argument("--frames", type=int, default=41)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--workers", type=int, default=0, help="also measure with this many worker processes")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)  # as in a DataLoader worker
    folders = args.labels or [paper_labels(args.data, args.frames, colour) for colour in (False, True)]
    rows = []
    for labels in folders:
        parts = breakdown(labels)
        wall, cpu = loader_rate(labels, args.batch, 0, args.batches)
        row = {"labels": str(labels), "pairs_per_s_one_worker": wall, "pairs_per_cpu_s": cpu, "ms_per_pair": parts}
        if args.workers:
            row[f"pairs_per_s_{args.workers}_workers"] = loader_rate(labels, args.batch, args.workers, args.batches)[0]
        rows.append(row)
        verdict = "met" if cpu >= TARGET else "MISSED"
        split = ", ".join(f"{k} {v:.2f}" for k, v in parts.items())
        print(f"loader {labels.name} 640x192, one worker: {wall:.0f} pairs/s by the clock, {cpu:.0f} pairs per CPU "
              f"second (target >= {TARGET:.0f}: {verdict}); CPU ms per pair: {split}")  # fmt: skip
        if args.workers:
            rate = row[f"pairs_per_s_{args.workers}_workers"]
            print(f"loader {labels.name}, {args.workers} workers: {rate:.0f} pairs/s by the clock")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
