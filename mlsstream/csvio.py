"""The project's CSV path format: read strictly, write atomically.

Contract
--------
* A header row naming the columns; ``x``, ``y``, ``z`` are required (metres),
  ``t`` (seconds) and ``id`` (tracker) are optional, also named as the
  recordings reader takes them (:data:`TIME_NAMES`: ``time``, ``timestamp``;
  :data:`ID_NAMES`: ``tracker``, ``marker``); other columns are ignored.
  Lines starting with ``#`` are comments.
* A row whose three coordinates are all ``nan`` (or all empty) is a missing
  sample (an occluded marker): it is carried through, never smoothed, never a
  neighbour, and counted.
* Anything else that is not a finite number (text, ``inf``, a NaN in only
  some coordinates, a NaN or empty ``t``), a row that is not UTF-8 text, and
  a row with more or fewer fields than the header (an id's unquoted comma),
  is bad input: :class:`InputError` naming the file, the line and the problem.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mlsstream.atomic import atomic_text_writer
from mlsstream.errors import InputError
from mlsstream.sample import FloatArray

_COORDS = ("x", "y", "z")
#: Header names of the time column, in order of preference (matched in lower case).
TIME_NAMES = ("t", "time", "timestamp")
#: Header names of the tracker id column, in order of preference.
ID_NAMES = ("id", "tracker", "marker")


def first_named(names: Sequence[str], wanted: Sequence[str]) -> int | None:
    """Index in ``names`` of the first of ``wanted`` that it holds, or None."""
    for name in wanted:
        if name in names:
            return names.index(name)
    return None

#: The ``errors=`` text files are read with: each byte that is not UTF-8 becomes a lone
#: surrogate (U+DC80 .. U+DCFF), which valid UTF-8 never decodes to, so one bad row can
#: be found (:func:`undecodable`) while every other row decodes exactly as with "strict".
DECODE_ERRORS = "surrogateescape"
#: The encoding text files are read with: UTF-8, and a byte-order mark at the start (as
#: Excel's "CSV UTF-8" writes) is not part of the first header name (``'\ufefft'`` was no
#: time column).
TEXT_ENCODING = "utf-8-sig"
_ESCAPED = re.compile("[\udc80-\udcff]")


@dataclass(frozen=True)
class PathTable:
    """A path read from CSV.

    Attributes
    ----------
    points : (n, 3) ndarray
        Positions in metres; missing rows are NaN.
    times : (n,) ndarray or None
        Seconds, when the file has a ``t`` column.
    ids : list of str or None
        Tracker ids, when the file has an ``id`` column.
    lines : (n,) ndarray of int
        The file line number of each row (for messages).
    source : str
        The file name, for messages.
    """

    points: FloatArray
    times: FloatArray | None
    ids: list[str] | None
    lines: npt.NDArray[np.int64]
    source: str

    @property
    def missing(self) -> int:
        """Number of rows with no position."""
        return int(np.count_nonzero(~np.isfinite(self.points).all(axis=1)))


def csv_rows(
    lines: Iterable[str], *, bad: Callable[[int, str], None] | None = None
) -> Iterator[tuple[int, list[str]]]:
    """The rows of CSV text that hold something, with their line numbers.

    Lines starting with ``#`` (after white space) are comments and never reach the CSV
    parser, so a quote in a comment cannot swallow the lines after it; blank rows are
    skipped.  Shared by the strict reader here and the tolerant recording reader
    (:func:`adapters.recordings.iter_csv`).

    Parameters
    ----------
    lines : iterable of str
        The text, line by line (a file opened with ``newline=""``).
    bad : callable, optional
        ``bad(line, problem)`` for a row the CSV parser refuses (a field longer
        than ``csv.field_size_limit()``), which is then skipped; without it the
        ``csv.Error`` is raised.

    Yields
    ------
    (line, fields)
        The file line number (1-based) on which the row ends, and its fields.

    Examples
    --------
    >>> list(csv_rows(["# made by hand\\n", "t,x,y,z\\n", "\\n", "0,1,2,3\\n"]))
    [(2, ['t', 'x', 'y', 'z']), (4, ['0', '1', '2', '3'])]
    """
    number = 0

    def content() -> Iterator[str]:
        nonlocal number
        for number, text in enumerate(lines, 1):  # noqa: B007 - read by the loop below
            if not text.lstrip().startswith("#"):
                yield text

    reader = csv.reader(content())
    while True:
        try:
            fields = next(reader)
        except StopIteration:
            return
        except csv.Error as err:  # the reader goes on with the next row
            if bad is None:
                raise
            bad(number, str(err))
            continue
        if not fields or (len(fields) == 1 and not fields[0].strip()):
            continue
        yield number, fields


def undecodable(texts: Iterable[str]) -> bool:
    """Whether text read with ``errors=DECODE_ERRORS`` held bytes that are not UTF-8.

    Parameters
    ----------
    texts : iterable of str
        A line, or a row's fields.

    Examples
    --------
    >>> undecodable(["0.1", b"1\\xb5".decode("utf-8", DECODE_ERRORS)])
    True
    >>> undecodable(["0.1", "1\u00b5"])
    False
    """
    return any(_ESCAPED.search(text) for text in texts)


def header_names(fields: Sequence[str]) -> list[str]:
    """Column names of a header row as matched: white space stripped, lower case."""
    return [f.strip().lower() for f in fields]


def _number(text: str, column: str, source: str, line: int) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(
            f"column {column!r}: {text.strip()!r} is not a number", source=source, line=line
        ) from None


def read_path_csv(path: str | os.PathLike[str]) -> PathTable:
    """Read a CSV path file under the contract above.

    Raises
    ------
    InputError
        The file is missing, empty, lacks a required column, or has a bad field.
    """
    source = str(path)
    try:
        text = Path(path).read_text(encoding=TEXT_ENCODING, errors=DECODE_ERRORS)
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror}", source=source) from None
    header: list[str] | None = None
    pts: list[tuple[float, float, float]] = []
    times: list[float] = []
    ids: list[str] = []
    lines: list[int] = []
    def refused(line: int, problem: str) -> None:
        raise InputError(f"not a CSV row: {problem}", source=source, line=line)

    for line, fields in csv_rows(io.StringIO(text, newline=""), bad=refused):
        if undecodable(fields):
            raise InputError("not UTF-8 text", source=source, line=line)
        if header is None:
            header = header_names(fields)
            missing = [c for c in _COORDS if c not in header]
            if missing:
                raise InputError(
                    f"missing column(s) {', '.join(missing)}: the header must name x, y, z "
                    f"(t and id optional), got {', '.join(header)}",
                    source=source,
                    line=line,
                )
            col = {name: header.index(name) for name in _COORDS}
            # a 'time' column was ignored: the file was smoothed geometrically, times dropped
            for key, names in (("t", TIME_NAMES), ("id", ID_NAMES)):
                if (index := first_named(header, names)) is not None:
                    col[key] = index
            continue
        if len(fields) != len(header):  # more: an id's unquoted comma merged two trackers
            comma = " (quote a field that holds a comma)" if len(fields) > len(header) else ""
            raise InputError(
                f"expected {len(header)} fields, got {len(fields)}{comma}",
                source=source,
                line=line,
            )
        raw = [fields[col[c]].strip() for c in _COORDS]
        if all(v == "" for v in raw):
            xyz = (math.nan, math.nan, math.nan)
        else:
            xyz = tuple(_number(v, c, source, line) for v, c in zip(raw, _COORDS, strict=True))
            nan = [math.isnan(v) for v in xyz]
            if any(nan) and not all(nan):
                raise InputError(
                    "some but not all of x, y, z are NaN (a missing sample has all three NaN)",
                    source=source,
                    line=line,
                )
            if any(math.isinf(v) for v in xyz):
                raise InputError("coordinate is infinite", source=source, line=line)
        if "t" in col:
            t = _number(fields[col["t"]], header[col["t"]], source, line)
            if not math.isfinite(t):
                raise InputError(
                    f"column {header[col['t']]!r} must be a finite number of seconds, got {t}",
                    source=source,
                    line=line,
                )
            times.append(t)
        if "id" in col:
            ids.append(fields[col["id"]].strip())
        pts.append(xyz)  # type: ignore[arg-type]
        lines.append(line)
    if header is None:
        raise InputError("empty file: expected a header row naming x, y, z", source=source)
    if not pts:
        raise InputError("no data rows after the header", source=source)
    return PathTable(
        points=np.array(pts, dtype=np.float64).reshape(-1, 3),
        times=np.array(times, dtype=np.float64) if "t" in col else None,
        ids=ids if "id" in col else None,
        lines=np.array(lines, dtype=np.int64),
        source=source,
    )


def write_path_csv(
    path: str | os.PathLike[str],
    points: npt.ArrayLike,
    *,
    times: Sequence[float] | npt.ArrayLike | None = None,
    ids: Sequence[str] | None = None,
    extra: dict[str, Sequence[object]] | None = None,
) -> None:
    """Write a path as CSV atomically: columns ``[t,]x,y,z[,id][,extra...]``.

    Floats are written with ``repr`` precision (round-trip exact); NaN as ``nan``.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    header = (["t"] if times is not None else []) + list(_COORDS)
    header += ["id"] if ids is not None else []
    extra = extra or {}
    header += list(extra)
    tt = None if times is None else np.asarray(times, dtype=np.float64)
    with atomic_text_writer(path) as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for i in range(p.shape[0]):
            row: list[object] = [] if tt is None else [repr(float(tt[i]))]
            row += [repr(float(v)) for v in p[i]]
            if ids is not None:
                row.append(ids[i])
            row += [values[i] for values in extra.values()]
            w.writerow(row)
