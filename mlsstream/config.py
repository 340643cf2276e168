"""``SmootherConfig``: every parameter of the timed smoother, in seconds and metres, validated once."""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, replace
from typing import Literal

from mlsstream.errors import ConfigError

Mode = Literal["causal", "fixed-lag", "offline"]
MODES: tuple[str, ...] = ("causal", "fixed-lag", "offline")

#: Time window half-width in time scales (Gaussian weights beyond are < 1.1 %).
WINDOW_SCALES = 3.0
#: Tolerance of every comparison of times (seconds): window edges, the lag, ``max_gap``
#: and the Hampel time rule.  Regular timestamps put samples exactly on window edges
#: (the smallest time scale is the sample interval), and timestamps in Unix-epoch seconds
#: (about 1.7e9) are spaced 2.4e-7 s apart in double precision, so without a tolerance a
#: shift of the time origin moved the output (0.13 mm causal, 0.5 mm fixed-lag, at 120 Hz).
#: One microsecond is far below any tracker's sample interval.
TIME_EPS = 1e-6
#: Default polynomial degrees (across the track, along it in time) offline and streaming.
#: Offline every local coordinate is fitted against time, and degree 4 measured 10-35 %
#: lower RMSE than 2 on the benchmark's smooth paths (a fourth-order equivalent kernel,
#: as in the oracle's Savitzky-Golay order 4); the streaming modes keep 2.
OFFLINE_DEGREE = 4
STREAM_DEGREE = 2
#: Default along-track (in time) degree in fixed-lag mode.  A window truncated ``lag``
#: seconds after the query is one-sided at large time scales, and there the cubic term of
#: the motion no longer cancels at the query as it does in a symmetric window: a quadratic
#: lags behind every change of acceleration.  Degree 3 removes that leading bias, and in
#: the near-symmetric small-scale windows it costs almost nothing (an odd term is nearly
#: orthogonal to the value at the centre of a symmetric window).  With the benchmark's
#: 50 ms lag it measured up to 26 % lower RMSE than 2 (helix at 1.5 m/s) on 11 of 14 cases
#: (8 of 11 synthetic ones on a second seed; at most 5 % higher on the others) and lower
#: corner error; degree 4 was no better, and degree 3 across the track worse.
FIXED_LAG_TIME_DEGREE = 3
#: Highest polynomial degree accepted.
MAX_DEGREE = 4
#: The automatic limits (``max_time_scale``, ``max_gap`` left at None), seconds: these
#: values, or a number of the tracker's sample intervals where that is longer.  At 60 Hz
#: and above the seconds win; a GNSS receiver at 1 Hz gets a 15 s top time scale (a 45 s
#: window) and bridges dropouts of up to 3 fixes.  With the seconds alone, a 5 Hz stream
#: was smoothed over 4 samples (noisier than its input) and a 1 Hz one not at all (every
#: fix 1 s after the last started a new segment).
MAX_TIME_SCALE = 0.25
MAX_GAP = 0.25
AUTO_SCALE_INTERVALS = 15.0
AUTO_GAP_INTERVALS = 4.0
#: Causal mode: above this share of ``max_time_scale`` (0.1 s at 60 Hz and above) a
#: measured sample's time scale is accepted only while its window also fits a tracker
#: held still, or its estimate agrees at the query with that of the last scale within
#: the share (the previous scale until the fixed-lag rule below; 0.968 -> 0.967 on
#: tests/test_smoother.py's measure, still jitter -0.4 to +2.5 % on the bench).  The
#: residual test averages the misfit over the window, so it cannot see the bias of a
#: causal estimate at the window's end: large scales passed it and lagged the motion.
#: A still tracker has no such bias, and the agreement test measures it (without that
#: alternative, a noisy GNSS track on a gentle curve lost 27 %).  On the bench's 14
#: cases the causal moving RMSE at default parameters fell by 8.3 % (geometric mean;
#: reach 2.55 -> 2.23 mm, lissajous 3.02 -> 2.43 mm; none higher) with the still jitter
#: unchanged; shares of 0.25 and 0.6 gave 9.6 and 3.6 %, 0.25 with 6 % more error on
#: the 120 Hz GNSS track.
CAUSAL_TOP_SHARE = 0.4
#: Fixed-lag mode: the same rule above this share (0.1 s at 60 Hz and above).  Its
#: agreement is with the estimate at the last scale within the share, not with the
#: previous rung: a lag leaves the fixed-lag windows' bias small per rung, and it grew
#: rung by rung undetected (on the bench's reach, median 0.21 s in motion where 0.1 s
#: fits best).  Measured (reference engine): reach 1.005 -> 0.990 mm, lissajous 1.035 ->
#: 1.019 mm (still jitter 0.124 -> 0.103), wander, TUM, Quest and the polygon within
#: 0.3 %, the 10 Hz GNSS car 20.50 -> 20.60 mm.  With the still test alone the synthetic
#: paths gained 7-9 % but TUM lost 2.9 %, the corner error rose 3.79 -> 4.52 mm and the
#: GNSS car 33 %; with a share of 0.25 the GNSS car lost 3.4 % for less gain.
FIXED_LAG_TOP_SHARE = 0.4
#: Streaming: a tracker's sample interval is the median of its last this many intervals
#: between measured samples (kept across segment breaks).
INTERVAL_HISTORY = 8
#: Fixed lag: the lag is met to within this share of the tracker's sample interval.  A
#: sample is emitted once one at least ``lag`` minus that share later has arrived, and its
#: window reaches ``lag`` plus that share ahead.  Lags are often a whole number of sample
#: intervals (50 ms at 60, 100 or 120 Hz), and real timestamps jitter: a Quest headset's
#: third sample after each one lands at 49.5-50.5 ms, so with the edge at exactly 50 ms
#: half the windows lost it (fixed-lag RMSE 0.700 mm; 0.653 with it), and each output
#: waited for the fourth (66 ms).  Regular timestamps are unchanged.
LAG_TOLERANCE = 0.25


