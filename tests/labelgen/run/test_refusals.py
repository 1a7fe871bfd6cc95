"""What a labelling run refuses, each in one line, and what it leaves behind: an output folder that is
not labelgen's, a run that fails before its first shard, a config.json it cannot write, a malformed
--ray address or config file, a guess that needs an IMU the sequence lacks, and labels whose pose
explains none of the image motion."""

from __future__ import annotations

import json
import shutil
import subprocess

import cv2
import pytest
from click.testing import CliRunner
from helpers import one_line_error
from labelling import command, label, label_logged

from labelgen.cli import main
from labelgen.run.output import LOCK
from labelgen.shards import find_shards, iter_records

# the labelling of no_truth_street (labelling.NO_TRUTH) as options
NO_TRUTH_ARGS = ["--shard-size", "3", "--width", "320", "--height", "96"]

# --- the output folder ---------------------------------------------------------------------------------


def test_a_training_run_or_a_dataset_root_is_refused_and_left_as_it_was(rendered, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"lr": 0.001}\n')
    (run / "model.pt").write_bytes(b"weights")
    message = one_line_error(label(rendered, run))
    assert message == (
        f"error: {run}: not an output folder of labelgen (it holds config.json, model.pt, and no {LOCK}); "
        "label into a new or empty folder, or one that labelgen wrote"
    )
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "model.pt"]
    assert (run / "config.json").read_text() == '{"lr": 0.001}\n'
    before = sorted(p.relative_to(rendered) for p in (rendered / "data").rglob("*"))
    assert "not an output folder of labelgen (it holds s, and no" in one_line_error(label(rendered, rendered / "data"))
    assert sorted(p.relative_to(rendered) for p in (rendered / "data").rglob("*")) == before


def test_a_folder_labelgen_wrote_and_an_empty_one_are_labelled_into(rendered, reference, tmp_path, caplog):
    again = tmp_path / "again"
    shutil.copytree(reference, again)
    result, skipped = label_logged(rendered, again, caplog)
    assert result.exit_code == 0 and skipped == 3, result.output
    empty = tmp_path / "empty"
    empty.mkdir()
    assert label(rendered, empty).exit_code == 0
    assert (empty / "manifest.json").is_file() and (empty / LOCK).is_file()


def test_a_run_that_fails_before_its_first_shard_leaves_no_folder(rendered, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(rendered / "data", data)
    for k in (0, 1):  # frame 3 of half the size: the run fails at pair (2, 3)
        image = data / "s" / "sequences" / "00" / f"image_{k}" / "000003.png"
        grey = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(image), cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2)))
    out, empty = tmp_path / "new" / "out", tmp_path / "empty"
    empty.mkdir()
    args = ["synthetic", "--root", str(data), "--shard-size", "6", "-j", "1", "--width", "320", "--height", "96"]
    for folder in (out, empty):
        message = one_line_error(CliRunner().invoke(main, [*args, "--out", str(folder)]))
        assert "000003.png: frame 3 is 248x75 pixels, the sequence's frames 496x150" in message
    assert not out.exists() and (tmp_path / "new").is_dir()  # the folder the run made is gone again
    assert empty.is_dir() and not list(empty.iterdir())  # the user's empty folder is left empty


def test_a_config_json_that_cannot_be_written_names_the_file_and_leaves_no_folder(rendered, tmp_path):
    if shutil.which("prlimit") is None:
        pytest.skip("needs prlimit to limit the file size")
    out = tmp_path / "out"
    result = subprocess.run(["prlimit", "--fsize=100", *command(rendered, out)], capture_output=True, text=True)
    message = one_line_error(result)
    assert message == f"error: {out / 'config.json'}: cannot write config.json (File too large); it is left as it was"
    assert not out.exists()


# --- malformed options and files ---------------------------------------------------------------------------


@pytest.mark.parametrize("address", ["not a host", "10.0.0.5", "host:port", ":6379"])
def test_a_malformed_ray_address_is_one_line_before_anything_is_written(rendered, tmp_path, address):
    message = one_line_error(label(rendered, tmp_path / "out", "--ray", address))
    assert message == (
        f"error: --ray '{address}': expected 'auto' or the address of the cluster's head as HOST:PORT, "
        "e.g. 10.0.0.5:6379"
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("text", "found"), [("- 1\n- 2\n", "found a list"), ("5\n", "found 5")])
def test_a_config_file_whose_top_level_is_no_table_is_one_line(rendered, tmp_path, text, found):
    path = tmp_path / "list.yaml"
    path.write_text(text)
    for extra in ([], ["--width", "320"]):  # the options below the file are set into it
        message = one_line_error(label(rendered, tmp_path / "out", "--config", str(path), *extra))
        assert message == f"error: {path}: expected a table of settings (key: value lines) at the top, {found}"
    assert not (tmp_path / "out").exists()


# --- guesses and the quality gate -------------------------------------------------------------------------


def test_the_gyro_guess_refuses_a_sequence_without_imu(no_truth_street, tmp_path):
    args = ["kitti", "--root", str(no_truth_street), "--seq", "00", "--out", str(tmp_path / "out"), "--guess", "gyro"]
    message = one_line_error(CliRunner().invoke(main, args))
    assert message == (
        "error: --guess gyro (labels.registration.guess) needs the IMU and the camera-IMU calibration, which "
        "kitti 00 lacks (no IMU: no KITTI raw folder given (raw_root / --raw-root)); give its IMU (KITTI: "
        "--raw-root) or use --guess pnp"
    )
    assert not (tmp_path / "out").exists()


def test_labels_whose_pose_explains_none_of_the_motion_are_rejected(no_truth_street, no_truth_reference, tmp_path):
    """From a standing start, constant velocity guesses no motion and ICP keeps about none on a street
    where the car drives a metre a frame (no IMU, so no gyro check): every pair is wrong by a whole
    step and must be rejected, while the PnP labels of the same pairs pass."""
    out = tmp_path / "out"
    args = ["kitti", "--root", str(no_truth_street), "--seq", "00", "--out", str(out), "-j", "1"]
    result = CliRunner().invoke(main, [*args, *NO_TRUTH_ARGS, "--guess", "constant-velocity"])
    assert result.exit_code == 0, result.output
    records = [r for shard in find_shards([out]) for r in iter_records(shard)]
    assert len(records) == 8 and not any(r.valid_pair for r in records)
    for r in records:
        assert r.reject_reason.startswith("pose explains little of the image motion: "), r.reject_reason
        assert r.reject_reason.endswith("% of the textured points match where it moves them < 50 %")
    assert "rejected: unexplained x8" in result.output
    summary = json.loads(CliRunner().invoke(main, ["inspect", str(out), "--json"]).output)
    assert summary["00"]["rejected"] == {"unexplained": 8}
    good = [r for shard in find_shards([no_truth_reference]) for r in iter_records(shard)]
    assert len(good) == 8 and all(r.valid_pair for r in good)
