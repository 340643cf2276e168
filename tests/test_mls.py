"""The MLS projection of one query: exactness, invariances, solvers, degenerate neighbourhoods."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mlsstream.errors import ConfigError
from mlsstream.mls import Frame, gaussian_weights, line_objective, project
from mlsstream.sample import Flag


def noisy_curve(kind: str, rng: np.random.Generator, noise_spacings: float = 0.5, n: int = 600):
    """A helix or circle sampled at n points, with isotropic noise in units of the spacing."""
    t = np.linspace(0.0, 4 * np.pi, n)
    if kind == "helix":
        clean = np.column_stack([np.cos(t), np.sin(t), 0.15 * t])
    else:
        clean = np.column_stack([np.cos(t / 2), np.sin(t / 2), 0 * t])
    spacing = float(np.median(np.linalg.norm(np.diff(clean, axis=0), axis=1)))
    return clean, clean + rng.normal(0.0, noise_spacings * spacing, clean.shape), spacing


def ball(points: np.ndarray, i: int, radius: float) -> np.ndarray:
    return points[np.linalg.norm(points - points[i], axis=1) < radius]


def test_gaussian_weight_is_the_papers_theta_with_h_two_s_squared():
    s = 0.3
    d = np.array([0.0, 0.1, 0.5, 1.0])
    np.testing.assert_allclose(gaussian_weights(d**2, s), np.exp(-(d**2) / (2 * s**2)))


@pytest.mark.parametrize("seed", range(5))
def test_straight_lines_in_any_orientation_come_back_unchanged(seed):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    origin = rng.normal(size=3) * 10
    s = np.sort(rng.uniform(-1.0, 1.0, 40))
    line = origin + s[:, None] * u
    for i in (0, 7, 20, 39):
        got = project(line, line[i], bandwidth=0.2).point
        assert np.linalg.norm(got - line[i]) <= 1e-9 * np.linalg.norm(line[i])


def test_straight_line_query_off_the_data_lands_on_the_line():
    s = np.linspace(-1, 1, 41)
    line = np.column_stack([s, 2 * s, -s])
    r = np.array([0.1, 0.2 + 0.05, -0.1])
    got = project(line, r, bandwidth=0.3).point
    # The foot of r on the line.
    u = np.array([1.0, 2.0, -1.0]) / np.sqrt(6)
    np.testing.assert_allclose(got, (r @ u) * u, atol=1e-12)


@pytest.mark.parametrize("radius_in_bandwidths", [10.0, 25.0])
def test_noise_free_circle_moves_less_than_a_thousandth_of_the_bandwidth(radius_in_bandwidths):
    s = 0.01
    radius = radius_in_bandwidths * s
    theta = np.linspace(0.0, 2 * np.pi, 4000, endpoint=False)
    circle = radius * np.column_stack([np.cos(theta), np.sin(theta), 0 * theta])
    for i in (0, 1000, 2345):
        got = project(ball(circle, i, 4 * s), circle[i], bandwidth=s).point
        assert np.linalg.norm(got - circle[i]) < 1e-3 * s


def test_rigid_motion_of_the_input_moves_the_output_alike(rng):
    _, noisy, spacing = noisy_curve("helix", rng)
    s = 4.5 * spacing
    rot = Rotation.from_rotvec([0.3, -1.1, 0.7])
    shift = np.array([3.0, -2.0, 0.5])
    moved = rot.apply(noisy) + shift
    for i in (100, 300, 450):
        nb = np.linalg.norm(noisy - noisy[i], axis=1) < 3 * s
        a = project(noisy[nb], noisy[i], bandwidth=s).point
        b = project(moved[nb], moved[i], bandwidth=s).point
        np.testing.assert_allclose(rot.apply(a) + shift, b, atol=1e-9 * s + 1e-12)


def test_noisy_point_is_pulled_toward_the_curve(rng):
    clean, noisy, spacing = noisy_curve("helix", rng, noise_spacings=1.0)
    s = 4.5 * spacing
    before, after = [], []
    for i in range(50, 550, 10):
        nb = np.linalg.norm(noisy - noisy[i], axis=1) < 3 * s
        got = project(noisy[nb], noisy[i], bandwidth=s).point
        # Distance to the clean curve (dense enough to use the nearest sample).
        before.append(np.min(np.linalg.norm(clean - noisy[i], axis=1)))
        after.append(np.min(np.linalg.norm(clean - got, axis=1)))
    assert np.mean(after) < 0.5 * np.mean(before)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["helix", "circle"])
def test_fast_solver_agrees_with_bounded_powell_reference(kind, rng):
    _, noisy, spacing = noisy_curve(kind, rng, noise_spacings=0.5)
    s = 4.5 * spacing
    for i in range(50, 550, 50):
        nb = ball(noisy, i, 3 * s)
        fast = project(nb, noisy[i], bandwidth=s)
        ref = project(nb, noisy[i], bandwidth=s, solver="powell")
        assert fast.objective <= 1.005 * ref.objective
        assert np.linalg.norm(fast.point - ref.point) <= 1e-3 * s
        # The bounded reference never wanders off to the trivial minimiser.
        assert np.linalg.norm(ref.frame.origin - noisy[i]) <= 1.5 * s


def test_powell_reference_agrees_on_one_query(rng):
    """A fast (default-run) version of the solver agreement check."""
    _, noisy, spacing = noisy_curve("helix", rng, noise_spacings=0.5)
    s = 4.5 * spacing
    nb = ball(noisy, 300, 3 * s)
    fast = project(nb, noisy[300], bandwidth=s)
    ref = project(nb, noisy[300], bandwidth=s, solver="powell")
    assert ref.objective <= fast.objective * (1 + 1e-12)
    assert fast.objective <= 1.005 * ref.objective
    assert np.linalg.norm(fast.point - ref.point) <= 1e-3 * s


def test_objective_has_a_trivial_minimiser_far_from_the_data(rng):
    """Why the Powell search is bounded: moving the line away from all points zeroes the objective."""
    _, noisy, spacing = noisy_curve("circle", rng)
    s = 4.5 * spacing
    nb = ball(noisy, 200, 3 * s)
    fit = project(nb, noisy[200], bandwidth=s)
    far = Frame(fit.frame.origin + 100 * s * np.array([0.0, 0.0, 1.0]), fit.frame.direction)
    assert line_objective(nb, far, s) < 1e-12 * fit.objective


def test_warm_start_gives_the_same_answer(rng):
    _, noisy, spacing = noisy_curve("helix", rng)
    s = 4.5 * spacing
    nb = ball(noisy, 300, 3 * s)
    cold = project(nb, noisy[300], bandwidth=s)
    prev = project(ball(noisy, 299, 3 * s), noisy[299], bandwidth=s)
    warm = project(nb, noisy[300], bandwidth=s, init=prev.frame)
    np.testing.assert_allclose(warm.point, cold.point, atol=1e-9 * s)


# --- degenerate neighbourhoods: never NaN, never an exception, always flagged -------------


def test_identical_points_fall_back_to_their_mean():
    pts = np.tile([1.0, 2.0, 3.0], (6, 1))
    res = project(pts, [1.5, 2.0, 3.0], bandwidth=0.1)
    np.testing.assert_array_equal(res.point, [1.0, 2.0, 3.0])
    assert res.flags & Flag.FALLBACK_MEAN


def test_the_gain_of_a_mean_fallback_is_the_noise_variance_of_the_weighted_mean():
    """Identical points: the output is their weighted mean, whose 3-D noise variance is
    ``3 sigma**2 sum(b**2) / sum(b)**2`` (all Gaussian weights are equal here)."""
    pts = np.tile([1.0, 2.0, 3.0], (4, 1))
    assert project(pts, [1.5, 2.0, 3.0], bandwidth=0.1).gain == pytest.approx(3.0 / 4)
    b = np.array([1.0, 2.0, 0.5, 0.5])
    res = project(pts, [1.5, 2.0, 3.0], bandwidth=0.1, weights=b)
    assert res.flags & Flag.FALLBACK_MEAN
    assert res.gain == pytest.approx(3.0 * np.sum(b**2) / np.sum(b) ** 2, rel=1e-12)


def test_single_point_neighbourhood_returns_that_point():
    res = project([[0.0, 0.0, 0.0]], [0.01, 0.0, 0.0], bandwidth=0.1)
    np.testing.assert_array_equal(res.point, [0.0, 0.0, 0.0])
    assert res.flags & Flag.FALLBACK_MEAN


def test_two_points_lower_the_degree():
    res = project([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [0.5, 0.2, 0.0], bandwidth=1.0)
    np.testing.assert_allclose(res.point, [0.5, 0.0, 0.0], atol=1e-12)
    assert res.flags & Flag.FALLBACK_DEGREE
    assert np.isfinite(res.point).all()


def test_no_weighted_points_returns_the_raw_query():
    res = project(np.ones((4, 3)), [0.0, 0.0, 0.0], bandwidth=0.1, weights=np.zeros(4))
    np.testing.assert_array_equal(res.point, [0.0, 0.0, 0.0])
    assert res.flags & Flag.FALLBACK_RAW


def test_query_on_its_line_is_flagged_and_finite():
    s = np.linspace(0, 1, 11)
    line = np.column_stack([s, 0 * s, 0 * s])
    res = project(line, line[5], bandwidth=0.3)
    assert res.flags & Flag.FRAME_ARBITRARY
    np.testing.assert_allclose(res.point, line[5], atol=1e-15)


def test_far_query_does_not_underflow():
    s = np.linspace(0, 1, 11)
    line = np.column_stack([s, 0 * s, 0 * s])
    res = project(line, [0.5, 1e3, 0.0], bandwidth=0.01)
    assert np.isfinite(res.point).all()


def test_collinear_points_with_a_stationary_blob_query_stay_finite(rng):
    blob = rng.normal(0.0, 1e-3, (30, 3))
    res = project(blob, blob[10], bandwidth=0.01, times=np.arange(30) / 120, query_time=10 / 120)
    assert np.isfinite(res.point).all()
    assert np.linalg.norm(res.point - blob.mean(axis=0)) < np.linalg.norm(blob[10] - blob.mean(0))


@pytest.mark.parametrize("bandwidth", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_bandwidth_is_a_config_error(bandwidth):
    with pytest.raises(ConfigError, match="bandwidth"):
        project(np.zeros((3, 3)), np.zeros(3), bandwidth=bandwidth)


def test_bad_solver_is_a_config_error():
    with pytest.raises(ConfigError, match="solver"):
        project(np.zeros((3, 3)), np.zeros(3), bandwidth=1.0, solver="newton")


_S = np.linspace(-1.0, 1.0, 12)
_LINE = np.column_stack([_S, 2 * _S, 0 * _S])


@pytest.mark.parametrize(
    ("points", "query", "kw", "message"),
    [
        # 6 (x, y) rows were reshaped into 4 points of 3 and projected without a word
        (_LINE[:6, :2], np.zeros(3), {}, r"points must be an \(n, 3\) array"),
        (_LINE, np.zeros(2), {}, r"query must be an \(n, 3\) array"),
        (_LINE, _LINE[:2], {}, "query must be one point"),
        # numpy's "operands could not be broadcast together"
        (_LINE, _LINE[5], {"weights": np.ones(5)}, r"weights must have one value per point \(12\)"),
        (_LINE, _LINE[5], {"times": _S[:5], "query_time": 0.0}, "times must have one value"),
        # numpy's LinAlgError "Eigenvalues did not converge"
        (_LINE, [np.nan, 0.0, 0.0], {}, "must be finite"),
        (np.vstack([_LINE, [[np.inf, 0.0, 0.0]]]), _LINE[5], {}, "must be finite"),
        # a NaN time, or a NaN query time, gave a finite point, and a wrong one
        (
            _LINE,
            _LINE[5],
            {"times": np.where(_S > 0.5, np.nan, _S), "query_time": _S[5]},
            "times must be finite numbers of seconds",
        ),
        (_LINE, _LINE[5], {"times": _S, "query_time": np.nan}, "query_time must be a finite"),
        (
            _LINE,
            _LINE[5],
            {"times": _S, "query_time": _S[5], "time_end": np.nan},
            "time_end must be a finite",
        ),
        # numpy's UFuncTypeError "ufunc 'subtract' did not contain a loop"
        (_LINE, _LINE[5], {"times": _S, "query_time": "0.1"}, "query_time must be a finite"),
    ],
)
def test_bad_points_query_weights_and_times_are_one_config_error(points, query, kw, message):
    with pytest.raises(ConfigError, match=message):
        project(points, query, bandwidth=0.5, **kw)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        # TypeErrors from range() and from comparing a str with an int
        ({"degree": 1.5}, "degree must be a whole number >= 0, got 1.5"),
        ({"degree": "2"}, "degree must be a whole number >= 0"),
        ({"time_degree": 1.5, "times": _S, "query_time": 0.0}, "time_degree must be a whole"),
        # the weighted mean, flagged FALLBACK_MEAN, as if every point coincided
        ({"max_iter": 0}, "max_iter must be a whole number >= 1"),
        ({"tol": float("nan")}, "tol must be a non-negative number"),
        # numpy's LinAlgError; a negative weight was dropped as if it were 0
        ({"weights": np.full(12, np.inf)}, "weights must be finite non-negative"),
        ({"weights": -np.ones(12)}, "weights must be finite non-negative"),
    ],
)
def test_bad_degrees_iterations_and_weights_are_one_config_error(kw, message):
    with pytest.raises(ConfigError, match=message):
        project(_LINE, _LINE[5], bandwidth=0.5, **kw)


# --- the space-time extension: along-track noise ------------------------------------------


def test_temporal_fit_removes_along_track_noise_the_paper_keeps(rng):
    """A straight constant-speed track with noise only along it: the paper's projection keeps the
    noise, the temporal fit of the along-line coordinate removes most of it."""
    n = 400
    times = np.arange(n) / 120.0
    truth = np.column_stack([0.5 * times, 0 * times, 0 * times])
    noisy = truth.copy()
    noisy[:, 0] += rng.normal(0.0, 0.002, n)
    s = 0.02
    geo, timed = [], []
    for i in range(50, 350):
        sl = slice(i - 15, i + 16)
        geo.append(project(noisy[sl], noisy[i], bandwidth=s).point - truth[i])
        timed.append(
            project(noisy[sl], noisy[i], bandwidth=s, times=times[sl], query_time=times[i]).point
            - truth[i]
        )
    rms_geo = np.sqrt(np.mean(np.square(geo)))
    rms_timed = np.sqrt(np.mean(np.square(timed)))
    assert rms_geo == pytest.approx(np.sqrt(np.mean((noisy[50:350] - truth[50:350]) ** 2)))
    assert rms_timed < 0.35 * rms_geo


def test_cross_track_fit_on_time_is_a_weighted_polynomial_regression_per_axis(rng):
    """With every local coordinate fitted against time at one degree, the projection is
    rotation-equivariant in the frame, so it equals a per-axis weighted polynomial fit in
    time (numpy least squares) with the same weights: extra times spatial Gaussian."""
    n = 41
    tau = np.sort(rng.uniform(-0.15, 0.15, n))
    tau[n // 2] = 0.0
    path = np.column_stack([0.4 * tau, 0.3 * np.sin(6 * tau), 0.1 * np.cos(4 * tau)])
    pts = path + rng.normal(0.0, 0.002, path.shape)
    base = np.exp(-0.5 * (tau / 0.06) ** 2)
    query = pts[n // 2]
    s = 0.05
    for deg in (2, 4):
        res = project(
            pts,
            query,
            bandwidth=s,
            degree=deg,
            weights=base,
            times=tau,
            query_time=0.0,
            time_degree=deg,
            cross_on_time=True,
        )
        # the weights at the returned frame's origin, as the fit used them
        d = pts - res.frame.origin
        w = base * np.exp(-np.einsum("ij,ij->i", d, d) / (2 * s * s))
        v = np.vander(tau / 0.15, deg + 1, increasing=True)
        sw = np.sqrt(w)[:, None]
        coef = np.linalg.lstsq(v * sw, pts * sw, rcond=None)[0]
        np.testing.assert_allclose(res.point, coef[0], rtol=0, atol=1e-10)


def test_cross_track_fit_on_time_reproduces_a_quartic_path_exactly():
    """Noise-free positions that are quartic in time come back unchanged at degree 4
    (the along-line parametrisation cannot: the cross-track offset is then no polynomial
    in the along-line coordinate)."""
    tau = np.linspace(-0.2, 0.2, 61)
    path = np.column_stack([tau + tau**3, 2 * tau**2 - tau**4, 0.5 * tau**3 + 3 * tau**4])
    k = 37
    on_time = project(
        path,
        path[k],
        bandwidth=0.2,
        degree=4,
        times=tau,
        query_time=tau[k],
        time_degree=4,
        cross_on_time=True,
    )
    np.testing.assert_allclose(on_time.point, path[k], rtol=0, atol=1e-10)
    assert on_time.residual < 1e-20
    on_along = project(
        path, path[k], bandwidth=0.2, degree=4, times=tau, query_time=tau[k], time_degree=4
    )
    assert np.linalg.norm(on_along.point - path[k]) > 1e-6


@pytest.mark.parametrize("deg", [1, 2, 3])
def test_past_the_data_the_time_fits_continue_on_their_tangent(deg):
    """Beyond ``time_end`` (a dropout with nothing measured after it) each coordinate
    continues on its fitted polynomial's tangent at the last sample: noise-free positions
    of a polynomial path extrapolate to ``p(te) + p'(te) (t - te)``, not to ``p(t)``."""
    tau = np.linspace(-0.2, 0.0, 41)
    a = np.array([[0.1, -0.3, 0.2], [0.8, 0.5, -0.4], [2.0, -3.0, 1.5], [-4.0, 6.0, 5.0]])

    def path(t):
        return sum(a[j] * np.asarray(t)[..., None] ** j for j in range(deg + 1))

    def speed(t):
        return sum(j * a[j] * t ** (j - 1) for j in range(1, deg + 1))

    pts = path(tau)
    for ahead in (0.01, 0.05, 0.1):
        res = project(
            pts,
            pts[-1],
            bandwidth=0.3,
            degree=deg,
            times=tau,
            query_time=ahead,
            time_degree=deg,
            cross_on_time=True,
            time_end=0.0,
        )
        np.testing.assert_allclose(res.point, pts[-1] + speed(0.0) * ahead, rtol=0, atol=1e-10)
        assert res.residual < 1e-20
        plain = project(
            pts, pts[-1], bandwidth=0.3, degree=deg, times=tau, query_time=ahead,
            time_degree=deg, cross_on_time=True,
        )  # fmt: skip
        np.testing.assert_allclose(plain.point, path(ahead), rtol=0, atol=1e-10)


