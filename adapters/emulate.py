"""Device emulation: serve a recording as a live serial device on a pty, or as CAN frames on a bus.

Targets (``mlsstream emulate RECORDING --as TARGET``)
    ``serial:csv?units=m&checksum=0&precision=6``
        CSV lines ``t,x,y,z[,id]`` (:func:`adapters.csvlines.format_line`); the id
        field is written for trackers other than ``"0"``.  Read back with
        ``serial:PTY?protocol=csv`` (same ``units``).
    ``serial:nmea?origin=LAT,LON,H``
        GGA sentences (:func:`adapters.nmea.format_gga`): positions are east-north-up
        metres about ``origin`` (degrees, degrees, metres; default 48,11,500), time
        of day is ``t`` modulo 86400 s, in 10 ms steps.  So at most 100 fixes a
        second are sent: of the samples that fall in one step, the first is sent and
        the others are dropped (:func:`distinct_gga_times`; counted in
        :attr:`EmulationStats.dropped_times`), since a reader would reject a repeated
        time.  Dropping keeps each sent fix a recorded one.  One tracker only.
    ``serial:polhemus?units=in``
        Liberty ``F1`` binary records (:func:`adapters.polhemus.encode_liberty`);
        trackers become stations 1, 2, ... in order of first appearance.
    ``serial:mavlink?message=mocap|local&enu=1``
        MAVLink 2 ``ATT_POS_MOCAP`` (time in microseconds, default) or
        ``LOCAL_POSITION_NED`` (milliseconds, modulo 2**32 as a ``time_boot_ms``
        wraps: a recording stamped with Unix times is sent modulo 49.7 days) frames
        (:class:`adapters.mavlink.MavlinkEncoder`); ``enu=1`` (default) takes
        the recording as east-north-up and sends NED, so a reader with
        ``enu=1`` gets the recording's frame back.  Trackers become systems 1, 2, ...
    ``can:slcan?map=MAP.toml&dbc=F.dbc``
        An SLCAN (Lawicel) USB-CAN adapter on a pseudo-terminal
        (:class:`SlcanDevice`): read it with ``can:slcan/PTY?...`` from any
        process.  SLCAN frames carry no timestamp, so readers stamp them on
        arrival; map a device timestamp signal to keep the recorded times.
    ``can:INTERFACE/CHANNEL?map=MAP.toml&dbc=F.dbc`` or ``...?raw=int16mm|float32&id=0x310``
        Frames made by :func:`adapters.canmap.encode_sample` with the same mapping
        the CAN source reads (:mod:`adapters.canbus`), sent with ``bus.send``.
        Frames carry the recorded time as their timestamp; the ``virtual``
        interface is opened with ``preserve_timestamps=True`` so a reader with
        ``time=frame`` sees the recorded times.  python-can's ``virtual`` bus
        is in-process only; across processes use an interface both can open.
        Other bus options: ``bitrate``, ``fd``, ``bus.NAME=VALUE``.

A CAN log (``.log``, ``.asc``, ``.blf``, ``.trc``, ``.mf4``) sent to a CAN target
without a mapping is played as it was recorded: every frame as it is, at its
recorded time (:func:`serve_can_frames`, what can-utils' ``canplayer`` does), so a
reader decodes it with its own ``map=``.  Its frames lose their recorded channel
(each goes out on the target bus); ``RECORDING?channel=N`` keeps one channel of a
multi-bus log.  Decoded with ``RECORDING?map=...``, a CAN log can also be served
as samples on any target.

Pacing is the recording's (absolute deadlines, :func:`adapters.replay.paced`),
scaled by ``speed``.  Gaps (``Flag.MISSING``) are not sent: an occluded
tracker is silent, as a real one is.

The pty side follows protocols.md 3.1/3.4: the slave is put in raw mode at
once; the emulator waits until a reader has opened the slave (the master
stops reporting hang-up), then waits ``settle`` seconds, because pyserial's
``open()`` flushes the input buffer, before the first byte.

Required extras: ``serial`` for csv/polhemus lines (pure encoders), ``nmea``
for GGA, ``mavlink`` for MAVLink, ``can`` for CAN targets.
"""

