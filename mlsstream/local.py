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
  fixed-lag, 2 causal); offline and fixed-lag the cross-track coordinates are fitted
  against time too (``config.cross_on_time``).  One-sided windows fit at most degree ``SIDE_DEGREE``.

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
windows on curved paths too late.  The two-sided family's last candidate is
a tracker held still (:func:`still_fit`, the window's mean at the last
accepted scale): it must pass the residual test and also agree with the
fitted estimate at the query (:func:`agreement`), the place a slow drift
would show as lag; it cuts a still tracker's jitter by 25-45 %.  Causally
(``config.bias_test``) each scale after the first must also pass a test at the
query itself, the newest sample, where the residual cannot see a causal fit's
error: one degree more in time must not move the estimate beyond its noise
(:func:`bias_acceptance`).  Offline (``config.smooths_scales``) the two-sided
family's choice is made twice: each sample is estimated again at the geometric mean of
its neighbours' first choices (:func:`smoothed_scales`).

Offline (``config.automatic_corners``), near an automatically detected sharp corner (:func:`find_corner`: a
nested least-squares test for a jump of velocity, computed once per sample on the
whole segment by :func:`segment_corner_statistics`) the estimate is instead two
quadratics in time joined at the corner (:func:`corner_fit`), flagged
``CORNER``: no neighbourhood reaches across the corner.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from statistics import median
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from mlsstream.config import TIME_EPS, WINDOW_SCALES, SmootherConfig
from mlsstream.mls import Frame, project
from mlsstream.sample import Flag, FloatArray

#: Automatic bandwidth floor: this many 3-D noise standard deviations.
NOISE_BANDWIDTHS = 3.0
#: Automatic bandwidth: this many time-weighted RMS distances of the window from the query.
SPREAD_BANDWIDTHS = 1.5
#: The same offline and fixed-lag, where every local coordinate is fitted against time
#: and the spatial weights no longer shape the fit along a curve: nearly flat over the
#: window (weight 0.95 at the RMS distance) measured 3-8 % lower RMSE than 1.5 on the
#: benchmark's smooth paths offline (fixed-lag: as low on the whole, helix at 1.5 m/s -7 %).
OFFLINE_SPREAD_BANDWIDTHS = 3.0
#: Smallest automatic bandwidth, metres (no tracker is better than 0.1 mm).
MIN_BANDWIDTH = 1e-4
#: Ratio of consecutive candidate time scales.
SCALE_RATIO = 1.5
#: Outlier threshold: this many 3-D noise standard deviations beyond the local step length.
HAMPEL_NOISES = 4.0
#: Half-width (samples) of the Hampel neighbourhood.
HAMPEL_HALF = 2
#: A sample farther in time than this many of its neighbours' median sample intervals
#: from its nearest neighbour (the first one after a dropout, at a window's end) is not
#: tested: it has nothing close to be compared with.  Tested, it was taken for a spike
#: whenever the tracker moved during the dropout, and causal output jumped 2 cm.
HAMPEL_GAP = 2.0
#: A bridge past the last measured sample may stray twice as far as the median speed of
#: this many nearest measured samples carries it (see :func:`implausible_bridge`).
BRIDGE_SPEED_SAMPLES = 4

#: Offline and fixed-lag (the fits on time, ``config.cross_on_time``), a larger time scale
#: must also agree at the query with the smaller one it would replace (:func:`agreement`),
#: when that one is more precise than a raw sample (a gain below 3, the three axes'
#: noise).  The residual test averages the misfit over the window, so it lets a scale grow
#: past where its bias at the query matters; with this test offline RMSE measured 1-10 %
#: lower on 9 of the 11 synthetic cases (2.5 % higher on the jittered timestamps), and
#: fixed-lag 50 ms 1-28 % lower on 8 of them than without it (helix at 1 kHz -28 %,
#: polygon -15 %; at most 2 % higher on the other three).  Causally it was measured
#: to stop the ladder early on still segments too (still jitter +45 %), so there it only
#: serves the scales above ``config.top_share`` (see :func:`_select`).
AGREEMENT_MAX_GAIN = 3.0
#: In every mode, a scale extrapolating a dropout (nothing measured after it) must agree
#: with the smaller one too, when that one's gain is at most this (its error about 1.8
#: raw samples').  The residual test cannot see a bias where nothing is measured.  On the
#: bridged rows of the benchmark's dropout case over 12 seeds (fixed lag 50 ms, each row
#: estimated on its own window), the gap RMSE averaged 2.17 noise sigmas without the test
#: and 1.86 with it; without this bound, a wild estimate at the smallest scale (gain 51)
#: rejected the better larger ones (2.07).
EXTRAPOLATION_MAX_GAIN = 10.0
#: A gain must be below those bounds by this relative margin: a fit through all of its
#: samples (three samples, a quadratic) has a gain of exactly 3, a raw sample's, and
#: compared bare, rounding put it on either side of AGREEMENT_MAX_GAIN in the two
#: engines (outputs of short windows differed by up to 4 mm, one of the bench's Quest
#: rows by 0.6 mm).  Such a fit does not judge the next scale: it only repeats its samples.
GAIN_MARGIN = 1.0 - 1e-9
#: The scale tests of a window with no noise estimate (fewer than 3 samples measured, or
#: exact data) take this fraction of the window's largest coordinate (metres) as their
#: noise: its estimates are the same only up to rounding, and the tests' exact
#: comparisons with zero (is the residual 0, do two estimates of one sample agree) came
#: out either way in the two engines (a bridged sample with one measured neighbour was
#: flagged FALLBACK_MEAN in one of them).  Rounding is about 1e-16 of that coordinate, so
#: 1e-12 leaves a wide margin and lies orders of magnitude below real noise even in
#: Earth-centred coordinates (6 um at 6.4e6 m).  At 1e-10 it was 0.64 mm there, above the
#: noise of a good GNSS fix: it replaced the noise estimate in every scale test, and the
#: same track smoothed in ECEF came out up to 1.7 times noisier than in a local frame.
ROUNDING_NOISE = 1e-12
#: Causal mode (``config.bias_test``): a larger time scale must also pass the bias test
#: at the query (:func:`bias_acceptance`): a fit of the along-track coordinate with one
#: degree more in time must not move the estimate beyond its noise.  Its threshold is
#: this many times the other tests' ``gamma``: at 1 (each scale's false alarms about 5 %)
#: the test stopped still trackers early (still jitter +22 % on the bench's wander), at
#: 1.5 it left every still jitter of the bench unchanged.  On the bench's 14 cases it cut
#: the causal moving RMSE at default parameters by 3.5 % (geometric mean; every case
#: lower: the 1 kHz helix -16 %, reach -5.5 %, the real recordings -0.1 to -0.3 %), and
#: a noisy GNSS car on a gentle curve, where long windows are right, lost 1.7 % at 10 Hz.
#: Comparing the whole projections at degrees 2 and 3 instead (the cross-track curve at
#: the other t* too) needed a gain floor and a minimum scale to keep still trackers, and
#: measured no better but on the fast helix.
BIAS_GAMMAS = 1.5

