"""The benchmark's method registry: peers and mlsstream, each with its protocols.

A :class:`Method` knows how to run on a :class:`Signal` (times, noisy points
and what can be estimated from them: rate and noise level), its default or
automatic parameters (protocol a), its oracle grid (protocol b) and, for
causal and fixed-lag methods, the continuous "knob" that the 1 euro protocol
tunes to a target jitter (protocol c).  Adding a method is adding one entry
to :func:`registry`.

mlsstream itself enters through ``mlsstream.offline.smooth_timed`` when that
module imports (see :func:`mlsstream_methods`); its keyword parameters are
discovered from its signature.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mlsstream import peers
from mlsstream.sample import FloatArray

Params = dict[str, Any]

#: Fixed lag of the fixed-lag entries, seconds (issue 5's 50 ms target).
FIXED_LAG = 0.05


@dataclass(frozen=True)
class Signal:
    """What a method may see: the input and estimates made from it alone.

    Attributes
    ----------
    times : (n,) ndarray
        Seconds.
    points : (n, 3) ndarray
        Noisy positions in metres; NaN rows are dropouts.
    rate : float
        1 / median time step, Hz.
    sigma : float
        Noise standard deviation per axis estimated from the input
        (:func:`estimate_noise`), metres.
    """

    times: FloatArray
    points: FloatArray
    rate: float
    sigma: float

    @classmethod
    def from_input(cls, times: FloatArray, points: FloatArray) -> Signal:
        """Build a signal and its estimates from raw input."""
        rate = 1.0 / float(np.median(np.diff(times)))
        return cls(times, points, rate, estimate_noise(points))


def estimate_noise(points: FloatArray) -> float:
    """Robust per-axis noise estimate from second differences, metres.

    For white noise of standard deviation s, ``x[i-1] - 2 x[i] + x[i+1]`` has
    standard deviation ``sqrt(6) s``; the MAD (times 1.4826) of the second
    differences of present samples, divided by sqrt(6), is taken per axis and
    the median over axes returned.  Smooth motion adds little at 60 Hz and up.
    """
    ok = np.all(np.isfinite(points), axis=1)
    d2 = points[:-2] - 2 * points[1:-1] + points[2:]
    d2 = d2[ok[:-2] & ok[1:-1] & ok[2:]]
    if len(d2) < 3:
        return float("nan")
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) * 1.4826
    return float(np.median(mad) / np.sqrt(6.0))


@dataclass(frozen=True)
class Run:
    """Output of one method run: points (n, 3) and the parameters actually used."""

    points: FloatArray
    params: Params


@dataclass(frozen=True)
class Knob:
    """The parameter the matched-jitter protocol (c) adjusts.

    Attributes
    ----------
    name : str
        Parameter name.
    bounds : callable
        ``bounds(signal) -> (low, high)``; searched geometrically.
    others : callable
        ``others(signal) -> list of dicts``: the remaining parameter settings,
        each searched for the knob value that meets the target jitter.
    integer : bool
        The knob takes integer values (a window length).
    fallback : Knob or None
        Tried when this knob cannot reach the target jitter.
    """

    name: str
    bounds: Callable[[Signal], tuple[float, float]]
    others: Callable[[Signal], list[Params]] = lambda s: [{}]
    integer: bool = False
    fallback: Knob | None = None


@dataclass(frozen=True)
class Method:
    """One benchmark entry.

    Attributes
    ----------
    name : str
        Unique name, e.g. ``"one-euro"``.
    family : str
        ``"1euro"``, ``"kalman"``, ``"savgol"``, ``"butterworth"``, ``"spline"`` or
        ``"mlsstream"``.
    mode : str
        ``"causal"``, ``"fixed-lag"`` or ``"offline"``.
    run : callable
        ``run(signal, params) -> Run``.
    default : callable
        ``default(signal) -> params`` for protocol (a).
    grid : callable or None
        ``grid(signal) -> list of params`` for the oracle protocol (b).
    knob : Knob or None
        Protocol (c) (causal and fixed-lag methods).
    run_many : callable or None
        ``run_many(signal, list of params) -> list of Run``, a vectorised run.
    axes : callable or None
        ``axes(signal) -> {name: values}``: instead of a full grid, protocol (b)
        runs a coordinate search from the defaults, one parameter at a time in
        this order (for expensive methods).
    note : str
        How defaults are chosen and how gaps are treated (for the report).
    """

    name: str
    family: str
    mode: str
    run: Callable[[Signal, Mapping[str, Any]], Run]
    default: Callable[[Signal], Params]
    grid: Callable[[Signal], list[Params]] | None = None
    knob: Knob | None = None
    run_many: Callable[[Signal, Sequence[Mapping[str, Any]]], list[Run]] | None = None
    axes: Callable[[Signal], dict[str, list[Any]]] | None = None
    note: str = ""
    tags: frozenset[str] = field(default_factory=frozenset)

    def runs(self, signal: Signal, params: Sequence[Mapping[str, Any]]) -> list[Run]:
        """Run every parameter set (vectorised when the method can)."""
        if self.run_many is not None and len(params) > 1:
            return self.run_many(signal, params)
        return [self.run(signal, p) for p in params]


def lag_samples(signal: Signal, lag: float = FIXED_LAG) -> int:
    """A lag in seconds as whole samples at the signal's rate (at least 1)."""
    return max(1, round(lag * signal.rate))


