"""What giving a labelled shard its start pose costs the run's driver, per pair, against encoding it.

A sequence without ground truth gets its shards' start poses from the label chain, which only the
driver sees in order (labelgen.run.start_poses.StartPoses): it restarts the shard a worker encoded from the
origin (labelgen.shards.restart_shard: metadata, /tf and trails new, every other message copied) instead of
encoding its records again. This script times both on a real shard, the restart from the bytes in
memory and from the file (a shard written pending and restarted later), and gives the memory one
shard's records would take if the driver held them instead:

    python bench/shard_restart.py labels/kitti/11_000001-000100.mcap

Run it on one thread (OMP_NUM_THREADS=1) on an otherwise idle machine; it prints the fastest of
--repeats runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from labelgen.shards import encode_shard, iter_records, read_info, restart_shard


def fastest(run, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shard", type=Path, help="a shard file (.mcap or .npz)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    records, info = list(iter_records(args.shard)), read_info(args.shard)
    n, fmt, codec = len(records), info.format, info.config.get("image_codec", "raw")
    start = np.eye(4)
    start[2, 3] = 5.0
    origin = dataclasses.replace(info, start_pose=None, start_pose_source=None)
    payload = encode_shard(records, origin, fmt, codec)
    held = sum(v.nbytes for r in records for v in vars(r).values() if isinstance(v, np.ndarray))
    w, h = records[0].size
    print(f"{args.shard.name}: {n} pairs at {w}x{h}, {fmt}, images {codec}, {len(payload) / n / 1e6:.2f} MB/pair")
    print(f"  records held in memory: {held / n / 1e6:.2f} MB/pair ({held / n / 1e4:.0f} MB per 100 pairs)")
    encode = fastest(lambda: encode_shard(records, info, fmt, codec), args.repeats)
    print(f"  encode the records (a worker's work):  {1000 * encode / n:6.1f} ms/pair")
    memory = fastest(lambda: restart_shard(payload, fmt, start.tolist(), "labels"), args.repeats)
    print(f"  restart from the bytes (the driver):   {1000 * memory / n:6.1f} ms/pair")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"pending.{fmt}"
        path.write_bytes(payload)
        disk = fastest(lambda: restart_shard(path, fmt, start.tolist(), "labels"), args.repeats)
    print(f"  restart from the file (a pending one): {1000 * disk / n:6.1f} ms/pair")


if __name__ == "__main__":
    main()