#: The smallest bandwidth accepted, metres: a nanometre.  Far below any tracker's noise; a
#: smaller one underflowed ``2 s**2`` to zero (1e-200 m gave a ZeroDivisionError).
SMALLEST_BANDWIDTH = 1e-9
#: The smallest noise level accepted, metres (a picometre): the corner test divides by its
#: square, which underflowed to zero at 1e-200 m.
SMALLEST_NOISE = 1e-12
#: The largest ring buffer accepted, samples per tracker (about 120 MB of state each).
MAX_CAPACITY = 1_000_000


def is_number(value: object) -> bool:
    """Whether ``value`` is a real number, not a bool: numpy's scalars count (``np.float32``
    and ``np.int64`` are no subclasses of float and int)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_whole(value: object) -> bool:
    """Whether ``value`` is an integer, not a bool (numpy's integers count)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_bandwidth(value: object, name: str = "bandwidth") -> float:
    """``value`` as a bandwidth in metres, or a ConfigError naming ``name`` and the rule."""
    ok = is_number(value)
    if not (ok and math.isfinite(value) and value >= SMALLEST_BANDWIDTH):  # type: ignore[arg-type]
        raise ConfigError(
            f"{name} must be a number of metres >= {SMALLEST_BANDWIDTH:g}, got {value!r}"
        )
    return float(value)  # type: ignore[arg-type]


def auto_limits(
    max_time_scale: float | None,
    max_gap: float | None,
    min_time_scale: float,
    interval: float | None,
) -> tuple[float, float]:
    """The top time scale and the gap limit (seconds) for a tracker sampled every
    ``interval`` seconds (None: not known yet); a given value is kept as it is."""
    known = interval is not None and math.isfinite(interval) and interval > 0.0
    if max_time_scale is None:
        top = max(MAX_TIME_SCALE, min_time_scale)
        max_time_scale = max(top, AUTO_SCALE_INTERVALS * interval) if known else top
    if max_gap is None:
        max_gap = max(MAX_GAP, AUTO_GAP_INTERVALS * interval) if known else MAX_GAP
    return float(max_time_scale), float(max_gap)


@dataclass(frozen=True)
class SmootherConfig:
    """Parameters of the space-time smoother.

    Parameters
    ----------
    mode : {"causal", "fixed-lag", "offline"}
        ``causal``: lag 0, each sample smoothed against its past.
        ``fixed-lag``: each sample smoothed against ``lag`` seconds of future too.
        ``offline``: the whole recording, two-sided.
    lag : float
        Seconds; the fixed lag (ignored in the other modes), met to within
        :data:`LAG_TOLERANCE` of the tracker's sample interval.
    bandwidth : float or None
        Spatial Gaussian standard deviation in metres.  ``None`` (default):
        per query, the larger of 3 noise standard deviations (3-D) and 1.5
        times the time-weighted RMS distance of the window from the query.
    time_scale : float or None
        Standard deviation of the Gaussian time weights, seconds.  ``None``
        (default): chosen per sample from ``min_time_scale`` ..
        ``max_time_scale`` on a ladder of ratio 1.5: a larger scale is taken
        while the local model still fits its window within the noise (and,
        where :mod:`mlsstream.local` says, agrees at the query with the smaller
        scale's estimate), so still segments are averaged over long windows and
        fast turns over short ones.  Offline each sample is then estimated
        again at the geometric mean of its neighbours' choices
        (:attr:`smooths_scales`).
    smoothness : float
        Unit-free knob of the automatic choice: 1 is the default, larger
        values accept more smoothing (wider windows), smaller values less.
    min_time_scale : float
        Seconds; the smallest automatic time scale (the ladder starts at the
        larger of it and the window's median sample interval).
    max_time_scale : float or None
        Seconds; the largest automatic time scale.  ``None`` (default): 0.25 s,
        or 15 sample intervals of the tracker where that is longer (below 60 Hz;
        see :func:`auto_limits`).  In the streaming modes a measured sample
        climbs above :data:`CAUSAL_TOP_SHARE` (causal) or
        :data:`FIXED_LAG_TOP_SHARE` of it only while its window fits a tracker
        held still or its estimate agrees at the query with that of the last
        scale within the share.
    degree : int or None
        Degree of the cross-track polynomials (the paper: 2), 0 to 4.  Offline
        and with a fixed lag they are fitted against time (like the along-track
        coordinate; :attr:`cross_on_time`), causally against the along-track
        coordinate (the paper's curve).  ``None`` (default): 4 offline, 2
        otherwise (see :attr:`fit_degree`).
    time_degree : int or None
        Degree of the along-track coordinate's fit against time, 0 to 4;
        ``None``: 4 offline, 3 fixed-lag, 2 causal.
    max_gap : float or None
        Seconds; a longer gap between samples of one tracker starts a new
        segment, a shorter dropout is bridged.  ``None`` (default): 0.25 s, or 4
        sample intervals of the tracker where that is longer.
    capacity : int
        Ring buffer size in samples per tracker (bounds the window at high rates).
    noise : float or None
        Known per-axis noise standard deviation in metres; ``None`` estimates it.
    """

    mode: Mode = "fixed-lag"
    lag: float = 0.05
    bandwidth: float | None = None
    time_scale: float | None = None
    smoothness: float = 1.0
    min_time_scale: float = 0.004
    max_time_scale: float | None = None
    degree: int | None = None
    time_degree: int | None = None
    max_gap: float | None = None
    capacity: int = 256
    noise: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        _positive("smoothness", self.smoothness, "(unit-free)")
        _positive("min_time_scale", self.min_time_scale, "seconds")
        for name in ("max_time_scale", "max_gap"):
            if getattr(self, name) is not None:
                _positive(name, getattr(self, name), "seconds")
        if self.max_time_scale is not None and self.min_time_scale > self.max_time_scale:
            raise ConfigError(
                f"min_time_scale ({self.min_time_scale}) must not exceed "
                f"max_time_scale ({self.max_time_scale})"
            )
        if self.bandwidth is not None:
            check_bandwidth(self.bandwidth)
        if self.time_scale is not None:
            _positive("time_scale", self.time_scale, "seconds")
        if self.noise is not None:
            _positive("noise", self.noise, "metres")
            if self.noise < SMALLEST_NOISE:  # its square underflowed: a ZeroDivisionError
                raise ConfigError(
                    f"noise must be at least {SMALLEST_NOISE:g} metres, got {self.noise!r}"
                )
        if not (is_number(self.lag) and math.isfinite(self.lag) and self.lag >= 0.0):
            raise ConfigError(f"lag must be a non-negative number of seconds, got {self.lag!r}")
        if self.mode == "fixed-lag" and self.lag == 0.0:
            raise ConfigError("lag must be positive in fixed-lag mode (use mode=causal for 0)")
        for name in ("degree", "time_degree"):
            v = getattr(self, name)
            if v is not None and (not is_whole(v) or not 0 <= v <= MAX_DEGREE):
                raise ConfigError(
                    f"{name} must be a whole number from 0 to {MAX_DEGREE}, got {v!r}"
                )
        if not is_whole(self.capacity) or not 4 <= self.capacity <= MAX_CAPACITY:
            raise ConfigError(
                f"capacity must be a whole number of samples from 4 to {MAX_CAPACITY:,}, "
                f"got {self.capacity!r}"
            )
        # Stored as Python numbers: a numpy scalar would leak into the time arithmetic, and
        # a float32 lag added to epoch seconds (1.7e9 + lag) rounds in float32.
        for name in _FLOAT_FIELDS:
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("degree", "time_degree", "capacity"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, int(getattr(self, name)))

    @property
    def effective_lag(self) -> float:
        """The output delay in seconds: ``lag`` in fixed-lag mode, else 0 (met to within
        :data:`LAG_TOLERANCE` of the tracker's sample interval, see :meth:`lag_tolerance`)."""
        return self.lag if self.mode == "fixed-lag" else 0.0

    def lag_tolerance(self, interval: float | None) -> float:
        """Seconds by which a fixed lag may be missed for a tracker sampled every
        ``interval`` seconds (None: not known yet, 0): :data:`LAG_TOLERANCE` of it, and
        0 without a lag."""
        if self.effective_lag <= 0.0 or interval is None:
            return 0.0
        return LAG_TOLERANCE * interval

    @property
    def fit_degree(self) -> int:
        """The cross-track degree in use: ``degree``, or the mode's default."""
        return self.degree if self.degree is not None else self._default_degree

    @property
    def fit_time_degree(self) -> int:
        """The along-track (in time) degree in use: ``time_degree``, or the mode's default
        (see :data:`FIXED_LAG_TIME_DEGREE`)."""
        if self.time_degree is not None:
            return self.time_degree
        return FIXED_LAG_TIME_DEGREE if self.mode == "fixed-lag" else self._default_degree

    @property
    def cross_on_time(self) -> bool:
        """Whether the cross-track coordinates are fitted against time (offline and
        fixed-lag) rather than against the along-track coordinate (causal).

        The along-track coordinates of the neighbours carry the noise too, so
        a cross-track fit on them is an errors-in-variables regression,
        evaluated at a noisy abscissa; offline, with the future at hand, the
        fit on the exact timestamps measured 10-30 % lower RMSE at the same
        time scale.  With it come the wider automatic bandwidth
        (:func:`mlsstream.local.spread_bandwidths`) and the agreement test of
        the time-scale ladder (:data:`mlsstream.local.AGREEMENT_MAX_GAIN`).
        With a 50 ms lag (and the cubic along-track fit) the three measured
        11 % lower moving RMSE than the paper's parametrisation (geometric mean
        over the bench's 11 synthetic cases; wander -19 %, reach -17 %, at most
        +0.6 % on the real recordings) and a lower still jitter.  Causally the
        fit alone was no better overall (helix at 1 kHz +16 %), so causal mode
        keeps the paper's parametrisation.
        """
        return self.mode != "causal"

    @property
    def bias_test(self) -> bool:
        """Whether the time-scale ladder also tests the along-track fit's bias at the
        query (causal mode; see :data:`mlsstream.local.BIAS_GAMMAS`).

        A causal window ends at the query, where a polynomial in time is at its
        worst: the residual test averages the misfit over the window and let
        scales through whose estimate lagged or overshot the motion at its
        newest sample.  The two-sided windows of the other modes put the query
        inside, where the next odd term nearly cancels.  Not at ``MAX_DEGREE``:
        the refit one degree higher has no compiled form (the kernel's normal
        equations stop there).
        """
        return self.mode == "causal" and self.fit_time_degree < MAX_DEGREE

    @property
    def family_time_degree(self) -> int | None:
        """The degree in time of a second time-scale ladder whose estimate is fused with
        the first one's, or None (see :func:`mlsstream.local.estimate`).  Only with an
        automatic time scale: with a fixed one no test vouches for either fit's bias.

        Causally one degree higher (a cubic), where it has its own bias test
        (``fit_time_degree + 2 <= MAX_DEGREE``).  A quadratic in time fails its
        bias test at the newest sample as soon as the acceleration changes within
        the window, which stops its ladder at short scales on a curve; a cubic
        passes there and climbs further, so its estimate can be the less noisy
        one, while on a still or straight stretch the quadratic climbs as far and
        is the less noisy.  Each ladder stops where its own tests find a bias, so
        the two are fused by variance alone.

        With a lag one degree lower (a quadratic against the cubic), with the bias
        test against the cubic.  Far from the window's end the lower degree's bias
        at the query is hard to test, so it joins only where it is clearly the less
        noisy (:data:`mlsstream.local.FAMILY_PREFERENCE`): where it climbed further
        than the cubic, on still and straight stretches, for less still jitter.
        """
        if self.time_scale is not None:
            return None
        tdeg = self.fit_time_degree
        if self.mode == "causal" and self.bias_test and tdeg + 2 <= MAX_DEGREE:
            return tdeg + 1
        if self.mode == "fixed-lag" and tdeg >= 1:
            return tdeg - 1
        return None

    @property
    def automatic_corners(self) -> bool:
        """Whether sharp corners are detected automatically (offline only).

        A streaming window sees too little of a corner's future side to detect it
        before the query has passed it; with a 50 ms lag, corner detection on each
        window left the bench's polygon corner error unchanged (3.79 mm) for the
        cost of a corner test over some 50 samples per output.
        """
        return self.mode == "offline"

    @property
    def smooths_scales(self) -> bool:
        """Whether the two-sided time scale is chosen in two passes (offline, automatic
        time scale; see :func:`mlsstream.local.smoothed_scales`).

        The ladder's choice at each sample is noisy: its tests see one window's
        noise.  Offline every sample's choice is known before any output is
        needed, so each sample is estimated again at the geometric mean of its
        neighbours' choices.  Streaming, the next samples' choices are not known.
        """
        return self.mode == "offline" and self.time_scale is None

    @property
    def _default_degree(self) -> int:
        return OFFLINE_DEGREE if self.mode == "offline" else STREAM_DEGREE

    @property
    def past_span(self) -> float:
        """How far back (and, offline, forward) the window reaches, seconds (with
        automatic limits: at a high rate; see :meth:`for_interval`)."""
        if self.time_scale is not None:
            return WINDOW_SCALES * self.time_scale + TIME_EPS
        return WINDOW_SCALES * self.limits(None)[0] + TIME_EPS

    @property
    def top_share(self) -> float:
        """The share of ``max_time_scale`` above which a measured sample's time scale
        must also fit a tracker held still or agree at the query:
        :data:`CAUSAL_TOP_SHARE` in causal mode, :data:`FIXED_LAG_TOP_SHARE` with a
        lag, else 1 (no such test)."""
        if self.mode == "causal":
            return CAUSAL_TOP_SHARE
        return FIXED_LAG_TOP_SHARE if self.mode == "fixed-lag" else 1.0

    def limits(self, interval: float | None) -> tuple[float, float]:
        """``(max_time_scale, max_gap)`` in seconds for a tracker sampled every
        ``interval`` seconds (None: not known); see :func:`auto_limits`."""
        return auto_limits(self.max_time_scale, self.max_gap, self.min_time_scale, interval)

    def for_interval(self, interval: float | None) -> SmootherConfig:
        """This config with the automatic limits fixed for a sample interval (seconds)."""
        top, gap = self.limits(interval)
        if top == self.max_time_scale and gap == self.max_gap:
            return self
        return replace(self, max_time_scale=top, max_gap=gap)

    def as_dict(self) -> dict[str, object]:
        """The parameters as a plain dict (for reports and ``-v``)."""
        return asdict(self)


_FLOAT_FIELDS = (
    "lag", "bandwidth", "time_scale", "smoothness", "min_time_scale", "max_time_scale",
    "max_gap", "noise",
)  # fmt: skip


def _positive(name: str, value: object, unit: str) -> None:
    if not (is_number(value) and math.isfinite(value) and value > 0.0):  # type: ignore[arg-type]
        raise ConfigError(f"{name} must be a positive number {unit}, got {value!r}")
