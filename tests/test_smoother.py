"""Timed smoothing: ring buffer, streaming equals batch, modes, noise along and across, trackers."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mlsstream.bench.cases import make_synthetic, synthetic_specs
from mlsstream.config import SmootherConfig
from mlsstream.engines import get_engine
from mlsstream.errors import ConfigError
from mlsstream.local import (
    OFFLINE_SPREAD_BANDWIDTHS,
    SPREAD_BANDWIDTHS,
    estimate,
    estimate_noise,
    robust_noise,
    spread_bandwidths,
)
from mlsstream.offline import smooth_timed
from mlsstream.peers import kalman_cv
from mlsstream.ring import RingBuffer
from mlsstream.sample import FALLBACK_FLAGS, Flag, Sample
from mlsstream.smoother import ScaleTally, StreamingSmoother
from tests.motions import along_cross, helix, jitter, noisy, reaches, rms, still

SIGMA = 0.002


# --- ring buffer -----------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(1, 12), n=st.integers(0, 40), count=st.integers(0, 15))
def test_ring_window_is_the_tail_of_everything_appended(capacity, n, count):
    rb = RingBuffer(capacity)
    times = np.arange(n, dtype=float)
    pts = np.column_stack([times, -times, 2 * times])
    for t, p in zip(times, pts, strict=True):
        rb.append(t, p)
    got_t, got_p = rb.window(count)
    k = min(count, capacity, n)
    np.testing.assert_array_equal(got_t, times[n - k :] if k else times[:0])
    np.testing.assert_array_equal(got_p, pts[n - k :] if k else pts[:0])


def test_ring_window_is_a_read_only_view_without_copy():
    rb = RingBuffer(4)
    for k in range(6):
        rb.append(float(k), (k, 0, 0))
    t, p = rb.window()
    assert np.shares_memory(t, rb._t)
    assert np.shares_memory(p, rb._p)
    with pytest.raises(ValueError, match="read-only"):
        t[0] = 1.0


def test_ring_span_forgets_old_samples():
    rb = RingBuffer(100, span=0.5)
    for k in range(20):
        rb.append(k * 0.1, (k, 0, 0))
    t, _ = rb.window()
    np.testing.assert_allclose(t, np.arange(14, 20) * 0.1)


# --- streaming equals batch --------------------------------------------------------------------


@pytest.mark.parametrize(("mode", "lag"), [("causal", 0.0), ("fixed-lag", 0.05)])
def test_streaming_one_by_one_and_in_random_chunks_equals_the_batch_call(mode, lag, rng):
    t, clean = reaches()
    t, clean = t[:500], clean[:500]
    pts = noisy(clean, SIGMA, 1)
    batch = smooth_timed(t, pts, mode=mode, lag=lag)
    samples = [Sample(float(a), tuple(b)) for a, b in zip(t, pts, strict=True)]

    one = StreamingSmoother(mode=mode, lag=lag)
    out1 = [o for s in samples for o in one.update(s)] + one.flush()

    chunked = StreamingSmoother(mode=mode, lag=lag)
    out2, i = [], 0
    while i < len(samples):
        step = int(rng.integers(1, 40))
        out2 += chunked.update_many(samples[i : i + step])
        i += step
    out2 += chunked.flush()

    for out in (out1, out2):
        assert [s.t for s in out] == list(t)
        np.testing.assert_allclose([s.position for s in out], batch.points, rtol=0, atol=1e-9)


def test_compiled_engine_equals_the_reference_implementation():
    t, clean = reaches(count=1, seed=2)  # test_kernel adds spikes, dropouts and jitter
    pts = noisy(clean, SIGMA, 2)
    for mode, lag in (("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0)):
        fast = smooth_timed(t, pts, mode=mode, lag=lag)
        ref = smooth_timed(t, pts, mode=mode, lag=lag, engine="reference")
        np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(fast.flags, ref.flags)


def test_fixed_lag_output_is_emitted_exactly_lag_seconds_late():
    t = np.arange(100) / 100.0
    sm = StreamingSmoother(mode="fixed-lag", lag=0.05)
    emitted_at = {}
    for tk in t:
        for out in sm.update(Sample(float(tk), (float(tk), 0.0, 0.0))):
            emitted_at[out.t] = tk
    for tk, when in emitted_at.items():
        assert when == pytest.approx(tk + 0.05, abs=1e-12)
    tail = sm.flush()
    assert [s.t for s in tail] == pytest.approx(list(t[-5:]))


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_jittered_timestamps_meet_the_lag_to_a_quarter_interval(engine):
    """At 60 Hz a 50 ms lag is three intervals, and real timestamps jitter (a Quest headset
    logs the third sample 49.5-50.5 ms later): with the edge at exactly 50 ms half of the
    windows lost that sample and each output waited for the fourth, 66 ms late.  With the
    lag met to within LAG_TOLERANCE (a quarter) of the interval each output leaves when
    the third later sample arrives, and its window holds that sample, not the fourth."""
    rng = np.random.default_rng(3)
    n = 240
    t = np.arange(n) / 60.0 + rng.uniform(-0.0008, 0.0008, n)
    truth = np.column_stack([0.3 * np.sin(2.0 * t), 0.2 * np.cos(3.0 * t), 0.1 * t])
    pts = noisy(truth, 0.001, 4)
    sm = StreamingSmoother(mode="fixed-lag", lag=0.05, engine=engine)
    emitted_by = {}
    for j in range(n):
        for out in sm.update(Sample(float(t[j]), tuple(pts[j].tolist()))):
            emitted_by[int(np.searchsorted(t, out.t))] = j
    lagged = {k: j - k for k, j in emitted_by.items() if k >= 10}
    assert set(lagged.values()) == {3}
    assert min(lagged) == 10
    assert max(lagged) == n - 4
    # each window reaches the third later sample: cut there, the estimate is the same
    batch = smooth_timed(t, pts, mode="fixed-lag", lag=0.05, engine=engine).points
    for k in (40, 41, 150):
        # the tracker's interval when k is emitted: the median of its last 8 intervals
        interval = float(np.median(np.diff(t)[k + 3 - 8 : k + 3]))
        cfg = SmootherConfig(mode="fixed-lag", lag=0.05).for_interval(interval)
        lo = int(np.searchsorted(t, t[k] - cfg.past_span))
        win_t, win_p = t[lo : k + 4], pts[lo : k + 4]
        noise = robust_noise(win_t, win_p)
        alone = estimate(win_t, win_p, k - lo, noise=noise, config=cfg).point
        np.testing.assert_allclose(batch[k], alone, rtol=0, atol=1e-9)


# --- what the smoothing achieves ---------------------------------------------------------------


def test_a_tracker_held_still_is_averaged_jitter_drops_8x_offline_6x_lagged_5x_causal():
    """The window's mean is the ladder's last candidate (local.still_fit); without it the
    quadratic-in-time fits give drops of about 6.4, 4.7 and 3.5."""
    t, clean = still()
    pts = noisy(clean, SIGMA, 3)
    j_in = jitter(pts[100:])
    offline = smooth_timed(t, pts).points
    fixed = smooth_timed(t, pts, mode="fixed-lag", lag=0.05).points
    causal = smooth_timed(t, pts, mode="causal").points
    assert j_in / jitter(offline[100:]) >= 8.0
    assert j_in / jitter(fixed[100:]) >= 6.0
    assert j_in / jitter(causal[100:]) >= 5.0


def test_a_slow_drift_is_not_taken_for_a_tracker_held_still():
    """1 cm/s in 2 mm noise: the mean of a long causal window would lag by ~1.4 mm, and the
    residual test alone lets it through; local.agreement checks the query end."""
    t = np.arange(3000) / 120.0
    drift = np.column_stack([0.01 * t + 0.1, 0 * t + 0.2, 0 * t + 0.3])
    lags = [
        (smooth_timed(t, noisy(drift, SIGMA, seed), mode="causal").points - drift)[200:, 0].mean()
        for seed in (4, 5, 6)
    ]
    assert abs(float(np.mean(lags))) < 0.9e-3


@pytest.mark.parametrize("motion", [helix, reaches])
def test_error_drops_along_and_across_the_motion_in_every_mode(motion):
    t, clean = motion()
    pts = noisy(clean, SIGMA, 4)
    raw_along, raw_cross = along_cross(t, clean, pts)
    for mode, lag in (("offline", 0.0), ("fixed-lag", 0.05)):
        out = smooth_timed(t, pts, mode=mode, lag=lag).points
        along, cross = along_cross(t, clean, out)
        assert along < 0.75 * raw_along, mode
        assert cross < 0.6 * raw_cross, mode
    # Causal: the noise across the path drops, but along it the lag of a one-sided fit
    # (or the noise of extrapolating it) eats the gain: at most 20 % worse, never better
    # by much on these motions.  This is the known weak spot the benchmark tracks.
    causal = smooth_timed(t, pts, mode="causal").points
    along, cross = along_cross(t, clean, causal)
    assert cross < 0.7 * raw_cross
    assert along < 1.2 * raw_along
    assert rms(causal - clean) < 0.85 * rms(pts - clean)
    offline = smooth_timed(t, pts).points
    assert rms(pts - clean) / rms(offline - clean) >= 3.0


def test_irregular_timestamps_cost_little(rng):
    t, clean = helix()
    pts = noisy(clean, SIGMA, 5)
    regular = rms(smooth_timed(t, pts).points - clean)
    dt = np.diff(t).mean()
    jittered = np.cumsum(np.r_[0.0, dt * rng.uniform(0.8, 1.2, t.size - 1)])
    radius, w = 0.15, 0.85 / 0.15
    clean_j = np.column_stack(
        [radius * np.cos(w * jittered), radius * np.sin(w * jittered), 0.05 * jittered]
    )
    pts_j = noisy(clean_j, SIGMA, 5)
    irregular = rms(smooth_timed(jittered, pts_j).points - clean_j)
    assert irregular <= 1.15 * regular


@pytest.mark.parametrize(
    ("mode", "lag", "engine"),
    [
        ("offline", 0.0, "compiled"),
        ("fixed-lag", 0.05, "compiled"),
        ("causal", 0.0, "compiled"),
        ("causal", 0.0, "reference"),
    ],
)
def test_unix_epoch_timestamps_give_the_output_of_times_from_zero(mode, lag, engine):
    """A regular 120 Hz clock puts samples exactly on window edges (the smallest time
    scale is the sample interval, and 50 ms is 6 intervals); in epoch seconds (1.7e9,
    spaced 2.4e-7 s in doubles) rounding used to drop or keep them: 0.13 mm causal and
    0.5 mm fixed-lag.  What remains is the timestamps' own rounding, 0.24 us at 1 m/s."""
    t, clean = reaches(count=1)
    t, clean = t[:360], clean[:360]
    pts = noisy(clean, SIGMA, 4)
    pts[150:160] = np.nan  # a dropout, bridged in both
    kw = {"mode": mode, "lag": lag, "engine": engine}
    zero = smooth_timed(t, pts, **kw)
    epoch = smooth_timed(t + 1.7e9, pts, **kw)
    np.testing.assert_allclose(epoch.points, zero.points, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(epoch.flags, zero.flags)
    assert epoch.counts == zero.counts


@pytest.mark.parametrize(
    ("mode", "engine"),
    [("offline", "compiled"), ("fixed-lag", "compiled"), ("causal", "compiled"),
     ("causal", "reference")],
)  # fmt: skip
def test_earth_centred_coordinates_give_the_output_of_a_local_frame(mode, engine):
    """A GNSS track in ECEF (6.4e6 m from the origin) with 30 um noise: the scale tests'
    rounding floor, a fraction of the largest coordinate, was 0.64 mm there and took
    over from the noise estimate (causal RMSE 1.7 times the local frame's)."""
    t = np.arange(300) / 100.0
    clean = 2.0 * np.column_stack([np.cos(t), np.sin(t), 0.1 * t])
    pts = clean + np.random.default_rng(0).normal(0.0, 3e-5, clean.shape)
    origin = np.array([4.0e6, 3.0e6, 3.5e6])  # |origin| = 6.1e6 m
    local = smooth_timed(t, pts, mode=mode, engine=engine)
    ecef = smooth_timed(t, pts + origin, mode=mode, engine=engine)
    np.testing.assert_allclose(ecef.points - origin, local.points, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(ecef.flags, local.flags)


def test_a_gap_of_exactly_max_gap_is_bridged_whatever_the_time_origin():
    """0.25 s at 120 Hz is 30 intervals: a 29-sample dropout is just within max_gap."""
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 2)
    pts[101:130] = np.nan  # samples 100 and 130 are 0.25 s apart
    for origin in (0.0, 1.7e9, 1.7e9 + 0.3):
        for mode, lag in (("offline", 0.0), ("fixed-lag", 0.05)):
            res = smooth_timed(t + origin, pts, mode=mode, lag=lag, max_gap=0.25)
            assert res.counts["segments"] == 1, (origin, mode)
            assert np.all(res.flags[101:130] & int(Flag.INTERPOLATED)), (origin, mode)


def test_automatic_limits_are_seconds_at_high_rates_and_sample_intervals_below():
    cfg = SmootherConfig()
    assert cfg.limits(1 / 120) == (0.25, 0.25)
    assert cfg.limits(None) == (0.25, 0.25)
    assert cfg.limits(1.0) == (15.0, 4.0)
    assert cfg.limits(0.2) == pytest.approx((3.0, 0.8))
    assert SmootherConfig(max_time_scale=1.0, max_gap=0.5).limits(1.0) == (1.0, 0.5)
    assert SmootherConfig(min_time_scale=0.5).limits(1 / 120)[0] == 0.5
    assert cfg.for_interval(1.0).max_time_scale == 15.0
    assert cfg.for_interval(1.0).past_span == pytest.approx(45.0)


def _gnss_track(rate: float, seconds: float = 300.0):
    """A car at 1.5 m/s on a 30 m circle, 2 cm noise per axis."""
    t = np.arange(0.0, seconds, 1.0 / rate)
    truth = np.column_stack([30 * np.cos(0.05 * t), 30 * np.sin(0.05 * t), 0 * t])
    return t, truth, noisy(truth, 0.02, 1)


@pytest.mark.parametrize(("rate", "gain"), [(1.0, 0.45), (5.0, 0.35), (10.0, 0.35)])
def test_a_slow_gnss_receiver_is_smoothed_with_automatic_limits(rate, gain):
    """With limits in seconds only, a 1 Hz track was left raw (every fix 1 s after the
    last started a segment) and a 5 Hz one was smoothed over 4 samples."""
    t, truth, pts = _gnss_track(rate)
    raw = rms(pts - truth)
    res = smooth_timed(t, pts)
    assert rms(res.points - truth) < gain * raw
    assert res.counts["segments"] == 1
    limits = res.params["limits"]["0"]
    assert limits["interval"] == pytest.approx(1 / rate)
    assert limits["max_time_scale"] == pytest.approx(15 / rate)
    lagged = smooth_timed(t, pts, mode="fixed-lag", lag=3.0)
    assert rms(lagged.points - truth) < 0.7 * raw
    assert lagged.counts["segments"] == 1  # the first interval is the rate, not a gap


@pytest.mark.parametrize(("mode", "lag"), [("offline", 0.0), ("fixed-lag", 3.0)])
def test_a_1hz_track_bridges_three_missing_fixes_and_splits_at_an_outage(mode, lag):
    t, truth, pts = _gnss_track(1.0)
    pts[100:103] = np.nan  # 4 s from fix 99 to fix 103: within 4 intervals
    keep = (t < 200) | (t >= 230)  # a 30 s outage
    res = smooth_timed(t[keep], pts[keep], mode=mode, lag=lag)
    bridged = res.flags[100:103] & int(Flag.INTERPOLATED)
    assert np.all(bridged)
    assert rms(res.points[100:103] - truth[100:103]) < 0.06  # 3 sigma
    assert np.flatnonzero(res.flags & int(Flag.SEGMENT_START)).tolist()[-1] == 200
    assert res.counts["segments"] == 2


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_the_first_fix_after_a_missing_one_in_a_fast_turn_is_not_an_outlier(engine):
    """1 Hz, 0.3 rad a fix: the fix after a missing one is two intervals from the median
    of its (past) neighbourhood, so it sits two steps from it.  A one-step allowance
    flagged it and replaced it by an estimate 2 m off."""
    t = np.arange(60.0)
    truth = np.column_stack([3 * np.cos(0.3 * t), 3 * np.sin(0.3 * t), 0.03 * t])
    pts = noisy(truth, 0.01, 3)
    missing = [20, 33, 47]
    pts[missing] = np.nan
    for mode, lag in (("causal", 0.0), ("fixed-lag", 0.5)):
        res = smooth_timed(t, pts, mode=mode, lag=lag, engine=engine)
        after = [m + 1 for m in missing]
        assert not np.any(res.flags[after] & int(Flag.OUTLIER)), mode
        assert np.linalg.norm(res.points[after] - truth[after], axis=1).max() < 0.1, mode


@pytest.mark.parametrize(("mode", "lag"), [("offline", 0.0), ("fixed-lag", 0.05)])
def test_two_interleaved_trackers_are_smoothed_as_if_alone(mode, lag):
    t, a = reaches(count=2)
    b = a[::-1] + 0.5
    pa, pb = noisy(a, SIGMA, 6), noisy(b, SIGMA, 7)
    tb = t + 0.003  # interleaved, not simultaneous
    times = np.column_stack([t, tb]).ravel()
    points = np.stack([pa, pb], axis=1).reshape(-1, 3)
    ids = ["a", "b"] * t.size
    both = smooth_timed(times, points, trackers=ids, mode=mode, lag=lag).points
    alone_a = smooth_timed(t, pa, mode=mode, lag=lag).points
    alone_b = smooth_timed(tb, pb, mode=mode, lag=lag).points
    np.testing.assert_allclose(both[0::2], alone_a, atol=1e-12)
    np.testing.assert_allclose(both[1::2], alone_b, atol=1e-12)


# --- timestamps, gaps, accounting ----------------------------------------------------------


def test_bad_timestamps_and_missing_positions_are_rejected_or_bridged_and_counted():
    sm = StreamingSmoother(mode="fixed-lag", lag=0.02)
    nan3 = (float("nan"),) * 3
    feed = [
        Sample(-0.01, nan3),  # missing before any data: nothing to bridge from
        Sample(0.00, (0, 0, 0)),
        Sample(0.01, (0.001, 0, 0)),
        Sample(0.01, (9, 9, 9)),  # duplicate time
        Sample(0.005, (9, 9, 9)),  # backwards
        Sample(0.02, nan3),  # a dropout: bridged
        Sample(float("nan"), (0, 0, 0)),  # no time
        Sample(0.03, (0.003, 0, 0)),
    ]
    out = sm.update_many(feed) + sm.flush()
    assert sm.stats.rejected == {"non_increasing_time": 2, "missing": 1, "non_finite_time": 1}
    assert sm.stats.received == len(feed)
    assert sm.stats.emitted == len(out) == 4
    assert sm.stats.interpolated == 1
    assert sm.stats.received == sm.stats.emitted + sum(sm.stats.rejected.values())
    assert all(np.isfinite(s.position).all() for s in out)
    bridged = [s for s in out if s.flags & Flag.INTERPOLATED]
    assert [s.t for s in bridged] == [0.02]
    assert bridged[0].position[0] == pytest.approx(0.002, abs=5e-4)


def _row_checks_one_by_one(t, p, trackers):
    """The slow, obvious reading of offline row checks: per tracker, in order, a row is
    rejected unless its time is finite and later than the last accepted one, else missing
    when its position is not finite."""
    rejected, missing, last = set(), set(), {}
    for i, tid in enumerate(trackers):
        if not np.isfinite(t[i]) or t[i] <= last.get(tid, -np.inf):
            rejected.add(i)
        else:
            last[tid] = t[i]
            if not np.isfinite(p[i]).all():
                missing.add(i)
    return rejected, missing


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_offline_row_checks_equal_the_one_by_one_reading(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    t = np.cumsum(rng.uniform(0.005, 0.015, n))
    bad = rng.random(n)
    t[bad < 0.1] -= rng.uniform(0.0, 0.05, int((bad < 0.1).sum()))  # backwards
    t[(bad >= 0.1) & (bad < 0.15)] = np.nan
    t[(bad >= 0.15) & (bad < 0.2)] = np.inf
    dup = np.flatnonzero((bad >= 0.2) & (bad < 0.25))
    t[dup] = t[np.maximum(dup - 1, 0)]  # repeated
    p = rng.normal(0.0, 0.1, (n, 3))
    p[rng.random(n) < 0.15, int(rng.integers(0, 3))] = np.nan
    trackers = rng.choice(["a", "b"], n)
    res = smooth_timed(t, p, trackers=trackers, bandwidth=0.01, time_scale=0.02)
    rejected, missing = _row_checks_one_by_one(t, p, trackers)
    flagged_rejected = {i for i in range(n) if res.flags[i] & Flag.REJECTED}
    flagged_missing = {i for i in range(n) if res.flags[i] & Flag.MISSING}
    assert flagged_rejected == rejected
    assert flagged_missing == missing
    assert res.counts["rejected"] == len(rejected)
    assert res.counts["missing"] == len(missing)


def test_gap_longer_than_the_limit_starts_a_new_segment():
    t = np.r_[np.arange(50) / 100.0, 2.0 + np.arange(50) / 100.0]
    pts = np.column_stack([t, 0 * t, 0 * t])
    res = smooth_timed(t, pts, mode="fixed-lag", lag=0.03, max_gap=0.25)
    starts = np.flatnonzero(res.flags & int(Flag.SEGMENT_START))
    np.testing.assert_array_equal(starts, [0, 50])
    assert res.counts["segments"] == 2


def test_isolated_nan_rows_offline_are_bridged_and_flagged():
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 8)
    pts[[20, 21, 60]] = np.nan
    res = smooth_timed(t, pts)
    assert np.isfinite(res.points).all()
    assert all(res.flags[[20, 21, 60]] & int(Flag.MISSING))
    assert all(res.flags[[20, 21, 60]] & int(Flag.INTERPOLATED))
    assert res.counts["missing"] == 3
    assert res.counts["interpolated"] == 3


def test_nan_rows_at_the_ends_stay_nan_and_flagged():
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 8)
    pts[[0, 1, -1]] = np.nan
    res = smooth_timed(t, pts)
    assert np.isnan(res.points[[0, 1, -1]]).all()
    assert all(res.flags[[0, 1, -1]] & int(Flag.MISSING))
    assert np.isfinite(res.points[2:-1]).all()


