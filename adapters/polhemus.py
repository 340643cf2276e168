"""Polhemus electromagnetic trackers: Liberty/Patriot binary and Fastrak binary/ASCII (protocol ``polhemus``).

URL (see :mod:`adapters.serialport`):
``serial:/dev/ttyUSB0?protocol=polhemus&baudrate=115200&variant=liberty&units=in&items=2,7,8,0&setup=1``.

Options: ``variant`` = ``liberty`` (default; also Patriot and the other
PDI preambles), ``fastrak`` (binary) or ``fastrak-ascii``; ``units`` = ``in``
(device default) or ``cm``; ``items`` = the output list the device is set to;
``stations`` = the highest station number in use; ``setup=1`` sends the
set-up commands (output format, units, output list, continuous mode) after
every (re)open; ``max_abs_m`` = the largest plausible coordinate (default 20 m).

Wire formats (little-endian; ../shared/docs/protocols.md sections 2.3 and 2.4):

* Liberty/Patriot (``F1``): 8-byte header ``preamble(2) station(1) command(1)
  error(1) reserved(1) payload_count(int16)`` then the items in O-list order:
  ``2`` position 3 x float32, ``4`` Euler angles 3 x float32, ``7`` quaternion
  4 x float32 (w, x, y, z), ``8`` timestamp uint32 ms, ``9`` frame count uint32,
  ``0`` space, ``1`` CRLF.  Preambles ``LY`` Liberty, ``PA`` Patriot, ``LU``, ``MM``, ``LP``.
  Default list ``2,7,8,0``: 41-byte records.
* Fastrak binary (``f``): ``'0'``, station digit, status byte, then float32 items
  (``2`` position, ``4`` Euler, ``11`` quaternion; ``0`` space, ``1`` CRLF).
  Default list ``2,11,0``: 32-byte records.
* Fastrak ASCII (``F``): ``'0'``, station digit, status, then 7-character
  ``Sxxx.xx`` fields (``2`` position, ``4`` Euler), ending with item ``1`` (CRLF).
  Default list ``2,4,1``: 47-byte records.

There is no checksum: the framers resynchronise on the preamble (or the
record-type/station pair), check station, payload count and terminator bytes,
and advance one byte after a failed candidate (a run of such bytes counts
once; see :mod:`adapters.framing`).  A record that passes these framing checks
is consumed whole and its values are checked on their own: each record with a
non-finite or implausible position counts once.  Rejections:
``bad_station``, ``bad_length``, ``bad_status``, ``bad_terminator``,
``non_finite``, ``out_of_range``, ``not_numeric``, ``device_error`` (the
record's error/status byte was set), ``non_increasing_time``, ``garbage``,
``truncated``, ``line_too_long``.

Time: the Liberty timestamp item (ms, unwrapped past 2**32: a step back to a count
about as far ahead, past the wrap, as the host clock went) when in the list,
otherwise the host read time.  A restarted timestamp (the device was reset: after
a reconnection, or a jump back of more than ``framing.CLOCK_RESTART_S`` = 1 s
confirmed by the next record) is re-based instead of being rejected for ever; see
:class:`adapters.framing.TimeGate`.  Tracker id: the station number.

Extra: ``serial`` (pyserial) for the port; the decoders are pure Python.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from adapters.framing import (
    CLOCK_JUMP_S,
    CLOCK_RESTART_S,
    Decoded,
    LineFramer,
    RecordError,
    RegionCounter,
    TimeGate,
    check_position,
    parse_bool,
    parse_float,
    parse_int,
    record_float,
    scan_frames,
    unit_scale,
)
from mlsstream.errors import ConfigError
from mlsstream.sample import Sample
from mlsstream.sources import check_tracker_name

PREAMBLES = (b"LY", b"PA", b"LU", b"MM", b"LP")
LIBERTY_ITEMS = {0: 1, 1: 2, 2: 12, 4: 12, 7: 16, 8: 4, 9: 4}
FASTRAK_BINARY_ITEMS = {0: 1, 1: 2, 2: 12, 4: 12, 11: 16}
FASTRAK_ASCII_ITEMS = {0: 1, 1: 2, 2: 21, 4: 21}
VARIANTS = ("liberty", "fastrak", "fastrak-ascii")
DEFAULT_ITEMS = {"liberty": (2, 7, 8, 0), "fastrak": (2, 11, 0), "fastrak-ascii": (2, 4, 1)}
DEFAULT_STATIONS = {"liberty": 16, "fastrak": 4, "fastrak-ascii": 4}
_LIBERTY_HEADER = struct.Struct("<2sBBBBh")
_F3 = struct.Struct("<3f")
_F4 = struct.Struct("<4f")
_U32 = struct.Struct("<I")


@dataclass(frozen=True, slots=True)
class PolhemusRecord:
    """One decoded record.

    Attributes
    ----------
    station : int
        1-based station (sensor) number.
    position_m : tuple of 3 floats
        Metres.
    orientation : tuple of floats or None
        Quaternion (w, x, y, z) or Euler angles (azimuth, elevation, roll; degrees),
        whichever the output list holds; None when neither.
    timestamp_ms : int or None
        The Liberty timestamp item (raw, milliseconds), when present.
    error : int
        The record's error/status byte (0 = none).
    """

    station: int
    position_m: tuple[float, float, float]
    orientation: tuple[float, ...] | None
    timestamp_ms: int | None
    error: int


def _layout(items: Sequence[int], sizes: Mapping[int, int], variant: str) -> tuple[int, ...]:
    items = tuple(items)
    unknown = [i for i in items if i not in sizes]
    if unknown:
        allowed = ",".join(str(i) for i in sorted(sizes))
        raise ConfigError(f"items for {variant} must be drawn from {allowed}, got {unknown}")
    if 2 not in items:
        raise ConfigError(f"items must include 2 (position), got {list(items)}")
    return items


def _payload_size(items: Sequence[int], sizes: Mapping[int, int]) -> int:
    return sum(sizes[i] for i in items)


def _check_units(units: str) -> float:
    return unit_scale(units, ("in", "cm"))


# --------------------------------------------------------------------------- encoders


def _binary_items(
    items: Sequence[int],
    position: tuple[float, float, float],
    quaternion: Sequence[float],
    euler_deg: Sequence[float],
    timestamp_ms: int,
    frame_count: int,
) -> bytes:
    parts = []
    for item in items:
        if item == 0:
            parts.append(b" ")
        elif item == 1:
            parts.append(b"\r\n")
        elif item == 2:
            parts.append(_F3.pack(*position))
        elif item == 4:
            parts.append(_F3.pack(*euler_deg))
        elif item in (7, 11):
            parts.append(_F4.pack(*quaternion))
        elif item == 8:
            parts.append(_U32.pack(timestamp_ms % 2**32))
        elif item == 9:
            parts.append(_U32.pack(frame_count % 2**32))
    return b"".join(parts)


def encode_liberty(
    station: int,
    position_m: tuple[float, float, float],
    *,
    quaternion: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    euler_deg: Sequence[float] = (0.0, 0.0, 0.0),
    timestamp_ms: int = 0,
    frame_count: int = 0,
    items: Sequence[int] = DEFAULT_ITEMS["liberty"],
    units: str = "in",
    preamble: bytes = b"LY",
    command: bytes = b"C",
    error: int = 0,
) -> bytes:
    """Encode one Liberty/Patriot binary (``F1``) record.

    Parameters
    ----------
    station : int
        1-based station number.
    position_m : tuple of 3 floats
        Position in metres, sent as float32 in ``units`` (``in`` or ``cm``).
    quaternion, euler_deg, timestamp_ms, frame_count
        Values of the other items, when ``items`` lists them.
    items : sequence of int
        Output list (see the module docstring).
    preamble : bytes
        ``b"LY"`` (Liberty), ``b"PA"`` (Patriot), ...
    command : bytes
        Initiating command character (``b"C"`` continuous, ``b"P"`` single).
    error : int
        Error code byte (0 = none).

    Examples
    --------
    >>> rec = encode_liberty(1, (0.0254, 0.0, 0.0))
    >>> len(rec), rec[:3], rec[8:12] == struct.pack("<f", 1.0)
    (41, b'LY\\x01', True)
    """
    items = _layout(items, LIBERTY_ITEMS, "liberty")
    scale = _check_units(units)
    position = tuple(c / scale for c in position_m)
    payload = _binary_items(items, position, quaternion, euler_deg, timestamp_ms, frame_count)
    header = _LIBERTY_HEADER.pack(preamble, station, command[0], error, 0, len(payload))
    return header + payload


def _fastrak_prefix(station: int, status: bytes) -> bytes:
    """``'0'``, the station digit and the status byte that open every Fastrak record."""
    if not 1 <= station <= 9:
        raise ConfigError(f"station must be 1 to 9, got {station}")
    return b"0" + str(station).encode() + status[:1]


def encode_fastrak_binary(
    station: int,
    position_m: tuple[float, float, float],
    *,
    quaternion: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    euler_deg: Sequence[float] = (0.0, 0.0, 0.0),
    items: Sequence[int] = DEFAULT_ITEMS["fastrak"],
    units: str = "in",
    status: bytes = b" ",
) -> bytes:
    """Encode one Fastrak binary (``f``) record: ``'0'``, station digit, status, float32 items.

    Examples
    --------
    >>> rec = encode_fastrak_binary(2, (0.01, 0.02, 0.03), units="cm")
    >>> len(rec), rec[:3], rec[-1:]
    (32, b'02 ', b' ')
    """
    items = _layout(items, FASTRAK_BINARY_ITEMS, "fastrak")
    prefix = _fastrak_prefix(station, status)
    scale = _check_units(units)
    position = tuple(c / scale for c in position_m)
    return prefix + _binary_items(items, position, quaternion, euler_deg, 0, 0)


def format_fastrak_ascii(
    station: int,
    position_m: tuple[float, float, float],
    *,
    euler_deg: Sequence[float] = (0.0, 0.0, 0.0),
    items: Sequence[int] = DEFAULT_ITEMS["fastrak-ascii"],
    units: str = "in",
    status: bytes = b" ",
) -> bytes:
    """Encode one Fastrak ASCII (``F``) record with 7-character ``Sxxx.xx`` fields.

    Raises
    ------
    ValueError
        A value does not fit the field (beyond +-999.99 units).

    Examples
    --------
    >>> format_fastrak_ascii(1, (0.313436, -0.14224, 0.1778), euler_deg=(90.0, -1.5, 0.25))
    b'01   12.34  -5.60   7.00  90.00  -1.50   0.25\\r\\n'
    """
    items = _layout(items, FASTRAK_ASCII_ITEMS, "fastrak-ascii")
    parts = [_fastrak_prefix(station, status)]
    scale = _check_units(units)
    for item in items:
        if item == 0:
            parts.append(b" ")
        elif item == 1:
            parts.append(b"\r\n")
        else:
            values = [c / scale for c in position_m] if item == 2 else list(euler_deg)
            for v in values:
                text = f"{v:7.2f}"
                if len(text) != 7:
                    raise ValueError(f"value {v} does not fit the Fastrak 7-character field")
                parts.append(text.encode())
    return b"".join(parts)


def setup_commands(variant: str, units: str, items: Sequence[int], stations: int) -> list[bytes]:
    """Host commands that put the device in the mode the decoder expects.

    Binary or ASCII output, units, the output list and continuous mode; each
    Liberty command ends in CR, Fastrak's one-letter commands take none.

    Examples
    --------
    >>> setup_commands("liberty", "cm", (2, 7, 8, 0), 2)
    [b'F1\\r', b'U1\\r', b'O*,2,7,8,0\\r', b'C\\r']
    >>> setup_commands("fastrak", "in", (2, 11, 0), 2)
    [b'f', b'U', b'O1,2,11,0\\r', b'O2,2,11,0\\r', b'C']
    """
    olist = ",".join(str(i) for i in items).encode()
    if variant == "liberty":
        return [b"F1\r", b"U1\r" if units == "cm" else b"U0\r", b"O*," + olist + b"\r", b"C\r"]
    fmt = b"f" if variant == "fastrak" else b"F"
    unit = b"u" if units == "cm" else b"U"
    olists = [b"O%d," % s + olist + b"\r" for s in range(1, stations + 1)]
    return [fmt, unit, *olists, b"C"]


# --------------------------------------------------------------------------- pure record parsers


def _terminators_ok(frame: bytes | bytearray, start: int, items: Sequence[int], sizes) -> bool:
    off = start
    for item in items:
        if item == 0 and frame[off] != 0x20:
            return False
        if item == 1 and frame[off : off + 2] != b"\r\n":
            return False
        off += sizes[item]
    return True


def _binary_values(frame, start: int, items: Sequence[int], sizes, scale: float):
    position = orientation = stamp = None
    off = start
    for item in items:
        if item == 2:
            x, y, z = _F3.unpack_from(frame, off)
            position = (x * scale, y * scale, z * scale)
        elif item == 4:
            orientation = _F3.unpack_from(frame, off)
        elif item in (7, 11):
            orientation = _F4.unpack_from(frame, off)
        elif item == 8:
            (stamp,) = _U32.unpack_from(frame, off)
        off += sizes[item]
    return position, orientation, stamp


def parse_liberty(
    frame: bytes | bytearray,
    *,
    items: Sequence[int] = DEFAULT_ITEMS["liberty"],
    units: str = "in",
    stations: int = 16,
    max_abs_m: float = 20.0,
) -> PolhemusRecord:
    """Decode one complete Liberty/Patriot binary record.

    Raises
    ------
    RecordError
        ``bad_length``, ``bad_station``, ``bad_terminator``, ``non_finite``, ``out_of_range``.
        A record with its error byte set decodes normally (``error`` is non-zero).
    """
    rec = _liberty_record(frame, items, units, stations)
    check_position(rec.position_m, max_abs_m)
    return rec


def _liberty_record(
    frame: bytes | bytearray, items: Sequence[int], units: str, stations: int
) -> PolhemusRecord:
    """:func:`parse_liberty` without the value checks: the framing checks only."""
    size = _payload_size(items, LIBERTY_ITEMS)
    if len(frame) < 8:
        raise RecordError("bad_length", f"{len(frame)} bytes")
    _pre, station, _cmd, error, _res, count = _LIBERTY_HEADER.unpack_from(frame, 0)
    if not 1 <= station <= stations:
        raise RecordError("bad_station", str(station))
    if count != size or len(frame) != 8 + size:
        raise RecordError("bad_length", f"payload {count}, expected {size}")
    if not _terminators_ok(frame, 8, items, LIBERTY_ITEMS):
        raise RecordError("bad_terminator")
    position, orientation, stamp = _binary_values(
        frame, 8, items, LIBERTY_ITEMS, _check_units(units)
    )
    return PolhemusRecord(station, position, orientation, stamp, 0 if error == 0x20 else error)


def _fastrak_header(record: bytes | bytearray, stations: int) -> tuple[int, int]:
    """Check the ``'0'``, station digit and status byte of a Fastrak record.

    Returns the station and the error code (0 for the status ``' '``); raises
    :class:`RecordError` (``bad_station``, ``bad_status``).
    """
    if record[0] != 0x30 or not 1 <= record[1] - 0x30 <= stations:
        raise RecordError("bad_station", repr(bytes(record[:2])))
    status = record[2]
    if status != 0x20 and not (0x41 <= status <= 0x5A or 0x61 <= status <= 0x7A):
        raise RecordError("bad_status", repr(status))
    return record[1] - 0x30, 0 if status == 0x20 else status


def parse_fastrak_binary(
    frame: bytes | bytearray,
    *,
    items: Sequence[int] = DEFAULT_ITEMS["fastrak"],
    units: str = "in",
    stations: int = 4,
    max_abs_m: float = 20.0,
) -> PolhemusRecord:
    """Decode one complete Fastrak binary record (see :func:`parse_liberty` for the checks)."""
    rec = _fastrak_binary_record(frame, items, units, stations)
    check_position(rec.position_m, max_abs_m)
    return rec


def _fastrak_binary_record(
    frame: bytes | bytearray, items: Sequence[int], units: str, stations: int
) -> PolhemusRecord:
    """:func:`parse_fastrak_binary` without the value checks: the framing checks only."""
    size = 3 + _payload_size(items, FASTRAK_BINARY_ITEMS)
    if len(frame) != size:
        raise RecordError("bad_length", f"{len(frame)} bytes, expected {size}")
    station, status = _fastrak_header(frame, stations)
    if not _terminators_ok(frame, 3, items, FASTRAK_BINARY_ITEMS):
        raise RecordError("bad_terminator")
    position, orientation, _ = _binary_values(
        frame, 3, items, FASTRAK_BINARY_ITEMS, _check_units(units)
    )
    return PolhemusRecord(station, position, orientation, None, status)


def parse_fastrak_ascii(
    line: bytes,
    *,
    items: Sequence[int] = DEFAULT_ITEMS["fastrak-ascii"],
    units: str = "in",
    stations: int = 4,
    max_abs_m: float = 20.0,
) -> PolhemusRecord:
    """Decode one Fastrak ASCII record (the line without its CRLF).

    Each field is read by :func:`adapters.framing.record_float` (``12_4`` is
    ``not_numeric``, not 124).

    Examples
    --------
    >>> r = parse_fastrak_ascii(b"01   12.34  -5.60   7.00  90.00  -1.50   0.25")
    >>> r.station, [round(c, 6) for c in r.position_m], r.orientation
    (1, [0.313436, -0.14224, 0.1778], (90.0, -1.5, 0.25))
    """
    rec = _fastrak_ascii_record(line, items, units, stations)
    check_position(rec.position_m, max_abs_m)
    return rec


def _fastrak_ascii_record(
    line: bytes, items: Sequence[int], units: str, stations: int
) -> PolhemusRecord:
    """:func:`parse_fastrak_ascii` without the value checks: the framing checks only."""
    size = 3 + _payload_size(items, FASTRAK_ASCII_ITEMS) - 2  # CRLF stripped
    if len(line) != size:
        raise RecordError("bad_length", f"{len(line)} characters, expected {size}")
    station, status = _fastrak_header(line, stations)
    scale = _check_units(units)
    position = orientation = None
    off = 3
    for item in items:
        if item in (2, 4):
            try:
                values = tuple(record_float(line[off + 7 * k : off + 7 * k + 7]) for k in range(3))
            except RecordError:
                raise RecordError("not_numeric", repr(line[off : off + 21])) from None
            if item == 2:
                position = (values[0] * scale, values[1] * scale, values[2] * scale)
            else:
                orientation = values
        elif item == 0 and line[off] != 0x20:
            raise RecordError("bad_terminator")
        off += FASTRAK_ASCII_ITEMS[item]
    return PolhemusRecord(station, position, orientation, None, status)


# --------------------------------------------------------------------------- stream decoders


class PolhemusDecoder:
    """Stateful decoder of a Polhemus byte stream (any variant; see the module docstring).

    Parameters
    ----------
    variant : {"liberty", "fastrak", "fastrak-ascii"}
        Record format.
    units : {"in", "cm"}
        Unit the device sends positions in.
    items : sequence of int, optional
        The device's output list; default per variant.
    stations : int, optional
        Highest station number in use (default 16 for Liberty, 4 for Fastrak).
    setup : bool
        Send :func:`setup_commands` after every (re)open.
    max_abs_m : float
        Largest plausible absolute coordinate in metres.
    tracker : str, optional
        A name for this device: its stations become trackers ``NAME:STATION``
        (default: the station number alone), so two units in one run stay apart.
    """

    OPTIONS = ("variant", "units", "items", "stations", "setup", "max_abs_m", "tracker")

    def __init__(
        self,
        variant: str = "liberty",
        units: str = "in",
        items: Sequence[int] | None = None,
        stations: int | None = None,
        setup: bool = False,
        max_abs_m: float = 20.0,
        tracker: str | None = None,
    ) -> None:
        if variant not in VARIANTS:
            raise ConfigError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
        self.variant = variant
        self.units = units
        self.scale = _check_units(units)
        sizes = {
            "liberty": LIBERTY_ITEMS,
            "fastrak": FASTRAK_BINARY_ITEMS,
            "fastrak-ascii": FASTRAK_ASCII_ITEMS,
        }[variant]
        self.items = _layout(DEFAULT_ITEMS[variant] if items is None else items, sizes, variant)
        self.stations = DEFAULT_STATIONS[variant] if stations is None else stations
        limit = 255 if variant == "liberty" else 9
        if not 1 <= self.stations <= limit:
            raise ConfigError(f"stations must be 1 to {limit} for {variant}, got {self.stations}")
        if variant == "fastrak-ascii" and (self.items[-1] != 1 or 1 in self.items[:-1]):
            raise ConfigError(
                f"items for fastrak-ascii must end with 1 (CRLF), got {list(self.items)}"
            )
        self.setup = setup
        self.max_abs_m = max_abs_m
        self.tracker = None if tracker is None else check_tracker_name(tracker)
        self._sizes = sizes
        self._payload = _payload_size(self.items, sizes)
        self._buf = bytearray()
        self._region = RegionCounter()
        self._times = TimeGate(restart_after=CLOCK_RESTART_S, jump_after=CLOCK_JUMP_S)
        # station -> (last raw ms, wraps, host time of that record)
        self._stamp_wrap: dict[int, tuple[int, int, float]] = {}
        if variant == "liberty":
            self._start = re.compile(b"|".join(PREAMBLES))
            self._frame_len = 8 + self._payload
        elif variant == "fastrak":
            self._start = re.compile(b"0[1-%d]" % self.stations)
            self._frame_len = 3 + self._payload
        else:
            self._frame_len = 3 + self._payload
            self._lines = LineFramer(2 * self._frame_len)

    @classmethod
    def from_options(cls, options: Mapping[str, str]) -> PolhemusDecoder:
        """Build from URL query options (strings)."""
        kw: dict = {}
        for key in ("variant", "units"):
            if key in options:
                kw[key] = options[key]
        if "items" in options:
            try:
                kw["items"] = tuple(int(i) for i in options["items"].split(","))
            except ValueError:
                raise ConfigError(
                    f"items must be a comma-separated list of integers, got {options['items']!r}"
                ) from None
        if "stations" in options:
            kw["stations"] = parse_int("stations", options["stations"], minimum=1)
        if "setup" in options:
            kw["setup"] = parse_bool("setup", options["setup"])
        if "max_abs_m" in options:
            kw["max_abs_m"] = parse_float("max_abs_m", options["max_abs_m"], positive=True)
        if "tracker" in options:
            kw["tracker"] = options["tracker"]
        return cls(**kw)

    def setup_commands(self) -> list[bytes]:
        """The set-up commands when ``setup`` is on, else nothing."""
        if not self.setup:
            return []
        return setup_commands(self.variant, self.units, self.items, self.stations)

    # -- decoding

    def _parse(self, frame) -> PolhemusRecord:
        """The framing checks of one record (the values are checked in :meth:`_emit`)."""
        if self.variant == "liberty":
            return _liberty_record(frame, self.items, self.units, self.stations)
        if self.variant == "fastrak":
            return _fastrak_binary_record(frame, self.items, self.units, self.stations)
        return _fastrak_ascii_record(frame, self.items, self.units, self.stations)

    def _emit(self, rec: PolhemusRecord, t_read: float, out: Decoded) -> None:
        """Check one well-framed record's values and time; a sample, or one rejection."""
        tracker = str(rec.station) if self.tracker is None else f"{self.tracker}:{rec.station}"
        try:
            check_position(rec.position_m, self.max_abs_m)
            if rec.error:
                raise RecordError("device_error", repr(rec.error))
            if rec.timestamp_ms is None:
                t = self._times.host(tracker, t_read)
            else:
                last, wraps, t_last = self._stamp_wrap.get(
                    rec.station, (rec.timestamp_ms, 0, t_read)
                )
                # a wrap steps forward about as far as the host clock went; a device reset
                # (also from above 2**31 ms, 24.8 days up) steps back, for the gate to re-base
                step = (rec.timestamp_ms + 2**32 - last) / 1000.0
                if rec.timestamp_ms < last and step <= t_read - t_last + CLOCK_JUMP_S:
                    wraps += 1
                stamp = (rec.timestamp_ms + wraps * 2**32) / 1000.0
                t = self._times.device(tracker, stamp, t_host=t_read)
                # only a time taken is the base of the next wrap test: a corrupted one
                # (F1 records carry no checksum) made the next good one look like a wrap
                self._stamp_wrap[rec.station] = (rec.timestamp_ms, wraps, t_read)
        except RecordError as rej:
            out.rejects.append(rej.reason)
            return
        out.samples.append(Sample(t, rec.position_m, tracker))

    def feed(self, data: bytes, t_read: float) -> Decoded:
        """Consume bytes; return the samples completed and the rejections."""
        if self.variant == "fastrak-ascii":
            return self._feed_lines(data, t_read)
        out = Decoded()
        self._buf += data
        scan_frames(
            self._buf,
            self._region,
            self._start,
            self._frame_length,
            self._parse,
            lambda rec: self._emit(rec, t_read, out),
            out.rejects,
            marker_len=2,
        )
        return out

    def _frame_length(self, pos: int, n: int) -> int | str:
        """The fixed record length, or why a Liberty/Patriot header at ``pos`` is impossible."""
        buf = self._buf
        if self.variant == "liberty" and n - pos >= 8:
            station, count = buf[pos + 2], buf[pos + 6] | (buf[pos + 7] << 8)
            if not 1 <= station <= self.stations:
                return "bad_station"
            if count != self._payload:
                return "bad_length"
        return self._frame_len

    def _feed_lines(self, data: bytes, t_read: float) -> Decoded:
        lines, rejects = self._lines.push(data)
        out = Decoded(rejects=rejects)
        want = self._frame_len - 2
        for line in lines:
            if not line.strip():
                continue
            longer = len(line) > want  # resynchronise: a record is the line's tail
            try:
                rec = self._parse(line[-want:] if longer else line)
            except RecordError as rej:
                # a line longer than a record with none at its end is one bad line
                out.rejects.append("bad_length" if longer else rej.reason)
                continue
            if longer:
                out.rejects.append("garbage")  # what came before it (a record cut short)
            self._emit(rec, t_read, out)
        return out

    def flush(self, t_read: float) -> Decoded:
        """Drop a half-received record (after a disconnect) and restart the time gate.

        Records have a fixed length, so a complete record is never stuck behind
        a false start: nothing decodable can be pending here.  The device may be
        reset before the next stream (:meth:`adapters.framing.TimeGate.restart`).
        """
        self._times.restart()
        self._stamp_wrap.clear()  # a new connection: its counter is no wrap of the last one
        if self.variant == "fastrak-ascii":
            return Decoded(rejects=self._lines.reset())
        partial = bool(self._buf) and self._start.match(self._buf) is not None
        skipped = bool(self._buf) and not partial
        if skipped:
            self._region.skipped()
        self._buf.clear()
        return Decoded(rejects=self._region.flush(partial))
