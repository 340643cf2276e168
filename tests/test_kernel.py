"""The compiled kernel against the slow, obvious numpy reference (issue 9: equal to 1e-9).

Random windows cover what the fast path does differently from the
reference: hand-written Cholesky with a cheap conditioning test, Jacobi
eigenvectors warm-started between fixed-point iterations, Hampel statistics
computed once per segment (offline) or once per sample (streaming), and the
bridged dropout built inside the compiled call.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mlsstream import kernel, local
from mlsstream.config import SmootherConfig
from mlsstream.errors import ConfigError
from mlsstream.offline import smooth_timed
from mlsstream.sample import Flag, Sample
from mlsstream.smoother import StreamingSmoother, with_guess
from tests.motions import helix, noisy, reaches, still

SIGMA = 0.002


def _window(kind: str, rng: np.random.Generator, n: int):
    """A noisy window of ``n`` samples of one of several motions, irregularly sampled."""
    t = np.cumsum(rng.uniform(0.004, 0.012, n))
    if kind == "helix":
        p = np.column_stack([0.15 * np.cos(5 * t), 0.15 * np.sin(5 * t), 0.05 * t])
    elif kind == "line":
        p = np.outer(t, rng.normal(0.0, 1.0, 3))
    elif kind in ("still", "identical"):
        p = np.tile(rng.normal(0.0, 1.0, 3), (n, 1))
    else:  # a turn: two straight legs
        leg = np.minimum(t, t[n // 2])
        p = np.column_stack([leg, t - leg, 0.0 * t])
    if kind == "identical":
        return t, p
    p = p + rng.normal(0.0, SIGMA, p.shape)
    if rng.random() < 0.5:  # a few spikes of 10 to 25 noise levels
        idx = rng.choice(n, size=max(1, n // 15), replace=False)
        p[idx] += rng.normal(0.0, 1.0, (idx.size, 3)) * rng.uniform(10, 25) * SIGMA
    return t, p


def _config(rng: np.random.Generator) -> SmootherConfig:
    # offline and fixed-lag: cross-track fitted against time; causal: against the along-line
    # coordinate
    return SmootherConfig(
        mode=str(rng.choice(["offline", "offline", "fixed-lag", "causal"])),
        bandwidth=None if rng.random() < 0.7 else float(rng.uniform(0.005, 0.05)),
        time_scale=None if rng.random() < 0.6 else float(rng.uniform(0.01, 0.08)),
        smoothness=float(rng.choice([0.5, 1.0, 2.0])),
        degree=None if rng.random() < 0.3 else int(rng.integers(0, 5)),
        time_degree=None if rng.random() < 0.3 else int(rng.integers(0, 5)),
    )


def _compare(t, p, k, noise, cfg, virtual=False):
    ref = local.estimate(t, p, k, noise=noise, config=cfg, virtual=virtual)
    point, flags, h, s, gain = kernel.estimate(
        t, p, k, noise=noise, config=cfg, workspace=kernel.Workspace(8), virtual=virtual
    )
    np.testing.assert_allclose(point, ref.point, rtol=0, atol=1e-9)
    assert flags == int(ref.flags)
    np.testing.assert_allclose([h, s], [ref.time_scale, ref.bandwidth], rtol=1e-9, atol=1e-15)
    if np.isfinite(ref.gain):
        assert gain == pytest.approx(ref.gain, rel=1e-7, abs=1e-12)


KINDS = ["helix", "line", "still", "turn", "identical"]


@pytest.mark.parametrize("kind", KINDS)
def test_estimate_equals_the_reference_on_random_windows(kind):
    rng = np.random.default_rng(KINDS.index(kind))
    for _ in range(12):
        n = int(rng.integers(3, 60))
        t, p = _window(kind, rng, n)
        cfg = _config(rng)
        noise = local.robust_noise(t, p)
        assert kernel.robust_noise(t, p) == pytest.approx(noise, rel=1e-12, abs=1e-18)
        _compare(t, p, int(rng.integers(0, n)), noise, cfg)


def test_a_bridged_dropout_equals_the_reference():
    rng = np.random.default_rng(11)
    for _ in range(20):
        n = int(rng.integers(4, 50))
        t, p = _window("helix", rng, n)
        k = int(rng.integers(0, n + 1))
        lo = t[k - 1] if k > 0 else t[0] - 0.02
        hi = t[k] if k < n else t[-1] + 0.02
        t_missing = float(rng.uniform(lo, hi))
        tw, pw = with_guess(t, p, k, t_missing)
        _compare(tw, pw, k, local.robust_noise(t, p), _config(rng), virtual=True)


def test_extrapolating_past_the_last_sample_equals_the_reference():
    """Bridged times with nothing measured after them: the fits continue on their tangents
    (mls.project's time_end) and larger scales must agree at the query."""
    rng = np.random.default_rng(12)
    for kind in ("helix", "turn", "line", "still"):
        for _ in range(8):
            n = int(rng.integers(4, 50))
            t, p = _window(kind, rng, n)
            t_missing = float(t[-1] + rng.uniform(0.001, 0.08))
            tw, pw = with_guess(t, p, n, t_missing)
            cfg = _config(rng)
            if rng.random() < 0.5:
                cfg = SmootherConfig(mode=str(rng.choice(["causal", "fixed-lag"])))
            _compare(tw, pw, n, local.robust_noise(t, p), cfg, virtual=True)


@pytest.mark.parametrize("mode", ["offline", "fixed-lag", "causal"])
def test_recordings_with_spikes_dropouts_and_jitter_equal_the_reference(mode):
    """Whole recordings through the offline segment loop and the streaming kernel."""
    rng = np.random.default_rng(5)
    t, clean = reaches(count=1)
    t = t + rng.uniform(-0.002, 0.002, t.size)  # irregular sampling
    pts = noisy(clean, SIGMA, 8)
    pts[rng.choice(t.size, 6, replace=False)] += 0.05  # 5 cm spikes
    pts[40:52] = np.nan  # a 100 ms dropout
    pts[90:93] = np.nan
    lag = 0.05 if mode == "fixed-lag" else 0.0
    fast = smooth_timed(t, pts, mode=mode, lag=lag)
    ref = smooth_timed(t, pts, mode=mode, lag=lag, engine="reference")
    np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.flags, ref.flags)
    assert fast.counts == ref.counts


