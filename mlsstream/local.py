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
* :func:`mlsstream.mls.project` with the temporal fit of the along-line coordinate.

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

from mlsstream.config import WINDOW_SCALES, SmootherConfig
from mlsstream.mls import Frame, project
from mlsstream.sample import Flag, FloatArray

#: Automatic bandwidth floor: this many 3-D noise standard deviations.
NOISE_BANDWIDTHS = 3.0
#: Automatic bandwidth: this many time-weighted RMS distances of the window from the query.
SPREAD_BANDWIDTHS = 1.5
#: Smallest automatic bandwidth, metres (no tracker is better than 0.1 mm).
MIN_BANDWIDTH = 1e-4
#: Ratio of consecutive candidate time scales.
SCALE_RATIO = 1.5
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
    """

    point: FloatArray
    flags: Flag
    time_scale: float
    bandwidth: float
    gain: float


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

    Returns
    -------
    LocalEstimate
    """
    tau_all = times - times[k]
    floor = noise_bandwidth(noise) if config.bandwidth is None else config.bandwidth
    gamma = GAMMA * config.smoothness
    best: LocalEstimate | None = None
    init: Frame | None = None
    for h in time_scales(times, config):
        lo = int(np.searchsorted(tau_all, -WINDOW_SCALES * h, side="left"))
        hi = int(np.searchsorted(tau_all, WINDOW_SCALES * h, side="right"))
        tau = tau_all[lo:hi]
        p = points[lo:hi]
        w = np.exp(-0.5 * (tau / h) ** 2)
        if config.bandwidth is None:
            d = p - points[k]
            spread = math.sqrt(float(w @ np.einsum("ij,ij->i", d, d)) / float(w.sum()))
            s = max(floor, SPREAD_BANDWIDTHS * spread)
        else:
            s = floor
        res = project(
            p,
            points[k],
            bandwidth=s,
            degree=config.degree,
            weights=w,
            times=tau,
            query_time=0.0,
            time_degree=config.time_degree,
            init=init,
        )
        if not res.flags & Flag.FALLBACK_MEAN:
            init = res.frame  # warm start of the next, larger scale
        n_eff = float(w.sum()) ** 2 / float(w @ w)
        expected = 3.0 * noise * noise
        if best is not None and res.residual > expected * (
            1.0 + gamma * math.sqrt(2.0 / (3.0 * n_eff))
        ):
            break
        best = LocalEstimate(res.point, res.flags & ~Flag.FRAME_ARBITRARY, h, s, res.gain)
    assert best is not None  # the first scale is always accepted
    return best
