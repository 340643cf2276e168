"""Geometric smoothing of curves and point sets: the paper's figures, corners, unordered input."""

from __future__ import annotations

import numpy as np
import pytest

from mlsstream.errors import ConfigError
from mlsstream.geometric import median_spacing, resolve_bandwidth, smooth
from mlsstream.mls import project
from mlsstream.sample import Flag


def noisy_circle(rng, n=300, noise=0.02):
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    clean = np.column_stack([np.cos(th), np.sin(th), 0 * th])
    return clean, clean + rng.normal(0.0, noise, clean.shape)


def radial_error(points):
    return float(
        np.mean(np.abs(np.linalg.norm(points[:, :2], axis=1) - 1.0) + np.abs(points[:, 2]))
    )


def rectangle(per_side=50):
    corners = np.array([[0, 0, 0], [1, 0, 0], [1, 0.6, 0], [0, 0.6, 0]], dtype=float)
    pts, index = [], []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        index.append(len(pts))
        pts.extend(a + f * (b - a) for f in np.linspace(0, 1, per_side, endpoint=False))
    return np.array(pts), index, corners


def roughness(points, k=2):
    """Mean distance of each point from the chord of its k-th neighbours on both sides.

    Cross-track wiggle; unlike squared second differences it ignores shifts along the curve,
    which the geometric projection by design leaves alone.
    """
    a, b, c = points[: -2 * k], points[k:-k], points[2 * k :]
    u = (c - a) / np.linalg.norm(c - a, axis=1)[:, None]
    d = b - a
    d -= np.sum(d * u, axis=1)[:, None] * u
    return float(np.mean(np.linalg.norm(d, axis=1)))


@pytest.mark.parametrize("ordered", [True, False])
def test_fig3_noisy_circle_is_pulled_onto_the_circle(rng, ordered):
    _, noisy = noisy_circle(rng)
    out = smooth(noisy, bandwidth="4.5x", ordered=ordered, closed=ordered)
    assert radial_error(out.points) * 3 <= radial_error(noisy)
    assert out.counts == {"missing": 0, "fallback": 0, "corners": 0}


def _ball_reference(points, bandwidth, cutoff=3.0):
    """Each point projected against every point within ``cutoff`` bandwidths (the chain
    neighbourhood, where the curve never comes back near itself)."""
    return np.array([
        project(points[np.linalg.norm(points - r, axis=1) <= cutoff * bandwidth], r,
                bandwidth=bandwidth).point
        for r in points
    ])  # fmt: skip


def test_every_point_of_an_open_polyline_is_smoothed_the_last_one_too(rng):
    """The last point's piece of the chain was [n - 1, n - 1]: it was left raw and
    flagged FALLBACK_MEAN, while the first point was smoothed."""
    s = np.linspace(0.0, 1.0, 101)
    clean = np.column_stack([s, 2 * s, 0.3 * s**2])
    noisy = clean + rng.normal(0.0, 0.003, clean.shape)
    out = smooth(noisy, bandwidth=0.05)
    np.testing.assert_allclose(out.points, _ball_reference(noisy, 0.05), rtol=0, atol=1e-12)
    assert out.counts == {"missing": 0, "fallback": 0, "corners": 0}
    assert np.linalg.norm(out.points[-1] - noisy[-1]) > 0.0


def test_a_small_closed_loop_takes_every_point_within_reach():
    """A loop shorter than the reach: each neighbourhood wraps to the whole loop."""
    rng = np.random.default_rng(3)
    th = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    loop = 0.1 * np.column_stack([np.cos(th), np.sin(th), 0 * th])
    loop += rng.normal(0.0, 0.005, loop.shape)
    out = smooth(loop, bandwidth=0.08, closed=True)
    np.testing.assert_allclose(out.points, _ball_reference(loop, 0.08), rtol=0, atol=1e-12)


def test_flags_and_fallback_count_of_a_line_and_a_lone_point():
    """A noise-free line: every query lies on its line (FRAME_ARBITRARY, informational, is
    not reported); a point beyond reach of the others falls back to itself, and is counted."""
    s = np.linspace(0.0, 1.0, 51)
    line = np.column_stack([s, 2 * s, -s])
    out = smooth(line, bandwidth=0.05)
    np.testing.assert_allclose(out.points, line, atol=1e-12)
    assert not out.flags.any()
    lone = smooth(np.vstack([line, [5.0, 5.0, 5.0]]), bandwidth=0.05)
    assert lone.flags[-1] == int(Flag.FALLBACK_MEAN)
    assert not lone.flags[:-1].any()
    assert lone.counts["fallback"] == 1


def test_fig5_space_curve_gets_smoother_as_the_bandwidth_grows(rng):
    t = np.linspace(0, 3 * np.pi, 1500)
    clean = np.column_stack([np.cos(t), np.sin(2 * t) * 0.5, 0.3 * t])
    spacing = median_spacing(clean)
    noisy = clean + rng.normal(0.0, 0.7 * spacing, clean.shape)
    rough = [roughness(noisy)]
    for k in (2.5, 4.5, 6.5):
        rough.append(roughness(smooth(noisy, bandwidth=f"{k}x").points))
    assert rough[0] > 10 * rough[1]
    assert rough[1] > 1.5 * rough[2]
    assert rough[2] > rough[3] >= 0.9 * roughness(clean)


