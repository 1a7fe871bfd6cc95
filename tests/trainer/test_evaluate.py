"""trainer eval: whole-sequence runs with the state carried, baselines, every artifact, perturbations."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner
from training import small_config

from labelgen.eval.trajectory_io import read_kitti_trajectory, read_tum_trajectory
from labelgen.shards import find_shards, iter_records, read_info, write_shard
from trainer.cli import main
from trainer.config import from_dict
from trainer.evaluate import Evaluation, run_evaluation, sequence_records
from trainer.report import write_json
from trainer.train import train


@pytest.fixture(scope="module")
def tiny_checkpoint(trainer_labels, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_run")
    return train(from_dict(small_config(trainer_labels, out, steps=2))).last


def test_eval_writes_poses_table_plots_and_latency(trainer_labels, tiny_checkpoint, tmp_path):
    args = ["eval", "--ckpt", f"VIO-U={tiny_checkpoint}", "--labels", str(trainer_labels), "--seq", "s"]
    result = CliRunner().invoke(main, [*args, "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "| VIO-U | deepvio |" in result.output and "ms per frame" in result.output
    assert "evaluating pairs: 8/8 (100.0 %)" in result.stderr and "done in" in result.stderr  # off a terminal
    folder = tmp_path / "VIO-U" / "s"
    methods = ("deepvio", "imu-branch", "lstm-imu", "gyro-const-speed", "strapdown", "stereo-se3", "constant-velocity")
    for method in ("gt", *methods):
        kitti = read_kitti_trajectory(folder / f"{method}.txt")
        tum = read_tum_trajectory(folder / f"{method}.tum")
        assert len(kitti.poses) == len(tum.poses) == 9  # 8 pairs -> 9 poses
        np.testing.assert_allclose(kitti.poses[:, :3, 3], tum.poses[:, :3, 3], atol=1e-6)
    for name in ("s_trajectory.png", "s_errors.png"):
        assert (tmp_path / "VIO-U" / name).stat().st_size > 1000
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert set(summary["tables"]["VIO-U"]) == set(methods)
    assert summary["latency"]["VIO-U"]["median_ms"] > 0
    teacher = summary["tables"]["VIO-U"]["stereo-se3"]["sequences"]["s"]
    assert teacher["t_rel"] is None and teacher["segments"] == 0  # 8 pairs: too short for the devkit
    events = tensorboard(tiny_checkpoint.parent)  # the checkpoint's training folder: evaluation logged there
    ape = summary["tables"]["VIO-U"]["deepvio"]["sequences"]["s"]["ape_se3_m"]
    assert any(e.step == 2 and e.value == pytest.approx(ape) for e in events.Scalars("eval/s/deepvio/ape_se3_m"))
    assert "eval/deepvio/rpe_m" in events.Tags()["scalars"]
    image = events.Images("eval/s/trajectory")[0]
    assert image.step == 2 and image.width > 100 and image.height > 100
    assert 0 < teacher["ape_sim3_m"] <= teacher["ape_se3_m"] < 0.1 and 0 < teacher["rpe_m"] < 0.05, teacher
    assert "avg APE m" in (tmp_path / "table.md").read_text() and "avg RPE deg" in (tmp_path / "table.md").read_text()
    assert 0 < teacher["rpe_rot_deg"] < 1 and teacher["ape_rot_deg"] > 0, teacher
    evo_files = pytest.importorskip("evo.tools.file_interface")
    rotation = evo_files.load_res_file(tmp_path / "evo" / "rpe_angle_deg" / "VIO-U_s_stereo-se3.zip")
    assert rotation.stats["rmse"] == pytest.approx(teacher["rpe_rot_deg"], rel=1e-12)
    assert rotation.info["est_name"] == "stereo-se3 (VIO-U, s)" and len(rotation.np_arrays["timestamps"]) == 8
    assert len(list((tmp_path / "evo").rglob("*.zip"))) == 4 * len(methods)
    assert (tmp_path / "table.md").read_text().startswith("| model | method |")


def test_eval_in_parallel_processes_gives_the_files_and_figures_of_j1(trainer_labels, tiny_checkpoint, tmp_path):
    """-j 3 spreads the clean pass and the robustness tests' passes over processes: every pose file, evo
    result and figure is that of -j 1 (the latency, measured beside the others, and the paths aside)."""
    args = ["eval", "--ckpt", f"m={tiny_checkpoint}", "--labels", str(trainer_labels), "--seq", "s", "--robustness"]
    for workers in ("1", "3"):
        result = CliRunner().invoke(main, [*args, "--out", str(tmp_path / workers), "-j", workers])
        assert result.exit_code == 0, result.output
    serial, parallel = ({p.relative_to(tmp_path / w): p.read_bytes() for p in (tmp_path / w).rglob("*")
                         if p.suffix in (".txt", ".tum", ".zip")} for w in ("1", "3"))  # fmt: skip
    assert len(serial) == 2 * 8 + 4 * 7 and serial == parallel
    figures = [json.loads((tmp_path / w / "metrics.json").read_text()) for w in ("1", "3")]
    for summary in figures:
        del summary["latency"], summary["plots"]
    assert figures[0] == figures[1] and len(figures[0]["robustness"]["m"]) == 5


def test_ground_truth_and_teacher_trajectories_chain_the_shard_poses(trainer_labels, tiny_checkpoint, tmp_path):
    CliRunner().invoke(main, ["eval", "--ckpt", str(tiny_checkpoint), "--labels", str(trainer_labels), "--seq", "s",
                              "--out", str(tmp_path)])  # fmt: skip
    records = sequence_records([trainer_labels], "s")
    folder = next(tmp_path.glob("*/s"))
    gt, teacher = read_kitti_trajectory(folder / "gt.txt").poses, read_kitti_trajectory(folder / "stereo-se3.txt").poses
    end_gt, end_teacher, last = np.eye(4), np.eye(4), np.eye(4)
    for r in records:
        last = r.T_prev_cur if r.valid_pair else last  # a rejected label is not what the student learns
        end_gt, end_teacher = end_gt @ r.gt_T_prev_cur, end_teacher @ last
    np.testing.assert_allclose(gt[-1], end_gt, atol=1e-6)
    np.testing.assert_allclose(teacher[-1], end_teacher, atol=1e-6)


def test_perturbed_eval_drops_camera_frames(trainer_labels, tiny_checkpoint, tmp_path):
    args = ["eval", "--ckpt", f"m={tiny_checkpoint}", "--labels", str(trainer_labels), "--seq", "s", "--out"]
    result = CliRunner().invoke(main, [*args, str(tmp_path), "--perturb", "cam-drop=0.5,imu-drop=0.9"])
    assert result.exit_code == 0, result.output
    poses = read_kitti_trajectory(tmp_path / "m" / "s" / "deepvio.txt").poses
    assert len(poses) == 9 - round(0.5 * 7)  # 7 inner frames, half of them dropped
    assert json.loads((tmp_path / "metrics.json").read_text())["perturbation"] == "cam-drop=0.5,imu-drop=0.9"
    bad = CliRunner().invoke(main, [*args, str(tmp_path), "--perturb", "imu-drop=2"])
    assert bad.exit_code == 1 and "imu-drop" in bad.output


def test_eval_names_a_missing_sequence(trainer_labels, tiny_checkpoint, tmp_path):
    args = ["eval", "--ckpt", str(tiny_checkpoint), "--labels", str(trainer_labels), "--seq", "09", "--out"]
    result = CliRunner().invoke(main, [*args, str(tmp_path)])
    assert result.exit_code == 1 and "no shards for sequence(s) 09" in result.output


def test_robustness_table_measures_what_each_imu_fault_did(trainer_labels, tiny_checkpoint, tmp_path):
    args = ["eval", "--ckpt", f"m={tiny_checkpoint}", "--labels", str(trainer_labels), "--seq", "s", "--out"]
    result = CliRunner().invoke(main, [*args, str(tmp_path), "--robustness"])
    assert result.exit_code == 0, result.output
    table = json.loads((tmp_path / "metrics.json").read_text())["robustness"]["m"]
    assert set(table) == {"clean", "Mis-c:10°", "Unsyn:20ms", "IMU-D:90%", "Cam-D:50%"}
    assert table["clean"]["gyro_change"] is None and table["Cam-D:50%"]["gyro_change"] is None
    assert all(table[t]["gyro_change"]["pair_rms_deg"] > 0 for t in ("Mis-c:10°", "Unsyn:20ms", "IMU-D:90%"))
    assert set(table["clean"]["methods"]) == {"deepvio", "imu-branch", "lstm-imu"}
    assert "gyro change deg/pair" in (tmp_path / "table.md").read_text()


def test_gyro_change_of_a_miscalibration_is_the_rotated_integral(trainer_labels):
    from labelgen.core import se3
    from trainer import baselines
    from trainer.faults import gyro_change
    from trainer.perturb import apply_perturbations, parse_perturbations

    records = sequence_records([trainer_labels], "s")
    perturbed, report = apply_perturbations(records, parse_perturbations("miscalib=10"), seed=0)
    R = se3.exp(np.concatenate([np.radians(10) * np.asarray(report.rotation_axis), np.zeros(3)]))[:3, :3]
    expected = [(R - np.eye(3)) @ baselines.gyro_integral(r) for r in records]
    rms = np.degrees(np.sqrt(np.mean(np.sum(np.square(expected), axis=1))))
    change = gyro_change(records, perturbed)
    assert change["pair_rms_deg"] == pytest.approx(rms, rel=1e-6)
    total = np.degrees(np.linalg.norm(np.sum(expected, axis=0)))  # 8 pairs: one run of all of them
    assert change["run_deg"] == pytest.approx(total, rel=1e-6)
    assert gyro_change(records, records) == {"pair_rms_deg": 0.0, "run_deg": 0.0}


def test_run_evaluation_returns_the_summary_metrics_json_holds(trainer_labels, tiny_checkpoint, tmp_path):
    summary = run_evaluation({"m": tiny_checkpoint}, [str(trainer_labels)], ["s"], tmp_path)
    assert isinstance(summary, Evaluation) and summary.out == tmp_path
    write_json(tmp_path / "again.json", summary.to_dict())
    assert (tmp_path / "again.json").read_bytes() == (tmp_path / "metrics.json").read_bytes()
    assert (tmp_path / "table.md").read_text() == summary.table_md + "\n"
    [(model, baseline, ours, _, _)] = summary.checks(["constant-velocity"])
    assert (model, baseline, ours) == ("m", "constant-velocity", summary.tables["m"]["deepvio"]["mean"]["t_rel"])
    with pytest.raises(ValueError, match="no baseline 'oracle'"):
        summary.checks(["oracle"])


def tensorboard(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder / "tb"), size_guidance={"images": 0, "tensors": 0, "scalars": 0})
    events.Reload()
    return events


def test_tensorboard_holds_the_config_as_text_and_hparams_with_the_final_metrics(tiny_checkpoint):
    from tensorboard.plugins.hparams import plugin_data_pb2

    run = tiny_checkpoint.parent
    events = tensorboard(run)
    (text,) = [e.tensor_proto.string_val[0].decode() for e in events.Tensors("config/text_summary")]
    assert '"use_imu": true' in text and text.startswith("    {")  # a code block of the resolved config
    content = events.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    hparams = start.session_start_info.hparams
    assert hparams["model.use_imu"].string_value == "true" and hparams["batch_size"].number_value == 2
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    metrics = {m.name.tag for m in experiment.metric_infos}
    assert "final/train_total" in metrics and "final/best_val_total" not in metrics  # no validation: inf
    assert events.Scalars("final/train_total")[0].step == 2


def test_sequences_without_ground_truth_get_trajectories_and_plots_but_no_metrics(
    trainer_labels, tiny_checkpoint, tmp_path
):
    """KITTI 11-21 or a user's own drive: poses (KITTI, TUM) and the top view, metrics only where truth is."""
    folder = tmp_path / "untrue"
    folder.mkdir()
    for src in find_shards([trainer_labels]):
        info = dataclasses.replace(read_info(src), sequence="u")
        records = [dataclasses.replace(r, sequence="u", gt_T_prev_cur=None) for r in iter_records(src)]
        write_shard(folder / src.name.replace("_s_", "_u_"), records, info)
    labels = ["--labels", str(trainer_labels), "--labels", str(folder)]
    result = CliRunner().invoke(main, ["eval", "--ckpt", f"m={tiny_checkpoint}", *labels, "--seq", "s,u",
                                       "--out", str(tmp_path / "eval")])  # fmt: skip
    assert result.exit_code == 0, result.output
    out = tmp_path / "eval" / "m"
    for method in ("deepvio", "imu-branch", "stereo-se3", "gyro-const-speed"):
        assert len(read_kitti_trajectory(out / "u" / f"{method}.txt").poses) == 9
        assert len(read_tum_trajectory(out / "u" / f"{method}.tum").poses) == 9
    assert not (out / "u" / "gt.txt").exists() and not (out / "u" / "strapdown.txt").exists()
    assert (out / "u_trajectory.png").stat().st_size > 1000 and not (out / "u_errors.png").exists()
    assert (out / "s_errors.png").is_file()
    summary = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert set(summary["tables"]["m"]["deepvio"]["sequences"]) == {"s"}
    assert "without ground truth (trajectories and plots only, no metrics): u" in result.output
    alone = CliRunner().invoke(main, ["eval", "--ckpt", f"m={tiny_checkpoint}", *labels, "--seq", "u",
                                      "--out", str(tmp_path / "alone")])  # fmt: skip
    assert alone.exit_code == 0, alone.output
    assert "no sequence with ground truth: trajectories and plots only" in alone.output
    assert (tmp_path / "alone" / "m" / "u" / "deepvio.tum").is_file()
    expect = CliRunner().invoke(main, ["eval", "--ckpt", f"m={tiny_checkpoint}", *labels, "--seq", "u",
                                       "--out", str(tmp_path / "x"), "--expect-better", "lstm-imu"])  # fmt: skip
    assert expect.exit_code != 0 and "no sequence evaluated has ground truth" in expect.output
