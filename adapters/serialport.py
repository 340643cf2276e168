"""Serial-port source: any pyserial port or URL, one protocol decoder, reconnection (scheme ``serial``).

URL format (the part after ``serial:``)::

    PORT[?OPTION=VALUE&...]

    serial:/dev/ttyUSB0?protocol=polhemus&baudrate=115200&units=in
    serial:/dev/ttyACM0?protocol=csv&units=mm&checksum=required
    serial:loop://?protocol=csv
    serial:socket://127.0.0.1:7000?protocol=nmea&logging=debug
    serial:rfc2217://10.0.0.5:2217?protocol=mavlink&ign_set_control&enu=1

``PORT`` is handed to :func:`serial.serial_for_url`, so a device path,
``loop://``, ``socket://host:port``, ``rfc2217://host:port``, ``spy://...``
all work.  The query is split by one rule: **options whose names are ours (the
table below, plus the chosen protocol's options) are taken out; every other
option is left on the URL for pyserial's own URL handler** (``logging``,
``timeout`` and ``ign_set_control`` of ``rfc2217://``, ``file`` of ``spy://``,
...).  An option that neither we nor the URL's pyserial handler take is
refused before pyserial sees the URL, by a one-line :class:`ConfigError`
naming it and the options there are (:data:`PYSERIAL_URL_OPTIONS` lists
those of pyserial's ``loop://``, ``socket://``, ``rfc2217://``, ``spy://``,
``alt://`` and ``cp2110://``; a plain device path has none).  Other schemes
(``hwgrep://``, handlers registered by the application) are left to pyserial.

Ours (all layers):

==============  =========================================================  =========
option          meaning                                                    default
==============  =========================================================  =========
protocol        ``csv``, ``nmea``, ``polhemus`` or ``mavlink``              ``csv``
baudrate        bits per second                                            115200
bytesize        5, 6, 7, 8                                                 8
parity          ``N``, ``E``, ``O``, ``M``, ``S``                          ``N``
stopbits        1, 1.5, 2                                                  1
rtscts          hardware flow control                                      0
xonxoff         software flow control                                      0
reconnect       reopen the port after it disappears                        1
backoff         first wait before reopening, seconds (doubles each try)    0.1
backoff_max     longest wait between reopening attempts, seconds           5
command_gap     pause after each set-up command, seconds                   0.05
strict          raise FrameError at the first rejected record              0
==============  =========================================================  =========

Protocol options: ``csv`` (:mod:`adapters.csvlines`) ``units, checksum, tracker,
max_line, max_abs_m``; ``nmea`` (:mod:`adapters.nmea`) ``quality, origin,
tracker, max_line``; ``polhemus`` (:mod:`adapters.polhemus`) ``variant, units,
items, stations, setup, tracker, max_abs_m``; ``mavlink`` (:mod:`adapters.mavlink`)
``enu, messages, tracker, max_abs_m`` (``tracker=NAME`` prefixes the stations' and
systems' ids, ``NAME:1``).

Behaviour: reads whatever bytes have arrived, stamps them with
``time.monotonic()`` at read time (the host time samples without a device
timestamp get), and hands them to the decoder.  When the device disappears
(``SerialException``/``OSError``: a closed pty, an unplugged adapter), the
samples already decoded have been yielded, the half record is counted
``truncated``, and the port is reopened with exponential back-off (set-up
commands are sent again).  Each connection is a fresh stream: the decoder's
time gates restart (:meth:`adapters.framing.TimeGate.restart`), so a device
whose clock restarted meanwhile (a board reset by the reopening, a rebooted
autopilot) is re-based onto the host clock instead of being rejected for
ever.  ``stats`` counts good and rejected records by reason, the
reconnections and the device-clock restarts (``clock_restarts``).

Extra: ``serial`` (pyserial), plus the protocol's (``nmea``, ``mavlink``).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Self
from urllib.parse import parse_qsl, urlencode

from adapters.framing import (
    Decoded,
    Decoder,
    parse_bool,
    parse_float,
    parse_int,
    time_gates,
)
from adapters.reconnect import Backoff, reopen
from mlsstream.errors import AdapterUnavailableError, ConfigError, FrameError, SourceError
from mlsstream.sample import Sample
from mlsstream.sources import SourceStats

try:
    import serial
except ImportError:  # pragma: no cover - depends on the environment
    serial = None

#: protocol name -> "module:decoder class"; each class has ``OPTIONS`` and ``from_options``.
PROTOCOLS: dict[str, str] = {
    "csv": "adapters.csvlines:CsvDecoder",
    "nmea": "adapters.nmea:NmeaDecoder",
    "polhemus": "adapters.polhemus:PolhemusDecoder",
    "mavlink": "adapters.mavlink:MavlinkDecoder",
}

#: Options of the source itself (see the module docstring).
SOURCE_OPTIONS = (
    "protocol",
    "baudrate",
    "bytesize",
    "parity",
    "stopbits",
    "rtscts",
    "xonxoff",
    "reconnect",
    "backoff",
    "backoff_max",
    "command_gap",
    "strict",
)

#: The ``?options`` of pyserial's URL handlers, by scheme (pyserial 3.5,
#: ``serial/urlhandler/protocol_*.py`` and ``serial/rfc2217.py``).  Checked before a URL is
#: handed to pyserial, whose own messages lose the option's name on ``loop://`` and
#: ``socket://``.  ``hwgrep://`` is not here: its options follow ``&`` inside the port.
PYSERIAL_URL_OPTIONS: dict[str, tuple[str, ...]] = {
    "loop": ("logging",),
    "socket": ("logging",),
    "rfc2217": ("ign_set_control", "logging", "poll_modem", "timeout"),
    "spy": ("all", "color", "file", "raw"),
    "alt": ("class",),
    "cp2110": (),
}
#: Highest ``baudrate`` option: the termios baud-rate fields are C ints.
BAUDRATE_MAX = 2**31 - 1
#: Values of pyserial's ``logging`` URL option.
PYSERIAL_LOGGING_LEVELS = ("debug", "info", "warning", "error")


def decoder_class(protocol: str) -> Any:
    """The decoder class registered for ``protocol`` (ConfigError when unknown)."""
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    module, _, attr = PROTOCOLS[protocol].partition(":")
    return getattr(importlib.import_module(module), attr)


def make_decoder(protocol: str, options: Mapping[str, str] | None = None) -> Decoder:
    """Build the decoder of ``protocol`` from string options (as found in a URL).

    Examples
    --------
    >>> make_decoder("csv", {"units": "mm"}).scale
    0.001
    """
    return decoder_class(protocol).from_options(dict(options or {}))


def pyserial_options(port: str) -> tuple[str, ...] | None:
    """The ``?options`` pyserial accepts on ``port`` (a URL without its query, or a path).

    ``()`` for a plain device path, None for a scheme not in :data:`PYSERIAL_URL_OPTIONS`
    (pyserial checks those itself).

    Examples
    --------
    >>> pyserial_options("socket://127.0.0.1:7000"), pyserial_options("/dev/ttyUSB0")
    (('logging',), ())
    """
    scheme, sep, _ = port.partition("://")
    if not sep:
        return ()
    return PYSERIAL_URL_OPTIONS.get(scheme.lower())


def _theirs(port: str, accepted: Sequence[str]) -> str:
    """The end of an unknown-option message: what pyserial's handler of ``port`` takes."""
    scheme, sep, _ = port.partition("://")
    if not sep:
        return ""
    return f"; pyserial's {scheme.lower()}:// takes: {', '.join(accepted) or 'none'}"


