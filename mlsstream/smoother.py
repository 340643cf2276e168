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
    ``t_k + lag`` arrives, so the output is delayed by that lag (to within a
    quarter of the sample interval, :data:`mlsstream.config.LAG_TOLERANCE`, so
    that timestamp jitter does not decide whether the sample nearest the lag is
    used).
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
import numpy.typing as npt

from mlsstream.config import INTERVAL_HISTORY, TIME_EPS, SmootherConfig
from mlsstream.engines import get_engine
from mlsstream.errors import ConfigError
from mlsstream.ring import RingBuffer
from mlsstream.sample import Flag, FloatArray, Sample, as_points, as_times, new_sample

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

    @classmethod
    def from_counts(cls, counts: dict[str, int]) -> SmootherStats:
        """From the counters of :meth:`mlsstream.kernel.StreamTracks.counters`, summed."""
        rejected = Counter({k: counts[k] for k in _REJECTIONS if counts.get(k)})
        return cls(
            received=counts.get("received", 0),
            emitted=counts.get("emitted", 0),
            rejected=rejected,
            segments=counts.get("segments", 0),
            fallbacks=counts.get("fallbacks", 0),
            lag_truncated=counts.get("lag_truncated", 0),
            interpolated=counts.get("interpolated", 0),
        )


_REJECTIONS = ("non_finite_time", "non_increasing_time", "missing", "reset")


@dataclass
class ScaleTally:
    """The automatic scales chosen for one tracker's outputs, summed as they are made.

    A live stream cannot keep every output's scale for a median, so the typical
    scale is the geometric mean (the scales climb a ladder of ratio 1.5) and the
    spread its extremes.  An output whose estimate reports no positive, finite
    scale is not counted.
    """

    count: int = 0
    log_time_scale: float = 0.0  # sum of log(seconds)
    log_bandwidth: float = 0.0  # sum of log(metres)
    min_time_scale: float = 0.0
    max_time_scale: float = 0.0

    def add(self, time_scale: float, bandwidth: float) -> None:
        """Count one output's time scale (seconds) and bandwidth (metres)."""
        h, s = time_scale, bandwidth
        if not (h > 0.0 and s > 0.0 and math.isfinite(h) and math.isfinite(s)):
            return
        if self.count == 0:
            self.min_time_scale = self.max_time_scale = h
        else:
            self.min_time_scale = min(self.min_time_scale, h)
            self.max_time_scale = max(self.max_time_scale, h)
        self.count += 1
        self.log_time_scale += math.log(h)
        self.log_bandwidth += math.log(s)

    def report(self) -> dict[str, float] | None:
        """``outputs`` counted, ``time_scale_geomean``, ``time_scale_min``,
        ``time_scale_max`` (seconds) and ``bandwidth_geomean`` (metres); None before
        the first."""
        if self.count == 0:
            return None
        return {
            "outputs": self.count,
            "time_scale_geomean": math.exp(self.log_time_scale / self.count),
            "time_scale_min": self.min_time_scale,
            "time_scale_max": self.max_time_scale,
            "bandwidth_geomean": math.exp(self.log_bandwidth / self.count),
        }


def describe_scales(report: dict[str, float]) -> str:
    """One tracker's :meth:`ScaleTally.report` for a person, in ms and mm."""
    return (
        f"time scale {1000 * report['time_scale_geomean']:.3g} ms "
        f"({1000 * report['time_scale_min']:.3g}..{1000 * report['time_scale_max']:.3g} ms), "
        f"bandwidth {1000 * report['bandwidth_geomean']:.3g} mm "
        f"(geometric means of {report['outputs']} outputs)"
    )


@dataclass(frozen=True)
class SmoothedBlock:
    """Outputs of :meth:`StreamingSmoother.update_block`, one tracker, in emission order.

    Attributes
    ----------
    times : (m,) ndarray
        Each output's input time, seconds.
    points : (m, 3) ndarray
        Smoothed positions, metres.
    flags : (m,) ndarray of int
        :class:`~mlsstream.sample.Flag` values.
    rows : (m,) ndarray of int
        The row id given with each sample, or its index in its tracker's stream.
    tracker : str
    """

    times: FloatArray
    points: FloatArray
    flags: npt.NDArray[np.int64]
    rows: npt.NDArray[np.int64]
    tracker: str

    @classmethod
    def from_rows(cls, out: FloatArray, tracker: str) -> SmoothedBlock:
        """From output rows t, x, y, z, flags, row (see :data:`mlsstream.kernel.OUT_COLUMNS`)."""
        return cls(
            out[:, 0].copy(),
            out[:, 1:4].copy(),
            out[:, 4].astype(np.int64),
            out[:, 5].astype(np.int64),
            tracker,
        )

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def samples(self) -> list[Sample]:
        """The outputs as :class:`~mlsstream.sample.Sample` objects."""
        return [
            new_sample(t, (x, y, z), self.tracker, _flag(f))
            for t, (x, y, z), f in zip(
                self.times.tolist(), self.points.tolist(), self.flags.tolist(), strict=True
            )
        ]


