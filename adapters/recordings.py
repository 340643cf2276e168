"""Recording files: readers and writers for the formats mlsstream replays and writes.

URL: recordings are replayed with ``replay:PATH?speed=1&...`` (:mod:`adapters.replay`),
written with ``mlsstream record SOURCE PATH`` or the ``csv:PATH`` sink.  Required
extras: none for CSV and TUM; ``c3d``, ``serial`` or ``can`` for the formats below
that say so.

Every format takes ``tracker=NAME`` (:func:`iter_recording`): the tracker id of a
recording that names none, else the prefix of its ids (``NAME:ID``), so that
recordings replayed together in one run keep their trackers apart.

Formats (picked by ``format=`` or by the file name's ending):

``csv`` (``.csv``), the project's own
    A header row naming the columns, then one sample per row:
    ``t,x,y,z[,id][,flags]``.  ``t`` in seconds, ``x, y, z`` in metres,
    ``id`` the tracker id (``"0"`` when the column is absent), ``flags`` the
    integer value of :class:`mlsstream.sample.Flag`.  An empty or ``nan``
    coordinate marks a gap (a sample with ``Flag.MISSING``).  The reader also
    accepts ``time``/``timestamp`` for ``t``, ``tracker``/``marker`` for ``id``
    and one to three coordinate columns (missing axes read as 0), so 1-D
    files such as ``timestamp,signal`` load with ``position_columns=("signal",)``.
    Lines starting with ``#`` are comments.
``tum`` (``.tum``, ``.txt``)
    The TUM RGB-D trajectory format: ``timestamp tx ty tz qx qy qz qw``
    separated by spaces, ``#`` comments.  Orientation is ignored on reading
    and written as the identity.  One tracker per file.
``c3d`` (``.c3d``), extra ``c3d`` (ezc3d)
    Optical marker files.  Each marker label becomes a tracker id; frames are
    uniform at ``POINT:RATE``, so ``t = (first_frame + i) / rate``; ``POINT:UNITS``
    (``mm``, ``cm``, ``m``) is converted to metres.  Invalid (occluded) points,
    residual < 0, become gaps: NaN positions with ``Flag.MISSING``.  Labels are
    ``POINT:LABELS``, ``LABELS2``, ... (255 each); an unlabelled column is
    ``marker<N>``.  Frames a cut-short file lacks (its header's frame range
    says how many there were) are counted as ``truncated``, one per marker.
    At most 65535 frames: ezc3d reads no more, so a longer file is refused
    with an InputError (not read short), and ``write_c3d`` refuses to write one.
``serial-capture`` (``.mlscap``), extra ``serial``
    Raw serial bytes with arrival times (:mod:`adapters.serialcapture`),
    decoded by the protocol decoder the serial source uses
    (``protocol=csv|nmea|polhemus|mavlink`` plus that protocol's options).
    Written from samples with the emulation encoders (:mod:`adapters.emulate`).
``can-log`` (``.log``, ``.blf``, ``.asc``, ``.trc``, ``.mf4``), extra ``can``
    python-can logs decoded with a DBC mapping (``map=``, ``dbc=``) or a raw
    layout (``raw=``), exactly as the ``can:log:`` source does.  Written from
    samples with :func:`adapters.canmap.encode_sample`.

Readers never raise on a bad row: each is counted under a reason in the
:class:`mlsstream.sources.SourceStats` passed in and skipped (``not_utf8``,
``not_csv`` (a row the CSV parser refuses, e.g. a field over 128 KiB), ``field_count``,
``not_a_number``, ``not_finite``, ``time_not_increasing``, ``bad_flags`` (a ``flags`` value
that is negative or has bits no :class:`mlsstream.sample.Flag` has)).
A text row holding bytes that are not UTF-8 is ``not_utf8``; the rows around
it are read as usual.  A file that cannot be used at all (missing columns, a
header row that is not UTF-8, unreadable) raises
:class:`mlsstream.errors.InputError`.  Writers are atomic: they write a
temporary file beside the target and ``os.replace`` it at the end.
"""

from __future__ import annotations

import inspect
import itertools
import logging
import math
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mlsstream.atomic import atomic_path
from mlsstream.csvio import (
    DECODE_ERRORS,
    ID_NAMES,
    TEXT_ENCODING,
    TIME_NAMES,
    csv_rows,
    first_named,
    header_names,
    undecodable,
)
from mlsstream.errors import AdapterUnavailableError, ConfigError, InputError
from mlsstream.sample import Flag, FloatArray, Sample
from mlsstream.sinks import csv_header, format_csv_row, format_float
from mlsstream.sources import SourceStats, check_tracker_name

log = logging.getLogger(__name__)

#: File endings -> format names.
FORMATS: dict[str, str] = {
    ".csv": "csv", ".tum": "tum", ".txt": "tum", ".c3d": "c3d",
    ".mlscap": "serial-capture",
    ".log": "can-log", ".blf": "can-log", ".asc": "can-log", ".trc": "can-log", ".mf4": "can-log",
}  # fmt: skip

#: Reader options of the CAN log format (as the ``can:log:`` source takes them).
CAN_LOG_OPTIONS = ("map", "dbc", "raw", "id", "tracker", "window", "channel", "max_gap", "time")

NAN = float("nan")
GAP = (NAN, NAN, NAN)

