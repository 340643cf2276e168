"""The moving-least-squares (MLS) projection for space curves: pure numerics.

This module implements the four steps of "Smoothing Space Curves with the MLS
Projection" for one query point ``r`` against a neighbourhood of points
``p_i``, and the space-time extension that timed tracker streams need.

Legend (the paper's symbols, used in private code):

``r``
    the query point, shape (3,), metres.
``q``
    the foot of ``r`` on the local reference line, so ``(r - q)`` is
    perpendicular to ``u``.
``u``
    the unit direction of the reference line.
``theta(d)``
    the Gaussian weight ``exp(-d**2 / (2 s**2))`` of a point at distance
    ``d`` from ``q``; ``s`` is the ``bandwidth`` (a standard deviation in
    metres).  The paper writes ``exp(-d**2 / h)``, so ``h = 2 s**2`` (square
    metres).

Steps for one query:

1. reference line: minimise ``sum_i ||(p_i - q) - <p_i - q, u> u||**2
   theta(||p_i - q||)`` over ``u`` and ``q``;
2. local orthonormal frame ``u``, ``(r - q)/|r - q|``, ``u x (r - q)/|r - q|``
   with origin ``q``;
3. weighted least-squares parametric quadratic ``g(t) = (t, v(t), w(t))`` in
   that frame, with the weights ``theta``;
4. the projection is ``g(0)`` mapped back to world coordinates.

The paper leaves the along-line coordinate of ``r`` as it is (``t = 0``), so
noise along the direction of motion survives.  With ``times`` given, the
along-line coordinates of the neighbours are also regressed on their
timestamps (same weights, degree ``time_degree``) and the curve is evaluated
at the fitted coordinate ``t*`` for ``query_time``:
``q + t* u + v(t*) e2 + w(t*) e3``.

Two solvers find the reference line.  ``"fast"`` (the default) starts from
the weighted principal axis through the weighted centroid and iterates the
fixed point "weights from q, weighted PCA line, q = foot of r on it"; it can
never drift away from the data.  ``"powell"`` minimises the paper's objective
over its four degrees of freedom (two angles for ``u``, two offsets of ``q``
in the plane through ``r`` perpendicular to ``u``) with scipy's Powell
method, started from the fast solution and bounded to within one bandwidth of
``r``: the objective has a trivial minimiser at infinity (all weights
vanish), so an unbounded search is never correct.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize

from mlsstream.config import check_bandwidth, is_number, is_whole
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, FloatArray, as_points, as_times

Solver = Literal["fast", "powell"]

#: Relative tolerance of the fixed-point iteration on ``q``, in bandwidths: it stops when
#: a step is below this.  The iteration contracts by about 100 per step (measured: median
#: step ratio 0.008), so the point left is ~1e-7 bandwidths from the fixed point (under a
#: nanometre at millimetre bandwidths); 1e-8 cost 1.5 more iterations for nothing.
DEFAULT_TOL = 1e-5
#: Iteration cap of the fixed-point solver.
DEFAULT_MAX_ITER = 100
#: Largest weighted variance (in bandwidths squared) below which points count as identical.
_IDENTICAL_VAR = 1e-24
#: Relative rounding of a weighted centroid: variances below (this * |coordinates|)**2 are zero.
_ROUNDING = 64 * float(np.finfo(np.float64).eps)
#: Distance of ``r`` from its line (in bandwidths) below which the frame's second axis is undefined.
_ON_LINE = 1e-12
#: Normal-matrix eigenvalues below this fraction of the largest make a polynomial fit rank deficient.
_RCOND = 1e-12


class Frame(NamedTuple):
    """A local reference line: ``origin`` q (3,) and unit ``direction`` u (3,), metres."""

    origin: FloatArray
    direction: FloatArray


class Projection(NamedTuple):
    """Result of :func:`project`.

    Attributes
    ----------
    point : (3,) ndarray
        The projected (smoothed) position, metres.
    frame : Frame
        The reference line; pass it back as ``init`` to warm-start a nearby query.
    iterations : int
        Fixed-point iterations (``"fast"``) or objective evaluations (``"powell"``).
    flags : Flag
        ``Flag(0)``, or the fallbacks taken (``FALLBACK_DEGREE``, ``FALLBACK_MEAN``,
        ``FALLBACK_RAW``, ``FRAME_ARBITRARY``).
    objective : float
        The paper's reference-line objective at the returned frame (square metres).
    along : float
        The along-line coordinate ``t*`` at which the local curve was evaluated
        (0 without ``times``), metres from ``q``.
    gain : float
        Noise gain: for independent isotropic input noise of per-axis variance
        ``sigma**2`` (and weights that do not depend on it), the output's 3-D
        error variance is about ``sigma**2 * gain``.  Without ``times`` the
        along-line noise passes unchanged and contributes 1.
    residual : float
        Weighted mean squared distance (m**2) of the points from the fitted
        local curve (cross-track, plus along-track against time when timed):
        about ``3 sigma**2`` (``2 sigma**2`` untimed) when the local model fits.
    bias_shift : float
        With ``bias_test``: how far (metres, along the line) a fit of the
        along-line coordinate with one degree more moves ``t*``; else 0.
    bias_gap : float
        Its noise gain less the fit's: with the same weights the two fits are
        nested, so for independent noise of per-axis variance ``sigma**2``
        ``bias_shift`` has variance ``sigma**2 * bias_gap`` when the lower
        degree is unbiased at the query.  0 when not computed (no
        ``bias_test``, or the higher degree fell back).
    """

    point: FloatArray
    frame: Frame
    iterations: int
    flags: Flag
    objective: float
    along: float
    gain: float
    residual: float
    bias_shift: float = 0.0
    bias_gap: float = 0.0


def gaussian_weights(sq_dist: npt.ArrayLike, bandwidth: float) -> FloatArray:
    """Gaussian weights ``exp(-d**2 / (2 s**2))`` of squared distances ``d**2`` (m**2).

    Examples
    --------
    >>> gaussian_weights([0.0, 4.0], 2.0).round(4).tolist()
    [1.0, 0.6065]
    """
    return np.exp(-np.asarray(sq_dist, dtype=np.float64) / (2.0 * bandwidth * bandwidth))


def line_objective(
    points: npt.ArrayLike,
    frame: Frame,
    bandwidth: float,
    weights: npt.ArrayLike | None = None,
) -> float:
    """The paper's reference-line objective, in square metres.

    ``sum_i b_i ||(p_i - q) - <p_i - q, u> u||**2 theta(||p_i - q||)``, where
    ``b_i`` are the optional extra ``weights`` (1 by default).
    """
    p = np.asarray(points, dtype=np.float64)
    d = p - frame.origin
    along = d @ frame.direction
    perp_sq = np.einsum("ij,ij->i", d, d) - along * along
    w = gaussian_weights(np.einsum("ij,ij->i", d, d), bandwidth)
    if weights is not None:
        w = w * np.asarray(weights, dtype=np.float64)
    return float(np.dot(w, np.maximum(perp_sq, 0.0)))


def _weights_from(p: FloatArray, q: FloatArray, bandwidth: float, base: FloatArray | None):
    """Gaussian weights about ``q`` rescaled so the nearest point has weight 1.

    Rescaling by a constant changes no weighted mean or fit, and keeps the
    weights from underflowing when every point is many bandwidths away.
    """
    d = p - q
    sq = np.einsum("ij,ij->i", d, d)
    w = np.exp(-(sq - sq.min()) / (2.0 * bandwidth * bandwidth))
    if base is not None:
        w = w * base
    return w


def _fast_line(
    p: FloatArray,
    r: FloatArray,
    bandwidth: float,
    base: FloatArray | None,
    init: Frame | None,
    tol: float,
    max_iter: int,
) -> tuple[Frame | None, FloatArray, int]:
    """Fixed-point reference line.  Returns (frame or None if all points coincide, weights, iters)."""
    if init is None:
        q = r.copy()
    else:
        u0 = init.direction
        q = init.origin + np.dot(r - init.origin, u0) * u0
    frame: Frame | None = None
    w = _weights_from(p, q, bandwidth, base)
    for it in range(1, max_iter + 1):
        total = w.sum()
        c = (w @ p) / total
        d = p - c
        cov = (d * w[:, None]).T @ d / total
        evals, evecs = np.linalg.eigh(cov)
        floor = _IDENTICAL_VAR * bandwidth * bandwidth + (_ROUNDING * np.abs(c).max()) ** 2
        if evals[2] <= floor:
            return None, w, it
        u = evecs[:, 2]
        q_new = c + np.dot(r - c, u) * u
        step = np.linalg.norm(q_new - q)
        q = q_new
        frame = Frame(q, u)
        w = _weights_from(p, q, bandwidth, base)
        if step <= tol * bandwidth:
            return frame, w, it
    return frame, w, max_iter


def _perpendicular_basis(u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors completing ``u`` to a right-handed orthonormal basis."""
    k = int(np.argmin(np.abs(u)))
    e = np.zeros(3)
    e[k] = 1.0
    a = np.cross(u, e)
    a /= np.linalg.norm(a)
    return a, np.cross(u, a)


