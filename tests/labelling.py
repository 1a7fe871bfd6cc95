"""Helpers shared by the labelling-run tests (tests/labelgen/run): the CLI run of the rendered street
and its command line, its outputs, configs, and pools that hand pieces back in an order of the test's."""

from __future__ import annotations

import contextlib
import json
import re
import sys
from pathlib import Path

from click.testing import CliRunner

from labelgen.cli import main
from labelgen.config import load_config
from labelgen.errors import LabelgenError
from labelgen.run import RunProgress, driver, label_dataset
from labelgen.run.label import label_piece
from labelgen.run.local_pool import InlinePool
from labelgen.run.pieces import plan_pieces

SIZE = {"labels.flow.width": 320, "labels.flow.height": 96}
# the street's 6 pairs in shards of 2, one labelling process
ARGS = ["--shard-size", "2", "--width", "320", "--height", "96", "-j", "1"]
SHARDS = ["s_000001-000002.mcap", "s_000003-000004.mcap", "s_000005-000006.mcap"]
# a street without ground truth (no_truth_street): 8 pairs in shards of 3
NO_TRUTH = SIZE | {"shard_size": 3}
NO_TRUTH_SHARDS = ["00_000001-000003.mcap", "00_000004-000006.mcap", "00_000007-000008.mcap"]


def config(**overrides):
    """The street's labelling config (as ARGS gives it) with dotted overrides."""
    return load_config(None, {**SIZE, "shard_size": 2, **overrides})


def label(rendered: Path, out: Path, *extra: str):
    """`labelgen synthetic` of the street into out with ARGS (extra options after them win)."""
    return CliRunner().invoke(main, ["synthetic", "--root", str(rendered / "data"), "--out", str(out), *ARGS, *extra])


def label_logged(rendered: Path, out: Path, caplog, *extra: str):
    """label() with -v, and how many finished shards its log says it skipped (0: no such line)."""
    caplog.clear()
    result = label(rendered, out, "-v", *extra)
    lines = [r.getMessage() for r in caplog.records if r.name == "labelgen.cli"]
    found = [re.fullmatch(r"skipped (\d+) finished shard\(s\) with the same config", line) for line in lines]
    return result, sum(int(m[1]) for m in found if m)


def command(rendered: Path, out: Path, *extra: str) -> list[str]:
    """The command line of label(), for a process of its own."""
    args = ["synthetic", "--root", str(rendered / "data"), "--out", str(out), *ARGS, *extra]
    return [sys.executable, "-m", "labelgen.cli", *args]


def label_without_truth(root: Path, out: Path, workers: int = 1, progress: RunProgress | None = None, ray=None):
    """label_dataset of the street without ground truth (no_truth_street) in shards of 3."""
    options = {"raw_root": root / "raw"}
    return label_dataset(
        "kitti", root, out, sequences=["00"], reader_options=options, config=load_config(None, NO_TRUTH),
        workers=workers, progress=progress, ray=ray,
    )  # fmt: skip


def shard_bytes(folder: Path) -> dict[str, bytes]:
    """The shards of a folder by name ({} for a folder a killed run did not make)."""
    if not folder.is_dir():
        return {}
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.suffix in (".mcap", ".npz")}


def output(folder: Path) -> tuple[dict[str, bytes], dict]:
    """The shards' bytes and the manifest's entries."""
    return shard_bytes(folder), json.loads((folder / "manifest.json").read_text())["shards"]


class OrderedPool(InlinePool):
    """Labels in this process and claims `workers` workers for the plan; last_first: hand back the most
    recently submitted piece first, as a pool whose early pieces are slow would; fail_on: a shard whose
    labelling fails, as a corrupt image would make it; labelled and released note the shards it labels and
    each release() with the pieces still to come, results what it handed back."""

    def __init__(self, cfg, on_pairs, workers: int = 1, last_first: bool = True, fail_on: str | None = None):
        super().__init__(cfg, on_pairs)
        self.workers, self.last_first, self.fail_on = workers, last_first, fail_on
        self.labelled: list[str] = []
        self.released: list[int] = []
        self.results: list = []

    def release(self):
        self.released.append(len(self._todo))

    def finished(self):
        if not self._todo:
            return []
        piece = self._todo.pop() if self.last_first else self._todo.pop(0)
        if piece.shard.name == self.fail_on:
            raise LabelgenError("cannot read the image", piece.shard.path)
        self.labelled.append(piece.shard.name)
        self.results.append(label_piece(piece, self._cfg, tick=lambda: self._on_pairs(1)))
        return self.results[-1:]


def use_pool(monkeypatch, **options) -> list[OrderedPool]:
    """Make the runs label in an OrderedPool(**options); the pools made, in order."""
    pools = []

    @contextlib.contextmanager
    def opened(todo, cfg, workers, ray, on_pairs):
        pools.append(OrderedPool(cfg, on_pairs, **options))
        with pools[-1] as pool:
            yield pool, plan_pieces(todo, pool.workers)

    monkeypatch.setattr(driver, "open_pool", opened)
    return pools
