"""A fake SLCAN (Lawicel) USB-CAN adapter on a pseudo-terminal, for python-can's real
``slcan`` interface.

The device side of the pty acknowledges every command with ``\\r``, answers ``V`` and ``N``,
records the commands the host sends, and, once the host has opened the channel (``O``),
writes the queued frames as SLCAN lines (``t``/``T`` classic, ``d``/``D`` FD, ``b``/``B`` FD
with bit-rate switch, ``r``/``R`` remote).  :meth:`FakeSlcan.unplug` makes the device vanish
(both pty ends closed), :meth:`FakeSlcan.replug` brings up a new pty behind the same symlink,
like a USB adapter re-enumerated by udev under /dev/serial/by-id.
"""

from __future__ import annotations

import contextlib
import os
import queue
import select
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Self

import can

from adapters.emulate import slcan_line
from adapters.ptys import open_raw_pty_pair
from mlsstream.atomic import replace_symlink


class FakeSlcan:
    """A fake SLCAN device; use as a context manager.

    Parameters
    ----------
    link : Path, optional
        A symlink to create and keep pointing at the current pty (needed for replug).
    """

    def __init__(self, link: Path | None = None) -> None:
        self.link = link
        self.commands: list[bytes] = []
        self.opened = threading.Event()
        self.written = 0
        self._out: queue.Queue[bytes] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._plug()

    @property
    def path(self) -> str:
        """The device path the host should open (the symlink when given)."""
        return str(self.link) if self.link is not None else self._tty

    def _plug(self) -> None:
        self.master, self.slave, self._tty = open_raw_pty_pair()
        if self.link is not None:
            replace_symlink(self.link, self._tty)
        self.opened.clear()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(self.master,), daemon=True)
        self._thread.start()

    def _run(self, master: int) -> None:
        pending, is_open = b"", False
        while not self._stop.is_set():
            try:
                ready = select.select([master], [], [], 0.005)[0]
                if ready:
                    pending += os.read(master, 1024)
                    while b"\r" in pending:
                        cmd, pending = pending.split(b"\r", 1)
                        self.commands.append(cmd)
                        if cmd in (b"O", b"L"):
                            is_open = True
                            self.opened.set()
                        elif cmd == b"C":
                            is_open = False
                        os.write(master, {b"V": b"V1013\r", b"N": b"NA123\r"}.get(cmd, b"\r"))
                while is_open:
                    try:
                        line = self._out.get_nowait()
                    except queue.Empty:
                        break
                    os.write(master, line)
                    self.written += 1
            except OSError:
                return

    def send(self, frames: Iterable[can.Message]) -> None:
        """Queue frames; they are written once the host has opened the channel."""
        for msg in frames:
            self._out.put(slcan_line(msg))

    def send_raw(self, line: bytes) -> None:
        """Queue raw bytes (e.g. a malformed line), written in order with the frames."""
        self._out.put(line)

    def drained(self) -> bool:
        """True when every queued line has been written."""
        return self._out.empty()

    def unplug(self) -> None:
        """The device disappears: stop the thread and close both ends of the pty."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    def replug(self) -> None:
        """A new pty appears behind the same symlink (like a re-enumerated USB adapter)."""
        self._plug()

    def close(self) -> None:
        """Unplug and clean up."""
        self.unplug()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
