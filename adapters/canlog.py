"""Replay of python-can log files with ``MessageSync``-style pacing.

URL (through :func:`adapters.canbus.open_url`)::

    can:log:PATH?map=MAP.toml[&dbc=DBC][&speed=1][&channel=N][&max_gap=S]
    can:log:PATH?raw=int16mm|float32[&id=0x310][&speed=0]

Formats are python-can's ``LogReader``: candump ``.log``, Vector ``.asc`` and ``.blf``,
``.csv``, ``.db``, ``.trc``, and ASAM ``.mf4`` with the ``mf4`` extra (asammdf); any of them may be
gzip-compressed (``.log.gz``).  Frames keep their recorded timestamps, so replaying at any speed
yields the same samples at the same sample times as the live bus did.

The text formats (candump ``.log``, ``.asc``, ``.trc``, ``.csv``) are read line by line: a
line that is not UTF-8 (``not_utf8``) or that python-can's parser fails on
(``malformed_frame``) is counted and skipped, and the replay goes on with a new reader that is
given the lines before the file's first frame again (its header: ASC base and time format,
TRC version and columns, the CSV column line) and then the lines after the bad one.  A TRC
frame line with too few columns, which python-can only logs, is counted the same way.  Lines
python-can's parsers skip as not frames (comments, ASC events and lines that match none of its
frame patterns) are not counted.  A fault python-can finds in a file's header (a TRC 2.x file
without its column list, or with it cut in two), any fault inside the binary formats (``.blf``,
``.db``, ``.mf4``) and a damaged compressed file (a BLF block, a gzip file cut short) is an
:class:`~mlsstream.errors.InputError` naming the file ("malformed CAN log" or "damaged CAN
log"), raised after the frames before the fault.

Pacing (:func:`paced`) is :func:`adapters.replay.paced`'s: absolute deadlines, ``start + (t_i -
t_0) / speed``, so a late wake-up never accumulates drift, and one frame stamped far ahead of its
neighbours is not waited for; the clock and the sleep function are injectable for tests.

Requires the ``can`` extra (``mf4`` for ``.mf4`` files).
"""

from __future__ import annotations

import gzip
import struct
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from adapters import replay
from mlsstream.errors import AdapterUnavailableError, ConfigError, InputError

try:
    import can
except ImportError as _err:  # pragma: no cover - depends on the environment
    raise AdapterUnavailableError("CAN log replay", "can") from _err


class _TRCReader(can.TRCReader):
    """python-can's TRC reader, except that a frame line with too few columns raises
    ``ValueError`` (python-can logs it and skips it), so that it is counted as a malformed
    line like the other text formats' are.  ``_parse_line`` is python-can 4.6's without its
    ``except IndexError``; should a later python-can not have the attributes it reads,
    python-can's own is used."""

    def _parse_line(self, line: str) -> can.Message | None:
        try:
            parse, columns = self._parse_cols, self._num_columns
        except AttributeError:  # pragma: no cover - another python-can
            return super()._parse_line(line)
        try:
            return parse(tuple(line.split(maxsplit=columns)))
        except IndexError as err:
            raise ValueError(f"too few columns in {line!r}") from err


#: The text formats, read line by line (see the module notes): ending -> python-can reader.
TEXT_READERS: dict[str, type[can.io.generic.TextIOMessageReader]] = {
    ".log": can.CanutilsLogReader,
    ".asc": can.ASCReader,
    ".trc": _TRCReader,
    ".csv": can.CSVReader,
}


