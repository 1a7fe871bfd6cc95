"""The labelling options: their choices and shown defaults agree with the registries and RunConfig, the same
option names and defaults in both programs, and --pose-format (the older --format kitti|tum still works)."""

from __future__ import annotations

import click
import numpy as np
import pytest
from click.testing import CliRunner
from trajectories import curve

from labelgen.cli import main as labelgen
from labelgen.cli_options import DISPARITY_NAMES, GUESS_NAMES, ICP_NAMES, LABEL_DEFAULTS, REGISTRATION_NAMES
from labelgen.config import config_hash, load_config
from labelgen.eval.trajectory_io import write_tum
from labelgen.report.trajectory import label_sequences
from labelgen.stages.disparity import DISPARITY
from labelgen.stages.guess import GUESSES
from labelgen.stages.psmnet import torch_device
from labelgen.stages.registration import REGISTRATION
from labelgen.stages.registration_config import ICP_MODES
from trainer.cli import main as trainer


def test_choices_and_shown_defaults_are_those_of_the_library():
    assert (tuple(DISPARITY), tuple(REGISTRATION), tuple(GUESSES)) == (DISPARITY_NAMES, REGISTRATION_NAMES, GUESS_NAMES)
    assert ICP_MODES == ICP_NAMES
    cfg = load_config()
    labels = cfg.labels
    actual = {
        "fmt": cfg.format, "shard_size": str(cfg.shard_size), "image_codec": cfg.image_codec,
        "width": str(labels.flow.width), "height": str(labels.flow.height),
        "colour": "colour" if cfg.colour else "grey",
        "disparity": labels.disparity.backend, "disparity_scale": str(labels.disparity.scale),
        "device": labels.disparity.device, "registration": labels.registration.backend,
        "guess": labels.registration.guess, "icp": labels.registration.icp,
    }  # fmt: skip
    assert actual == LABEL_DEFAULTS


def test_the_device_defaults_to_auto_and_only_changes_the_hash_with_psmnet():
    assert torch_device("auto").type in ("cpu", "cuda")
    sgbm = config_hash(load_config())
    assert config_hash(load_config(None, {"labels.disparity.device": "cuda"})) == sgbm  # SGBM runs on the CPU
    psmnet = {"labels.disparity.backend": "psmnet"}
    assert config_hash(load_config(None, psmnet)) != config_hash(
        load_config(None, psmnet | {"labels.disparity.device": "cpu"})
    )


def _option(command: click.Command, name: str) -> click.Option:
    return next(p for p in command.params if isinstance(p, click.Option) and name in p.opts)


@pytest.mark.parametrize(("program", "path"), [(labelgen, ["kitti"]), (labelgen, ["euroc"]), (trainer, ["train"]),
                                               (trainer, ["eval"])])  # fmt: skip
def test_device_is_auto_and_workers_are_j_everywhere(program, path):
    device = _option(program.commands[path[0]], "--device")
    assert (device.show_default if isinstance(device.show_default, str) else device.default) == "auto", path
    help_text = CliRunner().invoke(program, [*path, "--help"], terminal_width=200).output
    assert "[default: auto]" in help_text or "[default: (auto)]" in help_text, help_text
    assert "-j, --workers" in help_text


def test_a_bad_backend_is_a_usage_error_listing_the_valid_names():
    result = CliRunner().invoke(labelgen, ["euroc", "--guess", "magic"])
    assert result.exit_code == 2
    assert "'magic' is not one of 'identity', 'constant-velocity', 'gyro', 'pnp'" in result.output


def test_euroc_seq_help_shows_euroc_names():
    help_text = CliRunner().invoke(labelgen, ["euroc", "--help"], terminal_width=200).output
    assert "e.g. 'MH_01_easy' or 'MH_01_easy,V1_01_easy'" in help_text and "00-08" not in help_text
    assert "'00-08'" in CliRunner().invoke(labelgen, ["kitti", "--help"], terminal_width=200).output


