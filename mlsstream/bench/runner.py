"""Run the benchmark: every method on every case under protocols (a), (b) and (c).

(a) default or automatic parameters; (b) oracle grid search for the lowest
moving RMSE against the truth; (c) for causal and fixed-lag methods, the 1
euro paper's protocol: each method's knob is tuned, for every setting of its
other parameters, to the same still-segment jitter (``jitter_ratio`` times
the input's, on the first still segment), and among the settings that meet
it the one with the lowest moving RMSE is kept; the least |lag| any matched
setting reaches is recorded too (``Row.lag_min``).  peers.md 3.1 keeps the
least-lag setting, but the best-shift lag of a high-order causal
Savitzky-Golay fit can be near zero while its RMSE is five times worse
(overshoot), so lag alone picks degenerate settings.

Besides the per-case metrics, two probes run per method: one 5 cm spike on
the spike-probe case (leakage, at (a) and (b) parameters, against the clean
input and against the input with that sample missing) and the cost per
sample of a single run.  Per case, the linear floors of
:mod:`mlsstream.bench.bounds` (fixed lag and centred) and, on synthetic cases with
dropouts, the error of the noise-free truth extrapolated over them go into
:attr:`BenchResult.residuals`.  The corner cases also run again at other seeds
(:func:`mlsstream.bench.cases.corner_seed_cases`), every method at its protocol (a)
parameters only (an oracle search per seed would multiply the run's time), so that
the corner error is judged on more than one draw of a few corners.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mlsstream import metrics
from mlsstream.bench.bounds import (
    EXTRAPOLATIONS,
    SUPPORT,
    extrapolated_truth,
    floor_rows,
    linear_floor,
)
from mlsstream.bench.cases import Case, build_cases, corner_seed_cases, spike_probe
from mlsstream.bench.methods import FIXED_LAG, Method, Params, Signal, lag_samples, registry

#: Target jitter of protocol (c), as a fraction of the input's jitter (peers.md 3.1).
JITTER_RATIO = 0.3
#: Tolerance on the matched jitter (peers.md 3.1: +-5 %).
JITTER_TOLERANCE = 0.05
#: Name prefix of the case used for the single-spike leakage probe.
SPIKE_PROBE_CASE = "reach-120hz-2mm"


@dataclass
class Row:
    """Metrics of one method on one case under one protocol (SI units; nan = not applicable)."""

    case: str
    method: str
    mode: str
    protocol: str
    params: Params
    rmse: float = math.nan
    rmse_all: float = math.nan
    jitter: float = math.nan
    jitter_ratio: float = math.nan
    jitter_first_ratio: float = math.nan
    lag: float = math.nan
    lag_min: float = math.nan
    accel: float = math.nan
    tangential: float = math.nan
    normal: float = math.nan
    order: float = math.nan
    gap_rmse: float = math.nan
    recovery: float = math.nan
    corner: float = math.nan
    corner_angle: float = math.nan
    spike_rmse: float = math.nan
    seconds_per_sample: float = math.nan
    matched: bool | None = None
    leak: float = math.nan
    leak_neighbours: float = math.nan
    #: The spike probe's shift at the neighbours against the same input with the
    #: spiked sample missing instead: what the spike moves beyond the loss of one sample.
    leak_beyond_loss: float = math.nan
    finite: bool = True
    nan_fraction: float = 0.0
    nan_in_input_rows: float = 0.0
    gap_bridged: float = math.nan


@dataclass
class BenchResult:
    """Everything a report needs."""

    cases: list[Case]
    methods: list[Method]
    rows: list[Row]
    settings: dict[str, Any]
    residuals: dict[str, Any] = field(default_factory=dict)
    elapsed: float = 0.0
    errors: list[str] = field(default_factory=list)
    #: Protocol (a) outputs by (case, method), for plots.
    outputs: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    #: Protocol (a) rows of the corner cases' repeats at other seeds (case names
    #: ``"<case> seed <k>"``, not in :attr:`cases`).
    corner_rows: list[Row] = field(default_factory=list)

    def select(
        self, *, protocol: str | None = None, case: str | None = None, method: str | None = None
    ) -> list[Row]:
        """Rows filtered by protocol, case and method name."""
        return [
            r
            for r in self.rows
            if (protocol is None or r.protocol == protocol)
            and (case is None or r.case == case)
            and (method is None or r.method == method)
        ]


def _moving(case: Case, output: np.ndarray) -> np.ndarray:
    """Moving samples with input present, no spike, and a finite output."""
    return case.scored & np.all(np.isfinite(output), axis=1)


def evaluate(case: Case, output: np.ndarray, row: Row) -> Row:
    """Fill ``row`` with every metric of ``output`` on ``case``.

    Output rows that are not finite (e.g. left missing in a gap) are counted
    in ``nan_fraction`` and left out of the other metrics.
    """
    t, p, y = case.times, case.truth, output
    fin = np.all(np.isfinite(y), axis=1)
    row.finite = bool(fin.all())
    row.nan_fraction = float(np.mean(~fin))
    row.nan_in_input_rows = float(np.mean(~fin[case.valid])) if case.valid.any() else 0.0
    valid = case.valid & ~case.spike_mask & fin
    moving = case.moving & valid
    row.rmse = metrics.rmse(y, p, moving)
    row.rmse_all = metrics.rmse(y, p, np.ones(case.n, bool))
    if case.still.sum() >= 10:
        row.jitter = metrics.jitter(y, case.still)
        j_in = metrics.jitter(case.noisy, case.still)
        row.jitter_ratio = row.jitter / j_in if j_in > 0 else math.nan
        first = case.still_first
        j_first = metrics.jitter(case.noisy, first)
        row.jitter_first_ratio = metrics.jitter(y, first) / j_first if j_first > 0 else math.nan
    row.lag = metrics.lag(y, p, t, moving, max_shift=max(5, round(0.3 * case.rate)))
    row.accel = metrics.accel_error(y, p, valid)
    row.tangential, row.normal = metrics.track_split(y, p, t, moving)
    row.order = metrics.order_violations(
        y, p, case.moving, eps=0.1 * case.sigma, search=max(3, round(0.1 * case.rate))
    )
    if case.gap.any():
        row.gap_bridged = float(np.mean(fin[case.gap]))
        row.gap_rmse = metrics.gap_rmse(y, p, case.gap & fin)
        row.recovery = metrics.recovery_time(y, p, t, case.gap, threshold=2 * case.sigma)
    if len(case.corners):
        k = max(2, round(0.05 * case.rate))
        row.corner, row.corner_angle = metrics.corner_error(y, p, case.corners, half_width=k)
    if len(case.spikes):
        near = np.zeros(case.n, bool)
        k = max(1, round(0.05 * case.rate))
        for s in case.spikes:
            near[max(0, s - k) : s + k + 1] = True
        row.spike_rmse = metrics.rmse(y, p, near)
    return row


class RunCache:
    """Single runs of one method on one signal, timed, each parameter set run once."""

    def __init__(self, method: Method, signal: Signal, clock: Callable[[], float]):
        self.method, self.signal, self.clock = method, signal, clock
        self._runs: dict[str, tuple[Any, float]] = {}
        #: Oracle trials that raised (reported in the run's errors).
        self.failures: list[str] = []

    def get(self, params: Params) -> tuple[Any, float]:
        """``(Run, seconds per sample)`` for ``params``."""
        key = repr(sorted(params.items()))
        if key not in self._runs:
            start = self.clock()
            run = self.method.run(self.signal, params)
            self._runs[key] = (run, (self.clock() - start) / len(self.signal.times))
        return self._runs[key]

    def many(self, params: Sequence[Params]) -> list[Any]:
        """Runs for several parameter sets: vectorised when the method can, else cached."""
        if self.method.run_many is not None and len(params) > 1:
            return self.method.run_many(self.signal, params)
        return [self.get(p)[0] for p in params]


def _best(case: Case, runs, key: Callable[[Row], float]) -> tuple[int, Row]:
    best_i, best_row = -1, None
    for i, run in enumerate(runs):
        row = Row(case.name, "", "", "", run.params)
        row.rmse = metrics.rmse(run.points, case.truth, _moving(case, run.points))
        if not np.isfinite(row.rmse):
            continue
        if best_row is None or key(row) < key(best_row):
            best_i, best_row = i, row
    return best_i, best_row  # type: ignore[return-value]


def _coordinate_search(
    method: Method, case: Case, signal: Signal, cache: RunCache
) -> Params | None:
    """Protocol (b) for expensive methods: one parameter at a time from the defaults."""
    assert method.axes is not None
    best = dict(method.default(signal))
    _, row = _best(case, [cache.get(best)[0]], key=lambda r: r.rmse)
    best_rmse = row.rmse if row is not None else math.inf
    for name, values in method.axes(signal).items():
        for v in values:
            trial = {**best, name: v}
            try:
                run = cache.get(trial)[0]
            except Exception as err:  # noqa: BLE001 - a failing trial is reported, not fatal
                cache.failures.append(
                    f"{method.name} on {case.name} with {trial}: {type(err).__name__}: {err}"
                )
                continue
            _, row = _best(case, [run], key=lambda r: r.rmse)
            if row is not None and row.rmse < best_rmse:
                best, best_rmse = trial, row.rmse
    return best if math.isfinite(best_rmse) else None


def oracle(
    method: Method, case: Case, signal: Signal, cache: RunCache | None = None
) -> Params | None:
    """Protocol (b): the grid point with the lowest moving RMSE against the truth."""
    cache = RunCache(method, signal, time.perf_counter) if cache is None else cache
    if method.axes is not None:
        return _coordinate_search(method, case, signal, cache)
    if method.grid is None:
        return None
    grid = method.grid(signal)
    chunk = 64
    best_i, best_rmse, best_p = -1, math.inf, None
    for lo in range(0, len(grid), chunk):
        part = grid[lo : lo + chunk]
        i, row = _best(case, cache.many(part), key=lambda r: r.rmse)
        if row is not None and row.rmse < best_rmse:
            best_i, best_rmse, best_p = lo + i, row.rmse, part[i]
    return None if best_i < 0 else dict(best_p)


def match_jitter(
    method: Method,
    case: Case,
    signal: Signal,
    target: float,
    *,
    iterations: int = 12,
    cache: RunCache | None = None,
) -> tuple[Params, bool, float] | None:
    """Protocol (c) with the method's knob, then its fallbacks until one meets the target.

    See :func:`_match_knob`; returns the first matched result, else the first result.
    """
    knob = method.knob
    first = None
    while knob is not None:
        got = _match_knob(method, knob, case, signal, target, iterations=iterations, cache=cache)
        if got is not None and got[1]:
            return got
        first = got if first is None else first
        knob = knob.fallback
    return first


def _match_knob(
    method: Method,
    knob,
    case: Case,
    signal: Signal,
    target: float,
    *,
    iterations: int,
    cache: RunCache | None,
) -> tuple[Params, bool, float] | None:
    """Protocol (c): knob tuned to ``target`` jitter per other-setting.

    Returns ``(params, matched, lag_min)``: among the settings within
    :data:`JITTER_TOLERANCE` of the target, the one with the lowest moving
    RMSE, and the least |lag| (s) among them; ``matched`` is False when no
    setting came within the tolerance (the closest is returned).
    """
    still = case.still_first
    if still.sum() < 10:
        return None
    others = knob.others(signal)
    lo_b, hi_b = knob.bounds(signal)
    # Causal and fixed-lag outputs on the first still segment depend only on the samples
    # up to its end plus the lag, so the bisection runs on that prefix.
    end = int(np.nonzero(still)[0][-1]) + 1 + lag_samples(signal) + 2
    prefix = Signal(signal.times[:end], signal.points[:end], signal.rate, signal.sigma)
    still_prefix = still[:end]

    def value(v: float) -> float:
        return float(round(v)) if knob.integer else float(v)

    def jitters(values: Sequence[float]) -> list[float]:
        ps = [{**o, knob.name: _cast(v, knob.integer)} for o, v in zip(others, values, strict=True)]
        runs = method.runs(prefix, ps)
        return [metrics.jitter(r.points, still_prefix) for r in runs]

    lo = np.full(len(others), math.log(lo_b))
    hi = np.full(len(others), math.log(hi_b))
    j_lo = np.array(jitters([value(math.exp(v)) for v in lo]))
    j_hi = np.array(jitters([value(math.exp(v)) for v in hi]))
    increasing = j_hi >= j_lo
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        vals = [value(math.exp(v)) for v in mid]
        j = np.array(jitters(vals))
        above = j > target
        go_down = above == increasing  # knob must decrease
        hi = np.where(go_down, mid, hi)
        lo = np.where(go_down, lo, mid)
        if knob.integer and np.all(np.exp(hi) - np.exp(lo) < 1.0):
            break
        if np.all(np.abs(j / target - 1.0) < 0.02):
            lo = hi = mid
            break
    finals = []
    for i, other in enumerate(others):
        opts = sorted({value(math.exp(lo[i])), value(math.exp(hi[i]))})
        finals += [{**other, knob.name: _cast(v, knob.integer)} for v in opts]
    cache = RunCache(method, signal, time.perf_counter) if cache is None else cache
    runs = cache.many(finals)
    scored = []
    for p, run in zip(finals, runs, strict=True):
        moving = _moving(case, run.points)
        j = metrics.jitter(run.points, still)
        if not np.isfinite(j):
            continue
        lag = metrics.lag(
            run.points, case.truth, case.times, moving, max_shift=max(5, round(0.3 * case.rate))
        )
        err = abs(j / target - 1.0)
        rmse = metrics.rmse(run.points, case.truth, moving)
        scored.append((err <= JITTER_TOLERANCE, err, abs(lag), rmse, p))
    if not scored:
        return None
    matched = [s for s in scored if s[0] and np.isfinite(s[3])]
    if matched:
        best = min(matched, key=lambda s: s[3])
        return dict(best[4]), True, min(s[2] for s in matched)
    best = min(scored, key=lambda s: s[1])
    return dict(best[4]), False, best[2]


def _cast(v: float, integer: bool) -> float | int:
    return round(v) if integer else float(v)


_WARMED: set[str] = set()


def warm_up(methods: Sequence[Method]) -> None:
    """Run each method once on a short signal, so that one-off costs (a compiled
    kernel's load or compilation) are not timed as per-sample cost."""
    t = np.arange(60) / 120.0
    pts = np.column_stack([0.1 * np.sin(3 * t), 0.1 * np.cos(3 * t), t])
    pts = pts + np.random.default_rng(0).normal(0, 0.001, pts.shape)
    signal = Signal.from_input(t, pts)
    for m in methods:
        if m.name in _WARMED:
            continue
        with contextlib.suppress(Exception):  # the real run reports any error
            m.run(signal, m.default(signal))
        _WARMED.add(m.name)


def _run_case(
    case: Case,
    methods: list[Method],
    jitter_ratio: float,
    clock,
    probe: bool,
    say: Callable[[str], None],
):
    """Every method on one case: (rows, outputs, residual info, errors)."""
    warm_up(methods)
    rows: list[Row] = []
    errors: list[str] = []
    outputs: dict[tuple[str, str], np.ndarray] = {}
    signal = Signal.from_input(case.times, case.noisy)
    info: dict[str, Any] = {"sigma_estimated": signal.sigma, "rate": signal.rate}
    first = case.still_first
    # Protocol (c) needs a truly stationary input: only the synthetic holds are; the
    # "still" runs found in recordings are slow drift (under 1 cm/s), not stillness.
    stationary = case.kind == "synthetic" and first.sum() >= 10
    j_in = metrics.jitter(case.noisy, first) if stationary else math.nan
    target = jitter_ratio * j_in
    rows.append(evaluate(case, peers_fill(case), Row(case.name, "raw input", "-", "a", {})))
    for method in methods:
        say(f"{case.name}: {method.name}")
        try:
            rows += _run_method(
                method, case, signal, target, clock, probe=probe, outputs=outputs, errors=errors
            )
        except Exception as err:  # noqa: BLE001 - one failing method must not stop the run
            errors.append(f"{method.name} on {case.name}: {type(err).__name__}: {err}")
    info["linear_floor"] = floors(case, outputs)
    if case.kind == "synthetic" and case.gap.any():  # a noise-free truth to extrapolate
        info["extrapolated_truth"] = {
            name: metrics.gap_rmse(extrapolated_truth(case, order), case.truth, case.gap)
            for name, order in EXTRAPOLATIONS
        }
    return rows, outputs, info, errors


#: The mlsstream entry each linear floor is compared with, and the floor's look-ahead, s.
FLOOR_MODES = {"fixed-lag": ("mls-fixed-lag-50ms", FIXED_LAG), "offline": ("mls-offline", SUPPORT)}


def floors(case: Case, outputs: dict[tuple[str, str], np.ndarray]) -> dict[str, dict[str, float]]:
    """Per mode of :data:`FLOOR_MODES`: the case's linear floor (``"rmse"``, metres),
    the share of the bench's RMSE samples it is measured on (``"share"``), and the
    mlsstream entry's protocol (a) RMSE on those same samples (``"mls"``, metres)."""
    everything = int(np.count_nonzero(case.scored))
    out = {}
    for mode, (name, ahead) in FLOOR_MODES.items():
        rows = floor_rows(case, ahead)
        y = outputs.get((case.name, name))
        mine = math.nan if y is None else metrics.rmse(y, case.truth, rows & _moving(case, y))
        out[mode] = {
            "rmse": linear_floor(case, ahead),
            "share": np.count_nonzero(rows) / everything if everything else math.nan,
            "mls": mine,
        }
    return out


def _worker(case: Case, quick: bool, jitter_ratio: float, probe: bool):
    """Process-pool entry: rebuild the registry here (methods hold closures)."""
    return _run_case(
        case, registry(quick=quick), jitter_ratio, time.perf_counter, probe, lambda msg: None
    )


def _default_rows(case: Case, methods: Sequence[Method]) -> tuple[list[Row], list[str]]:
    """Every method on one case at its protocol (a) parameters: (rows, errors)."""
    warm_up(methods)
    signal = Signal.from_input(case.times, case.noisy)
    rows: list[Row] = []
    errors: list[str] = []
    for method in methods:
        try:
            run = method.run(signal, method.default(signal))
        except Exception as err:  # noqa: BLE001 - one failing method must not stop the run
            errors.append(f"{method.name} on {case.name}: {type(err).__name__}: {err}")
            continue
        row = Row(case.name, method.name, method.mode, "a", run.params)
        rows.append(evaluate(case, run.points, row))
    return rows, errors


def _default_worker(case: Case, quick: bool) -> tuple[list[Row], list[str]]:
    """Process-pool entry of :func:`_default_rows`."""
    return _default_rows(case, registry(quick=quick))


def run_benchmark(
    *,
    quick: bool = False,
    cases: list[Case] | None = None,
    methods: list[Method] | None = None,
    jitter_ratio: float = JITTER_RATIO,
    clock: Callable[[], float] = time.perf_counter,
    progress: Callable[[str], None] | None = None,
    real: bool = True,
    jobs: int = 1,
    corner_seeds: bool | None = None,
) -> BenchResult:
    """Run all protocols; returns the rows (see :class:`Row`) and settings used.

    ``jobs > 1`` runs cases in that many worker processes; it applies only
    with the default registry (``methods=None``) and the default clock.
    Costs per sample are then measured with the workers running side by side.
    ``corner_seeds``: also run the corner cases of the run at other seeds
    (:attr:`BenchResult.corner_rows`); by default only when ``cases`` is not given.
    """
    start = clock()
    if corner_seeds is None:
        corner_seeds = cases is None
    cases = build_cases(quick, real=real) if cases is None else cases
    repeats = corner_seed_cases(cases, quick) if corner_seeds else []
    parallel = jobs > 1 and methods is None and clock is time.perf_counter and len(cases) > 1
    methods = registry(quick=quick) if methods is None else methods
    rows: list[Row] = []
    errors: list[str] = []
    residuals: dict[str, Any] = {}
    outputs: dict[tuple[str, str], np.ndarray] = {}
    say = progress or (lambda msg: None)
    probe_case = next((c for c in cases if c.name == SPIKE_PROBE_CASE), cases[0])
    if parallel:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = [pool.submit(_worker, c, quick, jitter_ratio, c is probe_case) for c in cases]
            extra = [pool.submit(_default_worker, c, quick) for c in repeats]
            results = []
            for case, fut in zip(cases, futures, strict=True):
                results.append(fut.result())
                say(f"{case.name}: done")
            repeated = [fut.result() for fut in extra]
    else:
        results = [_run_case(c, methods, jitter_ratio, clock, c is probe_case, say) for c in cases]
        repeated = []
        for c in repeats:
            say(f"{c.name}: every method at (a)")
            repeated.append(_default_rows(c, methods))
    for case, (r, o, info, e) in zip(cases, results, strict=True):
        rows += r
        outputs.update(o)
        residuals[case.name] = info
        errors += e
    corner_rows: list[Row] = []
    for r, e in repeated:
        corner_rows += r
        errors += e
    settings = {
        "quick": quick,
        "jitter_ratio": jitter_ratio,
        "jobs": jobs if parallel else 1,
        "jitter_tolerance": JITTER_TOLERANCE,
        "spike_probe_case": probe_case.name,
        "corner_seed_cases": [c.name for c in repeats],
    }
    return BenchResult(
        cases, methods, rows, settings, residuals, clock() - start, errors, outputs, corner_rows
    )


def peers_fill(case: Case) -> np.ndarray:
    """Raw input with dropouts held (the 'do nothing' baseline's output)."""
    from mlsstream.peers import fill_missing

    return fill_missing(case.times, case.noisy, causal=True)


def _run_method(
    method: Method,
    case: Case,
    signal: Signal,
    target: float,
    clock,
    *,
    probe: bool,
    outputs: dict,
    errors: list[str] | None = None,
) -> list[Row]:
    out: list[Row] = []
    plans: list[tuple[str, Params, bool | None]] = [("a", method.default(signal), None)]
    lag_min = math.nan
    cache = RunCache(method, signal, clock)
    try:
        best = oracle(method, case, signal, cache)
    finally:
        if errors is not None:
            errors += cache.failures
    if best is not None:
        plans.append(("b", best, None))
    if method.mode != "offline" and np.isfinite(target):
        try:
            matched = match_jitter(method, case, signal, target, cache=cache)
        except Exception as err:  # noqa: BLE001 - keep the (a) and (b) rows
            matched = None
            if errors is not None:
                errors.append(
                    f"{method.name} on {case.name}, protocol (c): {type(err).__name__}: {err}"
                )
        if matched is not None:
            plans.append(("c", matched[0], matched[1]))
            lag_min = matched[2]
    for protocol, params, ok in plans:
        run, cost = cache.get(params)
        row = evaluate(
            case,
            run.points,
            Row(case.name, method.name, method.mode, protocol, run.params, matched=ok),
        )
        row.seconds_per_sample = cost
        if protocol == "c":
            row.lag_min = lag_min
        if protocol == "a":
            outputs[(case.name, method.name)] = run.points
        if probe and protocol in ("a", "b"):
            spiked, idx = spike_probe(case)
            srun = method.run(Signal(case.times, spiked, signal.rate, signal.sigma), params)
            row.leak = metrics.leakage(srun.points, run.points)
            row.leak_neighbours = metrics.leakage(srun.points, run.points, exclude=idx)
            lost = case.noisy.copy()
            lost[idx] = np.nan
            lrun = method.run(Signal(case.times, lost, signal.rate, signal.sigma), params)
            row.leak_beyond_loss = metrics.leakage(srun.points, lrun.points, exclude=idx)
        out.append(row)
    return out
