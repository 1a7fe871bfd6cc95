"""labelgen under faults: shards corrupted in place, broken manifests, unusable output folders, a full
disk, a lost lock race, empty dataset roots, and SIGKILL at random points of a run."""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from helpers import one_line_error
from labelling import SHARDS, command, label, label_logged, shard_bytes

from labelgen.cli import main
from labelgen.errors import LabelgenError, ShardFormatError
from labelgen.run.output import LOCK, OutputFolder
from labelgen.shards import iter_records, read_info
from labelgen.shards.api import check_consistent
from labelgen.shards.manifest import config_digest


def flip_bytes(path: Path) -> None:
    """Corrupt a file in place without changing its size."""
    blob = bytearray(path.read_bytes())
    middle = len(blob) // 2
    blob[middle : middle + 16] = bytes(b ^ 0xFF for b in blob[middle : middle + 16])
    path.write_bytes(bytes(blob))


@pytest.fixture
def labelled(reference, tmp_path) -> Path:
    """A finished copy of the reference output folder."""
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    return out


# --- the cache never keeps a corrupt shard -------------------------------------------------------------


def test_a_shard_corrupted_in_place_is_reported_and_remade(rendered, reference, labelled, caplog):
    bad = labelled / SHARDS[1]
    size = bad.stat().st_size
    flip_bytes(bad)
    assert bad.stat().st_size == size
    verify = CliRunner().invoke(main, ["verify", str(labelled)])
    assert verify.exit_code == 1 and f"BAD {SHARDS[1]}" in verify.output, verify.output
    assert "sha256 mismatch" in verify.output and f"BAD {SHARDS[0]}" not in verify.output
    rerun, skipped = label_logged(rendered, labelled, caplog)
    assert rerun.exit_code == 0 and skipped == 2, rerun.output
    assert shard_bytes(labelled) == shard_bytes(reference)
    assert CliRunner().invoke(main, ["verify", str(labelled)]).exit_code == 0


def test_a_shard_the_manifest_does_not_list_is_reported(labelled):
    shutil.copyfile(labelled / SHARDS[0], labelled / "s_000007-000008.mcap")
    verify = CliRunner().invoke(main, ["verify", str(labelled)])
    assert verify.exit_code == 1 and "BAD s_000007-000008.mcap" in verify.output
    assert "not listed in manifest.json" in verify.output


def test_entries_written_before_digests_are_adopted_when_their_crcs_hold(rendered, reference, labelled, caplog):
    manifest = json.loads((labelled / "manifest.json").read_text())
    for entry in manifest["shards"].values():
        del entry["sha256"]
    (labelled / "manifest.json").write_text(json.dumps(manifest))
    rerun, skipped = label_logged(rendered, labelled, caplog)
    assert rerun.exit_code == 0 and skipped == 3, rerun.output
    after = json.loads((labelled / "manifest.json").read_text())
    assert all(len(e["sha256"]) == 64 for e in after["shards"].values())


def test_a_bit_flip_in_an_mcap_footer_is_a_bad_shard_that_verify_and_inspect_name(labelled):
    bad = labelled / SHARDS[1]
    blob = bytearray(bad.read_bytes())
    blob[-21] ^= 0x01  # the top byte of the footer's summary_start: a seek far past the end
    bad.write_bytes(bytes(blob))
    (labelled / "manifest.json").unlink()  # so that only the shard's own checks can tell
    verify = CliRunner().invoke(main, ["verify", str(labelled)])
    assert verify.exit_code == 1 and "Traceback" not in verify.output, verify.output
    assert f"BAD {SHARDS[1]}: {bad}: truncated or corrupt" in verify.output and "Invalid argument" in verify.output
    assert "2 of 3 shard(s) are good" in verify.output
    message = one_line_error(CliRunner().invoke(main, ["inspect", str(labelled)]))
    assert message.startswith(f"error: {bad}: truncated or corrupt MCAP (OSError:")
    with pytest.raises(ShardFormatError, match=str(bad)):
        list(iter_records(bad))


