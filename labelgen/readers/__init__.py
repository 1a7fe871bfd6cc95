"""Dataset readers behind one Protocol (the sequence-selection syntax is labelgen.core.selection).

``READERS`` maps the CLI names to reader classes. Each class is built as
``cls(root, sequence, **options)`` and lists its sequences with
``cls.sequences(root)``.
"""

from __future__ import annotations

from pathlib import Path

from labelgen.errors import SequenceSelectionError
from labelgen.readers.base import ImuSamples, SequenceReader, StereoFrame
from labelgen.readers.euroc import EurocReader
from labelgen.readers.kitti import KittiReader
from labelgen.readers.kitti_drive import KittiDriveReader
from labelgen.readers.synthetic import SyntheticReader

READERS: dict[str, type] = {
    "kitti": KittiReader,
    "kitti-raw": KittiDriveReader,
    "euroc": EurocReader,
    "synthetic": SyntheticReader,
}

__all__ = [
    "READERS",
    "ImuSamples",
    "SequenceReader",
    "StereoFrame",
    "open_sequence",
    "reader_class",
]


def reader_class(name: str) -> type:
    """The reader registered under name; an unknown name lists the valid ones."""
    try:
        return READERS[name]
    except KeyError:
        valid = ", ".join(sorted(READERS))
        raise SequenceSelectionError(f"unknown dataset '{name}'; expected one of: {valid}") from None


def open_sequence(name: str, root: str | Path, sequence: str, **options) -> SequenceReader:
    """Open one sequence of dataset `name` under `root`, checking that it exists."""
    cls = reader_class(name)
    root = Path(root)
    available = cls.sequences(root)
    if sequence not in available:
        listed = ", ".join(available) if available else "none"
        raise SequenceSelectionError(f"no sequence '{sequence}' in {name} dataset; found: {listed}", root)
    return cls(root, sequence, **options)
