"""Whole-recording smoothing of timed samples, in any mode, with one output row per input row.

``smooth_timed`` is the batch face of the streaming engine: in ``causal`` and
``fixed-lag`` modes it feeds the samples through
:class:`~mlsstream.smoother.StreamingSmoother`, so each row receives exactly
the value a live stream would have emitted for it; in ``offline`` mode every
sample is smoothed against neighbours on both sides, with the noise level
(and so the automatic bandwidth) estimated per tracker from the whole record.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, FloatArray, Sample
from mlsstream.smoother import (
    SmootherConfig,
    StreamingSmoother,
    auto_bandwidth,
    estimate_at,
    estimate_noise,
)


@dataclass(frozen=True)
class TimedResult:
    """Output of :func:`smooth_timed`, aligned row for row with the input.

    Attributes
    ----------
    points : (n, 3) ndarray
        Smoothed positions, metres; NaN for rows that were missing or rejected.
    flags : (n,) ndarray of int
        :class:`~mlsstream.sample.Flag` values per row (``MISSING``,
        ``REJECTED``, ``SEGMENT_START``, fallbacks, ...).
    params : dict
        The effective parameters, with automatic choices filled in
        (``bandwidth`` per tracker in metres, ``noise`` per tracker in metres).
    counts : dict
        ``emitted``, ``missing``, ``rejected``, ``segments``, ``fallbacks``.
    """

    points: FloatArray
    flags: npt.NDArray[np.int64]
    params: dict[str, object]
    counts: dict[str, int]


def _check_inputs(times, points, trackers):
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if t.shape[0] != p.shape[0]:
        raise ConfigError(
            f"times and points must have the same length, got {t.shape[0]} and {p.shape[0]}"
        )
    ids = ["0"] * len(t) if trackers is None else [str(x) for x in trackers]
    if len(ids) != len(t):
        raise ConfigError(f"trackers must have one id per row, got {len(ids)} for {len(t)} rows")
    return t, p, ids


def _valid_rows(t: FloatArray, p: FloatArray, rows: npt.NDArray, flags, counts) -> npt.NDArray:
    """Of one tracker's rows, those with finite time increasing and a finite position."""
    keep = []
    last = -math.inf
    for i in rows:
        if not math.isfinite(t[i]) or t[i] <= last:
            flags[i] |= int(Flag.REJECTED)
            counts["rejected"] += 1
            continue
        last = t[i]
        if not np.isfinite(p[i]).all():
            flags[i] |= int(Flag.MISSING)
            counts["missing"] += 1
            continue
        keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def smooth_timed(
    times: npt.ArrayLike,
    points: npt.ArrayLike,
    *,
    trackers: Sequence[object] | None = None,
    config: SmootherConfig | None = None,
    **params: object,
) -> TimedResult:
    """Smooth a timed recording; one output row per input row.

    Parameters
    ----------
    times : (n,) array_like
        Seconds; increasing within each tracker (rows that are not are rejected).
    points : (n, 3) array_like
        Metres; rows with NaN are missing samples, carried through as NaN.
    trackers : sequence, optional
        Tracker id per row; rows of different trackers may interleave.
    config : SmootherConfig, optional
        Parameters; keyword arguments override its fields (``mode="offline"``
        by default here, ``lag``, ``bandwidth``, ``time_scale``, ...).

    Returns
    -------
    TimedResult

    Examples
    --------
    >>> t = np.arange(100) / 100.0
    >>> line = np.column_stack([t, 0 * t, 0 * t])
    >>> res = smooth_timed(t, line, bandwidth=0.01)
    >>> bool(np.allclose(res.points, line))
    True
    """
    if config is None and "mode" not in params:
        params["mode"] = "offline"
    cfg = replace(config or SmootherConfig(mode="offline"), **params)  # type: ignore[arg-type]
    t, p, ids = _check_inputs(times, points, trackers)
    n = len(t)
    out = np.full((n, 3), np.nan)
    flags = np.zeros(n, dtype=np.int64)
    counts = {"emitted": 0, "missing": 0, "rejected": 0, "segments": 0, "fallbacks": 0}
    effective: dict[str, object] = cfg.as_dict()
    if cfg.mode != "offline":
        _stream(cfg, t, p, ids, out, flags, counts)
        return TimedResult(out, flags, effective, counts)

    by_tracker: dict[str, list[int]] = {}
    for i, tid in enumerate(ids):
        by_tracker.setdefault(tid, []).append(i)
    bandwidths, noises = {}, {}
    for tid, rows in by_tracker.items():
        good = _valid_rows(t, p, np.asarray(rows), flags, counts)
        if good.size == 0:
            continue
        noise = cfg.noise if cfg.noise is not None else estimate_noise(p[good])
        bw = cfg.bandwidth if cfg.bandwidth is not None else auto_bandwidth(noise)
        bandwidths[tid], noises[tid] = bw, noise
        tg, pg = t[good], p[good]
        # Segments: split where the gap exceeds max_gap.
        breaks = np.flatnonzero(np.diff(tg) > cfg.max_gap) + 1
        for seg in np.split(np.arange(good.size), breaks):
            counts["segments"] += 1
            flags[good[seg[0]]] |= int(Flag.SEGMENT_START)
            ts, ps = tg[seg], pg[seg]
            lo = np.searchsorted(ts, ts - cfg.past_span, side="left")
            hi = np.searchsorted(ts, ts + cfg.past_span, side="right")
            for j in range(seg.size):
                a, b = lo[j], hi[j]
                point, f = estimate_at(ts[a:b], ps[a:b], j - a, bandwidth=bw, config=cfg)
                row = good[seg[j]]
                out[row] = point
                flags[row] |= int(f)
                counts["emitted"] += 1
                if f & (Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW):
                    counts["fallbacks"] += 1
    effective["bandwidth"] = bandwidths if cfg.bandwidth is None else cfg.bandwidth
    effective["noise"] = noises if cfg.noise is None else cfg.noise
    return TimedResult(out, flags, effective, counts)


def _stream(cfg, t, p, ids, out, flags, counts) -> None:
    """Causal and fixed-lag: run the streaming smoother and put each output on its row."""
    sm = StreamingSmoother(cfg)
    row_of: dict[tuple[str, float], int] = {}
    last: dict[str, float] = {}
    outputs: list[Sample] = []
    for i in range(len(t)):
        tid = ids[i]
        ok_time = math.isfinite(t[i]) and t[i] > last.get(tid, -math.inf)
        if ok_time:
            last[tid] = t[i]
            if np.isfinite(p[i]).all():
                row_of[(tid, float(t[i]))] = i
            else:
                flags[i] |= int(Flag.MISSING)
                counts["missing"] += 1
        else:
            flags[i] |= int(Flag.REJECTED)
            counts["rejected"] += 1
        outputs.extend(sm.update(Sample(float(t[i]), tuple(p[i]), tid)))  # type: ignore[arg-type]
    outputs.extend(sm.flush())
    for s in outputs:
        row = row_of[(s.tracker, s.t)]
        out[row] = s.position
        flags[row] |= int(s.flags)
    counts["emitted"] = sm.stats.emitted
    counts["segments"] = sm.stats.segments
    counts["fallbacks"] = sm.stats.fallbacks
