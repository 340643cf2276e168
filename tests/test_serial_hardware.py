"""Optional check against a real device: set MLSSTREAM_SERIAL_PORT to a ``serial:`` spec.

Example: ``MLSSTREAM_SERIAL_PORT='/dev/ttyUSB0?protocol=nmea&baudrate=9600' python -m pytest
-m hardware tests/test_serial_hardware.py``.  Skipped otherwise (no hardware on CI).
"""

from __future__ import annotations

import os

import pytest

pytest.importorskip("serial")

import itertools

from adapters.serialport import open_url
from tests.fakes import Collector

SPEC = os.environ.get("MLSSTREAM_SERIAL_PORT")


@pytest.mark.hardware
@pytest.mark.skipif(not SPEC, reason="set MLSSTREAM_SERIAL_PORT to a serial: spec")
def test_real_device_yields_finite_increasing_samples():
    src = open_url(SPEC)
    col = Collector(src)
    assert col.wait_count(10, timeout=30), f"only {len(col.items)} samples; {src.stats}"
    samples = col.stop()
    assert all(s.is_finite for s in samples)
    by_tracker: dict[str, list[float]] = {}
    for s in samples:
        by_tracker.setdefault(s.tracker, []).append(s.t)
    assert all(all(b > a for a, b in itertools.pairwise(ts)) for ts in by_tracker.values())
