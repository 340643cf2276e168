"""Geometric smoothing of curves and point sets with the MLS projection (the paper's use case).

No timestamps: every point is projected onto the MLS curve of its spatial
neighbourhood.  Ordered polylines take their neighbourhoods along the chain
(so a path that passes near itself is not mixed); unordered point sets take
them from a k-d tree.  Marked sharp corners split the curve: no neighbourhood
reaches across a corner, and the corner points stay where they are.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from mlsstream.config import check_bandwidth, is_number
from mlsstream.errors import ConfigError
from mlsstream.mls import Solver, project
from mlsstream.sample import Flag, FloatArray, as_points

#: Neighbourhood radius in bandwidths: weights beyond it are below exp(-4.5) = 1.1 %.
DEFAULT_CUTOFF = 3.0
#: Consecutive out-of-radius points that end an ordered neighbourhood walk.
_MAX_MISSES = 3

_MULTIPLE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*[xX]\s*$")


@dataclass(frozen=True)
class SmoothResult:
    """Output of :func:`smooth`.

    Attributes
    ----------
    points : (n, 3) ndarray
        Smoothed positions in metres, same rows and order as the input;
        rows that were NaN on input stay NaN.
    flags : (n,) ndarray of int
        Per-row :class:`~mlsstream.sample.Flag` values.
    bandwidth : float
        The bandwidth used, metres (resolved from a ``"Kx"`` multiple if given).
    spacing : float
        The median point spacing, metres.
    counts : dict
        ``{"missing": ..., "fallback": ..., "corners": ...}``.
    """

    points: FloatArray
    flags: npt.NDArray[np.int64]
    bandwidth: float
    spacing: float
    counts: dict[str, int] = field(default_factory=dict)


def median_spacing(points: npt.ArrayLike, *, ordered: bool = True) -> float:
    """Median point spacing in metres.

    Ordered curves use the distance between consecutive points, unordered
    sets the distance of each point to its nearest neighbour.  NaN rows are
    ignored.  Returns 0.0 when fewer than two finite points exist.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if p.shape[0] < 2:
        return 0.0
    if ordered:
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    else:
        d, _ = cKDTree(p).query(p, k=2)
        d = d[:, 1]
    d = d[d > 0.0]
    return float(np.median(d)) if d.size else 0.0


def resolve_bandwidth(bandwidth: float | str, spacing: float) -> float:
    """Turn a bandwidth given in metres or as ``"Kx"`` (K times the median spacing) into metres.

    Raises
    ------
    ConfigError
        The value is not positive, not a number, or the spacing is zero for a multiple.

    Examples
    --------
    >>> resolve_bandwidth("4.5x", 0.002)
    0.009
    >>> resolve_bandwidth(0.01, 0.002)
    0.01
    """
    if isinstance(bandwidth, str):
        m = _MULTIPLE.match(bandwidth)
        if m:
            k = float(m.group(1))
            if not k > 0.0:
                raise ConfigError(f"bandwidth multiple must be positive, got {bandwidth!r}")
            if not spacing > 0.0:
                raise ConfigError(
                    "bandwidth given as a multiple of the point spacing, "
                    "but the points have zero spacing"
                )
            return round(k * spacing, 15)
        with contextlib.suppress(ValueError):  # not a number: refused below
            bandwidth = float(bandwidth)
    if is_number(bandwidth):  # (None or a list escaped as float()'s TypeError)
        return check_bandwidth(bandwidth)
    raise ConfigError(
        f"bandwidth must be metres (e.g. 0.01) or a multiple of the "
        f"median spacing (e.g. 4.5x), got {bandwidth!r}"
    )


def _chain_neighbours(p: FloatArray, i: int, lo: int, hi: int, radius: float) -> npt.NDArray:
    """Indices in ``[lo, hi]`` reachable from ``i`` along the chain while within ``radius``."""
    r = p[i]
    r2 = radius * radius
    found = [i]
    for step in (-1, 1):
        misses = 0
        j = i + step
        while lo <= j <= hi and misses < _MAX_MISSES:
            d = p[j] - r
            if d @ d <= r2:
                found.append(j)
                misses = 0
            else:
                misses += 1
            j += step
    return np.sort(np.array(found))