def test_automatic_parameters_are_reported():
    t, clean = still(600)
    res = smooth_timed(t, noisy(clean, SIGMA, 9))
    assert res.params["noise"]["0"] == pytest.approx(SIGMA, rel=0.15)
    chosen = res.params["chosen"]["0"]
    assert 0.0 < chosen["time_scale_min"] <= chosen["time_scale_max"] <= 0.25
    assert chosen["bandwidth_median"] > 0.0


def test_offline_reports_the_interval_and_the_spread_of_the_scales_its_outputs_used():
    """``params``: the tracker's interval is the median one (a dropped stretch of rows does
    not move it), and ``chosen`` the median, least and largest time scale and the median
    bandwidth of the outputs, as the engine's segment smoothing chose them."""
    t, clean = reaches(count=2)
    keep = np.ones(t.size, bool)
    keep[100:106] = False  # a 50 ms hole, shorter than max_gap: one segment
    t, pts = t[keep], noisy(clean, SIGMA, 8)[keep]
    res = smooth_timed(t, pts)
    assert res.counts["segments"] == 1
    interval = float(np.median(np.diff(t)))
    assert res.params["limits"]["0"]["interval"] == interval
    assert interval < float(np.mean(np.diff(t)))
    cfg = SmootherConfig(mode="offline").for_interval(interval)
    noise = res.params["noise"]["0"]
    out, _flags, scales, bws = get_engine("compiled").segment(t, pts, noise=noise, config=cfg)
    np.testing.assert_array_equal(res.points, out)
    chosen = res.params["chosen"]["0"]
    assert chosen == {
        "time_scale_median": float(np.median(scales)),
        "time_scale_min": float(np.min(scales)),
        "time_scale_max": float(np.max(scales)),
        "bandwidth_median": float(np.median(bws)),
    }
    assert chosen["time_scale_min"] < chosen["time_scale_median"] < chosen["time_scale_max"]