def test_offline_results_do_not_depend_on_the_threads():
    """Issue 9: threads share a long segment (kernel.smooth_segment's workers), each
    sample's work its own, so one, two and three threads give the same bits: corners,
    spikes, a bridged dropout and the second pass included."""
    rng = np.random.default_rng(8)
    t = np.arange(0.0, 6.0, 1 / 120) + rng.uniform(-0.001, 0.001, 720)
    knots = np.array([[0, 0, 1], [0.6, 0, 1], [0.6, 0.5, 1], [0.1, 0.7, 1.2], [0.4, 0.9, 1]])
    s = np.linspace(0.0, 4.0, t.size)  # four straight legs, three sharp corners
    leg = np.minimum(s.astype(int), 3)
    clean = knots[leg] + (s - leg)[:, None] * (knots[leg + 1] - knots[leg])
    pts = noisy(clean, SIGMA, 5)
    pts[rng.choice(t.size, 8, replace=False)] += 0.05
    pts[400:410] = np.nan
    assert t.size - 10 >= kernel.PARALLEL_MIN_SAMPLES  # one segment, long enough to share
    runs = [smooth_timed(t, pts, mode="offline", workers=w) for w in (1, 2, 3)]
    assert runs[0].counts["corners"] > 0
    assert runs[0].counts["interpolated"] == 10
    for other in runs[1:]:
        np.testing.assert_array_equal(other.points, runs[0].points)
        np.testing.assert_array_equal(other.flags, runs[0].flags)
        assert other.params["chosen"] == runs[0].params["chosen"]
        assert other.counts == runs[0].counts


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_a_bad_thread_count_names_the_parameter(workers):
    with pytest.raises(ConfigError, match="workers must be a whole number of threads >= 1"):
        smooth_timed(np.arange(3.0), np.zeros((3, 3)), workers=workers)


@pytest.mark.parametrize("time_degree", [0, 1, 2, 3, 4])
def test_every_causal_time_degree_equals_the_reference(time_degree):
    """The causal bias test refits in time one degree higher; at MAX_DEGREE there is no
    such fit (the kernel's normal equations stop at degree 4: time_degree 4 raised an
    IndexError), so the test is skipped there, in both engines alike."""
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 3)
    fast = smooth_timed(t, pts, mode="causal", time_degree=time_degree)
    ref = smooth_timed(t, pts, mode="causal", time_degree=time_degree, engine="reference")
    np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.flags, ref.flags)


@pytest.mark.parametrize("time_degree", [1, 2, 4])
def test_every_fixed_lag_time_degree_equals_the_reference(time_degree):
    """With a lag the second ladder fits in time one degree lower, with the bias test
    against the first one's degree (config.family_time_degree): degree 0 against 1 at
    time_degree 1, and against a quartic at time_degree 4, in both engines alike."""
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 3)
    kw = {"mode": "fixed-lag", "lag": 0.05, "time_degree": time_degree}
    fast = smooth_timed(t, pts, **kw)
    ref = smooth_timed(t, pts, **kw, engine="reference")
    np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.flags, ref.flags)


