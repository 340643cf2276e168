"""The arithmetic limit of the smoother (issue 9): a flop count per sample and the rate it allows.

Flop model
----------
Every ``+ - * /``, ``sqrt`` and comparison-free ``abs`` of the compiled
kernel (:mod:`mlsstream.kernel`) counts as one flop; ``exp`` is counted
separately.  Per window sample, the loops of the kernel cost:

* once per estimate: the noise residuals (25) and the outlier mask (2),
  :data:`PER_WINDOW_SAMPLE` = 27; the Hampel statistics (36 a sample) are
  computed once per sample (streaming: cached per ring slot, so the new
  sample and the window's edge samples, :data:`HAMPEL_PER_ESTIMATE`; offline:
  once per segment, and the noise once per tracker);
* once per estimate, the two-sided family's last candidate, a tracker held still
  (:func:`mlsstream.local.still_fit`: the window's mean and its residual),
  :data:`PER_STILL_SAMPLE` = 15;
* per fixed-point iteration of a projection: the MLS weights (12, one exp),
  the weighted centroid (7) and covariance (21), :data:`PER_ITERATION_SAMPLE` = 40;
* once per projection: the time weights and spread (15, one exp; a one-sided
  window takes the two-sided family's weights at the same ladder level, so
  its exps are not counted again), the final weights (12, one exp), the frame
  coordinates (18), the time fit and its gain (35), the cross-track fit and
  its gain (41) and the residual (37), :data:`PER_PROJECTION_SAMPLE` = 158
  (each fit's abscissae are computed once, for its normal equations, its gain
  and the residual).

Independent of the window size: the principal axis per iteration
(:data:`PER_ITERATION` = 200: Rayleigh-quotient iteration, about 80 flops a step,
two steps and the check that proves convergence on a tracker's window; a still
tracker's nearly isotropic window falls back to Jacobi sweeps, about 500) and the small Cholesky
solves and conditioning bounds per projection (:data:`PER_PROJECTION` = 200).
The counts of projections, iterations and window samples come from the
reference implementation (:attr:`mlsstream.local.LocalEstimate.work`) run on
the benchmark's own windows.  The causal ladder's bias test (one more time fit
per ladder level after the first, :func:`mlsstream.local.bias_acceptance`) is
not in the model: the speed benchmark runs one fixed time scale, where it never runs.

Offline, each sample also gets the automatic corner test
(:func:`mlsstream.local.corner_statistic`), grown as the kernel grows it
(``kernel._corner_stat``).  Every sample it adds to its sums costs
:data:`PER_CORNER_SAMPLE` = 59 (its offsets and squared norm, the powers of x up
to the 8th and their 9 sums, the 15 right-hand-side products), and one after the
query :data:`PER_CORNER_JUMP` = 28 more (the 8 sums of x+ powers, the 9 products
of the jumps).  Every window tested costs :data:`PER_CORNER_WINDOW` = 279: the
rescaling (105), the misfit threshold (8) and the corner model's Cholesky factor
and solves (166).  An accepted window then completes the nested test's factor
from the corner model's 3 shared rows: :data:`PER_CORNER_FULL` = 392 for 8 basis
functions, :data:`PER_CORNER_SHORT` = 181 for 6 (fewer than
``CORNER_FULL_NULL`` samples on a side).  A factor row ``i`` with its three
solves costs ``i**2 + 8 i + 11``.  The windows come from the reference
statistic's accepted half-widths (:func:`corner_work`).
Rate
----
The achievable rate for code of this shape (scalar double precision, short
loops of multiply-adds over the window, no SIMD because the results must be
reproducible) is measured in the same run with :func:`covariance_rate`, the
kernel's own dominant loop (:func:`mlsstream.kernel._centroid_covariance`, the
weighted centroid and covariance of a window) called alone, and the cost of one ``exp`` with :func:`exp_time`.
``flops / rate + exps * exp_time`` is then the arithmetic limit of one sample.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np

from mlsstream.config import SmootherConfig
from mlsstream.kernel import _centroid_covariance
from mlsstream.local import (
    CORNER_FULL_NULL,
    CORNER_SPANS,
    GAMMA,
    HAMPEL_HALF,
    corner_statistic,
    estimate,
    outliers,
    robust_noise,
)
from mlsstream.sample import FloatArray

PER_WINDOW_SAMPLE = 27
HAMPEL_PER_SAMPLE = 36
#: Streaming: Hampel statistics of the new sample and of the window's edge samples.
HAMPEL_PER_ESTIMATE = HAMPEL_PER_SAMPLE * (2 * HAMPEL_HALF + 1)
PER_STILL_SAMPLE = 15
PER_CORNER_SAMPLE = 59
PER_CORNER_JUMP = 28
PER_CORNER_WINDOW = 279
PER_CORNER_FULL = 392
PER_CORNER_SHORT = 181
PER_ITERATION_SAMPLE = 40
PER_PROJECTION_SAMPLE = 158
PER_ITERATION = 200
PER_PROJECTION = 200


@dataclass(frozen=True)
class FlopCount:
    """Mean work per smoothed sample."""

    flops: float
    exps: float
    projections: float
    iterations: float
    window: float


@dataclass(frozen=True)
class CornerWork:
    """The work of the kernel's corner test at one sample: samples added to its sums (of
    them after the query), windows tested, and accepted ones with the full nested test
    or the short one."""

    added: int
    after: int
    windows: int
    full: int
    short: int

    @property
    def flops(self) -> int:
        """The work in flops (see the module's flop model)."""
        return (
            PER_CORNER_SAMPLE * self.added
            + PER_CORNER_JUMP * self.after
            + PER_CORNER_WINDOW * self.windows
            + PER_CORNER_FULL * self.full
            + PER_CORNER_SHORT * self.short
        )


def corner_work(left: int, right: int, j: int, n: int) -> CornerWork:
    """The work of the kernel's corner test at sample ``j`` of ``n``.

    ``left``, ``right``: the accepted half-widths.  The first window is the
    smallest span; each side then grows through the larger spans, past side first,
    and makes one more, failed, attempt unless it reached the segment's end or the
    largest span.  Every window tested adds its new samples to the sums.
    """
    room = (j, n - 1 - j)
    first = CORNER_SPANS[0]
    if left == 0:  # no window fitted: one test of the smallest
        after = min(first, room[1])
        return CornerWork(min(first, room[0]) + after + 1, after, 1, 0, 0)
    spans = list(CORNER_SPANS)
    grown = (spans.index(left), spans.index(right))
    counts = [min(first, room[0]), min(first, room[1])]  # the accepted window's sides
    extra = [0, 0]  # samples summed by a side's failed attempt
    windows, full = 1, 0
    accepted = [min(counts)]
    for level in range(1, len(spans)):
        for side in range(2):
            reach = min(spans[level], room[side])
            if level <= grown[side]:
                counts[side] = reach
                accepted.append(min(counts))
                windows += 1
            elif level == grown[side] + 1 and spans[grown[side]] < room[side]:
                extra[side] = reach - counts[side]
                windows += 1
    full = sum(c >= CORNER_FULL_NULL for c in accepted)
    after = counts[1] + extra[1]
    return CornerWork(counts[0] + extra[0] + after + 1, after, windows, full, len(accepted) - full)


def count_flops(
    times: FloatArray, points: FloatArray, config: SmootherConfig, *, queries: int = 60
) -> FlopCount:
    """Mean flops per sample of ``config``'s mode on ``queries`` samples of a recording.

    Windows are cut as the streaming smoother cuts them (``past_span`` back,
    ``effective_lag`` and its tolerance for the recording's median interval ahead;
    offline ``past_span`` both ways) and the work of each is counted with the
    reference estimate.  The second offline pass of an automatic time scale
    (``config.smooths_scales``) is not counted: the speed benchmark fixes the scale.
    The second ladder of an automatic time scale (``config.family_time_degree``) is
    counted as the reference runs it, fixed-point iterations included, though the
    kernel takes those lines from the first ladder.
    """
    offline = config.mode == "offline"
    interval = float(np.median(np.diff(times))) if times.size > 1 else None
    ahead = config.past_span if offline else config.effective_lag
    if not offline:
        ahead += config.lag_tolerance(interval)
    first = int(np.searchsorted(times, times[0] + config.past_span))
    last = int(np.searchsorted(times, times[-1] - ahead, side="right")) - 1
    picks = np.linspace(first, max(first, last), queries).astype(int)
    corner_flops = np.zeros(times.size)
    if offline:  # the corner test on the whole recording, as one segment
        noise = config.noise if config.noise is not None else robust_noise(times, points)
        keep = ~outliers(times, points, noise)[0]
        for j in picks:
            _stat, left, right = corner_statistic(
                times - times[0], points, keep, int(j), noise, GAMMA * config.smoothness
            )
            corner_flops[j] = corner_work(left, right, int(j), times.size).flops
    totals = np.zeros(6)
    for k in picks:
        lo = int(np.searchsorted(times, times[k] - config.past_span, side="left"))
        hi = int(np.searchsorted(times, times[k] + ahead + 1e-9, side="right"))
        t_w, p_w = times[lo:hi], points[lo:hi]
        noise = config.noise if config.noise is not None else robust_noise(t_w, p_w)
        est = estimate(t_w, p_w, int(k - lo), noise=noise, config=config)
        projections, iterations, fitted, iterated, weighted, _levels = est.work
        if offline:  # Hampel statistics once per segment sample, the noise once per tracker
            per_window = HAMPEL_PER_SAMPLE + 2 + 2 * t_w.size + corner_flops[k]
        else:
            per_window = PER_WINDOW_SAMPLE * t_w.size + HAMPEL_PER_ESTIMATE
        flops = (
            per_window
            + PER_STILL_SAMPLE * t_w.size
            + PER_ITERATION_SAMPLE * iterated
            + PER_PROJECTION_SAMPLE * fitted
            + PER_ITERATION * iterations
            + PER_PROJECTION * projections
        )
        exps = iterated + fitted + weighted  # MLS weights, final weights, time weights
        totals += (flops, exps, projections, iterations, fitted, t_w.size)
    mean = totals / picks.size
    return FlopCount(
        flops=float(mean[0]),
        exps=float(mean[1]),
        projections=float(mean[2]),
        iterations=float(mean[3]),
        window=float(mean[5]),
    )


@nb.njit(cache=True, nogil=True)
def _covariance_passes(p: FloatArray, w: FloatArray, reps: int) -> float:  # pragma: no cover
    cov = np.zeros((3, 3))
    acc = 0.0
    for _ in range(reps):
        w[0] += 1e-300  # new input each pass: nothing can be hoisted out of the loop
        cx, _cy, _cz = _centroid_covariance(p, p.shape[0], w, cov)
        acc += cx + cov[0, 0]
    return acc


@nb.njit(cache=True, nogil=True)
def _exps(x: FloatArray, reps: int) -> float:  # pragma: no cover
    acc = 0.0
    for r in range(reps):
        for i in range(x.shape[0]):
            acc += math.exp(x[i] - r * 1e-12)
    return acc


def fastest(run: Callable[[], object], repeats: int, clock: Callable[[], float]) -> float:
    """The shortest wall time of ``repeats`` calls of ``run``, seconds (at least 1e-12)."""
    best = float("inf")
    for _ in range(max(1, repeats)):
        start = clock()
        run()
        best = min(best, clock() - start)
    return max(best, 1e-12)


def exp_time(
    reps: int = 20_000, repeats: int = 3, clock: Callable[[], float] = time.perf_counter
) -> float:
    """Seconds per ``exp`` call in compiled code (the MLS weights' arguments), fastest of
    ``repeats`` runs."""
    x = -np.random.default_rng(2).uniform(0.0, 5.0, 64)
    _exps(x, 10)
    return fastest(lambda: _exps(x, reps), repeats, clock) / (64 * reps)


def covariance_rate(
    window: int = 32,
    reps: int = 200_000,
    repeats: int = 3,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Flops per second of the kernel's centroid-and-covariance loop alone (28 flops a
    sample), fastest of ``repeats`` runs."""
    rng = np.random.default_rng(1)
    p = rng.normal(size=(window, 3))
    w = rng.uniform(0.1, 1.0, window)
    _covariance_passes(p, w, 10)  # compile (cached) before timing
    return 28.0 * window * reps / fastest(lambda: _covariance_passes(p, w, reps), repeats, clock)
