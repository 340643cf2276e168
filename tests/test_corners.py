"""Automatic sharp corners (issue 5, item 3): detected, kept sharp, and never on smooth paths."""

from __future__ import annotations

import numpy as np
import pytest

from mlsstream import kernel, local
from mlsstream.config import SmootherConfig
from mlsstream.offline import smooth_timed
from mlsstream.sample import Flag
from tests.motions import helix, noisy, still

SIGMA = 0.002
CORNER = int(Flag.CORNER)


def _two_legs(rate: float = 120.0, speed: float = 0.5, leg: float = 0.6):
    """Constant speed along x, then a 90 degree turn onto y; returns times, truth, corner index."""
    t = np.arange(0.0, 2 * leg, 1.0 / rate)
    tc = leg + 0.3 / rate  # the corner falls between two samples
    along = speed * np.minimum(t, tc)
    across = speed * np.maximum(t - tc, 0.0)
    truth = np.column_stack([along, across, np.full(t.size, 1.0)])
    return t, truth, int(np.searchsorted(t, tc))


def _corner_error(out, truth, c, half=6):
    return float(
        np.max(
            np.linalg.norm(out[c - half : c + half + 1] - truth[c - half : c + half + 1], axis=1)
        )
    )


def test_a_corner_is_kept_sharper_than_without_detection(monkeypatch):
    """Over four noise draws: the scale ladder's agreement test (local.AGREEMENT_MAX_GAIN)
    already stops short of a corner, so one draw alone no longer separates the two."""
    t, truth, c = _two_legs()
    sharp, round_ = [], []
    for seed in (1, 3, 6, 7):
        pts = noisy(truth, SIGMA, seed)
        with_corners = smooth_timed(t, pts, mode="offline")  # compiled: equals the reference
        flagged = np.flatnonzero(with_corners.flags & CORNER)
        assert flagged.size == with_corners.counts["corners"] > 0
        assert flagged.min() <= c <= flagged.max()
        sharp.append(_corner_error(with_corners.points, truth, c))
        with monkeypatch.context() as m:
            m.setattr(local, "CORNER_CHI2", np.inf)  # the reference reads it per call
            without = smooth_timed(t, pts, mode="offline", engine="reference")
        assert not np.any(without.flags & CORNER)
        round_.append(_corner_error(without.points, truth, c))
    assert sum(sharp) < 0.7 * sum(round_), (sharp, round_)
    assert max(sharp) < 2.0 * SIGMA


def test_the_compiled_corner_path_equals_the_reference():
    t, truth, c = _two_legs(leg=0.45)
    pts = noisy(truth, SIGMA, 4)
    pts[c + 3] += 0.04  # a spike next to the corner stays out of every fit
    fast = smooth_timed(t, pts, mode="offline")
    ref = smooth_timed(t, pts, mode="offline", engine="reference")
    assert np.any(fast.flags & CORNER)
    np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.flags, ref.flags)
    assert fast.counts == ref.counts


def test_random_turn_windows_equal_the_reference():
    rng = np.random.default_rng(21)
    cfg = SmootherConfig(mode="offline")
    seen = 0
    for _ in range(15):
        n = int(rng.integers(30, 110))
        t = np.cumsum(rng.uniform(0.005, 0.011, n))
        tc = float(rng.uniform(t[n // 3], t[2 * n // 3]))
        turn = rng.uniform(0.5, 2.5)
        u = np.array([1.0, 0.0, 0.0])
        v = np.array([np.cos(turn), np.sin(turn), rng.normal(0.0, 0.2)])
        p = 0.5 * (np.minimum(t, tc)[:, None] * u + np.maximum(t - tc, 0.0)[:, None] * v)
        p = p + rng.normal(0.0, SIGMA, p.shape)
        noise = local.robust_noise(t, p)
        for k in rng.integers(0, n, 4):
            ref = local.estimate(t, p, int(k), noise=noise, config=cfg)
            point, flags, h, s, gain = kernel.estimate(
                t, p, int(k), noise=noise, config=cfg, workspace=kernel.Workspace(8)
            )
            np.testing.assert_allclose(point, ref.point, rtol=0, atol=1e-9)
            assert flags == int(ref.flags)
            assert (h, s) == pytest.approx((ref.time_scale, ref.bandwidth), rel=1e-9)
            assert gain == pytest.approx(ref.gain, rel=1e-7)
            seen += bool(flags & CORNER)
    assert seen >= 10  # the corner path itself was compared, not only the smooth one


@pytest.mark.parametrize("motion", [helix, still])
def test_no_corner_on_a_noisy_helix_or_on_noise(motion):
    t, clean = motion()
    for seed in (1, 2):
        out = smooth_timed(t, noisy(clean, SIGMA, seed), mode="offline")
        assert not np.any(out.flags & CORNER)
        assert out.counts["corners"] == 0


def test_the_corner_test_is_a_chi_square_with_3_degrees_of_freedom_under_noise():
    """On a straight line with noise, the drop at one span is chi2_3: mean 3, and 30 is rare."""
    rng = np.random.default_rng(5)
    n, j = 19, 9
    t = np.arange(n) / 120.0
    drops = []
    keep = np.ones(n, dtype=bool)
    for _ in range(400):
        p = np.outer(t, [0.3, 0.1, 0.0]) + rng.normal(0.0, SIGMA, (n, 3))
        s, left, right = local.corner_statistic(t - t[j], p, keep, j, SIGMA, np.inf)
        assert left == right == 9  # the window (6 then 9 samples either side) ends there
        drops.append(s)
    # the statistic is the larger of two correlated chi2_3 drops (half-widths 6 and 9)
    assert 3.0 < np.mean(drops) < 6.0
    assert np.max(drops) < local.CORNER_CHI2


def test_corners_belong_to_the_path_not_to_a_short_query_window():
    """With a short fixed time scale (windows of +-30 ms, about 4 samples a side) the
    corner statistics still see the whole segment, so the corner is still found (the
    test needs at least 5 samples a side), and both engines agree."""
    t, truth, c = _two_legs(leg=0.45)
    pts = noisy(truth, SIGMA, 5)
    fast = smooth_timed(t, pts, mode="offline", time_scale=0.01)
    ref = smooth_timed(t, pts, mode="offline", time_scale=0.01, engine="reference")
    np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.flags, ref.flags)
    flagged = np.flatnonzero(fast.flags & CORNER)
    assert flagged.size
    assert flagged.min() <= c <= flagged.max()
