"""Benchmark: labelling throughput at KITTI resolution, parallel efficiency, Ray overhead, shard streaming.

Labelling runs go through ``label_dataset``, the CLI's entry point (config.json and manifest included),
on 1226x370 grey sequences (the size and intrinsics of KITTI 04-10), default settings (shards of 100
pairs, so each sequence here is one shard), one thread per worker:

* one sequence of 40 pairs (KITTI odometry layout with raw oxts) at -j 1 and -j 2, and a run over
  three sequences of 30 pairs (the synthetic reader) at -j 1 and -j 2: parallel efficiency =
  rate(-j 2) / rate(-j 1) / 2, target >= 0.85 for both;
* both runs on a local 2-node Ray cluster (``ray start`` twice, one CPU each) against -j 2 on this
  machine: rate ratio Ray / -j 2, as measured and without Ray's start-up (attaching to the cluster and
  the first task's imports on each node, timed on its own: seconds per run that do not grow with the
  pairs, where -j 2's forked workers start at once), target >= 0.90 (Ray overhead under 10 %); left
  out, saying so, when ray is not installed. The Ray runs come after the local ones, on a cluster
  started for them (its idle daemons would slow -j 2 alone), in rounds of their own, and this process
  attaches to it once, untimed, before them.

The runs of a round alternate and the figures are medians over --repeats rounds, so a load that other
processes put on the machine weighs on the compared runs alike; the CPU seconds of the local runs (this
process and its workers) show the extra work of -j 2, which no load changes. Then the seconds the driver
spends saving the manifest over a run of KITTI 00-10's 234 shards, and shard streaming: records/s decoded
on one core for both formats (target >= 300) and MB per pair on disk.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from labelgen.config import load_config
from labelgen.run import label_dataset
from labelgen.shards import find_shards, iter_records
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import already_rendered, render_sequence

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "datasets" / "synthetic" / "bench_throughput"
# KITTI odometry 04-10: 1226x370, P0 of sequence 04
KITTI_1226 = {"width": 1226, "height": 370, "fx": 707.0912, "fy": 707.0912, "cx": 601.8873, "cy": 183.1104}
THREE = ("street_a", "street_b", "street_c")


def render(pairs: int, three_pairs: int) -> None:
    """The 40-pair sequence (kitti/) and the three of the 3-sequence run (streets/), rendered once."""
    wanted = {DATA / "kitti": (pairs, 3)} | {DATA / "streets" / n: (three_pairs, 5 + i) for i, n in enumerate(THREE)}
    for folder, (n, seed) in wanted.items():
        cfg = SynthConfig.preset("kitti", frames=n + 1, seed=seed, **KITTI_1226)
        if not already_rendered(folder, cfg):
            print(f"rendering {folder.name}: {n + 1} frames at 1226x370 ...", flush=True)
            render_sequence(cfg, folder, workers=2)


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished child processes (local workers)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run_seconds(kind: str, out: Path, workers: int = 1, ray: str | None = None, **overrides) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and its workers) of one labelling run: kind 'one' (the
    KITTI-layout sequence) or 'three'. The CPU seconds leave out Ray's workers (not children of this one)."""
    cfg = load_config(None, overrides)
    cpu, start = cpu_seconds(), time.perf_counter()
    if kind == "one":
        data = DATA / "kitti"
        summary = label_dataset(
            "kitti", data, out, sequences=["00"], reader_options={"raw_root": data / "raw"}, config=cfg,
            workers=workers, ray=ray,
        )  # fmt: skip
    else:
        summary = label_dataset(
            "synthetic", DATA / "streets", out, sequences=list(THREE), config=cfg, workers=workers, ray=ray
        )
    seconds = time.perf_counter() - start
    assert not summary.skipped and (out / "config.json").is_file()
    return seconds, cpu_seconds() - cpu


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


