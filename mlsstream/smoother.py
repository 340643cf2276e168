"""Streaming space-time MLS smoothing of timed tracker samples, many trackers at once.

Each sample is smoothed by :func:`mlsstream.local.estimate` against the
samples of its tracker that the mode allows: the paper's cross-track MLS
projection removes noise across the path, the temporal fit of the along-line
coordinate removes it along the path, and a tracker held still (a blob, not
a curve) is averaged.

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

Every sample received is accounted for in :class:`SmootherStats`: emitted
(a missing position within ``max_gap`` of the last measured one is emitted
as a bridged estimate, flagged ``MISSING | INTERPOLATED``), still held back
by the lag, or rejected by reason (``non_increasing_time``, ``missing`` when
a dropout cannot be bridged, ``non_finite_time``).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from mlsstream.config import SmootherConfig
from mlsstream.engines import get_engine
from mlsstream.errors import ConfigError
from mlsstream.ring import RingBuffer
from mlsstream.sample import Flag, FloatArray, Sample, new_sample

#: Tolerance (seconds) of the lag comparison, so that 0.01 + 0.05 counts as 0.06.
TIME_EPS = 1e-9

_MISSING = int(Flag.MISSING)
_FALLBACKS = int(Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW)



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
    #: Missing samples (dropouts shorter than ``max_gap``) emitted as bridged estimates.
    interpolated: int = 0


class _Track:
    """Per-tracker state: ring buffer, samples awaiting output, segment bookkeeping."""

    __slots__ = ("cache", "last_real_t", "last_t", "pending", "ring", "segment_start", "unwritten")

    def __init__(self, capacity: int, cache: FloatArray | None) -> None:
        self.ring = RingBuffer(capacity)
        #: The compiled path's Hampel statistics per ring slot (StreamKernel.new_cache).
        self.cache = cache
        #: The newest sample (t, x, y, z), not yet in the ring: the compiled path writes
        #: it with the next kernel call, so that a sample costs one compiled call.
        self.unwritten: tuple[float, float, float, float] | None = None
        self.pending: deque[Sample] = deque()
        self.last_t = -math.inf  # newest time seen (positions or not)
        self.last_real_t = -math.inf  # newest time with a position
        self.segment_start = True


class StreamingSmoother:
    """One sample in, its smoothed samples out: causal or fixed-lag, many trackers.

    Parameters
    ----------
    config : SmootherConfig, optional
        All parameters; keyword arguments override its fields.
    engine : {"compiled", "reference"}
        ``compiled`` (default): the numba kernel of :mod:`mlsstream.kernel`;
        ``reference``: the slow, obvious numpy implementation it is tested against.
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

    def __init__(
        self, config: SmootherConfig | None = None, *, engine: str = "compiled", **params: object
    ) -> None:
        self._impl = get_engine(engine)
        self.engine = engine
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
        self._kernel = None
        if engine == "compiled":
            from mlsstream.kernel import StreamKernel

            self._kernel = StreamKernel(self.config, ahead=self.config.effective_lag + TIME_EPS)
        # The config is frozen: its hot fields as plain attributes (a property costs a call).
        self._lag = self.config.effective_lag
        self._max_gap = self.config.max_gap
        self._capacity = self.config.capacity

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
        t = sample.t
        tr = self._tracks.get(sample.tracker)
        if tr is None:
            cache = None if self._kernel is None else self._kernel.new_cache(self._capacity)
            tr = self._tracks[sample.tracker] = _Track(self._capacity, cache)
        if not math.isfinite(t):
            st.rejected["non_finite_time"] += 1
            return []
        if t <= tr.last_t:
            st.rejected["non_increasing_time"] += 1
            return []
        out: list[Sample] = []
        x, y, z = sample.position
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            if tr.ring.size and t - tr.last_real_t <= self._max_gap:
                # A dropout shorter than max_gap: bridge it once the lag has elapsed.
                tr.last_t = t
                tr.pending.append(replace(sample, flags=sample.flags | Flag.MISSING))
                self._drain(tr, t, out)
                return out
            st.rejected["missing"] += 1
            return out
        if t - tr.last_real_t > self._max_gap and tr.ring.size:
            self._drain(tr, math.inf, out)
            tr.ring.clear()
            tr.segment_start = True
        tr.last_t = tr.last_real_t = t
        if self._kernel is None:
            tr.ring.append(t, sample.position)
        else:
            tr.unwritten = (t, x, y, z)
        if tr.segment_start:
            sample = replace(sample, flags=sample.flags | Flag.SEGMENT_START)
            tr.segment_start = False
            st.segments += 1
        pending = tr.pending
        pending.append(sample)
        while len(pending) >= self._capacity:
            # The lag spans more samples than the ring holds: emit the oldest early,
            # while it is still in the buffer, and count it.
            st.lag_truncated += 1
            done = self._smooth(tr, pending.popleft())
            if done is not None:
                out.append(done)
        self._drain(tr, t, out)
        if tr.unwritten is not None:  # no output was due: write the sample alone
            self._kernel(tr.ring, tr.cache, math.nan, False, tr.unwritten)
            tr.ring.advance()
            tr.unwritten = None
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
            self._drain(tr, math.inf, out)
        return out

    def _drain(self, tr: _Track, now: float, out: list[Sample]) -> None:
        """Append to ``out`` the pending samples whose lag has elapsed at time ``now``."""
        pending = tr.pending
        due = now + TIME_EPS - self._lag
        while pending and pending[0].t <= due:
            done = self._smooth(tr, pending.popleft())
            if done is not None:
                out.append(done)

    def _smooth(self, tr: _Track, s: Sample) -> Sample | None:
        """The smoothed sample for ``s``; None (counted as rejected) for a dropout out of reach."""
        virtual = bool(int(s.flags) & _MISSING)  # int ops: an IntFlag operator costs a microsecond
        kernel = self._kernel
        if kernel is not None:
            f = kernel(tr.ring, tr.cache, s.t, virtual, tr.unwritten)
            if tr.unwritten is not None:
                tr.ring.advance()
                tr.unwritten = None
            point = kernel.out
        else:
            f, point = self._reference(tr, s, virtual)
        st = self.stats
        if f < 0:
            st.rejected["missing"] += 1  # out of reach of every usable window
            return None
        st.emitted += 1
        if virtual:
            st.interpolated += 1
        if f & _FALLBACKS:
            st.fallbacks += 1
        x, y, z = point.tolist()
        return new_sample(s.t, (x, y, z), s.tracker, s.flags | Flag(f) if f else s.flags)

    def _reference(self, tr: _Track, s: Sample, virtual: bool) -> tuple[int, FloatArray]:
        """The numpy reference path of :meth:`_smooth`: (flags or -1 when out of reach, point)."""
        cfg = self.config
        times, points = tr.ring.window()
        lo = int(np.searchsorted(times, s.t - cfg.past_span, side="left"))
        hi = int(np.searchsorted(times, s.t + cfg.effective_lag + TIME_EPS, side="right"))
        t_w, p_w = times[lo:hi], points[lo:hi]
        if t_w.size == 0:  # a dropout farther than the window reaches from every measured sample
            return -1, np.full(3, np.nan)
        k = int(np.searchsorted(t_w, s.t))
        noise = cfg.noise if cfg.noise is not None else self._impl.noise(t_w, p_w)
        if virtual:
            t_w, p_w = with_guess(t_w, p_w, k, s.t)
        point, flags = self._impl.estimate(t_w, p_w, k, noise=noise, config=cfg, virtual=virtual)
        if virtual and not np.isfinite(point).all():
            return -1, point
        return flags, point


def with_guess(
    times: FloatArray, points: FloatArray, k: int, t: float
) -> tuple[FloatArray, FloatArray]:
    """Insert a first guess for a missing sample at time ``t`` as row ``k`` of a window.

    The guess is the linear interpolation of the neighbours in time (the
    nearest sample when ``t`` is outside the window); it only seeds the
    local frame and takes no part in any fit.
    """
    if 0 < k < times.size:
        f = (t - times[k - 1]) / (times[k] - times[k - 1])
        guess = (1.0 - f) * points[k - 1] + f * points[k]
    else:
        guess = points[min(k, times.size - 1)]
    return np.insert(times, k, t), np.insert(points, k, guess, axis=0)
