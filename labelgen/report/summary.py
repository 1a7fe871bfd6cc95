"""Summaries of shards and label folders (``labelgen inspect``) and their checks (``labelgen verify``).

Everything here reads shards through :func:`labelgen.shards.iter_records`.
"""

from __future__ import annotations

from pathlib import Path

from labelgen.errors import LabelgenError
from labelgen.shards import find_shards, iter_records, read_info, shard_files, verify_shard
from labelgen.shards.api import check_consistent, consistency_problems, manifest_problems
from labelgen.shards.manifest import read_manifest
from labelgen.stages.gate import reason_code


def summarise(path: Path) -> dict:
    """Per-sequence figures of a shard or folder: pairs, rejections, fitness, coverage, IMU, ground truth."""
    out: dict[str, dict] = {}
    shards = find_shards([path])
    check_consistent(shards)
    for shard in shards:
        info = read_info(shard)
        s = out.setdefault(
            info.sequence,
            {
                "dataset": info.dataset,
                "shards": 0,
                "pairs": 0,
                "rejected": {},
                "fitness": 0.0,
                "coverage": 0.0,
                "with_imu": 0,
                "with_gt": 0,
                "format": info.format,
                "training_size": info.calibration["training_size"],
            },
        )
        s["shards"] += 1
        for r in iter_records(shard):
            s["pairs"] += 1
            if not r.valid_pair:
                code = reason_code(r.reject_reason)
                s["rejected"][code] = s["rejected"].get(code, 0) + 1
            s["fitness"] += r.fitness
            s["coverage"] += float(r.valid.mean())
            s["with_imu"] += r.imu_t_ns is not None
            s["with_gt"] += r.gt_T_prev_cur is not None
    for s in out.values():
        s["fitness"] /= max(s["pairs"], 1)
        s["coverage"] /= max(s["pairs"], 1)
    return out


def format_summary(summary: dict) -> str:
    lines = []
    for seq, s in summary.items():
        rejected = sum(s["rejected"].values())
        lines.append(
            f"{s['dataset']} {seq}: {s['pairs']} pairs in {s['shards']} {s['format']} shard(s) at "
            f"{s['training_size'][0]}x{s['training_size'][1]}; {rejected} rejected; mean fitness {s['fitness']:.3f}; "
            f"flow coverage {100 * s['coverage']:.1f} %; IMU in {s['with_imu']}, ground truth in {s['with_gt']}"
        )
        for reason, n in sorted(s["rejected"].items()):
            lines.append(f"  rejected x{n}: {reason}")
    return "\n".join(lines)


def verify(path: Path) -> dict[str, list[str]]:
    """Problems of every shard (empty lists for good ones). In a folder with a manifest, each shard's record
    count, size and content digest are checked against it (labelgen.shards.api.manifest_problems, as a
    labelling run checks what it may skip), and shards it does not list are problems. A shard that reads
    well but was made at another training size, schema or config than most of the folder's is one too
    (labelgen.shards.api.consistency_problems)."""
    path = Path(path)
    manifest = read_manifest(path) if path.is_dir() else None
    listed = {} if manifest is None else manifest["shards"]
    shards = shard_files(path)
    if not shards and not listed:
        raise LabelgenError("no shards (.mcap or .npz) in this folder", path)
    problems = {}
    for shard in shards:
        entry = listed.get(shard.name)
        problems[shard.name] = verify_shard(shard, expected_records=None if entry is None else entry.get("records"))
        if manifest is not None:
            problems[shard.name] += manifest_problems(shard, entry)
    readable = [shard for shard in shards if not problems[shard.name]]
    for shard, problem in consistency_problems(readable).items():
        problems[shard.name].append(f"{shard}: {problem}")
    for name in sorted(set(listed) - {p.name for p in shards}):
        problems[name] = ["listed in manifest.json but missing"]
    return problems
