"""Shared pieces of the serial decoders: results, line reassembly, time and value gates.

Every serial protocol in :mod:`adapters` is a *decoder*: a pure object (no
I/O, no clock reads) that is fed raw bytes as they arrive and returns the
samples it completed plus one rejection reason per unusable record.  The
same decoder runs behind :class:`adapters.serialport.SerialSource`, in
tests fed by hand, and in benchmarks.

Accounting rules, the same for every protocol:

* a line protocol (CSV, NMEA, Fastrak ASCII) rejects each bad line once,
  under the reason of its first failed check;
* a binary protocol (Liberty/Patriot, Fastrak binary, MAVLink) resynchronises
  byte by byte after a candidate record fails a *framing* check (start marker,
  header, length, terminators, checksum/CRC); each run of such unusable bytes
  between two well-framed records counts as *one* rejected record, under the
  reason of the first failed check in it (``"garbage"`` when nothing
  record-like was found there);
* a well-framed record is a record: it is consumed whole, and when its values
  fail a check (``non_finite``, ``out_of_range``, ``device_error``, a time
  check, ...) it is rejected on its own, so that ``n`` bad records in a row
  count ``n`` times;
* :meth:`Decoder.flush` (called on a disconnect or at the end of a capture)
  decodes what can still be decoded, drops a half-received record and reports
  it as ``"truncated"``, and leaves the decoder ready for a fresh stream,
  :class:`TimeGate` included (the device may have been reset meanwhile: see
  :meth:`TimeGate.restart`).

Only this module's standard-library imports are needed: no extra.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

from mlsstream.errors import ConfigError, FrameError
from mlsstream.sample import Sample

R = TypeVar("R")


class RecordError(FrameError):
    """A record failed a check; ``reason`` is the short snake_case word that is counted.

    Parameters
    ----------
    reason : str
        Counter key, e.g. ``"bad_checksum"``.
    detail : str, optional
        Human-readable context (the value that failed).
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass
class Decoded:
    """What one :meth:`Decoder.feed` call produced.

    Attributes
    ----------
    samples : list of Sample
        Completed samples, in arrival order.
    rejects : list of str
        One reason per rejected record, in arrival order.
    """

    samples: list[Sample] = field(default_factory=list)
    rejects: list[str] = field(default_factory=list)

    def extend(self, other: Decoded) -> None:
        """Append another result to this one."""
        self.samples.extend(other.samples)
        self.rejects.extend(other.rejects)


class Decoder(Protocol):
    """A protocol decoder: bytes in, samples and rejection reasons out."""

    def feed(self, data: bytes, t_read: float) -> Decoded:
        """Consume ``data``, which arrived at host time ``t_read`` (seconds, monotonic)."""
        ...

    def flush(self, t_read: float) -> Decoded:
        """End of a byte stream: finish what can be finished, drop the rest, start afresh."""
        ...

    def setup_commands(self) -> list[bytes]:
        """Bytes to send to the device after each (re)open; usually empty."""
        ...


def decode_all(decoder: Decoder, chunks: Iterable[bytes], t_read: float = 0.0) -> Decoded:
    """Feed every chunk to ``decoder`` and then flush it; return everything it produced.

    A convenience for tests, benchmarks and offline decoding of captures.

    Parameters
    ----------
    decoder : Decoder
        Any protocol decoder.
    chunks : iterable of bytes
        The byte stream, split anywhere.
    t_read : float
        Host time stamped on chunks (used only by samples without a device time).
    """
    out = Decoded()
    for chunk in chunks:
        out.extend(decoder.feed(chunk, t_read))
    out.extend(decoder.flush(t_read))
    return out