def check_url_options(port: str) -> None:
    """Check the ``?options`` of a pyserial URL before pyserial sees it.

    For the schemes of :data:`PYSERIAL_URL_OPTIONS`: every option must be one the handler
    takes, ``logging`` one of :data:`PYSERIAL_LOGGING_LEVELS` and ``timeout``
    (``rfc2217://``) positive seconds.  Device paths and other schemes are not checked.

    Raises
    ------
    ConfigError
        One line naming the option, and the options the scheme takes or the rule.

    Examples
    --------
    >>> check_url_options("loop://?logging=debug")
    >>> try:
    ...     check_url_options("loop://?protocl=csv")
    ... except ConfigError as err:
    ...     print(err)
    unknown serial option 'protocl' for port 'loop://'; pyserial's loop:// takes: logging
    """
    base, _, query = port.partition("?")
    accepted = pyserial_options(base)
    if "://" not in base or accepted is None or not query:
        return
    for name, value in parse_qsl(query, keep_blank_values=True):
        if name not in accepted:
            raise ConfigError(
                f"unknown serial option {name!r} for port {base!r}{_theirs(base, accepted)}"
            )
        if name == "logging" and value not in PYSERIAL_LOGGING_LEVELS:
            raise ConfigError(
                f"logging must be one of {', '.join(PYSERIAL_LOGGING_LEVELS)}, got {value!r}"
            )
        if name == "timeout":
            parse_float("timeout", value, positive=True)


