"""CAN and CAN FD position source on python-can, with DBC signal mapping (cantools).

URL (``mlsstream run can:SPEC``; SPEC is what :func:`open_url` receives)::

    can:INTERFACE/CHANNEL?OPTIONS          a live bus, any python-can interface
    can:log:PATH?OPTIONS                   replay of a python-can log (see adapters.canlog)

    can:virtual/test0?map=tracker.toml
    can:slcan//dev/ttyACM0?bitrate=500000&raw=int16mm
    can:socketcan/can0?fd=1&map=map.toml&dbc=vehicle.dbc
    can:pcan/PCAN_USBBUS1?bitrate=500000&map=map.toml
    can:log:drive.blf?map=map.toml&speed=1
    can:log:capture.mf4?map=gnss.toml&channel=2&speed=0

CHANNEL is everything after the first ``/`` (so ``slcan//dev/ttyACM0`` is the device
``/dev/ttyACM0``).  Options:

=================  ====================================================================
``map``            TOML mapping file (:mod:`adapters.canmap`); it may name its ``dbc``
``dbc``            DBC (or other cantools) database; overrides the mapping's ``dbc``
``raw``            ``int16mm`` or ``float32``: fixed layout without DBC (instead of map)
``id``             raw layout frame id, e.g. ``0x310`` (defaults: 0x310 / 0x313)
``tracker``        tracker id of the samples (default: the mapping's, else ``0``)
``window``         s, pairing window for split samples without counters (overrides map)
``max_abs_m``      m, largest plausible coordinate (overrides map; default 1e5): samples
                   beyond it are rejected as ``out_of_range``
``time``           ``auto`` (default): ``host`` for interfaces that python-can stamps in
                   software with ``time.time()`` (slcan, iscan, robotell, cantact,
                   udp_multicast), else ``frame``; ``frame``: the frame's timestamp, i.e. the
                   interface's hardware or kernel timestamp (pcan, kvaser, vector, ixxat, etas,
                   gs_usb, socketcan), the recorded time in logs, the sender's time on
                   ``virtual``; ``host``: ``time.monotonic()`` when the frame is read.  A
                   mapped device ``timestamp`` signal overrides all three
``filters``        1 (default): receive filters for the mapped ids only; 0: receive all
``reconnect``      1 (default): reopen a lost bus with exponential back-off (0.1 s to 5 s);
                   0: a bus lost while running ends the stream (a warning, counts kept)
``idle_timeout``   s: end the stream after this long without a frame, the bus open or
                   being reopened (default: never)
bus options        ``bitrate``, ``data_bitrate``, ``fd``, ``tty_baudrate``,
                   ``sleep_after_open``, ``listen_only``, ``receive_own_messages``,
                   ``preserve_timestamps``, ``serial``, ``app_name`` go to ``can.Bus``;
                   ``bus.NAME=VALUE`` passes any other backend keyword
log options        ``speed`` (1 = original timing, 0 = as fast as possible),
                   ``channel`` (keep only frames recorded on this channel, e.g. 2),
                   ``max_gap`` (s, shorten longer recorded pauses)
=================  ====================================================================

Wire format: as described by the DBC and mapping, or the raw layouts of :mod:`adapters.canmap`.
Accounting, in two units kept apart:

* :attr:`CanSource.frames` counts every frame: accepted (it decoded into a part of a
  sample), or rejected by reason: those of :class:`adapters.canmap.SampleAssembler`
  (``unknown_id``, ``truncated``, ``wrong_dlc``, ``error_frame``, ``counter_repeat``, ...) plus
  ``malformed_frame`` (the interface could not parse what the device sent) and
  ``other_channel`` (log frames of another bus); ``frames.reconnects`` counts reopened buses.
* :attr:`CanSource.samples` counts assembled samples: ``received == emitted +
  sum(rejected.values())``, rejected as ``incomplete``, ``out_of_range`` (beyond
  ``max_abs_m``, or an impossible latitude/longitude), ``non_finite`` (a NaN or infinite
  sample time) or ``non_increasing_time``.  Outside that identity: counter gaps and the
  samples they imply were never assembled (``lost``).
* :attr:`CanSource.stats`, what the pipeline reports, counts records: every assembled
  sample and every frame rejected before it joined one, so ``stats.good`` is the samples
  yielded and ``stats.rejected`` holds the frame and the sample reasons (``reconnects``
  too).  A split sample whose part was rejected shows as that frame plus an incomplete
  sample.

Requires the ``can`` extra (python-can, cantools, pymap3d); ``.mf4`` logs need ``mf4``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, Self
from urllib.parse import parse_qsl

from mlsstream.errors import AdapterUnavailableError, ConfigError, SourceError
from mlsstream.sample import Sample
from mlsstream.sources import SourceStats

try:
    import can
except ImportError as _err:  # pragma: no cover - depends on the environment
    raise AdapterUnavailableError("the CAN adapter", "can") from _err

from adapters.canlog import paced, read_log
from adapters.canmap import (
    CanMapping,
    SampleAssembler,
    SampleCounts,
    encode_sample,
    load_mapping,
    raw_mapping,
)
from adapters.reconnect import Backoff, reopen

__all__ = [
    "CanSource",
    "bus_kwargs",
    "encode_sample",
    "mapping_from_options",
    "open_bus",
    "open_sender",
    "open_url",
    "parse_bus_value",
]

log = logging.getLogger(__name__)

#: python-can keyword arguments accepted directly as URL options.
BUS_OPTIONS = (
    "bitrate",
    "data_bitrate",
    "fd",
    "tty_baudrate",
    "sleep_after_open",
    "listen_only",
    "receive_own_messages",
    "preserve_timestamps",
    "serial",
    "app_name",
)
#: Interfaces whose frames python-can stamps with the host's ``time.time()`` on receipt.
SOFTWARE_STAMPED = frozenset({"slcan", "iscan", "robotell", "cantact", "udp_multicast"})
OUR_OPTIONS = (
    "map",
    "dbc",
    "raw",
    "id",
    "tracker",
    "window",
    "max_abs_m",
    "time",
    "filters",
    "reconnect",
    "idle_timeout",
)
LOG_OPTIONS = ("speed", "channel", "max_gap")


def _undecodable_line(bus: can.BusABC, err: Exception) -> bool:
    """Whether ``err`` is python-can's slcan reader failing on a line that is not ASCII
    (line noise on the serial link), with the line dropped so that the next one reads.

    python-can 4.6's ``slcanBus._read`` decodes its line buffer before clearing it and
    wraps the ``UnicodeDecodeError`` in a ``CanOperationError``: the bus itself is fine, but
    the bytes stay in ``_buffer`` and every later line fails on them too.
    """
    if not isinstance(err.__cause__, UnicodeDecodeError):
        return False
    pending = getattr(bus, "_buffer", None)
    if not isinstance(pending, bytearray):  # pragma: no cover - another python-can
        return False
    pending.clear()
    return True


class CanSource:
    """Samples from a CAN bus or a CAN log, through a :class:`SampleAssembler`.

    Parameters
    ----------
    mapping : CanMapping
        How frames become positions.
    open_bus : callable, optional
        Returns a new ``can.BusABC``; called at start and again after the bus is lost.
    frames : iterable of can.Message, optional
        Instead of ``open_bus``: frames to decode (a log, possibly ``paced``).
    channel : int or str, optional
        Keep only frames whose ``channel`` equals this (multi-bus logs); others are counted
        as ``other_channel``.
    time_source : {"frame", "host"}
        Sample time from the frame timestamp, or ``time.monotonic()`` at receipt.
    reconnect : bool
        Reopen a lost bus (``CanError`` or ``OSError`` while receiving); otherwise the loss
        is logged as a warning and iteration ends there, the counts kept (as a serial port
        with ``reconnect=0``).  A bus that cannot be opened at start raises
        :class:`SourceError` either way.
    backoff, max_backoff : float
        Seconds before the first reopen attempt, doubled after each failure up to
        ``max_backoff``; each successful reopen counts in ``stats.reconnects``.
    idle_timeout : float, optional
        End iteration after this many seconds without any frame, whether the bus is open
        or being reopened: a back-off wait is cut short to end there.
    recv_timeout : float
        Seconds per ``bus.recv`` call; bounds how quickly :meth:`close` takes effect.
    sleep, clock : callables
        Back-off sleep (default: an interruptible wait that :meth:`close` ends) and the
        monotonic clock for ``time_source="host"`` and ``idle_timeout``; injectable for tests.
    """

    def __init__(
        self,
        mapping: CanMapping,
        *,
        open_bus: Callable[[], can.BusABC] | None = None,
        frames: Iterable[can.Message] | None = None,
        channel: int | str | None = None,
        time_source: str = "frame",
        reconnect: bool = True,
        backoff: float = 0.1,
        max_backoff: float = 5.0,
        idle_timeout: float | None = None,
        recv_timeout: float = 0.1,
        sleep: Callable[[float], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if (open_bus is None) == (frames is None):
            raise ConfigError("CanSource needs exactly one of open_bus or frames")
        if time_source not in ("frame", "host"):
            raise ConfigError(f"time must be 'frame' or 'host', got {time_source!r}")
        if idle_timeout is not None and not idle_timeout > 0:
            raise ConfigError(f"idle_timeout must be positive seconds, got {idle_timeout}")
        self._backoff = Backoff(backoff, max_backoff, names=("backoff", "max_backoff"))
        self.mapping = mapping
        self.assembler = SampleAssembler(mapping)
        self._open_bus = open_bus
        self._frames = frames
        self.channel = None if channel is None else str(channel)
        self.time_source = time_source
        self.reconnect = reconnect
        self.backoff = backoff
        self.max_backoff = max_backoff
        self.idle_timeout = idle_timeout
        self.recv_timeout = recv_timeout
        self._clock = clock
        self._closed = threading.Event()
        self._sleep = self._closed.wait if sleep is None else sleep  # close() cuts a back-off
        self._bus: can.BusABC | None = None
        self._lock = threading.Lock()
        if open_bus is not None:
            self._bus = self._connect()  # fail fast: a bus that cannot open at start is an error

    @property
    def stats(self) -> SourceStats:
        """Record counters, a snapshot: samples emitted (``good``), frame and sample
        rejections by reason, ``reconnects`` (see :attr:`SampleAssembler.stats`)."""
        return self.assembler.stats

    @property
    def tracker_ids(self) -> frozenset[str]:
        """The tracker id of every sample (the mapping's), known before reading, so a run
        refuses a second source with the same id at start (see mlsstream.pipeline.run)."""
        return frozenset({self.mapping.tracker})

    @property
    def frames(self) -> SourceStats:
        """Frame counters (``received == good + sum(rejected)``) and ``reconnects``."""
        return self.assembler.frames

    @property
    def samples(self) -> SampleCounts:
        """Sample counters (``received == emitted + sum(rejected)``), counter gaps, losses."""
        return self.assembler.samples

    @property
    def bus(self) -> can.BusABC | None:
        """The bus currently open (None for logs or while reconnecting)."""
        return self._bus

    def _connect(self) -> can.BusABC:
        try:
            return self._open_bus()
        except (can.CanError, OSError) as err:
            raise SourceError(f"cannot open CAN bus: {err}") from err

    def _drop_bus(self) -> None:
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError) as err:
                log.debug("error while shutting a lost bus down: %s", err)

    def _install_bus(self) -> None:
        bus = self._open_bus()
        with self._lock:
            self._bus = bus

    def _reopen(self, deadline: float | None) -> bool:
        """Reopen the bus with back-off; False when closed or past ``deadline`` meanwhile."""
        reopened = reopen(
            self._install_bus,
            self._backoff,
            closed=self._closed,
            sleep=self._sleep,
            errors=(can.CanError, OSError, ValueError),
            stats=self.frames,
            wait_first=True,
            on_failure=lambda err, delay: log.info(
                "CAN bus still unavailable (%s); retrying in %.1f s", err, delay
            ),
            deadline=deadline,
            clock=self._clock,
        )
        if reopened and self._closed.is_set():
            self._drop_bus()
            return False
        if not reopened and not self._closed.is_set():
            log.warning(
                "CAN bus not back within idle_timeout (%g s after the last frame): "
                "ending the stream",
                self.idle_timeout,
            )
        return reopened

    def _bus_frames(self) -> Iterator[can.Message]:
        last = self._clock()  # of the last frame: idle_timeout counts from it, reopening or not
        while not self._closed.is_set():
            bus = self._bus
            if bus is None:
                deadline = None if self.idle_timeout is None else last + self.idle_timeout
                if not self._reopen(deadline):
                    return
                continue
            try:
                msg = bus.recv(self.recv_timeout)
            except (can.CanError, OSError) as err:
                if self._closed.is_set():
                    return
                if _undecodable_line(bus, err):
                    self.frames.reject("malformed_frame")
                    continue
                self._drop_bus()
                if not self.reconnect:
                    log.warning("CAN bus lost: %s; reconnect=0: ending the stream", err)
                    return
                log.warning("CAN bus lost: %s", err)
                continue
            except (ValueError, IndexError):  # e.g. python-can's slcan parser on a garbled line
                self.frames.reject("malformed_frame")
                continue
            if msg is None:
                if self.idle_timeout is not None and self._clock() - last > self.idle_timeout:
                    return
                continue
            last = self._clock()
            yield msg

    def __iter__(self) -> Iterator[Sample]:
        frames = self._bus_frames() if self._frames is None else iter(self._frames)
        feed, host = self.assembler.feed, self.time_source == "host"
        try:
            for msg in frames:
                if self.channel is not None and str(msg.channel) != self.channel:
                    self.frames.reject("other_channel")
                    continue
                sample = feed(msg, self._clock() if host else None)
                if sample is not None:
                    yield sample
                if self._closed.is_set():
                    break
        finally:
            self.assembler.flush()

    def close(self) -> None:
        """Stop iteration (within ``recv_timeout``) and shut the bus down; idempotent."""
        self._closed.set()
        self._drop_bus()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- URLs


def parse_bus_value(text: str) -> bool | int | float | str:
    """Convert a URL option value for ``can.Bus``: a boolean word, an integer, a float or text.

    Integers may be written in any base Python accepts (``0x1F``, ``500000``).

    Examples
    --------
    >>> [parse_bus_value(v) for v in ("on", "0x10", "2.5", "PCAN_USBBUS1")]
    [True, 16, 2.5, 'PCAN_USBBUS1']
    """
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(text, 0) if conv is int else conv(text)
        except ValueError:
            pass
    return text


def _flag(options: dict[str, str], name: str, default: bool) -> bool:
    text = options.get(name)
    if text is None:
        return default
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"{name} must be 0 or 1, got {text!r}")


def _float(options: dict[str, str], name: str) -> float | None:
    text = options.get(name)
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"{name} must be a number, got {text!r}") from None


def mapping_from_options(options: Mapping[str, str]) -> CanMapping:
    """The mapping that URL options name: ``map`` (and ``dbc``), or ``raw`` (and ``id``).

    ``tracker``, ``window`` (seconds) and ``max_abs_m`` (metres) override the mapping's own
    values.

    Raises
    ------
    ConfigError
        Neither or both of ``map`` and ``raw``, or a bad ``id``, ``window`` or ``max_abs_m``.
    InputError
        The mapping or DBC file is missing or unreadable.
    """
    tracker = options.get("tracker")
    if "raw" in options:
        if "map" in options or "dbc" in options:
            raise ConfigError("raw excludes map and dbc: choose a raw layout or a DBC mapping")
        fid = options.get("id")
        try:
            frame_id = None if fid is None else int(fid, 0)
        except ValueError:
            raise ConfigError(f"id must be an integer such as 0x310, got {fid!r}") from None
        mapping = raw_mapping(options["raw"], frame_id, tracker=tracker or "0")
    elif "map" in options:
        if "id" in options:
            raise ConfigError("id applies only to raw layouts")
        mapping = load_mapping(options["map"], options.get("dbc"))
    else:
        raise ConfigError("CAN source needs map=MAP.toml (with a DBC) or raw=int16mm|float32")
    window = _float(options, "window")
    max_abs_m = _float(options, "max_abs_m")
    if window is not None and not window > 0:
        raise ConfigError(f"window must be positive seconds, got {window}")
    if max_abs_m is not None and not 0 < max_abs_m < math.inf:
        raise ConfigError(f"max_abs_m must be positive finite metres, got {max_abs_m}")
    if tracker is not None or window is not None or max_abs_m is not None:
        mapping = replace(
            mapping,
            tracker=tracker or mapping.tracker,
            window=window or mapping.window,
            max_abs_m=max_abs_m or mapping.max_abs_m,
        )
    return mapping


def open_bus(
    interface: str,
    channel: str,
    mapping: CanMapping | None = None,
    *,
    filters: bool = True,
    **kwargs: Any,
) -> can.BusABC:
    """Open any python-can interface, with receive filters for the mapped ids.

    Raises
    ------
    ConfigError
        python-can rejects the interface name or an argument.
    SourceError
        The device cannot be opened.
    """
    if mapping is not None and filters:
        kwargs["can_filters"] = mapping.can_filters()
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except can.CanInterfaceNotImplementedError as err:
        raise ConfigError(f"CAN interface {interface!r} is not available: {err}") from err
    except (ValueError, TypeError) as err:
        raise ConfigError(f"CAN interface {interface!r}: {err}") from err
    except (can.CanError, OSError) as err:
        raise SourceError(f"cannot open CAN {interface} channel {channel!r}: {err}") from err


def _split(spec: str) -> tuple[str, dict[str, str]]:
    """``TARGET?k=v&...`` -> (TARGET, options), checking the option names."""
    target, _, query = spec.partition("?")
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise ConfigError(
            f"CAN options must look like key=value&key=value, got {query!r}"
        ) from None
    options = dict(pairs)
    if len(options) != len(pairs):
        raise ConfigError(f"CAN options must not repeat, got {query!r}")
    is_log = target.startswith("log:")
    allowed = set(OUR_OPTIONS) | set(LOG_OPTIONS if is_log else BUS_OPTIONS)
    bus_extra = {k for k in options if k.startswith("bus.")} if not is_log else set()
    unknown = sorted(set(options) - allowed - bus_extra)
    if unknown:
        raise ConfigError(
            f"unknown CAN option {unknown[0]!r}; allowed: {', '.join(sorted(allowed))}"
            + ("" if is_log else ", bus.NAME")
        )
    return target, options


def _bus_target(target: str, options: dict[str, str]) -> tuple[str, str, dict[str, Any]]:
    """(interface, channel, can.Bus keyword arguments) of ``INTERFACE/CHANNEL``."""
    interface, sep, channel = target.partition("/")
    if not interface or not sep or not channel:
        raise ConfigError(
            f"CAN bus must look like INTERFACE/CHANNEL (e.g. virtual/0, "
            f"slcan//dev/ttyACM0), got {target!r}"
        )
    return interface, channel, bus_kwargs(options)


def _is_count(value: object) -> bool:
    return type(value) is int and value > 0


#: Type rules of the named bus options (a typo such as ``bitrate=50O000`` was passed on,
#: and a virtual bus, which ignores it, took it silently).
_BUS_OPTION_RULES: dict[str, tuple[Callable[[object], bool], str]] = {
    **dict.fromkeys(("bitrate", "data_bitrate", "tty_baudrate"),
                    (_is_count, "a whole number of bit/s, at least 1")),
    **dict.fromkeys(("fd", "listen_only", "receive_own_messages", "preserve_timestamps"),
                    (lambda v: isinstance(v, bool) or v in (0, 1), "1/0, true/false, yes/no or on/off")),
    "sleep_after_open": (lambda v: type(v) in (int, float) and 0 <= v < math.inf,
                         "a number of seconds, 0 or more"),
}


def bus_kwargs(options: Mapping[str, str], names: Iterable[str] = BUS_OPTIONS) -> dict[str, Any]:
    """``can.Bus`` keyword arguments from URL options: those in ``names``, and ``bus.NAME=VALUE``.

    Values are converted by :func:`parse_bus_value`.

    Examples
    --------
    >>> bus_kwargs({"bitrate": "500000", "bus.poll_interval": "0.01", "map": "m.toml"})
    {'bitrate': 500000, 'poll_interval': 0.01}
    """
    wanted = set(names)
    kwargs = {k: parse_bus_value(v) for k, v in options.items() if k in wanted}
    for name, value in kwargs.items():
        check, rule = _BUS_OPTION_RULES.get(name, (None, ""))
        if check is _is_count and type(value) is float and value.is_integer():
            kwargs[name] = value = int(value)  # 2.5e6 bit/s
        if check is not None and not check(value):
            raise ConfigError(f"{name} must be {rule}, got {options[name]!r}")
    kwargs.update(
        {k[len("bus.") :]: parse_bus_value(v) for k, v in options.items() if k.startswith("bus.")}
    )
    return kwargs


def open_url(spec: str, **inject: Any) -> CanSource:
    """Open ``INTERFACE/CHANNEL?OPTIONS`` or ``log:PATH?OPTIONS`` (see the module docstring).

    ``inject`` passes ``sleep``/``clock`` (and for logs a ``pace_clock``/``pace_sleep``) through
    to the source, for tests.

    Raises
    ------
    ConfigError
        A malformed spec or option (the message names it), or a bad mapping.
    InputError
        A mapping, DBC or log file is missing or unreadable.
    SourceError
        The bus cannot be opened.
    """
    target, options = _split(spec)
    pace_clock = inject.pop("pace_clock", time.monotonic)
    pace_sleep = inject.pop("pace_sleep", time.sleep)
    mapping = mapping_from_options(options)
    time_source = options.get("time", "auto")
    if time_source not in ("auto", "frame", "host"):
        raise ConfigError(f"time must be 'auto', 'frame' or 'host', got {time_source!r}")
    idle_timeout = _float(options, "idle_timeout")
    filters = _flag(options, "filters", True)  # checked for logs too, where they do nothing
    reconnect = _flag(options, "reconnect", True)
    common = {
        "time_source": "frame" if time_source == "auto" else time_source,
        "idle_timeout": idle_timeout,
        **inject,
    }
    if target.startswith("log:"):
        path = target[len("log:") :]
        if not path:
            raise ConfigError("log: needs a file path, e.g. can:log:drive.blf?map=map.toml")
        speed = _float(options, "speed")
        max_gap = _float(options, "max_gap")
        if speed is not None and not speed >= 0:
            raise ConfigError(f"speed must be >= 0 (0 = as fast as possible), got {speed}")
        source: CanSource | None = None  # bound below, before the first frame is read
        frames = paced(
            read_log(Path(path), reject=lambda reason: source.frames.reject(reason)),
            1.0 if speed is None else speed,
            clock=pace_clock,
            sleep=pace_sleep,
            max_gap=max_gap,
        )
        source = CanSource(mapping, frames=frames, channel=options.get("channel"), **common)
        return source
    interface, channel, kwargs = _bus_target(target, options)
    if time_source == "auto":
        common["time_source"] = "host" if interface in SOFTWARE_STAMPED else "frame"
    return CanSource(
        mapping,
        open_bus=lambda: open_bus(interface, channel, mapping, filters=filters, **kwargs),
        reconnect=reconnect,
        **common,
    )


def open_sender(spec: str) -> tuple[can.BusABC, CanMapping]:
    """Open the bus of ``INTERFACE/CHANNEL?OPTIONS`` for sending, as a device emulator would.

    Returns the bus (no receive filters; the caller shuts it down) and the mapping, so that
    ``for f in encode_sample(mapping, sample, counter): bus.send(f)`` plays the device.
    Receive-side options (``time``, ``filters``, ``reconnect``, ``idle_timeout``, ``window``)
    are accepted and ignored.

    Examples
    --------
    >>> bus, mapping = open_sender("virtual/doc-example?raw=int16mm")
    >>> bus.send(encode_sample(mapping, Sample(0.0, (0.1, 0.2, 0.3)), counter=1)[0])
    >>> bus.shutdown()
    """
    target, options = _split(spec)
    if target.startswith("log:"):
        raise ConfigError("a log: URL cannot be a sender; give INTERFACE/CHANNEL")
    mapping = mapping_from_options(options)
    interface, channel, kwargs = _bus_target(target, options)
    return open_bus(interface, channel, filters=False, **kwargs), mapping