class LineFramer:
    """Reassemble ``\\n``-terminated lines from arbitrary chunks.

    Parameters
    ----------
    max_length : int
        Longest acceptable line in bytes, terminator excluded.  A longer line
        is rejected once as ``"line_too_long"`` and skipped up to its ``\\n``,
        without ever buffering more than ``max_length`` bytes.

    Examples
    --------
    >>> f = LineFramer(16)
    >>> f.push(b"0.1,1,2,")
    ([], [])
    >>> f.push(b"3\\r\\nabc")
    ([b'0.1,1,2,3'], [])
    """

    def __init__(self, max_length: int) -> None:
        if max_length < 1:
            raise ConfigError(f"max_length must be at least 1, got {max_length}")
        self.max_length = max_length
        self._buf = bytearray()
        self._skipping = False

    def push(self, data: bytes) -> tuple[list[bytes], list[str]]:
        """Add ``data``; return the complete lines (without ``\\r\\n``) and rejections."""
        lines: list[bytes] = []
        rejects: list[str] = []
        start = 0
        n = len(data)
        while start < n:
            end = data.find(b"\n", start)
            if end < 0:
                if not self._skipping:
                    self._buf += data[start:]
                    if len(self._buf) > self.max_length + 1:  # +1: a pending '\r'
                        rejects.append("line_too_long")
                        self._buf.clear()
                        self._skipping = True
                break
            if self._skipping:
                self._skipping = False
            else:
                self._buf += data[start:end]
                line = bytes(self._buf).rstrip(b"\r")
                self._buf.clear()
                if len(line) > self.max_length:
                    rejects.append("line_too_long")
                else:
                    lines.append(line)
            start = end + 1
        return lines, rejects

    def reset(self) -> list[str]:
        """Drop a partial line; return ``["truncated"]`` when there was one."""
        had = bool(self._buf.strip())
        self._buf.clear()
        self._skipping = False
        return ["truncated"] if had else []


#: Seconds a device clock must jump back, confirmed by the next sample, to count as restarted
#: within one connection (see :class:`TimeGate`).
CLOCK_RESTART_S = 1.0
#: Seconds a device time may run ahead of the host time since the last sample before it is
#: taken for a corrupted time (unless the next one follows it; see :class:`TimeGate`).  A
#: read holds at most a few hundred milliseconds of samples.
CLOCK_JUMP_S = 1.0