def manifest_upkeep(folder: Path, shards: int = 234) -> float:
    """Seconds the driver spends keeping the manifest over a run of KITTI 00-10's size (234 shards of up to 100
    pairs, a save after each): entries like the one in folder's manifest, their per-pair lists made 100
    long, saved as labelgen.run.output saves them (encoding, temporary file, fsync, rename)."""
    from labelgen.run.output import OutputFolder

    entry = next(iter(json.loads((folder / "manifest.json").read_text())["shards"].values()))
    for key in ("se3", "gt_se3"):
        entry["stats"][key] = [entry["stats"][key][k % len(entry["stats"][key])] for k in range(100)]
    with tempfile.TemporaryDirectory() as tmp:
        out, manifest = OutputFolder(Path(tmp)), {"shards": {}}
        start = time.perf_counter()
        for i in range(shards):
            manifest["shards"][f"{i:02d}_000001-000100.mcap"] = json.loads(json.dumps(entry))
            out.save_manifest(manifest)
        return time.perf_counter() - start


def _import_labelling() -> None:
    import labelgen.run.label  # noqa: F401  (what a fresh job's Ray worker imports on its first task)


def ray_startup(address: str) -> float:
    """Seconds a run on the cluster spends before any labelling: attaching to it, and one task per node
    importing the labelling code (each job starts fresh worker processes)."""
    from labelgen.run.ray_pool import connect, import_ray

    ray = import_ray()
    start = time.perf_counter()
    connect(ray, address)
    task = ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(_import_labelling)
    ray.get([task.remote() for _ in range(int(ray.cluster_resources()["CPU"]))])
    seconds = time.perf_counter() - start
    ray.shutdown()
    return seconds


def rounds(tmp: Path, repeats: int, ray: bool) -> dict[str, list[float]]:
    """Seconds of each run over the rounds; the runs of a round alternate. With ray, the Ray runs come
    after the local ones, in rounds of their own on a local 2-node cluster started for them: an idle
    cluster's daemons take 4 % of a core, which would slow the -j 2 runs (both cores busy) and not the
    -j 1 ones. (One cluster: a process attaches to the first cluster's token only.)"""
    runs = {"one j1": ("one", 1), "one j2": ("one", 2), "three j1": ("three", 1), "three j2": ("three", 2)}
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for r in range(repeats):
        for name, (kind, workers) in runs.items():
            wall, cpu = run_seconds(kind, tmp / f"{name}-{r}".replace(" ", "-"), workers)
            seconds[name].append(wall)
            seconds.setdefault(f"{name} cpu", []).append(cpu)
        print(f"  round {r + 1}: " + ", ".join(f"{k} {v[-1]:.1f} s" for k, v in seconds.items()), flush=True)
    print(f"  (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: other processes compete for them)")
    if not ray:
        return seconds
    sys.path.insert(0, str(ROOT / "tests"))  # the local cluster is test scaffolding
    from ray_cluster import LocalCluster

    seconds |= {"one ray": [], "three ray": [], "ray start-up": []}
    with LocalCluster(2) as cluster:
        # once, untimed: this process imports ray and attaches for the first time (0.7 s), which would
        # otherwise weigh on the first Ray run but on none of the start-up timings
        ray_startup(cluster.address)
        for r in range(repeats):
            for kind in ("one", "three"):
                seconds[f"{kind} ray"].append(run_seconds(kind, tmp / f"{kind}-ray-{r}", ray=cluster.address)[0])
            seconds["ray start-up"].append(ray_startup(cluster.address))
            done = ("one ray", "three ray", "ray start-up")
            print(f"  Ray round {r + 1}: " + ", ".join(f"{k} {seconds[k][-1]:.1f} s" for k in done), flush=True)
    return seconds