def _branch_labels(p: FloatArray, corner: int, members: npt.NDArray) -> npt.NDArray:
    """Split points near an unordered corner into its two branches (2-means on directions)."""
    d = p[members] - p[corner]
    norm = np.linalg.norm(d, axis=1)
    norm[norm == 0.0] = 1.0
    dirs = d / norm[:, None]
    a = dirs[np.argmax(norm)]
    b = dirs[np.argmin(dirs @ a)]
    labels = np.zeros(len(members), dtype=np.int8)
    for _ in range(20):
        new = (dirs @ b > dirs @ a).astype(np.int8)
        if np.array_equal(new, labels) and _ > 0:
            break
        labels = new
        if labels.all() or not labels.any():
            break
        a = dirs[labels == 0].mean(axis=0)
        b = dirs[labels == 1].mean(axis=0)
        a /= np.linalg.norm(a) or 1.0
        b /= np.linalg.norm(b) or 1.0
    return labels


def _corner_indices_ordered(corners: Sequence[int], n: int) -> list[int]:
    out = set()
    for c in corners:
        try:
            whole = not isinstance(c, bool) and float(c).is_integer()
        except (TypeError, ValueError):
            whole = False
        if not whole:
            raise ConfigError(f"corner indices must be whole numbers, got {c!r}")
        ci = int(c)
        if not -n <= ci < n:
            raise ConfigError(f"corner index must be within 0..{n - 1}, got {c}")
        out.add(ci % n)
    return sorted(out)


def smooth(
    points: npt.ArrayLike,
    *,
    bandwidth: float | str = "4.5x",
    degree: int = 2,
    ordered: bool = True,
    closed: bool = False,
    corners: Sequence[int] | npt.ArrayLike | None = None,
    solver: Solver = "fast",
    cutoff: float = DEFAULT_CUTOFF,
) -> SmoothResult:
    """Smooth an ordered polyline or an unordered point set with the MLS projection.

    Parameters
    ----------
    points : (n, 3) array_like
        Positions in metres.  Rows with a NaN or inf coordinate are carried
        through as NaN, flagged ``MISSING``, and never used as neighbours.
    bandwidth : float or str
        Gaussian standard deviation in metres, or ``"Kx"``: K times the median
        point spacing (the paper uses 2.5x, 4.5x and 6.5x).
    degree : int
        Degree of the local cross-track polynomial (the paper: 2).
    ordered : bool
        True for a polyline (neighbourhoods along the chain), False for an
        unordered set (neighbourhoods from a k-d tree; row order is irrelevant).
    closed : bool
        For ordered input: the last point connects back to the first.
    corners : sequence of int, or (k, 3) array_like, optional
        Sharp corners.  Ordered input: row indices.  Unordered input:
        coordinates, each snapped to the nearest finite point.  No
        neighbourhood mixes points across a corner; corner points stay put.
    solver : {"fast", "powell"}
        Reference-line solver of :func:`mlsstream.mls.project`.
    cutoff : float
        Neighbourhood radius in bandwidths.

    Returns
    -------
    SmoothResult

    Examples
    --------
    >>> s = np.linspace(0.0, 1.0, 50)
    >>> line = np.column_stack([s, s, s])
    >>> bool(np.allclose(smooth(line, bandwidth=0.1).points, line))
    True
    """
    p_all = as_points(points).copy()
    n = p_all.shape[0]
    if not (is_number(cutoff) and cutoff > 0.0):
        raise ConfigError(f"cutoff must be a positive number of bandwidths, got {cutoff!r}")
    if corners is not None and np.ndim(corners) == 0:  # (len() of it was a TypeError)
        raise ConfigError(
            f"corners must be a sequence of row indices or an (n, 3) array, got {corners!r}"
        )
    if isinstance(degree, bool) or not isinstance(degree, int | np.integer) or degree < 0:
        raise ConfigError(f"degree must be a whole number >= 0, got {degree!r}")
    finite = np.isfinite(p_all).all(axis=1)
    idx = np.flatnonzero(finite)
    if idx.size < 2:
        raise ConfigError(f"need at least 2 finite points to smooth, got {idx.size}")
    p = p_all[idx]
    m = p.shape[0]
    spacing = median_spacing(p, ordered=ordered)
    s = resolve_bandwidth(bandwidth, spacing)
    radius = cutoff * s

    flags = np.zeros(n, dtype=np.int64)
    flags[~finite] = int(Flag.MISSING)
    out = np.full((n, 3), np.nan)

    # Corners, as indices into the finite points p.
    corner_set: list[int] = []
    if corners is not None and len(corners) > 0:
        if ordered:
            where = np.full(n, -1)
            where[idx] = np.arange(m)
            for c in _corner_indices_ordered(corners, n):  # type: ignore[arg-type]
                if where[c] < 0:
                    raise ConfigError(f"corner index {c} points at a row with no position")
                corner_set.append(int(where[c]))
        else:
            cpts = as_points(corners, "corners")  # unordered: coordinates, not indices
            if not np.isfinite(cpts).all():
                raise ConfigError("corners must be finite x, y, z coordinates in metres")
            _, near = cKDTree(p).query(cpts)
            corner_set = sorted({int(k) for k in np.atleast_1d(near)})

    smoothed = np.empty((m, 3))
    sflags = np.zeros(m, dtype=np.int64)
    is_corner = np.zeros(m, dtype=bool)
    is_corner[corner_set] = True

    if ordered:
        neighbourhoods = _ordered_neighbourhoods(p, radius, closed, corner_set)
    else:
        neighbourhoods = _unordered_neighbourhoods(p, radius, corner_set)

    for i in range(m):
        if is_corner[i]:
            smoothed[i] = p[i]
            sflags[i] = int(Flag.CORNER)
            continue
        nb = neighbourhoods(i)
        res = project(p[nb], p[i], bandwidth=s, degree=degree, solver=solver)
        smoothed[i] = res.point
        sflags[i] = int(res.flags & ~Flag.FRAME_ARBITRARY)
    out[idx] = smoothed
    flags[idx] = sflags
    fallback = int(
        np.count_nonzero(
            sflags & int(Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW)
        )
    )
    return SmoothResult(
        out,
        flags,
        s,
        spacing,
        {"missing": int(n - m), "fallback": fallback, "corners": len(corner_set)},
    )


