"""Pseudo-terminal plumbing shared by the device emulators and the test fakes.

A pty stands in for a serial device or a USB-CAN adapter: the master side plays
the device, a reader opens the slave path with real pyserial or python-can.
Used by :mod:`adapters.emulate`, :mod:`adapters.serialcapture` and the tests'
fake devices.  Two details every user needs (../shared/docs/protocols.md 3.4):

* raw mode is set before anything is written (no echo, no CR/LF mapping);
* the kernel moves bytes from the master to the slave's input queue
  asynchronously, so "the reader has read everything" means the queue has
  *stayed* empty for a while (:func:`wait_drained`), not one empty reading.

POSIX only; only the standard library is needed: no extra.
"""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import termios
import time
import tty


def open_raw_pty() -> tuple[int, str]:
    """Open a pseudo-terminal pair in raw mode and close our slave descriptor.

    While no reader holds the slave open the master then reports hang-up, which is
    how an emulator sees a reader arrive.

    Returns
    -------
    (master, path)
        The master descriptor and the slave's device path, which a reader opens.
    """
    master, slave = pty.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


def open_raw_pty_pair() -> tuple[int, int, str]:
    """Open a pseudo-terminal pair, both ends in raw mode, and keep both descriptors.

    For a device that watches the slave's queue itself (an SLCAN adapter).

    Returns
    -------
    (master, slave, path)
        Both descriptors and the slave's device path.
    """
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def queued_bytes(fd: int) -> int:
    """Bytes waiting in the input queue of the terminal ``fd`` (``FIONREAD``)."""
    return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]


def queued_at(path: str) -> int:
    """Bytes written to the pty slave ``path`` that its reader has not read yet."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        return queued_bytes(fd)
    finally:
        os.close(fd)


def wait_drained(fd: int, *, timeout: float, quiet: float, poll: float) -> bool:
    """Wait until the input queue of ``fd`` has stayed empty for ``quiet`` seconds.

    Parameters
    ----------
    fd : int
        A descriptor of the pty slave.
    timeout, quiet, poll : float
        Seconds: the longest wait, how long the queue must stay empty, the check period.

    Returns
    -------
    bool
        True once drained, False when ``timeout`` passed first.
    """
    now = time.monotonic()
    deadline, empty_since = now + timeout, None
    while now < deadline:
        if queued_bytes(fd):
            empty_since = None
        elif empty_since is None:
            empty_since = now
        elif now - empty_since >= quiet:
            return True
        time.sleep(poll)
        now = time.monotonic()
    return False