def _windows(signal: Signal, lo_s: float, hi_s: float, count: int, minimum: int) -> list[int]:
    w = np.geomspace(max(minimum, lo_s * signal.rate), max(minimum + 1, hi_s * signal.rate), count)
    return sorted({max(minimum, round(v)) for v in w})


def _odd(values: Sequence[int]) -> list[int]:
    return sorted({v if v % 2 else v + 1 for v in values})


# ----------------------------------------------------------------- 1 euro

_BETAS = [0.0, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0]


def _one_euro_run(signal: Signal, p: Mapping[str, Any]) -> Run:
    out = peers.one_euro(
        signal.times,
        signal.points,
        mincutoff=p["mincutoff"],
        beta=p["beta"],
        dcutoff=p.get("dcutoff", 1.0),
    )
    return Run(out, dict(p))


def _one_euro_many(signal: Signal, ps: Sequence[Mapping[str, Any]]) -> list[Run]:
    mc = np.array([p["mincutoff"] for p in ps], dtype=float)
    be = np.array([p["beta"] for p in ps], dtype=float)
    dc = np.array([p.get("dcutoff", 1.0) for p in ps], dtype=float)
    out = peers.one_euro(signal.times, signal.points, mincutoff=mc, beta=be, dcutoff=dc)
    return [Run(out[i], dict(p)) for i, p in enumerate(ps)]


def one_euro_method() -> Method:
    """The 1 euro filter, per axis, reference behaviour; beta in 1/m."""
    return Method(
        name="one-euro",
        family="1euro",
        mode="causal",
        run=_one_euro_run,
        run_many=_one_euro_many,
        default=lambda s: {"mincutoff": 1.0, "beta": 0.0, "dcutoff": 1.0},
        grid=lambda s: [
            {"mincutoff": float(m), "beta": b, "dcutoff": 1.0}
            # up to 300 Hz: with spikes or at 1 kHz the best mincutoff is above 30 Hz
            for m in np.geomspace(0.05, 300.0, 19)
            for b in _BETAS
        ],
        knob=Knob(
            "mincutoff",
            bounds=lambda s: (0.005, 50.0),
            others=lambda s: [{"beta": b, "dcutoff": 1.0} for b in _BETAS],
        ),
        note="reference defaults mincutoff 1 Hz, beta 0, dcutoff 1 Hz; positions in metres; "
        "dropouts: sample not fed, output held",
    )


# ----------------------------------------------------------------- Kalman


def _kalman_runner(lag_s: float):
    def run(signal: Signal, p: Mapping[str, Any]) -> Run:
        lag = lag_samples(signal, lag_s) if lag_s else 0
        out = peers.kalman_cv(signal.times, signal.points, q=p["q"], sigma=p["sigma"], lag=lag)
        return Run(out, {**p, "lag_samples": lag} if lag else dict(p))

    def many(signal: Signal, ps: Sequence[Mapping[str, Any]]) -> list[Run]:
        groups: dict[float, list[int]] = {}
        for i, p in enumerate(ps):
            groups.setdefault(float(p["sigma"]), []).append(i)
        lag = lag_samples(signal, lag_s) if lag_s else 0
        runs: list[Run | None] = [None] * len(ps)
        for sigma, idx in groups.items():
            q = np.array([ps[i]["q"] for i in idx], dtype=float)
            out = peers.kalman_cv(signal.times, signal.points, q=q, sigma=sigma, lag=lag)
            for j, i in enumerate(idx):
                runs[i] = Run(out[j], {**ps[i], "lag_samples": lag} if lag else dict(ps[i]))
        return runs  # type: ignore[return-value]

    return run, many


