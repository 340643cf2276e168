"""The linear floor of the benchmark: the best fixed linear filter, fitted to the truth."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import savgol_coeffs

from mlsstream import metrics
from mlsstream.bench import bounds, cases


@pytest.fixture(scope="module")
def reach() -> cases.Case:
    return cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, duration=5.0))


def slow_floor(case: cases.Case, back: int, ahead: int) -> float:
    """One equation per moving sample with a whole window and axis, written out."""
    design, target = [], []
    for i in range(back, case.n - ahead):
        window = case.noisy[i - back : i + ahead + 1]
        if case.moving[i] and case.valid[i] and not case.spike_mask[i] and np.isfinite(window).all():
            for axis in range(3):
                design.append([case.noisy[i + k, axis] for k in range(-back, ahead + 1)])
                target.append(case.truth[i, axis])
    a, b = np.array(design), np.array(target)
    w = np.linalg.lstsq(a, b, rcond=None)[0]
    err = (a @ w - b).reshape(-1, 3)  # rows of one sample are consecutive here
    return math.sqrt(np.mean(np.sum(err**2, axis=1)))


@pytest.mark.parametrize("ahead", [0.0, 0.05, bounds.SUPPORT])
def test_the_floor_is_the_least_squares_filter_written_out(reach, ahead):
    back, fwd = round(bounds.SUPPORT * reach.rate), round(ahead * reach.rate)
    assert bounds.linear_floor(reach, ahead) == pytest.approx(
        slow_floor(reach, back, fwd), rel=1e-9
    )


def apply_taps(case: cases.Case, taps: np.ndarray, back: int) -> np.ndarray:
    """``y_i = sum_k taps[k] x[i - back + k]`` where the window fits, NaN elsewhere."""
    out = np.full_like(case.noisy, np.nan)
    for i in range(back, case.n - (len(taps) - back - 1)):
        out[i] = taps @ case.noisy[i - back : i - back + len(taps)]
    return out


@pytest.mark.parametrize(("ahead", "window"), [(0, 25), (6, 13), (6, 31), (12, 25), (20, 41)])
def test_no_savitzky_golay_filter_of_that_reach_scores_below_the_floor(reach, ahead, window):
    # the quadratic fit over `window` samples, evaluated `ahead` samples before its end
    back = window - 1 - ahead
    taps = savgol_coeffs(window, 2, pos=back, use="dot")
    sg = metrics.rmse(apply_taps(reach, taps, back), reach.truth, reach.moving)
    floor = bounds.linear_floor(reach, ahead / reach.rate)
    assert back <= round(bounds.SUPPORT * reach.rate)
    assert floor < sg
    # and the floor is near what a good one does: within 40 % (the fit knows the truth)
    if ahead == 12 and window == 25:
        assert sg < 1.4 * floor


def test_more_look_ahead_never_raises_the_floor(reach):
    floors = [bounds.linear_floor(reach, a) for a in (0.0, 0.025, 0.05, 0.1, bounds.SUPPORT)]
    assert all(b <= a for a, b in itertools.pairwise(floors))
    # a causal filter is far from a centred one at 2 mm noise: the truth moves meanwhile
    assert floors[0] > 1.5 * floors[-1]


def test_samples_near_a_dropout_or_the_ends_are_left_out_of_the_floor():
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, duration=4.0, dropouts=2))
    back, fwd = round(bounds.SUPPORT * c.rate), 6
    rows = bounds.floor_rows(c, 0.05)
    bench = c.moving & c.valid & ~c.spike_mask
    assert not (rows & ~bench).any()
    for i in np.flatnonzero(bench):
        whole = i >= back and i + fwd < c.n and np.isfinite(c.noisy[i - back : i + fwd + 1]).all()
        assert rows[i] == whole
    assert 0.5 < rows.sum() / bench.sum() < 1.0  # the dropouts cost some, not all
    assert bounds.linear_floor(c, 0.05) == pytest.approx(slow_floor(c, back, fwd), rel=1e-9)


def test_no_floor_with_fewer_samples_than_taps():
    c = cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, duration=5.0))
    assert math.isfinite(bounds.linear_floor(c, 0.05))
    assert math.isnan(bounds.linear_floor(c, 0.05, support=2.0))  # 241 taps, 5 s of 120 Hz


@pytest.mark.parametrize("order", [1, 2])
def test_the_extrapolated_truth_is_exact_on_a_path_of_its_order(order):
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, duration=4.0, dropouts=2))
    t = c.times[:, None]
    exact = np.array([0.1, -0.2, 1.0]) + np.array([0.3, 0.1, -0.2]) * t
    if order == 2:
        exact = exact + np.array([-0.4, 0.2, 0.1]) * t**2
    path = replace(c, truth=exact)
    out = bounds.extrapolated_truth(path, order)
    assert c.gap.sum() == 24  # two dropouts of 100 ms
    np.testing.assert_allclose(out, exact, rtol=0, atol=1e-12)
    if order == 2:  # constant velocity misses the curvature, more the further it goes
        lower = bounds.extrapolated_truth(path, 1)
        miss = np.linalg.norm(lower - exact, axis=1)
        assert np.all(miss[~c.gap] == 0.0)
        assert miss[c.gap].min() > 0.0


def test_the_extrapolated_truth_starts_from_the_last_sample_before_each_dropout():
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, duration=4.0, dropouts=2))
    out = bounds.extrapolated_truth(c, 1)
    np.testing.assert_array_equal(out[~c.gap], c.truth[~c.gap])
    first = np.flatnonzero(c.gap & ~np.roll(c.gap, 1))
    for a in first:  # one step of the parabola's slope at the last sample before it
        k = a - 1
        tau = c.times[k - 2 : k + 1] - c.times[k]
        slope = np.polyfit(tau, c.truth[k - 2 : k + 1], 2)[1]
        np.testing.assert_allclose(out[a], c.truth[k] + slope * (c.times[a] - c.times[k]), atol=1e-12)
