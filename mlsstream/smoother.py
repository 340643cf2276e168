"""Space-time MLS smoothing of timed tracker samples: configuration, the local estimate, streaming.

The local estimate for a query sample ``k`` at time ``t_k`` takes the
tracker's samples in a time window around it, weights each by a Gaussian in
time (``time_scale`` seconds) times the MLS Gaussian in space
(``bandwidth`` metres, about the reference line's foot ``q``), and applies
:func:`mlsstream.mls.project` with the temporal fit of the along-line
coordinate.  The paper's cross-track projection removes noise across the
path; the temporal fit removes it along the path, and a tracker held still
(a blob, not a curve) is averaged.

Modes
-----
``causal``
    lag 0: the newest sample is smoothed against its past only.
``fixed-lag``
    the sample ``lag`` seconds back is smoothed against neighbours on both
    sides; its output is emitted when the first sample at or after
    ``t_k + lag`` arrives, so the output is delayed by that lag.
``offline``
    the whole recording, two-sided windows (see :mod:`mlsstream.offline`).

Every sample received is accounted for in :class:`SmootherStats`: emitted,
or rejected by reason (``non_increasing_time``, ``missing``,
``non_finite_time``).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np

from mlsstream.errors import ConfigError
from mlsstream.mls import project
from mlsstream.ring import RingBuffer
from mlsstream.sample import Flag, FloatArray, Sample

Mode = Literal["causal", "fixed-lag", "offline"]
MODES: tuple[str, ...] = ("causal", "fixed-lag", "offline")

#: Time window half-width in time scales (Gaussian weights beyond are < 1.1 %).
WINDOW_SCALES = 3.0
#: Automatic bandwidth: this many 3-D noise standard deviations.
AUTO_BANDWIDTH_NOISES = 3.0
#: Smallest automatic bandwidth, metres (no tracker is better than 0.1 mm).
MIN_AUTO_BANDWIDTH = 1e-4
#: Default time scale (Gaussian standard deviation of the time weights), seconds.
DEFAULT_TIME_SCALE = 0.05


@dataclass(frozen=True)
class SmootherConfig:
    """Parameters of the space-time smoother, in seconds and metres, validated once.

    Parameters
    ----------
    mode : {"causal", "fixed-lag", "offline"}
    lag : float
        Seconds; the fixed lag (ignored in the other modes).
    bandwidth : float or None
        Spatial Gaussian standard deviation in metres; ``None`` chooses it
        from a robust noise estimate (``3 x`` the 3-D noise standard deviation).
    time_scale : float
        Standard deviation of the Gaussian time weights, seconds.  The window
        reaches ``3 x time_scale`` into the past (and the future, offline).
    degree : int
        Degree of the cross-track polynomial (the paper: 2).
    time_degree : int
        Degree of the along-track coordinate's fit against time.
    max_gap : float
        Seconds; a longer gap between samples of one tracker starts a new segment.
    capacity : int
        Ring buffer size in samples per tracker (bounds the window at high rates).
    noise : float or None
        Known per-axis noise standard deviation in metres; ``None`` estimates it.
    """

    mode: Mode = "fixed-lag"
    lag: float = 0.05
    bandwidth: float | None = None
    time_scale: float = DEFAULT_TIME_SCALE
    degree: int = 2
    time_degree: int = 1
    max_gap: float = 0.25
    capacity: int = 256
    noise: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        _positive("time_scale", self.time_scale, "seconds")
        _positive("max_gap", self.max_gap, "seconds")
        if self.bandwidth is not None:
            _positive("bandwidth", self.bandwidth, "metres")
        if self.noise is not None:
            _positive("noise", self.noise, "metres")
        if not (math.isfinite(self.lag) and self.lag >= 0.0):
            raise ConfigError(f"lag must be a non-negative number of seconds, got {self.lag!r}")
        if self.mode == "fixed-lag" and self.lag == 0.0:
            raise ConfigError("lag must be positive in fixed-lag mode (use mode=causal for 0)")
        for name in ("degree", "time_degree"):
            v = getattr(self, name)
            if int(v) != v or not 0 <= v <= 3:
                raise ConfigError(f"{name} must be a whole number from 0 to 3, got {v!r}")
        if int(self.capacity) != self.capacity or self.capacity < 2:
            raise ConfigError(
                f"capacity must be a whole number of samples >= 2, got {self.capacity!r}"
            )

    @property
    def effective_lag(self) -> float:
        """The output delay in seconds: ``lag`` in fixed-lag mode, else 0."""
        return self.lag if self.mode == "fixed-lag" else 0.0

    @property
    def past_span(self) -> float:
        """How far back the window reaches, seconds."""
        return WINDOW_SCALES * self.time_scale

    def as_dict(self) -> dict[str, object]:
        """The parameters as a plain dict (for reports and ``-v``)."""
        return asdict(self)


def _positive(name: str, value: float, unit: str) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name} must be a positive number of {unit}, got {value!r}")


def estimate_noise(points: FloatArray) -> float:
    """Robust per-axis noise standard deviation (metres) from second differences.

    For white noise of standard deviation ``sigma`` the second difference has
    standard deviation ``sqrt(6) sigma``; the median absolute value (scaled by
    1.4826) makes the estimate ignore spikes and real accelerations.  Returns
    0.0 when fewer than 3 points are given.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> round(estimate_noise(rng.normal(0, 0.002, (5000, 3))) * 1000, 1)
    2.0
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 3:
        return 0.0
    d2 = p[2:] - 2.0 * p[1:-1] + p[:-2]
    return float(1.4826 * np.median(np.abs(d2)) / math.sqrt(6.0))