def kalman_methods() -> list[Method]:
    """Constant-velocity Kalman, causal and fixed-lag 50 ms (RTS over a trailing window)."""
    out = []
    for name, mode, lag_s in (
        ("kalman-cv", "causal", 0.0),
        ("kalman-rts-50ms", "fixed-lag", FIXED_LAG),
    ):
        run, many = _kalman_runner(lag_s)
        out.append(
            Method(
                name=name,
                family="kalman",
                mode=mode,
                run=run,
                run_many=many,
                default=lambda s: {"q": 1.0, "sigma": s.sigma},
                # 1e-4: slow motion and the recordings want q well below 0.01 m^2/s^3
                grid=lambda s: [
                    {"q": float(q), "sigma": s.sigma} for q in np.geomspace(1e-4, 1e5, 28)
                ],
                knob=Knob("q", bounds=lambda s: (1e-5, 1e8), others=lambda s: [{"sigma": s.sigma}]),
                note="no library default: q = 1 m^2/s^3, R = (noise estimated from the input)^2; "
                "dropouts: prediction only" + ("; RTS over the trailing 50 ms" if lag_s else ""),
            )
        )
    return out


# ----------------------------------------------------------------- Savitzky-Golay


def _savgol_lagged_runner(lag_s: float):
    def run(signal: Signal, p: Mapping[str, Any]) -> Run:
        lag = lag_samples(signal, lag_s) if lag_s else 0
        filled = peers.fill_missing(signal.times, signal.points, causal=True)
        w = int(p["window"])
        out = peers.savgol_lagged(filled, window=w, order=int(p["order"]), lag=min(lag, w - 1))
        return Run(out, {**p, "lag_samples": lag} if lag else dict(p))

    return run


def savgol_methods() -> list[Method]:
    """Savitzky-Golay: causal (pos = W-1), fixed lag 50 ms (pos = W-1-L), centred."""
    causal = Method(
        name="sg-causal",
        family="savgol",
        mode="causal",
        run=_savgol_lagged_runner(0.0),
        default=lambda s: {"window": 11, "order": 2},
        grid=lambda s: [
            {"window": w, "order": o} for o in (1, 2, 3) for w in _windows(s, 0.03, 0.8, 14, o + 2)
        ],
        knob=Knob(
            "window",
            integer=True,
            bounds=lambda s: (4.0, max(8.0, 1.5 * s.rate)),
            others=lambda s: [{"order": o} for o in (1, 2, 3)],
        ),
        note="default W = 11, order 2 (mmhuman3d's savgol config); evaluated at the newest "
        "sample; assumes even sampling; dropouts: last value held before filtering",
    )

    def fl_grid(s: Signal) -> list[Params]:
        lag = lag_samples(s)
        return [
            {"window": w, "order": o}
            for o in (1, 2, 3)
            for w in _windows(s, 0.03, 0.8, 14, max(lag + 1, o + 2))
        ]

    fixed = Method(
        name="sg-fixed-lag-50ms",
        family="savgol",
        mode="fixed-lag",
        run=_savgol_lagged_runner(FIXED_LAG),
        default=lambda s: {"window": 2 * lag_samples(s) + 1, "order": 2},
        grid=fl_grid,
        knob=Knob(
            "window",
            integer=True,
            bounds=lambda s: (float(lag_samples(s) + 4), max(8.0, 1.5 * s.rate)),
            others=lambda s: [{"order": o} for o in (1, 2, 3)],
        ),
        note="default W = 2L+1 (centred on the lagged sample), order 2, L = 50 ms in samples; "
        "dropouts: last value held",
    )

    def centred_run(signal: Signal, p: Mapping[str, Any]) -> Run:
        filled = peers.fill_missing(signal.times, signal.points, causal=False)
        out = peers.savgol_centred(filled, window=int(p["window"]), order=int(p["order"]))
        return Run(out, dict(p))

    centred = Method(
        name="sg-centred",
        family="savgol",
        mode="offline",
        run=centred_run,
        default=lambda s: {"window": 11, "order": 2},
        grid=lambda s: [
            {"window": w, "order": o}
            for o in (2, 3, 4)
            for w in _odd(_windows(s, 0.04, 1.2, 14, o + 2))
        ],
        note="scipy savgol_filter mode='interp'; default W = 11, order 2; dropouts: linear "
        "interpolation first",
    )
    return [causal, fixed, centred]