#: Offline (``config.smooths_scales``), the second pass's two-sided time scale at a sample
#: is the geometric mean of the ladder's choices at its neighbours, Gaussian-weighted in
#: time with this many of the sample's own chosen scale as standard deviation (cut at 3).
SCALE_SMOOTHING = 1.0
#: ... but never above the sample's own choice within CORNER_SEP samples of a suspected
#: corner: a corner statistic above this fraction of CORNER_CHI2, confirmed or not (the
#: samples a confirmed corner's fit serves have no second pass at all; P(chi2_3 > 15) =
#: 0.18 % per sample and span on a path the null fits).  There
#: the ladder stops early, as it should, and its neighbours' longer scales pooled in
#: rounded the turn: on the bench's polygon at seeds 1-4 the corner test missed turns of
#: 46-75 degrees (statistics 18-22: shallow turns, or beside the motion's start or stop,
#: where a window cannot grow), and the second pass raised the corner error there from
#: 2.5-4.1 mm (first pass alone) to 3.3-4.6 mm.
#: With this rule the corner error over the 5 seeds averaged 3.06 mm instead of 3.72; the
#: other cases' RMSE moved by -0.5 % to +1.4 % (geometric mean +0.16 %).  Never raising any
#: sample's scale gave the same corners but cost the reaches and the wander 2-4 %.
SUSPECTED_CORNER = 0.5

#: One-sided estimates join the fusion when their variance is below this many times the
#: two-sided one's (fully below half of it): they matter at corners and cannot bias curves.
SIDE_PREFERENCE = 4.0
#: With a lag, the second ladder's estimate, one degree lower in time
#: (:attr:`SmootherConfig.family_time_degree`), joins the fusion only when its variance is
#: below this many times the first one's (fully below half of that).  Fused by variance
#: alone, the quadratic lowered the fixed-lag RMSE on 12 of the bench's 14 cases, but on
#: the fast helix it rose 7 %: there the two ladders stop at about the same short scale,
#: where the quadratic's bias near the window's middle escapes its test.  Ramped in, it
#: joins where it climbed further than the cubic (still and straight stretches): on the
#: bench still jitter 6-15 % lower, moving RMSE -1.3 % to +0.3 %.  At 1 the polygon's
#: corner error rose from 3.79 to 3.90 mm; at 0.8 it stays (0.6 gains less jitter).
FAMILY_PREFERENCE = 0.8
#: One-sided windows fit polynomials of at most this degree: the variance of a fit at the
#: end of its window grows about as (degree + 1)**2, so quartic one-sided estimates would
#: hardly ever be precise enough to join the fusion, and corners would be rounded.
SIDE_DEGREE = 2
#: Half-width of the acceptance ramp of the residual test, in its standard deviations.
RAMP = 1.0
#: Margin of the residual test, in standard deviations of the residual's chi-square, at smoothness 1.
GAMMA = 3.0

