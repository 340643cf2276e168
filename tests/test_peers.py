"""Peer filters: conformance with the 1 euro reference, slow references, known properties."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from mlsstream import peers


def _jittered_times(rng, n, rate=120.0, jitter=0.2):
    dt = 1.0 / rate
    return np.arange(n) * dt + rng.uniform(-jitter, jitter, n) * dt


# ---------------------------------------------------------------- 1 euro


def test_one_euro_matches_reference_ground_truth(shared_data):
    path = shared_data("oneeuro") / "groundTruth.csv"
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["timestamp"]) for r in rows])
    noisy = np.array([float(r["noisy"]) for r in rows])
    expected = np.array([float(r["filtered"]) for r in rows])
    # parameters from oneeuro/SOURCE.md: freq 120, mincutoff 1, beta 0.1, dcutoff 1
    f = peers.OneEuroFilter(120.0, mincutoff=1.0, beta=0.1, dcutoff=1.0)
    got = np.array([f(v, ts) for v, ts in zip(noisy, t, strict=True)])
    assert np.max(np.abs(got - expected)) < 1e-4
    batch = peers.one_euro(t, noisy, mincutoff=1.0, beta=0.1, dcutoff=1.0, freq=120.0)
    assert np.max(np.abs(batch[:, 0] - expected)) < 1e-4
    grid = peers.one_euro(t, noisy, mincutoff=[1.0, 2.0], beta=0.1, dcutoff=1.0, freq=120.0)
    assert np.max(np.abs(grid[0, :, 0] - expected)) < 1e-4


def test_one_euro_previous_raw_value_would_fail_conformance(shared_data):
    """The best-known porting bug (derivative from the raw value) is caught by the file."""
    path = shared_data("oneeuro") / "groundTruth.csv"
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    t, noisy, expected = data[:, 0], data[:, 2], data[:, 3]
    out = []
    xhat = dxhat = prev_raw = None
    freq = 120.0
    prev_t = None
    for ts, v in zip(t, noisy, strict=True):
        if prev_t is not None and ts > prev_t:
            freq = 1.0 / (ts - prev_t)
        prev_t = ts
        if xhat is None:
            xhat, dxhat = v, 0.0
        else:
            te = 1.0 / freq
            a = 1.0 / (1.0 + 1.0 / (2 * math.pi * 1.0 * te))
            dxhat = a * (v - prev_raw) * freq + (1 - a) * dxhat
            a = 1.0 / (1.0 + 1.0 / (2 * math.pi * (1.0 + 0.1 * abs(dxhat)) * te))
            xhat = a * v + (1 - a) * xhat
        prev_raw = v
        out.append(xhat)
    assert np.max(np.abs(np.array(out) - expected)) > 1e-3


def test_one_euro_grid_equals_scalar_filters(rng):
    n = 300
    t = _jittered_times(rng, n)
    x = np.cumsum(rng.normal(0, 0.003, (n, 3)), axis=0)
    x[100:110] = np.nan  # dropout: not fed, output held
    mc = np.array([0.3, 1.0, 4.0])
    be = np.array([0.0, 5.0, 50.0])
    grid = peers.one_euro(t, x, mincutoff=mc[:, None], beta=be[None, :], dcutoff=1.5)
    assert grid.shape == (3, 3, n, 3)
    for i in range(3):
        for j in range(3):
            single = peers.one_euro(t, x, mincutoff=mc[i], beta=be[j], dcutoff=1.5)
            np.testing.assert_allclose(grid[i, j], single, rtol=0, atol=1e-12)
    single = peers.one_euro(t, x, mincutoff=1.0, beta=5.0, dcutoff=1.5)
    np.testing.assert_array_equal(single[100:110], np.repeat(single[99:100], 10, axis=0))


def test_one_euro_first_sample_passes_and_reset_forgets():
    f = peers.OneEuroFilter(60.0, mincutoff=1.0, beta=1.0)
    first = [f(v, i / 60) for i, v in enumerate([1.0, 2.0, 3.0])]
    f.reset()
    again = [f(v, i / 60) for i, v in enumerate([1.0, 2.0, 3.0])]
    assert first[0] == 1.0
    assert again == first
    with pytest.raises(ValueError, match="mincutoff"):
        peers.OneEuroFilter(60.0, mincutoff=0.0)


# ---------------------------------------------------------------- Kalman


def _slow_kalman(t, z, q, sigma, v0=1.0):
    """Textbook matrix Kalman filter, one axis; returns filtered means and covariances."""
    n = len(t)
    H = np.array([[1.0, 0.0]])
    R = np.array([[sigma**2]])
    xs, Ps, xp, Pp, Fs = [], [], [], [], []
    first = int(np.argmax(np.isfinite(z)))
    x = np.array([z[first], 0.0])
    P = np.diag([sigma**2, v0**2])
    for i in range(n):
        if i < first:
            xs.append(np.full(2, np.nan))
            Ps.append(np.eye(2))
            xp.append(np.full(2, np.nan))
            Pp.append(np.eye(2))
            Fs.append(np.eye(2))
            continue
        if i > first:
            dt = t[i] - t[i - 1]
            F = np.array([[1.0, dt], [0.0, 1.0]])
            Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
            x = F @ x
            P = F @ P @ F.T + Q
        else:
            F = np.eye(2)
        xp.append(x.copy())
        Pp.append(P.copy())
        Fs.append(F)
        if i > first and np.isfinite(z[i]):  # the first measurement is the prior
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            x = x + (K @ (z[i] - H @ x)).ravel()
            P = (np.eye(2) - K @ H) @ P
        xs.append(x.copy())
        Ps.append(P.copy())
    return xs, Ps, xp, Pp, Fs, first


def _slow_rts(t, z, q, sigma):
    xs, Ps, xp, Pp, Fs, first = _slow_kalman(t, z, q, sigma)
    n = len(t)
    sm = [None] * n
    sm[n - 1] = xs[n - 1]
    for k in range(n - 2, first - 1, -1):
        C = Ps[k] @ Fs[k + 1].T @ np.linalg.inv(Pp[k + 1])
        sm[k] = xs[k] + C @ (sm[k + 1] - xp[k + 1])
    return np.array([s[0] if s is not None else np.nan for s in sm])


def test_kalman_matches_textbook_filter(rng):
    n = 80
    t = _jittered_times(rng, n)
    z = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    z[30:35] = np.nan
    got = peers.kalman_cv(t, z, q=2.0, sigma=0.003)
    for a in range(3):
        xs = _slow_kalman(t, z[:, a], 2.0, 0.003)[0]
        np.testing.assert_allclose(got[:, a], [s[0] for s in xs], atol=1e-12)


@pytest.mark.parametrize("lag", [1, 4, 200])
def test_kalman_fixed_lag_matches_rts_on_truncated_data(rng, lag):
    n = 60
    t = _jittered_times(rng, n)
    z = np.cumsum(rng.normal(0, 0.01, (n, 2)), axis=0)
    z[20:23] = np.nan
    got = peers.kalman_cv(t, z, q=[0.5, 5.0], sigma=0.004, lag=lag)
    assert got.shape == (2, n, 2)
    for gi, q in enumerate([0.5, 5.0]):
        for a in range(2):
            expect = [
                _slow_rts(t[: min(j + lag, n - 1) + 1], z[: min(j + lag, n - 1) + 1, a], q, 0.004)[j]
                for j in range(n)
            ]
            np.testing.assert_allclose(got[gi, :, a], expect, atol=1e-10)


def test_kalman_tracks_constant_velocity_line_exactly():
    t = np.cumsum(np.r_[0.0, np.tile([0.007, 0.011], 100)])
    line = np.column_stack([0.1 + 0.8 * t, -0.3 * t, 0.05 + 0 * t])
    out = peers.kalman_cv(t, line, q=1.0, sigma=0.002)
    np.testing.assert_allclose(out[60:], line[60:], atol=1e-6)
    lagged = peers.kalman_cv(t, line, q=1.0, sigma=0.002, lag=6)
    np.testing.assert_allclose(lagged[60:], line[60:], atol=1e-6)


# ---------------------------------------------------------------- Savitzky-Golay


@pytest.mark.parametrize("lag", [0, 3, 8])
def test_savgol_lagged_is_exact_on_polynomials(lag):
    s = np.linspace(-1.0, 1.0, 50)
    cubic = np.column_stack([s**3 - s, 2 * s**2, 0.5 + s])
    out = peers.savgol_lagged(cubic, window=9, order=3, lag=lag)
    np.testing.assert_allclose(out, cubic, atol=1e-9)


def test_savgol_causal_matches_polyfit_reference(rng):
    x = rng.normal(0, 1, (40, 3))
    out = peers.savgol_lagged(x, window=7, order=2, lag=0)
    for k in range(40):
        lo = max(0, k - 6)
        seg = x[lo : k + 1]
        o = min(2, len(seg) - 1)
        u = np.arange(lo, k + 1)
        for a in range(3):
            expect = np.polyval(np.polyfit(u, seg[:, a], o), k) if len(seg) > 1 else seg[0, a]
            assert out[k, a] == pytest.approx(expect, abs=1e-9)


def test_savgol_fixed_lag_uses_no_sample_beyond_the_lag(rng):
    x = rng.normal(0, 1, (60, 3))
    base = peers.savgol_lagged(x, window=11, order=2, lag=3)
    y = x.copy()
    y[40:] += 100.0
    changed = peers.savgol_lagged(y, window=11, order=2, lag=3)
    np.testing.assert_array_equal(base[:37], changed[:37])
    assert not np.allclose(base[37], changed[37])


def test_savgol_centred_is_exact_on_quadratic():
    s = np.linspace(0, 1, 30)
    quad = np.column_stack([s**2, s, 1 - s**2])
    np.testing.assert_allclose(peers.savgol_centred(quad, window=11, order=2), quad, atol=1e-12)


# ---------------------------------------------------------------- Butterworth


def test_two_pass_butterworth_is_3db_at_the_cutoff():
    rate, fc = 120.0, 6.0
    t = np.arange(0, 20, 1 / rate)
    x = np.sin(2 * np.pi * fc * t)
    y = peers.butterworth_zero_lag(x, cutoff=fc, rate=rate)[:, 0]
    mid = slice(len(t) // 4, 3 * len(t) // 4)
    gain = np.sqrt(np.mean(y[mid] ** 2) / np.mean(x[mid] ** 2))
    assert gain == pytest.approx(1 / np.sqrt(2), abs=0.01)


def test_residual_analysis_recovers_noise_rms(rng):
    rate = 120.0
    t = np.arange(0, 20, 1 / rate)
    clean = 0.1 * np.sin(2 * np.pi * 0.7 * t) + 0.03 * np.sin(2 * np.pi * 2.1 * t)
    sigma = 0.002
    noisy = clean + rng.normal(0, sigma, len(t))
    result = peers.residual_cutoff(noisy, rate=rate)
    assert result.noise_rms == pytest.approx(sigma, rel=0.15)
    assert 2.1 < result.cutoff < 15.0
    filtered = peers.butterworth_zero_lag(noisy, cutoff=result.cutoff, rate=rate)[:, 0]
    assert np.sqrt(np.mean((filtered - clean) ** 2)) < sigma / 2


# ---------------------------------------------------------------- spline and gaps


def test_gcv_spline_reproduces_a_line_and_bridges_gaps(rng):
    t = np.sort(rng.uniform(0, 2, 200))
    line = np.column_stack([0.3 * t, 1 - t, 0 * t + 2])
    holed = line.copy()
    holed[50:70] = np.nan
    np.testing.assert_allclose(peers.gcv_spline(t, holed, lam=1e-3), line, atol=1e-9)
    # GCV picks a lambda from (near-)zero residuals: the fit stays a line to rounding
    np.testing.assert_allclose(peers.gcv_spline(t, holed), line, atol=1e-4)


def test_gcv_spline_reduces_noise_on_smooth_curve(rng):
    t = np.linspace(0, 3, 360)
    clean = np.column_stack([np.sin(2 * t), np.cos(3 * t), t])
    noisy = clean + rng.normal(0, 0.003, clean.shape)
    out = peers.gcv_spline(t, noisy)
    assert np.sqrt(np.mean((out - clean) ** 2)) < 0.5 * 0.003


def test_fill_missing_causal_holds_and_offline_interpolates():
    t = np.arange(6.0)
    x = np.array([[0.0], [1.0], [np.nan], [np.nan], [4.0], [5.0]])
    np.testing.assert_array_equal(peers.fill_missing(t, x, causal=True)[:, 0], [0, 1, 1, 1, 4, 5])
    np.testing.assert_array_equal(peers.fill_missing(t, x, causal=False)[:, 0], [0, 1, 2, 3, 4, 5])
