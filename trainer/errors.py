"""The trainer's exception hierarchy; messages name what was expected, what was found, and the file.

The CLI turns these (and labelgen's LabelgenError, e.g. a corrupt shard or a
bad config file) into one line and exit code 1.
"""

from __future__ import annotations


class TrainerError(Exception):
    """Base class of the trainer's known errors."""


class DataError(TrainerError):
    """Label shards that cannot train or evaluate the requested model."""


class CheckpointError(TrainerError):
    """A checkpoint or weights file that cannot be used."""


class DeviceError(TrainerError):
    """A device or precision that this machine or torch build cannot provide."""


class DivergedError(TrainerError):
    """A training run whose loss or weights stopped being finite."""