def _require_serial() -> None:
    if serial is None:
        raise AdapterUnavailableError("the serial source (pyserial)", "serial")


class SerialSource:
    """Samples from a serial port (or pyserial URL), decoded by one protocol decoder.

    Parameters
    ----------
    port : str
        Device path or pyserial URL (with pyserial's own ``?options``, if any).
    decoder : Decoder or str
        A decoder object, or a protocol name (decoder with default options).
    baudrate : int
        Bits per second.
    serial_options : mapping, optional
        More :func:`serial.serial_for_url` keyword arguments (``bytesize``,
        ``parity``, ``stopbits``, ``rtscts``, ``xonxoff``, ...).
    reconnect : bool
        Reopen the port after it disappears; otherwise iteration ends there.
    backoff, backoff_max : float
        First and longest wait between reopening attempts, seconds; the wait
        doubles after each failed attempt and starts over after a success.
    command_gap : float
        Pause after each set-up command, seconds.
    read_timeout : float
        Longest blocking read, seconds; also how quickly :meth:`close` is noticed.
    read_size : int
        Largest read, bytes.
    on_open : callable, optional
        Called with no argument after each successful (re)open and set-up.
    clock : callable
        Host clock stamping reads (seconds); ``time.monotonic`` by default.
    strict : bool
        Raise :class:`mlsstream.errors.FrameError` after delivering the
        samples of the read that held a rejected record (for debugging a
        device set-up); by default rejections are only counted.
    sleep : callable, optional
        Waits ``seconds`` (back-off and command gaps); default: a wait that
        :meth:`close` interrupts.

    Raises
    ------
    SourceError
        The port cannot be opened the first time.
    ConfigError
        An option the URL's scheme does not take (:func:`check_url_options`), or pyserial
        refused a setting or URL option.

    Examples
    --------
    >>> src = SerialSource("loop://", "csv")
    >>> src.write(b"0.5,1,2,3\\n0.6,1,2,3\\n")  # a CSV connection's first line waits for the next
    >>> next(iter(src))
    Sample(t=0.5, position=(1.0, 2.0, 3.0), tracker='0', flags=<Flag: 0>)
    >>> src.close()
    """

    def __init__(
        self,
        port: str,
        decoder: Decoder | str = "csv",
        *,
        baudrate: int = 115200,
        serial_options: Mapping[str, Any] | None = None,
        reconnect: bool = True,
        backoff: float = 0.1,
        backoff_max: float = 5.0,
        command_gap: float = 0.05,
        read_timeout: float = 0.1,
        read_size: int = 4096,
        on_open: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Any] | None = None,
        strict: bool = False,
    ) -> None:
        _require_serial()
        check_url_options(port)
        self._backoff = Backoff(backoff, backoff_max, names=("backoff", "backoff_max"))
        if command_gap < 0:
            raise ConfigError(f"command_gap must be non-negative, got {command_gap}")
        self.port = port
        self.decoder: Decoder = make_decoder(decoder) if isinstance(decoder, str) else decoder
        self.baudrate = baudrate
        self.serial_options = dict(serial_options or {})
        self.reconnect = reconnect
        self.backoff = backoff
        self.backoff_max = backoff_max
        self.command_gap = command_gap
        self.read_timeout = read_timeout
        self.read_size = read_size
        self.on_open = on_open
        self.clock = clock
        self.strict = strict
        self.stats = SourceStats()
        self._gates = time_gates(self.decoder)
        self._restarts_before = sum(g.restarts for g in self._gates)
        self.bytes_read = 0
        self._closed = threading.Event()
        self._sleep = sleep if sleep is not None else self._closed.wait
        self._lock = threading.Lock()
        self._iterating = False
        self._serial: Any = None
        try:
            self._open()
        except (serial.SerialException, OSError) as err:
            raise SourceError(f"cannot open serial port {port!r}: {err}") from err

    def __repr__(self) -> str:
        return (
            f"SerialSource({self.port!r}, {type(self.decoder).__name__}, baudrate={self.baudrate})"
        )

    # -- port handling

    def _open(self) -> None:
        kwargs: dict[str, Any] = {"baudrate": self.baudrate, "timeout": self.read_timeout}
        if not self.port.startswith("rfc2217://"):  # pyserial 3.5: not supported there
            kwargs["write_timeout"] = 2.0
        kwargs.update(self.serial_options)
        if "://" not in self.port and os.name == "posix":
            kwargs.setdefault("exclusive", True)
        try:
            port = serial.serial_for_url(self.port, **kwargs)
        # KeyError: pyserial 3.5 loop:// on a bad option; OverflowError: a baud rate beyond a
        # C int on a device path (termios)
        except (ValueError, KeyError, OverflowError) as err:
            raise ConfigError(f"serial port {self.port!r} refused by pyserial: {err!r}") from err
        try:
            for command in self.decoder.setup_commands():
                port.write(command)
                port.flush()
                if self.command_gap:
                    self._sleep(self.command_gap)
        except (serial.SerialException, OSError):
            port.close()
            raise
        self._serial = port
        if self.on_open is not None:
            self.on_open()

    def _lose_port(self) -> Decoded:
        port, self._serial = self._serial, None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()
        decoded = self.decoder.flush(self.clock())
        for gate in self._gates:  # also for a decoder whose flush does not restart its gate
            gate.restart()
        return decoded

    def write(self, data: bytes) -> None:
        """Send bytes to the device (commands; or test data on ``loop://``)."""
        if self._serial is None:
            raise SourceError(f"serial port {self.port!r} is not open")
        try:
            self._serial.write(data)
        except (serial.SerialException, OSError) as err:
            raise SourceError(f"write to {self.port!r} failed: {err}") from err

    @property
    def is_open(self) -> bool:
        """True while the port is open (False between a loss and the reconnection)."""
        return self._serial is not None

    # -- iteration

    def _count(self, decoded: Decoded) -> Decoded:
        for reason in decoded.rejects:
            self.stats.reject(reason)
        for _ in decoded.samples:
            self.stats.accept()
        restarts = sum(g.restarts for g in self._gates) - self._restarts_before
        self.stats.clock_restarts = restarts
        return decoded

    def _deliver(self, decoded: Decoded) -> Iterator[Sample]:
        yield from self._count(decoded).samples
        if self.strict and decoded.rejects:
            reason = decoded.rejects[0]
            raise FrameError(f"{self.port}: rejected record ({reason}); {self.stats}")

    def __iter__(self) -> Iterator[Sample]:
        with self._lock:
            if self._iterating:
                raise RuntimeError("a SerialSource can be iterated by one consumer at a time")
            self._iterating = True
        try:
            yield from self._run()
        finally:
            self._iterating = False
            if self._closed.is_set():
                self._count(self._lose_port())  # consumer gone: count what was pending

    def _run(self) -> Iterator[Sample]:
        while not self._closed.is_set():
            if self._serial is None:
                if not self.reconnect:
                    return
                reopened = reopen(
                    self._open,
                    self._backoff,
                    closed=self._closed,
                    sleep=self._sleep,
                    errors=(serial.SerialException, OSError),
                    stats=self.stats,
                )
                if not reopened:
                    continue  # closed meanwhile
            try:
                port = self._serial
                data = port.read(min(max(1, port.in_waiting), self.read_size))
            except (serial.SerialException, OSError):
                yield from self._deliver(self._lose_port())
                continue
            if data:
                self.bytes_read += len(data)
                yield from self._deliver(self.decoder.feed(data, self.clock()))
        yield from self._deliver(self._lose_port())  # closed: what the decoder still holds

    def close(self) -> None:
        """Stop iteration (within ``read_timeout``) and close the port."""
        self._closed.set()
        if not self._iterating:
            self._count(self._lose_port())

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def split_spec(
    spec: str, protocol_options: tuple[str, ...] | None = None
) -> tuple[str, dict[str, str], dict[str, str]]:
    """Split ``PORT?query`` into (pyserial URL, our source options, protocol options).

    Options not ours stay on the URL for pyserial (see the module docstring); one that the
    port's pyserial handler does not take either (:data:`PYSERIAL_URL_OPTIONS`; none on a
    device path) is a :class:`ConfigError` naming it and the options there are.

    Examples
    --------
    >>> split_spec("loop://?protocol=csv&units=mm&logging=debug")
    ('loop://?logging=debug', {'protocol': 'csv'}, {'units': 'mm'})
    """
    port, _, query = spec.partition("?")
    if not port:
        raise ConfigError(f"serial source needs a port before '?', got {spec!r}")
    pairs = parse_qsl(query, keep_blank_values=True)
    keys = [k for k, _ in pairs]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise ConfigError(f"serial option {min(dup)!r} is given more than once in {spec!r}")
    values = dict(pairs)
    protocol = values.get("protocol", "csv")
    if protocol_options is None:
        protocol_options = tuple(decoder_class(protocol).OPTIONS)
    ours = {k: v for k, v in pairs if k in SOURCE_OPTIONS}
    proto = {k: v for k, v in pairs if k in protocol_options and k not in SOURCE_OPTIONS}
    rest = [(k, v) for k, v in pairs if k not in ours and k not in proto]
    accepted = pyserial_options(port)
    unknown = [k for k, _ in rest if accepted is not None and k not in accepted]
    if unknown:
        known = ", ".join(SOURCE_OPTIONS + tuple(protocol_options))
        raise ConfigError(
            f"unknown serial option {unknown[0]!r} for port {port!r} (protocol {protocol}); "
            f"options are: {known}{_theirs(port, accepted)}"
        )
    if rest:
        # pyserial URL flags such as ``ign_set_control`` take no value
        query_rest = "&".join(k if v == "" else urlencode({k: v}) for k, v in rest)
        port = f"{port}?{query_rest}"
    return port, ours, proto


