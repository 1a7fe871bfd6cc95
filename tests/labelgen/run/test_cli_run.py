"""labelgen end to end: CLI runs in both formats, resume after SIGKILL, config changes, verify, lock, inspect."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import numpy as np
from click.testing import CliRunner
from labelling import SHARDS, command, label, label_logged, shard_bytes
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from labelgen.cli import main
from labelgen.run.label import STAGES, share_out
from labelgen.run.output import OutputFolder
from labelgen.run.summary import stage_medians
from labelgen.shards import iter_records
from labelgen.shards import manifest as manifest_module
from labelgen.shards.manifest import ManifestText


def test_run_writes_shards_manifest_config_and_summary(reference):
    assert sorted(shard_bytes(reference)) == SHARDS
    manifest = json.loads((reference / "manifest.json").read_text())
    assert sum(e["records"] for e in manifest["shards"].values()) == 6
    assert json.loads((reference / "config.json").read_text())["config"]["labels"]["flow"]["width"] == 320
    records = [r for name in sorted(shard_bytes(reference)) for r in iter_records(reference / name)]
    assert [r.index_cur for r in records] == [1, 2, 3, 4, 5, 6]
    assert records[0].flow.shape == (96, 320, 2) and records[0].imu_t_ns is not None


def test_the_manifest_text_is_json_dumps_with_each_entry_encoded_once(reference, monkeypatch):
    """ManifestText gives json.dumps(indent=1, sort_keys=True) to the character, over saves that add,
    replace and drop entries, with other top-level fields and with no shards; an entry kept from one save
    to the next is not encoded again."""
    real = json.loads((reference / "manifest.json").read_text())
    entry = next(iter(real["shards"].values()))
    text = ManifestText()
    manifest: dict = {"shards": {}}
    assert text(manifest) == json.dumps(manifest, indent=1, sort_keys=True)
    assert text({}) == json.dumps({}, indent=1, sort_keys=True)
    encoded = []
    nested = manifest_module._nested
    monkeypatch.setattr(
        manifest_module, "_nested", lambda value, depth: (encoded.append(depth), nested(value, depth))[1]
    )
    for name in ("b_3-4.mcap", "a_1-2.mcap", 'c_\u00e9-"q".mcap'):  # unsorted, one needing escapes
        manifest["shards"][name] = json.loads(json.dumps(entry)) | {"first": len(manifest["shards"])}
        encoded.clear()
        assert text(manifest) == json.dumps(manifest, indent=1, sort_keys=True)
        assert encoded.count(2) == 1  # the new entry only
    manifest["shards"]["a_1-2.mcap"] = {**entry, "stats": {"se3": [[float("nan"), 1e-300, -0.0]]}}
    del manifest["shards"]["b_3-4.mcap"]
    manifest["note"] = {"x": [1, {"y": None}], "empty": []}
    assert text(manifest) == json.dumps(manifest, indent=1, sort_keys=True)
    assert (reference / "manifest.json").read_text() == ManifestText()(real) + "\n"


def test_the_cli_run_gives_the_reference_shards(rendered, reference, tmp_path):
    result = label(rendered, tmp_path)
    assert result.exit_code == 0, result.output
    assert shard_bytes(tmp_path) == shard_bytes(reference)


def test_npz_format_has_the_same_labels(rendered, reference, tmp_path):
    out = tmp_path / "npz"
    assert label(rendered, out, "--format", "npz").exit_code == 0
    a = [r for n in sorted(shard_bytes(reference)) for r in iter_records(reference / n)]
    b = [r for n in sorted(shard_bytes(out)) for r in iter_records(out / n)]
    assert len(a) == len(b) == 6
    for x, y in zip(a, b, strict=True):
        assert (x.T_prev_cur == y.T_prev_cur).all() and (x.flow == y.flow).all() and (x.valid == y.valid).all()


def test_the_summary_says_where_the_time_of_a_pair_went(rendered, tmp_path):
    result = label(rendered, tmp_path / "timed")
    assert result.exit_code == 0, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("time per pair"))
    assert line.startswith("time per pair (median of 6 pairs, one core each): read ")
    assert all(f"{stage} " in line for stage in STAGES) and line.endswith(" ms")
    again = label(rendered, tmp_path / "timed")
    assert "time per pair: no pairs labelled in this run" in again.output


def test_stage_medians_are_per_stage_and_of_the_whole_pair():
    pairs = [{"read": 1.0, "flow": 4.0}, {"read": 3.0, "flow": 1.0}, {"read": 2.0, "flow": 2.0}]
    assert stage_medians(pairs) == {"read": 2.0, "flow": 2.0, "pair": 4.0} and stage_medians([]) == {}
    shared = share_out([{"shard": 1.0}, {}], "shard", 3.0)
    assert shared == [{"shard": 2.5}, {"shard": 1.5}]


def test_rerun_skips_and_changed_config_recomputes(rendered, reference, tmp_path, caplog):
    out = tmp_path / "changed"
    shutil.copytree(reference, out)
    quiet = label(rendered, out)  # the skipped shards are a log line, shown with -v, not on stdout
    assert quiet.exit_code == 0 and "skipped" not in quiet.output and "shards and manifest in" in quiet.output
    again, skipped = label_logged(rendered, out, caplog)
    assert again.exit_code == 0 and skipped == 3
    before = shard_bytes(out)
    changed, skipped = label_logged(rendered, out, caplog, "--guess", "constant-velocity")
    assert changed.exit_code == 0 and skipped == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(manifest["shards"]) == 3 and shard_bytes(out).keys() == before.keys()


def test_resume_after_sigkill_gives_identical_shards(rendered, reference, tmp_path, caplog):
    out = tmp_path / "killed"
    proc = subprocess.Popen(command(rendered, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not any(p.suffix == ".mcap" for p in out.glob("*")):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # How far the run got before the kill landed depends on scheduling (a loaded machine may let it
    # finish): what must hold is that the rerun keeps exactly the listed shards and remakes the rest.
    listed = json.loads((out / "manifest.json").read_text())["shards"] if (out / "manifest.json").is_file() else {}
    resumed, skipped = label_logged(rendered, out, caplog)
    assert resumed.exit_code == 0, resumed.output
    assert skipped == len(listed), resumed.output
    assert shard_bytes(out) == shard_bytes(reference)
    assert not list(out.glob("*.tmp"))


def test_verify_names_a_truncated_shard_and_the_next_run_remakes_it(rendered, reference, tmp_path):
    out = tmp_path / "truncated"
    shutil.copytree(reference, out)
    bad = out / "s_000003-000004.mcap"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    result = CliRunner().invoke(main, ["verify", str(out)])
    assert result.exit_code == 1 and "BAD s_000003-000004.mcap" in result.output
    assert "BAD s_000001-000002.mcap" not in result.output
    assert label(rendered, out).exit_code == 0
    assert shard_bytes(out) == shard_bytes(reference)
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


def test_lock_refuses_a_second_run(rendered, tmp_path):
    out = tmp_path / "locked"
    with OutputFolder(out):
        result = label(rendered, out)
    assert result.exit_code == 1
    assert "another labelgen run is using this output folder" in result.output


def test_inspect_summary_pngs_plot_and_export(reference, tmp_path):
    runner = CliRunner()
    summary = runner.invoke(main, ["inspect", str(reference), "--json"])
    assert summary.exit_code == 0 and json.loads(summary.output)["s"]["pairs"] == 6
    pngs = runner.invoke(
        main,
        ["inspect", str(reference), "--png", str(tmp_path), "--pairs", "0,4", "--plot", str(tmp_path / "traj.png")],
    )
    assert pngs.exit_code == 0, pngs.output
    assert sorted(p.name for p in tmp_path.glob("s_*.png")) == ["s_000000-000001.png", "s_000004-000005.png"]
    assert (tmp_path / "traj.png").stat().st_size > 1000
    export = runner.invoke(main, ["export-poses", str(reference), "--out", str(tmp_path / "poses")])
    assert export.exit_code == 0, export.output
    assert [p.name for p in (tmp_path / "poses").iterdir()] == ["s.txt"]
    assert len((tmp_path / "poses" / "s.txt").read_text().splitlines()) == 7


def test_user_errors_are_one_line(rendered, tmp_path):
    runner = CliRunner()
    missing = runner.invoke(main, ["kitti", "--root", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert missing.exit_code == 1 and missing.output.startswith("error:") and "Traceback" not in missing.output
    unknown = label(rendered, tmp_path / "o", "--seq", "zz")
    assert unknown.exit_code == 1 and "no sequence 'zz'" in unknown.output
    bad = label(
        rendered, tmp_path / "o", "--registration", "nope"
    )  # a click Choice: a usage error naming the valid ones
    assert bad.exit_code == 2 and "'nope' is not one of 'o3d-point-to-plane', 'o3d-gicp', 'kiss-icp'" in bad.output


def test_foxglove_world_frame_runs_on_across_shards(reference):
    """Every shard starts at the ground-truth pose of its first frame, so in Foxglove camera_gt is the
    sequence's ground truth in one world frame across shards, and the label camera starts each shard on it."""
    from labelgen.core.geometry import chain
    from labelgen.shards import mcap_format, read_info

    names = sorted(shard_bytes(reference))
    records = [r for name in names for r in iter_records(reference / name)]
    truth = chain(np.array([r.gt_T_prev_cur for r in records]))  # (7, 4, 4), frame 0 at the origin
    B = mcap_format.BODY_T_OPTICAL
    gt, label_starts = [], []
    for name in names:
        info = read_info(reference / name)
        assert np.allclose(info.start_pose, truth[info.first - 1], atol=1e-9)
        assert info.start_pose_source == "ground_truth"
        with open(reference / name, "rb") as f:
            tf = [
                d for _, _, _, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(["/tf"])
            ]
        poses = [{t.child_frame_id: t for t in d.transforms} for d in tf]
        gt += [
            [p["camera_gt"].translation.x, p["camera_gt"].translation.y, p["camera_gt"].translation.z] for p in poses
        ]
        first = poses[0]["camera"].translation
        label_starts.append(([first.x, first.y, first.z], (B @ truth[info.first])[:3, 3]))
    assert np.allclose(gt, (B @ truth[1:])[:, :3, 3], atol=1e-9)
    for start, true in label_starts:
        assert np.linalg.norm(np.subtract(start, true)) < 0.05
