"""Whole-recording smoothing of timed samples, in any mode, with one output row per input row.

``smooth_timed`` is the batch face of the streaming engine: in ``causal`` and
``fixed-lag`` modes it feeds the samples through
:class:`~mlsstream.smoother.StreamingSmoother`, so each row receives exactly
the value a live stream would have emitted for it; in ``offline`` mode every
sample is smoothed against neighbours on both sides, with the noise level
(and so the automatic bandwidth) estimated per tracker from the whole record.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from mlsstream.config import TIME_EPS, SmootherConfig, is_whole
from mlsstream.engines import Engine, get_engine
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, FloatArray, as_points, as_times
from mlsstream.smoother import StreamingSmoother, with_guess


@dataclass(frozen=True)
class TimedResult:
    """Output of :func:`smooth_timed`, aligned row for row with the input.

    Attributes
    ----------
    points : (n, 3) ndarray
        Smoothed positions, metres; NaN for rows that were rejected, or missing and
        not bridged.
    flags : (n,) ndarray of int
        :class:`~mlsstream.sample.Flag` values per row (``MISSING``,
        ``REJECTED``, ``SEGMENT_START``, fallbacks, ...).
    params : dict
        The parameters (:meth:`SmootherConfig.as_dict`: None where automatic),
        with the automatic choices beside them: offline ``noise`` per tracker in
        metres (streaming: the parameter, each window estimates its own),
        ``limits`` per tracker: its sample interval, ``max_time_scale`` and
        ``max_gap`` in seconds; streaming: at the end of the recording;
        ``chosen`` per tracker: the time scales and bandwidths the outputs used,
        offline ``time_scale_median``, ``_min``, ``_max`` and ``bandwidth_median``,
        streaming the geometric means ``time_scale_geomean`` and
        ``bandwidth_geomean`` with ``time_scale_min``, ``_max`` and ``outputs``,
        see :class:`mlsstream.smoother.ScaleTally`).
    counts : dict
        ``emitted`` (rows given a position: measured ones and bridged dropouts, in
        every mode), ``missing`` (input rows without a position), ``interpolated``
        (missing rows bridged), ``rejected``, ``segments``, ``fallbacks``,
        ``corners`` (offline: samples estimated by an automatic corner fit,
        flagged ``CORNER``).
    """

    points: FloatArray
    flags: npt.NDArray[np.int64]
    params: dict[str, object]
    counts: dict[str, int]


def _check_inputs(times, points, trackers):
    t = as_times(times)
    p = as_points(points)
    if t.shape[0] != p.shape[0]:
        raise ConfigError(
            f"times and points must have the same length, got {t.shape[0]} and {p.shape[0]}"
        )
    ids = ["0"] * len(t) if trackers is None else [str(x) for x in trackers]
    if len(ids) != len(t):
        raise ConfigError(f"trackers must have one id per row, got {len(ids)} for {len(t)} rows")
    return t, p, ids


def _rows_by_tracker(ids: Sequence[str]) -> dict[str, npt.NDArray[np.int64]]:
    """Each tracker's row indices (increasing), trackers in order of first appearance."""
    if not ids:
        return {}
    keys, first, inverse = np.unique(np.asarray(ids), return_index=True, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    groups = np.split(order, np.cumsum(np.bincount(inverse, minlength=keys.size))[:-1])
    return {str(keys[k]): groups[k].astype(np.int64) for k in np.argsort(first)}


def _valid_rows(t: FloatArray, p: FloatArray, rows: npt.NDArray, flags, counts):
    """Of one tracker's rows: those with finite increasing time and a position, and the missing.

    A row's time must be finite and exceed every earlier accepted time, which
    (rejected times never exceed it) is the running maximum of the earlier
    finite times.
    """
    tr = t[rows]
    finite = np.isfinite(tr)
    before = np.maximum.accumulate(np.where(finite, tr, -np.inf))
    before = np.concatenate(([-np.inf], before[:-1]))
    timed = finite & (tr > before)
    placed = np.isfinite(p[rows]).all(axis=1)
    rejected = rows[~timed]
    missing = rows[timed & ~placed]
    flags[rejected] |= int(Flag.REJECTED)
    flags[missing] |= int(Flag.MISSING)
    counts["rejected"] += int(rejected.size)
    counts["missing"] += int(missing.size)
    return rows[timed & placed].astype(np.int64), missing.tolist()


def smooth_timed(
    times: npt.ArrayLike,
    points: npt.ArrayLike,
    *,
    trackers: Sequence[object] | None = None,
    config: SmootherConfig | None = None,
    engine: str = "compiled",
    workers: int | None = None,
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
    engine : {"compiled", "reference"}
        The numba kernel (default) or the slow numpy reference it is tested against.
    workers : int, optional
        Offline, compiled engine: threads sharing each long segment (default: the
        cores this process may use, :func:`mlsstream.kernel.default_workers`); the
        result does not depend on it.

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
    if workers is not None and (not is_whole(workers) or workers < 1):
        raise ConfigError(f"workers must be a whole number of threads >= 1, got {workers!r}")
    if config is None and "mode" not in params:
        params["mode"] = "offline"
    cfg = replace(config or SmootherConfig(mode="offline"), **params)  # type: ignore[arg-type]
    t, p, ids = _check_inputs(times, points, trackers)
    n = len(t)
    out = np.full((n, 3), np.nan)
    flags = np.zeros(n, dtype=np.int64)
    counts = {
        "emitted": 0,
        "missing": 0,
        "interpolated": 0,
        "rejected": 0,
        "segments": 0,
        "fallbacks": 0,
        "corners": 0,
    }
    effective: dict[str, object] = cfg.as_dict()
    impl = get_engine(engine)
    if cfg.mode != "offline":
        effective["limits"], effective["chosen"] = _stream(
            cfg, t, p, ids, out, flags, counts, engine
        )
        return TimedResult(out, flags, effective, counts)

    noises: dict[str, float] = {}
    scale_stats: dict[str, dict[str, float]] = {}
    limits: dict[str, dict[str, float | None]] = {}
    for tid, rows in _rows_by_tracker(ids).items():
        good, missing = _valid_rows(t, p, rows, flags, counts)
        if good.size == 0:
            continue
        tg, pg = t[good], p[good]
        noise = cfg.noise if cfg.noise is not None else impl.noise(tg, pg)
        noises[tid] = noise
        # The automatic limits follow the tracker's sampling interval.
        interval = float(np.median(np.diff(tg))) if tg.size > 1 else None
        tcfg = cfg.for_interval(interval)  # this tracker's config
        limits[tid] = {
            "interval": interval,
            "max_time_scale": tcfg.max_time_scale,
            "max_gap": tcfg.max_gap,
        }
        used_scales, used_bw = [], []
        # Segments: split where the gap exceeds max_gap.
        breaks = np.flatnonzero(np.diff(tg) > tcfg.max_gap + TIME_EPS) + 1
        for seg in np.split(np.arange(good.size), breaks):
            counts["segments"] += 1
            flags[good[seg[0]]] |= int(Flag.SEGMENT_START)
            ts, ps = tg[seg], pg[seg]
            seg_out, seg_flags, seg_scales, seg_bw = impl.segment(
                ts, ps, noise=noise, config=tcfg, workers=workers
            )
            rows_out = good[seg]
            out[rows_out] = seg_out
            flags[rows_out] |= seg_flags
            used_scales.append(seg_scales)
            used_bw.append(seg_bw)
            counts["emitted"] += seg.size
            counts["fallbacks"] += int(np.count_nonzero(seg_flags & _FALLBACKS))
            counts["corners"] += int(np.count_nonzero(seg_flags & int(Flag.CORNER)))
        for row in missing:
            bridged = _bridge(tg, pg, float(t[row]), noise, tcfg, impl)
            if bridged is not None:
                out[row] = bridged[0]
                flags[row] |= bridged[1]
                counts["interpolated"] += 1
                counts["emitted"] += 1  # as the streaming modes count a bridged dropout
        if used_scales:
            scales = np.concatenate(used_scales)
            scale_stats[tid] = {
                "time_scale_median": float(np.median(scales)),
                "time_scale_min": float(np.min(scales)),
                "time_scale_max": float(np.max(scales)),
                "bandwidth_median": float(np.median(np.concatenate(used_bw))),
            }
    effective["noise"] = noises
    effective["chosen"] = scale_stats
    effective["limits"] = limits
    return TimedResult(out, flags, effective, counts)


_FALLBACKS = int(Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW)


def _bridge(tg, pg, t_missing, noise, cfg, impl: Engine):
    """Estimate a missing sample from its tracker's valid samples, or None across a long gap.

    Bridged only when the valid samples on both sides are at most ``max_gap``
    apart (the same rule that splits segments).
    """
    j = int(np.searchsorted(tg, t_missing))
    if j == 0 or j == tg.size or tg[j] - tg[j - 1] > cfg.max_gap + TIME_EPS:
        return None
    # The window: valid samples within the span, not crossing a segment break.
    lo = int(np.searchsorted(tg, t_missing - cfg.past_span, side="left"))
    hi = int(np.searchsorted(tg, t_missing + cfg.past_span, side="right"))
    # each break between tg[g] and tg[g + 1] (indices into tg: lo moves in the loop)
    gaps = lo + np.flatnonzero(np.diff(tg[lo:hi]) > cfg.max_gap + TIME_EPS)
    for g in gaps:
        if g + 1 <= j - 1:
            lo = g + 1
        elif g >= j:
            hi = g + 1
            break
    if hi <= lo:  # no valid sample within the span (a fixed time scale shorter than the gap)
        return None
    t_w, p_w = with_guess(tg[lo:hi], pg[lo:hi], j - lo, t_missing)
    point, flags, _h, _s = impl.estimate(t_w, p_w, j - lo, noise=noise, config=cfg, virtual=True)
    return (point, flags) if np.isfinite(point).all() else None


def _stream(cfg, t, p, ids, out, flags, counts, engine) -> tuple[dict, dict]:
    """Causal and fixed-lag: each tracker's rows through the streaming smoother in one block;
    returns each tracker's limits at the end (StreamingSmoother.limits) and the scales
    chosen for its outputs (StreamingSmoother.chosen_scales).

    Trackers are independent, so feeding them one after the other gives each
    row the value the interleaved live stream would have emitted for it.
    """
    sm = StreamingSmoother(cfg, engine=engine)
    by_tracker = _rows_by_tracker(ids)
    for tid, idx in by_tracker.items():
        _valid_rows(t, p, idx, flags, counts)  # flags REJECTED and MISSING rows, as the smoother
        for block in (sm.update_block(t[idx], p[idx], tracker=tid, rows=idx), sm.flush_block(tid)):
            out[block.rows] = block.points
            flags[block.rows] |= block.flags
    st = sm.stats
    counts["emitted"] = st.emitted
    counts["segments"] = st.segments
    counts["fallbacks"] = st.fallbacks
    counts["interpolated"] = st.interpolated
    return {tid: sm.limits(tid) for tid in by_tracker}, sm.chosen_scales()
