"""CSV position lines, the contract for microcontrollers and bridges (protocol ``csv``).

URL (see :mod:`adapters.serialport`): ``serial:/dev/ttyACM0?protocol=csv&units=mm&checksum=required``.

Wire format, one ASCII line per sample, ``\\n`` or ``\\r\\n`` terminated::

    t,x,y,z[,id][*HH]        e.g.  0.008333,0.1012,-0.0031,1.2040,1*10
    x,y,z[*HH]               the host receive time is used

* ``t``: device time in seconds; may be left empty (host time is used then).
* ``x, y, z``: floats in ``units`` (``m`` default, ``mm``, ``cm``, ``in``).
* ``id``: optional tracker id (letters, digits, ``_.:-``, up to 32 characters).
* ``*HH``: optional checksum, XOR of every byte before the ``*`` as two hex digits.
* Lines starting with ``#`` and blank lines are skipped without being counted, and so
  is one header line (``t,x,y,z``: 3 to 5 names, none of them a number) before the
  first data line of each connection: at the start and after each reconnection,
  when the device may have rebooted.  Any other line of names (a repeated header, a
  status text such as ``ERR,NO,FIX``) is counted as ``unexpected_header``.  ``nan``
  and ``inf`` are numbers: a line of them is data, rejected as ``non_finite``.

* The first data line of each connection is held until the next line of its tracker: the
  port may have opened while a line was on the wire, and a line's tail looks like a line
  (``56789,0.1,0.2,0.3`` from ``123.456789,0.1,0.2,0.3``).  It is a ``cut_line`` when the
  next line's time does not follow it, or follows the tracker's last time from before a
  reconnection while it does not, or when it has no time of its own (``x,y,z``) and the
  next one has.  So a connection's first sample comes one line of its tracker late; lines
  of other trackers in between wait with it (in arrival order), up to
  :data:`HELD_LINES_MAX` of them, after which it is taken unjudged.

* A device time that jumps back by more than ``framing.CLOCK_RESTART_S`` (1 s) within a
  connection, confirmed by the tracker's next line, is a restarted clock (a board reset
  by its watchdog or brown-out behind a USB-serial bridge, whose port stays open): that
  next line starts a new clock segment, re-based onto the host clock, and the first is
  rejected (``non_increasing_time``).  A single stray time is rejected alone.  See
  :class:`adapters.framing.TimeGate`.

Rejected (and counted) lines: ``line_too_long``, ``not_ascii``, ``bad_field_count``,
``not_numeric``, ``non_finite``, ``out_of_range``, ``bad_id``, ``bad_checksum``,
``missing_checksum`` (with ``checksum=required``), ``unexpected_header``, ``cut_line``,
``non_increasing_time`` (per tracker, device times only), ``time_jump``.

Extra: none beyond ``serial`` for the port; the decoder itself is pure Python.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

from adapters.framing import (
    CLOCK_JUMP_S,
    CLOCK_RESTART_S,
    Decoded,
    LineFramer,
    RecordError,
    TimeGate,
    check_position,
    parse_float,
    parse_int,
    record_float,
    unit_scale,
)
from mlsstream.errors import ConfigError
from mlsstream.sample import Sample
from mlsstream.sources import check_tracker_name

CHECKSUM_MODES = ("auto", "required", "off")
_ID = re.compile(r"[A-Za-z0-9_.:\-]{1,32}")
_HEADER_FIELD = re.compile(r"[A-Za-z_][A-Za-z0-9_ ]*")
_HEX = frozenset(b"0123456789abcdefABCDEF")
#: Lines of other trackers that wait behind a connection's held first line (see the module
#: docstring) before it is taken without its own tracker's next line to judge it.
HELD_LINES_MAX = 64


@dataclass(frozen=True, slots=True)
class CsvRecord:
    """One parsed CSV line, already in metres.

    Attributes
    ----------
    t : float or None
        Device time in seconds, None when the line carries none.
    position : tuple of 3 floats
        Metres.
    tracker : str or None
        The line's id field, None when absent or empty.
    """

    t: float | None
    position: tuple[float, float, float]
    tracker: str | None


def xor_checksum(data: bytes) -> int:
    """XOR of all bytes (the NMEA-style checksum).

    Examples
    --------
    >>> f"{xor_checksum(b'0.008333,0.1012,-0.0031,1.2040,1'):02X}"
    '10'
    """
    c = 0
    for b in data:
        c ^= b
    return c


def format_line(
    t: float | None,
    position_m: tuple[float, float, float],
    tracker: str | None = None,
    *,
    units: str = "m",
    checksum: bool = False,
    precision: int = 6,
) -> bytes:
    """Encode one sample as a CSV line (with ``\\r\\n``).

    Parameters
    ----------
    t : float or None
        Device time in seconds; None leaves the field empty (host time is used).
    position_m : tuple of 3 floats
        Position in metres, written in ``units``.
    tracker : str, optional
        Id field; omitted when None.
    units : str
        ``m``, ``mm``, ``cm`` or ``in``.
    checksum : bool
        Append ``*HH``.
    precision : int
        Digits after the decimal point for the coordinates and the time.

    Examples
    --------
    >>> format_line(0.5, (0.1, 0.2, 0.3), "1", units="mm", precision=1)
    b'0.5,100.0,200.0,300.0,1\\r\\n'
    """
    scale = unit_scale(units)
    fields = ["" if t is None else f"{t:.{precision}f}"]
    fields += [f"{c / scale:.{precision}f}" for c in position_m]
    if tracker is not None:
        fields.append(tracker)
    body = ",".join(fields).encode("ascii")
    if checksum:
        body += b"*%02X" % xor_checksum(body)
    return body + b"\r\n"


def _is_name(field: str) -> bool:
    """A header field: a name that is not a number (``nan``, ``inf`` are numbers)."""
    name = field.strip()
    if not _HEADER_FIELD.fullmatch(name):
        return False
    try:
        float(name)
    except ValueError:
        return True
    return False


def _is_header(line: bytes) -> bool:
    """A column line: 3 to 5 fields, each a name, and no ``*`` checksum."""
    fields = line.decode("ascii").split(",")
    return b"*" not in line and 3 <= len(fields) <= 5 and all(_is_name(f) for f in fields)


def _split_checksum(line: bytes, mode: str) -> bytes:
    star = line.rfind(b"*")
    if star < 0:
        if mode == "required":
            raise RecordError("missing_checksum")
        return line
    body, hh = line[:star], line[star + 1 :]
    if mode == "off":
        raise RecordError("not_numeric", "'*' in line with checksum=off")
    if len(hh) != 2 or not _HEX.issuperset(hh):
        raise RecordError("bad_checksum", f"malformed checksum {hh!r}")
    if int(hh, 16) != xor_checksum(body):
        raise RecordError("bad_checksum", f"{hh!r} != {xor_checksum(body):02X}")
    return body


def parse_csv_line(
    line: bytes,
    *,
    scale: float = 1.0,
    checksum: str = "auto",
    max_abs_m: float = 1e5,
    skip_header: bool = True,
) -> CsvRecord | None:
    """Parse one line (without its terminator).

    Parameters
    ----------
    line : bytes
        One line as received, ``\\r\\n`` stripped.
    scale : float
        Metres per unit of the coordinates.
    checksum : {"auto", "required", "off"}
        ``auto`` verifies a ``*HH`` suffix when present.
    max_abs_m : float
        Largest plausible absolute coordinate, metres.
    skip_header : bool
        Whether a header line (3 to 5 names, none a number) is skipped; when False it is
        rejected as ``unexpected_header``.

    Returns
    -------
    CsvRecord or None
        None for comments, blank lines and (with ``skip_header``) header lines.

    Raises
    ------
    RecordError
        The line is malformed; ``reason`` names the failed check.

    Examples
    --------
    >>> parse_csv_line(b"0.5,1,2,3,wand", scale=0.001)
    CsvRecord(t=0.5, position=(0.001, 0.002, 0.003), tracker='wand')
    """
    stripped = line.strip()
    if not stripped or stripped.startswith(b"#"):
        return None
    if not stripped.isascii():
        raise RecordError("not_ascii")
    # a header line carries no checksum, even with checksum=required
    body = stripped if _is_header(stripped) else _split_checksum(stripped, checksum)
    fields = body.decode("ascii").split(",")
    n = len(fields)
    if n not in (3, 4, 5):
        raise RecordError("bad_field_count", f"{n} fields")
    if all(_is_name(f) for f in fields):
        if skip_header:
            return None
        raise RecordError("unexpected_header", body.decode("ascii"))
    off = 0 if n == 3 else 1
    t = None if n == 3 or not fields[0].strip() else record_float(fields[0])
    position = (
        record_float(fields[off]) * scale,
        record_float(fields[off + 1]) * scale,
        record_float(fields[off + 2]) * scale,
    )
    check_position(position, max_abs_m)
    tracker = None
    if n == 5:
        tracker = fields[4].strip() or None
        if tracker is not None and not _ID.fullmatch(tracker):
            raise RecordError("bad_id", repr(tracker))
    return CsvRecord(t, position, tracker)


class CsvDecoder:
    """Stateful decoder of a CSV line stream (see the module docstring).

    Parameters
    ----------
    units : str
        Unit of the coordinates: ``m``, ``mm``, ``cm`` or ``in``.
    checksum : {"auto", "required", "off"}
        Checksum policy.
    tracker : str
        Tracker id of lines without an id field.
    max_line : int
        Longest accepted line in bytes.
    max_abs_m : float
        Largest plausible absolute coordinate in metres.
    """

    def __init__(
        self,
        units: str = "m",
        checksum: str = "auto",
        tracker: str = "0",
        max_line: int = 256,
        max_abs_m: float = 1e5,
    ) -> None:
        self.scale = unit_scale(units)
        if checksum not in CHECKSUM_MODES:
            raise ConfigError(
                f"checksum must be one of {', '.join(CHECKSUM_MODES)}, got {checksum!r}"
            )
        self.units = units
        self.checksum = checksum
        self.tracker = check_tracker_name(tracker)
        self.max_abs_m = max_abs_m
        self._framer = LineFramer(max_line)
        # a board reset by its watchdog behind a USB-serial bridge keeps the port open
        self._times = TimeGate(restart_after=CLOCK_RESTART_S, jump_after=CLOCK_JUMP_S)
        self._header_expected = True  # until the header or the first data line of a connection
        # the first data line of a connection, held until the next one vouches for it
        self._first = True
        self._held: tuple[CsvRecord, bytes, float] | None = None
        self._behind: list[tuple[CsvRecord, float]] = []  # other trackers' lines after it

    OPTIONS = ("units", "checksum", "tracker", "max_line", "max_abs_m")

    @classmethod
    def from_options(cls, options: Mapping[str, str]) -> CsvDecoder:
        """Build from URL query options (strings); see :data:`OPTIONS`."""
        kw: dict = {}
        for key in ("units", "checksum", "tracker"):
            if key in options:
                kw[key] = options[key]
        if "max_line" in options:
            kw["max_line"] = parse_int("max_line", options["max_line"], minimum=8)
        if "max_abs_m" in options:
            kw["max_abs_m"] = parse_float("max_abs_m", options["max_abs_m"], positive=True)
        return cls(**kw)

    def feed(self, data: bytes, t_read: float) -> Decoded:
        """Consume bytes received at host time ``t_read``; return samples and rejections.

        The first data line of a connection is held until the next line of its tracker
        (other trackers' lines wait with it): the port may have opened in the middle of a
        line, and a line's tail can look like a whole line
        (``56789,0.1,0.2,0.3`` from ``123.456789,0.1,0.2,0.3``, or an ``x,y,z`` line from
        a cut ``t``), whose time would then hold back every later line as
        ``non_increasing_time`` (see :meth:`_cut`).
        """
        lines, rejects = self._framer.push(data)
        out = Decoded(rejects=rejects)
        for line in lines:
            try:
                rec = parse_csv_line(
                    line,
                    scale=self.scale,
                    checksum=self.checksum,
                    max_abs_m=self.max_abs_m,
                    skip_header=False,
                )
            except RecordError as rej:
                if rej.reason == "unexpected_header" and self._header_expected:
                    self._header_expected = False  # the one header line of this connection
                else:
                    out.rejects.append(rej.reason)
                continue
            if rec is None:
                continue
            self._header_expected = False
            if self._first:
                self._first = False
                self._held = (rec, line, t_read)
                continue
            if self._held is not None:
                mine = self._tracker(rec) == self._tracker(self._held[0])
                if not mine and len(self._behind) < HELD_LINES_MAX:
                    self._behind.append((rec, t_read))  # keeps the arrival order
                    continue
                self._release(rec if mine else None, out, t_read)
            self._take(rec, t_read, out)
        return out

    def _release(self, judge: CsvRecord | None, out: Decoded, judge_read: float = 0.0) -> None:
        """Take the held first line (or count it ``cut_line`` when its tracker's next line
        ``judge``, read at ``judge_read``, shows it cut), then the lines that waited."""
        assert self._held is not None
        held, held_line, held_read = self._held
        self._held = None
        if judge is not None and self._cut(held, held_line, judge, judge_read - held_read):
            out.rejects.append("cut_line")
        else:
            self._take(held, held_read, out)
        for rec, t_read in self._behind:
            self._take(rec, t_read, out)
        self._behind.clear()

    def _cut(self, first: CsvRecord, line: bytes, second: CsvRecord, elapsed: float) -> bool:
        """Whether the first data line of a connection is the tail of a cut line, judged
        by the next one of its tracker (read ``elapsed`` host seconds later): a time the
        next does not follow (it is later, or before the tracker's last time while the next
        one follows that), one the next runs ahead of by more than the host clock allows
        (``.020000`` or ``0000`` cut from ``1.020000``: the time gate then refused the good
        next line as ``time_jump`` and kept the cut one), or no time of its own (three
        fields: ``x,y,z``) before a line with one."""
        tracker = self._tracker(first)
        if second.t is None:
            return False
        if first.t is None:
            return line.count(b",") == 2  # an empty t field (",x,y,z") is the device's own
        last = self._times.last_device(tracker)
        ahead = second.t - first.t > 1.01 * max(elapsed, 0.0) + CLOCK_JUMP_S  # the gate's rule
        return second.t <= first.t or ahead or (last is not None and first.t <= last < second.t)

    def _tracker(self, rec: CsvRecord) -> str:
        """The tracker a record belongs to (its id field, else the decoder's ``tracker``)."""
        return rec.tracker or self.tracker

    def _take(self, rec: CsvRecord, t_read: float, out: Decoded) -> None:
        """Pass a record through the time gate into ``out`` (or its rejection)."""
        tracker = self._tracker(rec)
        try:
            if rec.t is None:
                t = self._times.host(tracker, t_read)
            else:
                t = self._times.device(tracker, rec.t, t_host=t_read)
        except RecordError as rej:
            out.rejects.append(rej.reason)
            return
        out.samples.append(Sample(t, rec.position, tracker))

    def flush(self, t_read: float) -> Decoded:
        """Drop a partial line (after a disconnect), give a held first line (nothing came to
        contradict it) and the lines behind it, expect a header line again and restart the
        time gate (the device may have been reset)."""
        out = Decoded(rejects=self._framer.reset())
        if self._held is not None:
            self._release(None, out)
        self._header_expected = True
        self._first = True
        self._times.restart()
        return out

    def setup_commands(self) -> list[bytes]:
        """CSV devices need no set-up."""
        return []
