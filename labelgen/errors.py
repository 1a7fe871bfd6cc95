"""The package exception hierarchy.

Every message names what was expected, what was found, and the file.
The CLI turns these into one line and exit code 1.
"""

from __future__ import annotations

from pathlib import Path


class LabelgenError(Exception):
    """Base class of every error a user can cause through bad input."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        super().__init__(f"{path}: {message}" if path is not None else message)


class DatasetError(LabelgenError):
    """A dataset folder or file is missing or does not have the expected layout."""


class CalibrationError(DatasetError):
    """A calibration file is missing, incomplete or physically implausible."""


class ImageError(DatasetError):
    """An image is missing, unreadable, or does not match its stereo partner."""


class NoImuError(DatasetError):
    """A sequence has no IMU data at all (not recorded, or its raw drive is not there).

    Readers for which IMU is optional catch this one and carry on without IMU;
    broken IMU data raises :class:`ImuError` instead.
    """


class ImuError(DatasetError):
    """IMU samples are missing, non-finite, or not ordered in time."""


class SequenceSelectionError(LabelgenError):
    """A sequence selection such as '00-08' is malformed, empty or unknown."""


class ConfigError(LabelgenError):
    """A configuration value is out of range or of the wrong type."""


class ShardFormatError(LabelgenError):
    """A label shard is missing, truncated, corrupt, of another schema version, or lacks a field."""


class ShardNotFoundError(LabelgenError):
    """No label shards where some were asked for: a missing path, a folder without shards, a sequence without."""


class MetricsError(LabelgenError):
    """Two trajectories cannot be compared: no common timestamps, unequal lengths, degenerate alignment."""


def describe_os_error(exc: OSError) -> str:
    """'<file>: <reason>' for a system error (a full disk, no permission, a file where a folder belongs)."""
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{exc.strerror or exc}"
