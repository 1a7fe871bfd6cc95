"""Labels on real KITTI: 51 stereo frames of odometry sequence 06 against the official ground truth.

Measured with the default settings: 50 pairs, none rejected, per-pair error median 1.18 cm (p95 2.13)
and 0.030 deg (p95 0.12) per 1.2 m step, label step / true step median 1.006. The limits sit a little
above those figures, so a change that makes real-road labels worse fails here.
"""

from __future__ import annotations

from pathlib import Path

from labelgen.run import label_dataset
from labelgen.shards import find_shards, iter_records


def test_labels_of_real_kitti_06_hold_against_the_ground_truth(realdata: Path, tmp_path: Path):
    summary = label_dataset("kitti", realdata / "kitti-odom-06-excerpt", tmp_path / "labels", sequences=["06"])
    (row,) = summary.rows
    assert row["pairs"] == 50 and row["rejected"] <= 1, row
    assert row["t_err_med_cm"] < 1.5 and row["t_err_p95_cm"] < 2.6, row
    assert row["r_err_med_deg"] < 0.04 and row["r_err_p95_deg"] < 0.15, row
    assert abs(row["scale_med"] - 1.0) < 0.01, row  # a scale bias here is a drift the student learns
    records = [r for path in find_shards([tmp_path / "labels"]) for r in iter_records(path)]
    assert len(records) == 50 and all(r.gt_T_prev_cur is not None for r in records)
    assert sum(r.valid.mean() for r in records) / len(records) > 0.3  # flow labels cover the static scene
