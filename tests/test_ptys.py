"""Pseudo-terminal plumbing (adapters.ptys): raw mode, queue depth, drained-ness."""

from __future__ import annotations

import os

from adapters.ptys import open_raw_pty, open_raw_pty_pair, queued_at, queued_bytes, wait_drained


def test_raw_pty_passes_bytes_unchanged_and_reports_the_queue():
    master, path = open_raw_pty()
    reader = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        data = b"a\nb\r\x03\x11\x13end"  # newline, CR, Ctrl-C, XON/XOFF: no translation
        os.write(master, data)
        assert wait_drained(master, timeout=0.0, quiet=0.0, poll=0.0) is False  # no time given
        got = b""
        while len(got) < len(data):
            got += os.read(reader, 100)
        assert got == data
        assert queued_at(path) == 0
        os.write(master, b"xyz")
        for _ in range(1000):  # the kernel hands bytes over asynchronously
            if queued_bytes(reader) == 3:
                break
            os.sched_yield()
        assert queued_at(path) == 3
        os.read(reader, 3)
        assert wait_drained(reader, timeout=30.0, quiet=0.05, poll=0.01)
    finally:
        os.close(reader)
        os.close(master)


def test_pair_keeps_the_slave_open():
    master, slave, path = open_raw_pty_pair()
    try:
        assert os.ttyname(slave) == path
        os.write(master, b"\n")
        assert os.read(slave, 10) == b"\n"
    finally:
        os.close(slave)
        os.close(master)