@pytest.mark.parametrize(("mode", "lag"), [("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0)])
def test_every_fallback_flagged_is_counted_in_every_mode(mode, lag):
    """``counts["fallbacks"]`` is the number of rows flagged with a fallback: a reach, then
    after a long gap a segment of three samples, too few for the local fits."""
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 8)
    t = np.r_[t, t[-1] + 2.0 + np.arange(3) / 120.0]
    pts = np.vstack([pts, pts[-1] + np.outer(np.arange(3), [0.001, 0.0, 0.0])])
    res = smooth_timed(t, pts, mode=mode, lag=lag)
    fallbacks = int(np.count_nonzero(res.flags & int(FALLBACK_FLAGS)))
    assert fallbacks >= 1
    assert res.counts["fallbacks"] == fallbacks


@pytest.mark.parametrize(("mode", "lag"), [("causal", 0.0), ("fixed-lag", 0.05)])
def test_streaming_reports_the_scales_the_data_chose_per_tracker(mode, lag):
    """Issue 5, item 1, live: the automatic scales are reported.  A tracker held still
    is given longer time scales than one on a fast helix, and twice the noise twice the
    bandwidth; every output is counted."""
    t, rest = still(600)
    _t, moving = helix(duration=5.0, speed=1.5)
    streams = {
        "still": noisy(rest, SIGMA, 1),
        "loud": noisy(rest, 2 * SIGMA, 1),
        "fast": noisy(moving, SIGMA, 3),
    }
    sm = StreamingSmoother(mode=mode, lag=lag)
    assert sm.chosen_scales() == {}
    for name, pts in streams.items():
        rows = zip(t.tolist(), pts.tolist(), strict=True)
        sm.update_many(Sample(ti, tuple(pi), name) for ti, pi in rows)
    sm.flush()
    chosen = sm.chosen_scales()
    assert chosen.keys() == streams.keys()
    for name, rep in chosen.items():
        assert rep["outputs"] == t.size, name
        typical = rep["time_scale_geomean"]
        assert 0.0 < rep["time_scale_min"] * (1 - 1e-12) <= typical, name
        assert typical <= rep["time_scale_max"] * (1 + 1e-12), name
        assert rep["time_scale_max"] <= sm.limits(name)["max_time_scale"], name
    assert chosen["fast"]["time_scale_geomean"] < 0.5 * chosen["still"]["time_scale_geomean"]
    ratio = chosen["loud"]["bandwidth_geomean"] / chosen["still"]["bandwidth_geomean"]
    assert ratio == pytest.approx(2.0, rel=0.1)


def test_fixed_scales_are_reported_as_given():
    t, clean = helix(duration=2.0)
    sm = StreamingSmoother(mode="causal", time_scale=0.02, bandwidth=0.01)
    rows = zip(t.tolist(), noisy(clean, SIGMA, 2).tolist(), strict=True)
    sm.update_many(Sample(ti, tuple(pi)) for ti, pi in rows)
    rep = sm.chosen_scales()["0"]
    assert rep["time_scale_min"] == rep["time_scale_max"] == 0.02
    assert rep["time_scale_geomean"] == pytest.approx(0.02, rel=1e-12)
    assert rep["bandwidth_geomean"] == pytest.approx(0.01, rel=1e-12)
    assert rep["outputs"] == sm.stats.emitted == t.size


def test_the_scale_tally_is_the_geometric_mean_of_the_counted_scales():
    rng = np.random.default_rng(4)
    h, s = rng.uniform(0.004, 0.25, 50), rng.uniform(1e-4, 0.05, 50)
    tally = ScaleTally()
    for hi, si in zip(h, s, strict=True):
        tally.add(float(hi), float(si))
    for bad in ((0.0, 0.01), (np.nan, 0.01), (0.02, np.inf), (0.02, -1.0)):
        tally.add(*bad)  # no scale to count: skipped
    rep = tally.report()
    assert rep["outputs"] == 50
    assert rep["time_scale_geomean"] == pytest.approx(float(np.exp(np.log(h).mean())), rel=1e-12)
    assert rep["bandwidth_geomean"] == pytest.approx(float(np.exp(np.log(s).mean())), rel=1e-12)
    assert (rep["time_scale_min"], rep["time_scale_max"]) == (h.min(), h.max())
    assert ScaleTally().report() is None


@pytest.mark.parametrize(
    ("params", "word"),
    [
        ({"mode": "sideways"}, "mode"),
        ({"lag": -1.0}, "lag"),
        ({"mode": "fixed-lag", "lag": 0.0}, "lag"),
        ({"bandwidth": 0.0}, "bandwidth"),
        ({"time_scale": -1}, "time_scale"),
        ({"degree": 5}, "degree"),
        ({"max_gap": 0}, "max_gap"),
        ({"smoothness": 0}, "smoothness"),
    ],
)
def test_bad_parameters_name_themselves(params, word):
    with pytest.raises(ConfigError, match=word):
        SmootherConfig(**params)


def test_streaming_refuses_offline_mode():
    with pytest.raises(ConfigError, match="mode"):
        StreamingSmoother(mode="offline")


def test_streaming_refuses_an_offline_config_and_what_is_no_config():
    """An offline config was silently run in fixed-lag mode (50 ms late, stream degrees),
    and a dict of parameters failed on ``.mode`` with an AttributeError."""
    with pytest.raises(ConfigError, match="mode must be causal or fixed-lag for streaming"):
        StreamingSmoother(SmootherConfig(mode="offline"))
    with pytest.raises(ConfigError, match="config must be a SmootherConfig, got dict"):
        StreamingSmoother({"mode": "causal"})  # type: ignore[arg-type]
    assert StreamingSmoother(SmootherConfig(mode="offline"), mode="causal").config.mode == "causal"


# --- spikes and dropouts ---------------------------------------------------------------------


def test_a_5cm_spike_is_flagged_and_barely_moves_its_neighbours():
    t, clean = reaches(count=3)
    pts = noisy(clean, SIGMA, 1)
    spiked = pts.copy()
    spiked[150] += [0.05, 0.0, 0.0]
    base = smooth_timed(t, pts).points
    res = smooth_timed(t, spiked)
    assert np.flatnonzero(res.flags & int(Flag.OUTLIER)).tolist() == [150]
    shift = np.linalg.norm(res.points - base, axis=1)
    neighbours = [i for i in range(140, 161) if i != 150]
    assert shift[neighbours].max() < 0.5e-3
    # the spike's own output is the path, not the spike
    assert np.linalg.norm(res.points[150] - clean[150]) < 3 * SIGMA


@pytest.mark.parametrize(("mode", "lag"), [("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0)])
def test_a_spike_changes_the_other_outputs_exactly_as_deleting_that_sample(mode, lag):
    """Rejection is complete: the spike is left out of every fit and of the noise level,
    so what remains of its effect on the other samples is the influence its own noise
    had on them, which deleting the sample removes too."""
    t, clean = reaches(count=2)
    others = np.arange(t.size) != 120
    for seed in (6, 7, 8):
        pts = noisy(clean, SIGMA, seed)
        spiked, deleted = pts.copy(), pts.copy()
        spiked[120] += [0.0, 0.05, 0.0]
        deleted[120] = np.nan
        got = smooth_timed(t, spiked, mode=mode, lag=lag).points[others]
        without = smooth_timed(t, deleted, mode=mode, lag=lag).points[others]
        np.testing.assert_allclose(got, without, rtol=0, atol=1e-9)


def test_no_false_outliers_on_fast_clean_motion():
    t, clean = helix(speed=2.0)
    res = smooth_timed(t, noisy(clean, SIGMA, 2), mode="causal")
    assert not np.any(res.flags & int(Flag.OUTLIER))


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_the_first_sample_after_a_dropout_is_not_taken_for_a_spike(engine):
    """Causal, the first sample after a 100 ms dropout is the window's newest and its
    Hampel neighbours are from before the dropout: compared with them it looked like a
    spike whenever the tracker had moved, and was replaced by a 2 cm extrapolation."""
    t, clean = reaches(count=3)
    pts = noisy(clean, SIGMA, 4)
    firsts = []
    for start in (80, 150, 220, 290):
        pts[start : start + 12] = np.nan
        firsts.append(start + 12)
    res = smooth_timed(t, pts, mode="causal", engine=engine)
    assert not np.any(res.flags[firsts] & int(Flag.OUTLIER))
    assert np.linalg.norm(res.points[firsts] - clean[firsts], axis=1).max() < 4 * SIGMA


def test_a_spike_is_still_caught_next_to_a_one_sample_dropout():
    t, clean = reaches(count=2)
    pts = noisy(clean, SIGMA, 5)
    pts[99] = np.nan
    pts[100] += [0.0, 0.0, 0.05]
    res = smooth_timed(t, pts, mode="causal")
    assert res.flags[100] & int(Flag.OUTLIER)


@pytest.mark.parametrize(("mode", "lag"), [("offline", 0.0), ("fixed-lag", 0.05)])
def test_a_100ms_dropout_is_bridged_and_flagged(mode, lag):
    t, clean = reaches(count=3)
    pts = noisy(clean, SIGMA, 1)
    gap = list(range(100, 112))  # 12 samples at 120 Hz = 100 ms
    pts[gap] = np.nan
    res = smooth_timed(t, pts, mode=mode, lag=lag)
    assert np.isfinite(res.points).all()
    assert all(res.flags[gap] & int(Flag.INTERPOLATED))
    assert all(res.flags[gap] & int(Flag.MISSING))
    assert res.counts["interpolated"] == len(gap)
    assert res.counts["missing"] == len(gap)
    assert res.counts["emitted"] == len(t)  # the bridged rows too, in every mode
    assert rms(res.points[gap] - clean[gap]) < 3 * SIGMA


@pytest.mark.parametrize(("mode", "lag", "bound"), [("fixed-lag", 0.05, 2.2), ("causal", 0.0, 6.0)])
def test_streaming_bridges_100ms_dropouts_better_than_a_constant_velocity_kalman(mode, lag, bound):
    """Past the last sample the fits continue on their tangents and the scale must agree
    at the query: on the benchmark's dropout case (lissajous, 2 mm noise, five 100 ms
    dropouts), over four seeds, the gap RMSE is lower than that of the Kalman filter
    predicting at constant velocity with the same lag (its benchmark defaults).  Before,
    it was higher: fixed-lag 2.80 against 2.52 noise sigmas, causal 7.46 against 6.59."""
    spec = next(s for s in synthetic_specs() if s.dropouts)
    ours, theirs = [], []
    for seed in range(4):
        case = make_synthetic(replace(spec, seed=seed))
        gap = case.gap

        def gap_rmse(out, case=case, gap=gap):
            return rms(out[gap] - case.truth[gap]) / case.sigma

        res = smooth_timed(case.times, case.noisy, mode=mode, lag=lag)
        assert np.all(res.flags[gap] & int(Flag.INTERPOLATED))
        ours.append(gap_rmse(res.points))
        noise = estimate_noise(case.times[~gap], case.noisy[~gap])
        lag_samples = round(lag * case.rate)
        kalman = kalman_cv(case.times, case.noisy, q=1.0, sigma=noise, lag=lag_samples)
        theirs.append(gap_rmse(kalman))
    assert np.mean(ours) < np.mean(theirs)
    assert np.mean(ours) < bound


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_dropout_wider_than_a_fixed_window_stays_missing(engine):
    """A fixed time scale of 5 ms reaches 15 ms: no window can hold samples on both sides of
    a 100 ms dropout, so it stays NaN and flagged missing (offline, the samples with no
    valid neighbour in reach once raised IndexError)."""
    t, clean = reaches(count=2)
    pts = noisy(clean, SIGMA, 1)
    gap = np.arange(100, 112)
    pts[gap] = np.nan
    res = smooth_timed(t, pts, time_scale=0.005, engine=engine)
    assert np.isnan(res.points[gap]).all()
    assert all(res.flags[gap] & int(Flag.MISSING))
    assert not np.any(res.flags[gap] & int(Flag.INTERPOLATED))
    assert res.counts["interpolated"] == 0
    assert np.isfinite(np.delete(res.points, gap, axis=0)).all()


def test_degrees_default_by_mode_and_explicit_ones_win():
    offline, lagged = SmootherConfig(mode="offline"), SmootherConfig(mode="fixed-lag")
    assert (offline.fit_degree, offline.fit_time_degree, offline.cross_on_time) == (4, 4, True)
    assert (lagged.fit_degree, lagged.fit_time_degree, lagged.cross_on_time) == (2, 3, True)
    causal = SmootherConfig(mode="causal")
    assert (causal.fit_degree, causal.fit_time_degree, causal.cross_on_time) == (2, 2, False)
    assert (offline.automatic_corners, lagged.automatic_corners) == (True, False)
    assert not causal.automatic_corners
    mine = SmootherConfig(mode="offline", degree=1, time_degree=3)
    assert (mine.fit_degree, mine.fit_time_degree) == (1, 3)
    assert spread_bandwidths(offline) == spread_bandwidths(lagged) == OFFLINE_SPREAD_BANDWIDTHS
    assert spread_bandwidths(causal) == SPREAD_BANDWIDTHS


def test_fixed_lag_fits_across_the_track_on_time(monkeypatch):
    """With a 50 ms lag the cross-track fit on the exact timestamps (with the wider
    bandwidth and the agreement test that come with it) beats the paper's fit on the noisy
    along-track coordinate: on three fresh seeds each of the benchmark's reach, wander,
    lissajous and fast helix the moving RMSE is at least 8 % lower on average (measured
    0.87), lower on every run, and the still jitter at most 15 % higher on average (measured 1.08,
    0.81-1.35 per run)."""
    specs = [
        s
        for s in synthetic_specs()
        if s.rate == 120
        and (s.path in ("reach", "wander", "lissajous") or s.speed == 1.5)
        and not (s.spikes or s.dropouts or s.time_jitter)
    ]
    assert len(specs) == 4
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in (11, 12, 13)]

    def run():
        errors, jitters = [], []
        for case in cases:
            out = smooth_timed(case.times, case.noisy, mode="fixed-lag", lag=0.05).points
            errors.append(rms(out[case.moving] - case.truth[case.moving]))
            jitters.append(jitter(out[case.still_first]))
        return np.array(errors), np.array(jitters)

    errors, jitters = run()
    paper = property(lambda self: self.mode == "offline")  # the parametrisation before
    monkeypatch.setattr(SmootherConfig, "cross_on_time", paper)
    old_errors, old_jitters = run()
    assert np.mean(errors / old_errors) < 0.92
    assert np.all(errors < old_errors)
    assert np.mean(jitters / old_jitters) < 1.15


def test_fixed_lag_default_follows_a_cubic_motion_in_a_truncated_window():
    """At a time scale of 0.1 s a fixed-lag window reaches 0.3 s back but only 50 ms
    ahead.  On a straight line travelled with a cubic law of motion the fixed-lag default
    (cubic along-track) estimate is exact, in the reference and the kernel alike, while a
    quadratic one, whose cubic term no longer cancels in the lopsided window, is not."""
    from mlsstream import kernel
    from mlsstream.local import estimate

    t = np.arange(0.0, 2.0, 1.0 / 120.0)
    s = 0.3 * (t - 1.0) ** 3
    clean = np.column_stack([s, 0.5 * s, 0.2 * s])
    k = 100
    lo = int(np.searchsorted(t, t[k] - 0.3))
    hi = int(np.searchsorted(t, t[k] + 0.05 + 1e-9, side="right"))
    tw, pw = t[lo:hi], clean[lo:hi]
    errors = {}
    for time_degree in (None, 2):
        cfg = SmootherConfig(
            mode="fixed-lag", time_scale=0.1, bandwidth=1.0, time_degree=time_degree
        )
        ref = estimate(tw, pw, k - lo, noise=0.0, config=cfg).point
        fast = kernel.estimate(
            tw, pw, k - lo, noise=0.0, config=cfg, workspace=kernel.Workspace(tw.size)
        )[0]
        assert np.allclose(fast, ref, rtol=0.0, atol=1e-12)
        errors[time_degree] = float(np.abs(ref - clean[k]).max())
    assert errors[None] < 1e-12
    assert errors[2] > 1e-6


def test_fixed_lag_default_beats_a_quadratic_along_track_fit_on_a_helix():
    """At automatic parameters, the fixed-lag default (cubic along-track fit) has lower
    error on a noisy helix than the same smoother held at a quadratic (measured: 0.68x)."""
    t, clean = helix(duration=4.0)
    pts = noisy(clean, SIGMA, 3)
    cubic = smooth_timed(t, pts, mode="fixed-lag", lag=0.05).points
    quadratic = smooth_timed(t, pts, mode="fixed-lag", lag=0.05, time_degree=2).points
    assert rms(cubic - clean) < 0.85 * rms(quadratic - clean)


def test_offline_quartic_default_beats_quadratic_on_a_curved_path():
    """The offline default (every coordinate quartic in time) has lower error on a
    helix than the same smoother held at degree 2 (the streaming default)."""
    t, clean = helix(duration=4.0)
    pts = noisy(clean, SIGMA, 3)
    quartic = smooth_timed(t, pts).points
    quadratic = smooth_timed(t, pts, degree=2, time_degree=2).points
    assert rms(quartic - clean) < 0.95 * rms(quadratic - clean)


def test_a_dropout_longer_than_max_gap_is_not_bridged():
    t, clean = reaches(count=2)
    pts = noisy(clean, SIGMA, 1)
    gap = list(range(100, 160))  # 0.5 s
    pts[gap] = np.nan
    res = smooth_timed(t, pts, max_gap=0.25)
    assert np.isnan(res.points[gap]).all()
    assert not np.any(res.flags[gap] & int(Flag.INTERPOLATED))
    assert res.counts["segments"] == 2


def polygon(rate: float = 120.0, speed: float = 0.3):
    """A hand-drawn polygon with sharp corners, at constant speed; returns (t, points, corners)."""
    verts = np.array([[0, 0, 0], [0.3, 0, 0], [0.3, 0.2, 0], [0.1, 0.25, 0.05], [0, 0, 0]], float)
    pts, corners = [], []
    for a, b in itertools.pairwise(verts):
        n = int(np.linalg.norm(b - a) / speed * rate)
        corners.append(len(pts))
        pts.extend(a + f * (b - a) for f in np.arange(n) / n)
    return np.arange(len(pts)) / rate, np.array(pts), corners[1:]


def test_one_sided_windows_keep_corners_sharper():
    """Fusing past-only and future-only estimates stops the window at a corner."""
    t, clean, corners = polygon()
    pts = noisy(clean, SIGMA, 1)
    near = np.concatenate([np.arange(k - 3, k + 4) for k in corners])
    fused = smooth_timed(t, pts).points
    err = np.linalg.norm(fused - clean, axis=1)
    assert err[near].max() < 2.5 * SIGMA
    assert rms(fused - clean) < rms(pts - clean) / 3


def test_causal_scales_above_the_top_share_must_fit_still_or_agree_at_the_query(monkeypatch):
    """The residual test cannot see a causal estimate's bias at the window's end, so large
    scales passed it and lagged the motion: above CAUSAL_TOP_SHARE of the top scale a scale
    must also fit a tracker held still or agree at the query with the last scale within
    the share.  On three seeds each of the benchmark's reach and lissajous cases the
    moving RMSE is lower than with the test switched off (share 1), and the still jitter
    at most 5 % higher.  Before the bias test
    (test_causal_ladder_tests_the_time_fit_for_bias_at_the_query) it was 14 % lower; the
    bias test does most of that work now, and the share still takes 3.3 % off (measured
    0.967: reach 0.5-1 %, lissajous 3.4-7 %; 0.968 when it agreed with the previous rung
    instead).  A noisy car on a gentle curve, where long windows are right, loses
    nothing: with the still test alone it lost 27 % at 10 Hz (20.4 -> 26.7 mm)."""
    import mlsstream.config as config_module

    specs = [
        s
        for s in synthetic_specs()
        if s.path in ("reach", "lissajous") and s.rate == 120 and not (s.spikes or s.dropouts)
    ]
    assert len(specs) == 2
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in range(3)]

    def run(share):
        monkeypatch.setattr(config_module, "CAUSAL_TOP_SHARE", share)
        errors, jitters = [], []
        for case in cases:
            out = smooth_timed(case.times, case.noisy, mode="causal").points
            errors.append(rms(out[case.moving] - case.truth[case.moving]))
            jitters.append(jitter(out[case.still_first]))
        return np.array(errors), np.array(jitters)

    errors, jitters = run(config_module.CAUSAL_TOP_SHARE)
    old_errors, old_jitters = run(1.0)
    assert np.mean(errors / old_errors) < 0.98
    assert np.all(jitters < 1.05 * old_jitters)

    def car(share):
        monkeypatch.setattr(config_module, "CAUSAL_TOP_SHARE", share)
        t, truth, pts = _gnss_track(10.0)
        return rms(smooth_timed(t, pts, mode="causal").points - truth)

    assert car(0.4) < 1.02 * car(1.0)


def test_fixed_lag_scales_above_the_top_share_must_fit_still_or_agree_within_it(monkeypatch):
    """With a lag, a scale above FIXED_LAG_TOP_SHARE of the top must fit a tracker held
    still or agree at the query with the last scale within the share: the bias of the
    fixed-lag windows grew rung by rung, each step too small for the agreement with the
    previous rung.  On fresh seeds of the benchmark's 8 clean paths the moving RMSE is
    lower on the whole (measured: mean ratio 0.996, at most 1.0027; reach and lissajous
    to 0.984), the still jitter unchanged (at most +0.1 %), and the noisy GNSS car on a
    gentle curve, where long windows are right, loses under 1 % (measured +0.46 %)."""
    import mlsstream.config as config_module

    specs = [s for s in synthetic_specs() if not (s.spikes or s.dropouts or s.time_jitter)]
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in (0, 1, 2)]
    t, truth, pts = _gnss_track(10.0)
    # the rule alone, as measured before the second ladder (config.family_time_degree)
    monkeypatch.setattr(SmootherConfig, "family_time_degree", property(lambda self: None))

    def run(share):
        monkeypatch.setattr(config_module, "FIXED_LAG_TOP_SHARE", share)
        errors, jitters = _moving_error_and_still_jitter(cases, "fixed-lag", lag=0.05)
        car = rms(smooth_timed(t, pts, mode="fixed-lag", lag=0.05).points - truth)
        return errors, jitters, car

    errors, jitters, car = run(config_module.FIXED_LAG_TOP_SHARE)
    old_errors, old_jitters, old_car = run(1.0)
    assert np.mean(errors / old_errors) < 0.999
    assert np.all(errors < 1.01 * old_errors)
    assert np.all(jitters < 1.01 * old_jitters)
    assert car < 1.01 * old_car


def _moving_error_and_still_jitter(cases, mode, **params):
    """Per case: the RMS error in motion and the jitter on the first still segment."""
    errors, jitters = [], []
    for case in cases:
        out = smooth_timed(case.times, case.noisy, mode=mode, **params).points
        errors.append(rms(out[case.moving] - case.truth[case.moving]))
        jitters.append(jitter(out[case.still_first]))
    return np.array(errors), np.array(jitters)


def test_causal_ladder_tests_the_time_fit_for_bias_at_the_query(monkeypatch):
    """A causal window ends at the query, where a polynomial in time is at its worst; the
    residual averages the misfit over the window and let scales through whose estimate
    lagged the motion there.  With the bias test (local.bias_acceptance: one degree more
    in time must not move the estimate beyond its noise) the moving RMSE is lower on each
    of three fresh seeds of the benchmark's reach, fast helix, 1 kHz helix and lissajous
    (measured 0.745-0.973, mean 0.925; 0.948 over all 8 clean paths x 3 seeds, none
    higher), the still jitter stays on the whole (measured after the cases' 1 s lead-in,
    bench.cases.LEAD_IN: mean +2.3 %, +11 % on one of the 12; before it, during the
    smoother's warm-up, at most +4.4 %), and a noisy GNSS car on a gentle curve, where long
    windows are right, loses at most 3 % (measured +1.7 %)."""
    specs = [
        s
        for s in synthetic_specs()
        if not (s.spikes or s.dropouts or s.time_jitter)
        and ((s.path in ("reach", "lissajous") and s.rate == 120) or s.speed in (1.0, 1.5))
    ]
    assert len(specs) == 4
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in (11, 12, 13)]
    t, truth, pts = _gnss_track(10.0)
    # the bias test alone: the second ladder needs it (config.family_time_degree)
    monkeypatch.setattr(SmootherConfig, "family_time_degree", property(lambda self: None))

    errors, jitters = _moving_error_and_still_jitter(cases, "causal")
    car = rms(smooth_timed(t, pts, mode="causal").points - truth)
    monkeypatch.setattr(SmootherConfig, "bias_test", property(lambda self: False))
    old_errors, old_jitters = _moving_error_and_still_jitter(cases, "causal")
    old_car = rms(smooth_timed(t, pts, mode="causal").points - truth)
    assert np.all(errors < old_errors)
    assert np.mean(errors / old_errors) < 0.95
    assert np.all(jitters < 1.15 * old_jitters)
    assert np.mean(jitters / old_jitters) < 1.04
    assert car < 1.03 * old_car


def test_causal_estimate_also_climbs_a_ladder_one_degree_higher_in_time(monkeypatch):
    """A causal quadratic in time fails its bias test at the newest sample wherever the
    acceleration changes within the window, and its ladder stops at short, noisy scales;
    a cubic passes there and climbs further (config.family_time_degree).  Fused by inverse
    variance, on fresh seeds of the benchmark's 8 clean paths the moving RMSE falls
    (measured over seeds 11-13: mean ratio 0.937, 0.848 on a helix to 1.005 on the
    polygon), the still jitter stays on the whole (mean 0.98, at most 1.08), and the noisy
    GNSS car on a gentle curve loses little (measured +2.1 %).  The reference engine
    takes the same second ladder: both engines are compared on hostile streams
    elsewhere, and this comparison runs the compiled one."""
    specs = [s for s in synthetic_specs() if not (s.spikes or s.dropouts or s.time_jitter)]
    assert len(specs) == 8
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in (11, 12)]
    assert SmootherConfig(mode="causal").family_time_degree == 3
    assert SmootherConfig(mode="causal", time_scale=0.05).family_time_degree is None
    assert SmootherConfig(mode="causal", time_degree=3).family_time_degree is None
    assert SmootherConfig(mode="offline").family_time_degree is None

    ratios, jitters, car = _second_ladder_effect(monkeypatch, cases, "causal")
    assert np.mean(ratios) < 0.96
    assert np.all(ratios < 1.02)
    assert np.mean(jitters) < 1.03
    assert np.all(jitters < 1.12)
    assert car < 1.04