def test_time_end_at_or_after_the_query_changes_nothing(rng):
    tau = np.sort(rng.uniform(-0.1, 0.1, 30))
    pts = np.column_stack([tau, np.sin(5 * tau), tau**2]) + rng.normal(0, 0.001, (30, 3))
    kw = {"bandwidth": 0.05, "degree": 2, "times": tau, "query_time": 0.0, "time_degree": 2}
    plain = project(pts, pts[15], bias_test=True, **kw)
    assert plain.bias_gap > 0.0
    for end in (0.0, 0.05):
        res = project(pts, pts[15], time_end=end, bias_test=True, **kw)
        np.testing.assert_array_equal(res.point, plain.point)
        assert res.gain == plain.gain
        # nothing is extrapolated, so the bias test is made as without time_end
        assert (res.bias_shift, res.bias_gap) == (plain.bias_shift, plain.bias_gap)


def test_the_gain_of_a_tangent_extrapolation_is_its_noise_variance(rng):
    """The gain reported past ``time_end`` is the variance (in noise variances, summed
    over the axes) of the tangent's value, as the scale tests take it: checked against
    2000 noise draws."""
    tau = np.linspace(-0.12, 0.0, 25)
    base = np.exp(-0.5 * ((tau - 0.03) / 0.05) ** 2)
    path = np.column_stack([0.5 * tau, 0.2 * np.sin(8 * tau), 0.3 * tau**2])
    sigma = 0.001
    kw = {"bandwidth": 0.5, "degree": 2, "weights": base, "times": tau, "query_time": 0.03}
    kw |= {"time_degree": 2, "cross_on_time": True, "time_end": 0.0}
    gains, points = [], []
    for _ in range(2000):
        pts = path + rng.normal(0.0, sigma, path.shape)
        res = project(pts, pts[-1], **kw)
        gains.append(res.gain)
        points.append(res.point)
    spread = np.sum(np.var(np.array(points), axis=0)) / sigma**2
    assert np.ptp(gains) < 0.01 * np.mean(gains)  # the spatial weights hardly move it
    assert spread == pytest.approx(np.mean(gains), rel=0.1)
    assert np.mean(gains) > 3.0  # an extrapolation is noisier than a raw sample


