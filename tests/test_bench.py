"""The benchmark: cases, registry, protocols and the report (complete, every number finite)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from mlsstream import metrics
from mlsstream.bench import bounds, cases, methods, report, runner
from mlsstream.local import CORNER_SPANS

NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w.])")


def check_report_complete(text: str, case_names, method_names) -> None:
    for section in (
        "## Run",
        "## Methods",
        "## Cases",
        "## Summary: moving RMSE",
        "### Protocol (a)",
        "### Protocol (b)",
        "### Protocol (c)",
        "## Targets (issue 5)",
        "## Where mlsstream is behind a peer",
        "## Full results per case",
        "Machine:",
        "Command:",
        "Date:",
    ):
        assert section in text, section
    for name in case_names:
        assert name in text, name
    for name in method_names:
        assert f"| {name} |" in text, name
    assert not re.search(r"\b(nan|inf|infinity|None)\b", text, re.IGNORECASE)
    width = None
    for line in text.splitlines():  # every Markdown table row has its header's width
        if line.startswith("|"):
            cells = line.count("|") - 1
            width = cells if width is None else width
            assert cells == width, line
        else:
            width = None
    numbers = NUMBER.findall(text)
    assert len(numbers) > 200
    assert all(math.isfinite(float(x)) for x in numbers)


# ----------------------------------------------------------------- cases


def test_synthetic_cases_have_consistent_masks_and_impairments():
    for spec in cases.synthetic_specs(quick=False):
        c = cases.make_synthetic(spec)
        assert np.all(np.diff(c.times) > 0)
        assert c.truth.shape == c.noisy.shape == (c.n, 3)
        assert np.all(np.isfinite(c.truth))
        assert not np.any(c.still & c.moving)
        assert c.still_first.sum() >= 0.25 * c.rate  # a quarter second of stillness at least
        v = np.linalg.norm(np.gradient(c.truth, c.times, axis=0), axis=1)
        assert np.all(v[c.still] < 1e-9)
        assert np.all(np.isnan(c.noisy[c.gap]))
        assert np.all(np.isfinite(c.noisy[~c.gap]))
        assert c.sigma in (spec.sigma,)
        if spec.time_jitter:
            steps = np.diff(c.times) * spec.rate
            assert steps.min() > 0.55
            assert steps.max() < 1.45
            assert steps.std() > 0.1


def test_polygon_corners_are_where_the_true_path_turns():
    c = cases.make_synthetic(cases.SyntheticSpec("polygon", 120, 0.002, speed=0.4))
    assert len(c.corners) >= 5
    d = np.diff(c.truth, axis=0)
    for k in c.corners:
        u, w = d[k - 3], d[k + 3]
        angle = np.degrees(np.arccos(np.dot(u, w) / np.linalg.norm(u) / np.linalg.norm(w)))
        assert angle > 30.0
    straight = [
        k + 12 for k in c.corners if k + 15 < c.n and all(abs(k + 12 - j) > 6 for j in c.corners)
    ]
    u, w = d[straight[0] - 3], d[straight[0] + 3]
    assert np.dot(u, w) / np.linalg.norm(u) / np.linalg.norm(w) > 0.9999


def test_dropouts_last_100ms_and_spike_probe_adds_one_5cm_spike():
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, dropouts=5))
    runs = metrics._runs(c.gap)
    assert len(runs) == 5
    assert all(b - a == 12 for a, b in runs)
    spiked, idx = cases.spike_probe(c)
    diff = np.linalg.norm(np.nan_to_num(spiked - c.noisy), axis=1)
    assert diff[idx] == pytest.approx(0.05)
    assert np.count_nonzero(diff) == 1
    assert c.moving[idx]
    assert not c.gap[idx]


def test_real_cases_from_shared_data(shared_data):
    root = shared_data("tum_rgbd").parent
    got = {c.name: c for c in cases.real_cases(quick=False, data_dir=root)}
    tum = got["tum-fr1xyz-100hz-1mm"]
    assert tum.rate == 100.0
    assert tum.n > 1000
    assert np.all(np.diff(tum.times) > 0)
    if (root / "ktk_optitrack").is_dir():
        pytest.importorskip("ezc3d")
        sprint = got["optitrack-sprint-120hz-0.5mm-realgaps"]
        assert 0.01 < sprint.gap.mean() < 0.4
        assert np.all(np.isfinite(sprint.truth))  # the truth is known inside the gaps
    if (root / "questset").is_dir():
        quest = got["quest-head-60hz-1mm"]
        steps = np.diff(quest.times)
        assert steps.max() / steps.min() > 1.3  # real irregular timing


# ----------------------------------------------------------------- registry and protocols


def test_noise_estimate_recovers_sigma(rng):
    t = np.arange(2000) / 120.0
    clean = np.column_stack([0.2 * np.sin(t), 0.1 * np.cos(2 * t), 0 * t])
    est = methods.estimate_noise(clean + rng.normal(0, 0.002, clean.shape))
    assert est == pytest.approx(0.002, rel=0.08)


def test_oracle_finds_the_grid_minimum():
    c = cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, duration=5.0))
    signal = methods.Signal.from_input(c.times, c.noisy)
    kalman = next(m for m in methods.kalman_methods() if m.name == "kalman-cv")
    best = runner.oracle(kalman, c, signal)
    errs = {
        p["q"]: metrics.rmse(kalman.run(signal, p).points, c.truth, c.moving)
        for p in kalman.grid(signal)
    }
    assert best["q"] == min(errs, key=errs.get)


@pytest.mark.parametrize("name", ["kalman-cv", "kalman-rts-50ms"])
def test_kalman_oracle_grid_holds_the_optimum_of_a_slow_motion(name):
    # A slow helix wants a process noise q below 0.01 m^2/s^3 (recordings too: the
    # OptiTrack marker's causal optimum is near 2e-4); a grid starting at 0.01 put the
    # oracle on its edge, 5 % above the filter's real best on this case.
    c = cases.make_synthetic(cases.SyntheticSpec("helix", 120, 0.001, speed=0.3))
    signal = methods.Signal.from_input(c.times, c.noisy)
    kalman = next(m for m in methods.kalman_methods() if m.name == name)
    grid = sorted(p["q"] for p in kalman.grid(signal))
    best = runner.oracle(kalman, c, signal)
    assert grid[0] < best["q"] < grid[-1]
    dense = [{"q": float(q), "sigma": signal.sigma} for q in np.geomspace(1e-7, 1e7, 141)]
    floor = min(
        metrics.rmse(r.points, c.truth, runner._moving(c, r.points))
        for r in kalman.runs(signal, dense)
    )
    got = kalman.run(signal, best).points
    assert metrics.rmse(got, c.truth, runner._moving(c, got)) <= 1.01 * floor


def test_one_euro_oracle_grid_holds_the_optimum_mincutoff():
    # With spikes the 1 euro filter's best is a high mincutoff (about 170 Hz): a grid
    # ending at 30 Hz left the oracle on its edge, 5 % above the filter's best here.
    c = cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, spikes=8))
    signal = methods.Signal.from_input(c.times, c.noisy)
    euro = methods.one_euro_method()
    cutoffs = sorted({p["mincutoff"] for p in euro.grid(signal)})
    best = runner.oracle(euro, c, signal)
    assert cutoffs[0] < best["mincutoff"] < cutoffs[-1]
    mc, be = np.meshgrid(np.geomspace(0.01, 3000.0, 60), [0.0, *np.geomspace(0.1, 1e5, 25)])
    dense = [{"mincutoff": float(m), "beta": float(b)} for m, b in zip(mc.flat, be.flat, strict=True)]
    floor = min(
        metrics.rmse(r.points, c.truth, runner._moving(c, r.points))
        for r in euro.runs(signal, dense)
    )
    got = euro.run(signal, best).points
    assert metrics.rmse(got, c.truth, runner._moving(c, got)) <= 1.01 * floor


@pytest.mark.parametrize("name", ["one-euro", "kalman-cv", "sg-causal"])
def test_matched_jitter_meets_the_target(name):
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, duration=5.0))
    signal = methods.Signal.from_input(c.times, c.noisy)
    method = next(m for m in methods.registry(include_mlsstream=False) if m.name == name)
    target = 0.3 * metrics.jitter(c.noisy, c.still_first)
    params, matched, lag_min = runner.match_jitter(method, c, signal, target)
    assert matched
    j = metrics.jitter(method.run(signal, params).points, c.still_first)
    assert abs(j / target - 1) <= runner.JITTER_TOLERANCE
    assert lag_min >= 0


def test_mlsstream_entries_follow_smooth_timed():
    offline = pytest.importorskip("mlsstream.offline")
    entries = methods.mlsstream_methods(offline.smooth_timed, quick=True)
    assert [m.name for m in entries] == ["mls-offline", "mls-fixed-lag-50ms", "mls-causal"]
    c = cases.make_synthetic(cases.SyntheticSpec("helix", 120, 0.002, duration=3.5, speed=0.5))
    signal = methods.Signal.from_input(c.times, c.noisy)
    for m in entries:
        run = m.run(signal, m.default(signal))
        assert run.points.shape == (c.n, 3)
        assert metrics.rmse(run.points, c.truth, c.moving) < metrics.rmse(
            c.noisy, c.truth, c.moving
        )


def test_registry_is_extended_by_any_smooth_timed_like_function():
    def smooth_timed(times, points, *, mode="offline", lag=0.0, bandwidth=None, time_scale=0.05):
        class Result:
            pass

        res = Result()
        res.points = np.asarray(points)
        res.params = {"mode": mode, "lag": lag, "time_scale": time_scale}
        return res

    entries = methods.mlsstream_methods(smooth_timed)
    names = {m.name: m for m in entries}
    assert set(names) == {"mls-offline", "mls-fixed-lag-50ms", "mls-causal"}
    assert names["mls-causal"].knob.name == "time_scale"
    assert names["mls-offline"].knob is None
    sig = methods.Signal(np.arange(5.0), np.zeros((5, 3)), 1.0, 0.001)
    assert set(names["mls-offline"].axes(sig)) == {"time_scale", "bandwidth"}
    assert names["mls-fixed-lag-50ms"].run(sig, {}).params["lag"] == methods.FIXED_LAG


def test_mlsstream_entries_run_in_one_thread_as_the_peers_do():
    """Costs per sample are wall time: the offline entry must not share its work between
    threads when every peer runs in one."""
    seen = []

    def smooth_timed(times, points, *, mode="offline", lag=0.0, workers=None):
        seen.append(workers)

        class Result:
            pass

        res = Result()
        res.points = np.asarray(points)
        return res

    sig = methods.Signal(np.arange(5.0), np.zeros((5, 3)), 1.0, 0.001)
    for m in methods.mlsstream_methods(smooth_timed):
        m.run(sig, {})
    assert seen == [1, 1, 1]


# ----------------------------------------------------------------- report


def test_fmt_never_prints_nan():
    assert report.fmt(float("nan")) == report.DASH
    assert report.fmt(None) == report.DASH
    assert report.fmt(0.0012345, 3, 1e3) == "1.234"


def test_small_run_report_is_complete_and_finite(tmp_path):
    specs = [
        cases.SyntheticSpec("reach", 120, 0.002, duration=4.5),
        cases.SyntheticSpec("polygon", 120, 0.002, duration=3.5, speed=0.4),
        cases.SyntheticSpec("lissajous", 120, 0.002, duration=3.5, dropouts=1),
    ]
    cs = [cases.make_synthetic(s) for s in specs]
    # peers only (fast); the mlsstream entries are in the --quick run below
    ms = [m for m in methods.registry(include_mlsstream=False) if m.name != "gcv-spline"]
    result = runner.run_benchmark(cases=cs, methods=ms)
    assert result.errors == []
    path = report.write_report(result, tmp_path, command="test", plots=False)
    text = path.read_text()
    check_report_complete(text, [c.name for c in cs], [m.name for m in ms])
    data = json.loads((tmp_path / "results.json").read_text())
    assert {r["protocol"] for r in data["rows"]} == {"a", "b", "c"}


def test_corner_cases_repeat_at_other_seeds_and_the_report_counts_them(tmp_path):
    spec = next(s for s in cases.synthetic_specs(quick=True) if s.path == "polygon")
    case = cases.make_synthetic(spec)
    repeats = cases.corner_seed_cases([case], quick=True)
    assert [r.name for r in repeats] == [f"{case.name} seed {k}" for k in cases.QUICK_CORNER_SEEDS]
    reach = cases.make_synthetic(cases.synthetic_specs(quick=True)[0])
    assert cases.corner_seed_cases([reach], quick=True) == []
    for r in repeats:  # the same recipe, other noise
        assert r.tags == case.tags
        assert r.n == case.n
        assert not np.allclose(r.noisy, case.noisy)
    peers = [m for m in methods.registry(include_mlsstream=False) if m.name != "gcv-spline"]
    ms = [methods.mlsstream_methods(quick=True)[0], *peers]
    result = runner.run_benchmark(cases=[case], methods=ms, quick=True, corner_seeds=True)
    assert result.errors == []
    assert {(r.case, r.method) for r in result.corner_rows} == {
        (c.name, m.name) for c in repeats for m in ms
    }
    assert {r.protocol for r in result.corner_rows} == {"a"}
    # each repeat's figure is the method at its defaults on that case, nothing else
    sg = next(m for m in ms if m.name == "sg-centred")
    last = repeats[-1]
    signal = methods.Signal.from_input(last.times, last.noisy)
    direct = metrics.corner_error(
        sg.run(signal, sg.default(signal)).points, last.truth, last.corners,
        half_width=round(0.05 * last.rate),
    )[0]  # fmt: skip
    row = next(r for r in result.corner_rows if r.case == last.name and r.method == "sg-centred")
    assert row.corner == pytest.approx(direct, rel=1e-12)
    tgt = report.targets(result)
    title = f"Corner position error on {case.name} at protocol (a) over several seeds"
    table = next(t for t in tgt["tables"] if t[0].startswith(title))
    seeds = 1 + len(repeats)
    assert table[1][1 : 1 + seeds] == ["seed 0"] + [f"seed {k}" for k in cases.QUICK_CORNER_SEEDS]
    errors = {
        m: [next(r.corner for r in [*result.rows, *result.corner_rows]
                 if r.case == n and r.method == m and r.protocol == "a")
            for n in [case.name] + [c.name for c in repeats]]
        for m in (x.name for x in ms)
    }  # fmt: skip
    best = np.min([e for m, e in errors.items() if m != "mls-offline"], axis=0)
    below = int(np.sum(np.asarray(errors["mls-offline"]) < best))
    line = next(x for x in tgt["lines"] if x.startswith(f"corner error over {seeds} seeds"))
    assert f"mls-offline below every peer's on {below}/{seeds}" in line
    mean = float(np.mean(errors["mls-offline"]))
    best_mean = min(float(np.mean(e)) for m, e in errors.items() if m != "mls-offline")
    behind = f"corner error on {case.name} over {seeds} seeds: mls-offline"
    assert any(b.startswith(behind) for b in tgt["behind"]) == (not mean < best_mean)
    row = next(r for r in table[2] if r[0] == "mls-offline")
    assert row[-1] == f"{below}/{seeds}"
    assert row[-2] == report.fmt(max(errors["mls-offline"]), 2, 1e3)
    text = report.write_report(result, tmp_path, command="test", plots=False).read_text()
    check_report_complete(text, [case.name], [m.name for m in ms])
    data = json.loads((tmp_path / "results.json").read_text())
    assert len(data["corner_rows"]) == len(result.corner_rows)


@pytest.mark.slow
def test_quick_cli_run_writes_a_complete_finite_report(tmp_path, capsys):
    from mlsstream.cli import main

    out = tmp_path / "bench"
    assert main(["bench", "--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "protocol (c)" in printed
    assert "report:" in printed
    text = (out / "report.md").read_text()
    quick_cases = [cases.make_synthetic(s).name for s in cases.synthetic_specs(quick=True)]
    check_report_complete(text, quick_cases, [m.name for m in methods.registry(quick=True)])
    pytest.importorskip("matplotlib")
    assert (out / "rmse_relative.png").stat().st_size > 1000


def test_speed_benchmark_wiring_with_an_injected_clock(monkeypatch):
    from mlsstream import kernel
    from mlsstream.bench import speed

    monkeypatch.setattr(kernel, "default_workers", lambda: 3)  # a 3-core machine's figures
    ticks = iter(range(10**6))
    res = speed.run_speed(
        samples=60,
        trackers=4,
        frames=5,
        automatic_samples=300,
        flop_queries=8,
        clock=lambda: float(next(ticks)),
    )
    # each timed section is one clock step of 1 "second" under this clock
    assert res.one_euro == pytest.approx(1 / 60)
    if res.streaming:
        assert set(res.streaming) == {"causal", "fixed-lag"}
        assert res.offline_rate == res.offline_rate_threads == pytest.approx(60.0)
        assert res.offline_rate_half == pytest.approx(60.0)
        assert res.workers == 3
        assert res.frame_p99 == pytest.approx(1.0)
        assert res.automatic == pytest.approx(
            {"causal": 1 / 300, "fixed-lag": 1 / 300, "offline": 1 / 300,
             "offline, 3 threads": 1 / 300}
        )  # fmt: skip
    text = speed.render_speed(res, machine=report.machine_info(), command="t", date="d")
    assert "1 euro, pure Python" in text
    assert "| offline | 3333.3 us | 300 | 0.2 | " in text  # 1/300 s a sample, 1 euro 1/60 s
    if res.streaming:
        assert "| mlsstream offline throughput, one thread | 60 samples/s |" in text
        assert "| mlsstream offline throughput, 3 threads (the default: one a core) | 60 " in text
        assert "one thread, two-sided windows of at most 33 samples (half the time scale) | 60 " in text
        assert "| offline, 3 threads | 3333.3 us | 300 | 0.2 | — |" in text
    if res.streaming:  # the automatic runs' work: more projections than one time scale's
        assert set(res.automatic_flops) == {"causal", "fixed-lag", "offline"}
        for name, fc in res.automatic_flops.items():
            assert fc.projections > res.flops[name].projections


def test_flop_model_counts_the_reference_work_of_each_mode():
    from mlsstream.bench.flops import PER_ITERATION_SAMPLE, count_flops
    from mlsstream.config import SmootherConfig

    rate, h = 1000.0, 32 / 3000
    t = np.arange(400) / rate
    p = np.column_stack([np.cos(t), np.sin(t), t]) + np.random.default_rng(0).normal(
        0, 1e-3, (400, 3)
    )
    causal = count_flops(t, p, SmootherConfig(mode="causal", time_scale=h), queries=10)
    assert causal.projections == 1.0  # one family (nothing ahead), one scale
    assert 32.0 <= causal.window <= 33.0  # 3 time scales back, at 1 kHz
    assert causal.iterations >= 1.0
    assert causal.flops > PER_ITERATION_SAMPLE * causal.window * causal.iterations
    lagged = count_flops(
        t, p, SmootherConfig(mode="fixed-lag", lag=0.008, time_scale=h), queries=10
    )
    assert lagged.projections == 3.0  # two-sided, past and future families
    assert lagged.flops > 2 * causal.flops


def test_flop_model_counts_the_offline_corner_test_as_the_kernel_grows_it():
    from mlsstream.bench.flops import (
        PER_CORNER_FULL,
        PER_CORNER_JUMP,
        PER_CORNER_SAMPLE,
        PER_CORNER_SHORT,
        PER_CORNER_WINDOW,
        CornerWork,
        corner_work,
    )
    from mlsstream.local import CORNER_FULL_NULL

    largest = CORNER_SPANS[-1]
    n_spans = len(CORNER_SPANS)
    # windows whose both sides have CORNER_FULL_NULL samples get the full nested test
    full_from = next(k for k, s in enumerate(CORNER_SPANS) if s >= CORNER_FULL_NULL)
    # a smooth path: both sides grow through every span, none fails
    assert corner_work(largest, largest, 500, 1000) == CornerWork(
        2 * largest + 1, largest, 2 * n_spans - 1, 2 * (n_spans - full_from) - 1, 2 * full_from
    )
    # the past stopped at the 4th span: one failed attempt at the 5th, whose samples were added
    stopped = corner_work(CORNER_SPANS[3], largest, 500, 1000)
    assert (stopped.added, stopped.after, stopped.windows) == (
        CORNER_SPANS[4] + largest + 1,
        largest,
        2 * n_spans - 1 - 1,
    )
    assert stopped.full + stopped.short == stopped.windows - 1
    # near the start the past ends with the recording: no failed attempt, clipped samples,
    # and too few past samples for the full test
    near = corner_work(largest, largest, 10, 1000)
    assert (near.added, near.windows, near.full) == (10 + largest + 1, 2 * n_spans - 1, 0)
    assert corner_work(0, 0, 3, 1000) == CornerWork(
        3 + CORNER_SPANS[0] + 1, CORNER_SPANS[0], 1, 0, 0
    )
    one = CornerWork(added=2, after=1, windows=3, full=1, short=2)
    assert one.flops == (
        2 * PER_CORNER_SAMPLE + PER_CORNER_JUMP + 3 * PER_CORNER_WINDOW
        + PER_CORNER_FULL + 2 * PER_CORNER_SHORT
    )  # fmt: skip

    from mlsstream.bench.flops import PER_PROJECTION_SAMPLE, count_flops
    from mlsstream.config import SmootherConfig

    rate, h = 1000.0, 32 / 3000
    t = np.arange(400) / rate
    p = np.column_stack([np.cos(t), np.sin(t), t]) + np.random.default_rng(0).normal(
        0, 1e-3, (400, 3)
    )
    offline = count_flops(t, p, SmootherConfig(mode="offline", time_scale=h), queries=5)
    smallest_corner_test = corner_work(CORNER_SPANS[0], CORNER_SPANS[0], 200, 400).flops
    assert offline.flops > smallest_corner_test + 3 * PER_PROJECTION_SAMPLE * offline.window / 2


def test_the_report_gives_the_spike_beyond_its_lost_sample_and_the_linear_floors(tmp_path):
    cs = [
        cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, duration=5.0)),
        cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, duration=3.5, dropouts=1)),
    ]
    ms = [m for m in methods.registry(include_mlsstream=False) if m.name in ("sg-centred", "kalman-cv")]
    result = runner.run_benchmark(cases=cs, methods=ms)
    assert result.errors == []
    probe = cs[0]
    assert result.settings["spike_probe_case"] == probe.name
    # the shift beyond the lost sample: the spiked run against the run without that sample
    sg = next(m for m in ms if m.name == "sg-centred")
    signal = methods.Signal.from_input(probe.times, probe.noisy)
    spiked, idx = cases.spike_probe(probe)
    lost = probe.noisy.copy()
    lost[idx] = np.nan
    params = sg.default(signal)
    a = sg.run(methods.Signal(probe.times, spiked, signal.rate, signal.sigma), params).points
    b = sg.run(methods.Signal(probe.times, lost, signal.rate, signal.sigma), params).points
    row = next(r for r in result.select(protocol="a", case=probe.name, method="sg-centred"))
    assert row.leak_beyond_loss == pytest.approx(metrics.leakage(a, b, exclude=idx), rel=1e-12)
    assert row.leak_beyond_loss > 1e-3  # a linear filter spreads the spike itself
    tgt = report.targets(result)
    spike = next(t for t in tgt["tables"] if t[0].startswith("One 5 cm spike"))
    assert spike[1][-1].startswith("shift at neighbours beyond")
    assert report.fmt(row.leak_beyond_loss, 3, 1e3) in [r[-1] for r in spike[2] if r[:2] == ["sg-centred", "a"]]
    # the floors: per case and mode, in the fixed-lag and offline tables and results.json
    fixed = next(t for t in tgt["tables"] if t[0].startswith("Fixed lag 50 ms"))
    offline = next(t for t in tgt["tables"] if t[0].startswith("Offline at automatic"))
    assert fixed[1][-3:] == offline[1][-3:] == list(report.FLOOR_HEADER)
    for c, fl, off in zip(cs, fixed[2], offline[2], strict=True):
        assert fl[0] == off[0] == c.name
        assert fl[-3].rstrip("*") == report.fmt(bounds.linear_floor(c, methods.FIXED_LAG), 3, 1e3)
        assert off[-3].rstrip("*") == report.fmt(bounds.linear_floor(c, bounds.SUPPORT), 3, 1e3)
        assert fl[-2] == report.DASH  # no mlsstream entry in this run
    peer = report.best_peer(result, probe.name, modes=("offline",))
    floor = bounds.linear_floor(probe, methods.FIXED_LAG)
    assert fixed[2][0][-1] == report.fmt(floor / peer.rmse, 3)  # every moving sample
    assert fixed[2][1][-3].endswith("*")  # a dropout: some samples have no whole window
    assert fixed[2][1][-1] == report.DASH
    report.write_report(result, tmp_path, command="test", plots=False)
    data = json.loads((tmp_path / "results.json").read_text())
    floors = data["cases"][probe.name]["linear_floor"]
    assert floors["offline"]["rmse"] == pytest.approx(bounds.linear_floor(probe, bounds.SUPPORT), rel=1e-12)
    assert floors["offline"]["share"] == 1.0
    assert 0.0 < data["cases"][cs[1].name]["linear_floor"]["fixed-lag"]["share"] < 1.0
    # the dropouts' references: the noise-free truth extrapolated over them
    gaps = next(t for t in tgt["tables"] if t[0].startswith("Error over dropouts"))
    refs = {r[1]: r for r in gaps[2] if r[2] == "ref"}
    assert set(refs) == {"truth at constant velocity", "truth at constant acceleration"}
    for name, order in bounds.EXTRAPOLATIONS:
        value = metrics.gap_rmse(bounds.extrapolated_truth(cs[1], order), cs[1].truth, cs[1].gap)
        assert refs[f"truth at {name}"][4] == report.fmt(value, 2, 1e3)
    assert "extrapolated_truth" not in data["cases"][probe.name]  # no dropouts there


def test_the_floors_compare_mlsstream_on_the_floors_own_samples():
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 120, 0.002, duration=4.0, dropouts=2))
    y = c.truth + np.array([0.001, 0.0, 0.0])  # 1 mm off everywhere ...
    rows = bounds.floor_rows(c, methods.FIXED_LAG)
    y[~rows] += 0.05  # ... and 5 cm where the floor is not measured: must not count
    y[np.flatnonzero(~rows)[0]] = np.nan
    got = runner.floors(c, {(c.name, "mls-fixed-lag-50ms"): y})
    assert got["fixed-lag"]["mls"] == pytest.approx(0.001, rel=1e-12)
    assert got["fixed-lag"]["rmse"] == bounds.linear_floor(c, methods.FIXED_LAG)
    bench = c.moving & c.valid & ~c.spike_mask
    assert got["fixed-lag"]["share"] == pytest.approx(rows.sum() / bench.sum())
    assert math.isnan(got["offline"]["mls"])  # no mls-offline output given


@pytest.mark.parametrize(
    ("floor", "share", "says"),
    [(1.10, 1.0, "is within a fixed"), (1.20, 1.0, "is beyond a fixed"), (1.10, 0.9, None)],
)
def test_a_fixed_lag_shortfall_says_whether_a_fixed_linear_filter_could_meet_it(floor, share, says):
    c = cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, duration=5.0))
    rows = [
        runner.Row(c.name, "mls-fixed-lag-50ms", "fixed-lag", "a", {}, rmse=1.3e-3),
        runner.Row(c.name, "sg-centred", "offline", "b", {}, rmse=1.0e-3),
    ]
    residuals = {c.name: {"linear_floor": {"fixed-lag": {"rmse": floor * 1e-3, "share": share, "mls": 1.3e-3}}}}
    result = runner.BenchResult([c], methods.registry(quick=True), rows, {}, residuals)
    behind = [b for b in report.targets(result)["behind"] if b.startswith("fixed-lag 50 ms (a)")]
    assert len(behind) == 1  # 1.3 against 1.0: missed
    if says is None:  # the floor leaves samples out: no verdict against the peer's RMSE
        assert "linear floor" not in behind[0]
    else:
        assert f"the linear floor at 50 ms is {floor:.3f} mm, the target {says}" in behind[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--jobs", "0"], "argument --jobs: must be a whole number, at least 1, got '0'"),
        (["--jitter-ratio", "2"], "argument --jitter-ratio: must be a number in (0, 1), got '2'"),
        (["--cases", "no such case"], "select (--cases) matches no case name"),
    ],
)
def test_bad_bench_flags_are_one_line_naming_the_flag(tmp_path, capsys, args, message):
    """They named the library's parameters (``jobs must be ...``)."""
    from mlsstream.cli import main

    try:
        code = main(["bench", "--no-real", "--no-plots", "--out", str(tmp_path / "b"), *args])
    except SystemExit as exc:  # argparse's own usage error
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]
    assert not (tmp_path / "b").exists()