def test_fixed_lag_estimate_also_climbs_a_ladder_one_degree_lower_in_time(monkeypatch):
    """With a lag, a second ladder fits in time one degree lower (a quadratic against
    the cubic, with the bias test against it; config.family_time_degree) and joins the
    fusion only where it is clearly the less noisy (local.FAMILY_PREFERENCE): where it
    climbed further than the cubic.  On fresh seeds of the benchmark's 8 clean paths the
    still jitter falls (measured over seeds 11-13: mean ratio 0.923, at most 1.000), the
    moving RMSE stays (0.987 to 1.001), and the noisy GNSS car too (measured -0.2 %)."""
    specs = [s for s in synthetic_specs() if not (s.spikes or s.dropouts or s.time_jitter)]
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in (11, 12)]
    assert SmootherConfig(mode="fixed-lag", lag=0.05).family_time_degree == 2
    assert SmootherConfig(mode="fixed-lag", lag=0.05, time_scale=0.05).family_time_degree is None

    ratios, jitters, car = _second_ladder_effect(monkeypatch, cases, "fixed-lag", lag=0.05)
    assert np.mean(jitters) < 0.95
    assert np.all(jitters < 1.02)
    assert np.all(ratios < 1.01)
    assert car < 1.01


def _second_ladder_effect(monkeypatch, cases, mode, **params):
    """With the second ladder (config.family_time_degree) against without it: per case
    the ratios of the moving RMSE and of the still jitter, and the noisy GNSS car's RMSE
    ratio."""
    t, truth, pts = _gnss_track(10.0)
    errors, jitters = _moving_error_and_still_jitter(cases, mode, **params)
    car = rms(smooth_timed(t, pts, mode=mode, **params).points - truth)
    monkeypatch.setattr(SmootherConfig, "family_time_degree", property(lambda self: None))
    old_errors, old_jitters = _moving_error_and_still_jitter(cases, mode, **params)
    old_car = rms(smooth_timed(t, pts, mode=mode, **params).points - truth)
    return errors / old_errors, jitters / old_jitters, car / old_car