# ----------------------------------------------------------------- Butterworth and spline


def _butter_run(signal: Signal, p: Mapping[str, Any]) -> Run:
    filled = peers.fill_missing(signal.times, signal.points, causal=False)
    if p.get("cutoff") == "residual":
        res = [peers.residual_cutoff(filled[:, a], rate=signal.rate) for a in range(3)]
        fc = [r.cutoff for r in res]
        out = peers.butterworth_zero_lag(filled, cutoff=fc, rate=signal.rate)
        return Run(
            out,
            {
                "cutoff_hz": [round(f, 2) for f in fc],
                "noise_mm": [round(r.noise_rms * 1e3, 3) for r in res],
            },
        )
    out = peers.butterworth_zero_lag(filled, cutoff=float(p["cutoff"]), rate=signal.rate)
    return Run(out, {"cutoff_hz": float(p["cutoff"])})


def _spline_run(signal: Signal, p: Mapping[str, Any]) -> Run:
    lam = p.get("lam")
    out = peers.gcv_spline(signal.times, signal.points, lam=lam)
    return Run(out, {"lam": "GCV per axis" if lam is None else float(lam)})


def offline_methods() -> list[Method]:
    """Zero-lag Butterworth (residual analysis and 6 Hz) and the GCV smoothing spline."""
    butter_grid = lambda s: [{"cutoff": float(f)} for f in np.geomspace(1.0, 0.35 * s.rate, 18)]
    return [
        Method(
            name="butter-residual",
            family="butterworth",
            mode="offline",
            run=_butter_run,
            default=lambda s: {"cutoff": "residual"},
            grid=butter_grid,
            note="2nd order, two passes (sosfiltfilt), designed at fc/0.802; fc per axis by "
            "Winter's residual analysis (line fitted at 12-24 % of the rate); dropouts: "
            "linear interpolation first",
        ),
        Method(
            name="butter-6hz",
            family="butterworth",
            mode="offline",
            run=_butter_run,
            default=lambda s: {"cutoff": 6.0},
            note="as butter-residual with the customary 6 Hz (its oracle is butter-residual's)",
        ),
        Method(
            name="gcv-spline",
            family="spline",
            mode="offline",
            run=_spline_run,
            default=lambda s: {"lam": None},
            # equivalent-kernel bandwidth h (s): lam = density * h^4 (Silverman 1984)
            grid=lambda s: [{"lam": float(s.rate * h**4)} for h in np.geomspace(0.004, 0.4, 16)],
            note="make_smoothing_spline per axis, lambda by GCV (lam not given); dropouts left out "
            "of the fit",
        ),
    ]


# ----------------------------------------------------------------- mlsstream

#: Oracle values for smooth_timed keyword parameters, by name, searched one parameter at a
#: time (coordinate search from the automatic defaults).  Unknown keywords keep their
#: defaults.  Values are functions of the signal (and of the quick flag).
MLS_AXES: dict[str, Callable[[Signal, bool], list[Any]]] = {
    "smoothness": lambda s, q: [0.5, 2.0] if q else [0.25, 0.5, 2.0, 4.0],
    "time_scale": lambda s, q: [0.025, 0.1],
    # multiples of the automatic bandwidth 3 sqrt(3) sigma
    "bandwidth": lambda s, q: (
        [] if q else [float(k * 3 * np.sqrt(3) * s.sigma) for k in (0.5, 2.0)]
    ),
}
#: Protocol (c) knob per keyword (first present wins): bounds and whether integer.
MLS_KNOBS: dict[str, tuple[Callable[[Signal], tuple[float, float]], bool]] = {
    "smoothness": (lambda s: (1e-3, 100.0), False),
    "time_scale": (lambda s: (0.003, 1.0), False),
    "bandwidth": (lambda s: (0.5 * s.sigma, 200.0 * s.sigma), False),
}
_RESERVED = {"times", "points", "mode", "lag", "trackers", "config"}


