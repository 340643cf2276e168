"""Fake devices for hardware-free tests: a serial device on a pty, and a sample collector.

``PtyDevice`` is the device side of a pseudo-terminal, reachable through a
stable symlink (like ``/dev/serial/by-id/...``), so that it can be unplugged
(pty closed, link removed: the host sees a real disconnect) and plugged in
again (a new pty behind the same path).  Tests write real protocol bytes with
``write``; the code under test opens ``device.path`` with real pyserial.

``Collector`` drains any iterable source in a background thread, so a test
can drive the fake device from its own thread and wait for counts, with
generous timeouts, never asserting on wall-clock time.

``random_cuts``, ``pieces`` and ``feed_checking_finite`` split byte streams the
way a serial port may deliver them, for the protocol decoder tests.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from adapters.ptys import open_raw_pty, queued_at
from mlsstream.atomic import replace_symlink

#: Generous default timeout for waits in tests (a loaded 2-core CI machine).
TIMEOUT = 20.0


class PtyDevice:
    """The device end of a pty behind the symlink ``directory/name``.

    Parameters
    ----------
    directory : Path
        Where the symlink goes (a test's ``tmp_path``).
    name : str
        Symlink name.
    """

    def __init__(self, directory: Path, name: str = "ttyFAKE0") -> None:
        self.link = Path(directory) / name
        self.host_ready = threading.Event()
        self._lock = threading.Lock()
        self._master = -1
        self.written = 0  # bytes written over all plugs
        self.plug()

    # -- plugging

    def plug(self) -> None:
        """Create a fresh pty (raw at once) and point the symlink at it."""
        master, device = open_raw_pty()  # POLLHUP on the master until the host opens it
        self.device = device
        with self._lock:
            self._master = master
        replace_symlink(self.link, device)

    def queued(self) -> int:
        """Bytes written to the host that it has not read yet."""
        return queued_at(self.device)

    def drain(self, until: Callable[[], bool] | None = None, timeout: float = TIMEOUT) -> None:
        """Wait until the host has read everything written (closing a pty drops unread bytes).

        Parameters
        ----------
        until : callable, optional
            Exact condition, e.g. ``lambda: source.bytes_read >= device.written``.
            Without it, wait until nothing is queued for the host in 5 checks
            20 ms apart: a pty hands written bytes over asynchronously, so one
            empty check right after a write proves nothing.
        """
        deadline = time.monotonic() + timeout
        empty = 0
        while (not until()) if until is not None else empty < 5:
            if time.monotonic() > deadline:
                raise TimeoutError("the host did not read what was written")
            time.sleep(0.02)
            if until is None:
                empty = empty + 1 if self.queued() == 0 else 0

    def unplug(self, drain: bool = True, until: Callable[[], bool] | None = None) -> None:
        """Close the pty and remove the symlink: the host's next read fails.

        With ``drain`` (default) wait first until the host has read what was
        written (see :meth:`drain`), so that a test knows which bytes it got.
        """
        if drain and self._master >= 0:
            self.drain(until)
        self.link.unlink(missing_ok=True)
        with self._lock:
            master, self._master = self._master, -1
        if master >= 0:
            with contextlib.suppress(OSError):
                os.close(master)

    close = unplug

    @property
    def path(self) -> str:
        """The stable path the host opens."""
        return str(self.link)

    # -- host state

    def mark_host_ready(self) -> None:
        """Pass as ``SerialSource(on_open=...)``: the host has opened (and flushed) the port."""
        self.host_ready.set()

    def wait_host_ready(self, timeout: float = TIMEOUT) -> None:
        """Wait for :meth:`mark_host_ready`, then clear it for the next (re)open."""
        if not self.host_ready.wait(timeout):
            raise TimeoutError("the host never opened the port")
        self.host_ready.clear()

    def host_has_open(self) -> bool:
        """True when some process has the slave side open (no POLLHUP on the master)."""
        with self._lock:
            if self._master < 0:
                return False
            poller = select.poll()
            poller.register(self._master, select.POLLHUP)
            events = poller.poll(0)
        return not any(ev & select.POLLHUP for _, ev in events)

    # -- I/O

    def write(self, data: bytes, timeout: float = TIMEOUT) -> None:
        """Write all of ``data`` to the host (blocking while the pty buffer is full)."""
        view = memoryview(data)
        deadline = time.monotonic() + timeout
        while view:
            with self._lock:
                master = self._master
            if master < 0:
                raise OSError("device is unplugged")
            _, writable, _ = select.select([], [master], [], 0.05)
            if writable:
                n = os.write(master, view)
                self.written += n
                view = view[n:]
            elif time.monotonic() > deadline:
                raise TimeoutError("the host stopped reading")

    def write_split(self, data: bytes, sizes: Iterable[int]) -> None:
        """Write ``data`` in pieces of the given sizes (cycled), to split records anywhere."""
        sizes = list(sizes)
        pos, k = 0, 0
        while pos < len(data):
            n = max(1, sizes[k % len(sizes)])
            self.write(data[pos : pos + n])
            pos += n
            k += 1

    def read(self, timeout: float = 1.0) -> bytes:
        """Bytes the host sent (commands), waiting up to ``timeout`` for the first."""
        with self._lock:
            master = self._master
        if master < 0:
            return b""
        readable, _, _ = select.select([master], [], [], timeout)
        if not readable:
            return b""
        try:
            return os.read(master, 4096)
        except OSError:  # EIO: nobody has the slave open
            return b""

    def read_until(self, marker: bytes, timeout: float = TIMEOUT) -> bytes:
        """Bytes the host sent, up to and including ``marker``."""
        got = b""
        deadline = time.monotonic() + timeout
        while marker not in got:
            if time.monotonic() > deadline:
                raise TimeoutError(f"host sent {got!r}, never {marker!r}")
            got += self.read(0.1)
        return got


class Collector:
    """Iterate a source in a background thread and keep what it yields.

    Parameters
    ----------
    source : iterable
        Anything iterable (a SerialSource); closed with ``close()`` by :meth:`stop`.
    """

    def __init__(self, source: Any) -> None:
        self.source = source
        self.items: list[Any] = []
        self.error: BaseException | None = None
        self._cond = threading.Condition()
        self.done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="Collector", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for item in self.source:
                with self._cond:
                    self.items.append(item)
                    self._cond.notify_all()
        except BaseException as err:  # noqa: BLE001 - re-raised by stop()/join()
            self.error = err
        finally:
            self.done.set()
            with self._cond:
                self._cond.notify_all()

    def wait_for(self, predicate: Callable[[list[Any]], bool], timeout: float = TIMEOUT) -> bool:
        """Wait until ``predicate(items)`` holds (or the source ends); return whether it holds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self.items):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.done.is_set():
                    return predicate(self.items)
                self._cond.wait(min(remaining, 0.1))
            return True

    def wait_count(self, n: int, timeout: float = TIMEOUT) -> bool:
        """Wait for at least ``n`` items."""
        return self.wait_for(lambda items: len(items) >= n, timeout)

    def stop(self, timeout: float = TIMEOUT) -> list[Any]:
        """Close the source, wait for the thread, re-raise its error; return the items."""
        self.source.close()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError("the source did not stop after close()")
        if self.error is not None:
            raise self.error
        return list(self.items)

    def join(self, timeout: float = TIMEOUT) -> list[Any]:
        """Wait for the source to end by itself; return the items."""
        if not self.done.wait(timeout):
            raise TimeoutError("the source did not end")
        if self.error is not None:
            raise self.error
        return list(self.items)