def test_export_poses_pose_format_and_the_deprecated_spellings(trainer_labels, tmp_path):
    folder = str(trainer_labels)
    kitti = CliRunner().invoke(labelgen, ["export-poses", folder, "--out", str(tmp_path / "all")])
    assert kitti.exit_code == 0 and "(KITTI format)" in kitti.output and not kitti.stderr
    files = sorted((tmp_path / "all").iterdir())
    assert [f.name for f in files] == [f"{s}.txt" for s in label_sequences(trainer_labels)]  # one file each
    assert len(files[0].read_text().splitlines()[-1].split()) == 12
    seq = files[0].stem
    export = ["export-poses", folder, "--seq", seq, "--out"]
    tum = CliRunner().invoke(labelgen, [*export, str(tmp_path / "t"), "--pose-format", "tum"])
    assert tum.exit_code == 0 and "(TUM format)" in tum.output and "deprecated" not in tum.stderr
    assert [p.name for p in (tmp_path / "t").iterdir()] == [f"{seq}.tum"]
    reference = (tmp_path / "t" / f"{seq}.tum").read_text()
    assert len(reference.splitlines()[-1].split()) == 8
    for name, old_spelling in (("o", ["--tum"]), ("f", ["--format", "tum"])):
        old = CliRunner().invoke(labelgen, [*export, str(tmp_path / name), *old_spelling])
        assert old.exit_code == 0 and "deprecated; use --pose-format" in old.stderr, old.output
        assert (tmp_path / name / f"{seq}.tum").read_text() == reference
    file = CliRunner().invoke(labelgen, [*export, str(tmp_path / "one.tum"), "--pose-format", "tum"])
    assert file.exit_code == 0 and "--out FILE is deprecated; --out is a folder" in file.stderr, file.output
    assert (tmp_path / "one.tum").read_text() == reference
    both = CliRunner().invoke(labelgen, [*export, str(tmp_path / "b"), "--pose-format", "kitti", "--format", "tum"])
    assert both.exit_code == 0 and "(KITTI format)" in both.output  # the new spelling wins
    help_text = CliRunner().invoke(labelgen, ["export-poses", "--help"]).output
    assert "--pose-format [kitti|tum]" in help_text and "--format" not in help_text
    assert "Output folder" in help_text


def test_pose_format_means_the_same_in_trainer_metrics(tmp_path):
    poses = curve(30)
    write_tum(tmp_path / "gt.tum", np.arange(30, dtype=np.int64) * 100_000_000, poses)
    for spelling in ("--pose-format", "--format"):
        files = ["--gt", str(tmp_path / "gt.tum"), "--est", str(tmp_path / "gt.tum"), spelling, "tum", "--json"]
        result = CliRunner().invoke(trainer, ["metrics", *files])
        assert result.exit_code == 0, result.output
        assert ("deprecated" in result.stderr) == (spelling == "--format")
    assert "--pose-format [kitti|tum]" in CliRunner().invoke(trainer, ["metrics", "--help"]).output


def test_labelling_out_help_is_true_for_every_labelling_command():
    for command in ("synthetic", "kitti", "euroc"):
        help_text = CliRunner().invoke(labelgen, [command, "--help"], terminal_width=200).output
        assert "make train reads labels/kitti" not in help_text and "Output folder of the shards" in help_text


@pytest.mark.parametrize(("program", "name", "words", "expected"), [
    (labelgen, "labelgen", "labelgen export-poses x --pose-format ", "plain,kitti\nplain,tum"),
    (labelgen, "labelgen", "labelgen kitti --guess ", "plain,identity\nplain,constant-velocity\nplain,gyro\nplain,pnp"),
    (trainer, "trainer", "trainer ev", "plain,eval"),
])  # fmt: skip
def test_shell_completion_as_the_readme_shows(program, name, words, expected):
    variable = f"_{name.upper()}_COMPLETE"
    script = CliRunner().invoke(program, [], prog_name=name, env={variable: "bash_source"})
    assert f"{variable}=bash_complete" in script.output
    assert f"complete -o nosort -F _{name}_completion {name}" in script.output
    env = {variable: "bash_complete", "COMP_WORDS": words, "COMP_CWORD": str(len(words.split(" ")) - 1)}
    assert CliRunner().invoke(program, [], prog_name=name, env=env).output.strip() == expected
