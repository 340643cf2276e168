"""The CSV path format: the strict reader (mlsstream.csvio) and its shared row scanner."""

from __future__ import annotations

import math

import numpy as np
import pytest

from adapters.recordings import read_recording
from mlsstream.csvio import csv_rows, read_path_csv, write_path_csv
from mlsstream.errors import InputError
from mlsstream.sources import SourceStats

COMMENTED = (
    '#exported,"by hand, a quote left open\n'
    "\n"
    "T, X ,y,z,id\n"
    "# between rows\n"
    "0.0,1,2,3,a\n"
    "   \n"
    "0.5,,,,a\n"
    "1.0,4,5,6,a\n"
)


def test_rows_skip_comments_and_blank_lines_and_keep_file_line_numbers():
    rows = list(csv_rows(COMMENTED.splitlines(keepends=True)))
    assert [n for n, _ in rows] == [3, 5, 7, 8]
    assert rows[0][1] == ["T", " X ", "y", "z", "id"]


def test_strict_and_tolerant_readers_agree_on_a_commented_file(tmp_path):
    path = tmp_path / "hand.csv"
    path.write_text(COMMENTED)
    table = read_path_csv(path)
    assert table.times.tolist() == [0.0, 0.5, 1.0]
    assert table.ids == ["a", "a", "a"]
    assert table.lines.tolist() == [5, 7, 8]
    assert table.missing == 1
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [s.t for s in samples] == table.times.tolist()
    for s, p in zip(samples, table.points, strict=True):
        np.testing.assert_array_equal(s.position, p)
    assert stats.good == 3
    assert not stats.rejected


def test_strict_errors_name_the_file_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("# one\n# two\nt,x,y,z\n0,1,2,3\n0.1,1,two,3\n")
    with pytest.raises(InputError, match=r"bad\.csv:5: column 'y': 'two' is not a number"):
        read_path_csv(path)
    path.write_text("# only a comment\n\n")
    with pytest.raises(InputError, match="empty file"):
        read_path_csv(path)


def test_strict_reader_names_the_line_that_is_not_utf8(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"# caf\xe9\nt,x,y,z,id\n0,1,2,3,a\n0.1,1,2,3,\xb5\n")
    with pytest.raises(InputError, match=r"latin1\.csv:4: not UTF-8 text"):
        read_path_csv(path)
    path.write_bytes(b"# caf\xe9 (a comment is never parsed)\nt,x,y,z,id\n0,1,2,3,\xc2\xb5\n")
    assert read_path_csv(path).ids == ["\u00b5"]


def test_round_trip_keeps_every_float(tmp_path, rng):
    points = rng.normal(size=(50, 3))
    points[7] = math.nan
    times = np.cumsum(rng.uniform(0.001, 0.01, 50))
    path = tmp_path / "p.csv"
    write_path_csv(path, points, times=times)
    table = read_path_csv(path)
    np.testing.assert_array_equal(table.points, points)
    np.testing.assert_array_equal(table.times, times)


def test_strict_reader_names_the_line_the_csv_parser_refuses(tmp_path):
    path = tmp_path / "long.csv"
    path.write_text("x,y,z\n1,2,3\n" + "9" * 200_000 + ",2,3\n")
    with pytest.raises(InputError, match=r"long\.csv:3: not a CSV row: field larger"):
        read_path_csv(path)


@pytest.mark.parametrize(("time", "tracker"), [("time", "tracker"), ("Timestamp", "marker")])
def test_time_and_id_columns_are_found_by_the_names_the_recordings_reader_takes(
    tmp_path, time, tracker
):
    """A 'time,x,y,z' file was read as having no time column: `mlsstream smooth` smoothed it
    geometrically without a word and dropped the times from its output."""
    path = tmp_path / "p.csv"
    path.write_text(f"{time},x,y,z,{tracker}\n0.0,1,2,3,a\n0.5,4,5,6,b\n")
    table = read_path_csv(path)
    assert table.times is not None
    assert table.times.tolist() == [0.0, 0.5]
    assert table.ids == ["a", "b"]
    path.write_text(f"{time},x,y,z\n0.0,1,2,3\nnan,4,5,6\n")
    with pytest.raises(InputError, match=f"column '{time.lower()}' must be a finite number"):
        read_path_csv(path)