def stream_over_pty(
    directory: Path,
    decoder: Any,
    data: bytes,
    sizes: Iterable[int] = (1, 17, 3, 250, 64, 9),
    **source_options: Any,
) -> tuple[list[Any], Any]:
    """Send ``data`` from a fake device thread, split into ``sizes``, to a real SerialSource.

    The device starts once the host has opened the port, unplugs once the
    host has read every byte, and the source (``reconnect=False``) ends there.

    Returns
    -------
    (samples, source)
        What the source yielded, and the source (for ``stats``).
    """
    from adapters.serialport import SerialSource

    dev = PtyDevice(directory)
    errors: list[BaseException] = []
    holder: dict[str, Any] = {}

    def device() -> None:  # the fake device's own thread
        try:
            dev.wait_host_ready()
            dev.write_split(data, sizes)
            dev.unplug(until=lambda: holder["src"].bytes_read >= dev.written)
        except BaseException as err:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(err)
            dev.unplug(drain=False)

    thread = threading.Thread(target=device, name="PtyDevice", daemon=True)
    thread.start()
    src = SerialSource(
        dev.path, decoder, reconnect=False, on_open=dev.mark_host_ready, **source_options
    )
    holder["src"] = src
    try:
        samples = Collector(src).join()
        thread.join(TIMEOUT)
        if errors:
            raise errors[0]
        return samples, src
    finally:
        dev.unplug(drain=False)
        src.close()


def reconnect_over_pty(
    directory: Path, decoder: Any, before: bytes, after: bytes, n_before: int, n_total: int
) -> tuple[list[Any], Any, list[float]]:
    """Unplug the fake device mid-stream and plug it in again.

    Sends ``before`` (which must yield ``n_before`` samples), unplugs, lets
    the source fail to reopen a few times, plugs in a fresh pty behind the
    same path, sends ``after`` and waits for ``n_total`` samples.

    Returns
    -------
    (samples, source, waits)
        The samples, the source, and the back-off waits it asked for.
    """
    from adapters.serialport import SerialSource

    dev = PtyDevice(directory)
    waits: list[float] = []

    def sleep(seconds: float) -> None:
        waits.append(seconds)
        time.sleep(seconds)

    src = SerialSource(
        dev.path,
        decoder,
        on_open=dev.mark_host_ready,
        backoff=0.01,
        backoff_max=0.04,
        command_gap=0.0,
        sleep=sleep,
    )
    col = Collector(src)
    try:
        dev.wait_host_ready()
        dev.write(before)
        dev.unplug(until=lambda: src.bytes_read >= dev.written)
        if not col.wait_count(n_before):
            raise AssertionError(f"got {len(col.items)} of {n_before} samples before the unplug")
        col.wait_for(lambda _: len(waits) >= 4)
        read_before = src.bytes_read
        dev.plug()
        dev.wait_host_ready()
        dev.write(after)
        dev.drain(until=lambda: src.bytes_read - read_before >= len(after))
        col.wait_count(n_total)
        return col.stop(), src, waits
    finally:
        dev.unplug(drain=False)
        src.close()


# --------------------------------------------------------------------------- byte streams


def random_cuts(data: bytes, rng: Any, n: int) -> list[bytes]:
    """``data`` cut at ``n`` distinct random places (``rng``: a numpy Generator)."""
    cuts = sorted(rng.choice(len(data), size=n, replace=False))
    return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]


def pieces(data: bytes, size: int) -> list[bytes]:
    """``data`` in consecutive pieces of ``size`` bytes (the last may be shorter)."""
    return [data[i : i + size] for i in range(0, len(data), size)]


def feed_checking_finite(decoder: Any, chunks: Iterable[bytes]) -> None:
    """Feed ``chunks`` to a protocol decoder, asserting every sample is finite; then flush."""
    for chunk in chunks:
        assert all(s.is_finite for s in decoder.feed(chunk, 0.0).samples)
    decoder.flush(0.0)
