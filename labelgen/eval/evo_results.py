"""evo's result files: the zip that ``evo_ape --save_results`` writes and ``evo_res`` reads.

An archive holds info.json (title, ref_name, est_name, label), stats.json (rmse,
mean, median, std, min, max, sse) and one .npy per array: error_array, and where
known the times and path lengths of the poses the errors belong to, and the
alignment applied (alignment_transformation_sim3, (4, 4)). Titles and labels are
evo's, so that results of the same metric compare side by side in ``evo_res``.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from labelgen.core.geometry import trajectory_distances
from labelgen.eval.evo import Ape, ErrorStats, Rpe, Similarity

# (relation as evo names it, unit)
METRICS = {
    "ape_trans_m": ("translation part", "m"),
    "ape_angle_deg": ("rotation angle in degrees", "deg"),
    "rpe_trans_m": ("translation part", "m"),
    "rpe_angle_deg": ("rotation angle in degrees", "deg"),
}
STATISTICS = ("rmse", "mean", "median", "std", "min", "max", "sse")
ALIGNED = {"se3": "(with SE(3) Umeyama alignment)", "sim3": "(with Sim(3) Umeyama alignment)", "none": "(not aligned)"}


def write_result(path: Path, info: dict, errors: np.ndarray, arrays: dict[str, np.ndarray]) -> Path:
    """One result zip as evo's file_interface.save_res_file writes it: info, the statistics of errors (K,),
    error_array and the other named arrays."""
    path.parent.mkdir(parents=True, exist_ok=True)
    stats = ErrorStats.of(errors)
    members = {"info.json": json.dumps(info), "stats.json": json.dumps({k: getattr(stats, k) for k in STATISTICS})}
    for name, array in {"error_array": errors, **arrays}.items():
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(array))
        members[f"{name}.npy"] = buffer.getvalue()
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():  # a fixed member time: the same errors give the same bytes
            archive.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data)
    return path


def _info(metric: str, title_extra: str, ref_name: str, est_name: str) -> dict:
    relation, unit = METRICS[metric]
    kind = metric[:3].upper()
    return {
        "title": f"{kind} w.r.t. {relation} ({unit}){title_extra}",
        "ref_name": ref_name,
        "est_name": est_name,
        "label": f"{kind} ({unit})",
    }


def _sim3(transform: Similarity) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = transform.scale * transform.R, transform.t
    return T


def _where(gt: np.ndarray, est: np.ndarray, ids: np.ndarray, t_ns: np.ndarray | None) -> dict[str, np.ndarray]:
    """Times (s) and path lengths (m, of gt and est along the poses ids) at the poses ids, as evo stores them."""
    arrays = {"distances_from_start": trajectory_distances(gt[ids]), "distances": trajectory_distances(est[ids])}
    if t_ns is not None:
        seconds = t_ns[ids] * 1e-9
        arrays |= {"timestamps": seconds, "seconds_from_start": seconds - t_ns[0] * 1e-9}
    return arrays


def write_ape_results(
    folder: Path,
    name: str,
    result: Ape,
    gt: np.ndarray,
    est: np.ndarray,
    align: str,
    ref_name: str,
    est_name: str,
    t_ns: np.ndarray | None = None,
) -> list[Path]:
    """folder/ape_trans_m/<name>.zip and folder/ape_angle_deg/<name>.zip of an APE of est (N, 4, 4) against
    gt (N, 4, 4) with alignment align; t_ns (N,) ns: the poses' times (None for pose files without)."""
    arrays = _where(gt, result.alignment.apply_poses(est), np.arange(len(gt)), t_ns)
    if align != "none":
        arrays["alignment_transformation_sim3"] = _sim3(result.alignment)
    written = []
    for metric, errors in (("ape_trans_m", result.errors), ("ape_angle_deg", result.rotation_errors)):
        info = _info(metric, "\n" + ALIGNED[align], ref_name, est_name)
        written.append(write_result(folder / metric / f"{name}.zip", info, errors, arrays))
    return written


def write_rpe_results(
    folder: Path,
    name: str,
    result: Rpe,
    gt: np.ndarray,
    est: np.ndarray,
    delta: float,
    unit: str,
    ref_name: str,
    est_name: str,
    t_ns: np.ndarray | None = None,
    align: str = "none",
) -> list[Path]:
    """folder/rpe_trans_m/<name>.zip and folder/rpe_angle_deg/<name>.zip of an RPE over delta (unit 'frames'
    or 'm') of est (N, 4, 4) against gt (N, 4, 4); the arrays at the pairs' ends, as evo_rpe stores them."""
    ids = np.concatenate([[0], result.pairs[:, 1]]).astype(np.int64)
    arrays = {k: v[1:] for k, v in _where(gt, est, ids, t_ns).items()}
    delta_text = f"{int(delta)}" if unit == "frames" else f"{float(delta)}"
    extra = f"\nfor delta = {delta_text} ({unit}) using consecutive pairs\n{ALIGNED[align]}"
    written = []
    for metric, errors in (("rpe_trans_m", result.errors), ("rpe_angle_deg", result.rotation_errors)):
        info = _info(metric, extra, ref_name, est_name)
        written.append(write_result(folder / metric / f"{name}.zip", info, errors, arrays))
    return written