_FLAGS: dict[int, Flag] = {}


def _flag(value: int) -> Flag:
    """``Flag(value)``, memoised (building an IntFlag costs about a microsecond)."""
    try:
        return _FLAGS[value]
    except KeyError:
        return _FLAGS.setdefault(value, Flag(value))


class _Track:
    """Per-tracker state of the reference state machine: ring, samples awaiting output."""

    __slots__ = (
        "intervals", "last_real_t", "last_t", "pending", "received", "ring", "scales",
        "segment_start",
    )  # fmt: skip

    def __init__(self, capacity: int) -> None:
        self.ring = RingBuffer(capacity)
        #: (sample, row) pairs held back by the lag.
        self.pending: deque[tuple[Sample, int]] = deque()
        self.received = 0
        self.last_t = -math.inf  # newest time seen (positions or not)
        self.last_real_t = -math.inf  # newest time with a position
        self.segment_start = True
        #: The last intervals between measured samples, seconds (kept across segments).
        self.intervals: deque[float] = deque(maxlen=INTERVAL_HISTORY)
        self.scales = ScaleTally()

    @property
    def interval(self) -> float | None:
        """The tracker's sample interval: the median of its recent intervals (seconds)."""
        return float(np.median(self.intervals)) if self.intervals else None


class StreamingSmoother:
    """One sample in, its smoothed samples out: causal or fixed-lag, many trackers.

    Parameters
    ----------
    config : SmootherConfig, optional
        All parameters; keyword arguments override its fields.
    engine : {"compiled", "reference"}
        ``compiled`` (default): the numba kernel of :mod:`mlsstream.kernel`, whose
        state machine (:class:`mlsstream.kernel.StreamTracks`) handles a sample, or
        a block of one tracker's samples, in one compiled call; ``reference``: the
        slow, obvious Python and numpy implementation it is tested against.
    **params
        Fields of :class:`SmootherConfig` (``mode``, ``lag``, ``bandwidth``, ...).

    Notes
    -----
    Each tracker id has its own ring buffer and state.  ``update`` returns a
    list: usually empty or one sample; in fixed-lag mode a sample arriving
    after a longer interval may release several held-back samples at once.
    Output samples keep their input time ``t`` (the time the position is
    for); in fixed-lag mode they are emitted ``lag`` seconds later.
    :meth:`update_block` takes many samples of one tracker as arrays and
    returns its outputs as arrays, without a Python step per sample.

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
        if config is not None and not isinstance(config, SmootherConfig):
            raise ConfigError(f"config must be a SmootherConfig, got {type(config).__name__}")
        base = config or SmootherConfig()
        self.config = replace(base, **params) if params else base  # type: ignore[arg-type]
        if self.config.mode == "offline":
            raise ConfigError(
                "mode must be causal or fixed-lag for streaming "
                "(offline smoothing: mlsstream.offline.smooth_timed)"
            )
        self._stats = SmootherStats()  # the reference engine's; the compiled one's retired
        self._retired: Counter[str] = Counter()  # counters of tracks forgotten by reset()
        self._tracks: dict[str, _Track] = {}
        self._compiled: dict[str, FloatArray] = {}
        self._stream = None
        if engine == "compiled":
            from mlsstream.kernel import StreamTracks

            self._stream = StreamTracks(self.config, time_eps=TIME_EPS)
        # The config is frozen: its hot fields as plain attributes (a property costs a call).
        self._lag = self.config.effective_lag
        self._capacity = self.config.capacity

    @property
    def stats(self) -> SmootherStats:
        """Accounting over all trackers (a snapshot with the compiled engine)."""
        if self._stream is None:
            return self._stats
        total = Counter(self._retired)
        for track in self._compiled.values():
            total.update(self._stream.counters(track))
        return SmootherStats.from_counts(total)

    def reset(self) -> None:
        """Forget all trackers; pending samples are dropped without output and counted as
        rejected, ``reset`` (so that ``received`` still adds up)."""
        dropped = self.pending
        if self._stream is not None:
            for track in self._compiled.values():
                self._retired.update(self._stream.counters(track))
            self._retired["reset"] += dropped
        elif dropped:
            self._stats.rejected["reset"] += dropped
        self._tracks.clear()
        self._compiled.clear()

    @property
    def pending(self) -> int:
        """Samples held back by the lag, over all trackers."""
        if self._stream is not None:
            return sum(self._stream.pending(tr) for tr in self._compiled.values())
        return sum(len(tr.pending) for tr in self._tracks.values())

    def limits(self, tracker: str = "0") -> dict[str, float | None]:
        """The limits in use for a tracker, seconds: its sample interval (the median of
        its last intervals between measured samples; None before the second),
        ``max_time_scale`` and ``max_gap`` (automatic ones follow the interval)."""
        if self._stream is None:
            tr = self._tracks.get(tracker)
            interval = tr.interval if tr is not None else None
        else:
            track = self._compiled.get(tracker)
            interval = self._stream.interval(track) if track is not None else None
        top, gap = self.config.limits(interval)
        return {"interval": interval, "max_time_scale": top, "max_gap": gap}

    def chosen_scales(self) -> dict[str, dict[str, float]]:
        """The scales chosen so far, by tracker (see :meth:`ScaleTally.report`): with
        automatic parameters, what the data made of them; trackers with no output yet
        are left out."""
        if self._stream is None:
            tallies = {tid: tr.scales for tid, tr in self._tracks.items()}
        else:
            tallies = {
                tid: ScaleTally(*self._stream.scales(track))
                for tid, track in self._compiled.items()
            }
        reports = {tid: tally.report() for tid, tally in tallies.items()}
        return {tid: rep for tid, rep in reports.items() if rep is not None}

    def update(self, sample: Sample) -> list[Sample]:
        """Add one sample; return the smoothed samples that became ready."""
        stream = self._stream
        try:  # floats, always: an int or float32 made numba compile a new kernel (6 s, live)
            x, y, z = sample.position
            x, y, z = float(x), float(y), float(z)  # no generator: this is the hot path
            t = float(sample.t)
        except (TypeError, ValueError):
            raise ConfigError(
                f"a sample needs a time and three coordinates (seconds, metres), got "
                f"t={sample.t!r}, position={sample.position!r}"
            ) from None
        try:
            flags = int(sample.flags)
        except (TypeError, ValueError):  # (None escaped as int()'s TypeError)
            raise ConfigError(f"a sample's flags must be a Flag, got {sample.flags!r}") from None
        if stream is None:
            if type(sample.flags) is not Flag:  # the reference engine combines them as flags
                sample = replace(sample, flags=_flag(flags))
            return [s for s, _row in self._reference_update(sample, -1)]
        tracker = sample.tracker
        track = self._compiled.get(tracker)
        if track is None:
            track = self._compiled[tracker] = stream.new_track()
        n, t0, x0, y0, z0, f0 = stream.feed(track, t, x, y, z, flags)
        if n < 0:  # a long bridged dropout filled the pending queue
            track = self._compiled[tracker] = stream.grow(track)
            n, t0, x0, y0, z0, f0 = stream.feed(track, t, x, y, z, flags)
        if n <= 0:
            return []
        first = new_sample(t0, (x0, y0, z0), tracker, _flag(f0))
        if n == 1:
            return [first]
        return [first] + [
            new_sample(t, (px, py, pz), tracker, _flag(int(f)))
            for t, px, py, pz, f, _row in stream.out[1:n].tolist()
        ]

    def update_many(self, samples: Iterable[Sample]) -> list[Sample]:
        """Feed samples in order; return every output that became ready."""
        out: list[Sample] = []
        for s in samples:
            out.extend(self.update(s))
        return out

    def update_block(
        self,
        times: npt.ArrayLike,
        points: npt.ArrayLike,
        *,
        tracker: str = "0",
        flags: npt.ArrayLike | None = None,
        rows: npt.ArrayLike | None = None,
    ) -> SmoothedBlock:
        """Feed one tracker's samples in order; return every output that became ready.

        The same outputs as :meth:`update` sample by sample, without a Python
        step per sample (compiled engine).

        Parameters
        ----------
        times : (n,) array_like
            Seconds.
        points : (n, 3) array_like
            Metres; NaN rows are missing positions.
        tracker : str
        flags : (n,) array_like of int, optional
            Input :class:`~mlsstream.sample.Flag` values, carried to the outputs.
        rows : (n,) array_like of int, optional
            Ids returned with each output (default: the sample's index in its
            tracker's stream, counting every sample received).
        """
        t = np.ascontiguousarray(as_times(times))
        p = np.ascontiguousarray(as_points(points))
        n = t.shape[0]
        if p.shape[0] != n:
            raise ConfigError(
                f"times and points must have the same length, got {n} and {p.shape[0]}"
            )
        try:  # (text escaped as numpy's "invalid literal for int()", naming neither)
            fl = np.zeros(n, np.int64) if flags is None else np.asarray(flags, np.int64)
            ids = np.full(n, -1.0) if rows is None else np.asarray(rows, np.float64)
        except (TypeError, ValueError):
            raise ConfigError("flags and rows must be whole numbers, one per sample") from None
        fl, ids = fl.reshape(-1), ids.reshape(-1)
        if fl.shape[0] != n or ids.shape[0] != n:
            raise ConfigError(f"flags and rows must have one value per sample ({n})")
        stream = self._stream
        if stream is None:
            got = []
            for i in range(n):
                s = Sample(float(t[i]), tuple(p[i].tolist()), tracker, Flag(int(fl[i])))  # type: ignore[arg-type]
                got += self._reference_update(s, int(ids[i]))
            return _block_of(got, tracker)
        track = self._compiled.get(tracker)
        if track is None:
            track = self._compiled[tracker] = stream.new_track()
        parts = []
        first = 0
        while True:
            stream.reserve(stream.pending(track) + n - first + 1)
            count, first = stream.feed_block(track, t, p, fl, ids, first)
            parts.append(stream.out[:count].copy())
            if first == n:
                break
            track = self._compiled[tracker] = stream.grow(track)
        return SmoothedBlock.from_rows(np.concatenate(parts), tracker)

    def flush(self) -> list[Sample]:
        """End of stream: emit every sample still held back by the lag."""
        out: list[Sample] = []
        for tracker in list(self._compiled) + list(self._tracks):
            out += self.flush_block(tracker).samples()
        return out

    def flush_block(self, tracker: str = "0") -> SmoothedBlock:
        """End of one tracker's stream: its held-back samples, as arrays."""
        stream = self._stream
        if stream is None:
            tr = self._tracks.get(tracker)
            got: list[tuple[Sample, int]] = []
            if tr is not None:
                self._drain(tr, math.inf, got)
            return _block_of(got, tracker)
        track = self._compiled.get(tracker)
        if track is None:
            return _block_of([], tracker)
        stream.reserve(stream.pending(track) + 1)
        count = stream.flush(track)
        return SmoothedBlock.from_rows(stream.out[:count].copy(), tracker)

    # ------------------------------------------------------------ the reference state machine

    def _reference_update(self, sample: Sample, row: int) -> list[tuple[Sample, int]]:
        """:meth:`update` of the reference engine: (output, row) pairs."""
        st = self._stats
        st.received += 1
        t = sample.t
        tr = self._tracks.get(sample.tracker)
        if tr is None:
            tr = self._tracks[sample.tracker] = _Track(self._capacity)
        if row < 0:
            row = tr.received
        tr.received += 1
        if not math.isfinite(t):
            st.rejected["non_finite_time"] += 1
            return []
        if t <= tr.last_t:
            st.rejected["non_increasing_time"] += 1
            return []
        out: list[tuple[Sample, int]] = []
        max_gap = self.config.limits(tr.interval)[1] + TIME_EPS
        measured = bool(np.isfinite(sample.position).all())
        if measured and not tr.intervals and tr.ring.size:
            # The tracker's first interval is its rate, not a gap (a 1 Hz stream would
            # otherwise start with a segment of one fix).
            max_gap = self.config.limits(t - tr.last_real_t)[1] + TIME_EPS
        if not measured:
            if tr.ring.size and t - tr.last_real_t <= max_gap:
                # A dropout shorter than max_gap: bridge it once the lag has elapsed.
                tr.last_t = t
                tr.pending.append((replace(sample, flags=sample.flags | Flag.MISSING), row))
                self._drain(tr, t, out)
                return out
            tr.last_t = t  # its time is taken, as for a bridged one (and as smooth_timed counts)
            st.rejected["missing"] += 1
            # It is still a sample lag after the pending ones: a tracker that lost tracking
            # (no-fix samples for minutes) must not hold its last outputs until it is back.
            self._drain(tr, t, out)
            return out
        if sample.flags & Flag.MISSING:  # a position is a measurement, whatever its flags say
            sample = replace(sample, flags=sample.flags & ~Flag.MISSING)
        if t - tr.last_real_t > max_gap and tr.ring.size:
            self._drain(tr, math.inf, out)
            tr.ring.clear()
            tr.segment_start = True
        if math.isfinite(tr.last_real_t):
            tr.intervals.append(t - tr.last_real_t)
        tr.last_t = tr.last_real_t = t
        tr.ring.append(t, sample.position)
        if tr.segment_start:
            sample = replace(sample, flags=sample.flags | Flag.SEGMENT_START)
            tr.segment_start = False
            st.segments += 1
        pending = tr.pending
        pending.append((sample, row))
        while len(pending) >= self._capacity:
            # The lag spans more samples than the ring holds: emit the oldest early,
            # while it is still in the buffer, and count it.
            st.lag_truncated += 1
            self._smooth(tr, *pending.popleft(), out)
        self._drain(tr, t, out)
        return out

    def _drain(self, tr: _Track, now: float, out: list[tuple[Sample, int]]) -> None:
        """Append to ``out`` the pending samples whose lag has elapsed at time ``now``."""
        pending = tr.pending
        due = now + TIME_EPS + self.config.lag_tolerance(tr.interval) - self._lag
        while pending and pending[0][0].t <= due:
            self._smooth(tr, *pending.popleft(), out)

    def _smooth(self, tr: _Track, s: Sample, row: int, out: list[tuple[Sample, int]]) -> None:
        """Append the smoothed sample for ``s``; a dropout out of reach is counted as rejected."""
        virtual = bool(s.flags & Flag.MISSING)
        f, point = self._reference(tr, s, virtual)
        st = self._stats
        if f < 0:
            st.rejected["missing"] += 1  # out of reach of every usable window
            return
        st.emitted += 1
        if virtual:
            st.interpolated += 1
        if f & _FALLBACKS:
            st.fallbacks += 1
        x, y, z = point.tolist()
        out.append((new_sample(s.t, (x, y, z), s.tracker, s.flags | Flag(f)), row))

    def _reference(self, tr: _Track, s: Sample, virtual: bool) -> tuple[int, FloatArray]:
        """The numpy reference path of :meth:`_smooth`: (flags or -1 when out of reach, point)."""
        cfg = self.config.for_interval(tr.interval)
        times, points = tr.ring.window()
        lo = int(np.searchsorted(times, s.t - cfg.past_span, side="left"))
        ahead = cfg.effective_lag + cfg.lag_tolerance(tr.interval) + TIME_EPS
        hi = int(np.searchsorted(times, s.t + ahead, side="right"))
        t_w, p_w = times[lo:hi], points[lo:hi]
        if t_w.size == 0:  # a dropout farther than the window reaches from every measured sample
            return -1, np.full(3, np.nan)
        k = int(np.searchsorted(t_w, s.t))
        noise = cfg.noise if cfg.noise is not None else self._impl.noise(t_w, p_w)
        if virtual:
            t_w, p_w = with_guess(t_w, p_w, k, s.t)
        point, flags, time_scale, bandwidth = self._impl.estimate(
            t_w, p_w, k, noise=noise, config=cfg, virtual=virtual
        )
        if virtual and not np.isfinite(point).all():
            return -1, point
        tr.scales.add(time_scale, bandwidth)
        return flags, point


def _block_of(got: list[tuple[Sample, int]], tracker: str) -> SmoothedBlock:
    """A :class:`SmoothedBlock` from the reference engine's (output, row) pairs."""
    rows = np.array(
        [(s.t, *s.position, int(s.flags), row) for s, row in got], dtype=np.float64
    ).reshape(-1, 6)
    return SmoothedBlock.from_rows(rows, tracker)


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
