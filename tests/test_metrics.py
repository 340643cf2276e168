"""Metrics on cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from mlsstream import metrics


def _circle(n=400, rate=100.0, radius=0.2, omega=2.0):
    t = np.arange(n) / rate
    p = np.column_stack([radius * np.cos(omega * t), radius * np.sin(omega * t), 0 * t])
    return t, p


def test_rmse_of_constant_offset():
    p = np.zeros((10, 3))
    y = p + np.array([0.003, 0.004, 0.0])
    assert metrics.rmse(y, p) == pytest.approx(0.005)
    assert np.isnan(metrics.rmse(y, p, np.zeros(10, bool)))


def test_jitter_pools_segments_about_their_own_means():
    y = np.zeros((8, 3))
    y[:4, 0] = [1.0, -1.0, 1.0, -1.0]  # mean 0, deviation 1
    y[4:, 0] = 10.0 + np.array([2.0, -2.0, 2.0, -2.0])  # mean 10, deviation 2
    still = np.ones(8, bool)
    still[4] = False  # splits into two runs; second run is y[5:8]
    dev2 = np.sum((y[5:, 0] - y[5:, 0].mean()) ** 2)
    expect = np.sqrt((4 * 1.0 + dev2) / 7)
    assert metrics.jitter(y, still) == pytest.approx(expect)


@pytest.mark.parametrize("delay", [0.0, 2.4, 5.0])
def test_lag_recovers_a_fractional_delay(delay):
    rate = 120.0
    t = np.arange(600) / rate

    def path(tt):
        return np.column_stack([np.sin(2.1 * tt), 0.5 * np.cos(1.3 * tt), 0.2 * tt])

    y = path(t - delay / rate)
    got = metrics.lag(y, path(t), t, t > 0.5)
    assert got * rate == pytest.approx(delay, abs=0.05)


def test_accel_error_of_added_parabola():
    n = 50
    p = np.random.default_rng(1).normal(size=(n, 3))
    k = np.arange(n)[:, None]
    y = p + 0.001 * k**2 * np.array([[0.6, 0.8, 0.0]])  # second difference 0.002 per frame^2
    assert metrics.accel_error(y, p) == pytest.approx(0.002)
    valid = np.ones(n, bool)
    valid[10] = False
    y2 = y.copy()
    y2[10] += 1.0  # a frame next to an invisible one does not count
    assert metrics.accel_error(y2, p, valid) == pytest.approx(0.002)


def test_track_split_separates_radial_and_tangential_offsets():
    t, p = _circle()
    radial = p / 0.2
    tangent = np.column_stack([-radial[:, 1], radial[:, 0], 0 * t])
    tan, norm = metrics.track_split(p + 0.001 * radial, p, t)
    assert tan == pytest.approx(0.0, abs=1e-5)
    assert norm == pytest.approx(0.001, rel=1e-3)
    tan, norm = metrics.track_split(p + 0.002 * tangent, p, t)
    assert tan == pytest.approx(0.002, rel=1e-3)
    assert norm == pytest.approx(0.0, abs=2e-5)


def test_corner_error_position_and_angle():
    s = np.linspace(0, 1, 21)
    p = np.vstack([np.column_stack([s, 0 * s, 0 * s]),
                   np.column_stack([1 + 0 * s[1:], s[1:], 0 * s[1:]])])  # 90 degree turn at 20
    y = p.copy()
    y[20] += [0.0, 0.003, 0.004]
    worst, angle = metrics.corner_error(p, p, [20], half_width=5)
    assert worst == 0.0
    assert angle == pytest.approx(0.0, abs=1e-9)
    worst, _ = metrics.corner_error(y, p, [20], half_width=5)
    assert worst == pytest.approx(0.005)
    # rotate the outgoing leg by 10 degrees about the corner
    a = np.radians(10.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    z = p.copy()
    z[20:] = (p[20:] - p[20]) @ rot.T + p[20]
    _, angle = metrics.corner_error(z, p, [20], half_width=5)
    assert np.degrees(angle) == pytest.approx(10.0, abs=1e-6)


def test_jitter_keeps_a_still_run_whole_around_a_missing_output_row():
    # A NaN row inside a still run split it in two segments with their own means, so a
    # drift across the run (a step of 1 mm here: jitter 0.5 mm) was measured as 0.
    y = np.zeros((40, 3))
    y[20:, 0] = 0.001
    still = np.ones(40, dtype=bool)
    assert metrics.jitter(y, still) == pytest.approx(0.0005)
    y[20] = np.nan
    assert metrics.jitter(y, still) == pytest.approx(0.0005, rel=0.02)


def test_corner_error_keeps_a_corner_with_a_missing_output_row():
    # One NaN row (a rejected sample) near a corner made that corner's whole window
    # drop out of the maximum: a 1 cm error there vanished, and with one corner the
    # method had no corner error at all.
    s = np.linspace(0, 1, 21)
    p = np.vstack([np.column_stack([s, 0 * s, 0 * s]),
                   np.column_stack([1 + 0 * s[1:], s[1:], 0 * s[1:]])])  # fmt: skip
    y = p.copy()
    y[19:22, 2] = 0.01
    y[23] = np.nan
    worst, _ = metrics.corner_error(y, p, [20], half_width=5)
    assert worst == pytest.approx(0.01)
    two = np.vstack([p, p[-1] + p[1:] - p[0]])  # the same turn again at 60
    y2 = np.vstack([y, p[-1] + p[1:] - p[0]])
    worst, _ = metrics.corner_error(y2, two, [20, 60], half_width=5)
    assert worst == pytest.approx(0.01)


def test_gap_rmse_and_recovery_time():
    t = np.arange(100) / 100.0
    p = np.zeros((100, 3))
    y = p.copy()
    gap = np.zeros(100, bool)
    gap[40:50] = True
    y[40:50, 0] = 0.002
    y[50:55, 0] = 0.001  # above the 0.5 mm threshold for five samples after the gap
    assert metrics.gap_rmse(y, p, gap) == pytest.approx(0.002)
    assert metrics.recovery_time(y, p, t, gap, threshold=0.0005) == pytest.approx(0.05)
    assert metrics.recovery_time(y, p, t, gap, threshold=0.0015) == pytest.approx(0.0)


def test_leakage_with_and_without_the_spiked_sample():
    clean = np.zeros((10, 3))
    spiked = clean.copy()
    spiked[4, 2] = 0.05
    spiked[5, 2] = 0.0004
    assert metrics.leakage(spiked, clean) == pytest.approx(0.05)
    assert metrics.leakage(spiked, clean, exclude=4) == pytest.approx(0.0004)


def test_order_violations_counts_swapped_samples():
    _, p = _circle(n=200)
    assert metrics.order_violations(p, p, eps=1e-5) == 0.0
    y = p.copy()
    y[[50, 51]] = y[[51, 50]]  # one step backwards among 199 forward pairs
    frac = metrics.order_violations(y, p, eps=1e-5)
    assert frac == pytest.approx(1 / 199)


def test_seconds_per_call_uses_the_injected_clock():
    ticks = iter([0.0, 0.5, 1.0, 1.2, 2.0, 2.9])
    assert metrics.seconds_per_call(lambda: None, repeat=3, clock=lambda: next(ticks)) == pytest.approx(0.2)