@pytest.mark.parametrize("mode", ["fixed-lag", "causal"])
def test_interleaved_trackers_with_a_segment_break_equal_the_reference(mode):
    """Two trackers through one streaming smoother, a gap longer than max_gap in one of them.

    The ring is cleared at the break and its slots refilled, so a Hampel cache
    keyed on the wrong thing (see kernel._cached_hampel_stats) would hand the new
    segment the old one's statistics; a ring smaller than the window wraps its slots.
    """
    rng = np.random.default_rng(11)
    t, clean = reaches(count=2)
    a = noisy(clean, SIGMA, 3)
    b = noisy(clean[::-1] + 0.3, SIGMA, 4)
    a[rng.choice(t.size, 4, replace=False)] += 0.05
    keep = (t < t[100]) | (t > t[100] + 0.4)  # a 0.4 s break in tracker a
    stream = [
        Sample(float(ti), tuple(map(float, pi)), "a")
        for ti, pi, k in zip(t, a, keep, strict=True)
        if k
    ]
    stream += [
        Sample(float(ti) + 1e-4, tuple(map(float, pi)), "b") for ti, pi in zip(t, b, strict=True)
    ]
    stream.sort(key=lambda s: s.t)
    lag = 0.05 if mode == "fixed-lag" else 0.0
    outs = []
    for engine in ("compiled", "reference"):
        sm = StreamingSmoother(mode=mode, lag=lag, capacity=24, max_gap=0.2, engine=engine)
        outs.append(sm.update_many(stream) + sm.flush())
        assert sm.stats.segments == 3
    fast, ref = outs
    assert [(s.tracker, s.t, int(s.flags)) for s in fast] == [
        (s.tracker, s.t, int(s.flags)) for s in ref
    ]
    np.testing.assert_allclose(
        [s.position for s in fast], [s.position for s in ref], rtol=0, atol=1e-9
    )