def test_the_spike_table_names_the_probe_cases_own_noise():
    # Without the reach case (--cases) the probe falls back to the first case: the title
    # said "2 mm noise" whatever that case's noise was.
    c = cases.make_synthetic(cases.SyntheticSpec("lissajous", 60, 0.003, duration=3.5))
    ms = [m for m in methods.registry(include_mlsstream=False) if m.name == "kalman-cv"]
    result = runner.run_benchmark(cases=[c], methods=ms)
    assert result.settings["spike_probe_case"] == c.name
    title, _header, rows, *_ = next(
        t for t in report.targets(result)["tables"] if t[0].startswith("One ")
    )
    assert f"One 5 cm spike on {c.name} (3 mm noise)" in title
    row = next(r for r in result.rows if r.method == "kalman-cv" and r.protocol == "a")
    assert [r[4] for r in rows if r[:2] == ["kalman-cv", "a"]] == [
        report.fmt(row.leak_neighbours / cases.SPIKE_PROBE_AMPLITUDE, 4)
    ]


def test_causal_verdict_compares_only_settings_that_matched_the_jitter():
    # At --jitter-ratio 0.05 mls-causal stopped at J/Jin 0.096 (matched: NO) and still
    # counted as better than a 1 euro filter that did reach 0.05.
    c = cases.make_synthetic(cases.SyntheticSpec("reach", 120, 0.002, duration=5.0))

    def row(method, matched, lag, rmse, ratio):
        return runner.Row(
            c.name, method, "causal", "c", {}, lag=lag, rmse=rmse, matched=matched,
            jitter_first_ratio=ratio,
        )  # fmt: skip

    rows = [
        row("mls-causal", False, 0.002, 2e-3, 0.096),
        row("one-euro", True, 0.3, 0.2, 0.05),
        row("kalman-cv", True, 0.1, 0.1, 0.05),
    ]
    result = runner.BenchResult([c], methods.registry(quick=True), rows, {"jitter_ratio": 0.05})
    tgt = report.targets(result)
    table = next(t for t in tgt["tables"] if t[0].startswith("Causal at matched"))
    assert [r[-1] for r in table[2]] == [report.UNMATCHED] * 2
    line = next(x for x in tgt["lines"] if x.startswith("causal at matched jitter"))
    assert "in 0/0 comparisons; 2 not compared" in line
    behind = [b for b in tgt["behind"] if b.startswith("causal (c)")]
    assert len(behind) == 2
    assert all("mls-causal did not reach" in b for b in behind)
    rows[0].matched = True  # both matched: the figures decide
    tgt = report.targets(result)
    table = next(t for t in tgt["tables"] if t[0].startswith("Causal at matched"))
    assert [r[-1] for r in table[2]] == ["yes", "yes"]


