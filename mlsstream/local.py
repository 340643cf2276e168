"""The space-time local estimate of one timed sample (reference implementation, pure numerics).

For a query sample ``k`` of one tracker's window (times ``t``, positions
``p``), and a time scale ``h``:

* time weights ``exp(-(t_i - t_k)**2 / (2 h**2))`` over ``|t_i - t_k| <= 3 h``
  (and never beyond the window the mode allows: no future in causal mode,
  ``lag`` seconds of it in fixed-lag mode);
* spatial bandwidth ``s``: the user's, or the larger of three 3-D noise
  standard deviations and 1.5 times the time-weighted RMS distance of the
  window's points from the query, so that the MLS weights never cut the
  time window short on a smooth path but still separate the branches of a
  hairpin;
* :func:`mlsstream.mls.project` with the temporal fit of the along-line coordinate
  (degrees ``config.fit_time_degree`` and ``config.fit_degree``: 4 offline, 3 and 2
  fixed-lag, 2 causal); offline the cross-track coordinates are fitted against time too
  (``config.cross_on_time``).  One-sided windows fit at most degree ``SIDE_DEGREE``.

The time scale is either fixed or chosen per sample by a goodness-of-fit
rule in the spirit of Lepski's method: time scales grow geometrically
(ratio 1.5) from about one sample interval, and a scale is accepted while
the local model still fits its window, that is while the weighted mean
squared residual of the window's points about the fitted local curve stays
within ``3 sigma**2 (1 + gamma sqrt(2 / (3 n_eff)))`` (``sigma`` the noise
level, ``n_eff`` the window's effective number of samples, ``gamma`` the
chi-square margin scaled by ``smoothness``).  The last accepted estimate is
the output.  On a still or steady segment every scale fits and the largest
wins (maximum averaging); at a turn or a start of motion the residuals of
the large scales show the model failing and a small scale is kept (little
lag, little rounding).  A test on the estimates themselves (intersection of
confidence intervals) was tried first and detected the bias of over-long
windows on curved paths too late.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from mlsstream.config import WINDOW_SCALES, SmootherConfig
from mlsstream.mls import Frame, project
from mlsstream.sample import Flag, FloatArray

#: Automatic bandwidth floor: this many 3-D noise standard deviations.
NOISE_BANDWIDTHS = 3.0
#: Automatic bandwidth: this many time-weighted RMS distances of the window from the query.
SPREAD_BANDWIDTHS = 1.5
#: The same offline, where every local coordinate is fitted against time and the spatial
#: weights no longer shape the fit along a curve: nearly flat over the window (weight 0.95
#: at the RMS distance) measured 3-8 % lower RMSE than 1.5 on the benchmark's smooth paths.
OFFLINE_SPREAD_BANDWIDTHS = 3.0
#: Smallest automatic bandwidth, metres (no tracker is better than 0.1 mm).
MIN_BANDWIDTH = 1e-4
#: Ratio of consecutive candidate time scales.
SCALE_RATIO = 1.5
#: Outlier threshold: this many 3-D noise standard deviations beyond the local step length.
HAMPEL_NOISES = 4.0
#: Half-width (samples) of the Hampel neighbourhood.
HAMPEL_HALF = 2

#: One-sided estimates join the fusion when their variance is below this many times the
#: two-sided one's (fully below half of it): they matter at corners and cannot bias curves.
SIDE_PREFERENCE = 4.0
#: One-sided windows fit polynomials of at most this degree: the variance of a fit at the
#: end of its window grows about as (degree + 1)**2, so quartic one-sided estimates would
#: hardly ever be precise enough to join the fusion, and corners would be rounded.
SIDE_DEGREE = 2
#: Half-width of the acceptance ramp of the residual test, in its standard deviations.
RAMP = 1.0
#: Margin of the residual test, in standard deviations of the residual's chi-square, at smoothness 1.
GAMMA = 3.0


class LocalEstimate(NamedTuple):
    """A smoothed position and how it was obtained.

    Attributes
    ----------
    point : (3,) ndarray
        Metres.
    flags : Flag
        Fallbacks taken by the projection.
    time_scale : float
        Seconds; the time scale used.
    bandwidth : float
        Metres; the spatial bandwidth used.
    gain : float
        Noise gain of the estimate (see :class:`mlsstream.mls.Projection`).
    work : tuple of 4 int
        Work counters for the flop model of ``mlsstream bench --speed``,
        summed over every projection made: projections, fixed-point
        iterations, window samples, window samples times iterations.
    """

    point: FloatArray
    flags: Flag
    time_scale: float
    bandwidth: float
    gain: float
    work: tuple[int, int, int, int] = (0, 0, 0, 0)


def estimate_noise(times: FloatArray, points: FloatArray) -> float:
    """Robust per-axis noise standard deviation (metres) of a sampled path.

    Each interior sample is compared with the linear interpolation of its two
    neighbours at its own time; for white noise of standard deviation
    ``sigma`` that residual has standard deviation ``sigma * sqrt(1 + a**2 +
    b**2)`` (``a``, ``b`` the interpolation weights), so irregular sampling is
    handled.  The median absolute residual (times 1.4826) ignores spikes and
    real accelerations.  Returns 0.0 with fewer than 3 samples.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> t = np.cumsum(rng.uniform(0.006, 0.010, 5000))
    >>> round(estimate_noise(t, rng.normal(0, 0.002, (5000, 3))) * 1000, 1)
    2.0
    """
    t = np.asarray(times, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 3:
        return 0.0
    dt_prev = t[1:-1] - t[:-2]
    dt_next = t[2:] - t[1:-1]
    b = dt_prev / (dt_prev + dt_next)  # weight of the next sample
    a = 1.0 - b
    resid = p[1:-1] - (a[:, None] * p[:-2] + b[:, None] * p[2:])
    scaled = resid / np.sqrt(1.0 + a * a + b * b)[:, None]
    return float(1.4826 * np.median(np.abs(scaled)))


def outliers(points: FloatArray, noise: float) -> tuple[npt.NDArray[np.bool_], FloatArray]:
    """Flag spikes in a window with a Hampel test against the neighbours in time.

    Sample ``i`` is an outlier when it lies farther from the componentwise
    median of samples ``i-2 .. i+2`` (those in the window) than
    ``4 sqrt(3) sigma`` plus the median step length between its neighbours
    (so fast motion is not mistaken for a spike).  For white noise a false
    alarm has a probability of about 1e-12; a spike of 10 sigma is caught
    on a still or slow path.

    Returns
    -------
    mask : (n,) bool ndarray
        True for outliers.
    medians : (n, 3) ndarray
        The neighbourhood medians (a robust stand-in for an outlier's position).
    """
    n = points.shape[0]
    mask = np.zeros(n, dtype=bool)
    medians = points.copy()
    if noise <= 0.0 or n < 3:
        return mask, medians
    base = HAMPEL_NOISES * math.sqrt(3.0) * noise
    for i in range(n):
        a, b = max(0, i - HAMPEL_HALF), min(n, i + HAMPEL_HALF + 1)
        if b - a < 3:
            continue
        medians[i] = np.median(points[a:b], axis=0)
        others = [j for j in range(a, b) if j != i]
        steps = np.linalg.norm(np.diff(points[others], axis=0), axis=1)
        mask[i] = np.linalg.norm(points[i] - medians[i]) > base + float(np.median(steps))
    return mask, medians


def robust_noise(times: FloatArray, points: FloatArray) -> float:
    """:func:`estimate_noise` of the window without its spikes.

    A spike shifts the plain estimate a little (it enters three residuals);
    leaving it out (its neighbours are then compared across the hole, which
    :func:`estimate_noise` allows for) keeps the noise level, and with it every
    choice that depends on it, the same as if the spike had never been there.
    Replacing spikes by their Hampel medians instead was measured to lower
    the level by 5 % when the spike sat at a window's edge, enough to move
    a fixed-lag output 0.5 mm away at a change of acceleration.
    """
    noise = estimate_noise(times, points)
    mask, _medians = outliers(points, noise)
    if not mask.any():
        return noise
    return estimate_noise(times[~mask], points[~mask])


def spread_bandwidths(config: SmootherConfig) -> float:
    """The automatic bandwidth's multiple of the window's RMS distance from the query."""
    return OFFLINE_SPREAD_BANDWIDTHS if config.cross_on_time else SPREAD_BANDWIDTHS


def noise_bandwidth(noise: float) -> float:
    """The automatic bandwidth floor (metres) for a per-axis noise level (metres)."""
    return max(NOISE_BANDWIDTHS * math.sqrt(3.0) * noise, MIN_BANDWIDTH)


def time_scales(times: FloatArray, config: SmootherConfig) -> list[float]:
    """Candidate time scales (seconds) for a window, smallest first.

    A fixed ``config.time_scale`` gives one candidate.  Otherwise a geometric
    series of ratio 1.5 from ``max(min_time_scale, median interval)`` up to
    ``max_time_scale``.
    """
    if config.time_scale is not None:
        return [config.time_scale]
    dt = float(np.median(np.diff(times))) if times.size > 1 else config.min_time_scale
    h = max(config.min_time_scale, dt)
    out = [h]
    while out[-1] * SCALE_RATIO <= config.max_time_scale * (1 + 1e-12):
        out.append(out[-1] * SCALE_RATIO)
    return out


def estimate(
    times: FloatArray,
    points: FloatArray,
    k: int,
    *,
    noise: float,
    config: SmootherConfig,
    virtual: bool = False,
) -> LocalEstimate:
    """Smoothed position of sample ``k`` of a window.

    Parameters
    ----------
    times : (n,) ndarray
        Seconds, strictly increasing; the window the mode allows (no sample
        beyond ``t_k + lag``).
    points : (n, 3) ndarray
        Finite positions, metres.
    k : int
        Index of the query sample.
    noise : float
        Per-axis noise standard deviation, metres (0 for noise-free data).
    config : SmootherConfig
    virtual : bool
        Sample ``k`` is not a measurement but a time to bridge (a dropout):
        its position is only a first guess (the interpolation of its
        neighbours), it takes no part in any fit, and the output is flagged
        ``INTERPOLATED``.

    Returns
    -------
    LocalEstimate
    """
    tau_all = times - times[k]
    spikes, medians = outliers(points, noise)
    keep = ~spikes
    if virtual:
        keep[k] = False
    query = medians[k] if spikes[k] and not virtual else points[k]
    floor = noise_bandwidth(noise) if config.bandwidth is None else config.bandwidth
    gamma = GAMMA * config.smoothness
    scales = time_scales(times, config)
    # One-sided windows serve corners; around a dropout they would only extrapolate.
    sides = (0, -1, 1) if 0 < k < times.size - 1 and not virtual else (0,)
    found = []
    # Bridging a dropout with no measured sample after it is extrapolation: a quadratic
    # in time runs away within a few of its window lengths, constant velocity does not.
    # (The same holds for cross-track coordinates fitted against time, offline.)
    extrapolating = virtual and not np.any(keep & (tau_all > 0.0))
    tdeg, deg = config.fit_time_degree, config.fit_degree
    if extrapolating:
        tdeg = min(tdeg, 1)
        deg = min(deg, 1) if config.cross_on_time else deg
    for side in sides:
        est = _select(
            tau_all,
            points,
            keep,
            query,
            scales,
            side,
            noise,
            floor,
            gamma,
            config,
            deg if side == 0 else min(deg, SIDE_DEGREE),
            tdeg if side == 0 else min(tdeg, SIDE_DEGREE),
            virtual,
        )
        if est is not None:
            found.append(est)
    if not found:  # no measured sample within reach of any scale
        if virtual:  # not bridged: the dropout stays missing
            return LocalEstimate(np.full(3, np.nan), Flag(0), 0.0, floor, np.inf)
        return LocalEstimate(query.copy(), Flag.FALLBACK_RAW, 0.0, floor, 3.0)
    work = tuple(int(sum(c)) for c in zip(*(e.work for e in found), strict=True))
    if len(found) == 1 or noise <= 0.0:
        best = found[0]
        point, flags, h, s, gain = (
            best.point,
            best.flags,
            best.time_scale,
            best.bandwidth,
            best.gain,
        )
    else:
        # Fuse the two-sided and the one-sided (past-only, future-only) estimates with
        # weights 1 / variance**2; a one-sided estimate joins only when its variance is
        # below SIDE_PREFERENCE times the two-sided one's (ramping in), because on a
        # smooth curve its extrapolation is biased.  At a corner the two-sided scale
        # stays small while the side lying on one straight stretch grows, so the
        # window effectively stops at the corner.
        two = found[0].gain
        inv = np.array(
            [two**-2]
            + [
                e.gain**-2 * min(1.0, max(0.0, SIDE_PREFERENCE * two / e.gain - 1.0))
                for e in found[1:]
            ]
        )
        share = inv / inv.sum()
        point = sum(f * e.point for f, e in zip(share, found, strict=True))
        flags = Flag(0)
        for f, e in zip(share, found, strict=True):
            if f > 0.0:
                flags |= e.flags
        h = float(sum(f * e.time_scale for f, e in zip(share, found, strict=True)))
        s = float(sum(f * e.bandwidth for f, e in zip(share, found, strict=True)))
        gain = float(sum(f * e.gain for f, e in zip(share, found, strict=True)))
    if virtual:
        flags |= Flag.INTERPOLATED
    elif spikes[k]:
        flags |= Flag.OUTLIER
    return LocalEstimate(point, flags, h, s, gain, work)


def _select(
    tau_all, points, keep, query, scales, side, noise, floor, gamma, config, deg, tdeg, virtual
):
    """Soft selection of the time scale for one window family.

    ``side`` 0: two-sided windows ``|tau| <= 3h``; -1: the past half ``-3h <= tau <= 0``;
    +1: the future half.  Each scale's residual test gives an acceptance in [0, 1] (a
    linear ramp around the threshold); the output mixes the estimates with the
    probability that scale j is the last one accepted, so it moves continuously with
    the data.  Returns a LocalEstimate, or None when no scale reaches a measured sample.
    """
    point = np.zeros(3)
    flags = Flag(0)
    mix = {"h": 0.0, "s": 0.0, "gain": 0.0}
    alive = 1.0  # probability that every scale so far was accepted
    prev: tuple[FloatArray, Flag, float, float, float] | None = None
    init: Frame | None = None
    projections = iterations = fitted = iterated = 0
    for h in scales:
        lo = int(np.searchsorted(tau_all, -WINDOW_SCALES * h if side <= 0 else 0.0, side="left"))
        hi = int(np.searchsorted(tau_all, WINDOW_SCALES * h if side >= 0 else 0.0, side="right"))
        tau = tau_all[lo:hi]
        p = points[lo:hi]
        w = np.exp(-0.5 * (tau / h) ** 2) * keep[lo:hi]
        if not w.any():
            continue  # no measured sample this close (the middle of a dropout)
        if virtual and not _bridgeable(tau, w, h):
            continue
        if config.bandwidth is None:
            d = p - query
            spread = math.sqrt(float(w @ np.einsum("ij,ij->i", d, d)) / float(w.sum()))
            s = max(floor, spread_bandwidths(config) * spread)
        else:
            s = floor
        res = project(
            p,
            query,
            bandwidth=s,
            degree=deg,
            weights=w,
            times=tau,
            query_time=0.0,
            time_degree=tdeg,
            cross_on_time=config.cross_on_time,
            init=init,
        )
        projections += 1
        iterations += res.iterations
        fitted += tau.size
        iterated += tau.size * res.iterations
        if not res.flags & Flag.FALLBACK_MEAN:
            init = res.frame  # warm start of the next, larger scale
        accept = 1.0 if prev is None else acceptance(res.residual, noise, w, gamma)
        if prev is not None:
            share = alive * (1.0 - accept)  # probability that the previous scale was the last
            if share > 0.0:
                _mix_in(prev, share, point, mix)
                flags |= prev[1]
        alive *= accept
        if alive == 0.0:
            break
        prev = (res.point, res.flags & ~Flag.FRAME_ARBITRARY, h, s, res.gain)
    if prev is None:
        return None
    if alive > 0.0:
        _mix_in(prev, alive, point, mix)
        flags |= prev[1]
    return LocalEstimate(
        point,
        flags,
        mix["h"],
        mix["s"],
        mix["gain"],
        (projections, iterations, fitted, iterated),
    )


def _bridgeable(tau: FloatArray, w: FloatArray, h: float) -> bool:
    """Can a window bridge a dropout at tau = 0?  Measured samples on both sides, or
    (extrapolating, nothing measured ahead) the nearest one within one time scale."""
    measured = tau[w > 0.0]
    if measured.min() < 0.0 < measured.max():
        return True
    return bool(measured.max() <= 0.0 and -measured.max() <= h)


def acceptance(residual: float, noise: float, weights: FloatArray, gamma: float) -> float:
    """How far a scale's local model fits its window: 1 well inside the test, 0 beyond it.

    The statistic is the excess of the weighted mean squared residual over
    its expectation ``3 sigma**2``, in units of its standard deviation
    ``3 sigma**2 sqrt(2 / (3 n_eff))``; the acceptance ramps linearly from 1
    to 0 as it goes from ``gamma - 1`` to ``gamma + 1``.
    """
    expected = 3.0 * noise * noise
    if expected <= 0.0:
        return 1.0 if residual <= 0.0 else 0.0
    n_eff = float(weights.sum()) ** 2 / float(weights @ weights)
    z = (residual / expected - 1.0) / math.sqrt(2.0 / (3.0 * n_eff))
    return min(1.0, max(0.0, 0.5 * (gamma + RAMP - z) / RAMP))


def _mix_in(est, share: float, point: FloatArray, mix: dict[str, float]) -> None:
    point += share * est[0]
    mix["h"] += share * est[2]
    mix["s"] += share * est[3]
    mix["gain"] += share * est[4]
