"""Raw serial captures: a file format, a recorder from a live port, and a player into a pty.

Replay without hardware: record the bytes a device sends, with their arrival
times, then play them back into a pseudo-terminal at the original pacing (or
faster) and point :class:`adapters.serialport.SerialSource` at the pty.  The
adapter code is then the same live and in tests.

Capture file format (``.mlscap``), little-endian::

    magic      8 bytes   b"MLSCAP1\\n"
    meta_len   uint32    length of the metadata
    meta       UTF-8 JSON object: {"port": ..., "baudrate": ..., ...} (informational)
    records    repeated: t float64 (seconds since the capture started, non-decreasing)
                         n uint32, then n raw bytes as one read returned them

A file cut short (recorder killed) is read up to its last complete record
(``Capture.truncated`` is then True).  Files are written atomically: to a
temporary file beside the target, moved into place on close.

Extra: ``serial`` (pyserial) for :func:`record`; the rest is standard library
(:class:`PtyPlayer` needs a POSIX system; the file format works everywhere).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

from mlsstream.atomic import commit_temp, replace_symlink, temp_beside
from mlsstream.errors import AdapterUnavailableError, ConfigError, InputError, SourceError

MAGIC = b"MLSCAP1\n"
_RECORD = struct.Struct("<dI")
_U32 = struct.Struct("<I")


@dataclass(frozen=True, slots=True)
class Chunk:
    """Bytes as one read returned them.

    Attributes
    ----------
    t : float
        Arrival time in seconds since the capture started.
    data : bytes
        The raw bytes.
    """

    t: float
    data: bytes


@dataclass
class Capture:
    """A capture read back from a file.

    Attributes
    ----------
    meta : dict
        The metadata written by the recorder.
    chunks : list of Chunk
        The records, in order.
    truncated : bool
        The file ended inside a record (the partial record was dropped).
    retimed : int
        Records whose host time was not finite or went back (a damaged file): their
        bytes are kept, at the previous record's time (0 for the first).
    """

    meta: dict[str, Any]
    chunks: list[Chunk] = field(default_factory=list)
    truncated: bool = False
    retimed: int = 0

    @property
    def data(self) -> bytes:
        """All bytes, concatenated."""
        return b"".join(c.data for c in self.chunks)

    @property
    def duration(self) -> float:
        """Time of the last chunk, seconds (0 when empty)."""
        return self.chunks[-1].t if self.chunks else 0.0


class CaptureWriter:
    """Write a capture file atomically (temp file + ``os.replace`` on :meth:`close`).

    Parameters
    ----------
    path : str or Path
        Target file.
    meta : dict, optional
        Informational metadata (JSON-serialisable).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.mlscap"
    >>> with CaptureWriter(p, {"port": "loop://"}) as w:
    ...     w.write(0.0, b"abc")
    ...     w.write(0.5, b"def")
    >>> cap = read_capture(p)
    >>> cap.data, cap.duration, cap.meta["port"]
    (b'abcdef', 0.5, 'loop://')
    """

    def __init__(self, path: str | Path, meta: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self._tmp = temp_beside(self.path)
        self._file = open(self._tmp, "wb")  # noqa: SIM115 - closed by close() or discard()
        meta_bytes = json.dumps(meta or {}, sort_keys=True).encode("utf-8")
        self._file.write(MAGIC + _U32.pack(len(meta_bytes)) + meta_bytes)
        self._last_t = 0.0
        self.chunks = 0
        self.bytes = 0

    def write(self, t: float, data: bytes) -> None:
        """Append one chunk that arrived ``t`` seconds after the start (non-decreasing)."""
        if not math.isfinite(t) or t < self._last_t:
            raise ValueError(f"t must be finite and non-decreasing, got {t} after {self._last_t}")
        self._last_t = t
        self._file.write(_RECORD.pack(t, len(data)) + data)
        self.chunks += 1
        self.bytes += len(data)

    def close(self) -> None:
        """Finish the file and move it into place."""
        if self._file.closed:
            return
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        commit_temp(self._tmp, self.path)

    def discard(self) -> None:
        """Abandon the file (the target is left untouched)."""
        if not self._file.closed:
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()


def write_capture(
    path: str | Path, chunks: Iterable[Chunk], meta: dict[str, Any] | None = None
) -> None:
    """Write chunks to a capture file (atomically)."""
    with CaptureWriter(path, meta) as w:
        for c in chunks:
            w.write(c.t, c.data)


def read_capture(path: str | Path) -> Capture:
    """Read a capture file.

    Raises
    ------
    InputError
        Not a capture file (wrong magic or metadata).
    """
    raw = Path(path).read_bytes()
    if not raw.startswith(MAGIC) or len(raw) < len(MAGIC) + 4:
        raise InputError("not an mlsstream serial capture (bad magic)", source=str(path))
    (meta_len,) = _U32.unpack_from(raw, len(MAGIC))
    off = len(MAGIC) + 4
    try:
        meta = json.loads(raw[off : off + meta_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"capture metadata is not JSON ({err})", source=str(path)) from None
    off += meta_len
    cap = Capture(meta if isinstance(meta, dict) else {})
    while off < len(raw):
        if len(raw) - off < _RECORD.size:
            cap.truncated = True
            break
        t, n = _RECORD.unpack_from(raw, off)
        off += _RECORD.size
        if len(raw) - off < n:
            cap.truncated = True
            break
        last = cap.chunks[-1].t if cap.chunks else 0.0
        if not (math.isfinite(t) and t >= last):  # a NaN host time became a sample time
            t = last
            cap.retimed += 1
        cap.chunks.append(Chunk(t, raw[off : off + n]))
        off += n
    return cap


def chunks_from_bytes(
    data: bytes, *, baudrate: int | None = None, chunk_size: int = 64
) -> list[Chunk]:
    """Split raw bytes (e.g. a receiver log without timing) into chunks paced at a baud rate.

    Parameters
    ----------
    data : bytes
        The byte stream.
    baudrate : int, optional
        Pace as a serial line would (10 bits per byte); None puts every chunk at t = 0.
    chunk_size : int
        Bytes per chunk.

    Examples
    --------
    >>> [(c.t, c.data) for c in chunks_from_bytes(b"abcdef", baudrate=10, chunk_size=4)]
    [(0.0, b'abcd'), (4.0, b'ef')]
    """
    if chunk_size < 1:
        raise ConfigError(f"chunk_size must be at least 1, got {chunk_size}")
    per_byte = 0.0 if baudrate is None else 10.0 / baudrate
    return [Chunk(i * per_byte, data[i : i + chunk_size]) for i in range(0, len(data), chunk_size)]


def strip_comment_header(data: bytes) -> bytes:
    """Drop leading ``#`` comment lines (as in the gpsd regression captures).

    Examples
    --------
    >>> strip_comment_header(b"# Name: x\\n#\\n$GPGGA,...\\r\\n")
    b'$GPGGA,...\\r\\n'
    """
    while data.startswith(b"#"):
        nl = data.find(b"\n")
        data = b"" if nl < 0 else data[nl + 1 :]
    return data


def play(
    chunks: Iterable[Chunk],
    write: Callable[[bytes], Any],
    *,
    speed: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], Any] = time.sleep,
    stop: threading.Event | None = None,
) -> int:
    """Write chunks at their original pacing (divided by ``speed``), on absolute deadlines.

    Chunk *i* is written at ``start + t_i / speed``, where ``start`` is the
    clock at the call, so delays do not accumulate.  ``speed=math.inf`` writes
    as fast as ``write`` accepts.

    Parameters
    ----------
    chunks : iterable of Chunk
        What to write.
    write : callable
        Takes bytes (e.g. ``os.write`` bound to a pty master).
    speed : float
        Playback rate; positive (``math.inf`` for no pacing).
    clock, sleep : callable
        Injectable time source and wait, for tests.
    stop : threading.Event, optional
        Ends playback early when set.

    Returns
    -------
    int
        Bytes written.

    Examples
    --------
    >>> now = [0.0]; waits = []
    >>> def fake_sleep(s): waits.append(s); now[0] += s
    >>> out = []
    >>> play([Chunk(0.0, b"a"), Chunk(1.0, b"b"), Chunk(1.5, b"c")], out.append,
    ...      speed=2.0, clock=lambda: now[0], sleep=fake_sleep)
    3
    >>> waits
    [0.5, 0.25]
    """
    if not speed > 0:
        raise ConfigError(f"speed must be positive, got {speed}")
    start = clock()
    written = 0
    for chunk in chunks:
        if stop is not None and stop.is_set():
            break
        if math.isfinite(speed):
            delay = start + chunk.t / speed - clock()
            if delay > 0:
                sleep(delay)
        write(chunk.data)
        written += len(chunk.data)
    return written


def record(
    port: str,
    path: str | Path,
    *,
    baudrate: int = 115200,
    duration: float | None = None,
    max_bytes: int | None = None,
    stop: threading.Event | None = None,
    read_timeout: float = 0.1,
    clock: Callable[[], float] = time.monotonic,
    on_open: Callable[[], Any] | None = None,
) -> Capture:
    """Record what a live port sends into a capture file.

    Recording ends after ``duration`` seconds, after ``max_bytes``, when
    ``stop`` is set, when the port disappears, or on Ctrl-C (KeyboardInterrupt,
    raised again once the file is in place); the file is written in all these
    cases (atomically).

    Parameters
    ----------
    port : str
        Device path or pyserial URL.
    path : str or Path
        Capture file to write.
    baudrate : int
        Bits per second.
    duration : float, optional
        Seconds to record, by ``clock``.
    max_bytes : int, optional
        Stop after at least this many bytes.
    stop : threading.Event, optional
        Stop when set.
    read_timeout : float
        Longest blocking read, seconds.
    clock : callable
        Time source of the arrival times.
    on_open : callable, optional
        Called once the port is open (a fake device may start sending then).

    Returns
    -------
    Capture
        What was written (``meta``, ``chunks``).

    Raises
    ------
    SourceError
        The port cannot be opened.
    """
    try:
        import serial
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise AdapterUnavailableError("the serial recorder (pyserial)", "serial") from err
    from adapters.serialport import check_url_options  # imports pyserial too

    check_url_options(port)  # pyserial's own message loses a misspelt option's name
    try:
        ser = serial.serial_for_url(port, baudrate=baudrate, timeout=read_timeout)
    except (serial.SerialException, OSError) as err:
        raise SourceError(f"cannot open serial port {port!r}: {err}") from err
    except (ValueError, OverflowError) as err:  # OverflowError: a baud rate beyond a C int
        raise ConfigError(f"serial port {port!r}: {err}") from err
    meta = {"port": port, "baudrate": baudrate, "format": "mlsstream serial capture 1"}
    cap = Capture(meta)
    t0 = clock()
    if on_open is not None:
        on_open()
    interrupted: KeyboardInterrupt | None = None
    with ser, CaptureWriter(path, meta) as writer:
        try:
            while not (stop is not None and stop.is_set()):
                if duration is not None and clock() - t0 >= duration:
                    break
                try:
                    data = ser.read(max(1, ser.in_waiting))
                except (serial.SerialException, OSError):
                    break  # the device went away: keep what was recorded
                if data:
                    t = max(clock() - t0, cap.chunks[-1].t if cap.chunks else 0.0)
                    writer.write(t, data)
                    cap.chunks.append(Chunk(t, data))
                    if max_bytes is not None and writer.bytes >= max_bytes:
                        break
        except KeyboardInterrupt as err:  # Ctrl-C ends a recording as stop does: keep it
            interrupted = err
    if interrupted is not None:
        raise interrupted  # after the file is in place
    return cap


class PtyPlayer:
    """Play chunks into a fresh pseudo-terminal, for a serial source to read.

    Creates a pty (raw mode at once) and, optionally, a symlink naming it.
    :meth:`start` plays in a thread: it waits until a reader has opened the
    pty (and until ``ready`` is set, when given: pyserial flushes input right
    after opening, so a caller's "port open" signal is the safe start), plays
    the chunks with :func:`play`, waits until the reader has read them all,
    then closes the pty, which the reader sees as a disconnect: the end of
    the stream.

    Parameters
    ----------
    chunks : iterable of Chunk
        What to play.
    speed : float
        Playback rate (``math.inf``: as fast as the reader takes it).
    link : str or Path, optional
        Symlink to create pointing at the pty's device path.
    ready : threading.Event, optional
        Extra start condition (set it from ``SerialSource(on_open=...)``).
    open_timeout : float
        Longest wait for the reader, seconds.
    clock, sleep : callable
        Passed to :func:`play`.
    """

    def __init__(
        self,
        chunks: Iterable[Chunk],
        *,
        speed: float = 1.0,
        link: str | Path | None = None,
        ready: threading.Event | None = None,
        open_timeout: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Any] = time.sleep,
    ) -> None:
        self.chunks = list(chunks)
        self.speed = speed
        self.ready = ready
        self.open_timeout = open_timeout
        self.clock = clock
        self.sleep = sleep
        from adapters.ptys import open_raw_pty

        # no slave descriptor of ours: the master reports POLLHUP until a reader opens it
        self._master, self.device = open_raw_pty()
        self.link = Path(link) if link is not None else None
        if self.link is not None:
            replace_symlink(self.link, self.device)
        self.stop = threading.Event()
        self.written = 0
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._close_lock = threading.Lock()

    @property
    def path(self) -> str:
        """The path a reader should open (the symlink when one was asked for)."""
        return str(self.link) if self.link is not None else self.device

    def wait_reader(self, timeout: float) -> bool:
        """Wait until some process has the pty open; False on timeout or stop."""
        import select

        poller = select.poll()
        poller.register(self._master, select.POLLHUP)
        deadline = time.monotonic() + timeout
        while not self.stop.is_set():
            events = poller.poll(50)
            if not any(ev & select.POLLHUP for _, ev in events):
                return True
            if time.monotonic() > deadline:
                return False
        return False

    def _queued(self) -> int:
        from adapters.ptys import queued_at

        return queued_at(self.device)

    def drain(self, timeout: float) -> bool:
        """Wait until the reader has read everything written; False on timeout or stop.

        Closing a pty discards what its reader has not read yet, so the player
        lingers here before closing.
        """
        deadline = time.monotonic() + timeout
        empty = 0
        while not self.stop.is_set() and empty < 5:  # a pty hands bytes over asynchronously
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
            empty = empty + 1 if self._queued() == 0 else 0
        return True

    def _write(self, data: bytes) -> None:
        import select

        view = memoryview(data)
        while view and not self.stop.is_set():
            _, writable, _ = select.select([], [self._master], [], 0.1)
            if writable:
                n = os.write(self._master, view)
                view = view[n:]

    def _run(self) -> None:
        try:
            if not self.wait_reader(self.open_timeout):
                return
            if self.ready is not None and not self.ready.wait(self.open_timeout):
                return
            self.written = play(
                self.chunks,
                self._write,
                speed=self.speed,
                clock=self.clock,
                sleep=self.sleep,
                stop=self.stop,
            )
            self.drain(self.open_timeout)
        except OSError as err:  # the reader went away
            self.error = err
        finally:
            self.close()

    def start(self) -> PtyPlayer:
        """Play in a background thread; returns self."""
        self._thread = threading.Thread(target=self._run, name="PtyPlayer", daemon=True)
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> bool:
        """Wait for playback to end; True when it has."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def close(self) -> None:
        """Stop playing and close the pty (the reader sees a disconnect)."""
        self.stop.set()
        with self._close_lock:
            if self._master >= 0:
                with contextlib.suppress(OSError):
                    os.close(self._master)
                self._master = -1
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        self.join(5.0)


def iter_chunks(path: str | Path) -> Iterator[Chunk]:
    """Iterate the chunks of a capture file."""
    yield from read_capture(path).chunks


class CaptureSource:
    """Decode a capture offline, as a source: no pty, no pacing, fully repeatable.

    Each chunk's capture time stands in for the host read time, so samples
    without a device timestamp get the times at which their bytes arrived
    while recording (seconds since the capture started).

    Parameters
    ----------
    capture : Capture, str or Path
        A capture, or the path of a capture file.
    decoder : Decoder
        Any protocol decoder (see :func:`adapters.serialport.make_decoder`).

    Examples
    --------
    >>> from adapters.csvlines import CsvDecoder
    >>> cap = Capture({}, [Chunk(0.25, b"1,2,"), Chunk(0.5, b"3\\n4,5,6\\n")])
    >>> [(s.t, s.position) for s in CaptureSource(cap, CsvDecoder())]
    [(0.5, (1.0, 2.0, 3.0)), (0.5000000000000001, (4.0, 5.0, 6.0))]
    """

    def __init__(self, capture: Capture | str | Path, decoder: Any) -> None:
        from mlsstream.sources import SourceStats

        self.capture = capture if isinstance(capture, Capture) else read_capture(capture)
        self.decoder = decoder
        self.stats = SourceStats()
        self._closed = False

    def _account(self, decoded: Any) -> list[Any]:
        for reason in decoded.rejects:
            self.stats.reject(reason)
        for _ in decoded.samples:
            self.stats.accept()
        return decoded.samples

    def __iter__(self) -> Iterator[Any]:
        t = 0.0
        for chunk in self.capture.chunks:
            if self._closed:
                return
            t = chunk.t
            yield from self._account(self.decoder.feed(chunk.data, t))
        yield from self._account(self.decoder.flush(t))

    def close(self) -> None:
        """Stop iteration at the next chunk."""
        self._closed = True