def _ordered_neighbourhoods(p: FloatArray, radius: float, closed: bool, corners: list[int]):
    """Neighbourhood function for a polyline, confined to the piece between corners."""
    m = p.shape[0]
    if closed:
        # Unroll the loop three times so that neighbourhoods wrap; map back modulo m.
        ext = np.concatenate([p, p, p])
        cset = sorted(corners)

        def piece(i: int) -> tuple[int, int]:
            j = i + m
            if not cset:
                return j - m // 2, j + (m - 1) // 2
            lo = max(c + k * m for k in range(3) for c in cset if c + k * m <= j)
            hi = min(c + k * m for k in range(3) for c in cset if c + k * m >= j)
            return lo, hi

        def nb(i: int) -> npt.NDArray:
            lo, hi = piece(i)
            return np.unique(_chain_neighbours(ext, i + m, lo, hi, radius) % m)

        return nb

    bounds = sorted({0, m - 1, *corners})

    def nb(i: int) -> npt.NDArray:
        # the piece [bounds[k - 1], bounds[k]] holding i; the last point ends the last piece
        k = min(int(np.searchsorted(bounds, i, side="right")), len(bounds) - 1)
        return _chain_neighbours(p, i, bounds[k - 1], bounds[k], radius)

    return nb


def _unordered_neighbourhoods(p: FloatArray, radius: float, corners: list[int]):
    """Neighbourhood function for a point set: a k-d tree ball, minus the far branch of any corner."""
    tree = cKDTree(p)
    balls = tree.query_ball_point(p, radius)
    corner_info = []
    for c in corners:
        members = np.array(
            sorted(set(tree.query_ball_point(p[c], 2.0 * radius)) - set(corners)), dtype=np.int64
        )
        if members.size == 0:
            continue
        label = np.full(p.shape[0], -1, dtype=np.int8)
        label[members] = _branch_labels(p, c, members)
        corner_info.append(label)

    def nb(i: int) -> npt.NDArray:
        ball = np.array(sorted(balls[i]), dtype=np.int64)
        keep = np.ones(ball.size, dtype=bool)
        for label in corner_info:
            li = label[i]
            if li < 0:
                continue
            lb = label[ball]
            keep &= (lb < 0) | (lb == li)
        return ball[keep]

    return nb