def test_a_shard_of_another_resolution_with_its_manifest_entry_is_bad(reference_run, labelled, tmp_path):
    other = reference_run(**{"labels.flow.width": 256})
    shutil.copyfile(other / SHARDS[1], labelled / SHARDS[1])
    manifest = json.loads((labelled / "manifest.json").read_text())
    manifest["shards"][SHARDS[1]] = json.loads((other / "manifest.json").read_text())["shards"][SHARDS[1]]
    (labelled / "manifest.json").write_text(json.dumps(manifest))
    problem = (
        f"{labelled / SHARDS[1]}: 256x96, config {config_digest(read_info(other / SHARDS[1]).config)}, but 2 other "
        f"shard(s) of {labelled} have 320x96, config {config_digest(read_info(labelled / SHARDS[0]).config)} (as "
        f"{SHARDS[0]}); a folder holds the shards of one labelling config: remove it, or label into a new folder"
    )
    verify = CliRunner().invoke(main, ["verify", str(labelled)])
    assert verify.exit_code == 1 and f"BAD {SHARDS[1]}: {problem}" in verify.output, verify.output
    assert "2 of 3 shard(s) are good" in verify.output
    assert one_line_error(CliRunner().invoke(main, ["inspect", str(labelled)])) == f"error: {problem}"
    # across label folders (the trainer's check): the odd folder's shards are named
    shards = [labelled / SHARDS[0], labelled / SHARDS[2], other / SHARDS[0]]
    with pytest.raises(ShardFormatError, match="256x96, but 2 other shard.* of the label folders given have 320x96"):
        check_consistent(shards)
    check_consistent([other / name for name in SHARDS])


def test_verify_fails_on_a_folder_without_shards(tmp_path):
    assert "no shards (.mcap or .npz) in this folder" in one_line_error(
        CliRunner().invoke(main, ["verify", str(tmp_path)])
    )


# --- broken manifests, unusable output folders ------------------------------------------------------------


@pytest.mark.parametrize(("text", "found"), [("{not json", "not valid JSON"), ("[1, 2]", "found list")])
def test_a_broken_manifest_is_one_line_for_verify_and_rerun(rendered, labelled, text, found):
    (labelled / "manifest.json").write_text(text)
    verify = one_line_error(CliRunner().invoke(main, ["verify", str(labelled)]))
    assert "manifest.json" in verify and found in verify
    rerun = one_line_error(label(rendered, labelled))
    assert "manifest.json" in rerun and found in rerun and "remove it to remake every shard" in rerun


def test_out_that_is_a_file_or_under_a_file_is_one_line(rendered, tmp_path):
    file = tmp_path / "file"
    file.write_text("x")
    assert f"{file}: the output folder is an existing file" in one_line_error(label(rendered, file))
    message = one_line_error(label(rendered, file / "sub"))
    assert str(file / "sub") in message and "cannot create or write the output folder" in message


