"""Sequence selection syntax ('00-08', '00,02,05-07', names) and the dataset registry."""

from __future__ import annotations

import pytest

from labelgen.core.selection import parse_selection
from labelgen.errors import SequenceSelectionError
from labelgen.readers import READERS, reader_class
from labelgen.readers.kitti import KittiReader


def test_range_is_inclusive_and_keeps_padding():
    assert parse_selection("00-08") == ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
    assert parse_selection("8-10") == ["8", "9", "10"]


def test_list_and_ranges_mixed():
    assert parse_selection("00,02,05-07") == ["00", "02", "05", "06", "07"]
    assert parse_selection(" 03 , 01 ") == ["03", "01"]  # spaces stripped, order kept


def test_names():
    assert parse_selection("MH_01_easy,V1_01_easy") == ["MH_01_easy", "V1_01_easy"]


def test_duplicates_dropped_keeping_order():
    assert parse_selection("05,01-03,02,05,00") == ["05", "01", "02", "03", "00"]


@pytest.mark.parametrize("text", ["", " , "])
def test_empty_selection(text: str):
    with pytest.raises(SequenceSelectionError, match="selects no sequence"):
        parse_selection(text)


def test_backward_range():
    with pytest.raises(SequenceSelectionError, match="range '08-05' runs backwards"):
        parse_selection("00,08-05")


def test_reader_class():
    assert reader_class("kitti") is KittiReader
    with pytest.raises(SequenceSelectionError, match="'nope'; expected one of: euroc, kitti, kitti-raw, synthetic"):
        reader_class("nope")
    assert sorted(READERS) == ["euroc", "kitti", "kitti-raw", "synthetic"]