def report(seconds: dict[str, list[float]], pairs: int, three_pairs: int) -> None:
    n = {"one": pairs, "three": 3 * three_pairs}
    for kind, label in (("one", f"one sequence, {pairs} pairs"), ("three", f"three sequences of {three_pairs}")):
        j1, j2 = seconds[f"{kind} j1"], seconds[f"{kind} j2"]
        efficiency = statistics.median(a / b / 2 for a, b in zip(j1, j2, strict=True))
        verdict = "met" if efficiency >= 0.85 else "MISSED"
        print(
            f"  {label}: -j 1 {n[kind] / statistics.median(j1):.2f} pairs/s, -j 2 {n[kind] / statistics.median(j2):.2f}"
            f" pairs/s; parallel efficiency {efficiency:.2f} (target >= 0.85: {verdict})"
        )
        c1, c2 = seconds[f"{kind} j1 cpu"], seconds[f"{kind} j2 cpu"]
        extra = statistics.median(b / a - 1 for a, b in zip(c1, c2, strict=True))
        per_pair = [1000 * statistics.median(c) / n[kind] for c in (c1, c2)]
        print(
            f"    CPU: -j 1 {per_pair[0]:.0f} ms/pair, -j 2 {per_pair[1]:.0f} ms/pair ({100 * extra:+.0f} %: worker "
            f"start-up, warm-up pairs); on 2 free cores the efficiency could reach at most {1 / (1 + extra):.2f}"
        )
    if "one ray" in seconds:
        startup = seconds["ray start-up"]
        print(
            f"  Ray, 2 local nodes of 1 CPU: {statistics.median(startup):.1f} s of start-up per run (attaching, and "
            "each node's first task importing the labelling code), which -j 2's forked workers do not pay"
        )
        for kind in ("one", "three"):
            j2, on_ray = seconds[f"{kind} j2"], seconds[f"{kind} ray"]
            ratio = statistics.median(a / b for a, b in zip(j2, on_ray, strict=True))
            steady = statistics.median(a / (b - c) for a, b, c in zip(j2, on_ray, startup, strict=True))
            rate = n[kind] / statistics.median(on_ray)
            print(
                f"    {n[kind]} pairs: {rate:.2f} pairs/s, rate against -j 2 {ratio:.2f}; without the start-up "
                f"{steady:.2f} (target >= 0.90, Ray overhead < 10 %: {'met' if steady >= 0.9 else 'MISSED'})"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=40, help="pairs of the one-sequence run")
    parser.add_argument("--three-pairs", type=int, default=30, help="pairs of each sequence of the 3-sequence run")
    parser.add_argument("--repeats", type=int, default=3, help="rounds; figures are medians over them")
    parser.add_argument("--no-ray", action="store_true", help="leave out the Ray comparison")
    args = parser.parse_args()
    render(args.pairs, args.three_pairs)
    print(f"labelling at 1226x370, default settings, one thread per worker; medians of {args.repeats} rounds")
    with tempfile.TemporaryDirectory() as tmp:
        ray = not args.no_ray and importlib.util.find_spec("ray") is not None
        if not ray:
            print("  (Ray left out: " + ("--no-ray)" if args.no_ray else "ray is not installed, pip install '.[ray]')"))
        seconds = rounds(Path(tmp), args.repeats, ray)
        report(seconds, args.pairs, args.three_pairs)
        folders = {("mcap", "raw"): Path(tmp) / "one-j2-0"}  # the defaults
        for fmt, codec in (("mcap", "png"), ("npz", "raw"), ("npz", "png")):
            folders[fmt, codec] = Path(tmp) / f"{fmt}-{codec}"
            run_seconds("one", folders[fmt, codec], 2, format=fmt, image_codec=codec)
        upkeep = manifest_upkeep(folders["mcap", "raw"])
        print(f"  the driver's manifest upkeep over 234 shards of up to 100 pairs (KITTI 00-10): {upkeep:.1f} s")
        for (fmt, codec), folder in folders.items():
            rate, mb = stream_rate(folder)
            verdict = "met" if rate >= 300 else "MISSED"
            print(
                f"  streaming {fmt} with {codec} images: {rate:.0f} pairs/s decoded on one core (target >= 300: "
                f"{verdict}), {mb:.2f} MB per pair"
            )


if __name__ == "__main__":
    main()