_C3D_MAX_FRAMES = 0xFFFF  # the header's 16-bit frame words; ezc3d reads no more
_C3D_MAX_FRAME_NUMBER = 0xFFFFFFFF  # TRIAL:ACTUAL_START_FIELD/END_FIELD: two 16-bit words
_UNIT_TO_M = {"m": 1.0, "meters": 1.0, "cm": 0.01, "mm": 0.001, "millimeters": 0.001}


def detect_format(path: str | os.PathLike[str], format: str | None = None) -> str:
    """Return the recording format of ``path``: ``format`` if given, else from its ending."""
    if format is not None:
        if format not in set(FORMATS.values()):
            known = ", ".join(sorted(set(FORMATS.values())))
            raise ConfigError(f"format must be one of {known}, got {format!r}")
        return format
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        known = ", ".join(sorted(FORMATS))
        raise ConfigError(f"recording file name must end in one of {known}, got {str(path)!r}")
    return FORMATS[suffix]


# --------------------------------------------------------------------------- reading


class _Monotonic:
    """Per-tracker check that timestamps strictly increase."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}

    def ok(self, tracker: str, t: float) -> bool:
        previous = self.last.get(tracker)
        if previous is not None and not t > previous:
            return False
        self.last[tracker] = t
        return True


def _make_sample(t: float, xyz: tuple[float, float, float], tracker: str, flags: Flag) -> Sample:
    if any(math.isnan(c) for c in xyz):
        return Sample(t, GAP, tracker, flags | Flag.MISSING)
    return Sample(t, xyz, tracker, flags)


#: Every flag bit mlsstream writes; a ``flags`` value with others is not one of its files.
_ALL_FLAGS = sum(int(f) for f in Flag)


def _flags(field: str) -> Flag | None:
    """A ``flags`` field as written by mlsstream, or None when it is not a valid set of
    flags (negative, or with unknown bits: ``-3`` read as ``Flag(-3)`` set MISSING and
    turned a measured row into a gap).  Raises ValueError when it is not an integer."""
    value = int(field)
    return Flag(value) if value >= 0 and not value & ~_ALL_FLAGS else None


def iter_csv(
    path: str | os.PathLike[str],
    *,
    stats: SourceStats | None = None,
    time_column: str | None = None,
    position_columns: Sequence[str] | None = None,
    id_column: str | None = None,
    tracker: str | None = None,
) -> Iterator[Sample]:
    """Yield the samples of a project CSV recording, file order.

    Parameters
    ----------
    path : path-like
        The CSV file (header row first).
    stats : SourceStats, optional
        Counts good rows and rejected rows by reason.
    time_column, position_columns, id_column : optional
        Column names to use instead of the defaults (``t``/``time``/``timestamp``;
        ``x, y, z``; ``id``/``tracker``/``marker``).  One to three position
        columns; missing axes read as 0 m.
    tracker : str, optional
        The tracker id of every row of a file without an id column; with an id
        column, the prefix of each row's id (``NAME:ID``), so that two files
        replayed together keep their trackers apart.

    Raises
    ------
    ConfigError
        ``tracker`` is not a valid id (see :func:`mlsstream.sources.check_tracker_name`).
    InputError
        The file has no header, a header that is not UTF-8, no time column or
        no position column.
    """
    stats = stats if stats is not None else SourceStats()
    if tracker is not None:
        check_tracker_name(tracker)
    source = str(path)
    with open(path, newline="", encoding=TEXT_ENCODING, errors=DECODE_ERRORS) as handle:
        numbered = csv_rows(handle, bad=lambda _line, _problem: stats.reject("not_csv"))
        line, header = next(numbered, (None, None))
        if header is None:
            raise InputError("empty file, expected a header row such as t,x,y,z", source=source)
        if undecodable(header):
            raise InputError("the header row is not UTF-8 text", source=source, line=line)
        rows = (fields for _, fields in numbered)
        names = header_names(header)
        it = first_named(names, [time_column.lower()] if time_column else TIME_NAMES)
        if it is None:
            raise InputError(f"no time column (t, time or timestamp) in header {header}", source=source)
        wanted = [c.lower() for c in position_columns] if position_columns else ["x", "y", "z"]
        if not 1 <= len(wanted) <= 3:
            raise ConfigError(f"position_columns must name 1 to 3 columns, got {len(wanted)}")
        # (axis, column) pairs: each of x, y, z found fills its own axis, so that a file
        # without y reads its z as z; named columns must all be found, so fill x, y, z in order
        place = [(axis, names.index(c)) for axis, c in enumerate(wanted) if c in names]
        if not place or (position_columns and len(place) != len(wanted)):
            raise InputError(f"no position columns {wanted} in header {header}", source=source)
        iid = first_named(names, [id_column.lower()] if id_column else ID_NAMES)
        if id_column and iid is None:  # else every tracker's rows would be merged into one
            raise InputError(f"no id column {id_column!r} in header {header}", source=source)
        iflags = first_named(names, ("flags",))
        width = len(names)
        monotonic = _Monotonic()
        for row in rows:
            if undecodable(row):
                stats.reject("not_utf8")
                continue
            if len(row) != width:
                stats.reject("field_count")
                continue
            try:
                t = float(row[it])
                coords = [0.0, 0.0, 0.0]
                for axis, i in place:
                    coords[axis] = float(row[i]) if row[i].strip() else NAN
                flags = _flags(row[iflags]) if iflags is not None else Flag(0)
            except ValueError:
                stats.reject("not_a_number")
                continue
            if flags is None:
                stats.reject("bad_flags")
                continue
            if not math.isfinite(t) or any(math.isinf(c) for c in coords):
                stats.reject("not_finite")
                continue
            if iid is None:
                row_id = tracker if tracker is not None else "0"
            else:
                row_id = row[iid].strip() if tracker is None else f"{tracker}:{row[iid].strip()}"
            if not monotonic.ok(row_id, t):
                stats.reject("time_not_increasing")
                continue
            stats.accept()
            yield _make_sample(t, (coords[0], coords[1], coords[2]), row_id, flags)


def iter_tum(
    path: str | os.PathLike[str], *, stats: SourceStats | None = None, tracker: str = "0"
) -> Iterator[Sample]:
    """Yield the positions of a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``).

    ``tracker`` is the id of every sample (the format holds one tracker).
    """
    stats = stats if stats is not None else SourceStats()
    check_tracker_name(tracker)
    monotonic = _Monotonic()
    with open(path, encoding=TEXT_ENCODING, errors=DECODE_ERRORS) as handle:
        for line in handle:
            fields = line.split()
            if not fields or fields[0].startswith("#"):
                continue
            if undecodable(fields):
                stats.reject("not_utf8")
                continue
            if len(fields) not in (4, 8):
                stats.reject("field_count")
                continue
            try:
                t, x, y, z = (float(f) for f in fields[:4])
            except ValueError:
                stats.reject("not_a_number")
                continue
            if not all(math.isfinite(v) for v in (t, x, y, z)):
                stats.reject("not_finite")
                continue
            if not monotonic.ok(tracker, t):
                stats.reject("time_not_increasing")
                continue
            stats.accept()
            yield Sample(t, (x, y, z), tracker)


def _ezc3d():
    try:
        import ezc3d
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise AdapterUnavailableError("C3D files", "c3d") from err
    return ezc3d


def iter_c3d(
    path: str | os.PathLike[str], *, stats: SourceStats | None = None, tracker: str | None = None
) -> Iterator[Sample]:
    """Yield the marker samples of a C3D file, frame by frame, markers in file order.

    Occluded points (residual < 0, which ezc3d reads as NaN) are yielded as
    gaps with ``Flag.MISSING`` so that replay keeps the timing of each marker.
    Each marker label is the tracker id, prefixed ``NAME:LABEL`` when
    ``tracker`` is given.  Labels are ``POINT:LABELS`` then ``LABELS2``,
    ``LABELS3``, ... (255 per parameter); a marker without one is named
    ``marker<N>`` (1-based column).  A file cut short (fewer frames than its
    header's first..last frame range) yields the frames it has and counts one
    ``truncated`` rejection per marker of each missing frame.
    """
    stats = stats if stats is not None else SourceStats()
    if tracker is not None:
        check_tracker_name(tracker)
    c3d = _ezc3d().c3d(str(path))
    point = c3d["parameters"]["POINT"]
    rate = float(point["RATE"]["value"][0])
    unit = str(point["UNITS"]["value"][0]).strip().lower() if point["UNITS"]["value"] else "mm"
    if unit not in _UNIT_TO_M:
        raise InputError(f"POINT:UNITS must be one of {sorted(_UNIT_TO_M)}, got {unit!r}",
                         source=str(path))
    scale = _UNIT_TO_M[unit]
    points = np.asarray(c3d["data"]["points"][:3], dtype=np.float64) * scale  # (3, markers, frames)
    labels = _c3d_labels(point, points.shape[1])
    if tracker is not None:
        labels = [f"{tracker}:{label}" for label in labels]
    residuals = np.asarray(c3d["data"]["meta_points"]["residuals"][0])
    first = _c3d_first_frame(c3d)
    if points.shape[2] >= _C3D_MAX_FRAMES:
        _check_c3d_frames_read(path, points.shape[2])
    invalid = (residuals < 0) | ~np.isfinite(points).all(axis=0)
    for frame in range(points.shape[2]):
        t = (first + frame) / rate
        for marker, label in enumerate(labels):
            stats.accept()
            if invalid[marker, frame]:
                yield Sample(t, GAP, label, Flag.MISSING)
            else:
                x, y, z = points[:, marker, frame].tolist()
                yield Sample(t, (x, y, z), label)
    promised = _c3d_header_frames(path)
    # ezc3d resets its own header counts to the frames it found, so only the raw header
    # still says how many frames the file was written with.
    if missing := max(0, (promised or 0) - points.shape[2]) * len(labels):
        stats.received += missing  # as ``missing`` stats.reject("truncated") calls would
        stats.rejected["truncated"] += missing


def _c3d_labels(point: dict, markers: int) -> list[str]:
    """The labels of ``markers`` point columns: ``LABELS``, ``LABELS2``, ... joined.

    A parameter holds at most 255 labels, so files with more markers continue
    in ``LABELS2``, ``LABELS3``, ...; a column left without a label (or with
    an empty one) is named ``marker<N>``, N counted from 1, so that it is
    still replayed rather than silently dropped.
    """
    labels: list[str] = []
    for k in itertools.count(1):
        name = "LABELS" if k == 1 else f"LABELS{k}"
        if name not in point:
            break
        labels += [str(label).strip() for label in point[name]["value"]]
    return [labels[i] if i < len(labels) and labels[i] else f"marker{i + 1}"
            for i in range(markers)]


def _c3d_first_frame(c3d: object) -> int:
    """The 0-based number of the file's first frame.

    The header's first-frame word is 16-bit; the C3D convention for later
    starts is ``TRIAL:ACTUAL_START_FIELD``, two unsigned 16-bit words (low,
    high) of the 1-based frame, which wins when present.
    """
    trial = c3d["parameters"].get("TRIAL", {})  # type: ignore[index]
    start = trial.get("ACTUAL_START_FIELD", {}).get("value", [])
    if len(start) == 2:
        low, high = (round(float(w)) & 0xFFFF for w in start)  # int16 words may read < 0
        return low + (high << 16) - 1
    return int(c3d["header"]["points"]["first_frame"])  # type: ignore[index]


def _c3d_header_frames(path: str | os.PathLike[str]) -> int | None:
    """The frame count the raw C3D header promises (last - first + 1), or None if unreadable."""
    layout = _c3d_raw_layout(path)
    return None if layout is None else layout.promised


class _C3dLayout(NamedTuple):
    """What the raw C3D header says of the point data (see :func:`_c3d_raw_layout`)."""

    promised: int | None  # last - first + 1 frames, None when last < first
    frame_bytes: int  # bytes a frame of points and analog samples takes
    data_bytes: int  # bytes of the file from the data section's start to its end


def _c3d_raw_layout(path: str | os.PathLike[str]) -> _C3dLayout | None:
    """The raw header's frame range and data layout, or None if unreadable.

    Words 2 and 3 of the header are the point count and the analog samples a
    frame; 4 and 5 the 1-based first and last frame; words 7-8 the scale (a
    float, negative for float data); word 9 the data section's 512-byte block;
    all in the byte order of the processor type stored in the parameter
    section's 4th byte (86: MIPS, big-endian; 84 Intel and 85 DEC: little-endian).
    """
    size = os.path.getsize(path)
    with open(path, "rb") as handle:
        header = handle.read(512)
        if len(header) < 20:
            return None
        handle.seek((header[0] - 1) * 512 + 3)
        processor = handle.read(1)
    order = "big" if processor == b"\x56" else "little"

    def word(k: int) -> int:  # 1-based 16-bit word k
        return int.from_bytes(header[2 * k - 2 : 2 * k], order)

    first, last = word(4), word(5)
    # the scale's sign is all that matters here, and it is the same in every float format
    sign_byte = header[12] if order == "big" else header[15]
    if processor == b"\x55":  # DEC: the float's two words swapped
        sign_byte = header[13]
    value_bytes = 4 if sign_byte & 0x80 else 2
    frame_bytes = value_bytes * (4 * word(2) + word(3))
    return _C3dLayout(last - first + 1 if last >= first else None, frame_bytes,
                      max(0, size - (word(9) - 1) * 512))


def _check_c3d_frames_read(path: str | os.PathLike[str], read: int) -> None:
    """Refuse a file that holds more frames than ezc3d read.

    The header's last-frame word is 16-bit, and ezc3d 1.7 reads at most its
    65535 frames, silently, even of a file it wrote itself.  The data's size
    tells: a whole 512-byte block more than ``read`` frames take (the last
    block is padded) means frames beyond them.
    """
    layout = _c3d_raw_layout(path)
    if layout is None or layout.frame_bytes <= 0:
        return
    if layout.data_bytes - read * layout.frame_bytes >= 512:
        held = -(-(layout.data_bytes - 511) // layout.frame_bytes)  # the last block padded
        raise InputError(
            f"the file holds at least {held} frames, but ezc3d reads only the first {read} "
            f"(C3D's 16-bit frame count stops at {_C3D_MAX_FRAMES}); split it, or export CSV",
            source=str(path),
        )


def iter_serial_capture(
    path: str | os.PathLike[str],
    *,
    stats: SourceStats | None = None,
    protocol: str | None = None,
    **options: object,
) -> Iterator[Sample]:
    """Yield the samples of a raw serial capture (``.mlscap``, :mod:`adapters.serialcapture`).

    The recorded bytes are fed, chunk by chunk with their arrival times, to the
    decoder of ``protocol`` (the same one ``serial:...?protocol=`` uses), so
    host-stamped protocols get the capture's times and device-stamped ones
    their own.  ``options`` are the protocol's options (``units``, ...).
    ``protocol`` and the options default to those the capture records (a capture
    written by :func:`write_serial_capture`), else ``csv`` (a live recording
    names no protocol); a written capture read with another ``protocol`` is a
    :class:`ConfigError`.
    ``tracker`` goes to the protocol's decoder, as for the ``serial:`` source
    (``csv``, ``nmea``: the id; ``polhemus``, ``mavlink``: a prefix, ``NAME:ID``).
    """
    from adapters.serialcapture import read_capture
    from adapters.serialport import decoder_class

    stats = stats if stats is not None else SourceStats()
    capture = read_capture(path)
    recorded = capture.meta.get("protocol")
    if (protocol is not None and capture.meta.get("written_by") == "mlsstream"
            and isinstance(recorded, str) and protocol != recorded):
        # its bytes are that protocol's encoding: another decoder finds no record in them
        raise ConfigError(f"{path}: this capture was written in protocol {recorded} "
                          f"(by mlsstream), not {protocol}; leave protocol= out to read it")
    if protocol is None or protocol == recorded:  # the recorded options, then the given ones
        saved = capture.meta.get("options")
        options = {**(saved if isinstance(saved, dict) else {}), **options}
    protocol = protocol or (recorded if isinstance(recorded, str) else None) or "csv"
    cls = decoder_class(protocol)
    unknown = sorted(set(options) - set(cls.OPTIONS))
    if unknown:
        raise ConfigError(f"serial capture option {unknown[0]!r} is unknown for protocol "
                          f"{protocol} (known: protocol, {', '.join(cls.OPTIONS)})")
    decoder = cls.from_options({k: str(v) for k, v in options.items()})
    if capture.retimed:  # their bytes are kept: only the host times were damaged
        log.warning("%s: %d records with a host time that is not finite or goes back "
                    "were read at the previous record's time", path, capture.retimed)
    last = 0.0

    def account(decoded) -> list[Sample]:
        for reason in decoded.rejects:
            stats.reject(reason)
        for _ in decoded.samples:
            stats.accept()
        return decoded.samples

    for chunk in capture.chunks:
        last = chunk.t
        yield from account(decoder.feed(chunk.data, chunk.t))
    yield from account(decoder.flush(last))
    if capture.truncated:
        stats.reject("capture_truncated")


def iter_can_log(
    path: str | os.PathLike[str], *, stats: SourceStats | None = None, **options: object
) -> Iterator[Sample]:
    """Yield the samples decoded from a python-can log (``.log``, ``.blf``, ``.asc``, ...).

    ``options`` are those of the ``can:log:`` source (:mod:`adapters.canbus`):
    ``map`` and ``dbc`` (or ``raw``), ``tracker``, ``window``, ``channel``,
    ``max_gap``, ``time``.  Frames are read as fast as possible; sample times
    are the frames' (or the mapped device timestamp).
    """
    from urllib.parse import urlencode

    from adapters.canbus import open_url

    stats = stats if stats is not None else SourceStats()
    unknown = sorted(set(options) - set(CAN_LOG_OPTIONS))
    if unknown:
        raise ConfigError(f"CAN log option {unknown[0]!r} is unknown "
                          f"(known: {', '.join(CAN_LOG_OPTIONS)})")
    query = urlencode({**{k: str(v) for k, v in options.items()}, "speed": "0"})
    source = open_url(f"log:{os.fspath(path)}?{query}")
    try:
        yield from source
    finally:
        source.close()
        stats.received += source.stats.received
        stats.good += source.stats.good
        stats.rejected.update(source.stats.rejected)


def iter_recording(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    stats: SourceStats | None = None,
    **options: object,
) -> Iterator[Sample]:
    """Yield the samples of any supported recording (format from ``format`` or the ending).

    ``options`` go to the format's reader (for CSV: ``time_column``,
    ``position_columns``, ``id_column``).  Every format takes ``tracker=NAME``:
    the id of a recording that names no trackers (CSV without an id column,
    TUM, a CAN log, a ``csv`` or ``nmea`` serial capture as the ``serial:``
    source does), else the prefix of each recorded id, ``NAME:ID`` (CSV with
    an id column, C3D markers, ``polhemus`` and ``mavlink`` captures).
    """
    kind = detect_format(path, format)
    if not Path(path).is_file():
        raise InputError("no such file", source=str(path))
    if kind == "csv" and isinstance(options.get("position_columns"), str):
        options["position_columns"] = str(options["position_columns"]).split(",")
    reader = _READERS[kind]
    known = _option_names(reader)
    if known is not None:
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise ConfigError(f"{kind} recording option {unknown[0]!r} is unknown "
                              f"(known: {', '.join(known)})")
    return reader(path, stats=stats, **options)  # type: ignore[operator]


def reader_options(path: str | os.PathLike[str], format: str | None = None) -> list[str] | None:
    """The options the reader of this recording takes (see :func:`iter_recording`), or
    None for a format whose reader checks its own (serial captures: the protocol's).

    Examples
    --------
    >>> reader_options("walk.tum")
    ['tracker']
    """
    return _option_names(_READERS[detect_format(path, format)])


def _option_names(reader: Callable[..., object]) -> list[str] | None:
    """The keyword options a recording reader takes (not ``stats``), or None when it takes
    any (``**options``: it checks them itself)."""
    names = []
    for name, param in inspect.signature(reader).parameters.items():
        if param.kind is inspect.Parameter.VAR_KEYWORD:
            return None
        if param.kind is inspect.Parameter.KEYWORD_ONLY and name != "stats":
            names.append(name)
    return names


_READERS: dict[str, Callable[..., Iterator[Sample]]] = {
    "csv": iter_csv, "tum": iter_tum, "c3d": iter_c3d,
    "serial-capture": iter_serial_capture, "can-log": iter_can_log,
}  # fmt: skip


def read_recording(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    stats: SourceStats | None = None,
    **options: object,
) -> list[Sample]:
    """Read a whole recording into a list of samples (see :func:`iter_recording`).

    Examples
    --------
    >>> import tempfile, os
    >>> folder = tempfile.mkdtemp()
    >>> path = os.path.join(folder, "two.csv")
    >>> write_recording(path, [Sample(0.0, (1.0, 2.0, 3.0)), Sample(0.01, (1.5, 2.0, 3.0))])
    >>> [s.position for s in read_recording(path)]
    [(1.0, 2.0, 3.0), (1.5, 2.0, 3.0)]
    """
    return list(iter_recording(path, format=format, stats=stats, **options))


@dataclass(frozen=True)
class Track:
    """One tracker's samples as arrays: ``times`` (n,) s, ``points`` (n, 3) m, ``flags`` (n,)."""

    times: FloatArray
    points: FloatArray
    flags: np.ndarray


def split_tracks(samples: Iterable[Sample]) -> dict[str, Track]:
    """Group samples by tracker into arrays, in order of first appearance.

    Gaps keep their NaN rows, so ``points`` may contain NaN.
    """
    grouped: dict[str, list[Sample]] = {}
    for s in samples:
        grouped.setdefault(s.tracker, []).append(s)
    return {
        tracker: Track(
            np.array([s.t for s in rows], dtype=np.float64),
            np.array([s.position for s in rows], dtype=np.float64).reshape(-1, 3),
            np.array([int(s.flags) for s in rows], dtype=np.int64),
        )
        for tracker, rows in grouped.items()
    }


# --------------------------------------------------------------------------- writing


def write_csv(
    path: str | os.PathLike[str],
    samples: Iterable[Sample],
    *,
    with_id: bool | None = None,
    with_flags: bool | None = None,
) -> int:
    """Write samples as a project CSV, atomically; returns the number of rows.

    ``with_id=None`` writes the ``id`` column when any tracker is not ``"0"``;
    ``with_flags=None`` writes the ``flags`` column when any sample has a flag
    (an ``OUTLIER`` or ``INTERPOLATED`` row read back without it would pass
    for a measured sample).
    """
    rows = list(samples)
    if with_id is None:
        with_id = any(s.tracker != "0" for s in rows)
    if with_flags is None:
        with_flags = any(s.flags for s in rows)
    with atomic_path(path) as temp, open(temp, "w", encoding="utf-8", newline="") as out:
        out.write(csv_header(with_id=with_id, with_flags=with_flags) + "\n")
        out.writelines(format_csv_row(s, with_id=with_id, with_flags=with_flags) + "\n" for s in rows)
    return len(rows)


def write_tum(path: str | os.PathLike[str], samples: Iterable[Sample]) -> int:
    """Write one tracker's samples as a TUM trajectory (identity orientation), atomically.

    Gaps are left out (the format has no way to mark them).

    Raises
    ------
    ConfigError
        The samples come from more than one tracker.
    """
    rows = list(samples)
    trackers = {s.tracker for s in rows}
    if len(trackers) > 1:
        raise ConfigError(f"TUM files hold one tracker, got {len(trackers)}: {sorted(trackers)}")
    written = 0
    with atomic_path(path) as temp, open(temp, "w", encoding="utf-8") as out:
        out.write("# timestamp tx ty tz qx qy qz qw\n")
        for s in rows:
            if s.flags & Flag.MISSING:
                continue
            out.write(" ".join(format_float(v) for v in (s.t, *s.position)) + " 0 0 0 1\n")
            written += 1
    return written


def write_c3d(
    path: str | os.PathLike[str], samples: Iterable[Sample], *, rate: float | None = None
) -> int:
    """Write samples as a C3D marker file (metres), atomically; returns the frame count.

    Trackers become marker labels in order of first appearance; frame ``k`` is
    at ``k / rate``, and the file starts at frame ``k0 = round(t0 * rate)`` so
    that times read back as written.  Frames or markers without a sample, and
    gaps, are written as invalid points (residual -1).

    Parameters
    ----------
    rate : float, optional
        Frame rate in Hz; default from the first tracker's median interval
        (snapped to a whole number of Hz when within 0.01 %).

    Raises
    ------
    ConfigError
        A sample does not fall on the frame grid (C3D frames are uniform), a
        time is negative (C3D frame numbers start at 1), the samples span
        more than 65535 frames (which ezc3d would not read back), or the last
        frame number is beyond 4294967295 (the two 16-bit words of
        ``TRIAL:ACTUAL_END_FIELD``; Unix-epoch seconds at 100 Hz are).
    """
    rows = list(samples)
    if not rows:
        raise ConfigError("write_c3d needs at least one sample")
    tracks = split_tracks(rows)
    if rate is None:
        rate = _grid_rate(next(iter(tracks.values())).times)
    if not (math.isfinite(rate) and rate > 0):
        raise ConfigError(f"rate must be a positive number of Hz, got {rate}")
    numbers = [round(s.t * rate) for s in rows]
    for s, k in zip(rows, numbers, strict=True):
        if abs(s.t * rate - k) > 1e-3:
            raise ConfigError(f"C3D frames are uniform: t={s.t} is not on the {rate} Hz grid")
    k0 = min(numbers)
    if k0 < 0:
        raise ConfigError(f"C3D frame numbers start at 1: t={min(s.t for s in rows)} is negative")
    frames = [k - k0 for k in numbers]
    if (count := max(frames) + 1) > _C3D_MAX_FRAMES:
        raise ConfigError(
            f"a C3D file holds at most {_C3D_MAX_FRAMES} frames here (its 16-bit frame count; "
            f"ezc3d reads no more), got {count} at {rate} Hz: write CSV, or split the samples"
        )
    if k0 + count > _C3D_MAX_FRAME_NUMBER:  # the TRIAL fields' two words wrapped silently
        raise ConfigError(
            f"C3D frame numbers stop at {_C3D_MAX_FRAME_NUMBER} (two 16-bit words): "
            f"t={min(s.t for s in rows)} is frame {k0 + 1} at {rate} Hz (Unix-epoch times?); "
            "write CSV, or shift the times"
        )
    labels = list(tracks)
    column = {label: i for i, label in enumerate(labels)}
    points = np.full((4, len(labels), max(frames) + 1), np.nan)
    points[3] = 1.0
    for s, k in zip(rows, frames, strict=True):
        if not s.flags & Flag.MISSING:
            points[:3, column[s.tracker], k] = s.position
    ezc3d = _ezc3d()
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
    c3d["data"]["points"] = points
    residuals = np.where(np.isnan(points[:1]), -1.0, 0.0)
    c3d["data"]["meta_points"]["residuals"] = residuals
    c3d["data"]["meta_points"]["camera_masks"] = np.zeros((7, len(labels), points.shape[2]), bool)
    _set_first_frame(c3d, k0, points.shape[2])
    with atomic_path(path) as temp:
        c3d.write(str(temp))
    return points.shape[2]


def _grid_rate(times: FloatArray) -> float:
    """The frame rate of one tracker's sample times, robust to missing frames and rounding.

    The median interval (a mean would make one missing sample of a 100 Hz
    stream 98.99 Hz) gives the number of frame steps the recording spans;
    steps over duration is then exact to the times' rounding.

    Raises
    ------
    ConfigError
        Fewer than two samples, or times that do not increase.
    """
    if len(times) < 2:
        raise ConfigError("rate must be given when the first tracker has a single sample")
    span = float(times[-1] - times[0])
    step = float(np.median(np.diff(times)))
    if not (step > 0 and span > 0):
        raise ConfigError("rate must be given: the first tracker's times do not increase")
    rate = round(span / step) / span
    return float(round(rate)) if abs(rate - round(rate)) < 1e-4 * rate else rate


def _set_first_frame(c3d: object, k0: int, count: int) -> None:
    """Store the 0-based first frame ``k0`` of a file of ``count`` frames.

    The header's first and last frame words are 16-bit (ezc3d wraps larger
    values silently), so a later start, e.g. host times in seconds of uptime,
    goes in ``TRIAL:ACTUAL_START_FIELD`` and ``ACTUAL_END_FIELD``, the C3D
    convention for it: the 1-based first and last frame, each as two unsigned
    16-bit words, low then high (read by :func:`_c3d_first_frame`).
    """
    if k0 + count <= 0xFFFF:
        c3d["header"]["points"]["first_frame"] = k0  # type: ignore[index]
        return
    for name, frame in (("ACTUAL_START_FIELD", k0 + 1), ("ACTUAL_END_FIELD", k0 + count)):
        _add_int_parameter(c3d, "TRIAL", name, [frame & 0xFFFF, frame >> 16])


def _add_int_parameter(c3d: object, group: str, name: str, values: list[int]) -> None:
    """Add an integer parameter, as readers of the TRIAL fields expect.

    ezc3d's ``add_parameter`` stores every list as floats, which other C3D
    readers (py-c3d) fail on for these fields; its core API keeps the type.
    """
    core = getattr(_ezc3d(), "ezc3d", None)
    storage = getattr(c3d, "_storage", None)
    if core is None or not hasattr(core, "VecInt") or storage is None:  # pragma: no cover
        c3d.add_parameter(group, name, values)  # type: ignore[attr-defined]
        return
    param = core.Parameter(name, "")
    param.set(core.VecInt(values))
    storage["parameters"].add_parameter(group, param)


#: Decimals of the csv lines of a capture written from samples (``precision``): metres and
#: seconds to 1e-9, as the project's other round trips.
CAPTURE_CSV_PRECISION = 9


def write_serial_capture(
    path: str | os.PathLike[str],
    samples: Iterable[Sample],
    *,
    protocol: str = "csv",
    **options: object,
) -> int:
    """Write samples as the raw serial capture a device speaking ``protocol`` would produce.

    Each sample becomes one chunk (its record, from :func:`adapters.emulate.serial_encoder`)
    at ``t - t0``, or at the chunk before it where that is later (a sample time that goes
    back, as across trackers; the record holds the sample's time); gaps are left out.  ``options`` are the encoder's (``units``, ...);
    csv lines carry :data:`CAPTURE_CSV_PRECISION` decimals unless ``precision`` is given.
    Returns the number of chunks.

    Raises
    ------
    ConfigError
        ``protocol`` is ``csv`` and a tracker id is not one a csv line carries
        (1 to 32 letters, digits or ``_.:-``; see :mod:`adapters.csvlines`).
    """
    from adapters.emulate import serial_encoder
    from adapters.serialcapture import Chunk, write_capture

    given = {k: str(v) for k, v in options.items()}
    if protocol == "csv":  # to 1 nm and 1 ns: the emulator's device-like 6 decimals lost digits
        given.setdefault("precision", str(CAPTURE_CSV_PRECISION))
    encode = serial_encoder(protocol, given)
    rows = [s for s in samples if not s.flags & Flag.MISSING]
    if protocol == "csv":  # other ids were written, then refused on reading as bad_id
        for tracker in dict.fromkeys(s.tracker for s in rows if s.tracker != "0"):
            check_tracker_name(tracker, what="a csv serial capture's tracker id")
    # arrival times never go back, while sample times may across trackers (a file grouped
    # by tracker, trackers on clocks of their own): the write failed there ("t must be
    # non-decreasing").  Every protocol's record carries its own time, so the chunk times
    # only pace a replay.
    t0 = rows[0].t if rows else 0.0
    chunks, arrival = [], 0.0
    for i, s in enumerate(rows):
        arrival = max(arrival, s.t - t0)
        chunks.append(Chunk(arrival, encode(s, i)))
    write_capture(path, chunks, meta={"protocol": protocol, "written_by": "mlsstream",
                                      "options": _decoder_options(protocol, given)})
    return len(chunks)


def _decoder_options(protocol: str, given: dict[str, str]) -> dict[str, str]:
    """The decoder options that read a capture back as it was written (the encoder's
    values of :data:`adapters.emulate.ROUND_TRIP_OPTIONS`): read back with the decoder's
    own defaults, MAVLink's x and y were swapped and z negated, and NMEA positions moved
    to the first fix."""
    from adapters.emulate import ROUND_TRIP_OPTIONS

    shared = ROUND_TRIP_OPTIONS.get(protocol, {})
    return {k: given.get(k, default) for k, default in shared.items()}


def write_can_log(
    path: str | os.PathLike[str], samples: Iterable[Sample], **options: object
) -> int:
    """Write samples as a python-can log of the frames a device with this mapping would send.

    ``options``: ``map`` and ``dbc``, or ``raw`` (and ``id``), as for the CAN
    source.  The log format follows the file ending (``.log`` candump is the
    diffable choice).  Gaps are left out.  Returns the number of frames.
    """
    import can

    from adapters.canbus import mapping_from_options
    from adapters.canmap import encode_sample

    mapping = mapping_from_options({k: str(v) for k, v in options.items()})
    frames = 0
    rows = [s for s in samples if not s.flags & Flag.MISSING]
    no_fd = Path(path).name.lower().removesuffix(".gz").endswith(NO_FD_LOGS)
    with atomic_path(path) as temp:
        logger = can.Logger(str(temp))
        try:
            for i, s in enumerate(rows):
                for frame in encode_sample(mapping, s, counter=i):
                    if frame.is_fd and no_fd:
                        raise ConfigError(
                            f"{Path(path).name}: python-can's {Path(path).suffix} writer "
                            "cannot log CAN FD frames (it drops them); use .log, .asc or .blf"
                        )
                    logger.on_message_received(frame)
                    frames += 1
        finally:
            logger.stop()
    return frames


#: Log endings whose python-can writer cannot hold CAN FD frames: TRCWriter only warns and
#: writes nothing, so a float32 (FD) layout gave an empty file reported as written.
NO_FD_LOGS = (".trc",)


#: Formats whose writers leave gaps out: they have no way to mark one.
GAPLESS_FORMATS = frozenset({"tum", "serial-capture", "can-log"})


class RecordingBuffer:
    """Sink that keeps every sample for a writer called at the end (``mlsstream record``).

    For a format in :data:`GAPLESS_FORMATS` it counts the gaps the writer will
    leave out in ``skipped`` (reason ``gap``), which the pipeline subtracts
    from ``written`` and reports as not sent, so the summary says what the
    file will hold.

    Examples
    --------
    >>> buffer = RecordingBuffer("tum")
    >>> buffer.write(Sample(0.0, GAP, flags=Flag.MISSING))
    >>> len(buffer.samples), dict(buffer.skipped)
    (1, {'gap': 1})
    """

    def __init__(self, kind: str, url: str | None = None) -> None:
        self.samples: list[Sample] = []
        self.skipped: Counter[str] = Counter()
        self.drops_gaps = kind in GAPLESS_FORMATS
        #: The name the run's accounting gives the sink (the file it is for).
        self.url = url or f"{kind} recording"

    def write(self, sample: Sample) -> None:
        """Keep the sample; count it as skipped when it is a gap the format cannot hold."""
        self.samples.append(sample)  # gaps too: a capture saved as CSV keeps them
        if self.drops_gaps and sample.flags & Flag.MISSING:
            self.skipped["gap"] += 1

    def close(self) -> None:
        """Nothing to release: the file is written from ``samples`` after the run."""


def write_recording(
    path: str | os.PathLike[str],
    samples: Iterable[Sample],
    *,
    format: str | None = None,
    **options: object,
) -> None:
    """Write samples in the format named by ``format`` or by the file's ending (atomic)."""
    kind = detect_format(path, format)
    writers = {"csv": write_csv, "tum": write_tum, "c3d": write_c3d,
               "serial-capture": write_serial_capture, "can-log": write_can_log}
    writers[kind](path, samples, **options)  # type: ignore[operator]
