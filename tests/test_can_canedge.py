"""Real-world check: a CANedge GNSS capture (ASAM MF4) and its DBC, from ../shared/data.

The files are read in place (never copied); the test skips when the folder or the ``mf4``
extra (asammdf) is absent.  Expected figures come from the folder's SOURCE.md.
"""

from __future__ import annotations

import itertools

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")
pytest.importorskip("pymap3d")
pytest.importorskip("asammdf")

import numpy as np

from adapters.canbus import CanSource, open_url
from adapters.canlog import read_log
from adapters.canmap import load_mapping

# gnss.dbc defines gnss_pos twice (ids 3 and 19); the capture uses 17-25 on bus 2.
GNSS_MAP = """
[can.map]
lat = { message = 19, signal = "Latitude" }
lon = { message = 19, signal = "Longitude" }
alt = { message = 20, signal = "Altitude" }
valid = [{ message = 19, signal = "PositionValid" }, { message = 20, signal = "AltitudeValid" }]
window = 0.05
tracker = "car"
"""
FILES = ("00000001-63BEF5CD.MF4", "00000002-63BEFDF9.MF4")


@pytest.fixture
def capture(shared_data, tmp_path):
    folder = shared_data("canedge_gnss")
    if not all((folder / f).is_file() for f in (*FILES, "gnss.dbc")):
        pytest.skip("canedge_gnss files are incomplete")
    toml = tmp_path / "gnss.toml"
    toml.write_text(GNSS_MAP)
    return folder, toml


def test_canedge_positions_form_the_described_drive(capture):
    folder, toml = capture
    mapping = load_mapping(toml, folder / "gnss.dbc")
    frames = itertools.chain.from_iterable(read_log(folder / f) for f in FILES)
    source = CanSource(mapping, frames=frames, channel=2)
    samples = list(source)

    # SOURCE.md: 7611 data frames, 346 position fixes at about 1 Hz over 359 s
    assert source.frames.received == 7611
    assert len(samples) == 346
    assert source.samples.incomplete == 0
    t = np.array([s.t for s in samples])
    p = np.array([s.position for s in samples])
    assert np.all(np.diff(t) > 0)
    assert np.median(np.diff(t)) == pytest.approx(1.006, abs=0.01)
    assert t[-1] - t[0] == pytest.approx(359.2, abs=0.2)

    # ENU about the first fix: E -8.7..41.1 m, N -2.1..130.5 m, Up 0..11.3 m
    assert p[0] == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert p.min(axis=0) == pytest.approx((-8.7, -2.1, 0.0), abs=0.3)
    assert p.max(axis=0) == pytest.approx((41.1, 130.5, 11.3), abs=0.3)

    # parked, then about 130 m north and back, then parked again
    rel = t - t[0]
    first, middle, last = rel < 90, (rel > 100) & (rel < 190), rel > 200
    assert np.abs(p[first, :2]).max() < 6.0
    assert p[middle, 1].max() > 120.0
    assert np.ptp(p[last, :2], axis=0).max() < 3.0
    assert np.hypot(*p[-1, :2]) < 5.0
    assert {s.tracker for s in samples} == {"car"}


def test_canedge_capture_through_the_url(capture):
    folder, toml = capture
    url = f"log:{folder / FILES[0]}?map={toml}&dbc={folder / 'gnss.dbc'}&channel=2&speed=0"
    with open_url(url) as source:
        samples = list(source)
    assert 150 < len(samples) < 200  # the first file covers t = 14.1 .. 184.7 s
    assert source.stats.rejected["other_channel"] > 0  # bus 1 diagnostics are not position