def _json_safe(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value if isinstance(value, int | float | str | bool | type(None)) else repr(value)


def _keyword_names(fn: Callable[..., Any], reserved=_RESERVED) -> list[str]:
    """Keyword parameters of ``fn``; with ``**params`` also the fields of its module's
    ``SmootherConfig`` dataclass (how smooth_timed takes its parameters)."""
    sig = inspect.signature(fn)
    names = [
        n
        for n, p in sig.parameters.items()
        if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
        and p.default is not inspect.Parameter.empty
    ]
    if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        module = importlib.import_module(fn.__module__)
        config = getattr(module, "SmootherConfig", None)
        if config is not None and dataclasses.is_dataclass(config):
            names += [f.name for f in dataclasses.fields(config)]
    return [n for n in dict.fromkeys(names) if n not in reserved]


def mlsstream_methods(
    smooth_timed: Callable[..., Any] | None = None, *, quick: bool = False
) -> list[Method]:
    """``mls-offline``, ``mls-fixed-lag-50ms`` and ``mls-causal`` when smooth_timed exists.

    Parameters
    ----------
    smooth_timed : callable, optional
        Defaults to ``mlsstream.offline.smooth_timed``; when that does not
        import, no entries are returned.
    quick : bool
        Fewer oracle values (the ``--quick`` run).
    """
    if smooth_timed is None:
        try:
            smooth_timed = importlib.import_module("mlsstream.offline").smooth_timed
        except (ImportError, AttributeError):
            return []
    names = _keyword_names(smooth_timed)
    tunable = [n for n in MLS_AXES if n in names]
    knob_names = [n for n in MLS_KNOBS if n in names]
    has_lag = "lag" in _keyword_names(smooth_timed, reserved=())
    one_thread = "workers" in _keyword_names(smooth_timed, reserved=())

    def make(mode: str, lag_s: float | None) -> Method:
        def run(signal: Signal, p: Mapping[str, Any]) -> Run:
            kwargs = dict(p)
            if lag_s is not None and has_lag:
                kwargs["lag"] = lag_s
            if one_thread:  # the peers run in one thread: a cost per sample like theirs
                kwargs.setdefault("workers", 1)
            res = smooth_timed(signal.times, signal.points, mode=mode, **kwargs)
            used = _json_safe(dict(getattr(res, "params", {}) or {}))
            return Run(np.asarray(res.points, dtype=np.float64)[:, :3], used or dict(p))

        def axes(signal: Signal) -> dict[str, list[Any]]:
            return {n: MLS_AXES[n](signal, quick) for n in tunable}

        knob = None
        if mode != "offline":
            for name in reversed(knob_names):  # first name tried first, the others as fallbacks
                bounds, integer = MLS_KNOBS[name]
                knob = Knob(name, bounds=bounds, integer=integer, fallback=knob)
        suffix = {"offline": "offline", "fixed-lag": "fixed-lag-50ms", "causal": "causal"}[mode]
        return Method(
            name=f"mls-{suffix}",
            family="mlsstream",
            mode=mode,
            run=run,
            default=lambda s: {},
            axes=axes if tunable else None,
            knob=knob,
            note=f"mlsstream.offline.smooth_timed(mode={mode!r}"
            + (f", lag={lag_s:g}" if lag_s is not None else "")
            + "), automatic parameters in (a); (b) searches "
            + (", ".join(tunable) or "nothing")
            + " one at a time"
            + (f"; (c) tunes {' then '.join(knob_names)}" if knob else ""),
        )

    return [make("offline", None), make("fixed-lag", FIXED_LAG), make("causal", 0.0)]


def registry(*, include_mlsstream: bool = True, quick: bool = False) -> list[Method]:
    """Every method of the benchmark, mlsstream first when available."""
    methods = mlsstream_methods(quick=quick) if include_mlsstream else []
    return [*methods, one_euro_method(), *kalman_methods(), *savgol_methods(), *offline_methods()]
