"""Accuracy metrics for smoothed 3-D paths against ground truth (pure numerics).

Definitions follow ../shared/docs/peers.md section 3.  Notation: ``output``
is the filter output y, ``truth`` the ground truth p, both ``(n, 3)`` arrays
in metres sampled at the same times; masks are ``(n,)`` booleans.  Every
function returns SI units (metres, seconds, radians, ...); the benchmark
converts to millimetres and milliseconds for display.  A metric whose
segment is empty returns ``nan``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from mlsstream.sample import FloatArray

BoolArray = npt.NDArray[np.bool_]


def _mask(n: int, mask: npt.ArrayLike | None) -> BoolArray:
    return np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """Contiguous True runs of a mask as (start, stop) index pairs."""
    m = np.r_[False, mask, False].astype(np.int8)
    edges = np.diff(m)
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True))


def rmse(output: npt.ArrayLike, truth: npt.ArrayLike, mask: npt.ArrayLike | None = None) -> float:
    """Root mean square of the Euclidean error, ``sqrt(mean ||y - p||^2)``, in metres.

    Examples
    --------
    >>> rmse([[0.003, 0.004, 0.0]], [[0.0, 0.0, 0.0]])
    0.005
    """
    y = np.atleast_2d(np.asarray(output, dtype=np.float64))
    p = np.atleast_2d(np.asarray(truth, dtype=np.float64))
    m = _mask(len(y), mask)
    if not m.any():
        return float("nan")
    return float(np.sqrt(np.mean(np.sum((y[m] - p[m]) ** 2, axis=1))))


def jitter(output: npt.ArrayLike, still: npt.ArrayLike) -> float:
    """Jitter on stationary segments, ``sqrt(mean ||y - y_bar||^2)``, in metres.

    Parameters
    ----------
    output : (n, 3) array_like
        Filter output (or raw input, for J_in).
    still : (n,) array_like of bool
        Stationary samples.  Each contiguous run is one segment with its own
        mean ``y_bar``; the squared deviations of all runs are pooled.  Output
        rows that are not finite are left out of their run (which stays one
        segment).
    """
    y = np.asarray(output, dtype=np.float64)
    finite = np.all(np.isfinite(y), axis=1)
    total, count = 0.0, 0
    for a, b in _runs(np.asarray(still, dtype=bool)):
        seg = y[a:b][finite[a:b]]  # missing output rows left out, the segment kept whole
        if len(seg):
            total += float(np.sum((seg - seg.mean(axis=0)) ** 2))
            count += len(seg)
    return float(np.sqrt(total / count)) if count else float("nan")


def lag(
    output: npt.ArrayLike,
    truth: npt.ArrayLike,
    times: npt.ArrayLike,
    mask: npt.ArrayLike | None = None,
    *,
    max_shift: int = 60,
) -> float:
    """Lag in seconds: the shift tau minimising ``RMSE(y_t, p_{t - tau})`` on ``mask``.

    Whole-sample shifts ``-max_shift..max_shift`` are searched, then a
    parabola through the best shift and its two neighbours refines it; the
    result is converted to seconds with the median sample interval.  A
    negative value means the output leads the truth (overshoot, prediction).
    A result of ``max_shift`` intervals (at the search's edge, not refined) is
    a lower bound: the true lag may be longer.

    Examples
    --------
    >>> t = np.arange(200) / 100.0
    >>> p = np.column_stack([np.sin(3 * t), np.cos(2 * t), t])
    >>> y = np.roll(p, 3, axis=0)
    >>> round(lag(y, p, t, t > 0.1), 4)
    0.03
    """
    y = np.asarray(output, dtype=np.float64)
    p = np.asarray(truth, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    n = len(y)
    m = _mask(n, mask) & np.all(np.isfinite(y), axis=1)
    shifts = np.arange(-max_shift, max_shift + 1)
    idx = np.nonzero(m)[0]
    if len(idx) < 3:
        return float("nan")
    errs = np.full(len(shifts), np.inf)
    for j, k in enumerate(shifts):
        src = idx - k
        ok = (src >= 0) & (src < n)
        if ok.sum() < max(3, len(idx) // 2):
            continue
        errs[j] = np.mean(np.sum((y[idx[ok]] - p[src[ok]]) ** 2, axis=1))
    best = int(np.argmin(errs))
    shift = float(shifts[best])
    if 0 < best < len(shifts) - 1 and np.all(np.isfinite(errs[best - 1 : best + 2])):
        e0, e1, e2 = errs[best - 1], errs[best], errs[best + 1]
        denom = e0 - 2 * e1 + e2
        if denom > 0:
            shift += 0.5 * (e0 - e2) / denom
    return float(shift * np.median(np.diff(t)))


def accel_error(
    output: npt.ArrayLike, truth: npt.ArrayLike, valid: npt.ArrayLike | None = None
) -> float:
    """Mean ``||a(y)_t - a(p)_t||`` with ``a(z)_t = z_{t-1} - 2 z_t + z_{t+1}``, m per frame^2.

    Frames whose neighbours are not ``valid`` are excluded (SmoothNet's
    ``compute_error_accel``).  The value depends on the frame rate.
    """
    y = np.asarray(output, dtype=np.float64)
    p = np.asarray(truth, dtype=np.float64)
    v = _mask(len(y), valid) & np.all(np.isfinite(y), axis=1)
    if len(y) < 3:
        return float("nan")
    ay = y[:-2] - 2 * y[1:-1] + y[2:]
    ap = p[:-2] - 2 * p[1:-1] + p[2:]
    ok = v[:-2] & v[1:-1] & v[2:]
    if not ok.any():
        return float("nan")
    return float(np.mean(np.linalg.norm(ay[ok] - ap[ok], axis=1)))


def track_split(
    output: npt.ArrayLike,
    truth: npt.ArrayLike,
    times: npt.ArrayLike,
    mask: npt.ArrayLike | None = None,
    *,
    min_speed: float = 0.05,
) -> tuple[float, float]:
    """Error split along and across the true track, ``(RMS(e_tan), RMS(||e_norm||))`` in m.

    The unit tangent comes from the truth's velocity (``np.gradient`` over
    ``times``); only samples in ``mask`` with true speed above ``min_speed``
    (m/s) count.
    """
    y = np.asarray(output, dtype=np.float64)
    p = np.asarray(truth, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    vel = np.gradient(p, t, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    m = _mask(len(y), mask) & (speed > min_speed) & np.all(np.isfinite(y), axis=1)
    if not m.any():
        return float("nan"), float("nan")
    tangent = vel[m] / speed[m, None]
    e = y[m] - p[m]
    e_tan = np.sum(e * tangent, axis=1)
    e_norm = e - e_tan[:, None] * tangent
    return (float(np.sqrt(np.mean(e_tan**2))), float(np.sqrt(np.mean(np.sum(e_norm**2, axis=1)))))


def _direction(points: FloatArray) -> FloatArray:
    """Unit direction of the least-squares line through points, oriented oldest to newest."""
    c = points - points.mean(axis=0)
    u = np.linalg.svd(c, full_matrices=False)[2][0]
    return u if np.dot(points[-1] - points[0], u) >= 0 else -u


def corner_error(
    output: npt.ArrayLike,
    truth: npt.ArrayLike,
    corners: npt.ArrayLike,
    *,
    half_width: int,
    fit_span: int | None = None,
) -> tuple[float, float]:
    """Corner position and angle error, ``(max metres, mean |angle error| radians)``.

    Parameters
    ----------
    output, truth : (n, 3) array_like
    corners : (k,) array_like of int
        Sample indices of the true corners.
    half_width : int
        Position error is the maximum of ``||y - p||`` within ``+-half_width``
        samples of any corner, over the output rows that are finite.
    fit_span : int, optional
        Samples on each side used to fit the incoming and outgoing
        directions (lines through ``[c - span, c]`` and ``[c, c + span]``);
        default ``half_width``.  The turn angle of the output is compared with
        the truth's, fitted the same way.
    """
    y = np.asarray(output, dtype=np.float64)
    p = np.asarray(truth, dtype=np.float64)
    span = half_width if fit_span is None else fit_span
    n = len(y)
    worst, angles = float("nan"), []
    for c in np.asarray(corners, dtype=int):
        lo, hi = max(0, c - half_width), min(n, c + half_width + 1)
        err = np.linalg.norm(y[lo:hi] - p[lo:hi], axis=1)
        err = err[np.isfinite(err)]  # a missing output row, not the corner, is left out
        if err.size:
            worst = float(np.nanmax([worst, err.max()]))
        a, b = c - span, c + span
        if a < 0 or b >= n:
            continue

        def turn(z: FloatArray, a: int = a, b: int = b, c: int = c) -> float:
            u, v = _direction(z[a : c + 1]), _direction(z[c : b + 1])
            return float(np.arccos(np.clip(np.dot(u, v), -1.0, 1.0)))

        if np.all(np.isfinite(y[a : b + 1])):
            angles.append(abs(turn(y) - turn(p)))
    return worst, float(np.mean(angles)) if angles else float("nan")


def gap_rmse(output: npt.ArrayLike, truth: npt.ArrayLike, gap: npt.ArrayLike) -> float:
    """RMSE over the samples inside gaps (missing input), in metres."""
    return rmse(output, truth, gap)


def recovery_time(
    output: npt.ArrayLike,
    truth: npt.ArrayLike,
    times: npt.ArrayLike,
    gap: npt.ArrayLike,
    *,
    threshold: float,
    horizon: float = 1.0,
) -> float:
    """Longest time after a gap's end until ``||y - p||`` stays below ``threshold``, seconds.

    For each gap the error is watched from its first valid sample over
    ``horizon`` seconds (or up to the next gap); the recovery time is the time
    from the gap's end to the sample after the last one at or above the
    threshold (0 when the error is below it from the start).
    """
    y = np.asarray(output, dtype=np.float64)
    p = np.asarray(truth, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    g = np.asarray(gap, dtype=bool)
    err = np.linalg.norm(y - p, axis=1)
    worst = float("nan")
    runs = _runs(g)
    for i, (_, end) in enumerate(runs):
        if end >= len(t):
            continue
        stop = runs[i + 1][0] if i + 1 < len(runs) else len(t)
        window = np.nonzero((t[end:stop] - t[end]) <= horizon)[0] + end
        bad = window[~(err[window] < threshold)]
        rec = 0.0 if len(bad) == 0 else float(t[min(bad[-1] + 1, len(t) - 1)] - t[end])
        worst = rec if np.isnan(worst) else max(worst, rec)
    return worst


def leakage(spiked: npt.ArrayLike, clean: npt.ArrayLike, *, exclude: int | None = None) -> float:
    """Output shift caused by one spike: ``max_t ||y_spiked - y_clean||`` in metres.

    ``exclude`` leaves out one index (the spiked sample itself, to measure how
    much the spike moves its *neighbours*).
    """
    a = np.asarray(spiked, dtype=np.float64)
    b = np.asarray(clean, dtype=np.float64)
    d = np.linalg.norm(a - b, axis=1)
    if exclude is not None:
        d = np.delete(d, exclude)
    return float(np.nanmax(d))


def order_violations(
    output: npt.ArrayLike,
    truth: npt.ArrayLike,
    mask: npt.ArrayLike | None = None,
    *,
    eps: float,
    search: int = 10,
) -> float:
    """Fraction of consecutive pairs whose output runs backwards along the true curve.

    ``s(y_t)`` is the arc length of the point of the truth polyline nearest
    ``y_t``, searched over the segments within ``+-search`` samples of ``t``
    (so crossings of the curve do not alias).  A violation is a pair with
    ``s(y_{t+1}) < s(y_t) - eps`` while the truth moves forward; the fraction
    is over such forward pairs with both samples in ``mask``.
    """
    y = np.asarray(output, dtype=np.float64)
    p = np.asarray(truth, dtype=np.float64)
    n = len(p)
    seg = p[1:] - p[:-1]
    seg_len = np.linalg.norm(seg, axis=1)
    arc = np.r_[0.0, np.cumsum(seg_len)]
    offsets = np.arange(-search, search)
    j = np.clip(np.arange(n)[:, None] + offsets[None, :], 0, n - 2)  # (n, 2*search)
    a = p[j]
    d = seg[j]
    ll = np.maximum(np.sum(d * d, axis=2), 1e-300)
    u = np.clip(np.sum((y[:, None, :] - a) * d, axis=2) / ll, 0.0, 1.0)
    foot = a + u[..., None] * d
    dist = np.sum((y[:, None, :] - foot) ** 2, axis=2)
    best = np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=1)
    rows = np.arange(n)
    s = arc[j[rows, best]] + u[rows, best] * seg_len[j[rows, best]]
    m = _mask(n, mask) & np.all(np.isfinite(y), axis=1)
    forward = (arc[1:] > arc[:-1]) & m[1:] & m[:-1] & (seg_len > 0.1 * eps)
    if not forward.any():
        return float("nan")
    back = s[1:] < s[:-1] - eps
    return float(np.mean(back[forward]))


def seconds_per_call(
    fn: Callable[[], object], *, repeat: int = 1, clock: Callable[[], float] = time.perf_counter
) -> float:
    """Best wall time of ``repeat`` calls of ``fn`` in seconds (clock injectable)."""
    best = float("inf")
    for _ in range(max(1, repeat)):
        start = clock()
        fn()
        best = min(best, clock() - start)
    return best