# Automatic sharp corners (see find_corner).
#: Half-widths, in samples, of the windows on which a corner is tested, smallest first.
CORNER_SPANS = (6, 9, 14, 21, 32, 48)
#: Corner test threshold on the drop of the residual sum of squares, in noise variances.
#: Under Gaussian noise the drop is a chi-square with 3 degrees of freedom on any path
#: the null model fits: P(chi2_3 > 30) = 1.4e-6 per sample and span, below 8.3e-6 per
#: sample over the 6 spans (about one false corner per 17 minutes of one 120 Hz tracker).
CORNER_CHI2 = 30.0
#: A corner is the largest test statistic within this many samples either side.
CORNER_SEP = 3
#: Measured samples needed on each side of a tested corner (5: the quartic of the test
#: is determined by one side alone, so its least-squares problems are never singular).
CORNER_MIN_SIDE = 5
#: With fewer measured samples than this on a side, the null model of the corner test is
#: the quartic alone: over so short a side an acceleration or jerk jump cannot mimic a
#: velocity jump, and the test keeps its power (measured without a false alarm on the
#: benchmark's smooth cases, windows cut 5 to 16 samples after the tested sample).
CORNER_FULL_NULL = 14
#: A corner fit serves queries within this fraction of its window's half-width on their
#: side of the corner.
CORNER_REACH = 0.5
#: The join of a corner fit is placed to this fraction of a sample interval.
KNOT_STEPS = 4
#: Measured samples the join of a corner fit keeps on each side.
KNOT_MIN_SIDE = 3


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
    work : tuple of 6 int
        Work counters for the flop model of ``mlsstream bench --speed``,
        summed over every projection made: projections, fixed-point
        iterations, window samples, window samples times iterations; then
        the window samples whose time weights the kernel computes (a one-sided
        window takes the two-sided family's at the same ladder level), and the
        ladder levels visited.
    two_sided_scale : float
        Seconds; the time scale of the two-sided family alone, before the fusion
        with the one-sided ones (NaN when it has none, as at a corner fit).
    """

    point: FloatArray
    flags: Flag
    time_scale: float
    bandwidth: float
    gain: float
    work: tuple[int, ...] = (0, 0, 0, 0, 0, 0)
    two_sided_scale: float = math.nan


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


def outliers(
    times: FloatArray, points: FloatArray, noise: float
) -> tuple[npt.NDArray[np.bool_], FloatArray]:
    """Flag spikes in a window with a Hampel test against the neighbours in time.

    Sample ``i`` is an outlier when it lies farther from the componentwise
    median of samples ``i-2 .. i+2`` (those in the window) than
    ``4 sqrt(3) sigma`` plus the median step length between its neighbours
    (so fast motion is not mistaken for a spike).  For white noise a false
    alarm has a probability of about 1e-12; a spike of 10 sigma is caught
    on a still or slow path.  A sample more than ``HAMPEL_GAP`` median
    sample intervals (of its neighbours) from its nearest neighbour in time
    is not tested.

    The step allowance covers the motion between the sample and the median
    when they are at most one sample interval apart in time (the newest
    sample of a causal window is one interval after its neighbourhood's
    median); farther (a lopsided neighbourhood: a dropout or a rejected
    sample on one side), it grows in proportion: ``step * max(1, |t_i -
    median time| / median interval)``.  Without that, the first sample after a
    missing one on a 1 Hz stream moving 0.3 rad a sample was flagged and
    replaced by an estimate 2 m off.

    Parameters
    ----------
    times : (n,) ndarray
        Seconds, increasing.
    points : (n, 3) ndarray
        Metres.
    noise : float
        Per-axis noise level, metres (0: nothing is tested).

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
    # Python floats and statistics.median (the same (a + b) / 2 as np.median for an
    # even count): np.median's overhead on five numbers made this loop most of the
    # reference engine's time.
    tl, pl = times.tolist(), points.tolist()
    for i in range(n):
        a, b = max(0, i - HAMPEL_HALF), min(n, i + HAMPEL_HALF + 1)
        if b - a < 3:
            continue
        others = [j for j in range(a, b) if j != i]
        nearest = min(abs(tl[j] - tl[i]) for j in others)
        interval = median([tl[k] - tl[j] for j, k in pairwise(others)])
        if nearest > HAMPEL_GAP * interval + TIME_EPS:
            continue
        medians[i] = [median(axis) for axis in zip(*pl[a:b], strict=True)]
        steps = [_length(pl[k], pl[j]) for j, k in pairwise(others)]
        offset = abs(tl[i] - median(tl[a:b]))
        allow = median(steps) * max(1.0, offset / interval)
        mask[i] = _length(pl[i], medians[i].tolist()) > base + allow
    return mask, medians


def _length(p: Sequence[float], q: Sequence[float]) -> float:
    """The distance between two 3-vectors, metres (summed x, y, z in order, as np.linalg.norm)."""
    dx, dy, dz = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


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
    mask, _medians = outliers(times, points, noise)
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
    ``max_time_scale`` (automatic: as at a high rate; the drivers fix it per
    tracker, :meth:`SmootherConfig.for_interval`).
    """
    if config.time_scale is not None:
        return [config.time_scale]
    dt = float(np.median(np.diff(times))) if times.size > 1 else config.min_time_scale
    h = max(config.min_time_scale, dt)
    out = [h]
    top = config.limits(None)[0]
    while out[-1] * SCALE_RATIO <= top * (1 + 1e-12):
        out.append(out[-1] * SCALE_RATIO)
    return out


def smoothed_scales(
    times: FloatArray,
    scales: FloatArray,
    pools: npt.NDArray[np.bool_] | None = None,
    corner_stats: Sequence[tuple[float, int, int]] | None = None,
) -> FloatArray:
    """The second-pass time scales of a segment: each a geometric mean of the first
    pass's choices around it (its own included).

    The ladder's choice at one sample sees that window's noise only, so along
    a steady stretch it jumps between rungs, and the rungs (ratio 1.5) may
    straddle the best scale.  The scale a sample is smoothed with changes far
    more slowly than the positions, so the choices of its neighbours are
    pooled: at sample ``j`` the mean of ``log scales`` weighted by
    ``exp(-(t_i - t_j)**2 / (2 (c h_j)**2))`` over ``|t_i - t_j| <= 3 c h_j``,
    with ``c`` = :data:`SCALE_SMOOTHING` and ``h_j`` its own choice.  A change
    of motion (a turn, a start) is pooled only over one window length, the
    reach of the choice itself.  Near a suspected corner (:data:`SUSPECTED_CORNER`)
    the pooled scale is at most the sample's own.

    Parameters
    ----------
    times : (n,) ndarray
        Seconds, increasing; one segment.
    scales : (n,) ndarray
        Seconds; each sample's two-sided time scale of the first pass
        (:attr:`LocalEstimate.two_sided_scale`), NaN where there is none (a
        corner fit): those samples neither pool nor are pooled.
    pools : (n,) bool ndarray, optional
        The samples whose choices are pooled (default: every finite one).  An
        outlier's choice is left out, as the outlier is left out of every fit,
        so that a spike changes no other output (its own gets the others').
    corner_stats : sequence of (float, int, int), optional
        The segment's corner statistics (:func:`segment_corner_statistics`); without
        them no corner is suspected.

    Returns
    -------
    (n,) ndarray
        Seconds, NaN where ``scales`` is (or nothing within reach pools).
    """
    finite = np.isfinite(scales)
    have = np.flatnonzero(finite if pools is None else finite & pools)
    t = times[have]
    log_h = np.log(scales[have])
    out = np.full(times.size, np.nan)
    for j in np.flatnonzero(finite):
        sd = SCALE_SMOOTHING * float(scales[j])
        lo = int(np.searchsorted(t, times[j] - 3.0 * sd, side="left"))
        hi = int(np.searchsorted(t, times[j] + 3.0 * sd, side="right"))
        if lo < hi:
            w = np.exp(-0.5 * ((t[lo:hi] - times[j]) / sd) ** 2)
            out[j] = math.exp(float(w @ log_h[lo:hi]) / float(w.sum()))
            near = corner_stats[max(0, j - CORNER_SEP) : j + CORNER_SEP + 1] if corner_stats else ()
            if any(s > SUSPECTED_CORNER * CORNER_CHI2 for s, _left, _right in near):
                out[j] = min(out[j], float(scales[j]))
    return out


def estimate(
    times: FloatArray,
    points: FloatArray,
    k: int,
    *,
    noise: float,
    config: SmootherConfig,
    virtual: bool = False,
    corner_stats: Sequence[tuple[float, int, int]] | None = None,
    two_sided_scale: float | None = None,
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
    corner_stats : sequence of (float, int, int), optional
        The corner statistic of every window sample, from its whole segment
        (:func:`segment_corner_statistics`, offline); by default computed on
        the window.
    two_sided_scale : float, optional
        Seconds: the two-sided family takes this one time scale instead of
        climbing the ladder (the second pass of :func:`smoothed_scales`); the
        one-sided families climb theirs.

    Returns
    -------
    LocalEstimate
    """
    tau_all = times - times[k]
    spikes, medians = outliers(times, points, noise)
    keep = ~spikes
    if virtual:
        keep[k] = False
    query = medians[k] if spikes[k] and not virtual else points[k]
    floor = noise_bandwidth(noise) if config.bandwidth is None else config.bandwidth
    gamma = GAMMA * config.smoothness
    # Offline only (see SmootherConfig.automatic_corners).
    if noise > 0.0 and not virtual and config.automatic_corners:
        corner = find_corner(tau_all, points, keep, k, noise, gamma, corner_stats)
        if corner is not None:  # the neighbourhood stops at the corner
            point, gain, half = corner_fit(tau_all, points, keep, *corner, k)
            flags = Flag.CORNER
            if spikes[k]:
                point, guard = implausible_replacement(point, points[k], medians[k])
                flags |= Flag.OUTLIER | guard
            return LocalEstimate(point, flags, half / WINDOW_SCALES, floor, gain)
    scales = time_scales(times, config)
    # causal: above this scale a measured sample's fit must also pass for a still tracker
    still_above = math.inf if virtual else config.limits(None)[0] * config.top_share * (1 + 1e-12)
    # One-sided windows serve corners; around a dropout they would only extrapolate.
    sides = (0, -1, 1) if 0 < k < times.size - 1 and not virtual else (0,)
    found = []
    # Bridging a dropout with no measured sample after it is extrapolation: a quadratic
    # in time runs away within a few of its window lengths, so the fits against time
    # are continued by their tangent at the last measured sample (constant velocity).
    end = None
    if virtual and not np.any(keep & (tau_all > 0.0)) and keep.any():
        end = float(tau_all[keep][-1])
    tdeg, deg = config.fit_time_degree, config.fit_degree
    test_noise = max(noise, ROUNDING_NOISE * float(np.max(np.abs(points))))
    shared = 0  # ladder levels whose two-sided time weights exist (work counters only)
    two_h = math.nan
    for side in sides:
        fixed = side == 0 and two_sided_scale is not None
        est = _select(
            tau_all,
            points,
            keep,
            query,
            [two_sided_scale] if fixed else scales,
            side,
            test_noise,
            floor,
            gamma,
            config,
            deg if side == 0 else min(deg, SIDE_DEGREE),
            tdeg if side == 0 else min(tdeg, SIDE_DEGREE),
            virtual,
            shared,
            end,
            still_above,
        )
        if side == 0:
            # a scale off the ladder shares no time weights with the one-sided families
            shared = 0 if fixed else len(scales) if est is None else est.work[5]
            two_h = math.nan if est is None else est.time_scale
        if est is not None:
            found.append(est)
    # A second ladder one degree apart in time, with the bias test (config.family_time_degree)
    ramped = len(found)
    family = config.family_time_degree
    if family is not None and not virtual and found:
        est = _select(
            tau_all, points, keep, query, scales, 0, test_noise, floor, gamma, config,
            deg, family, virtual, 0, end, still_above, bias_test=True,
        )  # fmt: skip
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
        # window effectively stops at the corner.  A higher degree's estimate (causal)
        # joins with its weight alone, a lower one's (fixed lag) ramped in below
        # FAMILY_PREFERENCE times the two-sided one's variance.
        two = found[0].gain
        lower = family is not None and family < tdeg
        inv = np.array(
            [two**-2]
            + [_ramped_in(e.gain, two, SIDE_PREFERENCE) for e in found[1:ramped]]
            + [
                _ramped_in(e.gain, two, FAMILY_PREFERENCE) if lower else e.gain**-2
                for e in found[ramped:]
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
        # at rounding's noise at least: a bridge past one exact sample is that sample, up
        # to rounding, and compared bare the engines' guards fell either way
        point, guard = implausible_bridge(point, times, points, keep, k, test_noise)
        flags |= Flag.INTERPOLATED | guard
    elif spikes[k]:
        point, guard = implausible_replacement(point, points[k], medians[k])
        flags |= Flag.OUTLIER | guard
    return LocalEstimate(point, flags, h, s, gain, work, two_h)


def implausible_bridge(
    point: FloatArray,
    times: FloatArray,
    points: FloatArray,
    keep: npt.NDArray[np.bool_],
    k: int,
    noise: float,
) -> tuple[FloatArray, Flag]:
    """Keep a bridged estimate at sample ``k`` (a dropout) only if it stays near its
    measured neighbours.

    Between two measured samples the path is taken to stay within half their
    distance of the straight line joining them (a quarter circle's sagitta is 0.29
    of its chord) plus ``4 sqrt(3) sigma``; past the last one (extrapolating), within
    twice the distance the median speed of its last steps covers.  Outside, the
    estimate is the line (or the last position) instead, flagged ``FALLBACK_DEGREE``.
    A neighbour with a wrong timestamp (a fix stamped a second early on a 1 Hz
    stream) otherwise made the fit through it run 11 m away.
    """
    base = HAMPEL_NOISES * math.sqrt(3.0) * noise
    before = np.flatnonzero(keep[:k])
    after = k + 1 + np.flatnonzero(keep[k + 1 :])
    if before.size and after.size:
        a, b = before[-1], after[0]
        f = (times[k] - times[a]) / (times[b] - times[a])
        guess = (1.0 - f) * points[a] + f * points[b]
        allow = 0.5 * float(np.linalg.norm(points[b] - points[a])) + base
    else:
        n = BRIDGE_SPEED_SAMPLES
        side = before[-n:] if before.size else after[:n]
        ref = side[-1] if before.size else side[0]
        guess = points[ref].copy()
        speed = 0.0
        if side.size > 1:
            steps = np.linalg.norm(np.diff(points[side], axis=0), axis=1)
            speed = float(np.median(steps / np.diff(times[side])))
        allow = 2.0 * speed * abs(times[k] - times[ref]) + base
    if float(np.linalg.norm(point - guess)) <= allow:
        return point, Flag(0)
    return guess, Flag.FALLBACK_DEGREE


def implausible_replacement(
    point: FloatArray, sample: FloatArray, median: FloatArray
) -> tuple[FloatArray, Flag]:
    """Keep an outlier's replacement only if it is no farther from the Hampel median of
    the sample's neighbours than the sample itself.

    The replacement is fitted without the sample, so it extrapolates when the sample is
    the window's newest (causal) or sits after a dropout.  Neighbours with wrong
    timestamps (a sample stamped a second early on a 1 Hz stream, a burst of
    duplicates) make that extrapolation run away (by 52 m and 4 km on such hostile
    streams) while also getting the sample flagged.  An outlier's replacement that
    looks less like the neighbours than the sample does is not a correction: the
    sample (metres, (3,)) is passed through, flagged ``FALLBACK_RAW``.
    """
    if float(np.sum((point - median) ** 2)) <= float(np.sum((sample - median) ** 2)):
        return point, Flag(0)
    return sample.copy(), Flag.FALLBACK_RAW


def _select(
    tau_all, points, keep, query, scales, side, noise, floor, gamma, config, deg, tdeg, virtual,
    shared=0, end=None, still_above=math.inf, bias_test=None,
):  # fmt: skip
    """Soft selection of the time scale for one window family.

    ``side`` 0: two-sided windows ``|tau| <= 3h``; -1: the past half ``-3h <= tau <= 0``;
    +1: the future half.  Each scale's residual test gives an acceptance in [0, 1] (a
    linear ramp around the threshold); the output mixes the estimates with the
    probability that scale j is the last one accepted, so it moves continuously with
    the data.  Returns a LocalEstimate, or None when no scale reaches a measured sample.
    ``shared``: the ladder levels whose two-sided time weights the kernel has kept
    (counted in ``work`` only; the weights are the same).  ``end``: extrapolating a
    dropout, the last measured sample's time (seconds from the query, negative): the
    fits against time continue by their tangents there (:func:`mlsstream.mls.project`).
    ``bias_test``: whether every scale after the first must pass the bias test at the query
    (:func:`bias_acceptance`; default ``config.bias_test``; the second ladder of
    :attr:`SmootherConfig.family_time_degree` always has it).
    ``still_above``: a scale larger than this (seconds) is accepted only while its window
    also fits a tracker held still (:func:`still_fit`) or its estimate agrees at the query
    with the estimate of the last scale at most ``still_above`` (:func:`agreement`).  In
    causal mode that is :data:`mlsstream.config.CAUSAL_TOP_SHARE` of the top scale, with
    a lag :data:`mlsstream.config.FIXED_LAG_TOP_SHARE`: the residual test averages the
    misfit over the window and cannot see the bias of an estimate near the window's end,
    which a still tracker does not have and the agreement test measures.
    """
    point = np.zeros(3)
    flags = Flag(0)
    mix = {"h": 0.0, "s": 0.0, "gain": 0.0}
    alive = 1.0  # probability that every scale so far was accepted
    prev: tuple[FloatArray, Flag, float, float, float] | None = None
    anchor: tuple[FloatArray, float] | None = None  # the last scale within still_above
    init: Frame | None = None
    projections = iterations = fitted = iterated = weighted = levels = 0
    # A larger scale must also agree at the query with the smaller one it would replace,
    # when that one's gain is at most ``judge``: offline, and extrapolating in every mode.
    if end is not None:
        judge = EXTRAPOLATION_MAX_GAIN
    elif config.cross_on_time and not virtual:
        judge = AGREEMENT_MAX_GAIN
    else:
        judge = -1.0
    for level, h in enumerate(scales):
        levels = level + 1
        edge = WINDOW_SCALES * h + TIME_EPS
        lo = int(np.searchsorted(tau_all, -edge if side <= 0 else 0.0, side="left"))
        hi = int(np.searchsorted(tau_all, edge if side >= 0 else 0.0, side="right"))
        if side == 0 or level >= shared:
            weighted += hi - lo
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
            # a bridged time has no measured position to project: every axis in time
            cross_on_time=config.cross_on_time or virtual,
            time_end=end,
            bias_test=(config.bias_test if bias_test is None else bias_test)
            and prev is not None
            and not virtual,
            init=init,
        )
        projections += 1
        iterations += res.iterations
        fitted += tau.size
        iterated += tau.size * res.iterations
        if not res.flags & Flag.FALLBACK_MEAN:
            init = res.frame  # warm start of the next, larger scale
        accept = 1.0 if prev is None else acceptance(res.residual, noise, w, gamma)
        if res.bias_gap > 0.0:  # causal: the fit in time must be unbiased at the query
            accept = min(accept, bias_acceptance(res.bias_shift, res.bias_gap, noise, gamma))
        if prev is not None and h > still_above:  # fit a tracker held still, or agree
            _mean, still_residual, _gain = still_fit(p, w)
            still_accept = acceptance(still_residual, noise, w, gamma)
            if still_accept < 1.0:  # agree with the last scale within the share
                ref_point, ref_gain = anchor if anchor is not None else (prev[0], prev[4])
                agree = agreement(res.point - ref_point, noise, ref_gain - res.gain, ref_gain, gamma)
                accept = min(accept, max(still_accept, agree))
        if prev is not None and prev[4] < judge * GAIN_MARGIN:  # agree at the query too
            diff = res.point - prev[0]
            accept = min(accept, agreement(diff, noise, prev[4] - res.gain, prev[4], gamma))
        if prev is not None:
            share = alive * (1.0 - accept)  # probability that the previous scale was the last
            if share > 0.0:
                _mix_in(prev, share, point, mix)
                flags |= prev[1]
        alive *= accept
        if alive == 0.0:
            break
        prev = (res.point, res.flags & ~Flag.FRAME_ARBITRARY, h, s, res.gain)
        if h <= still_above:
            anchor = (res.point, res.gain)
    if prev is None:
        return None
    if side == 0 and alive > 0.0:
        # Held still: the window's mean, the last candidate of the ladder (its lowest variance)
        _point, _flags, h, s, _gain = prev
        lo = int(np.searchsorted(tau_all, -WINDOW_SCALES * h - TIME_EPS, side="left"))
        hi = int(np.searchsorted(tau_all, WINDOW_SCALES * h + TIME_EPS, side="right"))
        w = np.exp(-0.5 * (tau_all[lo:hi] / h) ** 2) * keep[lo:hi]
        mean, residual, gain = still_fit(points[lo:hi], w)
        accept = min(
            acceptance(residual, noise, w, gamma),
            agreement(mean - prev[0], noise, prev[4] - gain, prev[4], gamma),
        )
        _mix_in(prev, alive * (1.0 - accept), point, mix)
        if accept < 1.0:
            flags |= prev[1]
        alive *= accept
        prev = (mean, Flag(0), h, s, gain)
    if alive > 0.0:
        _mix_in(prev, alive, point, mix)
        flags |= prev[1]
    return LocalEstimate(
        point,
        flags,
        mix["h"],
        mix["s"],
        mix["gain"],
        (projections, iterations, fitted, iterated, weighted, levels),
    )


def still_fit(points: FloatArray, weights: FloatArray) -> tuple[FloatArray, float, float]:
    """The model of a tracker held still: the weighted mean of a window.

    Returns the mean (3,) metres, the weighted mean squared distance from it
    (metres squared, the residual of the scale test) and its gain (the sum
    over the 3 axes of the squared weights of the linear smoother).
    """
    total = float(weights.sum())
    mean = weights @ points / total
    d = points - mean
    residual = float(weights @ np.einsum("ij,ij->i", d, d)) / total
    return mean, residual, 3.0 * float(weights @ weights) / (total * total)


def _bridgeable(tau: FloatArray, w: FloatArray, h: float) -> bool:
    """Can a window bridge a dropout at tau = 0?  Measured samples on both sides, or
    (extrapolating, nothing measured ahead) the nearest one within one time scale."""
    measured = tau[w > 0.0]
    if measured.min() < 0.0 < measured.max():
        return True
    return bool(measured.max() <= 0.0 and -measured.max() <= h)


def ramp(z: float, gamma: float) -> float:
    """The acceptance of a scale test's statistic ``z`` (in its standard deviations):
    1 up to ``gamma - RAMP``, 0 from ``gamma + RAMP``, linear between."""
    return min(1.0, max(0.0, 0.5 * (gamma + RAMP - z) / RAMP))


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
    return ramp((residual / expected - 1.0) / math.sqrt(2.0 / (3.0 * n_eff)), gamma)


def agreement(
    diff: FloatArray, noise: float, gain_gap: float, gain: float, gamma: float
) -> float:
    """Does a simpler estimate agree with the one it would replace, at the query?

    ``diff`` (3,) metres is their difference, whose variance under the
    simpler model is about ``noise**2 * gain_gap`` over the 3 axes (the gap of
    the two gains, at least a tenth of the replaced ``gain``).  The statistic
    is chi-square with 3 degrees of freedom when they agree; the acceptance
    ramps as in :func:`acceptance`, in its standard deviations (sqrt 6) above 3.
    The residual test alone averages the misfit over the window; this one
    looks where the estimate is wanted, so a slow drift is not taken for a
    tracker held still (a lag at the newest samples).
    """
    dd = float(diff @ diff)
    var = noise * noise * max(gain_gap, 0.1 * gain) / 3.0
    if var <= 0.0:
        return 1.0 if dd <= 0.0 else 0.0
    return ramp((dd / var - 3.0) / math.sqrt(6.0), gamma)


def bias_acceptance(shift: float, gap: float, noise: float, gamma: float) -> float:
    """Is a fit in time unbiased at the query?  The acceptance of the bias test.

    ``shift`` (metres) is how far one degree more moves the fit's value at the
    query and ``gap`` its gain gap (:class:`mlsstream.mls.Projection`'s
    ``bias_shift`` and ``bias_gap``); without bias ``shift**2 / (noise**2 gap)``
    is chi-square with one degree of freedom.  The acceptance ramps as in
    :func:`acceptance`, in its standard deviations (sqrt 2) above 1, against
    :data:`BIAS_GAMMAS` times ``gamma``.  A causal window ends at the query: the
    residual averages the misfit over the window, and this test looks where the
    estimate is wanted.
    """
    var = noise * noise * gap
    if var <= 0.0:
        return 1.0 if shift == 0.0 else 0.0
    return ramp((shift * shift / var - 1.0) / math.sqrt(2.0), BIAS_GAMMAS * gamma)


def _ramped_in(gain: float, two: float, preference: float) -> float:
    """Fusion weight ``gain**-2`` of an estimate that joins only while its gain is below
    ``preference`` times the two-sided one's ``two``, fully below half of that."""
    return gain**-2 * min(1.0, max(0.0, preference * two / gain - 1.0))


def _mix_in(est, share: float, point: FloatArray, mix: dict[str, float]) -> None:
    point += share * est[0]
    mix["h"] += share * est[2]
    mix["s"] += share * est[3]
    mix["gain"] += share * est[4]


# ----------------------------------------------------------------- automatic corners
#
# A sharp corner is a kink of the path in time: the velocity jumps.  At sample j the
# test compares, on a window ``j - left .. j + right`` (x the time from t_j, scaled
# to [-1, 1], and x+ = max(x, 0)):
#
# * null: a quartic in time plus jumps of acceleration and jerk at t_j
#   (1, x, .., x**4, x+**2, x+**3): smooth paths, and the onsets of motion from rest,
#   whose jerk jumps; with fewer than CORNER_FULL_NULL samples on a side, the quartic
#   alone;
# * alternative: the null plus a jump of velocity (x+).
#
# The models are nested, so under Gaussian noise on any path the null fits, the drop
# of the residual sum of squares is sigma**2 chi2_3 (one direction per axis).  The
# window grows through CORNER_SPANS, each side on its own, while two quadratics
# joined at t_j (1, x, x**2, x+, x+**2: the corner model) still fit it (the residual
# test of the time-scale selection); the statistic is the largest drop.  The power
# grows fast with the window: for a 72 degree turn at 0.4 m/s, 120 Hz, 2 mm noise the
# expected drop is about 4, 14 and 46 noise variances at half-widths 21, 32 and 48
# samples (full null).  A quartic alone as null on long sides fired on the cubic
# onsets of motion of the benchmark, and two quadratics joined with a continuous
# velocity fired on every smooth curve.  A corner is a sample whose statistic exceeds
# CORNER_CHI2 and is the largest within CORNER_SEP samples; queries within
# CORNER_REACH of its window's half-width on their side take the corner model's
# value, joined at the best place near the corner (:func:`corner_knot`), so no
# neighbourhood reaches across the corner.  Offline only: a streaming window holds
# at most the lag of a corner's future side, too little to detect it in time.


def _hinge_basis(x: FloatArray, knot: float = 0.0) -> FloatArray:
    xp = np.maximum(x - knot, 0.0)
    return np.column_stack([np.ones_like(x), x, x * x, xp, xp * xp])


def _null_basis(x: FloatArray) -> FloatArray:
    xp = np.maximum(x, 0.0)
    return np.column_stack([x**d for d in range(5)] + [xp * xp, xp**3])


def _wrss(basis: FloatArray, w: FloatArray, y: FloatArray) -> float:
    """Weighted residual sum of squares of the least-squares fit of y (m, 3) on basis."""
    sw = np.sqrt(w)
    coef = np.linalg.lstsq(basis * sw[:, None], y * sw[:, None], rcond=None)[0]
    r = y - basis @ coef
    return float(np.sum(w[:, None] * r * r))


def _corner_drop(x: FloatArray, w: FloatArray, y: FloatArray, full: bool) -> float:
    """Drop of the residual sum of squares when a velocity jump at x = 0 joins the null."""
    null = _null_basis(x) if full else _null_basis(x)[:, :5]
    return _wrss(null, w, y) - _wrss(np.column_stack([null, np.maximum(x, 0.0)]), w, y)


def _corner_window(tau, points, keep, j, left, right, noise, gamma) -> float | None:
    """The corner test on samples ``j - left .. j + right``: the drop (noise variances);
    NaN when a side has fewer than CORNER_MIN_SIDE measured samples, None when the
    corner model misfits the window."""
    lo, hi = max(0, j - left), min(tau.size, j + right + 1)
    w = keep[lo:hi].astype(np.float64)
    before, after = w[: j - lo].sum(), w[j - lo + 1 :].sum()
    if min(before, after) < CORNER_MIN_SIDE:
        return math.nan
    x = tau[lo:hi] - tau[j]
    x = x / np.abs(x).max()
    y = points[lo:hi] - points[j]
    dof = 3.0 * (w.sum() - 5.0)
    if _wrss(_hinge_basis(x), w, y) > noise * noise * (dof + gamma * math.sqrt(2.0 * dof)):
        return None  # the window reaches past the straight-ish pieces
    return _corner_drop(x, w, y, min(before, after) >= CORNER_FULL_NULL) / (noise * noise)


def corner_statistic(
    tau: FloatArray,
    points: FloatArray,
    keep: npt.NDArray[np.bool_],
    j: int,
    noise: float,
    gamma: float,
) -> tuple[float, int, int]:
    """The corner test at sample ``j`` of a window: (statistic, samples before, after).

    ``tau`` (n,) seconds, ``points`` (n, 3) metres, ``keep`` the measured,
    non-outlier samples, ``noise`` the per-axis noise level (metres, > 0).
    The statistic is the largest drop (in units of ``noise**2``) of the
    residual sum of squares when a jump of velocity at ``tau[j]`` joins the
    null model (see the notes above), over the windows that two quadratics
    joined at ``tau[j]`` fit: the first half-width of CORNER_SPANS that
    leaves CORNER_MIN_SIDE measured samples each side, then each side grown
    on its own (the past first) through the larger ones until the fit fails
    or the window ends there, so that a side stops short of a neighbouring
    corner while the other still grows.  Returns the half-widths of the
    largest accepted window (statistic 0 and 0, 0 when none).
    """
    n = tau.size
    best, left, right = 0.0, 0, 0
    growing = [True, True]
    for half in CORNER_SPANS:
        if left == 0:  # no window yet: both sides at once
            drop = _corner_window(tau, points, keep, j, half, half, noise, gamma)
            if drop is None:
                break
            if not math.isnan(drop):
                best, left, right = drop, half, half
            continue
        for side in (0, 1):
            if not growing[side] or (j - left <= 0 if side == 0 else j + right >= n - 1):
                growing[side] = False  # stopped, or the window ends on this side
                continue
            cand = (half, right) if side == 0 else (left, half)
            drop = _corner_window(tau, points, keep, j, *cand, noise, gamma)
            if drop is None or math.isnan(drop):
                growing[side] = False
                continue
            best = max(best, drop)
            left, right = cand
        if not any(growing):
            break
    return best, left, right


def find_corner(
    tau: FloatArray,
    points: FloatArray,
    keep: npt.NDArray[np.bool_],
    k: int,
    noise: float,
    gamma: float,
    stats: Sequence[tuple[float, int, int]] | None = None,
) -> tuple[int, int, int] | None:
    """The detected corner whose fit serves query ``k``: (sample index, samples before,
    after), or None.

    A corner is a sample ``j`` whose :func:`corner_statistic` exceeds
    CORNER_CHI2 and is the largest within CORNER_SEP samples (ties: the
    earlier); it serves the queries within CORNER_REACH of its window's
    half-width on their side.  The nearest serving corner wins (ties: the
    earlier).  ``stats``: the statistic of every sample of the window, when
    known from its whole segment (:func:`segment_corner_statistics`); by
    default they are computed on the window.
    """
    n = tau.size
    reach = int(CORNER_REACH * CORNER_SPANS[-1])
    lo, hi = max(0, k - reach - CORNER_SEP), min(n, k + reach + CORNER_SEP + 1)
    if stats is None:
        stats = [corner_statistic(tau, points, keep, j, noise, gamma) for j in range(lo, hi)]
    else:
        stats = list(stats[lo:hi])
    best = None
    for j in range(max(0, k - reach), min(n, k + reach + 1)):
        s, left, right = stats[j - lo]
        if s <= CORNER_CHI2 or (j - k) > CORNER_REACH * left or (k - j) > CORNER_REACH * right:
            continue
        near = range(max(lo, j - CORNER_SEP), min(hi, j + CORNER_SEP + 1))
        if any(stats[i - lo][0] >= s if i < j else stats[i - lo][0] > s for i in near if i != j):
            continue
        if best is None or abs(k - j) < abs(k - best[0]):
            best = (j, left, right)
    return best


def segment_corner_statistics(
    times: FloatArray, points: FloatArray, noise: float, gamma: float
) -> list[tuple[float, int, int]]:
    """:func:`corner_statistic` of every sample of a gap-free segment (times in seconds,
    points metres), its outliers (:func:`outliers` at ``noise``) left out.

    Offline, a corner is a property of the path, not of a query's time window: the
    statistics are computed once on the whole segment and shared by every query.
    """
    if noise <= 0.0:
        return [(0.0, 0, 0)] * times.size
    spikes, _medians = outliers(times, points, noise)
    tau = times - times[0]
    return [corner_statistic(tau, points, ~spikes, j, noise, gamma) for j in range(times.size)]


def _corner_span(tau, keep, j, left, right):
    """The window ``j - left .. j + right`` of a corner: (lo, hi, weights (1 measured, 0
    not), times relative to ``tau[j]`` in seconds, their largest magnitude)."""
    lo, hi = max(0, j - left), min(tau.size, j + right + 1)
    x = tau[lo:hi] - tau[j]
    return lo, hi, keep[lo:hi].astype(np.float64), x, float(np.abs(x).max())


def corner_knot(
    tau: FloatArray,
    points: FloatArray,
    keep: npt.NDArray[np.bool_],
    j: int,
    left: int,
    right: int,
) -> float:
    """Where, in seconds relative to ``tau[j]``, two quadratics joined there fit the
    window ``j - left .. j + right`` best.

    The corner statistic locates a corner only roughly (each sample's test has its own
    window); here the join moves over a common window, within CORNER_SEP samples of
    ``j`` in steps of 1 / KNOT_STEPS sample interval, and keeps at least KNOT_MIN_SIDE
    measured samples on each side.  Ties: the earlier.
    """
    lo, hi, w, x, scale = _corner_span(tau, keep, j, left, right)
    y = points[lo:hi] - points[j]
    best, where = np.inf, 0.0
    a, b = max(lo, j - CORNER_SEP), min(hi - 1, j + CORNER_SEP)
    for i in range(a, b + 1):
        for q in range(KNOT_STEPS if i < b else 1):
            knot = x[i - lo] + q / KNOT_STEPS * (x[i + 1 - lo] - x[i - lo]) if q else x[i - lo]
            before = w[x < knot].sum()
            if before < KNOT_MIN_SIDE or w.sum() - before < KNOT_MIN_SIDE:
                continue
            r = _wrss(_hinge_basis(x / scale, knot / scale), w, y)
            if r < best:
                best, where = r, float(knot)
    return where


def corner_fit(
    tau: FloatArray,
    points: FloatArray,
    keep: npt.NDArray[np.bool_],
    j: int,
    left: int,
    right: int,
    k: int,
) -> tuple[FloatArray, float, float]:
    """Two quadratics in time joined at the :func:`corner_knot` of corner ``j``, fitted on
    ``j - left .. j + right``, evaluated at ``tau[k]``: (point (3,) metres, noise gain,
    the window's larger half-width in seconds)."""
    lo, hi, w, x, scale = _corner_span(tau, keep, j, left, right)
    knot = corner_knot(tau, points, keep, j, left, right) / scale
    basis = _hinge_basis(x / scale, knot)
    at = _hinge_basis(np.array([(tau[k] - tau[j]) / scale]), knot)[0]
    # the fit's value at tau[k] is ell @ points, ell_i = w_i basis_i . (B^T W B)^-1 at
    ell = w * (basis @ np.linalg.solve(basis.T @ (w[:, None] * basis), at))
    return ell @ points[lo:hi], 3.0 * float(ell @ ell), float(scale)
