"""Profile: where one core's time goes when labelling KITTI-resolution pairs with the default settings.

Renders (once) a 1226x370 grey synthetic sequence in the KITTI odometry layout (the size and
intrinsics of KITTI 04-10) with the raw oxts IMU, labels it through ``label_dataset`` at ``-j 1``
under cProfile (deterministic profiling: Python-heavy code is inflated a little, C++ calls in
OpenCV and open3d are not), and prints

* the wall time and ms per pair without the profiler (median and fastest of --repeats runs; other
  processes on the machine slow single runs down), the last of those runs' labelling summary of
  where the time went (median ms per pair of each stage), and the time with the profiler,
* the seconds per stage, read from the profile's cumulative times of the stage functions,
* the top functions by cumulative time and by own (internal) time.

* with --baseline REV, the CPU ms per pair of this tree and of the labelling code of git revision
  REV on the same pairs, in alternating runs (each in a fresh process), and the speed-up: on a
  shared machine the ratio holds better than either figure. Against TARGET_BASELINE (the code
  before the per-core speed work) it says whether the 2x target is met.

    .venv/bin/python bench/profile_labelling.py                 # 40 pairs
    .venv/bin/python bench/profile_labelling.py --pairs 20 --top 30 --save /tmp/label.prof
    .venv/bin/python bench/profile_labelling.py --baseline 5d8e4ae --rounds 3
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import labelgen
from labelgen.run import label_dataset
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import already_rendered, render_sequence

ROOT = Path(__file__).resolve().parent.parent
TARGET_BASELINE = "5d8e4ae"  # the labelling code before the per-core speed work: the 2x target is against it
DATA = ROOT / "datasets" / "synthetic" / "bench_profile"
# KITTI odometry 04-10: 1226x370, P0 of sequence 04
KITTI_1226 = {"width": 1226, "height": 370, "fx": 707.0912, "fy": 707.0912, "cx": 601.8873, "cy": 183.1104}

# stage -> the functions (file suffix, name) whose cumulative time is that stage's, and those inside
# them that are counted as a stage of their own
STAGES = {
    "read (PNG, IMU)": ([("readers/kitti.py", "__getitem__")], []),
    "disparity (SGBM)": ([("stages/disparity.py", "compute_disparity")], []),
    "depth + cloud (band, back-projection, sampling, normals)": (
        [("pipeline.py", "frame_geometry")],
        [("stages/disparity.py", "compute_disparity")],
    ),
    "  of which the cloud's normals": (
        [("stages/registration.py", "prepare_cloud"), ("stages/normals.py", "grid_normals")],
        [],
    ),
    "guess (tracking + PnP)": ([("stages/guess.py", "make_guess")], []),
    "  of which feature tracking (LK)": ([("stages/guess.py", "track_features")], []),
    "registration (GICP where it runs)": ([("stages/registration.py", "register")], []),
    "quality gate": ([("stages/gate.py", "quality_gate")], []),
    "flow labels": ([("stages/flow.py", "flow_labels")], []),
    "  of which rigid consistency checks": ([("stages/consistency.py", "rigid_consistency")], []),
    "record (resize images, IMU resampling)": ([("run/records.py", "to_record")], []),
    "shard encoding (MCAP, zstd, previews)": ([("shards/api.py", "encode_shard")], []),
    "shard write (file, fsync, rename)": ([("run/output.py", "write_payload")], []),
}


def sequence(frames: int) -> Path:
    """The rendered KITTI-layout sequence (odometry folder s/, raw oxts under s/raw)."""
    cfg = SynthConfig.preset("kitti", frames=frames, seed=3, **KITTI_1226)
    folder = DATA / "s"
    if not already_rendered(folder, cfg):
        print(f"rendering {frames} frames at {cfg.width}x{cfg.height} ...", flush=True)
        render_sequence(cfg, folder, workers=1)
    return folder


def label_once(data: Path, out: Path) -> tuple[float, float, object]:
    """(wall, CPU) seconds of one -j 1 run through the library entry point (default config, KITTI reader
    + oxts), and its RunSummary. The CPU seconds of this one-thread process are what other processes' load
    changes least. (--baseline runs this with another revision's labelgen: nothing newer is imported.)"""
    start, cpu = time.perf_counter(), time.process_time()
    summary = label_dataset("kitti", data, out, sequences=["00"], reader_options={"raw_root": data / "raw"}, workers=1)
    return time.perf_counter() - start, time.process_time() - cpu, summary


def revision_tree(rev: str, into: Path) -> Path | None:
    """The labelgen package of git revision rev, unpacked under into (git archive); None, saying why,
    where there is no such revision (a checkout without its history)."""
    try:
        done = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "labelgen"], capture_output=True)
    except FileNotFoundError:
        print(f"\n--baseline {rev} skipped: git is not installed")
        return None
    if done.returncode != 0:
        print(f"\n--baseline {rev} skipped: git archive failed: {done.stderr.decode().strip()}")
        return None
    with tarfile.open(fileobj=io.BytesIO(done.stdout)) as tar:
        tar.extractall(into, filter="data")
    return into


def commit_of(rev: str) -> str | None:
    """The full commit hash that rev names in this checkout (None where git cannot tell)."""
    try:
        command = ["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"]
        done = subprocess.run(command, capture_output=True)
    except FileNotFoundError:
        return None
    return done.stdout.decode().strip() if done.returncode == 0 else None


