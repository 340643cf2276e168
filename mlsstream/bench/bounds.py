"""What the best time-invariant linear filter could reach on a case: a floor for the targets.

A linear filter of fixed taps ``w`` (the same on every axis) estimates the
position at sample ``i`` as ``sum_k w_k x[i + k]``, for ``k`` from ``-back`` to
``+ahead`` samples: ``ahead = 0`` is a causal filter, ``ahead = L`` a fixed lag
of ``L`` samples, ``ahead = back`` a centred offline filter.  Savitzky-Golay
filters, moving averages and steady-state Kalman filters and smoothers are such
filters (the Butterworth filter and the Kalman filter are so up to the tail of
their response beyond ``back``).

:func:`linear_floor` chooses the taps by least squares against the *truth* on
the case's own moving samples that have a whole window of input
(:func:`floor_rows`: not near a dropout or the record's ends), and returns the
RMSE those taps reach on the same samples.  No filter of that shape, however tuned, has a lower RMSE on
those samples: it is a floor, not a method.  It says how far a target such as
"fixed lag 50 ms within 15 % of the best offline filter" is from what any
fixed linear filter with 50 ms of look-ahead can do on the record; an adaptive
smoother (mlsstream) may pass below it, by changing its window with the motion.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from mlsstream import metrics
from mlsstream.bench.cases import Case

#: Time the taps reach into the past (and offline, into the future), seconds.
SUPPORT = 0.4


def floor_rows(case: Case, ahead: float, *, support: float = SUPPORT) -> np.ndarray:
    """The samples a floor is measured on: the bench's RMSE samples with a whole window.

    Parameters
    ----------
    case : Case
    ahead, support : float
        Seconds, as in :func:`linear_floor`.

    Returns
    -------
    (n,) bool ndarray
        Moving, input present, no spike (the samples of the bench's RMSE), and every
        input row from ``support`` before to ``ahead`` after present (not near a
        dropout or the record's ends).
    """
    back, fwd = _reach(case, ahead, support)
    taps = back + fwd + 1
    present = np.all(np.isfinite(case.noisy), axis=1)
    whole = np.zeros(case.n, dtype=bool)
    if case.n >= taps:
        whole[back : case.n - fwd] = sliding_window_view(present, taps).all(axis=1)
    return case.scored & whole


def _reach(case: Case, ahead: float, support: float) -> tuple[int, int]:
    """Taps before and after the estimated sample, at the case's rate."""
    return round(support * case.rate), round(ahead * case.rate)


def linear_floor(case: Case, ahead: float, *, support: float = SUPPORT) -> float:
    """RMSE of the least-squares linear filter fitted to the truth, in metres.

    Parameters
    ----------
    case : Case
        Its noisy input, truth and sampling rate (taps are in samples at ``case.rate``).
    ahead : float
        Look-ahead in seconds: 0 causal, the lag for fixed-lag, ``support`` for offline.
    support : float, optional
        Seconds of input the taps reach into the past.

    Returns
    -------
    float
        ``sqrt(mean ||y_i - p_i||^2)`` over :func:`floor_rows`; nan when there are
        fewer of them than taps.
    """
    back, fwd = _reach(case, ahead, support)
    taps = back + fwd + 1
    idx = np.nonzero(floor_rows(case, ahead, support=support))[0]
    if len(idx) < taps:
        return math.nan
    x = np.nan_to_num(case.noisy)  # absent rows never enter a window of ``idx``
    # design[a, j, k] = x[idx[j] - back + k, a]; one least-squares problem over all axes
    windows = sliding_window_view(x, taps, axis=0)  # (n - taps + 1, 3, taps)
    design = windows[idx - back].transpose(1, 0, 2).reshape(-1, taps)
    target = case.truth[idx].T.reshape(-1)
    w, *_ = np.linalg.lstsq(design, target, rcond=None)
    err = (design @ w - target).reshape(3, -1)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=0))))


#: The references of :func:`extrapolated_truth`: name, and the order of the Taylor polynomial.
EXTRAPOLATIONS = (("constant velocity", 1), ("constant acceleration", 2))


def extrapolated_truth(case: Case, order: int) -> np.ndarray:
    """The truth with each dropout filled by extrapolating the truth from before it.

    What a causal bridge could reach with a perfect estimate of the motion up to the
    dropout and no noise: at every missing sample, the Taylor polynomial of ``order``
    (1: constant velocity, 2: constant acceleration) of the true path at the last
    present sample, its derivatives from the parabola through that sample and the two
    before it (exact for a path of degree 2 there).

    Parameters
    ----------
    case : Case
        Synthetic (its truth noise-free), with dropouts (``case.gap``).
    order : {1, 2}

    Returns
    -------
    (n, 3) ndarray
        Metres; the truth where input is present.
    """
    out = case.truth.copy()
    for a, b in metrics._runs(case.gap):
        k = a - 1
        if k < 2:
            continue  # no three samples before it
        tau = case.times[k - 2 : k + 1] - case.times[k]
        # columns: value, velocity, half the acceleration, per axis
        coef = np.linalg.solve(np.vander(tau, 3, increasing=True), case.truth[k - 2 : k + 1])
        dt = case.times[a:b] - case.times[k]
        out[a:b] = coef[0] + np.outer(dt, coef[1]) + (order >= 2) * np.outer(dt**2, coef[2])
    return out
