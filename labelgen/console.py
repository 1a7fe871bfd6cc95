"""What the ``labelgen`` and ``trainer`` command lines share on the console: progress of a counted job
and one verbosity convention (``-v`` / ``-q`` after the subcommand, like every other option).

Progress goes to stderr: a tqdm bar on a terminal; elsewhere (CI, ``nohup``, a cluster job's log) a
plain line every ``every_s`` seconds and a last one at the end, e.g.
``labelling pairs: 58/119 (48.7 %), 1.93 pairs/s, ETA 00:31``.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from typing import TextIO

import click

QUIET_KEY = "deepvio.quiet"  # click context meta: -q given, so no progress either
DEVICE_HELP = "Torch device: auto (cuda where there is one, else cpu), cpu, cuda or cuda:N."


POSE_FORMATS = ("kitti", "tum")
_OLD_POSE_FORMAT = "deepvio.old_pose_format"


def pose_format_option(help: str):
    """--pose-format kitti|tum (into fmt) of the commands that read or write pose files, in both programs.

    --format means mcap|npz in the labelling commands; its older use here (--format kitti|tum) still
    works, hidden, with a deprecation line on stderr. Click handles the options given first, so a given
    --format is known when --pose-format (given or not) settles the value; a given --pose-format wins."""

    def old_spelling(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
        if value is not None:
            click.echo("warning: --format kitti|tum is deprecated; use --pose-format", err=True)
            ctx.meta[_OLD_POSE_FORMAT] = value

    def settle(ctx: click.Context, param: click.Parameter, value: str | None) -> str:
        return value if value is not None else ctx.meta.get(_OLD_POSE_FORMAT, "kitti")

    def decorate(fn):
        choice = click.Choice(POSE_FORMATS)
        fn = click.option("--format", type=choice, hidden=True, expose_value=False, callback=old_spelling)(fn)
        option = click.option("--pose-format", "fmt", type=choice, show_default="kitti", callback=settle, help=help)
        return option(fn)

    return decorate


def format_eta(seconds: float) -> str:
    """'56:13', '1:02:03' (tqdm's format); '?' before any rate is known."""
    from tqdm import tqdm

    return tqdm.format_interval(seconds) if seconds == seconds and seconds != float("inf") else "?"


class Progress:
    """Progress of `total` items (set now or later with start()), counted with update(n).

    stream: default stderr; bar: a tqdm bar (default: when stream is a terminal); every_s: the
    interval of the plain lines; enabled=False (default under -q) reports nothing; clock: for tests.
    """

    def __init__(
        self,
        label: str,
        total: int | None = None,
        unit: str = "pairs",
        stream: TextIO | None = None,
        bar: bool | None = None,
        every_s: float = 30.0,
        enabled: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.label, self.unit, self.every_s, self.clock = label, unit, every_s, clock
        self.stream = stream if stream is not None else sys.stderr
        self.bar = _is_terminal(self.stream) if bar is None else bar
        self.enabled = not _quiet() if enabled is None else enabled
        self.total, self.done = None, 0
        self._tqdm, self._started, self._last_line = None, None, None
        if total is not None:
            self.start(total)

    def start(self, total: int) -> None:
        """The run now knows how many items it has."""
        self.total, self._started, self._last_line = total, self.clock(), self.clock()
        if self.enabled and self.bar:
            from tqdm import tqdm

            self._tqdm = tqdm(total=total, desc=self.label, unit=f" {self.unit}", file=self.stream, dynamic_ncols=True)

    def update(self, n: int = 1) -> None:
        self.done += n
        if self._tqdm is not None:
            self._tqdm.update(n)
        elif (
            self.enabled
            and not self.bar
            and self._started is not None
            and self.clock() - self._last_line >= self.every_s
        ):
            self._line()

    def line(self, finished: bool = False) -> str:
        """'labelling pairs: 58/119 (48.7 %), 1.93 pairs/s, ETA 00:31'; the time taken instead of the ETA
        once finished (or all counted)."""
        elapsed = self.clock() - self._started
        rate = self.done / elapsed if elapsed > 0 else float("nan")
        total = self.total or 0
        share = f" ({100 * self.done / total:.1f} %)" if total else ""
        if finished or (total and self.done >= total):
            when = f"done in {format_eta(elapsed)}"
        else:
            when = f"ETA {format_eta((total - self.done) / rate) if rate > 0 else '?'}"
        speed = f", {rate:.3g} {self.unit}/s" if elapsed > 0 else ""
        return f"{self.label}: {self.done}/{total}{share}{speed}, {when}"

    def _line(self, finished: bool = False) -> None:
        self._last_line = self.clock()
        self.stream.write(self.line(finished) + "\n")
        self.stream.flush()

    def close(self, finished: bool = True) -> None:
        """The last report; finished: the job ended (so fewer items than announced, e.g. dropped frames,
        still read as done), else it was stopped."""
        if self._tqdm is not None:
            if finished:
                self._tqdm.total = self._tqdm.n
                self._tqdm.refresh()
            self._tqdm.close()
            self._tqdm = None
        elif self.enabled and not self.bar and self._started is not None and (finished or self.done):
            self._line(finished)  # (a job stopped before its first item says nothing: its error does)
        self._started = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind, *exc) -> None:
        self.close(finished=kind is None)


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def _quiet() -> bool:
    ctx = click.get_current_context(silent=True)
    return bool(ctx and ctx.find_root().meta.get(QUIET_KEY))


class VerbosityGroup(click.Group):
    """A click group whose every command takes -v/--verbose and -q/--quiet (counted): the log level is
    base_level, one step lower per -v and higher per -q (WARNING -> INFO -> DEBUG; -q also hides progress)."""

    def __init__(self, *args, base_level: int = logging.WARNING, log_format: str = "%(message)s", **kwargs):
        super().__init__(*args, **kwargs)
        self.base_level, self.log_format = base_level, log_format

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        cmd.params += [
            click.Option(["-v", "--verbose"], count=True, expose_value=False, callback=self._verbosity,
                         help="More log output (-v, -vv)."),
            click.Option(["-q", "--quiet"], count=True, expose_value=False, callback=self._verbosity,
                         help="Less log output, no progress (-q: warnings, -qq: errors only)."),
        ]  # fmt: skip
        super().add_command(cmd, name)

    def _verbosity(self, ctx: click.Context, param: click.Parameter, count: int) -> None:
        counts = ctx.meta.setdefault("deepvio.verbosity", {})
        counts[param.name] = count
        steps = counts.get("verbose", 0) - counts.get("quiet", 0)
        level = min(max(self.base_level - 10 * steps, logging.DEBUG), logging.ERROR)
        root = logging.getLogger()
        if not root.handlers:
            logging.basicConfig(format=self.log_format)
        root.setLevel(level)
        ctx.find_root().meta[QUIET_KEY] = counts.get("quiet", 0) > 0