def timed_process(code_root: Path, data: Path, out: Path) -> float:
    """CPU seconds of one -j 1 run (label_once) of the labelgen under code_root, in a fresh one-thread
    process of this script (--one-run)."""
    env = dict(os.environ, PYTHONPATH=str(code_root), OMP_NUM_THREADS="1")
    command = [sys.executable, __file__, "--one-run", str(data), str(out)]
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"labelling with the code under {code_root} failed:\n{done.stderr[-2000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not Path(result["code"]).resolve().is_relative_to(code_root.resolve()):
        raise SystemExit(f"the run imported {result['code']}, not the labelgen under {code_root}")
    return result["cpu"]


def compare(rev: str, data: Path, pairs: int, rounds: int) -> None:
    """Print the CPU ms per pair of rev and of this tree, alternating, and the speed-up."""
    with tempfile.TemporaryDirectory() as tmp:
        old_root = revision_tree(rev, Path(tmp) / "rev")
        if old_root is None:
            return
        old, new = [], []
        for i in range(rounds):
            old.append(timed_process(old_root, data, Path(tmp) / f"old{i}"))
            new.append(timed_process(ROOT, data, Path(tmp) / f"new{i}"))
    a, b = 1000 * statistics.median(old) / pairs, 1000 * statistics.median(new) / pairs
    # the 2x target is against the code before the speed work; against any other revision, only the figure
    commit = commit_of(rev)
    is_target = commit is not None and commit == commit_of(TARGET_BASELINE)
    verdict = f"target 2x: {'met' if a / b >= 2 else 'MISSED'}; " if is_target else ""
    print(
        f"\nagainst {rev}, {rounds} alternating rounds (CPU, one thread): {rev} {a:.0f} ms/pair, this tree "
        f"{b:.0f} ms/pair: {a / b:.2f}x faster ({verdict}per round "
        + ", ".join(f"{x / y:.2f}" for x, y in zip(old, new, strict=True))
        + f"; load average {os.getloadavg()[0]:.1f})"
    )


def stage_seconds(stats: pstats.Stats) -> dict[str, float]:
    """Cumulative seconds of each stage's functions in the profile, less the stages inside them."""
    table = stats.stats  # (file, line, name) -> (calls, primitive calls, tottime, cumtime, callers)

    def cumulative(functions: list[tuple[str, str]]) -> float:
        return sum(
            row[3] for (file, _line, name), row in table.items() for suffix, fn in functions
            if name == fn and file.endswith(suffix)
        )  # fmt: skip

    return {stage: cumulative(add) - cumulative(less) for stage, (add, less) in STAGES.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=40, help="frame pairs to label (frames = pairs + 1)")
    parser.add_argument("--top", type=int, default=25, help="rows of each function table (0: none)")
    parser.add_argument("--repeats", type=int, default=3, help="runs without the profiler (median and fastest)")
    parser.add_argument("--save", type=Path, default=None, help="also write the raw profile here (pstats format)")
    parser.add_argument("--baseline", metavar="REV", help="also time git revision REV's labelgen against this tree")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of --baseline")
    parser.add_argument("--one-run", nargs=2, type=Path, metavar=("DATA", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one_run:  # one timed run for --baseline: its figures and which labelgen it imported, as JSON
        wall, cpu, _ = label_once(*args.one_run)
        print(json.dumps({"wall": wall, "cpu": cpu, "code": labelgen.__file__}))
        return
    data = sequence(args.pairs + 1)
    with tempfile.TemporaryDirectory() as tmp:
        runs = [label_once(data, Path(tmp) / f"plain{i}") for i in range(args.repeats)]
        profiler = cProfile.Profile()
        profiler.enable()
        profiled, _, _ = label_once(data, Path(tmp) / "profiled")
        profiler.disable()
    plain, cpu = [wall for wall, _, _ in runs], [c for _, c, _ in runs]
    n, best, median = args.pairs, min(plain), statistics.median(plain)
    verdict = "met" if 1000 * median / n <= 150 else "MISSED"
    print(
        f"{n} pairs at 1226x370, default settings, -j 1 (one thread), {args.repeats} runs: median {median:.2f} s = "
        f"{1000 * median / n:.0f} ms/pair (target <= 150: {verdict}), fastest {best:.2f} s = {1000 * best / n:.0f} "
        f"ms/pair; CPU median {1000 * statistics.median(cpu) / n:.0f} ms/pair (load average {os.getloadavg()[0]:.1f})"
    )
    from labelgen.report.table import format_timing  # not at the top: --one-run imports older revisions' labelgen

    print(f"the last run's summary: {format_timing(runs[-1][2].seconds, runs[-1][2].timed_pairs)}")
    print(f"under cProfile: {profiled:.2f} s = {1000 * profiled / n:.0f} ms/pair")
    if args.save is not None:
        profiler.dump_stats(args.save)
    stats = pstats.Stats(profiler)
    print("\nseconds per stage (cumulative in the profile, whole run / ms per pair):")
    for stage, seconds in stage_seconds(stats).items():
        print(f"  {stage:<58} {seconds:7.2f} s  {1000 * seconds / n:6.1f} ms")
    for key, title in (("cumulative", "cumulative time"), ("tottime", "own time")) if args.top > 0 else ():
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).strip_dirs().sort_stats(key).print_stats(args.top)
        body = text.getvalue()
        print(f"\ntop {args.top} functions by {title}:")
        print(body[body.index("ncalls") :].rstrip())
    if args.baseline:
        compare(args.baseline, data, n, args.rounds)


if __name__ == "__main__":
    main()