from __future__ import annotations

import contextlib
import copy
import errno
import math
import os
import select
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from adapters.framing import parse_bool, unit_scale
from adapters.ptys import open_raw_pty, open_raw_pty_pair, wait_drained
from adapters.replay import loop_shift, paced
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, Sample
from mlsstream.sources import SourceStats

SERIAL_PROTOCOLS = ("csv", "nmea", "polhemus", "mavlink")


@dataclass
class EmulationStats:
    """What an emulator sent.

    Every sample of the recording is sent (``samples``), a gap not sent
    (``skipped_gaps``), or dropped because the protocol's time resolution would
    repeat the last sent time (``dropped_times``, see :func:`distinct_gga_times`).
    """

    samples: int = 0
    skipped_gaps: int = 0
    dropped_times: int = 0
    records: int = 0
    bytes: int = 0
    started: float | None = None
    finished: float | None = None
    errors: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- serial encoders


#: Per protocol, the encoder options that its decoder reads with the same meaning, and the
#: encoder's defaults for them: what a capture records to be read back as it was written
#: (:func:`adapters.recordings.write_serial_capture`).
ROUND_TRIP_OPTIONS: dict[str, dict[str, str]] = {
    "csv": {"units": "m"},
    "nmea": {"origin": "48,11,500"},
    "polhemus": {"units": "in"},
    "mavlink": {"enu": "1"},
}


def serial_encoder(protocol: str, options: dict[str, str] | None = None
                   ) -> Callable[[Sample, int], bytes]:
    """Return ``encode(sample, index) -> bytes`` for a serial protocol.

    Parameters
    ----------
    protocol : {"csv", "nmea", "polhemus"}
    options : dict of str
        Protocol options as given on the ``--as`` URL (see the module docstring).

    Raises
    ------
    ConfigError
        Unknown protocol or option, or an option value that breaks its rule
        (checked here, before any device is created).
    """
    options = dict(options or {})
    if protocol == "csv":
        from adapters.csvlines import format_line

        units = options.pop("units", ROUND_TRIP_OPTIONS["csv"]["units"])
        unit_scale(units)
        checksum = parse_bool("csv emulation checksum", options.pop("checksum", "0"))
        precision = _precision(options.pop("precision", "6"))
        _no_more(options, "csv")

        def encode_csv(sample: Sample, index: int) -> bytes:
            tracker = None if sample.tracker == "0" else sample.tracker
            return format_line(sample.t, sample.position, tracker, units=units,
                               checksum=checksum, precision=precision)

        return encode_csv
    if protocol == "nmea":
        import pymap3d

        from adapters.nmea import format_gga

        origin = _origin(options.pop("origin", ROUND_TRIP_OPTIONS["nmea"]["origin"]))
        _no_more(options, "nmea")
        trackers: set[str] = set()

        def encode_gga(sample: Sample, index: int) -> bytes:
            trackers.add(sample.tracker)
            if len(trackers) > 1:
                raise ConfigError("nmea emulation carries one tracker; the recording has more")
            lat, lon, h = pymap3d.enu2geodetic(*sample.position, *origin)
            return format_gga(sample.t % 86400.0, float(lat), float(lon), float(h),
                              geoid_sep_m=0.0, quality=4)

        return encode_gga
    if protocol == "polhemus":
        from adapters.polhemus import _check_units, encode_liberty

        units = options.pop("units", ROUND_TRIP_OPTIONS["polhemus"]["units"])
        _check_units(units)
        _no_more(options, "polhemus")
        stations: dict[str, int] = {}

        def encode_polhemus(sample: Sample, index: int) -> bytes:
            station = stations.setdefault(sample.tracker, len(stations) + 1)
            return encode_liberty(station, sample.position, units=units, frame_count=index,
                                  timestamp_ms=int(sample.t * 1000) & 0xFFFFFFFF)

        return encode_polhemus
    if protocol == "mavlink":
        from adapters.mavlink import MavlinkEncoder

        message = options.pop("message", "mocap")
        enu = parse_bool("mavlink emulation enu", options.pop("enu", ROUND_TRIP_OPTIONS["mavlink"]["enu"]))
        _no_more(options, "mavlink")
        if message not in ("mocap", "local"):
            raise ConfigError(f"mavlink emulation message must be mocap or local, got {message!r}")
        encoders: dict[str, MavlinkEncoder] = {}

        def encode_mavlink(sample: Sample, index: int) -> bytes:
            # one MAVLink system per tracker, numbered 1, 2, ... in order of appearance
            encoder = encoders.get(sample.tracker)
            if encoder is None:
                encoder = encoders[sample.tracker] = MavlinkEncoder(system=len(encoders) + 1)
            x, y, z = sample.position
            ned = (y, x, -z) if enu else (x, y, z)
            if message == "local":  # time since boot, uint32 ms: wraps as an autopilot's does
                return encoder.local_position_ned(round(sample.t * 1e3) & 0xFFFFFFFF, ned)
            return encoder.att_pos_mocap(round(sample.t * 1e6), ned)

        return encode_mavlink
    raise ConfigError(f"serial emulation protocol must be one of {', '.join(SERIAL_PROTOCOLS)}, "
                      f"got {protocol!r}")