@pytest.mark.parametrize("motion", [helix, still])
def test_fixed_time_scale_and_bandwidth_streaming_equals_the_reference(motion):
    t, clean = motion()
    t, clean = t[:150], clean[:150]
    pts = noisy(clean, SIGMA, 9)
    for mode, lag in (("causal", 0.0), ("fixed-lag", 0.02)):
        kw = {"mode": mode, "lag": lag, "time_scale": 0.02, "bandwidth": 0.01, "capacity": 32}
        fast = smooth_timed(t, pts, **kw)
        ref = smooth_timed(t, pts, engine="reference", **kw)
        np.testing.assert_allclose(fast.points, ref.points, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(fast.flags, ref.flags)


def test_the_compiled_code_uses_the_current_tuning_constants():
    compiled, current = kernel.compiled_constants()
    assert compiled == current, "stale numba cache: delete mlsstream/__pycache__/kernel.*.nb[ic]"


def test_every_constant_the_kernel_imports_is_checked_for_a_stale_cache():
    """numba freezes each imported constant into the cached code; refresh_stale_cache only
    sees those listed in _tuning, so one left out ran its old value after an edit."""
    tree = ast.parse(Path(kernel.__file__).read_text())
    imported = {
        alias.asname or alias.name
        for node in tree.body
        if isinstance(node, ast.ImportFrom)
        and node.module in ("mlsstream.config", "mlsstream.local", "mlsstream.mls")
        for alias in node.names
        if isinstance(getattr(kernel, alias.asname or alias.name), int | float | tuple)
    }
    tuning = next(
        node for node in tree.body if isinstance(node, ast.FunctionDef) and node.name == "_tuning"
    )
    listed = {node.id for node in ast.walk(tuning) if isinstance(node, ast.Name)}
    assert imported - listed == set()


def test_a_cache_built_with_other_constants_is_recompiled_at_import(tmp_path):
    """A constant of local.py changes after the cache was written (an edit, or an upgrade:
    pip leaves numba's cache files behind): the next import must run the new value."""
    pkg = tmp_path / "mlsstream"
    shutil.copytree(
        Path(kernel.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__")
    )
    probe = (
        "from mlsstream import kernel; "
        f"assert kernel.__file__.startswith({str(tmp_path)!r}); "
        "print(kernel.compiled_constants()[0][0])"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}

    def compiled_gamma() -> float:
        done = subprocess.run(
            [sys.executable, "-c", probe], env=env, cwd=tmp_path, capture_output=True,
            text=True, check=True, timeout=600,
        )  # fmt: skip
        return float(done.stdout.split()[-1])

    assert compiled_gamma() == local.GAMMA  # compiles and writes the cache
    source = pkg / "local.py"
    text = source.read_text()
    assert f"GAMMA = {local.GAMMA!r}\n" in text
    source.write_text(text.replace(f"GAMMA = {local.GAMMA!r}\n", "GAMMA = 2.75\n", 1))
    assert compiled_gamma() == 2.75


def test_quickselect_median_equals_numpy_with_ties_and_odd_even_lengths():
    rng = np.random.default_rng(3)
    for trial in range(400):
        m = int(rng.integers(1, 120))
        v = rng.normal(size=m) if trial % 2 else rng.integers(0, 4, m).astype(float)
        assert kernel._median(v.copy(), m) == np.median(v)


def test_cheap_conditioning_bound_never_accepts_what_the_rank_rule_rejects():
    """The Cholesky bound is sufficient, not necessary: when it says "conditioned", the
    eigenvalue ratio of the normal matrix is above the rank rule's threshold."""
    from mlsstream.mls import _RCOND

    rng = np.random.default_rng(4)
    ws = kernel.Workspace(8)
    accepted = 0
    for _ in range(3000):
        n = int(rng.integers(2, 5))
        q, _r = np.linalg.qr(rng.normal(size=(n, n)))
        ev = 10.0 ** rng.uniform(-16, 0, n)
        m = np.zeros((8, 8))
        m[:n, :n] = (q * ev) @ q.T
        lmat = np.zeros((8, 8))
        if kernel._cholesky(m, n, lmat) and kernel._surely_conditioned(m, n, lmat, ws.small):
            accepted += 1
            exact = np.linalg.eigvalsh(m[:n, :n])
            assert exact.min() > _RCOND * exact.max()
    assert accepted > 500  # the cheap test does decide most well-conditioned systems


@pytest.mark.parametrize("where", [1, 20, 38])
def test_the_robust_noise_of_a_window_with_a_spike_is_that_of_the_window_without_it(where):
    """A 5 cm spike at the window's edge or inside it: the robust level is the plain level
    of the window with that sample deleted (not merely close to it), in both twins."""
    t, clean = helix(duration=0.4)
    pts = noisy(clean, 0.002, 5)
    spiked = pts.copy()
    spiked[where] += [0.05, 0.0, 0.0]
    keep = np.arange(t.size) != where
    without = local.estimate_noise(t[keep], pts[keep])
    assert local.robust_noise(t, spiked) == pytest.approx(without, rel=1e-12)
    assert kernel.robust_noise(t, spiked) == pytest.approx(without, rel=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(1, 120),
    ties=st.booleans(),
    offset=st.integers(-10, 10),
)
def test_the_median_started_from_a_guess_is_numpys_median(seed, m, ties, offset):
    """kernel._median_near (streaming noise levels) against np.median: guesses at,
    near and far from the median (far ones fall back to quickselect), with ties."""
    rng = np.random.default_rng(seed)
    v = np.abs(rng.normal(size=m))
    if ties:
        v = np.round(v, 1)
    ranked = np.sort(v)
    guess = ranked[min(max(m // 2 + offset, 0), m - 1)] + rng.choice([-1e-3, 0.0, 1e-3])
    top = np.empty(8)
    assert kernel._median_near(v.copy(), m, guess, top) == np.median(v)


def test_smoothed_scales_are_the_gaussian_geometric_mean_in_both_engines():
    """local.smoothed_scales and its kernel twin against the formula written out: the
    corner fits' NaN neither pool nor are pooled, the outliers' choices are pooled into
    but do not pool."""
    rng = np.random.default_rng(9)
    t = np.cumsum(rng.uniform(0.004, 0.012, 300))
    scales = np.exp(rng.normal(np.log(0.05), 0.5, t.size))
    scales[rng.choice(t.size, 20, replace=False)] = np.nan
    pools = rng.random(t.size) > 0.1
    ref = local.smoothed_scales(t, scales, pools)
    fast = np.empty(t.size)
    kernel._smoothed_scales(t, scales, pools, fast, np.zeros(t.size))
    c = local.SCALE_SMOOTHING
    for j in range(t.size):
        if np.isnan(scales[j]):
            assert np.isnan(ref[j])
            assert np.isnan(fast[j])
            continue
        num = den = 0.0
        for i in range(t.size):
            x = (t[i] - t[j]) / (c * scales[j])
            if abs(x) <= 3.0 and not np.isnan(scales[i]) and pools[i]:
                num += np.exp(-0.5 * x * x) * np.log(scales[i])
                den += np.exp(-0.5 * x * x)
        assert ref[j] == pytest.approx(np.exp(num / den), rel=1e-12)
        assert fast[j] == pytest.approx(ref[j], rel=1e-12)
    steady = np.full(t.size, 0.07)
    np.testing.assert_allclose(local.smoothed_scales(t, steady), steady, rtol=1e-12)


def test_second_pass_keeps_the_ladders_dip_at_a_suspected_corner_in_both_engines():
    """Within CORNER_SEP samples of a corner statistic above SUSPECTED_CORNER * CORNER_CHI2
    the pooled scale is at most the sample's own; elsewhere, and at a statistic just
    below the threshold, it is the plain pooled one."""
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.006, 0.010, 200))
    scales = np.exp(rng.normal(np.log(0.05), 0.3, t.size))
    scales[95:106] = 0.02  # the ladder stopped early around a turn
    pools = np.ones(t.size, dtype=bool)
    limit = local.SUSPECTED_CORNER * local.CORNER_CHI2
    stats = np.zeros(t.size)
    stats[100] = limit * 1.01
    stats[40] = limit * 0.99  # below: no suspicion
    plain = local.smoothed_scales(t, scales, pools)
    ref = local.smoothed_scales(t, scales, pools, [(s, 6, 6) for s in stats])
    fast = np.empty(t.size)
    kernel._smoothed_scales(t, scales, pools, fast, stats)
    np.testing.assert_allclose(fast, ref, rtol=1e-12)
    sep = local.CORNER_SEP
    near = np.zeros(t.size, dtype=bool)
    near[100 - sep : 100 + sep + 1] = True
    np.testing.assert_allclose(ref[near], np.minimum(plain[near], scales[near]), rtol=1e-12)
    np.testing.assert_array_equal(ref[~near], plain[~near])
    assert np.all(plain[near] > scales[near])  # the neighbours would have filled the dip
    assert np.all(ref[near] == scales[near])


def test_the_second_offline_pass_is_each_sample_at_its_smoothed_scale():
    """The offline segment re-estimates each sample with the two-sided family at the
    smoothed scale of the first pass's choices; the kernel keeps the first pass's
    one-sided estimates for it, which must equal climbing their ladders again."""
    rng = np.random.default_rng(21)
    t, clean = reaches(count=1)
    pts = noisy(clean, SIGMA, 4)
    pts[rng.choice(t.size, 3, replace=False)] += 0.05
    cfg = SmootherConfig(mode="offline").for_interval(float(np.median(np.diff(t))))
    noise = local.robust_noise(t, pts)
    span = cfg.past_span
    corners = local.segment_corner_statistics(t, pts, noise, local.GAMMA * cfg.smoothness)

    def window(j):
        lo = int(np.searchsorted(t, t[j] - span, side="left"))
        hi = int(np.searchsorted(t, t[j] + span, side="right"))
        return lo, hi

    first = []
    for j in range(t.size):
        lo, hi = window(j)
        first.append(
            local.estimate(
                t[lo:hi], pts[lo:hi], j - lo, noise=noise, config=cfg, corner_stats=corners[lo:hi]
            )
        )
    pools = np.array([not e.flags & Flag.OUTLIER for e in first])
    assert not pools.all()  # the spikes
    second = local.smoothed_scales(t, np.array([e.two_sided_scale for e in first]), pools, corners)
    fast, _flags, _h, _s = kernel.smooth_segment(t, pts, noise=noise, config=cfg)
    picks = rng.choice(t.size, 40, replace=False)
    for j in picks:
        lo, hi = window(j)
        if np.isnan(second[j]):  # a corner fit: one pass
            expected = first[j].point
        else:
            expected = local.estimate(
                t[lo:hi], pts[lo:hi], j - lo, noise=noise, config=cfg,
                corner_stats=corners[lo:hi], two_sided_scale=float(second[j]),
            ).point  # fmt: skip
        np.testing.assert_allclose(fast[j], expected, rtol=0, atol=1e-9)
    moved = [j for j in picks if np.isfinite(second[j])]
    assert moved
    assert any(np.abs(fast[j] - first[j].point).max() > 1e-6 for j in moved)


def test_compiled_on_disk_tells_an_empty_cache_from_a_filled_one(tmp_path):
    """The session fixture compiled every entry point into the cache; a cache folder of
    its own is empty (numba's NUMBA_CACHE_DIR), so there the kernel would compile."""
    assert kernel.compiled_on_disk()
    probe = "from mlsstream import kernel; print(kernel.compiled_on_disk())"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    done = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True,
        timeout=120,
    )  # fmt: skip
    assert done.stdout.split()[-1] == "False"
