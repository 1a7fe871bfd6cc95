"""The sequence-selection syntax shared by both programs: '00-08', '00,02,05-07' or names."""

from __future__ import annotations

import re

from labelgen.errors import SequenceSelectionError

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
