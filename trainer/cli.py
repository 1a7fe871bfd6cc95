"""The ``trainer`` command line. Training and evaluation commands build on labelgen shards."""

from __future__ import annotations

import click

from trainer import __version__


@click.group()
@click.version_option(__version__, prog_name="trainer")
def main() -> None:
    """DeepVIO training and evaluation (CNN-Flow, LSTM-IMU, FC-Fusion) from label shards."""