def open_url(spec: str) -> SerialSource:
    """Open a :class:`SerialSource` from the ``serial:`` URL spec (see the module docstring).

    Raises
    ------
    ConfigError
        Unknown protocol or option, or a value breaking its rule.
    SourceError
        The port cannot be opened.
    """
    _require_serial()
    port, ours, proto = split_spec(spec)
    decoder = make_decoder(ours.get("protocol", "csv"), proto)
    options: dict[str, Any] = {}
    if "bytesize" in ours:
        options["bytesize"] = parse_int("bytesize", ours["bytesize"], minimum=5)
        if options["bytesize"] > 8:
            raise ConfigError(f"bytesize must be 5 to 8, got {ours['bytesize']!r}")
    if "parity" in ours:
        if ours["parity"].upper() not in ("N", "E", "O", "M", "S"):
            raise ConfigError(f"parity must be one of N, E, O, M, S, got {ours['parity']!r}")
        options["parity"] = ours["parity"].upper()
    if "stopbits" in ours:
        stop = parse_float("stopbits", ours["stopbits"])
        if stop not in (1, 1.5, 2):
            raise ConfigError(f"stopbits must be 1, 1.5 or 2, got {ours['stopbits']!r}")
        options["stopbits"] = int(stop) if stop != 1.5 else 1.5
    for flag in ("rtscts", "xonxoff"):
        if flag in ours:
            options[flag] = parse_bool(flag, ours[flag])
    kw: dict[str, Any] = {}
    if "baudrate" in ours:
        kw["baudrate"] = parse_int("baudrate", ours["baudrate"], minimum=1)
        if kw["baudrate"] > BAUDRATE_MAX:
            raise ConfigError(f"baudrate must be 1 to {BAUDRATE_MAX}, got {ours['baudrate']!r}")
    if "reconnect" in ours:
        kw["reconnect"] = parse_bool("reconnect", ours["reconnect"])
    for name in ("backoff", "backoff_max"):
        if name in ours:
            kw[name] = parse_float(name, ours[name], positive=True)
    if "command_gap" in ours:
        kw["command_gap"] = parse_float("command_gap", ours["command_gap"])
    if "strict" in ours:
        kw["strict"] = parse_bool("strict", ours["strict"])
    return SerialSource(port, decoder, serial_options=options, **kw)