def _no_more(options: dict[str, str], what: str) -> None:
    if options:
        raise ConfigError(f"{what} emulation option {min(options)!r} is unknown")


def _precision(text: str) -> int:
    try:
        precision = int(text)
    except ValueError:
        precision = -1
    if not 0 <= precision <= 15:
        raise ConfigError(f"csv emulation precision must be a whole number of digits 0..15, "
                          f"got {text!r}")
    return precision


def _origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, h = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"origin must be LAT,LON,HEIGHT (degrees, degrees, metres), got {text!r}"
                          ) from None
    return lat, lon, h


# --------------------------------------------------------------------------- pty device


class PtyDevice:
    """A pseudo-terminal pair whose master side plays a serial device.

    ``path`` is the slave device a reader opens (``serial:PATH?...``).
    """

    def __init__(self) -> None:
        # Our slave end is closed: while no reader holds the slave open, the
        # master reports hang-up, which is how we see a reader arrive.
        self.master, self.path = open_raw_pty()
        self.closed = False

    def reader_present(self) -> bool:
        """True when some process has the slave side open."""
        ready, _, _ = select.select([self.master], [], [], 0)
        if not ready:
            return True
        # Non-blocking: a reader may open the slave between select() and read(),
        # which clears the hang-up, and a blocking read would then wait for data
        # that never comes (seen as a 60 s hang under load).
        os.set_blocking(self.master, False)
        try:
            os.read(self.master, 4096)  # a reader's writes (set-up commands): ignored
        except BlockingIOError:
            return True  # the hang-up cleared: a reader has just opened the slave
        except OSError as err:
            if err.errno == errno.EIO:
                return False
            raise
        finally:
            os.set_blocking(self.master, True)
        return True

    def wait_for_reader(self, stop: threading.Event, poll: float = 0.02,
                        timeout: float | None = None) -> bool:
        """Block until a reader opens the slave (True), ``stop`` is set or ``timeout`` passes."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not stop.is_set():
            if self.reader_present():
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            stop.wait(poll)
        return False

    def write(self, data: bytes, stop: threading.Event | None = None, poll: float = 0.05) -> bool:
        """Write all of ``data`` to the master; False when ``stop`` was set first.

        While the pty's buffer is full (the reader is not reading) it waits, ``stop``
        ending the wait (a blocking write ignored SIGINT for as long as the reader did
        not read).

        Raises
        ------
        OSError
            ``EIO`` when the reader closes the device while the buffer is full (the
            rest could never be read; the write used to block for ever).
        """
        view = memoryview(data)
        while view:
            if stop is not None and stop.is_set():
                return False
            if not select.select([], [self.master], [], poll)[1]:
                if not self.reader_present():
                    raise OSError(errno.EIO, "the reader closed the device")
                continue
            view = _write_some(self.master, view)
        return True

    def wait_consumed(self, timeout: float = 10.0, poll: float = 0.01,
                      quiet: float = 0.25) -> bool:
        """Wait until the reader has read everything written (True), or ``timeout`` s.

        Closing the master discards what the reader has not read yet, so call
        this before :meth:`close`.  It watches the slave's input queue
        (``FIONREAD``, through a second descriptor of the slave) until it has
        stayed empty for ``quiet`` seconds: the kernel moves bytes from the
        master to that queue asynchronously, so one empty reading right after
        a write proves nothing.
        """
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return False
        try:
            return wait_drained(fd, timeout=timeout, quiet=quiet, poll=poll)
        finally:
            os.close(fd)

    def drain_input(self) -> None:
        """Discard what the reader wrote to the device (commands we do not answer)."""
        os.set_blocking(self.master, False)  # same select/read race as reader_present
        try:
            while select.select([self.master], [], [], 0)[0]:
                try:
                    if not os.read(self.master, 4096):
                        return
                except OSError:  # includes BlockingIOError: nothing left
                    return
        finally:
            os.set_blocking(self.master, True)

    def close(self) -> None:
        """Close the master: the reader sees the device disappear."""
        if not self.closed:
            self.closed = True
            os.close(self.master)


#: Seconds a stopped serial emulation (a signal) still gives its reader to read what was
#: written, before it reports the rest unread and closes the device.
STOPPED_DRAIN = 1.0


def serve_serial(
    samples: Iterable[Sample],
    device: PtyDevice,
    encode: Callable[[Sample, int], bytes],
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    settle: float = 0.3,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], object] | None = None,
    reader_timeout: float | None = None,
) -> EmulationStats:
    """Wait for a reader on ``device``, then write every sample's record at recorded pacing.

    Returns when the samples are exhausted (and the reader has read them all)
    or ``stop`` is set.  The device is left open (close it to signal the end
    to the reader).
    """
    stop = stop if stop is not None else threading.Event()
    sleep = sleep if sleep is not None else stop.wait
    stats = EmulationStats()
    if not device.wait_for_reader(stop, timeout=reader_timeout):
        stats.errors.append("no reader opened the device")
        return stats
    stop.wait(settle)
    stats.started = clock()
    for index, sample in enumerate(paced(_present(samples, stats), speed, clock=clock, sleep=sleep)):
        if stop.is_set():
            break
        record = encode(sample, index)
        try:
            if not device.write(record, stop):
                break
        except OSError as err:
            stats.errors.append(f"write failed: {err}")
            break
        device.drain_input()
        stats.samples += 1
        stats.records += 1
        stats.bytes += len(record)
    # a failed write: nobody to read it; after a stop (Ctrl-C) the reader gets a moment, not 10 s
    if not stats.errors and not device.wait_consumed(timeout=STOPPED_DRAIN if stop.is_set() else 10.0):
        stats.errors.append("the reader did not read everything before the end")
    stats.finished = clock()
    return stats


def _present(samples: Iterable[Sample], stats: EmulationStats) -> Iterable[Sample]:
    for s in samples:
        if _is_gap(s):
            stats.skipped_gaps += 1
            continue
        yield s


def _is_gap(sample: Sample) -> bool:
    return bool(sample.flags & Flag.MISSING) or not all(math.isfinite(c) for c in sample.position)


def distinct_gga_times(samples: Iterable[Sample]) -> tuple[list[Sample], int]:
    """The samples to send as GGA: the first of each 10 ms step of time, and the count dropped.

    A GGA sentence carries the time of day in hundredths of a second
    (:func:`adapters.nmea.format_gga` rounds to them), so a second sample within
    one step would reach a reader with the time of the first, and the reader
    rejects it (``non_increasing_time``).  Those samples are dropped instead, so at
    most 100 fixes are sent per second of recording.  Gaps are kept (they are not
    sent, and :func:`serve_serial` counts them).

    Examples
    --------
    >>> kept, dropped = distinct_gga_times([Sample(k / 120, (0.0, 0.0, 0.0)) for k in range(12)])
    >>> [round(s.t * 120) for s in kept], dropped
    ([0, 1, 2, 4, 5, 6, 7, 8, 9, 11], 2)
    """
    kept: list[Sample] = []
    dropped = 0
    last: int | None = None
    for s in samples:
        if not _is_gap(s):
            # the hundredth the reader sees: format_gga rounds the time of day to
            # hundredths (a day's last ones carry into the next), the reader counts days
            step = round(s.t * 100)
            if last is not None and step <= last:
                dropped += 1
                continue
            last = step
        kept.append(s)
    return kept, dropped


# --------------------------------------------------------------------------- CAN


#: Options of a CAN target: the mapping's (as adapters.canbus reads them) and the bus's.
CAN_MAPPING_OPTIONS = ("map", "dbc", "raw", "id", "tracker")
CAN_BUS_OPTIONS = ("bitrate", "data_bitrate", "fd")


def parse_can_target(spec: str, *, mapped: bool = True) -> tuple[str, str, Any, dict[str, Any]]:
    """Split ``INTERFACE/CHANNEL?map=..&dbc=..`` (or ``raw=..``) into its parts.

    ``slcan?map=...`` (no channel) stands for an emulated SLCAN adapter on a
    pseudo-terminal (:class:`SlcanDevice`); its channel is then ``""``.
    ``mapped=False``: the frames are sent as recorded (a CAN log), so the target
    takes no mapping option and the mapping returned is None.

    Returns
    -------
    interface, channel : str
    mapping : adapters.canmap.CanMapping or None
    bus_kwargs : dict
        For ``can.Bus`` (``bus.NAME=VALUE`` options become ``NAME=value``).
    """
    from urllib.parse import parse_qsl

    from adapters.canbus import bus_kwargs, mapping_from_options

    target, _, query = spec.partition("?")
    interface, sep, channel = target.partition("/")
    if target != "slcan" and (not interface or not sep or not channel):
        raise ConfigError(f"CAN target must look like INTERFACE/CHANNEL?map=... or "
                          f"slcan?map=... (an SLCAN adapter on a pty), got {target!r}")
    options = dict(parse_qsl(query, keep_blank_values=True))
    for key in options:
        if key not in CAN_MAPPING_OPTIONS + CAN_BUS_OPTIONS and not key.startswith("bus."):
            known = ", ".join(CAN_MAPPING_OPTIONS + CAN_BUS_OPTIONS)
            raise ConfigError(f"CAN emulation option {key!r} is unknown (known: {known}, bus.NAME)")
    given = {k: v for k, v in options.items() if k in CAN_MAPPING_OPTIONS}
    if not mapped and given:
        raise ConfigError(
            f"CAN emulation option {next(iter(given))!r} does not apply to a CAN log: its "
            "frames are sent as recorded (leave map, dbc, raw, id and tracker off the target)"
        )
    mapping = mapping_from_options(given) if mapped else None
    kwargs = bus_kwargs(options, CAN_BUS_OPTIONS)
    if interface == "virtual":
        kwargs.setdefault("preserve_timestamps", True)
    return interface, channel, mapping, kwargs


def serve_can(
    samples: Iterable[Sample],
    bus: Any,
    mapping: Any,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], object] | None = None,
) -> EmulationStats:
    """Send every sample as the frames its mapping describes, at recorded pacing.

    A failed send ends the emulation with the error in :attr:`EmulationStats.errors`
    (as :func:`serve_can_frames` does); the sample whose frames were not all sent is
    not counted as sent.
    """
    import can

    from adapters.canmap import encode_sample

    stop = stop if stop is not None else threading.Event()
    sleep = sleep if sleep is not None else stop.wait
    stats = EmulationStats(started=clock())
    for index, sample in enumerate(paced(_present(samples, stats), speed, clock=clock, sleep=sleep)):
        if stop.is_set():
            break
        frames = encode_sample(mapping, sample, counter=index)
        try:
            for frame in frames:
                bus.send(frame, timeout=5.0)
                stats.records += 1
                stats.bytes += len(frame.data)
        except (can.CanError, OSError) as err:
            stats.errors.append(f"sending sample {stats.samples + 1} failed: {err}")
            break
        stats.samples += 1
    stats.finished = clock()
    return stats


def read_log_frames(
    path: str | os.PathLike[str], stats: SourceStats, *, channel: str | None = None
) -> list[Any]:
    """Every frame of a python-can log, read at once for :func:`serve_can_frames`.

    A malformed line of a text log is counted in ``stats`` and skipped
    (:func:`adapters.canlog.read_log`), as are an error frame (``error_frame``: a
    controller reports those, it does not send them, and SLCAN has no line for one) and
    a frame recorded on another channel than ``channel`` (``other_channel``; compared
    as text, ``1`` matching ``1``).
    The frames kept are counted as good and lose their recorded channel, so that
    each goes out on the bus it is sent to.

    Raises
    ------
    InputError
        The file is missing, not a CAN log python-can reads, or damaged.
    """
    from adapters.canlog import read_log

    frames = []
    for message in read_log(path, reject=stats.reject):
        if message.is_error_frame:  # a bus reports errors, nothing sends them (SLCAN has none)
            stats.reject("error_frame")
            continue
        if channel is not None and str(message.channel) != channel:
            stats.reject("other_channel")
            continue
        stats.accept()
        message.channel = None
        frames.append(message)
    return frames


def looped_frames(frames: Sequence[Any], loop: int) -> Iterator[Any]:
    """``frames`` ``loop`` times over, each later pass shifted in time by the log's span
    plus one frame interval (of the most frequent frame id), so timestamps keep
    increasing, as :class:`adapters.replay.RecordingSource` shifts its passes."""
    if not frames:
        return
    step = loop_shift([m.timestamp for m in frames], [m.arbitration_id for m in frames])
    for k in range(loop):
        for message in frames:
            if k == 0:
                yield message
            else:
                again = copy.copy(message)
                again.timestamp = message.timestamp + k * step
                yield again


def serve_can_frames(
    frames: Iterable[Any],
    bus: Any,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], object] | None = None,
) -> EmulationStats:
    """Send recorded frames as they are, at their recorded pacing (``canplayer``'s job).

    ``bus`` is a python-can bus or a :class:`SlcanDevice`.  A failed send ends the
    emulation with the error in :attr:`EmulationStats.errors`; the frames sent are
    ``records`` (``samples`` stays 0: no sample is decoded).
    """
    import can

    from adapters.canlog import paced as paced_frames

    stop = stop if stop is not None else threading.Event()
    sleep = sleep if sleep is not None else stop.wait
    stats = EmulationStats(started=clock())
    rate = 0.0 if math.isinf(speed) else speed
    for message in paced_frames(frames, rate, clock=clock, sleep=sleep):
        if stop.is_set():
            break
        try:
            bus.send(message, timeout=5.0)
        except (can.CanError, OSError) as err:
            stats.errors.append(f"sending frame {stats.records + 1} failed: {err}")
            break
        stats.records += 1
        stats.bytes += len(message.data)
    stats.finished = clock()
    return stats


def slcan_line(message: Any) -> bytes:
    r"""The SLCAN (Lawicel) text line, CR included, that an adapter sends for a received frame.

    ``t``/``T`` classic (standard/extended id), ``d``/``D`` CAN FD, ``b``/``B``
    CAN FD with bit-rate switch, ``r``/``R`` remote frame (its DLC, no data);
    DLC as one hex digit, data as hex.

    Examples
    --------
    >>> import can
    >>> slcan_line(can.Message(arbitration_id=0x310, data=b"\x01\x02", is_extended_id=False))
    b't31020102\r'
    """
    from can.util import len2dlc

    data = bytes(message.data)
    if message.is_remote_frame:
        kind, dlc, data = "r", str(message.dlc), b""
    elif message.is_fd:
        kind = "b" if message.bitrate_switch else "d"
        dlc = f"{len2dlc(len(data)):X}"
    else:
        kind = "t"
        dlc = str(len(data))
    if message.is_extended_id:
        kind, ident = kind.upper(), f"{message.arbitration_id:08X}"
    else:
        ident = f"{message.arbitration_id:03X}"
    return f"{kind}{ident}{dlc}{data.hex().upper()}\r".encode("ascii")


class SlcanDevice:
    """A USB-CAN adapter speaking SLCAN (Lawicel) on a pseudo-terminal.

    A host opens ``path`` with python-can's ``slcan`` interface (or any SLCAN
    tool); the device acknowledges every command with CR, answers ``V`` and
    ``N``, and once the host has opened the channel (``O`` or ``L``), frames
    given to :meth:`send` go out as SLCAN lines.  It has the ``send`` method
    of a python-can bus, so :func:`serve_can` drives it like one.
    """

    def __init__(self) -> None:
        self.master, self.slave, self.path = open_raw_pty_pair()
        self.opened = threading.Event()
        self.commands: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, daemon=True)
        self._thread.start()

    def _answer(self) -> None:
        pending = b""
        while not self._stop.is_set():
            try:
                if not select.select([self.master], [], [], 0.01)[0]:
                    continue
                pending += os.read(self.master, 1024)
            except OSError:
                return
            while b"\r" in pending:
                command, pending = pending.split(b"\r", 1)
                self.commands.append(command)
                if command in (b"O", b"L"):
                    self.opened.set()
                elif command == b"C":
                    self.opened.clear()
                reply = {b"V": b"V1013\r", b"N": b"NA123\r"}.get(command, b"\r")
                with self._lock:
                    os.write(self.master, reply)

    def wait_open(self, stop: threading.Event, timeout: float | None = None) -> bool:
        """Block until the host has opened the channel (True), ``stop`` or ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not stop.is_set():
            if self.opened.wait(0.02):
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
        return False

    def send(self, message: Any, timeout: float | None = None, poll: float = 0.05) -> None:
        """Write one frame as an SLCAN line (like ``can.BusABC.send``).

        Raises
        ------
        OSError
            The host has closed the channel (``C``, as python-can's ``slcan`` sends on
            shutdown): an adapter sends no frames then, and nobody would read them; or,
            as ``TimeoutError``, the host has not read for ``timeout`` seconds while the
            pty's buffer is full.  (The device holds the pty's slave open itself, so a
            blocking write waited for ever, deaf to SIGINT, once the host had gone.)
        """
        line = slcan_line(message)
        deadline = None if timeout is None else time.monotonic() + timeout
        view = memoryview(line)
        while view:
            if not self.opened.is_set():
                raise OSError(errno.ENOTCONN, "the host closed the SLCAN channel")
            if not select.select([], [self.master], [], poll)[1]:
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"the host read nothing for {timeout:g} s")
                continue
            with self._lock:
                view = _write_some(self.master, view)

    def wait_consumed(self, timeout: float = 10.0, quiet: float = 0.25) -> bool:
        """Wait until the host has read every line (the slave's queue stays empty ``quiet`` s)."""
        return wait_drained(self.slave, timeout=timeout, quiet=quiet, poll=0.01)

    def shutdown(self) -> None:
        """Stop answering and close the pty (the host sees the adapter unplugged)."""
        self._stop.set()
        self._thread.join(5)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def _write_some(fd: int, view: memoryview) -> memoryview:
    """Write what ``fd`` takes now of ``view`` (select said it is writable) and return the
    rest: a blocking write would wait for all of it, deaf to a stop."""
    os.set_blocking(fd, False)
    try:
        return view[os.write(fd, view) :]
    except BlockingIOError:
        return view
    finally:
        os.set_blocking(fd, True)


def trackers_of(samples: Sequence[Sample]) -> list[str]:
    """Tracker ids in order of first appearance."""
    return list(dict.fromkeys(s.tracker for s in samples))