def test_the_speed_report_gives_the_window_of_the_run():
    # The input line said "windows of at most 32 samples (capacity 32)" whatever window
    # run_speed had been given.
    from mlsstream.bench import speed

    ticks = iter(range(10**6))
    res = speed.run_speed(
        samples=60, trackers=2, frames=3, window=16, automatic_samples=300, flop_queries=4,
        clock=lambda: float(next(ticks)),
    )  # fmt: skip
    text = speed.render_speed(res, machine=report.machine_info(), command="t", date="d")
    assert "windows of at most 16 samples (capacity 16)" in text
    assert "at most 32" not in text


def test_the_first_still_run_is_measured_after_the_filters_warm_up():
    """A causal Savitzky-Golay filter of 44 samples (0.73 s at 60 Hz) was measured from 0.3 s,
    before its window had filled: J/Jin 0.343 against 0.296 in steady state, so the matched-
    jitter protocol tuned it (and the Kalman filter) to twice the smoothing they needed."""
    from mlsstream import peers

    case = next(c for c in cases.build_cases(False, real=False, select=lambda n: "60hz" in n))
    first = np.nonzero(case.still_first)[0]
    assert case.lead_in == round(cases.LEAD_IN * case.rate) > 0
    assert first[0] >= case.lead_in
    assert not (case.still | case.moving | case.gap)[: case.lead_in].any()  # never scored
    window = 44
    steady = math.sqrt((4 * window - 2) / (window * (window + 1)))  # order-1 SG at its end
    out = peers.savgol_lagged(case.noisy, window=window, order=1)
    ratio = metrics.jitter(out, case.still_first) / metrics.jitter(case.noisy, case.still_first)
    assert ratio == pytest.approx(steady, rel=0.08)