def test_bias_test_is_the_shift_of_the_along_fit_one_degree_up_and_its_gain_gap(rng):
    """``bias_test``: the along-line coordinate fitted in time at ``time_degree + 1`` too,
    at the same weights and frame; ``bias_shift`` is the change of its value at the query
    and ``bias_gap`` the change of the noise gain (numpy least squares and the fit's
    equivalent kernel, computed here from the returned frame)."""
    n = 30
    tau = np.sort(rng.uniform(-0.25, 0.0, n))
    tau[-1] = 0.0  # a causal window: the query is its newest sample
    u = np.array([2.0, 1.0, -2.0]) / 3.0
    along = 0.8 * tau + 3.0 * tau**2 + 40.0 * tau**3  # a jerk the quadratic misses
    path = along[:, None] * u + 0.05 * np.column_stack([tau**2, 0 * tau, -(tau**2)])
    pts = path + rng.normal(0.0, 0.001, path.shape)
    base = np.exp(-0.5 * (tau / 0.08) ** 2)
    s = 0.05
    kw = {"bandwidth": s, "weights": base, "times": tau, "query_time": 0.0, "time_degree": 2}
    res = project(pts, pts[-1], bias_test=True, **kw)
    plain = project(pts, pts[-1], **kw)
    np.testing.assert_array_equal(res.point, plain.point)  # the test changes no output
    assert plain.bias_shift == 0.0
    assert plain.bias_gap == 0.0
    d = pts - res.frame.origin
    w = base * np.exp(-np.einsum("ij,ij->i", d, d) / (2 * s * s))
    t_along = d @ res.frame.direction
    fits = []
    for deg in (2, 3):
        v = np.vander(tau / 0.25, deg + 1, increasing=True) * np.sqrt(w)[:, None]
        ell = np.linalg.pinv(v)[0] * np.sqrt(w)  # value at tau = 0 as weights on the samples
        fits.append((ell @ t_along, ell @ ell))
    assert res.bias_shift == pytest.approx(fits[1][0] - fits[0][0], rel=1e-9, abs=1e-13)
    assert res.bias_gap == pytest.approx(fits[1][1] - fits[0][1], rel=1e-9)
    assert abs(res.bias_shift) > 2 * 0.001 * np.sqrt(res.bias_gap)  # the jerk shows
    # degree 3 falls back on three samples: no test
    short = {**kw, "weights": base[-3:], "times": tau[-3:]}
    few = project(pts[-3:], pts[-1], bias_test=True, **short)
    assert few.bias_gap == 0.0