class TimeGate:
    """Keep each tracker's output times strictly increasing, across device-clock restarts.

    Device times map to output times through a per-tracker offset, zero until the
    device's clock restarts (so normally the output time *is* the device time).  A
    device time that does not increase is rejected (``"non_increasing_time"``) unless
    the clock restarted:

    * after :meth:`restart` (a new connection: the device may have been reset, as
      Arduino-class boards are when the port opens), the first non-increasing time of
      each tracker starts a new clock segment at once if a clock started at the reset
      could show it: no later than the host time since the tracker's last sample (1 %
      and 10 ms allowed for the device's clock rate), or always when host times are not
      given.  A later one (a Unix-time clock, or one that ran on for longer than the
      device was away) is a line the device or its adapter sent again: rejected, since
      a re-basing would shift every later time by the time the device was away;
    * within a connection (``restart_after`` set), a time more than ``restart_after``
      seconds behind the last one is a candidate restart: it is rejected, and when the
      tracker's next time is again that far behind but later than the candidate (the
      new clock runs on), that next sample starts the new segment.  A single stray
      time never re-bases the stream; a reboot costs one sample.

    A tracker's first device time after host-timed samples (a CSV device that sends
    ``,x,y,z`` until its clock runs) starts a clock segment too.

    A new segment is re-based so that its first sample follows the last output time
    by the elapsed *host* time between the two samples (``t_host``, the host clock
    being the one clock spanning both segments), or, when host times are not given,
    by the new device time itself (a restarted clock counts from its restart, which
    came after the last sample); at least by the smallest float step.  The output
    therefore stays strictly increasing, and a reboot shows up as a gap of about its
    real length (a smoother starts a new segment there).  Each re-basing counts one
    in :attr:`restarts`.

    With ``jump_after`` set and host times given, a device time that runs ahead of the
    last one by more than ``jump_after`` seconds beyond the host time since (1 % allowed)
    is rejected as ``time_jump``, unless the tracker's next time follows it (the clock
    was set forward): a corrupted time, which a record without a checksum may carry,
    would otherwise be accepted and hold back every later time as non-increasing.

    Host timestamps (several samples stamped by one read) are nudged forward by the
    smallest float step instead, since the order is known to be right.

    Parameters
    ----------
    restart_after : float or None
        Seconds; None (default): within a connection, time going back is always rejected.
    jump_after : float or None
        Seconds; None (default): a time ahead is always taken.
    absolute : bool
        The device clock is absolute (GNSS UTC): it never restarts, so :meth:`restart`
        changes nothing and a time going back is always rejected (a fix sent again
        after a reconnection must not shift the times after it).

    Attributes
    ----------
    restarts : int
        Device-clock restarts re-based so far (all trackers).

    Examples
    --------
    >>> gate = TimeGate(restart_after=1.0)
    >>> [gate.device("1", t, t_host=h) for t, h in [(599.9, 10.0), (600.0, 10.1)]]
    [599.9, 600.0]
    >>> gate.device("1", 2.0, t_host=15.0)  # the autopilot rebooted: a candidate
    Traceback (most recent call last):
    ...
    adapters.framing.RecordError: non_increasing_time: 2.0 after 600.0
    >>> round(gate.device("1", 2.1, t_host=15.1), 6), gate.restarts  # 5 s after 600.0
    (605.0, 1)
    """

    def __init__(
        self,
        restart_after: float | None = None,
        *,
        absolute: bool = False,
        jump_after: float | None = None,
    ) -> None:
        for name, value in (("restart_after", restart_after), ("jump_after", jump_after)):
            if value is not None and not value > 0:
                raise ConfigError(
                    f"{name} must be a positive number of seconds or None, got {value}"
                )
        if absolute and restart_after is not None:
            raise ConfigError("an absolute clock never restarts: restart_after must be None")
        self.restart_after = restart_after
        self.jump_after = jump_after
        self.absolute = absolute
        self.restarts = 0
        self._last: dict[str, float] = {}  # output time of the last sample
        self._device: dict[str, float] = {}  # device time of the last accepted sample
        self._host: dict[str, float] = {}  # host time of the last accepted device sample
        self._offset: dict[str, float] = {}  # output time - device time
        self._candidate: dict[str, float] = {}  # device time of a rejected candidate restart
        self._jump: dict[str, tuple[float, float]] = {}  # a rejected jump ahead: device, host
        self._fresh: set[str] = set()  # trackers not seen yet on this connection

    def restart(self) -> None:
        """A new connection begins: the next non-increasing device time of each tracker starts a new segment.

        A clock that simply ran on across the reconnection is not re-based, and an
        ``absolute`` one never is.
        """
        if self.absolute:
            return
        self._fresh = set(self._last)
        self._candidate.clear()

    def device(self, tracker: str, t: float, t_host: float | None = None) -> float:
        """Return the output time of device time ``t``; raise :class:`RecordError` when rejected.

        Parameters
        ----------
        tracker : str
            Tracker id (each has its own clock).
        t : float
            Device time, seconds.
        t_host : float, optional
            Host time the sample was read at, seconds (used only to re-base a restart).
        """
        if not math.isfinite(t):
            raise RecordError("non_finite", f"time {t}")
        if self.jump_after is not None and t_host is not None:
            self._check_jump(tracker, t, t_host)
        last = self._last.get(tracker)
        out = t + self._offset.get(tracker, 0.0)
        if last is not None and out <= last:
            if not self._restarted(tracker, t, t_host):
                raise RecordError(
                    "non_increasing_time", f"{t} after {self._device.get(tracker, last)}"
                )
            out = self._rebase(tracker, t, t_host, last)
        self._fresh.discard(tracker)
        self._candidate.pop(tracker, None)
        self._last[tracker] = out
        self._device[tracker] = t
        if t_host is None:
            self._host.pop(tracker, None)
        else:
            self._host[tracker] = t_host
        return out

    def _check_jump(self, tracker: str, t: float, t_host: float) -> None:
        """Raise ``time_jump`` for a device time far ahead of the host time since the
        tracker's last one, unless it follows a rejected one (the clock was set forward)."""
        assert self.jump_after is not None
        last, host = self._device.get(tracker), self._host.get(tracker)
        if last is None or host is None or t - last <= 1.01 * (t_host - host) + self.jump_after:
            self._jump.pop(tracker, None)
            return
        before = self._jump.get(tracker)
        self._jump[tracker] = (t, t_host)
        if before is not None and 0.0 < t - before[0] <= 1.01 * (t_host - before[1]) + self.jump_after:
            self._jump.pop(tracker, None)
            return
        raise RecordError("time_jump", f"{t} after {last} ({t_host - host:.3g} s later)")

    def last_device(self, tracker: str) -> float | None:
        """The device time of the tracker's last accepted sample (None: none yet)."""
        return self._device.get(tracker)

    def _restarted(self, tracker: str, t: float, t_host: float | None) -> bool:
        """Whether the non-increasing device time ``t`` starts a new clock segment."""
        if tracker not in self._device:  # host times until now: the device's clock starts
            return True
        if tracker in self._fresh:
            host = self._host.get(tracker)
            if t_host is None or host is None:
                return True
            return t <= 1.01 * (t_host - host) + 0.01  # a clock started since the last sample
        last = self._device.get(tracker)
        if self.restart_after is None or last is None or last - t <= self.restart_after:
            self._candidate.pop(tracker, None)  # the old clock is still running
            return False
        candidate = self._candidate.get(tracker)
        if candidate is not None and candidate < t:
            return True
        self._candidate[tracker] = t
        return False

    def _rebase(self, tracker: str, t: float, t_host: float | None, last: float) -> float:
        host = self._host.get(tracker)
        gap = t_host - host if t_host is not None and host is not None else t
        out = last + max(gap, 0.0)
        self._offset[tracker] = out - t
        self.restarts += 1
        return out if out > last else math.nextafter(last, math.inf)

    def host(self, tracker: str, t: float) -> float:
        """Return ``t``, or the next float after the tracker's last time when not larger."""
        last = self._last.get(tracker)
        if last is not None and t <= last:
            t = math.nextafter(last, math.inf)
        self._last[tracker] = t
        return t