def test_an_output_folder_this_user_cannot_write_is_one_line(rendered):
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root and setpriv to run labelgen as another user")
    parent = rendered / "read-only"
    parent.mkdir(mode=0o755, exist_ok=True)  # root's: user 65534 may read it but not write in it
    as_nobody = ["setpriv", "--reuid", "65534", "--regid", "65534", "--clear-groups"]
    probe = subprocess.run([*as_nobody, "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"setpriv cannot switch user here: {probe.stderr.decode().strip()}")
    env = {**os.environ, "HOME": str(parent), "PYTHONDONTWRITEBYTECODE": "1"}
    imports = subprocess.run([*as_nobody, sys.executable, "-c", "import labelgen.cli"], capture_output=True, env=env)
    if imports.returncode != 0:  # e.g. a checkout inside a 0700 folder (mktemp -d): user 65534 cannot read it
        pytest.skip(f"user 65534 cannot import labelgen from this checkout: {imports.stderr.decode().strip()[-200:]}")
    result = subprocess.run(
        [*as_nobody, *command(rendered, parent / "out")], capture_output=True, text=True, timeout=300, env=env
    )
    message = one_line_error(result)
    assert str(parent / "out") in message and "Permission denied" in message


def test_a_full_disk_leaves_no_partial_file_and_the_manifest_intact(rendered, reference, labelled, caplog):
    if shutil.which("prlimit") is None:
        pytest.skip("needs prlimit to limit the file size")
    (labelled / SHARDS[1]).unlink()
    manifest = (labelled / "manifest.json").read_text()
    limit = max(len(manifest), (labelled / "config.json").stat().st_size) + 4096  # below any shard's size
    assert limit < min(len(b) for b in shard_bytes(reference).values())
    result = subprocess.run(
        ["prlimit", f"--fsize={limit}", *command(rendered, labelled)], capture_output=True, text=True, timeout=300
    )
    message = one_line_error(result)
    assert f"{labelled / SHARDS[1]}: cannot write the shard (File too large)" in message
    assert not list(labelled.glob("*.tmp")) and sorted(shard_bytes(labelled)) == [SHARDS[0], SHARDS[2]]
    listed = json.loads((labelled / "manifest.json").read_text())["shards"]
    assert sorted(listed) == [SHARDS[0], SHARDS[2]]
    rerun, skipped = label_logged(rendered, labelled, caplog)
    assert rerun.exit_code == 0 and skipped == 2, rerun.output
    assert shard_bytes(labelled) == shard_bytes(reference)


def test_a_run_that_loses_the_lock_leaves_the_holders_pid(tmp_path):
    with OutputFolder(tmp_path / "out"):
        with pytest.raises(LabelgenError, match=f"PID {os.getpid()}"), OutputFolder(tmp_path / "out"):
            pass
        assert (tmp_path / "out" / LOCK).read_text() == f"{os.getpid()}\n"


@pytest.mark.parametrize("dataset", ["euroc", "kitti", "synthetic"])
def test_a_root_without_sequences_fails(tmp_path, dataset):
    root = tmp_path / "root"
    (root / "sequences").mkdir(parents=True)
    result = CliRunner().invoke(main, [dataset, "--root", str(root), "--out", str(tmp_path / "out")])
    assert "no" in one_line_error(result) and not (tmp_path / "out").exists()
    missing = CliRunner().invoke(main, [dataset, "--root", str(tmp_path / "none"), "--out", str(tmp_path / "out")])
    one_line_error(missing)


# --- SIGKILL of the run: its workers end with it -----------------------------------------------------------


def children(pid: int) -> list[int]:
    """PIDs of the processes whose parent is pid."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def test_the_workers_of_a_sigkilled_run_end_with_it(rendered, tmp_path):
    if not Path("/proc").is_dir():
        pytest.skip("needs /proc to find the worker processes")
    proc = subprocess.Popen(
        command(rendered, tmp_path / "out", "-j", "2"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while not workers and proc.poll() is None and time.monotonic() < deadline:
            workers = children(proc.pid)
            time.sleep(0.02)
        assert workers, "the run started no worker process"
        os.kill(proc.pid, signal.SIGKILL)  # the run alone: it cannot stop its pool
        proc.wait()
        deadline = time.monotonic() + 20
        while any(Path(f"/proc/{w}").exists() for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [w for w in workers if Path(f"/proc/{w}").exists()]
        assert not left, f"workers {left} outlived their run"
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)


# --- SIGKILL at random points ----------------------------------------------------------------------------


def killed_at(cmd: list[str], delay_s: float) -> None:
    """Start a labelling run and SIGKILL it, workers included, after delay_s (or let it end if sooner)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        proc.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.mark.parametrize("workers", [1, 2])
def test_sigkill_at_random_points_and_a_corrupt_shard_end_in_identical_shards(rendered, reference, tmp_path, workers):
    out = tmp_path / "killed"
    cmd = command(rendered, out, "-j", str(workers))
    started = time.perf_counter()
    killed_at(cmd, 600)  # an uninterrupted run sets the scale of the kill times
    whole = time.perf_counter() - started
    assert shard_bytes(out) == shard_bytes(reference)
    shutil.rmtree(out)
    rng = random.Random(1000 + workers)
    for fraction in sorted(rng.uniform(0.2, 1.0) for _ in range(3)):
        killed_at(cmd, fraction * whole)
        assert not any(name not in SHARDS for name in shard_bytes(out))
    finished = sorted(shard_bytes(out))
    if finished:  # corrupt one that a run has finished, keeping its size
        flip_bytes(out / rng.choice(finished))
    result = label(rendered, out, "-j", str(workers))
    assert result.exit_code == 0, result.output
    assert shard_bytes(out) == shard_bytes(reference)
    assert not list(out.glob("*.tmp"))
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0
