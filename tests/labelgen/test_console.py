"""Progress reports (a bar on a terminal, periodic lines elsewhere) and the -v/-q convention of both programs."""

from __future__ import annotations

import io
import logging

from click.testing import CliRunner

from labelgen.cli import main as labelgen
from labelgen.console import Progress
from trainer.cli import main as trainer


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_off_a_terminal_a_line_every_interval_with_rate_and_eta():
    stream, clock = io.StringIO(), Clock()
    with Progress("labelling pairs", stream=stream, every_s=30, clock=clock) as progress:
        progress.start(40)
        for _ in range(40):
            clock.now += 2.0  # 0.5 pairs/s
            progress.update(1)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "labelling pairs: 15/40 (37.5 %), 0.5 pairs/s, ETA 00:50"
    assert lines[1] == "labelling pairs: 30/40 (75.0 %), 0.5 pairs/s, ETA 00:20"
    assert lines[-1] == "labelling pairs: 40/40 (100.0 %), 0.5 pairs/s, done in 01:20"
    assert len(lines) == 3


def test_a_stopped_job_ends_on_its_eta_and_a_short_one_on_done():
    stream, clock = io.StringIO(), Clock()
    try:
        with Progress("evaluating pairs", total=10, stream=stream, clock=clock) as progress:
            clock.now += 4.0
            progress.update(4)
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert stream.getvalue() == "evaluating pairs: 4/10 (40.0 %), 1 pairs/s, ETA 00:06\n"
    silent = io.StringIO()
    try:
        with Progress("evaluating pairs", total=10, stream=silent, clock=clock):
            raise FileNotFoundError  # before the first pair: the error alone speaks
    except FileNotFoundError:
        pass
    assert silent.getvalue() == ""
    stream = io.StringIO()
    with Progress("evaluating pairs", total=10, stream=stream, clock=clock) as progress:
        progress.update(7)  # fewer than announced (dropped frames), but finished: in no time
    assert stream.getvalue() == "evaluating pairs: 7/10 (70.0 %), done in 00:00\n"


def test_on_a_terminal_a_tqdm_bar_and_nothing_when_disabled():
    stream = io.StringIO()
    with Progress("rendering frames", total=5, unit="frames", stream=stream, bar=True) as progress:
        progress.update(5)
    assert "rendering frames" in stream.getvalue() and "5/5" in stream.getvalue() and "\r" in stream.getvalue()
    quiet = io.StringIO()
    with Progress("rendering frames", total=5, stream=quiet, enabled=False) as progress:
        progress.update(5)
    assert quiet.getvalue() == ""


SYNTH = ["synth", "--width", "160", "--height", "96", "--fx", "100", "--fy", "100", "--cx", "80", "--cy", "48"]


def test_labelgen_progress_on_a_pipe_and_quiet_after_the_subcommand(tmp_path):
    result = CliRunner().invoke(labelgen, [*SYNTH, "--out", str(tmp_path / "a"), "--frames", "2", "-j", "1"])
    assert result.exit_code == 0, result.output
    assert "rendering frames: 2/2 (100.0 %)" in result.stderr and "done in" in result.stderr
    quiet = CliRunner().invoke(labelgen, [*SYNTH, "--out", str(tmp_path / "b"), "--frames", "2", "-j", "1", "-q"])
    assert quiet.exit_code == 0, quiet.output
    assert "rendering frames" not in quiet.stderr and "frames             2" in quiet.stdout


def test_v_and_q_set_the_log_level_after_the_subcommand_of_both_programs(tmp_path):
    root = logging.getLogger()
    before = root.level
    try:
        for program, args, level in (
            (labelgen, ["info", "kitti", "--root", str(tmp_path), "-vv"], logging.DEBUG),
            (labelgen, ["verify", str(tmp_path / "none"), "-v"], logging.INFO),
            (labelgen, ["verify", str(tmp_path / "none")], logging.WARNING),
            (trainer, ["metrics", "--gt", "a", "--est", "b", "-q"], logging.WARNING),
            (trainer, ["metrics", "--gt", "a", "--est", "b"], logging.INFO),
            (trainer, ["metrics", "--gt", "a", "--est", "b", "-qq"], logging.ERROR),
        ):
            result = CliRunner().invoke(program, args)
            assert result.exit_code == 1 and result.output.startswith("error: "), result.output  # no usage error
            assert root.level == level, args
        assert "-q, --quiet" in CliRunner().invoke(trainer, ["eval", "--help"]).output
        assert "-v, --verbose" in CliRunner().invoke(labelgen, ["export-poses", "--help"]).output
    finally:
        root.setLevel(before)