def read_log(
    path: str | Path, *, reject: Callable[[str], None] | None = None
) -> Iterator[can.Message]:
    """Yield the frames of a python-can log file, in file order.

    Parameters
    ----------
    path : str or Path
        The log; its ending names the format.
    reject : callable, optional
        ``reject(reason)`` counts a text log's line that is skipped (``not_utf8``,
        ``malformed_frame``).  Without it such a line is an :class:`InputError`.

    Raises
    ------
    InputError
        The file is missing, its format is not one python-can reads, or (without
        ``reject``) a text log's line is malformed; raised by the iteration where the
        fault is only found there.
    AdapterUnavailableError
        An ``.mf4`` file without the ``mf4`` extra.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("CAN log not found", source=str(path))
    name = path.name.lower().removesuffix(".gz")
    suffix = Path(name).suffix
    reader_type = TEXT_READERS.get(suffix)
    if reader_type is not None:
        frames = _text_log(path, reader_type, reject)
    else:
        try:
            reader = can.LogReader(path)
        except ImportError as err:
            raise AdapterUnavailableError(f"reading {path.suffix} CAN logs", "mf4") from err
        except ValueError as err:  # unknown suffix
            raise InputError(f"unsupported CAN log format: {err}", source=str(path)) from err
        frames = _drain(reader, path)
    return _as_recorded(frames) if suffix in COUNTED_FROM_ZERO else frames


#: Formats whose channels python-can's reader counts from 0 (``int(recorded) - 1``): Vector's
#: ASC and BLF number them from 1, as CANalyzer shows them and as ``channel=N`` means them.
COUNTED_FROM_ZERO = (".asc", ".blf")


def _as_recorded(frames: Iterator[can.Message]) -> Iterator[can.Message]:
    """The frames with the channel numbers of the file (python-can's plus one)."""
    for message in frames:
        if isinstance(message.channel, int):
            message.channel += 1
        yield message


#: What python-can's parsers raise on a malformed line or header (a bad number, a missing
#: column or key, a time out of range).
PARSE_ERRORS = (ValueError, IndexError, KeyError, OverflowError)
#: ... and what a damaged binary or compressed file raises (BLF's zlib blocks and structs,
#: a gzip file cut short).
DAMAGE_ERRORS = (struct.error, zlib.error, EOFError, gzip.BadGzipFile)


def _drain(reader: can.MessageReader, path: Path) -> Iterator[can.Message]:
    with reader:
        try:
            yield from reader
        except DAMAGE_ERRORS as err:
            raise InputError(f"damaged CAN log: {_why(err)}", source=str(path)) from err
        except PARSE_ERRORS as err:  # UnicodeDecodeError is a ValueError
            raise InputError(f"malformed CAN log: {_why(err)}", source=str(path)) from err


def _why(err: BaseException) -> str:
    """The error's text, with its type where the text alone says little (``KeyError: 'T'``)."""
    text = str(err)
    if isinstance(err, ValueError) and text:
        return text
    kind = type(err)
    name = kind.__name__ if kind.__module__ in ("builtins", "gzip") else f"{kind.__module__}.{kind.__name__}"
    return f"{name}: {text}"


#: Lines kept of a text log's start before its first frame, to give again to a new reader:
#: headers are a few lines; a log whose first thousands of lines are events or comments
#: (none of them a frame, so giving them again yields nothing) keeps only its first ones.
PREAMBLE_LINES = 1000


class _Lines:
    """The text lines of a log, each line that is not UTF-8 counted and skipped; the
    lines before the file's first frame (``preamble``) are given again first to each
    reader after the first (see :func:`_text_log`)."""

    def __init__(self, raw: Iterable[bytes], path: Path, reject: Callable[[str], None] | None):
        self._raw = iter(raw)
        self.path = path
        self.reject = reject
        self.number = 0  # of the file's line read last
        self.preamble: list[str] | None = None  # known once a frame is read or a line fails
        self.read: list[str] = []  # the file's lines read until then (PREAMBLE_LINES at most)
        self._capped = False  # a line was read and not kept in ``read``
        self._again: Iterator[str] = iter(())

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        again = next(self._again, None)
        if again is not None:
            return again
        while True:
            line = next(self._raw)
            self.number += 1
            try:
                text = line.decode("utf-8")
            except UnicodeDecodeError:
                self.bad("not_utf8", "not UTF-8 text")
                continue
            if self.preamble is None:
                if len(self.read) < PREAMBLE_LINES:
                    self.read.append(text)
                else:
                    self._capped = True
            return text

    def close(self) -> None:
        """Nothing: python-can's reader closes its file at its end; the file is ours."""

    def framed(self) -> None:
        """A frame was read: the lines before its line are the preamble."""
        if self.preamble is None:  # the frame's (or failed) line is the last read
            self.preamble = self.read if self._capped else self.read[:-1]
            self.read = []

    def restart(self) -> int:
        """Give the preamble again before the file's next line; the file's line number."""
        self.framed()  # a line failed: the lines before it are the preamble
        self._again = iter(self.preamble or ())
        return self.number

    def bad(self, reason: str, detail: str) -> None:
        if self.reject is None:
            raise InputError(detail, source=str(self.path), line=self.number)
        self.reject(reason)


def _text_log(
    path: Path,
    reader_type: type[can.io.generic.TextIOMessageReader],
    reject: Callable[[str], None] | None,
) -> Iterator[can.Message]:
    """The frames of a text log; python-can's reader ends at its first malformed line,
    so a new one, given the file's preamble again, takes up the lines after it."""
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    with opener(path, "rb") as raw:
        lines = _Lines(raw, path, reject)
        restarted_at = -1
        while True:
            try:
                for message in reader_type(lines):  # type: ignore[arg-type]
                    lines.framed()
                    yield message
                return
            except InputError:  # a line that is not UTF-8, without ``reject``
                raise
            except DAMAGE_ERRORS as err:  # the compressed file itself: no line to skip
                raise InputError(f"damaged CAN log: {_why(err)}", source=str(path)) from err
            except PARSE_ERRORS as err:
                if lines.number == restarted_at:  # the preamble alone fails: not a line's fault
                    raise InputError(f"malformed CAN log: {_why(err)}", source=str(path)) from err
                lines.bad("malformed_frame", f"not a frame python-can reads: {_why(err)}")
                restarted_at = lines.restart()


def paced(
    messages: Iterable[can.Message],
    speed: float = 1.0,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    max_gap: float | None = None,
) -> Iterator[can.Message]:
    """Yield messages no earlier than their recorded time, scaled by ``speed``
    (:func:`adapters.replay.paced` on the frames' ``timestamp``).

    Parameters
    ----------
    messages : iterable of can.Message
        Frames with ``timestamp`` in seconds; a step back is replayed at once, and so is
        one frame stamped far ahead of its neighbours.
    speed : float
        1 = original timing, 2 = twice as fast; 0 or ``inf`` = no waiting.
    clock, sleep : callables
        Monotonic clock in seconds and the sleep function (inject fakes in tests).
    max_gap : float, optional
        Recorded gaps longer than this many seconds are shortened to it (like ``MessageSync``'s
        ``skip``), so a logger paused for minutes does not stall the replay.

    Examples
    --------
    >>> now = [0.0]
    >>> frames = [can.Message(timestamp=t) for t in (10.0, 10.5, 12.0)]
    >>> out = [now[0] for _ in paced(frames, 2.0, clock=lambda: now[0],
    ...                                sleep=lambda d: now.__setitem__(0, now[0] + d))]
    >>> out
    [0.0, 0.25, 1.0]
    """
    if not speed >= 0:
        raise ConfigError(f"speed must be >= 0 (0 = as fast as possible), got {speed}")
    if max_gap is not None and not max_gap > 0:
        raise ConfigError(f"max_gap must be positive seconds, got {max_gap}")
    if speed == 0 or speed == float("inf"):
        return iter(messages)
    return replay.paced(
        messages, speed, clock=clock, sleep=sleep, max_gap=max_gap, time_of=_frame_time
    )


def _frame_time(message: can.Message) -> float:
    return message.timestamp


def send_log(messages: Iterable[can.Message], bus: can.BusABC) -> int:
    """Send every message to ``bus`` (e.g. ``paced(read_log(path))`` to emulate a device).

    Returns the number of frames sent.
    """
    n = 0
    for msg in messages:
        bus.send(msg)
        n += 1
    return n