def test_offline_smooths_the_chosen_time_scales_over_time(monkeypatch):
    """Offline, each sample is estimated again at the geometric mean of its neighbours'
    ladder choices (local.smoothed_scales): one window's choice jumps between rungs of
    the ladder with the noise.  On fresh seeds of the benchmark's 8 clean paths the moving
    RMSE falls on average (measured: mean ratio 0.984 over seeds 11-13, 0.950 to 1.015)
    and the still jitter on the whole (mean ratio 0.86, at most 1.061)."""
    specs = [s for s in synthetic_specs() if not (s.spikes or s.dropouts or s.time_jitter)]
    assert len(specs) == 8
    cases = [make_synthetic(replace(s, seed=seed)) for s in specs for seed in (11, 12)]

    errors, jitters = _moving_error_and_still_jitter(cases, "offline")
    monkeypatch.setattr(SmootherConfig, "smooths_scales", property(lambda self: False))
    old_errors, old_jitters = _moving_error_and_still_jitter(cases, "offline")
    assert np.mean(errors / old_errors) < 0.99
    assert np.all(errors < 1.03 * old_errors)
    assert np.mean(jitters / old_jitters) < 1.0
    assert np.all(jitters < 1.1 * old_jitters)


@pytest.mark.parametrize("engine", ["compiled", "reference"])
@pytest.mark.parametrize("position", [(1.0, 2.0), None, ("a", 1.0, 2.0)])
def test_a_sample_without_three_coordinates_is_one_config_error(engine, position):
    """update() let numpy's or Python's unpacking error out (compiled), or took None and
    text as a position (reference)."""
    sm = StreamingSmoother(mode="causal", engine=engine)
    with pytest.raises(ConfigError, match="a sample needs a time and three coordinates"):
        sm.update(Sample(0.0, position))  # type: ignore[arg-type]
    assert sm.stats.received == 0
    assert [s.position for s in sm.update(Sample(0.1, (1, 2, 3)))] == [(1.0, 2.0, 3.0)]


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_flags_and_rows_that_are_not_numbers_are_one_config_error(engine):
    """A sample's flags of None escaped as int()'s TypeError (compiled) or as '|' between
    None and a Flag (reference, at its output); text in a block's flags or rows as numpy's
    'invalid literal for int()'."""
    sm = StreamingSmoother(mode="causal", engine=engine)
    with pytest.raises(ConfigError, match="a sample's flags must be a Flag, got None"):
        sm.update(Sample(0.0, (0.0, 0.0, 0.0), flags=None))  # type: ignore[arg-type]
    for kw in ({"flags": ["x"]}, {"rows": ["x"]}):
        with pytest.raises(ConfigError, match="flags and rows must be whole numbers"):
            sm.update_block([0.0], [[0.0, 0.0, 0.0]], **kw)
    assert sm.stats.received == 0
    out = sm.update(Sample(0.1, (1, 2, 3), flags=int(Flag.CORNER)))  # type: ignore[arg-type]
    assert [(s.position, s.flags) for s in out] == [
        ((1.0, 2.0, 3.0), Flag.CORNER | Flag.SEGMENT_START)
    ]