def auto_bandwidth(noise: float) -> float:
    """The automatic spatial bandwidth (metres) for a per-axis noise level (metres)."""
    return max(AUTO_BANDWIDTH_NOISES * math.sqrt(3.0) * noise, MIN_AUTO_BANDWIDTH)


def estimate_at(
    times: FloatArray,
    points: FloatArray,
    k: int,
    *,
    bandwidth: float,
    config: SmootherConfig,
) -> tuple[FloatArray, Flag]:
    """Smoothed position of sample ``k`` of a window (the reference implementation).

    Parameters
    ----------
    times : (n,) ndarray
        Seconds, strictly increasing, all within the window of ``k``.
    points : (n, 3) ndarray
        Finite positions, metres.
    k : int
        Index of the query sample.
    bandwidth : float
        Spatial bandwidth, metres.
    config : SmootherConfig
        Supplies ``time_scale``, ``degree`` and ``time_degree``.

    Returns
    -------
    point : (3,) ndarray
    flags : Flag
    """
    tau = times - times[k]
    w_time = np.exp(-0.5 * (tau / config.time_scale) ** 2)
    res = project(
        points,
        points[k],
        bandwidth=bandwidth,
        degree=config.degree,
        weights=w_time,
        times=tau,
        query_time=0.0,
        time_degree=config.time_degree,
    )
    return res.point, res.flags & ~Flag.FRAME_ARBITRARY


@dataclass
class SmootherStats:
    """Accounting: ``received == emitted + pending + sum(rejected.values())``."""

    received: int = 0
    emitted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    segments: int = 0
    fallbacks: int = 0
    #: Samples emitted before their full lag because the lag spanned more than ``capacity``.
    lag_truncated: int = 0


class _Track:
    """Per-tracker state: ring buffer, samples awaiting output, segment bookkeeping."""

    __slots__ = ("last_t", "pending", "ring", "segment_start")

    def __init__(self, capacity: int) -> None:
        self.ring = RingBuffer(capacity)
        self.pending: deque[Sample] = deque()
        self.last_t = -math.inf
        self.segment_start = True


