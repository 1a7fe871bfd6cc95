"""Crash consistency of training: `trainer train` SIGKILLed at random points and inside checkpoint writes,
then resumed from last.pt (started again where none was written yet), ends with the weights of a run
that was never interrupted.

The kills inside a write go through a wrapper that replaces torch.save in the child: at the chosen save
it writes half the checkpoint (or all of it, before the rename), prints a marker and waits to be killed.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from training import params, small_config

from trainer import checkpoint
from trainer.config import from_dict
from trainer.train import train

REPO = Path(__file__).resolve().parents[2]
STEPS = 6
MARKER = "CRASH-POINT"
WRAPPER = f"""
import io, os, sys, time
import torch

real, mode, at, count = torch.save, os.environ["CRASH_MODE"], int(os.environ["CRASH_AT"]), 0


def save(obj, f, *args, **kwargs):
    global count
    count += 1
    if mode == "none" or count != at:
        return real(obj, f, *args, **kwargs)
    buffer = io.BytesIO()
    real(obj, buffer)
    data = buffer.getvalue()
    f.write(data[: len(data) // 2] if mode == "mid-write" else data)
    f.flush()
    print("{MARKER}", flush=True)
    time.sleep(600)


torch.save = save
from trainer.cli import main

sys.argv = ["trainer", *sys.argv[1:]]
main()
"""


def start(args: list[str], tmp_path: Path, mode: str = "none", at: int = 0) -> subprocess.Popen:
    wrapper = tmp_path / "wrapper.py"
    wrapper.write_text(WRAPPER)
    env = os.environ | {"CRASH_MODE": mode, "CRASH_AT": str(at), "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, str(wrapper), *args, "-q"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, cwd=tmp_path,
    )  # fmt: skip


def command(config: Path, out: Path) -> list[str]:
    """Resume from last.pt when the killed runs left one, else start the run again."""
    last = out / "last.pt"
    return ["train", "--resume", str(last)] if last.is_file() else ["train", "--config", str(config)]


def kill_at_marker(process: subprocess.Popen) -> bool:
    """SIGKILL the process once it prints the marker; False when it ended without printing it."""
    for line in process.stdout:
        if MARKER in line:
            process.send_signal(signal.SIGKILL)
            process.wait()
            return True
    process.wait()
    return False


def kill_after(process: subprocess.Popen, seconds: float) -> bool:
    """SIGKILL the process after seconds; False when it ended before."""
    try:
        process.wait(timeout=seconds)
        return False
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGKILL)
        process.wait()
        return True


def check_left_state(out: Path) -> None:
    """After a kill: last.pt, where there is one, is a whole checkpoint; a .tmp beside it is never read."""
    if (out / "last.pt").is_file():
        ckpt = checkpoint.load(out / "last.pt")
        assert 1 <= ckpt["step"] <= STEPS


@pytest.mark.slow
def test_sigkill_during_training_and_checkpoint_writes_then_resume_gives_the_uninterrupted_weights(
    trainer_labels, tmp_path
):
    settings = dict(steps=STEPS, checkpoint_every=1, data={"window": 2, "workers": 0, "flip": 0.5, "jitter": 0.2})
    whole = train(from_dict(small_config(trainer_labels, tmp_path / "whole", **settings)))
    out = tmp_path / "crashed"
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, out, **settings)))
    rng = random.Random(36)
    kills = [("delay", rng.uniform(2.0, 12.0)) for _ in range(2)]
    kills += [("mid-write", rng.randint(1, 2)), ("written, not renamed", rng.randint(1, 3)), ("mid-write", 1)]
    for mode, at in kills:
        if mode == "delay":
            killed = kill_after(start(command(config, out), tmp_path), at)
        else:
            killed = kill_at_marker(start(command(config, out), tmp_path, mode, at))
            if killed:  # the checkpoint being written lies beside last.pt as a .tmp, which is never read
                assert (out / "last.pt.tmp").is_file()
        check_left_state(out)
    rest = start(command(config, out), tmp_path)
    output, _ = rest.communicate(timeout=600)
    assert rest.returncode == 0, output
    assert not (out / "last.pt.tmp").exists()  # the finished run's last write replaced it
    a, b = checkpoint.load_model(whole.last)[0], checkpoint.load_model(out / "last.pt")[0]
    assert checkpoint.load(out / "last.pt")["step"] == STEPS
    assert torch.allclose(params(a), params(b), rtol=0, atol=1e-6), (params(a) - params(b)).abs().max()


def test_a_write_that_fails_leaves_the_checkpoint_and_no_temporary_file(tmp_path, monkeypatch):
    checkpoint.save(tmp_path / "last.pt", step=1)

    def broken(obj, f):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError):
        checkpoint.save(tmp_path / "last.pt", step=2)
    monkeypatch.undo()
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 1
    assert not (tmp_path / "last.pt.tmp").exists()