def time_gates(decoder: object) -> list[TimeGate]:
    """The :class:`TimeGate` objects a decoder holds as attributes.

    Lets a source restart and count the gates of any decoder (see
    :class:`adapters.serialport.SerialSource`), including one whose :meth:`Decoder.flush`
    does not restart its gate itself.
    """
    return [v for v in getattr(decoder, "__dict__", {}).values() if isinstance(v, TimeGate)]


def check_position(position: tuple[float, float, float], max_abs_m: float) -> None:
    """Raise :class:`RecordError` unless all coordinates are finite and within ``max_abs_m``.

    Parameters
    ----------
    position : tuple of 3 floats
        Metres.
    max_abs_m : float
        Largest plausible absolute coordinate in metres.
    """
    x, y, z = position
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise RecordError("non_finite", str(position))
    if abs(x) > max_abs_m or abs(y) > max_abs_m or abs(z) > max_abs_m:
        raise RecordError("out_of_range", f"{position} beyond {max_abs_m} m")


class RegionCounter:
    """Bookkeeping of the binary-framer accounting rule (see the module docstring).

    Call :meth:`skipped` when bytes are thrown away, :meth:`failed` when a
    candidate record fails a framing check, and :meth:`good` before a well-framed
    record (whatever its values); each returns the rejection reasons to report at
    that point.
    """

    def __init__(self) -> None:
        self._garbage = False
        self._reason: str | None = None

    def skipped(self) -> None:
        """Some bytes were discarded while hunting for a record start."""
        if self._reason is None:
            self._garbage = True

    def failed(self, reason: str) -> list[str]:
        """A candidate failed; the first failure of a bad region is reported."""
        if self._reason is not None:
            return []
        self._reason = reason
        self._garbage = False
        return [reason]

    def good(self) -> list[str]:
        """A well-framed record starts here: close the bad region, if any."""
        out = ["garbage"] if self._garbage else []
        self._garbage = False
        self._reason = None
        return out

    def flush(self, partial: bool) -> list[str]:
        """End of stream (or disconnect), with or without a half-received record pending."""
        if self._reason is not None:
            out: list[str] = []
        elif partial:
            out = ["truncated"]
        elif self._garbage:
            out = ["garbage"]
        else:
            out = []
        self._garbage = False
        self._reason = None
        return out


