"""Dataset readers behind one Protocol, and the sequence-selection syntax.

``READERS`` maps the CLI names to reader classes. Each class is built as
``cls(root, sequence, **options)`` and lists its sequences with
``cls.sequences(root)``.
"""

from __future__ import annotations

import re
from pathlib import Path

from labelgen.errors import SequenceSelectionError
from labelgen.readers.base import ImuSamples, SequenceReader, StereoFrame
from labelgen.readers.euroc import EurocReader
from labelgen.readers.kitti import KittiReader
from labelgen.readers.synthetic import SyntheticReader

READERS: dict[str, type] = {
    "kitti": KittiReader,
    "euroc": EurocReader,
    "synthetic": SyntheticReader,
}

__all__ = [
    "READERS",
    "ImuSamples",
    "SequenceReader",
    "StereoFrame",
    "open_sequence",
    "parse_selection",
    "reader_class",
]

_RANGE = re.compile(r"^(\d+)-(\d+)$")


def parse_selection(text: str) -> list[str]:
    """Parse '00-08' or '00,02,05-07' (or names such as 'MH_01_easy,V1_01_easy').

    Numeric ranges are inclusive and keep the zero padding of their first end.
    Duplicates are dropped, order is kept. An empty selection raises.
    """
    out: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        m = _RANGE.match(part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise SequenceSelectionError(f"range '{part}' runs backwards in selection '{text}'")
            width = len(m.group(1))
            out.extend(f"{i:0{width}d}" for i in range(lo, hi + 1))
        else:
            out.append(part)
    out = list(dict.fromkeys(out))
    if not out:
        raise SequenceSelectionError(f"the sequence selection '{text}' selects no sequence")
    return out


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