def test_marked_corners_of_a_noisy_rectangle_stay_sharp_and_unmarked_ones_round(rng):
    clean, index, _ = rectangle()
    noise = 0.004
    noisy = clean + rng.normal(0.0, noise, clean.shape)
    marked = smooth(noisy, bandwidth="4.5x", closed=True, corners=index)
    plain = smooth(noisy, bandwidth="4.5x", closed=True)
    n = len(clean)
    near = np.concatenate([np.arange(c - 2, c + 3) % n for c in index])
    err_marked = np.linalg.norm(marked.points[near] - clean[near], axis=1)
    err_plain = np.linalg.norm(plain.points[near] - clean[near], axis=1)
    # Marked: every point near a corner within the noise level (3-D noise norm ~ 1.6 sigma).
    assert err_marked.max() < 4 * noise
    # Corner points stay put.
    np.testing.assert_array_equal(marked.points[index], noisy[index])
    assert all(marked.flags[i] & Flag.CORNER for i in index)
    # Unmarked: the corners are rounded, well beyond the noise.
    corner_err_plain = np.linalg.norm(plain.points[index] - clean[index], axis=1)
    assert corner_err_plain.min() > 4 * noise
    assert err_plain.mean() > 2 * err_marked.mean()


def test_unordered_rectangle_with_corner_coordinates_keeps_corners(rng):
    clean, index, corners = rectangle()
    noise = 0.004
    noisy = clean + rng.normal(0.0, noise, clean.shape)
    perm = rng.permutation(len(clean))
    marked = smooth(noisy[perm], bandwidth="4.5x", ordered=False, corners=corners)
    inverse = np.argsort(perm)
    out = marked.points[inverse]
    n = len(clean)
    near = np.concatenate([np.arange(c - 2, c + 3) % n for c in index])
    assert np.linalg.norm(out[near] - clean[near], axis=1).max() < 4 * noise
    plain = smooth(noisy[perm], bandwidth="4.5x", ordered=False).points[inverse]
    assert np.linalg.norm(plain[index] - clean[index], axis=1).min() > 4 * noise


def test_shuffling_an_unordered_point_set_changes_no_output_point(rng):
    _, noisy = noisy_circle(rng, n=250)
    base = smooth(noisy, bandwidth="4.5x", ordered=False).points
    for _ in range(3):
        perm = rng.permutation(len(noisy))
        shuffled = smooth(noisy[perm], bandwidth="4.5x", ordered=False).points
        np.testing.assert_allclose(shuffled, base[perm], rtol=0, atol=1e-9)


def test_ordered_neighbourhoods_do_not_mix_a_path_that_passes_near_itself(rng):
    """Two parallel passes 2 bandwidths apart (inside the 3-bandwidth neighbourhood radius):
    ordered smoothing keeps them apart away from the hairpin; unordered smoothing mixes them."""
    x = np.linspace(0, 1, 200)
    out_pass = np.column_stack([x, 0 * x, 0 * x])
    back_pass = np.column_stack([x[::-1], 0 * x + 0.02, 0 * x])
    path = np.vstack([out_pass, back_pass])
    away = np.concatenate([path[:, 0] < 0.9])
    ordered = smooth(path, bandwidth=0.01, ordered=True).points
    np.testing.assert_allclose(ordered[away], path[away], atol=1e-9)
    mixed = smooth(path, bandwidth=0.01, ordered=False).points
    assert np.abs(mixed[away, 1] - path[away, 1]).max() > 1e-3


def test_nan_rows_are_carried_through_and_not_used_as_neighbours(rng):
    _clean, noisy = noisy_circle(rng, n=200)
    with_nan = noisy.copy()
    with_nan[[10, 50, 51]] = np.nan
    res = smooth(with_nan, bandwidth=0.05)
    assert np.isnan(res.points[[10, 50, 51]]).all()
    assert np.isfinite(np.delete(res.points, [10, 50, 51], axis=0)).all()
    assert res.counts["missing"] == 3
    assert all(res.flags[i] & Flag.MISSING for i in (10, 50, 51))


def test_bandwidth_multiples_and_errors():
    assert resolve_bandwidth("2.5x", 0.004) == pytest.approx(0.01)
    assert resolve_bandwidth("0.02", 1.0) == 0.02
    for bad in ("0x", "-1", "abc", 0.0, float("nan")):
        with pytest.raises(ConfigError, match="bandwidth"):
            resolve_bandwidth(bad, 0.01)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        # float()'s TypeError: "argument must be a string or a real number, not 'NoneType'"
        ({"bandwidth": None}, r"bandwidth must be metres .* or a multiple"),
        ({"bandwidth": [0.01]}, r"bandwidth must be metres .* or a multiple"),
        # "'>' not supported between instances of 'str' and 'float'"
        ({"cutoff": "3"}, "cutoff must be a positive number of bandwidths"),
        ({"cutoff": None}, "cutoff must be a positive number of bandwidths"),
        # "object of type 'int' has no len()"
        ({"corners": 5}, "corners must be a sequence of row indices"),
        ({"corners": np.int64(5), "ordered": False}, "corners must be a sequence"),
    ],
)
def test_arguments_of_the_wrong_type_are_one_config_error(kw, message):
    s = np.linspace(0.0, 1.0, 50)
    with pytest.raises(ConfigError, match=message):
        smooth(np.column_stack([s, s * s, 0 * s]), **kw)


def test_too_few_points_is_a_config_error():
    with pytest.raises(ConfigError, match="at least 2"):
        smooth([[0.0, 0.0, 0.0]], bandwidth=0.1)


def test_two_points_smooth_without_nan():
    res = smooth([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], bandwidth=1.0)
    assert np.isfinite(res.points).all()