def scan_frames(
    buf: bytearray,
    region: RegionCounter,
    start: re.Pattern[bytes],
    frame_length: Callable[[int, int], int | str | None],
    decode: Callable[[bytearray], R],
    emit: Callable[[R], object],
    rejects: list[str],
    *,
    marker_len: int = 1,
    final: bool = False,
) -> None:
    """Cut the binary frames out of ``buf``, resynchronising byte by byte (the accounting rule).

    The scan every binary decoder shares: find a start marker, ask ``frame_length`` about
    the candidate there, ``decode`` it once complete, and after any failed framing check
    resume one byte later; :class:`RegionCounter` turns the failures into rejections (one
    per run of unusable bytes).  Consumed bytes
    are removed from ``buf``; an incomplete candidate (and a start marker that may be cut
    off at the end) stays for the next call.

    Parameters
    ----------
    buf : bytearray
        The decoder's buffer, with the new bytes already appended; modified in place.
    region : RegionCounter
        The decoder's bad-region bookkeeping.
    start : re.Pattern of bytes
        Matches a start marker.
    frame_length : callable
        ``frame_length(pos, n)``: the length in bytes of the candidate at ``buf[pos]``
        (``n == len(buf)``), a rejection reason when its header is impossible, or None
        when more bytes are needed to tell.
    decode : callable
        Turns a complete frame (``buf[pos:pos + length]``) into a record; raises
        :class:`RecordError` when the frame fails a *framing* check (the scan then
        resumes one byte later).  Value checks do not belong here: a record whose
        framing is valid is consumed whole, and ``emit`` rejects it on its own.
    emit : callable
        Called with each decoded record, in stream order; appends its rejection
        reason to ``rejects`` when the record's values fail a check.
    rejects : list of str
        Where the rejection reasons go (usually ``Decoded.rejects``; ``emit`` may add its
        own in between).
    marker_len : int
        Length of the start marker in bytes: up to ``marker_len - 1`` trailing bytes are
        kept when no marker is found.
    final : bool
        End of stream: a candidate still lacking bytes is given up (``"truncated"``) and
        the bytes behind it are searched too.

    Examples
    --------
    >>> import re
    >>> buf, rejects, records = bytearray(b"xx<ab><c"), [], []
    >>> scan_frames(buf, RegionCounter(), re.compile(b"<"), lambda pos, n: 4, bytes,
    ...             records.append, rejects)
    >>> records, rejects, bytes(buf)
    ([b'<ab>'], ['garbage'], b'<c')
    """
    pos, n = 0, len(buf)
    while True:
        m = start.search(buf, pos)
        if m is None:
            keep = max(pos, n - (marker_len - 1))  # the tail may be part of a start marker
            if keep > pos:
                region.skipped()
            pos = keep
            break
        if m.start() > pos:
            region.skipped()
        pos = m.start()
        length = frame_length(pos, n)
        if isinstance(length, str):
            rejects += region.failed(length)
            pos += 1
            continue
        if length is None or n - pos < length:
            if not final:
                break  # wait for the rest
            rejects += region.failed("truncated")
            pos += 1
            continue
        try:
            record = decode(buf[pos : pos + length])
        except RecordError as rej:
            rejects += region.failed(rej.reason)
            pos += 1
            continue
        rejects += region.good()
        pos += length
        emit(record)
    del buf[:pos]


UNITS_TO_M: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}


def unit_scale(units: str, allowed: Iterable[str] = UNITS_TO_M) -> float:
    """Metres per unit for ``units``; ConfigError naming the choices otherwise.

    Examples
    --------
    >>> unit_scale("in")
    0.0254
    """
    allowed = tuple(allowed)
    if units not in allowed:
        raise ConfigError(f"units must be one of {', '.join(allowed)}, got {units!r}")
    return UNITS_TO_M[units]


def parse_bool(name: str, value: str | bool) -> bool:
    """Parse a URL option as a boolean (``1/0, true/false, yes/no, on/off``)."""
    if isinstance(value, bool):
        return value
    v = value.strip().lower()
    if v in ("1", "true", "yes", "on", ""):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"{name} must be a boolean (true/false, 1/0), got {value!r}")


def record_float(text: str | bytes) -> float:
    """A number field of a record: Python float syntax without ``_`` digit separators.

    ``float()`` accepts ``"12_4"`` as 124; no device means that, so such a field is
    ``not_numeric``, as in the CSV contract.  ``nan``/``inf`` are returned (the value
    checks reject them as ``non_finite``).

    Raises
    ------
    RecordError
        ``not_numeric``.

    Examples
    --------
    >>> record_float(b"  12.34")
    12.34
    >>> record_float(b"   12_4")
    Traceback (most recent call last):
    ...
    adapters.framing.RecordError: not_numeric: b'   12_4'
    """
    underscore = b"_" if isinstance(text, bytes) else "_"
    try:
        if underscore in text:
            raise ValueError(text)
        return float(text)
    except ValueError:
        raise RecordError("not_numeric", repr(text)) from None


def parse_float(name: str, value: str | float, *, positive: bool = False) -> float:
    """Parse a URL option as a finite float (positive when asked)."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(f) or (positive and f <= 0):
        rule = "a positive finite number" if positive else "a finite number"
        raise ConfigError(f"{name} must be {rule}, got {value!r}")
    return f


def parse_int(name: str, value: str | int, *, minimum: int | None = None) -> int:
    """Parse a URL option as an int (at least ``minimum`` when given)."""
    try:
        i = int(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an integer, got {value!r}") from None
    if minimum is not None and i < minimum:
        raise ConfigError(f"{name} must be at least {minimum}, got {value!r}")
    return i