class StreamingSmoother:
    """One sample in, its smoothed samples out: causal or fixed-lag, many trackers.

    Parameters
    ----------
    config : SmootherConfig, optional
        All parameters; keyword arguments override its fields.
    **params
        Fields of :class:`SmootherConfig` (``mode``, ``lag``, ``bandwidth``, ...).

    Notes
    -----
    Each tracker id has its own ring buffer and state.  ``update`` returns a
    list: usually empty or one sample; in fixed-lag mode a sample arriving
    after a longer interval may release several held-back samples at once.
    Output samples keep their input time ``t`` (the time the position is
    for); in fixed-lag mode they are emitted ``lag`` seconds later.

    Examples
    --------
    >>> sm = StreamingSmoother(mode="causal", bandwidth=0.01)
    >>> out = sm.update(Sample(0.0, (0.0, 0.0, 0.0)))
    >>> [s.position for s in out]
    [(0.0, 0.0, 0.0)]
    """

    def __init__(self, config: SmootherConfig | None = None, **params: object) -> None:
        base = config or SmootherConfig()
        if base.mode == "offline" and "mode" not in params:
            params["mode"] = "fixed-lag"
        self.config = replace(base, **params) if params else base  # type: ignore[arg-type]
        if self.config.mode == "offline":
            raise ConfigError(
                "mode must be causal or fixed-lag for streaming "
                "(offline smoothing: mlsstream.offline.smooth_timed)"
            )
        self.stats = SmootherStats()
        self._tracks: dict[str, _Track] = {}

    def reset(self) -> None:
        """Forget all trackers (pending samples are dropped without output)."""
        self._tracks.clear()

    @property
    def pending(self) -> int:
        """Samples held back by the lag, over all trackers."""
        return sum(len(tr.pending) for tr in self._tracks.values())

    def update(self, sample: Sample) -> list[Sample]:
        """Add one sample; return the smoothed samples that became ready."""
        st = self.stats
        st.received += 1
        tr = self._tracks.get(sample.tracker)
        if tr is None:
            tr = self._tracks[sample.tracker] = _Track(self.config.capacity)
        if not math.isfinite(sample.t):
            st.rejected["non_finite_time"] += 1
            return []
        if sample.t <= tr.last_t:
            st.rejected["non_increasing_time"] += 1
            return []
        if not all(math.isfinite(c) for c in sample.position):
            st.rejected["missing"] += 1
            return []
        out: list[Sample] = []
        if sample.t - tr.last_t > self.config.max_gap and len(tr.ring):
            out.extend(self._drain(tr, math.inf))
            tr.ring.clear()
            tr.segment_start = True
        tr.last_t = sample.t
        tr.ring.append(sample.t, sample.position)
        flags = sample.flags
        if tr.segment_start:
            flags |= Flag.SEGMENT_START
            tr.segment_start = False
            st.segments += 1
        tr.pending.append(replace(sample, flags=flags) if flags != sample.flags else sample)
        while len(tr.pending) >= self.config.capacity:
            # The lag spans more samples than the ring holds: emit the oldest early,
            # while it is still in the buffer, and count it.
            st.lag_truncated += 1
            out.append(self._smooth(tr, tr.pending.popleft()))
        out.extend(self._drain(tr, sample.t))
        return out

    def update_many(self, samples: Iterable[Sample]) -> list[Sample]:
        """Feed samples in order; return every output that became ready."""
        out: list[Sample] = []
        for s in samples:
            out.extend(self.update(s))
        return out

    def flush(self) -> list[Sample]:
        """End of stream: emit every sample still held back by the lag."""
        out: list[Sample] = []
        for tr in self._tracks.values():
            out.extend(self._drain(tr, math.inf))
        return out

    def _drain(self, tr: _Track, now: float) -> list[Sample]:
        """Emit the pending samples whose lag has elapsed at time ``now``."""
        lag = self.config.effective_lag
        out = []
        while tr.pending and tr.pending[0].t + lag <= now:
            s = tr.pending.popleft()
            out.append(self._smooth(tr, s))
        return out

    def _smooth(self, tr: _Track, s: Sample) -> Sample:
        cfg = self.config
        times, points = tr.ring.window()
        lo = int(np.searchsorted(times, s.t - cfg.past_span, side="left"))
        hi = int(np.searchsorted(times, s.t + cfg.effective_lag, side="right"))
        t_w, p_w = times[lo:hi], points[lo:hi]
        k = int(np.searchsorted(t_w, s.t))
        bandwidth = cfg.bandwidth
        if bandwidth is None:
            noise = cfg.noise if cfg.noise is not None else estimate_noise(p_w)
            bandwidth = auto_bandwidth(noise)
        point, flags = estimate_at(t_w, p_w, k, bandwidth=bandwidth, config=cfg)
        self.stats.emitted += 1
        if flags & (Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW):
            self.stats.fallbacks += 1
        return Sample(
            s.t, (float(point[0]), float(point[1]), float(point[2])), s.tracker, s.flags | flags
        )