def _spherical_basis(gamma: float, phi: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The paper's ``u(gamma, phi)`` and a basis of the plane perpendicular to it."""
    cg, sg, cp, sp = np.cos(gamma), np.sin(gamma), np.cos(phi), np.sin(phi)
    u = np.array([cg * cp, cg * sp, sg])
    ea = np.array([-sp, cp, 0.0])
    eb = np.array([-sg * cp, -sg * sp, cg])
    return u, ea, eb


def _powell_line(
    p: FloatArray, r: FloatArray, bandwidth: float, base: FloatArray | None, start: Frame
) -> tuple[Frame, int]:
    """Bounded Powell minimisation of the paper's objective, started from ``start``."""
    u0 = start.direction
    gamma0 = float(np.arcsin(np.clip(u0[2], -1.0, 1.0)))
    phi0 = float(np.arctan2(u0[1], u0[0]))
    _, ea, eb = _spherical_basis(gamma0, phi0)
    a0, b0 = float(np.dot(start.origin - r, ea)), float(np.dot(start.origin - r, eb))

    def unpack(x: FloatArray) -> Frame:
        u, ea_, eb_ = _spherical_basis(x[0], x[1])
        return Frame(r + x[2] * ea_ + x[3] * eb_, u)

    def objective(x: FloatArray) -> float:
        return line_objective(p, unpack(x), bandwidth, base)

    lim = bandwidth
    bounds = [(-np.pi, np.pi), (-2 * np.pi, 2 * np.pi), (-lim, lim), (-lim, lim)]
    x0 = np.array([gamma0, phi0, np.clip(a0, -lim, lim), np.clip(b0, -lim, lim)])
    res = minimize(
        objective,
        x0,
        method="Powell",
        bounds=bounds,
        options={"xtol": 1e-10, "ftol": 1e-14, "maxfev": 20000},
    )
    best = res.x if res.fun <= objective(x0) else x0
    return unpack(best), int(res.nfev)


def _poly_fit(
    x: FloatArray,
    y: FloatArray,
    w: FloatArray,
    degree: int,
    scale: float,
    x0: float = 0.0,
    tangent: bool = False,
) -> tuple[FloatArray, int, float]:
    """Weighted least-squares polynomial fit of ``y`` (n, k) on ``x`` (n,), by normal equations.

    Returns the coefficients (increasing powers of ``x / scale``), shape
    (degree_used + 1, k); the degree actually used, lowered while the
    weighted normal matrix is rank deficient (its smallest eigenvalue at most
    ``1e-12`` of its largest); and the noise gain of the fit evaluated at
    ``x0``: the sum of squared equivalent-kernel weights, so that for
    independent noise of variance ``sigma**2`` in ``y`` the fitted value at
    ``x0`` has variance ``sigma**2 * gain``.  With ``tangent`` the value is
    taken on the fit's tangent at ``x = 0`` instead (:func:`_poly_powers`).
    """
    xs = x / scale
    for deg in range(degree, -1, -1):
        v = np.vander(xs, deg + 1, increasing=True)
        vw = v * w[:, None]
        m = vw.T @ v
        ev = np.linalg.eigvalsh(m)
        if deg == 0 or ev[0] > _RCOND * ev[-1]:
            coef = np.linalg.solve(m, vw.T @ y)
            z = np.linalg.solve(m, _poly_powers(x0, deg, scale, tangent))
            ell = vw @ z
            return coef, deg, float(ell @ ell)
    raise AssertionError("a degree-0 weighted fit is never rank deficient")  # pragma: no cover


def _poly_values(coef: FloatArray, x: FloatArray, scale: float) -> FloatArray:
    """Evaluate coefficients from :func:`_poly_fit` at many ``x``; shape (n, k)."""
    return np.vander(x / scale, coef.shape[0], increasing=True) @ coef


def _poly_powers(x: float, degree: int, scale: float, tangent: bool = False) -> FloatArray:
    """The row that evaluates a fit's coefficients (powers of ``x / scale``) at ``x``.

    With ``tangent``, the value at ``x`` of the polynomial's tangent at 0,
    ``c(0) + c'(0) x``: the row ``1, x / scale, 0, ..``.  Beyond the last
    measured sample a polynomial in time runs away within a few window lengths
    (a quadratic's curvature term grows with the square of the distance); its
    tangent continues the motion at the velocity fitted where the data end.
    """
    if tangent:
        row = np.zeros(degree + 1)
        row[0] = 1.0
        row[1:2] = x / scale
        return row
    return (x / scale) ** np.arange(degree + 1)


def _poly_eval(coef: FloatArray, x: float, scale: float, tangent: bool = False) -> FloatArray:
    """Evaluate coefficients from :func:`_poly_fit` at ``x`` (same units as the fit's x),
    or with ``tangent`` their tangent at 0 there (:func:`_poly_powers`)."""
    return _poly_powers(x, coef.shape[0] - 1, scale, tangent) @ coef


def project(
    points: npt.ArrayLike,
    query: npt.ArrayLike,
    *,
    bandwidth: float,
    degree: int = 2,
    weights: npt.ArrayLike | None = None,
    times: npt.ArrayLike | None = None,
    query_time: float | None = None,
    time_degree: int = 1,
    cross_on_time: bool = False,
    time_end: float | None = None,
    bias_test: bool = False,
    solver: Solver = "fast",
    init: Frame | None = None,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
) -> Projection:
    """Project a point onto the moving-least-squares curve of its neighbourhood.

    Parameters
    ----------
    points : (n, 3) array_like
        Neighbourhood positions in metres, finite.  ``n >= 1``.
    query : (3,) array_like
        The point ``r`` to project, metres.
    bandwidth : float
        Standard deviation ``s`` of the Gaussian weight, metres; positive.
        The paper's ``h`` is ``2 * s**2``.
    degree : int
        Degree of the cross-track polynomials ``v(t), w(t)`` (the paper: 2).
    weights : (n,) array_like, optional
        Extra finite, non-negative weights multiplying the Gaussian ones (time
        kernels, robust weights).  A point with weight 0 takes no part.
    times : (n,) array_like, optional
        Timestamps of ``points`` in seconds.  With ``query_time`` they turn on
        the temporal fit of the along-line coordinate.
    query_time : float, optional
        Time in seconds at which to evaluate the temporal fit.
    time_degree : int
        Degree of the along-line coordinate's fit against time.
    cross_on_time : bool
        With ``times``: fit the cross-track coordinates against time too
        (degree ``degree``) and evaluate every coordinate at ``query_time``,
        instead of fitting them against the (noisy) along-line coordinate
        and evaluating at ``t*``.
    time_end : float, optional
        Seconds, on the axis of ``times``: the time of the last measured
        sample, when ``query_time`` lies beyond it (bridging a dropout with
        nothing measured after it).  The fits against time are then continued
        by their tangent at ``time_end`` (constant velocity), not evaluated
        as polynomials, which run away outside their data.
    bias_test : bool
        With ``times`` (and no ``time_end`` tangent): also fit the along-line
        coordinate with degree ``time_degree + 1`` and report how far that
        moves ``t*`` (``bias_shift``, ``bias_gap``), a test of the fit's bias at
        the query (a causal window's end, where the residual cannot see it).
    solver : {"fast", "powell"}
        Reference-line solver (see the module notes).
    init : Frame, optional
        Warm start for the reference line (for example the previous query's frame).
    tol, max_iter
        Convergence tolerance (in bandwidths) and iteration cap of the fast solver.

    Returns
    -------
    Projection
        ``point`` is always finite for finite input.  Degenerate
        neighbourhoods fall back and say so in ``flags``: too few distinct
        points for the degree (``FALLBACK_DEGREE``: lower degree), all points
        identical (``FALLBACK_MEAN``: weighted mean), no point with positive
        weight (``FALLBACK_RAW``: the query itself), the query on its line
        (``FRAME_ARBITRARY``: any perpendicular axis; the result does not
        depend on it).

    Examples
    --------
    >>> s = np.linspace(0.0, 1.0, 21)
    >>> line = np.column_stack([s, 2 * s, 0 * s])
    >>> bool(np.allclose(project(line, line[10], bandwidth=0.5).point, line[10]))
    True
    """
    p = np.ascontiguousarray(as_points(points))
    r = as_points(query, "query")
    if r.shape[0] != 1:
        raise ConfigError(f"query must be one point x, y, z in metres, got shape {r.shape}")
    r = r[0]
    if not (np.isfinite(p).all() and np.isfinite(r).all()):
        raise ConfigError("points and query must be finite x, y, z coordinates in metres")
    s = check_bandwidth(bandwidth)
    # (a degree of 1.5 escaped as a TypeError from range(), max_iter=0 gave the weighted
    # mean flagged FALLBACK_MEAN, an infinite weight numpy's LinAlgError)
    for name, value, least in (("degree", degree, 0), ("time_degree", time_degree, 0),
                               ("max_iter", max_iter, 1)):  # fmt: skip
        if not (is_whole(value) and value >= least):
            raise ConfigError(f"{name} must be a whole number >= {least}, got {value!r}")
    if not (is_number(tol) and tol >= 0.0):
        raise ConfigError(f"tol must be a non-negative number of bandwidths, got {tol!r}")
    if solver not in ("fast", "powell"):
        raise ConfigError(f"solver must be 'fast' or 'powell', got {solver!r}")
    base = None
    if weights is not None:
        try:
            base = np.asarray(weights, dtype=np.float64).reshape(-1)
            valid = bool(np.isfinite(base).all() and (base >= 0.0).all())
        except (TypeError, ValueError):
            valid = False
        if not valid:
            raise ConfigError("weights must be finite non-negative numbers")
    timed = times is not None and query_time is not None
    for name, given in (("weights", base), ("times", times if timed else None)):
        if given is not None and np.size(given) != p.shape[0]:
            raise ConfigError(
                f"{name} must have one value per point ({p.shape[0]}), got {np.size(given)}"
            )
    seconds = None
    if timed:  # a NaN time gave a finite point, and a wrong one
        for name, value in (("query_time", query_time), ("time_end", time_end)):
            if value is not None and not (is_number(value) and math.isfinite(value)):
                raise ConfigError(f"{name} must be a finite number of seconds, got {value!r}")
        seconds = as_times(times)
        if not np.isfinite(seconds).all():
            raise ConfigError("times must be finite numbers of seconds, got NaN or inf")
    # The time axis of the fits: 0 at the query, or (extrapolating) at the data's end,
    # where the fits are continued by their tangents; ``at`` is the query on it.
    tangent = timed and time_end is not None and time_end < query_time
    origin = time_end if tangent else query_time
    at = query_time - origin if tangent else 0.0
    tau = None if seconds is None else seconds - origin

    if base is not None:
        keep = base > 0.0
        if not keep.all():
            p, base = p[keep], base[keep]
            tau = None if tau is None else tau[keep]
    if p.shape[0] == 0:
        return Projection(
            r.copy(),
            Frame(r.copy(), np.array([1.0, 0.0, 0.0])),
            0,
            Flag.FALLBACK_RAW,
            0.0,
            0.0,
            3.0,
            0.0,
        )

    frame, w, iterations = _fast_line(p, r, s, base, init, tol, max_iter)
    if frame is None:
        # Every point with weight sits at one place: nothing to fit a line to.
        c = (w @ p) / w.sum()
        return Projection(
            c,
            Frame(c, np.array([1.0, 0.0, 0.0])),
            iterations,
            Flag.FALLBACK_MEAN,
            0.0,
            0.0,
            3.0 * float(w @ w) / float(w.sum()) ** 2,
            0.0,
        )
    if solver == "powell":
        frame, iterations = _powell_line(p, r, s, base, frame)
        w = _weights_from(p, frame.origin, s, base)
    q, u = frame
    if init is not None and np.dot(u, init.direction) < 0.0:
        u = -u
        frame = Frame(q, u)

    flags = Flag(0)
    offset = r - q
    dist = float(np.linalg.norm(offset))
    if dist > _ON_LINE * s:
        e2 = offset / dist
        e3 = np.cross(u, e2)
    else:
        flags |= Flag.FRAME_ARBITRARY
        e2, e3 = _perpendicular_basis(u)

    d = p - q
    t_along = d @ u
    cross = np.column_stack([d @ e2, d @ e3])

    t_star = 0.0
    gain_along = 1.0
    bias_shift = bias_gap = 0.0
    if tau is not None:
        tscale = max(float(np.max(np.abs(tau))), 1e-12)
        tcoef, tused, gain_along = _poly_fit(
            tau, t_along[:, None], w, time_degree, tscale, at, tangent
        )
        if tused < time_degree:
            flags |= Flag.FALLBACK_DEGREE
        t_star = float(_poly_eval(tcoef, at, tscale, tangent)[0])
        if bias_test and not tangent:
            bcoef, bused, bgain = _poly_fit(tau, t_along[:, None], w, time_degree + 1, tscale, at)
            if bused > time_degree:
                bias_shift = float(_poly_eval(bcoef, at, tscale)[0]) - t_star
                bias_gap = bgain - gain_along
    on_time = cross_on_time and tau is not None
    # The cross-track regressor: time (evaluated at the query time) or the along-line
    # coordinate (evaluated at t*), with its scale.
    x, xscale, x0 = (tau, tscale, at) if on_time else (t_along, s, t_star)
    xtan = tangent and on_time
    coef, used, gain_cross = _poly_fit(x, cross, w, degree, xscale, x0, xtan)
    if used < degree:
        flags |= Flag.FALLBACK_DEGREE
    vw = _poly_eval(coef, x0, xscale, xtan)
    point = q + t_star * u + vw[0] * e2 + vw[1] * e3
    gain = gain_along + 2.0 * gain_cross
    # Weighted mean squared residual of the points about the fitted local curve.
    res_sq = np.sum((cross - _poly_values(coef, x, xscale)) ** 2, axis=1)
    if tau is not None:
        res_sq += (t_along - _poly_values(tcoef, tau, tscale)[:, 0]) ** 2
    residual = float(w @ res_sq) / float(w.sum())
    return Projection(
        point,
        frame,
        iterations,
        flags,
        line_objective(p, frame, s, base),
        t_star,
        gain,
        residual,
        bias_shift,
        bias_gap,
    )
