"""Compiled hot path of the space-time smoother (numba), equal to the reference to 1e-9.

:func:`mlsstream.local.estimate` (on top of :func:`mlsstream.mls.project`) is
the slow, obvious reference: readable numpy, one call per time scale.  This
module computes the same thing with numba and allocates nothing per sample:
every intermediate lives in a :class:`Workspace` made once (one flat array, so
a call from Python unboxes little), and small matrices are solved by hand
(Cholesky, cyclic Jacobi) instead of LAPACK calls.  Two drivers run whole
loops in compiled code: :func:`smooth_segment` (offline, every window of a
segment, in threads over ranges of its samples) and :class:`StreamTracks` (the streaming state machine: a sample, or a
block of samples, in and the samples it releases out, in one call).  The tests
compare both with the reference on random windows and streams.

Compilation is cached on disk (``cache=True``), so its cost (tens of seconds)
is paid once per installation, not per run.  numba freezes the tuning
constants imported from :mod:`mlsstream.local` and :mod:`mlsstream.mls` into
the cached code and re-validates the cache only against the contents of this
file (a hash): :func:`refresh_stale_cache`, run at import, flushes a cache
built with other constants, so an edit or an upgrade recompiles.
"""

from __future__ import annotations

import math
import os
import queue
from concurrent.futures import ThreadPoolExecutor
from itertools import pairwise

import numba as nb
import numpy as np
from numba.core.cpu import CPUTargetOptions

from mlsstream.config import (
    AUTO_GAP_INTERVALS,
    AUTO_SCALE_INTERVALS,
    INTERVAL_HISTORY,
    LAG_TOLERANCE,
    MAX_GAP,
    MAX_TIME_SCALE,
    TIME_EPS,
    WINDOW_SCALES,
    SmootherConfig,
)
from mlsstream.local import (
    AGREEMENT_MAX_GAIN,
    BIAS_GAMMAS,
    BRIDGE_SPEED_SAMPLES,
    CORNER_CHI2,
    CORNER_FULL_NULL,
    CORNER_MIN_SIDE,
    CORNER_REACH,
    CORNER_SEP,
    CORNER_SPANS,
    EXTRAPOLATION_MAX_GAIN,
    FAMILY_PREFERENCE,
    GAIN_MARGIN,
    GAMMA,
    HAMPEL_GAP,
    HAMPEL_HALF,
    HAMPEL_NOISES,
    KNOT_MIN_SIDE,
    KNOT_STEPS,
    MIN_BANDWIDTH,
    NOISE_BANDWIDTHS,
    RAMP,
    ROUNDING_NOISE,
    SCALE_RATIO,
    SCALE_SMOOTHING,
    SIDE_DEGREE,
    SIDE_PREFERENCE,
    SPREAD_BANDWIDTHS,
    SUSPECTED_CORNER,
    spread_bandwidths,
)
from mlsstream.mls import _IDENTICAL_VAR, _ON_LINE, _RCOND, _ROUNDING, DEFAULT_MAX_ITER, DEFAULT_TOL
from mlsstream.sample import Flag, FloatArray

_F_DEGREE = int(Flag.FALLBACK_DEGREE)
_F_MEAN = int(Flag.FALLBACK_MEAN)
_F_OUTLIER = int(Flag.OUTLIER)
_F_INTERPOLATED = int(Flag.INTERPOLATED)
_F_RAW = int(Flag.FALLBACK_RAW)
_F_CORNER = int(Flag.CORNER)

# Rows of the per-sample scratch ``rows`` (shape (_ROWS, capacity)): one value per window sample.
_W = 0  # MLS weights
_ALONG = 1  # along-line coordinate
_CROSS = 2  # two cross-track coordinates (rows 2, 3)
_TAU = 4  # time relative to the query, seconds
_WT = 5  # time weights
_MED = 6  # Hampel medians, x y z (rows 6, 7, 8)
_MASK = 9  # 1.0 for an outlier (or the query of a virtual sample)
_DEV = 10  # distance from the Hampel median, metres (-1: too few neighbours to test)
_ALLOW = 11  # the step allowance (median step between the neighbours), metres
_VALS = 12  # noise residuals (rows 12, 13, 14: three per sample)
_CSTAT = 15  # corner statistic of the sample (see local.corner_statistic)
_CLEFT = 16  # its window's samples before the sample
_CRIGHT = 17  # and after
_D2 = 18  # squared distance from the query point, metres squared (automatic bandwidth)
_WC = 19  # time weights of the two-sided family per ladder level (rows 19 .. 19 + _LEVELS)
_LEVELS = 16
_XT = _WC + _LEVELS  # the time fit's abscissae, (tau - origin) / scale
_XC = _XT + 1  # the cross-track fit's
_ROWS = _XC + 1

# Slots of the small scratch ``small`` (shape (_SLOTS, 8, 8)).
_M, _RHS, _SOL, _L, _JA, _JV, _E, _VEC, _COEF, _TCOEF, _COV, _LINE, _PTS, _JT = range(14)
_CG, _CB = 14, 15  # corner test: Gram matrix and right-hand sides (see _corner_gram)
_CR, _CRB, _CW, _CWB = 16, 17, 18, 19  # its unscaled sums: accepted window, candidate
_WR = 20  # the window (first, stop) of each rows[_WC + level], at [level // 4, 2 (level % 4)]
_SIDES = 21  # a scratch for _estimate's side_cache where there is none
# The fitted line of each ladder level of the two-sided family, small[_FR + level // 8,
# level % 8]: 1 (0: none), origin, direction (see _select's ``frames``).
_FR = 22
_SLOTS = 24
# Rows of small[_VEC]: short vectors.
_PW, _Y, _U, _PREV, _CAND, _PK, _BUF, _STEPS = range(8)

# Every kernel function but the two offline ones that allocate is compiled without numba's
# reference counting (its CPU target option _nrt): each array view, slice or array
# argument otherwise costs an atomic increment and decrement (a "lock" instruction and a
# call), about 130 per streaming sample and 30 % of its time on the build machine.  Such a
# function must not allocate (numba refuses to compile it then) and must not return an
# array to Python or to a counted caller (nothing would hold the view's owner); every
# array it touches is owned by the Python caller for the whole call.
_NO_REFCOUNTS = {"_nrt": False} if hasattr(CPUTargetOptions, "_nrt") else {}
_jit = nb.njit(cache=True, fastmath=False, nogil=True, **_NO_REFCOUNTS)
_jit_counted = nb.njit(cache=True, fastmath=False, nogil=True)  # allocates: see above
# numba optimizes each compiled function with everything it calls linked in, so every
# level of a call chain optimizes the estimate's code again: the streaming state machine's
# small levels (_feed, _drain_track, _emit_oldest) are inlined into their callers instead,
# which took the first compile from about 3 minutes to about 2 on the build machine.
_jit_inline = nb.njit(cache=True, fastmath=False, nogil=True, inline="always", **_NO_REFCOUNTS)
# A constant argument is typed as a literal, and numba compiles a callee once per
# literal besides its general signature: _estimate and everything below it were compiled
# three times.  Wrapping a constant in these at a call site gives it the general type.
_I64 = np.int64
_BOOL = np.bool_


@_jit
def _jacobi(a, v, n, vectors):
    """Diagonalise the symmetric leading n x n block of ``a`` in place (cyclic Jacobi).

    With ``vectors`` the rotations are accumulated into the columns of ``v``,
    starting from the identity.  Accurate to rounding even for
    close eigenvalues, and far cheaper than a LAPACK call from compiled code.
    """
    if vectors:
        for i in range(n):
            for j in range(n):
                v[i, j] = 1.0 if i == j else 0.0
    scale = 1e-300
    for i in range(n):
        scale += abs(a[i, i])
    prev_off = np.inf
    for _sweep in range(60):
        off = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off += a[p, q] * a[p, q]
        if off <= 1e-30 * scale * scale or off >= prev_off:
            break
        prev_off = off
        for p in range(n):
            for q in range(p + 1, n):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(n):
                    akp = a[k, p]
                    akq = a[k, q]
                    a[k, p] = c * akp - sn * akq
                    a[k, q] = sn * akp + c * akq
                for k in range(n):
                    apk = a[p, k]
                    aqk = a[q, k]
                    a[p, k] = c * apk - sn * aqk
                    a[q, k] = sn * apk + c * aqk
                if vectors:
                    for k in range(n):
                        vkp = v[k, p]
                        vkq = v[k, q]
                        v[k, p] = c * vkp - sn * vkq
                        v[k, q] = sn * vkp + c * vkq


#: Rayleigh-quotient steps tried for the principal axis before falling back to Jacobi sweeps.
_AXIS_STEPS = 5
#: An axis is taken when it is provably within this angle (radians) of the exact principal
#: eigenvector: far below what the fixed-point iteration's tolerance asks.
_AXIS_ANGLE = 1e-13


@_jit
def _rayleigh_axis(cov, u, start):
    """Principal unit eigenvector of the 3 x 3 covariance ``cov`` by Rayleigh-quotient
    iteration, into ``u``.

    ``start``: begin from ``u`` (the previous fixed-point iteration's axis, or the
    warm-start line's), else from the column of the largest diagonal entry.  Each step
    is an inverse iteration shifted by the Rayleigh quotient rho, ``adj(cov - rho I) x``
    (cubic convergence: a start 1e-3 rad off is exact to rounding in two steps).
    Returns rho, or -1.0 (``u`` then undefined) when after ``_AXIS_STEPS`` the angle to
    the exact eigenvector is not provably below ``_AXIS_ANGLE``: by the sin-theta theorem
    it is at most ``|cov x - rho x| / gap``, and for a covariance (positive semi-definite)
    the gap to the second eigenvalue is at least ``2 rho - trace``.  A tracker's window
    is nearly a line and that bound holds; a still tracker's is nearly isotropic, and
    the Jacobi sweeps take over.
    """
    a00, a01, a02 = cov[0, 0], cov[0, 1], cov[0, 2]
    a11, a12, a22 = cov[1, 1], cov[1, 2], cov[2, 2]
    trace = a00 + a11 + a22
    if start:
        x, y, z = u[0], u[1], u[2]
    elif a00 >= a11 and a00 >= a22:
        x, y, z = a00, a01, a02
    elif a11 >= a22:
        x, y, z = a01, a11, a12
    else:
        x, y, z = a02, a12, a22
    for _step in range(_AXIS_STEPS):
        norm = math.sqrt(x * x + y * y + z * z)
        if not norm > 0.0:
            return -1.0
        x, y, z = x / norm, y / norm, z / norm
        nx = a00 * x + a01 * y + a02 * z
        ny = a01 * x + a11 * y + a12 * z
        nz = a02 * x + a12 * y + a22 * z
        rho = x * nx + y * ny + z * nz
        rx, ry, rz = nx - rho * x, ny - rho * y, nz - rho * z
        gap = 2.0 * rho - trace
        if gap > 0.0 and rx * rx + ry * ry + rz * rz <= (_AXIS_ANGLE * gap) ** 2:
            u[0], u[1], u[2] = x, y, z
            return rho
        b00, b11, b22 = a00 - rho, a11 - rho, a22 - rho  # adj(cov - rho I) x
        c00 = b11 * b22 - a12 * a12
        c01 = a02 * a12 - a01 * b22
        c02 = a01 * a12 - a02 * b11
        c11 = b00 * b22 - a02 * a02
        c12 = a01 * a02 - b00 * a12
        c22 = b00 * b11 - a01 * a01
        x, y, z = (
            c00 * x + c01 * y + c02 * z,
            c01 * x + c11 * y + c12 * z,
            c02 * x + c12 * y + c22 * z,
        )
    return -1.0


@_jit
def _principal_axis(small, start):
    """Largest eigenvalue of the 3 x 3 covariance in small[_COV]; its unit eigenvector into
    small[_VEC][_U].

    Rayleigh-quotient iteration first (:func:`_rayleigh_axis`; ``start``: from the
    vector already in small[_VEC][_U]), cyclic Jacobi sweeps when it cannot prove
    convergence.
    """
    cov = small[_COV]
    u = small[_VEC][_U]
    lam = _rayleigh_axis(cov, u, start)
    if lam >= 0.0:
        return lam
    a = small[_JA]
    v = small[_JV]
    for i in range(3):
        for j in range(3):
            a[i, j] = cov[i, j]
    _jacobi(a, v, 3, True)
    best = 0
    if a[1, 1] > a[best, best]:
        best = 1
    if a[2, 2] > a[best, best]:
        best = 2
    norm = math.sqrt(v[0, best] ** 2 + v[1, best] ** 2 + v[2, best] ** 2)
    for k in range(3):
        u[k] = v[k, best] / norm
    return a[best, best]


@_jit
def _eigvals_ok(m, n, small):
    """Is the n x n leading block of the symmetric matrix ``m`` well conditioned (see mls._RCOND)?"""
    if n == 1:
        return True
    a = small[_JA]
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j]
    _jacobi(a, small[_JV], n, False)
    lo = a[0, 0]
    hi = a[0, 0]
    for i in range(1, n):
        lo = min(lo, a[i, i])
        hi = max(hi, a[i, i])
    return lo > _RCOND * hi


@_jit
def _cholesky(m, n, lmat):
    """Lower Cholesky factor of the n x n SPD matrix ``m`` into ``lmat``, with the
    reciprocals of its diagonal on the diagonal (every use divides by them, and a
    division costs several multiplications on the solves' critical path).

    Returns False when a pivot is not positive (it is then set to 1e-300, so
    a solve still runs, as it did before rank checks caught such systems).
    """
    ok = True
    for i in range(n):
        for j in range(i + 1):
            acc = m[i, j]
            for kk in range(j):
                acc -= lmat[i, kk] * lmat[j, kk]
            if i == j:
                if acc > 0.0:
                    lmat[i, i] = 1.0 / math.sqrt(acc)
                else:
                    lmat[i, i] = 1e300
                    ok = False
            else:
                lmat[i, j] = acc * lmat[j, j]
    return ok


@_jit
def _surely_conditioned(m, n, lmat, small):
    """A cheap sufficient test of the rank rule: ``lambda_min > _RCOND * lambda_max``.

    ``lambda_max <= trace(m)`` and ``lambda_min >= 1 / trace(m^-1)``, with
    ``trace(m^-1)`` the squared Frobenius norm of ``lmat^-1``.  False means
    "not sure": the exact eigenvalue test (:func:`_eigvals_ok`) decides.
    """
    inv = small[_JT]
    tr = 0.0
    for i in range(n):
        tr += m[i, i]
    frob = 0.0
    for c in range(n):  # column c of lmat^-1 by forward substitution
        for i in range(n):
            acc = 1.0 if i == c else 0.0
            for kk in range(c, i):
                acc -= lmat[i, kk] * inv[kk, c]
            inv[i, c] = acc * lmat[i, i] if i >= c else 0.0
            frob += inv[i, c] * inv[i, c]
    return _RCOND * 2.0 * tr * frob < 1.0  # a factor 2 of margin for rounding


@_jit
def _chol_solve(lmat, rhs, n, ncol, out, small):
    """Solve (L L^T) x = rhs[:, :ncol] into out[:n, :ncol]; ``lmat`` from :func:`_cholesky`."""
    y = small[_VEC][_Y]
    for c in range(ncol):
        for i in range(n):
            acc = rhs[i, c]
            for kk in range(i):
                acc -= lmat[i, kk] * y[kk]
            y[i] = acc * lmat[i, i]
        for i in range(n - 1, -1, -1):
            acc = y[i]
            for kk in range(i + 1, n):
                acc -= lmat[kk, i] * out[kk, c]
            out[i, c] = acc * lmat[i, i]


@_jit
def _normal_equations(xs, y, ncols, w, n, nc, m, rhs):
    """The weighted normal equations of a polynomial fit of degree nc - 1 (at most
    MAX_DEGREE = 4): ``m[:nc, :nc] = sum_i w_i v_i v_i^T`` and ``rhs[:nc, c] = sum_i w_i
    v_i y[c, i]`` (c < ncols <= 2), ``v_i`` the powers of ``xs_i``.

    Each sum runs over the samples in order with the operations of the obvious loop
    (``w_i v_a`` times ``v_b``), so the results are the same to the last bit; but the
    sums are locals, held in registers.  In ``m`` and ``rhs`` they were 4-5 times
    slower: those share their buffer with the inputs, so every store forced reloads.
    """
    m00 = m10 = m11 = m20 = m21 = m22 = m30 = m31 = m32 = m33 = 0.0
    m40 = m41 = m42 = m43 = m44 = 0.0
    r00 = r01 = r10 = r11 = r20 = r21 = r30 = r31 = r40 = r41 = 0.0
    two = ncols > 1
    for i in range(n):
        x1 = xs[i]
        wi = w[i]
        y0 = y[0, i]
        y1 = y[1, i] if two else 0.0
        m00 += wi  # v_0 = 1
        r00 += wi * y0
        r01 += wi * y1
        if nc > 1:
            wa = wi * x1
            m10 += wa
            m11 += wa * x1
            r10 += wa * y0
            r11 += wa * y1
            if nc > 2:
                x2 = x1 * x1
                wa = wi * x2
                m20 += wa
                m21 += wa * x1
                m22 += wa * x2
                r20 += wa * y0
                r21 += wa * y1
                if nc > 3:
                    x3 = x2 * x1
                    wa = wi * x3
                    m30 += wa
                    m31 += wa * x1
                    m32 += wa * x2
                    m33 += wa * x3
                    r30 += wa * y0
                    r31 += wa * y1
                    if nc > 4:
                        x4 = x3 * x1
                        wa = wi * x4
                        m40 += wa
                        m41 += wa * x1
                        m42 += wa * x2
                        m43 += wa * x3
                        m44 += wa * x4
                        r40 += wa * y0
                        r41 += wa * y1
    sums = (
        (m00, m10, m20, m30, m40),
        (m10, m11, m21, m31, m41),
        (m20, m21, m22, m32, m42),
        (m30, m31, m32, m33, m43),
        (m40, m41, m42, m43, m44),
    )
    right = ((r00, r01), (r10, r11), (r20, r21), (r30, r31), (r40, r41))
    for a in range(nc):
        row = sums[a]
        for b in range(nc):
            m[a, b] = row[b]
        rr = right[a]
        rhs[a, 0] = rr[0]
        if two:
            rhs[a, 1] = rr[1]


@_jit
def _poly_fit(x, shift, y, ncols, w, n, degree, scale, x0, tangent, coef, small, xs):
    """Kernel twin of mls._poly_fit: ``y[c, :n]`` against powers of ``(x - shift) / scale``.

    Returns (degree used, gain); coefficients into ``coef[:, c]``.  ``tangent``:
    the gain is that of the tangent at 0 evaluated at ``x0`` (mls._poly_powers).
    The abscissae ``(x - shift) / scale`` are left in ``xs[:n]`` (for the residual).
    """
    for i in range(n):
        xs[i] = (x[i] - shift) / scale
    # a lower degree's normal equations are the leading block of these (the same sums)
    _normal_equations(xs, y, ncols, w, n, degree + 1, small[_M], small[_RHS])
    return _poly_solve(ncols, w, n, degree, scale, x0, tangent, coef, small, xs)


@_jit_inline
def _poly_solve(ncols, w, n, degree, scale, x0, tangent, coef, small, xs):
    """The solve of :func:`_poly_fit` at ``degree`` from normal equations already in
    ``small[_M]``, ``small[_RHS]`` for that degree or a higher one (their leading block,
    the same sums) and abscissae in ``xs``: a refit one degree lower costs no new sums."""
    m = small[_M]
    rhs = small[_RHS]
    sol = small[_SOL]
    lmat = small[_L]
    for deg in range(degree, -1, -1):
        nc = deg + 1
        pd = _cholesky(m, nc, lmat)
        if (
            deg == 0
            or (pd and _surely_conditioned(m, nc, lmat, small))
            or _eigvals_ok(m, nc, small)
        ):
            _chol_solve(lmat, rhs, nc, ncols, coef, small)
            # gain: z = m^-1 powers(x0); ell_i = w_i * (v_i . z)
            e = small[_E]
            _poly_powers(x0, nc, scale, tangent, e)
            _chol_solve(lmat, e, nc, 1, sol, small)
            gain = 0.0
            for i in range(n):
                xi = xs[i]
                acc = 0.0
                pv = 1.0
                for a in range(nc):
                    acc += pv * sol[a, 0]
                    pv *= xi
                ell = w[i] * acc
                gain += ell * ell
            return deg, gain
    return 0, 0.0  # unreachable


@_jit
def _poly_powers(x, nc, scale, tangent, e):
    """Kernel twin of mls._poly_powers, into ``e[:nc, 0]``."""
    xs = x / scale
    pv = 1.0
    for a in range(nc):
        e[a, 0] = pv if not tangent or a < 2 else 0.0
        pv *= xs


@_jit
def _mls_weights(p, n, qx, qy, qz, two_s2, base, w):
    """w_i = base_i exp(-(|p_i - q|^2 - min) / (2 s^2)), the minimum over measured samples."""
    mn = np.inf
    for i in range(n):
        dx = p[i, 0] - qx
        dy = p[i, 1] - qy
        dz = p[i, 2] - qz
        sq = dx * dx + dy * dy + dz * dz
        w[i] = sq
        if base[i] > 0.0:
            mn = min(mn, sq)
    for i in range(n):  # a row left out (base 0) far closer than any measured one: exp = inf
        w[i] = math.exp(-(w[i] - mn) / two_s2) * base[i] if base[i] > 0.0 else 0.0


@_jit
def _centroid_covariance(p, n, w, cov):
    """Weighted centroid of p[:n] (returned) and weighted covariance about it (into ``cov``)."""
    total = 0.0
    cx = 0.0
    cy = 0.0
    cz = 0.0
    for i in range(n):
        total += w[i]
        cx += w[i] * p[i, 0]
        cy += w[i] * p[i, 1]
        cz += w[i] * p[i, 2]
    cx /= total
    cy /= total
    cz /= total
    c00 = c01 = c02 = c11 = c12 = c22 = 0.0
    for i in range(n):
        dx = p[i, 0] - cx
        dy = p[i, 1] - cy
        dz = p[i, 2] - cz
        wi = w[i]
        c00 += wi * dx * dx
        c01 += wi * dx * dy
        c02 += wi * dx * dz
        c11 += wi * dy * dy
        c12 += wi * dy * dz
        c22 += wi * dz * dz
    cov[0, 0] = c00 / total
    cov[0, 1] = cov[1, 0] = c01 / total
    cov[0, 2] = cov[2, 0] = c02 / total
    cov[1, 1] = c11 / total
    cov[1, 2] = cov[2, 1] = c12 / total
    cov[2, 2] = c22 / total
    return cx, cy, cz


@_jit
def _project(
    p, n, r, s, base, tau, degree, time_degree, cross_time, tangent, end, bias_test, tol,
    max_iter, out, rows, small, given=False,
):  # fmt: skip
    """Kernel twin of mls.project with weights, times and ``init``.  Returns (flags, gain,
    residual, bias_shift, bias_gap).

    ``cross_time``: mls.project's ``cross_on_time``; ``tangent``, ``end``: its
    ``time_end`` (on the axis of ``tau``, the query at 0), when the query lies beyond it;
    ``bias_test``: its ``bias_test``.

    small[_LINE] rows 0 and 1 hold the warm-start line (origin, direction; a
    zero direction means none) on entry and the fitted line on exit.  ``given``: the
    line on entry is the fitted one already (the same window, query, bandwidth and
    weights fitted before, stored by _select): its fixed point is not iterated again.
    """
    w = rows[_W]
    t_along = rows[_ALONG : _ALONG + 1]
    cross = rows[_CROSS : _CROSS + 2]
    line = small[_LINE]
    cov = small[_COV]
    u = small[_VEC][_U]
    two_s2 = 2.0 * s * s
    start = line[1, 0] != 0.0 or line[1, 1] != 0.0 or line[1, 2] != 0.0
    if not start:  # no warm-start line
        qx, qy, qz = r[0], r[1], r[2]
    else:
        along0 = (
            (r[0] - line[0, 0]) * line[1, 0]
            + (r[1] - line[0, 1]) * line[1, 1]
            + (r[2] - line[0, 2]) * line[1, 2]
        )
        qx = line[0, 0] + along0 * line[1, 0]
        qy = line[0, 1] + along0 * line[1, 1]
        qz = line[0, 2] + along0 * line[1, 2]
    if start:  # the principal axis starts from the warm-start line's direction
        u[0], u[1], u[2] = line[1, 0], line[1, 1], line[1, 2]
    have_line = given
    if given:
        qx, qy, qz = line[0, 0], line[0, 1], line[0, 2]
        _mls_weights(p, n, qx, qy, qz, two_s2, base, w)
    for it in range(0 if given else max_iter + 1):
        _mls_weights(p, n, qx, qy, qz, two_s2, base, w)
        if it == max_iter:
            break
        cx, cy, cz = _centroid_covariance(p, n, w, cov)
        lam = _principal_axis(small, start or it > 0)
        big = max(abs(cx), abs(cy), abs(cz))
        if lam <= _IDENTICAL_VAR * s * s + (_ROUNDING * big) ** 2:
            out[0] = cx
            out[1] = cy
            out[2] = cz
            sw = 0.0
            sw2 = 0.0
            for i in range(n):
                sw += w[i]
                sw2 += w[i] * w[i]
            return _F_MEAN, 3.0 * sw2 / (sw * sw), 0.0, 0.0, 0.0
        proj = (r[0] - cx) * u[0] + (r[1] - cy) * u[1] + (r[2] - cz) * u[2]
        nx = cx + proj * u[0]
        ny = cy + proj * u[1]
        nz = cz + proj * u[2]
        step = math.sqrt((nx - qx) ** 2 + (ny - qy) ** 2 + (nz - qz) ** 2)
        qx, qy, qz = nx, ny, nz
        have_line = True
        if step <= tol * s:
            _mls_weights(p, n, qx, qy, qz, two_s2, base, w)  # at the final q, as the reference
            break
    if not have_line:  # pragma: no cover - max_iter >= 1
        out[0] = r[0]
        out[1] = r[1]
        out[2] = r[2]
        return 0, 3.0, 0.0, 0.0, 0.0
    flags = 0
    ox = r[0] - qx
    oy = r[1] - qy
    oz = r[2] - qz
    dist = math.sqrt(ox * ox + oy * oy + oz * oz)
    u0, u1, u2 = u[0], u[1], u[2]
    if dist > _ON_LINE * s:
        e20, e21, e22 = ox / dist, oy / dist, oz / dist
    else:  # any axis across the line: the coordinate axis least aligned with it
        k = 0
        if abs(u1) < abs(u[k]):
            k = 1
        if abs(u2) < abs(u[k]):
            k = 2
        # a = u x e_k
        if k == 0:
            a0, a1, a2 = 0.0, u2, -u1
        elif k == 1:
            a0, a1, a2 = -u2, 0.0, u0
        else:
            a0, a1, a2 = u1, -u0, 0.0
        na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        e20, e21, e22 = a0 / na, a1 / na, a2 / na
    # e3 = u x e2
    e30 = u1 * e22 - u2 * e21
    e31 = u2 * e20 - u0 * e22
    e32 = u0 * e21 - u1 * e20
    line[0, 0] = qx
    line[0, 1] = qy
    line[0, 2] = qz
    line[1, 0] = u0
    line[1, 1] = u1
    line[1, 2] = u2
    for i in range(n):
        dx = p[i, 0] - qx
        dy = p[i, 1] - qy
        dz = p[i, 2] - qz
        t_along[0, i] = dx * u0 + dy * u1 + dz * u2
        cross[0, i] = dx * e20 + dy * e21 + dz * e22
        cross[1, i] = dx * e30 + dy * e31 + dz * e32
    # the fits' time axis: 0 at the query, or (extrapolating) at the data's end
    origin = end if tangent else 0.0
    at = 0.0 - end if tangent else 0.0
    tscale = 1e-12
    for i in range(n):
        if base[i] > 0.0:
            tscale = max(tscale, abs(tau[i] - origin))
    tcoef = small[_TCOEF]
    coef = small[_COEF]
    xt = rows[_XT]
    e = small[_E]
    bias_t = 0.0  # t* of the fit one degree higher (first, in the same coefficient slot)
    bias_gain = 0.0
    bias_used = -1
    if bias_test and not tangent:
        bias_used, bias_gain = _poly_fit(
            tau, origin, t_along, 1, w, n, time_degree + 1, tscale, at, tangent, tcoef, small, xt
        )
        _poly_powers(at, bias_used + 1, tscale, tangent, e)
        for a in range(bias_used + 1):
            bias_t += e[a, 0] * tcoef[a, 0]
    if bias_used >= 0:  # the same sums: their leading block
        tused, gain_along = _poly_solve(1, w, n, time_degree, tscale, at, tangent, tcoef, small, xt)
    else:
        tused, gain_along = _poly_fit(
            tau, origin, t_along, 1, w, n, time_degree, tscale, at, tangent, tcoef, small, xt
        )
    if tused < time_degree:
        flags |= _F_DEGREE
    _poly_powers(at, tused + 1, tscale, tangent, e)
    t_star = 0.0
    for a in range(tused + 1):
        t_star += e[a, 0] * tcoef[a, 0]
    # cross-track regressor: time (at the query) or the along-line coordinate (at t*)
    if cross_time:
        xreg = tau
        xshift = origin
        xscale = tscale
        x0 = at
        xtan = tangent
    else:
        xreg = t_along[0]
        xshift = 0.0
        xscale = s
        x0 = t_star
        xtan = False
    xc = rows[_XC]
    used, gain_cross = _poly_fit(
        xreg, xshift, cross, 2, w, n, degree, xscale, x0, xtan, coef, small, xc
    )
    if used < degree:
        flags |= _F_DEGREE
    _poly_powers(x0, used + 1, xscale, xtan, e)
    v = 0.0
    ww = 0.0
    for a in range(used + 1):
        v += e[a, 0] * coef[a, 0]
        ww += e[a, 0] * coef[a, 1]
    out[0] = qx + t_star * u0 + v * e20 + ww * e30
    out[1] = qy + t_star * u1 + v * e21 + ww * e31
    out[2] = qz + t_star * u2 + v * e22 + ww * e32
    # weighted mean squared residual about the fitted local curve
    sw = 0.0
    acc = 0.0
    for i in range(n):
        xi = xc[i]
        cv = 0.0
        cw = 0.0
        pv = 1.0
        for a in range(used + 1):
            cv += pv * coef[a, 0]
            cw += pv * coef[a, 1]
            pv *= xi
        ti = xt[i]
        ca = 0.0
        pv = 1.0
        for a in range(tused + 1):
            ca += pv * tcoef[a, 0]
            pv *= ti
        r2 = (cross[0, i] - cv) ** 2 + (cross[1, i] - cw) ** 2 + (t_along[0, i] - ca) ** 2
        acc += w[i] * r2
        sw += w[i]
    bias_shift = 0.0
    bias_gap = 0.0
    if bias_used > time_degree:
        bias_shift = bias_t - t_star
        bias_gap = bias_gain - gain_along
    return flags, gain_along + 2.0 * gain_cross, acc / sw, bias_shift, bias_gap


@_jit
def _median_small(v, m):
    """Median of v[:m] (m <= 8), as numpy computes it; sorts v[:m] in place."""
    for i in range(1, m):
        x = v[i]
        j = i - 1
        while j >= 0 and v[j] > x:
            v[j + 1] = v[j]
            j -= 1
        v[j + 1] = x
    if m % 2 == 1:
        return v[m // 2]
    return 0.5 * (v[m // 2 - 1] + v[m // 2])


@_jit
def _median(v, m):
    """Median of v[:m], exactly as numpy computes it (quickselect; reorders v[:m])."""
    half = m // 2
    hi = _select_kth(v, m, half)
    if m % 2 == 1:
        return hi
    lo = v[0]  # after the selection v[:half] holds the smaller half
    for i in range(1, half):
        lo = max(lo, v[i])
    return 0.5 * (lo + hi)


@_jit
def _median_near(v, m, guess, top):
    """:func:`_median` of v[:m] (reorders it) when a ``guess`` close to it is known.

    Streaming windows slide by a sample, so their noise residuals' median moves a
    few ranks at most: one branch-free partition at the guess, then the few values
    between the guess and the median found with ``top`` (at least 8 long) as an
    insertion buffer, cost about a third of a quickselect.  Exact: the median is an
    order statistic whatever the guess; a guess more than 6 ranks away falls back
    to :func:`_median`.
    """
    k = m // 2
    below = 0  # v[:below] < guess after the partition
    for i in range(m):
        x = v[i]
        lt = x < guess
        y = v[below]
        v[i] = y if lt else x
        v[below] = x if lt else y
        below += 1 if lt else 0
    # ranks k (the median's) and k - 1 (its lower neighbour, for even m)
    if below > k:  # both are the (below - 1 - k)-th and (below - k)-th largest below the guess
        d = below - k
        if d > 6:
            return _median(v, m)
        count = 0
        for i in range(below):  # the d + 1 largest, descending
            x = v[i]
            if count <= d:
                j = count
                count += 1
            elif x > top[d]:
                j = d
            else:
                continue
            while j > 0 and top[j - 1] < x:
                top[j] = top[j - 1]
                j -= 1
            top[j] = x
        hi = top[d - 1]
        lo = top[d]
    else:  # rank k is the (k - below)-th smallest at or above the guess
        d = k - below
        if d > 6:
            return _median(v, m)
        count = 0
        for i in range(below, m):  # the d + 1 smallest, ascending
            x = v[i]
            if count <= d:
                j = count
                count += 1
            elif x < top[d]:
                j = d
            else:
                continue
            while j > 0 and top[j - 1] > x:
                top[j] = top[j - 1]
                j -= 1
            top[j] = x
        hi = top[d]
        if d >= 1:
            lo = top[d - 1]
        else:  # rank k - 1 is the largest below the guess
            lo = -np.inf
            for i in range(below):
                lo = max(lo, v[i])
    if m % 2 == 1:
        return hi
    return 0.5 * (lo + hi)


@_jit
def _select_kth(v, m, k):
    """The k-th smallest of v[:m] (Hoare's quickselect, median-of-three pivots)."""
    left = 0
    right = m - 1
    while right > left:
        mid = (left + right) // 2
        if v[mid] < v[left]:
            v[mid], v[left] = v[left], v[mid]
        if v[right] < v[left]:
            v[right], v[left] = v[left], v[right]
        if v[right] < v[mid]:
            v[right], v[mid] = v[mid], v[right]
        pivot = v[mid]
        i = left
        j = right
        while i <= j:
            while v[i] < pivot:
                i += 1
            while v[j] > pivot:
                j -= 1
            if i <= j:
                v[i], v[j] = v[j], v[i]
                i += 1
                j -= 1
        if k <= j:
            right = j
        elif k >= i:
            left = i
        else:
            break
    return v[k]


@_jit
def _hampel_stats(times, points, n, rows, small, first, stop):
    """The noise-free half of the Hampel test (see mlsstream.local.outliers) for samples
    ``first <= i < stop`` of a window of ``n``: the medians rows[_MED], the distance from
    them rows[_DEV] (-1 when not tested: fewer than 3 samples in reach, or too far in time
    from the nearest) and the step allowance rows[_ALLOW] (see local.outliers)."""
    med = rows[_MED : _MED + 3]
    dev = rows[_DEV]
    allow = rows[_ALLOW]
    buf = small[_VEC][_BUF]
    steps = small[_VEC][_STEPS]
    for i in range(first, stop):
        med[0, i] = points[i, 0]
        med[1, i] = points[i, 1]
        med[2, i] = points[i, 2]
        dev[i] = -1.0
        allow[i] = 0.0
        a = max(0, i - HAMPEL_HALF)
        b = min(n, i + HAMPEL_HALF + 1)
        if b - a < 3:
            continue
        m = 0
        prev = -1
        nearest = np.inf
        for j in range(a, b):
            if j == i:
                continue
            nearest = min(nearest, abs(times[j] - times[i]))
            if prev >= 0:
                buf[m] = times[j] - times[prev]
                m += 1
            prev = j
        interval = _median_small(buf, m)
        if nearest > HAMPEL_GAP * interval + TIME_EPS:
            continue
        mid = a + (b - a) // 2  # the times are increasing: their median by index
        t_mid = times[mid] if (b - a) % 2 == 1 else 0.5 * (times[mid - 1] + times[mid])
        offset = abs(times[i] - t_mid)
        for c in range(3):
            m = 0
            for j in range(a, b):
                buf[m] = points[j, c]
                m += 1
            med[c, i] = _median_small(buf, m)
        m = 0
        prev = -1
        for j in range(a, b):
            if j == i:
                continue
            if prev >= 0:
                dx = points[j, 0] - points[prev, 0]
                dy = points[j, 1] - points[prev, 1]
                dz = points[j, 2] - points[prev, 2]
                steps[m] = math.sqrt(dx * dx + dy * dy + dz * dz)
                m += 1
            prev = j
        allow[i] = _median_small(steps, m) * max(1.0, offset / interval)
        dx = points[i, 0] - med[0, i]
        dy = points[i, 1] - med[1, i]
        dz = points[i, 2] - med[2, i]
        dev[i] = math.sqrt(dx * dx + dy * dy + dz * dz)


@_jit
def _hampel_mask(n, noise, rows):
    """Kernel twin of the outcome of mlsstream.local.outliers from :func:`_hampel_stats`:
    rows[_MASK] (1.0 = outlier).  Returns whether any sample is an outlier."""
    mask = rows[_MASK]
    dev = rows[_DEV]
    allow = rows[_ALLOW]
    found = False
    test = noise > 0.0 and n >= 3
    base = HAMPEL_NOISES * math.sqrt(3.0) * noise
    for i in range(n):
        mask[i] = 0.0
        if test and dev[i] >= 0.0 and dev[i] > base + allow[i]:
            mask[i] = 1.0
            found = True
    return found


@_jit
def _noise(times, points, n, cleaned, rows, guess, top):
    """Kernel twin of mlsstream.local.estimate_noise; with ``cleaned`` of the window
    without the outliers of rows[_MASK] (see mlsstream.local.robust_noise).  ``guess``
    >= 0: a level close to the result (see :func:`_median_near`; ``top`` its buffer)."""
    vals = rows[_VALS : _VALS + 3].reshape(3 * rows.shape[1])
    mask = rows[_MASK]
    m = 0
    i0 = -1  # the two previous samples taken
    i1 = -1
    for j in range(n):
        if cleaned and mask[j] > 0.0:
            continue
        if i0 >= 0:
            dtp = times[i1] - times[i0]
            dtn = times[j] - times[i1]
            b = dtp / (dtp + dtn)
            a = 1.0 - b
            f = math.sqrt(1.0 + a * a + b * b)
            for c in range(3):
                vals[m] = abs((points[i1, c] - (a * points[i0, c] + b * points[j, c])) / f)
                m += 1
        i0 = i1
        i1 = j
    if m == 0:  # fewer than 3 samples
        return 0.0
    if guess >= 0.0:
        return 1.4826 * _median_near(vals, m, guess / 1.4826, top)
    return 1.4826 * _median(vals, m)


@_jit
def _robust_noise(times, points, n, rows, small):
    """Kernel twin of mlsstream.local.robust_noise; leaves the window's Hampel statistics
    in ``rows`` (see :func:`_hampel_stats`)."""
    _hampel_stats(times, points, n, rows, small, 0, n)
    return _noise_given_stats(times, points, n, rows, -1.0, small[_VEC][_BUF])


@_jit
def _noise_given_stats(times, points, n, rows, guess, top):
    """:func:`_robust_noise` when ``rows`` already hold the window's Hampel statistics
    (``guess``, ``top``: see :func:`_noise`)."""
    noise = _noise(times, points, n, False, rows, guess, top)
    if not _hampel_mask(n, noise, rows):
        return noise
    return _noise(times, points, n, True, rows, guess, top)


@_jit
def _cached_hampel_stats(times, points, n, rows, small, cache, slot0):
    """:func:`_hampel_stats` for a streaming window, reusing the ring's cached values.

    A sample with its whole Hampel neighbourhood inside the window has the
    same statistics in every window that holds that neighbourhood, so they
    are kept per ring slot (``cache``, one row per slot: medians x y z,
    distance, median step, and the times of the neighbourhood's first and
    last samples, which identify it); window row ``i`` is slot
    ``(slot0 + i) % len(cache)``.  Only the window's edge samples, and each
    sample once, are computed.
    """
    c = cache.shape[0]
    for i in range(n):
        slot = (slot0 + i) % c
        inner = HAMPEL_HALF <= i < n - HAMPEL_HALF
        if inner and cache[slot, 5] == times[i - HAMPEL_HALF] and (
            cache[slot, 6] == times[i + HAMPEL_HALF]
        ):
            for j in range(3):
                rows[_MED + j, i] = cache[slot, j]
            rows[_DEV, i] = cache[slot, 3]
            rows[_ALLOW, i] = cache[slot, 4]
            continue
        _hampel_stats(times, points, n, rows, small, i, i + 1)
        if inner:
            for j in range(3):
                cache[slot, j] = rows[_MED + j, i]
            cache[slot, 3] = rows[_DEV, i]
            cache[slot, 4] = rows[_ALLOW, i]
            cache[slot, 5] = times[i - HAMPEL_HALF]
            cache[slot, 6] = times[i + HAMPEL_HALF]


@_jit
def _ramp(z, gamma):
    """The acceptance ramp of the scale tests: 1 up to gamma - RAMP, 0 from gamma + RAMP."""
    return min(1.0, max(0.0, 0.5 * (gamma + RAMP - z) / RAMP))


@_jit
def _acceptance(residual, noise, n_eff, gamma):
    """Kernel twin of mlsstream.local.acceptance (``n_eff`` of the window's weights)."""
    expected = 3.0 * noise * noise
    if expected <= 0.0:
        return 1.0 if residual <= 0.0 else 0.0
    return _ramp((residual / expected - 1.0) / math.sqrt(2.0 / (3.0 * n_eff)), gamma)


@_jit
def _agreement(dd, noise, gain_gap, gain, gamma):
    """Kernel twin of mlsstream.local.agreement (``dd`` the squared difference)."""
    var = noise * noise * max(gain_gap, 0.1 * gain) / 3.0
    if var <= 0.0:
        return 1.0 if dd <= 0.0 else 0.0
    return _ramp((dd / var - 3.0) / math.sqrt(6.0), gamma)


@_jit
def _bias_acceptance(shift, gap, noise, gamma):
    """Kernel twin of local.bias_acceptance."""
    var = noise * noise * gap
    if var <= 0.0:
        return 1.0 if shift == 0.0 else 0.0
    return _ramp((shift * shift / var - 1.0) / math.sqrt(2.0), BIAS_GAMMAS * gamma)


@_jit
def _mix_in(out, point, share, h, s, gain, mix_h, mix_s, mix_gain):
    """Add ``share`` of a candidate (point, time scale, bandwidth, gain) to the mixture."""
    for j in range(3):
        out[j] += share * point[j]
    return mix_h + share * h, mix_s + share * s, mix_gain + share * gain


@_jit
def _soft_step(
    out, prev, alive, accept, prev_h, prev_s, prev_gain, prev_flags, mix_h, mix_s, mix_gain,
    flags_out,
):  # fmt: skip
    """One step of the soft scale ladder: the previous candidate keeps the probability that
    it was the last accepted, ``alive * (1 - accept)``.  Returns the new ``alive``, the
    mixture's time scale, bandwidth and gain, and its flags."""
    share = alive * (1.0 - accept)
    if share > 0.0:
        mix_h, mix_s, mix_gain = _mix_in(
            out, prev, share, prev_h, prev_s, prev_gain, mix_h, mix_s, mix_gain
        )
        flags_out |= prev_flags
    return alive * accept, mix_h, mix_s, mix_gain, flags_out


@_jit
def _still_fit(points, lo, n, wt, sw):
    """Kernel twin of local.still_fit on points[lo:lo + n] with weights wt[:n] (sum sw):
    the mean (x, y, z) and the weighted mean squared distance from it."""
    mx = 0.0
    my = 0.0
    mz = 0.0
    for i in range(n):
        wi = wt[i]
        mx += wi * points[lo + i, 0]
        my += wi * points[lo + i, 1]
        mz += wi * points[lo + i, 2]
    mx /= sw
    my /= sw
    mz /= sw
    acc = 0.0
    for i in range(n):
        dx = points[lo + i, 0] - mx
        dy = points[lo + i, 1] - my
        dz = points[lo + i, 2] - mz
        acc += wt[i] * (dx * dx + dy * dy + dz * dz)
    return mx, my, mz, acc / sw


@_jit
def _select(
    tau_all,
    n_all,
    points,
    h0,
    last,
    still_above,
    fixed_scale,
    side,
    noise,
    floor,
    gamma,
    bandwidth,
    spread,
    degree,
    time_degree,
    cross_time,
    bias_test,
    virtual,
    has_end,
    end,
    out,
    rows,
    small,
    frames,
):
    """Kernel twin of mlsstream.local._select.  Returns (found, flags, time_scale, bandwidth, gain).

    ``bias_test``: config.bias_test (local.bias_acceptance).
    ``has_end``, ``end``: extrapolating past the last measured sample, at ``end``.
    ``still_above``: a larger scale must also fit a tracker held still or agree at the
    query (local._select).
    ``frames``: 1 stores each level's fitted line (small[_FR]), 2 takes the stored ones
    instead of fitting them again, 0 neither.  The line depends on the window, the query,
    the bandwidth and the weights, not on the degrees, and each level's warm start is the
    last fitted line: the second ladder of config.family_time_degree, one degree apart,
    fits the same lines on the levels the first visited.
    """
    wt = rows[_WT]
    mask = rows[_MASK]
    vec = small[_VEC]
    pk = vec[_PK]
    prev = vec[_PREV]
    cand = vec[_CAND]
    line = small[_LINE]
    for j in range(3):
        out[j] = 0.0
        line[1, j] = 0.0  # no warm-start line yet
    if frames == 1:  # no level's line stored yet
        for lv in range(_LEVELS):
            small[_FR + lv // 8, lv % 8, 0] = 0.0
    flags_out = _I64(0)
    mix_h = 0.0
    mix_s = 0.0
    mix_gain = 0.0
    alive = 1.0
    have_prev = False
    prev_flags = _I64(0)
    prev_h = h0
    prev_s = floor
    prev_gain = 0.0
    prev_lo = 0
    prev_n = 0
    prev_sw = 0.0
    prev_sw2 = 0.0
    have_anchor = False  # the last scale within still_above (see local._select)
    anchor_x = anchor_y = anchor_z = anchor_gain = 0.0
    d2 = rows[_D2]
    ranges = small[_WR]
    if has_end:
        judge = EXTRAPOLATION_MAX_GAIN
    elif cross_time and not virtual:
        judge = AGREEMENT_MAX_GAIN
    else:
        judge = -1.0
    h = h0
    level = -1
    first = True
    while first or h <= last:
        first = False
        level += 1
        left = -WINDOW_SCALES * h - TIME_EPS if side <= 0 else 0.0
        right = WINDOW_SCALES * h + TIME_EPS if side >= 0 else 0.0
        lo = np.searchsorted(tau_all[:n_all], left, side="left")
        hi = np.searchsorted(tau_all[:n_all], right, side="right")
        n = hi - lo
        sw = 0.0
        sw2 = 0.0
        sd = 0.0
        # The families climb the same ladder, and a one-sided window lies inside the
        # two-sided one of its level: its time weights are those (see _estimate).
        keep = level < _LEVELS
        wc = rows[_WC + level] if keep else wt
        r0 = level // 4 if keep else 0
        r1 = 2 * (level % 4)
        # (and the degree family's, frames == 2, are those of the first two-sided ladder)
        shared = (
            keep
            and (side != 0 or frames == 2)
            and ranges[r0, r1] <= lo
            and hi <= ranges[r0, r1 + 1]
        )
        for i in range(n):
            if shared:
                wi = wc[lo + i]
            else:
                x = tau_all[lo + i] / h
                wi = 0.0 if mask[lo + i] > 0.0 else math.exp(-0.5 * x * x)
            wt[i] = wi
            sw += wi
            sw2 += wi * wi
            if bandwidth <= 0.0:
                sd += wi * d2[lo + i]
        if keep and side == 0 and not shared:
            for i in range(n):
                wc[lo + i] = wt[i]
            ranges[r0, r1] = lo
            ranges[r0, r1 + 1] = hi
        usable = sw > 0.0  # some measured sample this close (not the middle of a dropout)
        if usable and virtual:
            # bridgeable: measured samples on both sides, or (nothing measured ahead)
            # the nearest within one time scale; see local._bridgeable
            tmin = np.inf
            tmax = -np.inf
            for i in range(n):
                if wt[i] > 0.0:
                    tmin = min(tmin, tau_all[lo + i])
                    tmax = max(tmax, tau_all[lo + i])
            usable = (tmin < 0.0 < tmax) or (tmax <= 0.0 and -tmax <= h)
        if not usable:
            if fixed_scale > 0.0:
                break
            h = h * SCALE_RATIO
            continue
        s = max(floor, spread * math.sqrt(sd / sw)) if bandwidth <= 0.0 else floor
        given = False
        if frames == 2 and level < _LEVELS:
            fr = small[_FR + level // 8, level % 8]
            if fr[0] > 0.0:
                for j in range(3):
                    line[0, j] = fr[1 + j]
                    line[1, j] = fr[4 + j]
                given = True
        flags, gain, residual, bias_shift, bias_gap = _project(
            points[lo:hi],
            n,
            pk,
            s,
            wt,
            tau_all[lo:hi],
            degree,
            time_degree,
            cross_time or virtual,
            has_end,
            end,
            bias_test and have_prev and not virtual,
            DEFAULT_TOL,
            DEFAULT_MAX_ITER,
            cand,
            rows,
            small,
            given,
        )
        if frames == 1 and level < _LEVELS:
            fr = small[_FR + level // 8, level % 8]
            fr[0] = 0.0 if flags & _F_MEAN else 1.0
            for j in range(3):
                fr[1 + j] = line[0, j]
                fr[4 + j] = line[1, j]
        if have_prev:
            accept = _acceptance(residual, noise, sw * sw / sw2, gamma)
            if bias_gap > 0.0:  # causal: the fit in time must be unbiased at the query
                accept = min(accept, _bias_acceptance(bias_shift, bias_gap, noise, gamma))
            dd = (cand[0] - prev[0]) ** 2 + (cand[1] - prev[1]) ** 2 + (cand[2] - prev[2]) ** 2
            if h > still_above:  # fit a tracker held still, or agree at the query
                _mx, _my, _mz, still_residual = _still_fit(points, lo, n, wt, sw)
                still_accept = _acceptance(still_residual, noise, sw * sw / sw2, gamma)
                if still_accept < 1.0:  # agree with the last scale within the share
                    if have_anchor:
                        da = (
                            (cand[0] - anchor_x) ** 2
                            + (cand[1] - anchor_y) ** 2
                            + (cand[2] - anchor_z) ** 2
                        )
                        agree = _agreement(da, noise, anchor_gain - gain, anchor_gain, gamma)
                    else:
                        agree = _agreement(dd, noise, prev_gain - gain, prev_gain, gamma)
                    accept = min(accept, max(still_accept, agree))
            # a larger scale must also agree at the query (see local._select)
            if prev_gain < judge * GAIN_MARGIN:
                accept = min(accept, _agreement(dd, noise, prev_gain - gain, prev_gain, gamma))
            alive, mix_h, mix_s, mix_gain, flags_out = _soft_step(
                out, prev, alive, accept, prev_h, prev_s, prev_gain, prev_flags,
                mix_h, mix_s, mix_gain, flags_out,
            )  # fmt: skip
            if alive == 0.0:
                break
        for j in range(3):
            prev[j] = cand[j]
        prev_flags = flags
        prev_h = h
        prev_s = s
        prev_gain = gain
        prev_lo = lo  # its window and time-weight sums (rows[_WT] keeps its weights)
        prev_n = n
        prev_sw = sw
        prev_sw2 = sw2
        have_prev = True
        if h <= still_above:
            have_anchor = True
            anchor_x = cand[0]
            anchor_y = cand[1]
            anchor_z = cand[2]
            anchor_gain = gain
        if fixed_scale > 0.0:
            break
        h = h * SCALE_RATIO
    if not have_prev:
        return False, 0, 0.0, floor, 0.0
    if side == 0 and alive > 0.0:
        # held still: the window's mean, the last candidate (see local._select, still_fit).
        # The last scale tried is the last accepted one (alive > 0), so rows[_WT] holds
        # its time weights.
        sw = prev_sw
        sw2 = prev_sw2
        mx, my, mz, still_residual = _still_fit(points, prev_lo, prev_n, wt, sw)
        gain = 3.0 * sw2 / (sw * sw)
        # the residual test, and agreement with the ladder's estimate at the query
        dd = (mx - prev[0]) ** 2 + (my - prev[1]) ** 2 + (mz - prev[2]) ** 2
        accept = min(
            _acceptance(still_residual, noise, sw * sw / sw2, gamma),
            _agreement(dd, noise, prev_gain - gain, prev_gain, gamma),
        )
        alive, mix_h, mix_s, mix_gain, flags_out = _soft_step(
            out, prev, alive, accept, prev_h, prev_s, prev_gain, prev_flags,
            mix_h, mix_s, mix_gain, flags_out,
        )  # fmt: skip
        prev[0] = mx
        prev[1] = my
        prev[2] = mz
        prev_flags = 0
        prev_gain = gain
    if alive > 0.0:
        mix_h, mix_s, mix_gain = _mix_in(
            out, prev, alive, prev_h, prev_s, prev_gain, mix_h, mix_s, mix_gain
        )
        flags_out |= prev_flags
    return True, flags_out, mix_h, mix_s, mix_gain


# ----------------------------------------------------------------- automatic corners
# Kernel twins of local.corner_statistic, find_corner, corner_knot and corner_fit.  The
# least-squares problems go through their normal equations: the basis of the test,
# ordered 1, x, .., x**4, x+**2, x+**3, x+ (the null model first, the velocity jump
# last), so that one Cholesky factor gives both residual sums of squares, and the
# corner model 1, x, x**2, x+, x+**2 as the rows and columns _HINGE of that Gram matrix.

_HINGE = (0, 1, 2, 7, 5)
_SHORT = (0, 1, 2, 3, 4, 7)  # the quartic alone as null, then the velocity jump
_FULL = (0, 1, 2, 3, 4, 5, 6, 7)
_POW = (0, 1, 2, 3, 4, 2, 3, 1)  # the degree of each basis function
_SHARED = 3  # the leading basis functions that _HINGE, _SHORT and _FULL have in common
assert _HINGE[:_SHARED] == _SHORT[:_SHARED] == _FULL[:_SHARED]


@_jit
def _corner_basis(x, knot, pw):
    """pw[:8] = 1, x, .., x**4, x+**2, x+**3, x+ with x+ = max(x - knot, 0)."""
    pw[0] = 1.0
    for a in range(1, 5):
        pw[a] = pw[a - 1] * x
    xp = max(x - knot, 0.0)
    pw[7] = xp
    pw[5] = xp * xp
    pw[6] = xp * xp * xp


@_jit
def _corner_gram(tau_all, points, mask, j, lo, hi, scale, knot, nb, small):
    """Gram matrix small[_CG] and right-hand sides small[_CB] (columns 0..2) of the first
    ``nb`` basis functions on the measured samples lo..hi-1, positions relative to
    sample j's; returns (sum of squared positions, number of measured samples)."""
    g = small[_CG]
    b = small[_CB]
    pw = small[_VEC][_PW]
    for a in range(nb):
        for c in range(nb):
            g[a, c] = 0.0
        for c in range(3):
            b[a, c] = 0.0
    yy = 0.0
    m = 0
    tj = tau_all[j]
    for i in range(lo, hi):
        if mask[i] > 0.0:
            continue
        m += 1
        _corner_basis((tau_all[i] - tj) / scale, knot, pw)
        y0 = points[i, 0] - points[j, 0]
        y1 = points[i, 1] - points[j, 1]
        y2 = points[i, 2] - points[j, 2]
        yy += y0 * y0 + y1 * y1 + y2 * y2
        for a in range(nb):
            pa = pw[a]
            for c in range(a + 1):
                g[a, c] += pa * pw[c]
            b[a, 0] += pa * y0
            b[a, 1] += pa * y1
            b[a, 2] += pa * y2
    for a in range(nb):
        for c in range(a + 1, nb):
            g[a, c] = g[c, a]
    return yy, m


@_jit
def _subset_explained(idx, yy, small, first):
    """Least squares on the basis functions ``idx`` (a tuple) of small[_CG], small[_CB]:
    the Cholesky factor into small[_L] (as :func:`_cholesky`), the right-hand sides into
    small[_RHS], and in small[_SOL][:len(idx), 0] the explained sums of squares of each
    prefix of ``idx``: the running sums over the 3 columns of z**2, z = L^-1 b.
    Rows before ``first`` are taken as done: a subset that begins as the last one did
    (the same Gram matrix) shares them.

    Row by row, the factor's row i and then z's (forward substitution, the 3 columns
    side by side): the same operations as a factorisation followed by three solves, in
    an order that keeps the short dependency chains of the 3 columns apart.
    """
    g = small[_CG]
    b = small[_CB]
    r = small[_RHS]
    lmat = small[_L]
    z = small[_SOL]
    run = z[first - 1, 0] if first > 0 else 0.0
    for i in range(first, len(idx)):
        ii = idx[i]
        for j in range(i + 1):
            acc = g[ii, idx[j]]
            for kk in range(j):
                acc -= lmat[i, kk] * lmat[j, kk]
            if i == j:
                lmat[i, i] = 1.0 / math.sqrt(acc) if acc > 0.0 else 1e300
            else:
                lmat[i, j] = acc * lmat[j, j]
        a0 = r[i, 0] = b[ii, 0]
        a1 = r[i, 1] = b[ii, 1]
        a2 = r[i, 2] = b[ii, 2]
        for kk in range(i):
            lik = lmat[i, kk]
            a0 -= lik * z[kk, 4]
            a1 -= lik * z[kk, 5]
            a2 -= lik * z[kk, 6]
        d = lmat[i, i]
        z[i, 4] = a0 * d
        z[i, 5] = a1 * d
        z[i, 6] = a2 * d
        run += z[i, 4] ** 2 + z[i, 5] ** 2 + z[i, 6] ** 2
        z[i, 0] = run


@_jit
def _hinge_rss(yy, small):
    """Residual sum of squares of the corner model from small[_CG], small[_CB] (8 columns)."""
    _subset_explained(_HINGE, yy, small, 0)
    return yy - small[_SOL][4, 0]


@_jit
def _corner_add(tau_all, points, mask, j, lo, hi, g, b):
    """Add the measured samples lo..hi-1 to the unscaled sums of the corner test (basis
    in seconds from t_j, knot at t_j).  The Gram matrix of the basis is a matrix of power
    sums: ``g`` row 0 holds sum x**d (d = 0..7) and [1, 0] sum x**8, row 2 sum x+**d
    (d = 0..7), since every product of two basis functions is a power of x, or of x+ when
    one of them is a jump.  ``b``: right-hand sides (columns 0..2); column 3, rows 0
    to 3: sum of squared positions, number of samples, of them before j, after j."""
    tj = tau_all[j]
    for i in range(lo, hi):
        if mask[i] > 0.0:
            continue
        x = tau_all[i] - tj
        y0 = points[i, 0] - points[j, 0]
        y1 = points[i, 1] - points[j, 1]
        y2 = points[i, 2] - points[j, 2]
        b[0, 3] += y0 * y0 + y1 * y1 + y2 * y2
        b[1, 3] += 1.0
        if i < j:
            b[2, 3] += 1.0
        elif i > j:
            b[3, 3] += 1.0
        jump = x > 0.0  # x+ = max(x, 0): the jumps' sums gain nothing before the knot
        xk = 1.0
        for d in range(8):
            g[0, d] += xk
            if jump:
                g[2, d] += xk
            if d < 5:
                b[d, 0] += xk * y0
                b[d, 1] += xk * y1
                b[d, 2] += xk * y2
            xk *= x
        g[1, 0] += xk
        if jump:
            x2 = x * x
            for a, pa in ((7, x), (5, x2), (6, x2 * x)):  # as _corner_basis
                b[a, 0] += pa * y0
                b[a, 1] += pa * y1
                b[a, 2] += pa * y2


@_jit
def _corner_sums_copy(src_g, src_b, dst_g, dst_b):
    """Copy the entries of a slot pair of corner sums that _corner_add fills."""
    for d in range(8):
        dst_g[0, d] = src_g[0, d]
        dst_g[2, d] = src_g[2, d]
        dst_b[d, 0] = src_b[d, 0]
        dst_b[d, 1] = src_b[d, 1]
        dst_b[d, 2] = src_b[d, 2]
    dst_g[1, 0] = src_g[1, 0]
    for r in range(4):
        dst_b[r, 3] = src_b[r, 3]


@_jit
def _corner_window(
    tau_all, n_all, points, mask, j, alo, ahi, left, right, noise, gamma, small, acc, cand
):
    """Kernel twin of local._corner_window: (0, drop), (1, 0.0) for too few samples on a
    side, (2, 0.0) for a misfit of the corner model.

    The window grows from an accepted one, samples alo..ahi-1, whose unscaled sums are
    in small[acc], small[acc + 1]: only the new samples are added (into small[cand],
    small[cand + 1]), and the basis is rescaled to [-1, 1] through its powers (every basis
    function is homogeneous in x), which leaves the least-squares fits unchanged.
    """
    lo = max(0, j - left)
    hi = min(n_all, j + right + 1)
    raw = small[cand]
    rawb = small[cand + 1]
    _corner_sums_copy(small[acc], small[acc + 1], raw, rawb)
    _corner_add(tau_all, points, mask, j, lo, alo, raw, rawb)
    _corner_add(tau_all, points, mask, j, ahi, hi, raw, rawb)
    before = rawb[2, 3]  # measured samples on each side of j
    after = rawb[3, 3]
    if min(before, after) < CORNER_MIN_SIDE:
        return 1, 0.0
    scale = max(tau_all[j] - tau_all[lo], tau_all[hi - 1] - tau_all[j])
    g = small[_CG]
    bb = small[_CB]
    inv = small[_VEC][_Y]  # 1 / scale**d for degrees 0..7
    inv[0] = 1.0
    for d in range(1, 8):
        inv[d] = inv[d - 1] / scale
    for a in range(8):
        for c in range(a + 1):
            d = _POW[a] + _POW[c]
            jump = a >= 5 or c >= 5  # a power sum of x+
            v = raw[2, d] if jump else (raw[0, d] if d < 8 else raw[1, 0])
            g[a, c] = v * inv[_POW[a]] * inv[_POW[c]]
            g[c, a] = g[a, c]
        for c in range(3):
            bb[a, c] = rawb[a, c] * inv[_POW[a]]
    yy = rawb[0, 3]
    m = rawb[1, 3]
    var = noise * noise
    dof = 3.0 * (m - 5.0)
    if _hinge_rss(yy, small) > var * (dof + gamma * math.sqrt(2.0 * dof)):
        return 2, 0.0
    sol = small[_SOL]
    # both begin 1, x, x**2, as the corner model does: its factor's first rows are theirs
    if min(before, after) >= CORNER_FULL_NULL:
        _subset_explained(_FULL, yy, small, _SHARED)
        return 0, (sol[7, 0] - sol[6, 0]) / var
    _subset_explained(_SHORT, yy, small, _SHARED)
    return 0, (sol[5, 0] - sol[4, 0]) / var


@_jit
def _corner_stat(tau_all, n_all, points, mask, j, noise, gamma, small):
    """Kernel twin of local.corner_statistic: (statistic, samples before, after).

    The accepted window's sums and the candidate's are two slot pairs, _CR and _CW,
    that trade roles when a candidate is accepted.
    """
    best = 0.0
    left = _I64(0)
    right = _I64(0)
    grow_left = True
    grow_right = True
    acc = _I64(_CR)
    cand = _I64(_CW)
    small[acc] = 0.0  # no accepted window yet
    small[acc + 1] = 0.0
    for half in CORNER_SPANS:
        alo = max(0, j - left)
        ahi = min(n_all, j + right + 1) if left > 0 else alo
        if left == 0:
            code, drop = _corner_window(
                tau_all, n_all, points, mask, j, alo, ahi, half, half, noise, gamma, small,
                acc, cand,
            )  # fmt: skip
            if code == 2:
                break
            if code == 0:
                best = drop
                left = half
                right = half
                acc, cand = cand, acc
            continue
        for side in range(2):
            alo = max(0, j - left)
            ahi = min(n_all, j + right + 1)
            if side == 0:
                if not grow_left or j - left <= 0:
                    grow_left = False
                    continue
                code, drop = _corner_window(
                    tau_all, n_all, points, mask, j, alo, ahi, half, right, noise, gamma,
                    small, acc, cand,
                )  # fmt: skip
                if code != 0:
                    grow_left = False
                    continue
                left = half
            else:
                if not grow_right or j + right >= n_all - 1:
                    grow_right = False
                    continue
                code, drop = _corner_window(
                    tau_all, n_all, points, mask, j, alo, ahi, left, half, noise, gamma,
                    small, acc, cand,
                )  # fmt: skip
                if code != 0:
                    grow_right = False
                    continue
                right = half
            acc, cand = cand, acc
            best = max(best, drop)
        if not grow_left and not grow_right:
            break
    return best, left, right


@_jit
def _find_corner(tau_all, n_all, points, mask, k, noise, gamma, rows, small, corners, offset):
    """Kernel twin of local.find_corner: (sample index, samples before, after), or -1.

    With ``offset >= 0`` (the window's first row in its segment), ``corners`` (3,
    segment length) holds every segment sample's statistic, before and after
    (local.segment_corner_statistics); otherwise they are computed on the window.
    """
    reach = int(CORNER_REACH * CORNER_SPANS[-1])
    lo = max(0, k - reach - CORNER_SEP)
    hi = min(n_all, k + reach + CORNER_SEP + 1)
    stat = rows[_CSTAT]
    lefts = rows[_CLEFT]
    rights = rows[_CRIGHT]
    for j in range(lo, hi):
        if offset >= 0:
            stat[j] = corners[0, offset + j]
            lefts[j] = corners[1, offset + j]
            rights[j] = corners[2, offset + j]
        else:
            s, le, ri = _corner_stat(tau_all, n_all, points, mask, j, noise, gamma, small)
            stat[j] = s
            lefts[j] = le
            rights[j] = ri
    best = -1
    for j in range(max(0, k - reach), min(n_all, k + reach + 1)):
        s = stat[j]
        if s <= CORNER_CHI2 or (j - k) > CORNER_REACH * lefts[j]:
            continue
        if (k - j) > CORNER_REACH * rights[j]:
            continue
        peak = True
        for i in range(max(lo, j - CORNER_SEP), min(hi, j + CORNER_SEP + 1)):
            if (i < j and stat[i] >= s) or (i > j and stat[i] > s):
                peak = False
                break
        if not peak:
            continue
        if best < 0 or abs(k - j) < abs(k - best):
            best = j
    if best < 0:
        return -1, 0, 0
    return best, int(lefts[best]), int(rights[best])


@_jit
def _corner_fit(tau_all, n_all, points, mask, j, left, right, k, out, small):
    """Kernel twin of local.corner_fit (with corner_knot): the point into ``out``;
    returns (noise gain, the window's larger half-width in seconds)."""
    lo = max(0, j - left)
    hi = min(n_all, j + right + 1)
    tj = tau_all[j]
    scale = max(tj - tau_all[lo], tau_all[hi - 1] - tj)
    total = 0
    for i in range(lo, hi):
        if mask[i] == 0.0:
            total += 1
    best = np.inf
    where = 0.0
    a = max(lo, j - CORNER_SEP)
    b = min(hi - 1, j + CORNER_SEP)
    for i in range(a, b + 1):
        steps = KNOT_STEPS if i < b else 1
        for q in range(steps):
            xi = tau_all[i] - tj
            knot = xi + q / KNOT_STEPS * (tau_all[i + 1] - tau_all[i]) if q else xi
            before = 0
            for ii in range(lo, hi):
                if mask[ii] == 0.0 and tau_all[ii] - tj < knot:
                    before += 1
            if before < KNOT_MIN_SIDE or total - before < KNOT_MIN_SIDE:
                continue
            yy, _m = _corner_gram(tau_all, points, mask, j, lo, hi, scale, knot / scale, 8, small)
            r = _hinge_rss(yy, small)
            if r < best:
                best = r
                where = knot
    # the fit at the join: coefficients of the corner model, and ell = W B (B^T W B)^-1 at
    yy, _m = _corner_gram(tau_all, points, mask, j, lo, hi, scale, where / scale, 8, small)
    _hinge_rss(yy, small)  # leaves the corner model's Cholesky factor in small[_L]
    lmat = small[_L]
    b5 = small[_RHS]
    pw = small[_VEC][_PW]
    e = small[_E]
    _corner_basis((tau_all[k] - tj) / scale, where / scale, pw)
    for aa in range(5):
        e[aa, 0] = pw[_HINGE[aa]]
    coef = small[_COEF]
    _chol_solve(lmat, b5, 5, 3, coef, small)
    zsol = small[_TCOEF]
    _chol_solve(lmat, e, 5, 1, zsol, small)
    for c in range(3):
        acc = points[j, c]
        for aa in range(5):
            acc += e[aa, 0] * coef[aa, c]
        out[c] = acc
    gain = 0.0
    for i in range(lo, hi):
        if mask[i] > 0.0:
            continue
        _corner_basis((tau_all[i] - tj) / scale, where / scale, pw)
        ell = 0.0
        for aa in range(5):
            ell += pw[_HINGE[aa]] * zsol[aa, 0]
        gain += ell * ell
    return 3.0 * gain, scale


@_jit
def _forget_time_weights(ranges):
    """Mark every ladder level's two-sided time weights as not kept (an empty window,
    first 1 and stop 0, in small[_WR]; see _select)."""
    for level in range(_LEVELS):
        ranges[level // 4, 2 * (level % 4)] = 1.0
        ranges[level // 4, 2 * (level % 4) + 1] = 0.0


@_jit
def _estimate(
    times,
    points,
    k,
    virtual,
    noise,
    params,
    out,
    rows,
    small,
    stats_ready,
    corners,
    offset,
    two_scale,
    side_cache,
    side_mode,
):
    """Kernel twin of mlsstream.local.estimate.  Returns (flags, time_scale, bandwidth,
    gain, two-sided time scale).

    ``stats_ready``: rows already hold the window's Hampel statistics.  ``corners``,
    ``offset``: the segment's corner statistics and the window's first row in the
    segment (see :func:`_find_corner`; ``offset < 0``: computed on the window).
    ``two_scale > 0``: the two-sided family's one time scale (``two_sided_scale``).
    The two-sided time scale returned is NaN when that family found nothing.
    ``side_cache`` (2, 8): the one-sided families' estimates (the rows of ``pts``, then
    1.0 when found), stored (``side_mode`` 1) or taken instead of computed (2): they do
    not depend on the two-sided family's scale, so the second pass of
    ``smoothed_scales`` need not climb their ladders again.
    """
    (
        bandwidth,
        spread,
        smoothness,
        fixed_scale,
        min_scale,
        max_scale,
        degree,
        time_degree,
        cross_time,
        top_share,
        corners_on,
        bias_test,
        family_degree,
    ) = params
    n_all = times.shape[0]
    tk = times[k]
    if not stats_ready:
        _hampel_stats(times, points, n_all, rows, small, 0, n_all)
    _hampel_mask(n_all, noise, rows)
    mask = rows[_MASK]
    pk = small[_VEC][_PK]
    if virtual:
        mask[k] = 1.0
    for j in range(3):
        pk[j] = rows[_MED + j, k] if mask[k] > 0.0 and not virtual else points[k, j]
    if bandwidth > 0.0:
        floor = bandwidth
    else:
        floor = max(NOISE_BANDWIDTHS * math.sqrt(3.0) * noise, MIN_BANDWIDTH)
    gamma = GAMMA * smoothness
    # candidate scales
    still_above = np.inf  # see local._select
    if fixed_scale > 0.0:
        h0 = fixed_scale
        last = fixed_scale
    else:
        if n_all > 1:  # the median interval, in a row that is free until the distances below
            gaps = rows[_D2]
            for i in range(n_all - 1):
                gaps[i] = times[i + 1] - times[i]
            dt = _median(gaps, n_all - 1)
        else:
            dt = min_scale
        h0 = max(min_scale, dt)
        last = max_scale * (1 + 1e-12)
        if not virtual:
            still_above = max_scale * top_share * (1 + 1e-12)
    tau_all = rows[_TAU]
    ahead = False
    end = -np.inf  # the last measured sample's tau (see local.estimate)
    for i in range(n_all):
        tau_all[i] = times[i] - tk
        if mask[i] == 0.0:
            if tau_all[i] > 0.0:
                ahead = True
            end = max(end, tau_all[i])
    has_end = virtual and not ahead and end > -np.inf
    if noise > 0.0 and not virtual and corners_on:  # offline only, as local.estimate
        j, le, ri = _find_corner(
            tau_all, n_all, points, mask, k, noise, gamma, rows, small, corners, offset
        )
        if j >= 0:  # the neighbourhood stops at the corner (see local.estimate)
            gain, hs = _corner_fit(tau_all, n_all, points, mask, j, le, ri, k, out, small)
            flags_out = _F_CORNER
            if mask[k] > 0.0:
                flags_out |= _F_OUTLIER | _implausible(out, points, k, rows)
            return flags_out, hs / WINDOW_SCALES, floor, gain, np.nan
    nsides = 3 if 0 < k < n_all - 1 and not virtual else 1
    size = 0.0  # the scale tests' noise is at least rounding (see local.ROUNDING_NOISE)
    for i in range(n_all):
        for j in range(3):
            size = max(size, abs(points[i, j]))
    test_noise = max(noise, ROUNDING_NOISE * size)
    if bandwidth <= 0.0:  # each family's window spread, from one distance per sample
        d2 = rows[_D2]
        for i in range(n_all):
            dx = points[i, 0] - pk[0]
            dy = points[i, 1] - pk[1]
            dz = points[i, 2] - pk[2]
            d2[i] = dx * dx + dy * dy + dz * dz
    ranges = small[_WR]
    _forget_time_weights(ranges)  # none kept yet (see _select)
    pts = small[_PTS]  # rows: point, then (flags, time scale, bandwidth, gain) per family
    nfound = 0
    h_two = np.nan
    for si in range(nsides):
        side = 0 if si == 0 else (-1 if si == 1 else 1)
        fixed = side == 0 and two_scale > 0.0
        if si > 0 and side_mode == 2:  # as the first pass found them
            if side_cache[si - 1, 7] > 0.0:
                for j in range(7):
                    pts[nfound, j] = side_cache[si - 1, j]
                nfound += 1
            continue
        found, f, h, s, g = _select(
            tau_all,
            n_all,
            points,
            two_scale if fixed else h0,
            two_scale if fixed else last,
            still_above,
            two_scale if fixed else fixed_scale,
            side,
            test_noise,
            floor,
            gamma,
            bandwidth,
            spread,
            degree if side == 0 else min(degree, SIDE_DEGREE),
            time_degree if side == 0 else min(time_degree, SIDE_DEGREE),
            cross_time,
            bias_test,
            virtual,
            has_end,
            end,
            pts[nfound],
            rows,
            small,
            1 if side == 0 and family_degree >= 0 and not virtual else 0,
        )
        if fixed:  # a scale off the ladder: its time weights serve no one-sided window
            _forget_time_weights(ranges)
        if found:
            if side == 0:
                h_two = h
            pts[nfound, 3] = f
            pts[nfound, 4] = h
            pts[nfound, 5] = s
            pts[nfound, 6] = g
            nfound += 1
        if si > 0 and side_mode == 1:
            side_cache[si - 1, 7] = 1.0 if found else 0.0
            for j in range(7):
                side_cache[si - 1, j] = pts[nfound - 1, j] if found else 0.0
    # the ladder one degree apart in time, with the bias test (config.family_time_degree)
    ramped = nfound
    if family_degree >= 0 and not virtual and nfound > 0:
        found, f, h, s, g = _select(
            tau_all, n_all, points, h0, last, still_above, fixed_scale, _I64(0), test_noise, floor,
            gamma, bandwidth, spread, degree, family_degree, cross_time, _BOOL(True),
            virtual, has_end, end, pts[nfound], rows, small, _I64(2),
        )  # fmt: skip
        if found:
            pts[nfound, 3] = f
            pts[nfound, 4] = h
            pts[nfound, 5] = s
            pts[nfound, 6] = g
            nfound += 1
    if nfound == 0:  # no measured sample within reach of any scale
        if virtual:  # not bridged: the dropout stays missing
            out[:] = np.nan
            return 0, 0.0, floor, np.inf, h_two
        for j in range(3):
            out[j] = pk[j]
        return _F_RAW, 0.0, floor, 3.0, h_two
    if nfound == 1 or noise <= 0.0:
        for j in range(3):
            out[j] = pts[0, j]
        flags_out = int(pts[0, 3])
        mix_h = pts[0, 4]
        mix_s = pts[0, 5]
        mix_gain = pts[0, 6]
    else:
        # fusion weights gain**-2, one-sided families ramped in, a lower degree too, a
        # higher one not (see local.estimate)
        wts = small[_VEC][_BUF]
        g0 = pts[0, 6]
        wts[0] = g0**-2
        total = wts[0]
        for i in range(1, nfound):
            gi = pts[i, 6]
            if i < ramped:
                wts[i] = _ramped_in(gi, g0, SIDE_PREFERENCE)
            elif family_degree < time_degree:
                wts[i] = _ramped_in(gi, g0, FAMILY_PREFERENCE)
            else:
                wts[i] = gi**-2
            total += wts[i]
        for j in range(3):
            out[j] = 0.0
        flags_out = 0
        mix_h = 0.0
        mix_s = 0.0
        mix_gain = 0.0
        for i in range(nfound):
            share = wts[i] / total
            if share == 0.0:
                continue
            for j in range(3):
                out[j] += share * pts[i, j]
            flags_out |= int(pts[i, 3])
            mix_h += share * pts[i, 4]
            mix_s += share * pts[i, 5]
            mix_gain += share * pts[i, 6]
    if virtual:
        flags_out |= _F_INTERPOLATED
        flags_out |= _implausible_bridge(out, times, points, mask, k, n_all, test_noise, small)
    elif mask[k] > 0.0:
        flags_out |= _F_OUTLIER | _implausible(out, points, k, rows)
    return flags_out, mix_h, mix_s, mix_gain, h_two


@_jit
def _ramped_in(gain, two, preference):
    """Kernel twin of local._ramped_in: the fusion weight gain**-2, ramped in below
    ``preference`` times the two-sided gain ``two``."""
    return gain**-2 * min(1.0, max(0.0, preference * two / gain - 1.0))


@_jit
def _implausible_bridge(out, times, points, mask, k, n, noise, small):
    """Kernel twin of local.implausible_bridge: puts the straight line (or the last
    position) into ``out`` and returns _F_DEGREE when the bridged estimate strays."""
    base = HAMPEL_NOISES * math.sqrt(3.0) * noise
    a = k - 1
    while a >= 0 and mask[a] > 0.0:
        a -= 1
    b = k + 1
    while b < n and mask[b] > 0.0:
        b += 1
    guess = small[_VEC][_Y]
    if a >= 0 and b < n:
        f = (times[k] - times[a]) / (times[b] - times[a])
        chord = 0.0
        for j in range(3):
            guess[j] = (1.0 - f) * points[a, j] + f * points[b, j]
            chord += (points[b, j] - points[a, j]) ** 2
        allow = 0.5 * math.sqrt(chord) + base
    else:
        side = small[_VEC][_STEPS]  # the nearest measured samples on the one side, in order
        m = 0
        if a >= 0:
            i = a
            while i >= 0 and m < BRIDGE_SPEED_SAMPLES:
                if mask[i] == 0.0:
                    side[m] = i
                    m += 1
                i -= 1
            for q in range(m // 2):  # increasing time, as local.implausible_bridge
                side[q], side[m - 1 - q] = side[m - 1 - q], side[q]
            ref = int(side[m - 1])
        else:
            i = b
            while i < n and m < BRIDGE_SPEED_SAMPLES:
                if mask[i] == 0.0:
                    side[m] = i
                    m += 1
                i += 1
            ref = int(side[0])
        speed = 0.0
        if m > 1:
            buf = small[_VEC][_BUF]
            for q in range(m - 1):
                i0 = int(side[q])
                i1 = int(side[q + 1])
                dx = points[i1, 0] - points[i0, 0]
                dy = points[i1, 1] - points[i0, 1]
                dz = points[i1, 2] - points[i0, 2]
                buf[q] = math.sqrt(dx * dx + dy * dy + dz * dz) / (times[i1] - times[i0])
            speed = _median_small(buf, m - 1)
        for j in range(3):
            guess[j] = points[ref, j]
        allow = 2.0 * speed * abs(times[k] - times[ref]) + base
    d = 0.0
    for j in range(3):
        d += (out[j] - guess[j]) ** 2
    if math.sqrt(d) <= allow:
        return 0
    for j in range(3):
        out[j] = guess[j]
    return _F_DEGREE


@_jit
def _implausible(out, points, k, rows):
    """Kernel twin of local.implausible_replacement: puts sample k back into ``out`` and
    returns _F_RAW when the outlier's replacement lies farther from its Hampel median
    than the sample itself; else 0."""
    d_out = 0.0
    d_in = 0.0
    for j in range(3):
        m = rows[_MED + j, k]
        d_out += (out[j] - m) ** 2
        d_in += (points[k, j] - m) ** 2
    if d_out <= d_in:
        return 0
    for j in range(3):
        out[j] = points[k, j]
    return _F_RAW


def _tuning() -> tuple[float, ...]:
    return (
        GAMMA, AGREEMENT_MAX_GAIN, BIAS_GAMMAS, EXTRAPOLATION_MAX_GAIN, BRIDGE_SPEED_SAMPLES, HAMPEL_GAP, HAMPEL_HALF, HAMPEL_NOISES, MIN_BANDWIDTH,
        NOISE_BANDWIDTHS, RAMP, SCALE_RATIO, SIDE_DEGREE, SIDE_PREFERENCE, FAMILY_PREFERENCE,
        SPREAD_BANDWIDTHS, WINDOW_SCALES, TIME_EPS, MAX_TIME_SCALE, MAX_GAP, AUTO_SCALE_INTERVALS,
        AUTO_GAP_INTERVALS, INTERVAL_HISTORY, LAG_TOLERANCE, DEFAULT_TOL, DEFAULT_MAX_ITER, CORNER_CHI2, CORNER_FULL_NULL, CORNER_MIN_SIDE, CORNER_REACH, CORNER_SEP,
        KNOT_MIN_SIDE, KNOT_STEPS, *CORNER_SPANS, GAIN_MARGIN, ROUNDING_NOISE, SCALE_SMOOTHING,
        SUSPECTED_CORNER, _IDENTICAL_VAR, _ON_LINE, _RCOND, _ROUNDING,
        _F_DEGREE, _F_MEAN, _F_OUTLIER, _F_INTERPOLATED, _F_RAW, _F_CORNER,
    )  # fmt: skip


_compiled_tuning = _jit(_tuning)


def compiled_constants() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The tuning constants as the compiled (possibly cached) code sees them, and as Python does."""
    return tuple(float(v) for v in _compiled_tuning()), tuple(float(v) for v in _tuning())


def refresh_stale_cache() -> bool:
    """Compile afresh instead of running cached code built with other constants.

    numba freezes the constants this module imports (from :mod:`mlsstream.local`,
    :mod:`mlsstream.mls`, :mod:`mlsstream.config` and the flag values) into its cached
    machine code, and re-validates the cache against this file's contents only.  An
    upgrade or an edit that changes a constant elsewhere would therefore run the old
    value without a word (pip leaves numba's cache files behind).  Called at import:
    when the cached constants differ from the current ones, every cache of this module
    is flushed, so each function compiles on its first call with the current values.
    Returns whether it flushed.
    """
    compiled, current = compiled_constants()
    if compiled == current:
        return False
    for obj in list(globals().values()):
        cache = getattr(obj, "_cache", None)
        if isinstance(obj, nb.core.dispatcher.Dispatcher) and cache is not None:
            cache.flush()
    _compiled_tuning.recompile()
    return True


def compiled_on_disk() -> bool:
    """Whether every entry point of this module has cached machine code on disk.

    Where one has not, its first call compiles (1 to 2 minutes on the 2-core build
    machine for all of them); the command line says so first.  True where numba's cache
    layout cannot be read (nothing to announce then).
    """
    for entry in (_estimate, _offline_pass, _feed_block, _flush_track):
        cache_file = getattr(getattr(entry, "_cache", None), "_cache_file", None)
        index = getattr(cache_file, "_index_path", None)
        if isinstance(index, str) and not os.path.exists(index):
            return False
    return True


@_jit
def _carve(flat, cap):
    """The arrays of a :class:`Workspace` for windows of ``cap`` rows, as views of ``flat``:
    rows, small, times, points, out, no_corners."""
    a = _ROWS * cap
    b = a + _SLOTS * 64
    c = b + 4 * cap
    rows = flat[:a].reshape((_ROWS, cap))
    small = flat[a:b].reshape((_SLOTS, 8, 8))
    times = flat[b : b + cap]
    points = flat[b + cap : c].reshape((cap, 3))
    return rows, small, times, points, flat[c : c + 3], flat[c + 3 : c + 6].reshape((3, 1))


def _flat_size(cap: int) -> int:
    """Length of the flat buffer that :func:`_carve` divides for windows of ``cap`` rows."""
    return (_ROWS + 4) * cap + _SLOTS * 64 + 6


@_jit
def _flat_capacity(flat):
    """The ``cap`` of a flat workspace buffer: the inverse of :func:`_flat_size`."""
    return (flat.shape[0] - 6 - _SLOTS * 64) // (_ROWS + 4)


class Workspace:
    """Preallocated scratch for windows of up to ``capacity`` samples (one spare row for
    a bridged dropout's first guess).

    All arrays are views of one flat buffer, ``flat``, so that a compiled
    call takes the whole workspace as one argument (see :func:`_carve`).
    """

    def __init__(self, capacity: int) -> None:
        cap = max(int(capacity), 8) + 1
        self.capacity = cap - 1
        self.flat = np.zeros(_flat_size(cap))
        (
            self.rows,
            self.small,
            self.times,  # a window with an inserted guess (_stream_step)
            self.points,
            self.out,
            self.no_corners,  # a single window: corners found on the window
        ) = getattr(_carve, "py_func", _carve)(self.flat, cap)  # numpy views: see _NO_REFCOUNTS

    def ensure(self, n: int) -> Workspace:
        """This workspace, or a larger one when a window exceeds the capacity."""
        return self if n <= self.capacity else Workspace(2 * n)


def _params(config: SmootherConfig) -> tuple[float, ...]:
    """bandwidth, spread, smoothness, time scale, min and max time scale, degree, time degree,
    cross_time, top share (see local._select's still_above), corners_on, bias_test,
    family degree (config.family_time_degree, -1 for none): the config as the one
    ``params`` tuple the compiled functions take."""
    return (
        -1.0 if config.bandwidth is None else float(config.bandwidth),
        float(spread_bandwidths(config)),
        float(config.smoothness),
        -1.0 if config.time_scale is None else float(config.time_scale),
        float(config.min_time_scale),
        float(config.limits(None)[0]),
        int(config.fit_degree),
        int(config.fit_time_degree),
        bool(config.cross_on_time),
        float(config.top_share),
        bool(config.automatic_corners),
        bool(config.bias_test),
        -1 if config.family_time_degree is None else int(config.family_time_degree),
    )


def robust_noise(times: FloatArray, points: FloatArray) -> float:
    """Compiled twin of :func:`mlsstream.local.robust_noise`."""
    n = times.shape[0]
    ws = Workspace(n)
    return float(_robust_noise(times, points, n, ws.rows, ws.small))


def estimate(
    times: FloatArray,
    points: FloatArray,
    k: int,
    *,
    noise: float,
    config: SmootherConfig,
    workspace: Workspace,
    virtual: bool = False,
    two_sided_scale: float | None = None,
) -> tuple[FloatArray, int, float, float, float]:
    """Compiled twin of :func:`mlsstream.local.estimate` (on its window: corner
    statistics are computed there).

    Returns
    -------
    point : (3,) ndarray
        A view into the workspace, valid until the next call.
    flags : int
    time_scale, bandwidth, gain : float
    """
    ws = workspace.ensure(times.shape[0])
    flags, h, s, gain, _two = _estimate(
        times, points, k, virtual, noise, _params(config), ws.out, ws.rows, ws.small, False,
        ws.no_corners, -1, 0.0 if two_sided_scale is None else float(two_sided_scale),
        ws.small[_SIDES], 0,
    )  # fmt: skip
    return ws.out, int(flags), float(h), float(s), float(gain)


@_jit
def _stream_step(track, flat, settings, t_query, virtual):
    """Smooth the streaming sample at time ``t_query`` (seconds) against a tracker's ring.

    ``track``: the tracker's state (see :func:`_track_parts`: the ring, as
    :class:`mlsstream.ring.RingBuffer` keeps it, and its Hampel statistics, see
    :func:`_cached_hampel_stats`).  ``flat``: a workspace; ``settings``: past
    span (< 0: from the automatic top time scale), ahead, noise (< 0: the
    window's robust noise level, started from the tracker's last), then
    :func:`_params` (the top time scale < 0: automatic, see :func:`_limits`;
    see :class:`StreamTracks`).

    The window is the rows within the past span before and ``ahead`` after
    ``t_query``.  A ``virtual`` query (a dropout) is inserted at its place
    with the linear interpolation of its neighbours as first guess (see
    smoother.with_guess).  Returns the flags (the point is the workspace's
    ``out``), or -1 when no measured sample is in reach (the output is then NaN).
    """
    store, cache, _pend = _track_parts(track)
    c = cache.shape[0]
    head = int(track[_T_HEAD])
    size = int(track[_T_SIZE])
    rows, small, vtimes, vpoints, out, no_corners = _carve(flat, _flat_capacity(flat))
    top = _limits(settings, _interval(track))[0]
    past_span = settings[0] if settings[0] >= 0.0 else WINDOW_SCALES * top + TIME_EPS
    noise = settings[2]
    params = (
        settings[3], settings[4], settings[5], settings[6], settings[7], top,
        int(settings[9]), int(settings[10]), settings[11] > 0.0, settings[12], settings[13] > 0.0,
        settings[14] > 0.0, int(settings[15]),
    )  # fmt: skip
    end = head + c
    start = end - size
    times = store[start:end]
    lo = np.searchsorted(times, t_query - past_span, side="left")
    hi = np.searchsorted(times, t_query + settings[1] + track[_T_TOL], side="right")
    n = hi - lo
    if n == 0:
        out[:] = np.nan
        return -1
    tw = times[lo:hi]
    pw = store[2 * c :].reshape((2 * c, 3))[start + lo : start + hi]
    k = np.searchsorted(tw, t_query)
    _cached_hampel_stats(tw, pw, n, rows, small, cache, start + lo)
    if noise < 0.0:
        noise = _noise_given_stats(tw, pw, n, rows, track[_T_NOISE], small[_VEC][_BUF])
        track[_T_NOISE] = noise
    stats_ready = not virtual  # a bridged window gains a row: its statistics differ
    if virtual:
        for i in range(k):
            vtimes[i] = tw[i]
            for j in range(3):
                vpoints[i, j] = pw[i, j]
        for i in range(k, n):
            vtimes[i + 1] = tw[i]
            for j in range(3):
                vpoints[i + 1, j] = pw[i, j]
        vtimes[k] = t_query
        if 0 < k < n:
            f = (t_query - tw[k - 1]) / (tw[k] - tw[k - 1])
            for j in range(3):
                vpoints[k, j] = (1.0 - f) * pw[k - 1, j] + f * pw[k, j]
        else:
            nearest = k if k < n else n - 1
            for j in range(3):
                vpoints[k, j] = pw[nearest, j]
        tw = vtimes[: n + 1]
        pw = vpoints[: n + 1]
    flags, h, s, _g, _two = _estimate(
        tw,
        pw,
        k,
        virtual,
        noise,
        params,
        out,
        rows,
        small,
        stats_ready,
        no_corners,  # corners are found offline only
        _I64(-1),
        0.0,
        small[_SIDES],
        _I64(0),
    )
    if virtual and not (np.isfinite(out[0]) and np.isfinite(out[1]) and np.isfinite(out[2])):
        return -1
    _tally_scales(track, h, s)
    return flags


@_jit_inline
def _tally_scales(track, h, s):
    """Count an output's time scale ``h`` (s) and bandwidth ``s`` (m) in the track's
    header (smoother.ScaleTally.add, which skips the same non-positive or NaN ones)."""
    if not (h > 0.0 and s > 0.0 and np.isfinite(h) and np.isfinite(s)):
        return
    if track[_T_SC_COUNT] == 0.0:
        track[_T_SC_MIN_H] = h
        track[_T_SC_MAX_H] = h
    else:
        track[_T_SC_MIN_H] = min(track[_T_SC_MIN_H], h)
        track[_T_SC_MAX_H] = max(track[_T_SC_MAX_H], h)
    track[_T_SC_COUNT] += 1.0
    track[_T_SC_LOG_H] += math.log(h)
    track[_T_SC_LOG_S] += math.log(s)


# ---------------------------------------------------------------- streaming state machine
# The per-tracker state of StreamingSmoother in one flat array (see _track_parts), so
# that a sample in, and the samples it releases out, cost one compiled call.  The Python
# state machine of StreamingSmoother (reference engine) is its slow, obvious twin.
_T_HEAD = 0  # ring: next write row
_T_SIZE = 1  # ring: samples kept
_T_PHEAD = 2  # pending queue: oldest entry
_T_PCOUNT = 3  # pending queue: entries
_T_START = 4  # 1.0: the next measured sample starts a segment
_T_LAST = 5  # newest time seen (with a position or not)
_T_LAST_REAL = 6  # newest time with a position
_T_CAP = 7  # ring capacity c
_T_PCAP = 8  # pending queue capacity
# counters (SmootherStats)
_T_RECEIVED = 9
_T_EMITTED = 10
_T_NON_FINITE = 11  # rejected: non_finite_time
_T_NON_INCREASING = 12  # rejected: non_increasing_time
_T_UNREACHED = 13  # rejected: missing (a dropout out of reach)
_T_SEGMENTS = 14
_T_FALLBACKS = 15
_T_TRUNCATED = 16
_T_INTERPOLATED = 17
_T_NOISE = 18  # the last window's noise level (-1: none yet), a start for the next
# the tracker's sample interval (for the automatic limits): the median of a history of
# its last intervals between measured samples, kept across segment breaks
_T_IVSLOW = 19  # intervals in the history long enough to matter (see _interval)
_T_IVCOUNT = 20  # intervals in the history
_T_IVHEAD = 21  # its next slot
_T_IVALS = 22  # the history, INTERVAL_HISTORY slots, then as many for sorting a copy
# fixed lag: the lag tolerance (config.lag_tolerance) for the history's median, kept as
# each interval comes in (one median a sample: _drain_track and _stream_step read it)
_T_TOL = _T_IVALS + 2 * INTERVAL_HISTORY
# the scales chosen for the outputs (StreamTracks.scales): how many, the sums of the
# logarithms of the time scales and bandwidths, the smallest and largest time scale
_T_SC_COUNT = _T_TOL + 1
_T_SC_LOG_H = _T_TOL + 2
_T_SC_LOG_S = _T_TOL + 3
_T_SC_MIN_H = _T_TOL + 4
_T_SC_MAX_H = _T_TOL + 5
_T_HEADER = _T_TOL + 6
#: Intervals up to this (seconds) leave the automatic limits at their seconds.
_SHORT_INTERVAL = min(MAX_TIME_SCALE / AUTO_SCALE_INTERVALS, MAX_GAP / AUTO_GAP_INTERVALS)
#: Columns of a streaming output row: t, x, y, z, flags, row.
OUT_COLUMNS = 6
_F_MISSING = int(Flag.MISSING)
_F_SEGMENT = int(Flag.SEGMENT_START)
_F_FALLBACKS = int(Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW)
# settings beyond _stream_step's: the lag, max_gap (< 0: automatic) and the time tolerance
_S_LAG = 16
_S_MAX_GAP = 17
_S_EPS = 18
_S_TOP = 8  # the top time scale, one of _params (< 0: automatic)
_S_MIN_SCALE = 7


@_jit
def _limits(settings, interval):
    """Kernel twin of config.auto_limits: (top time scale, gap limit), seconds, for a
    sample interval (< 0: not known yet)."""
    top = settings[_S_TOP]
    gap = settings[_S_MAX_GAP]
    if top < 0.0:
        top = max(MAX_TIME_SCALE, settings[_S_MIN_SCALE])
        if interval > 0.0:
            top = max(top, AUTO_SCALE_INTERVALS * interval)
    if gap < 0.0:
        gap = MAX_GAP
        if interval > 0.0:
            gap = max(gap, AUTO_GAP_INTERVALS * interval)
    return top, gap


@_jit
def _push_interval(track, dt):
    """Add an interval (seconds) to the tracker's history (the oldest falls out)."""
    m = INTERVAL_HISTORY
    head = int(track[_T_IVHEAD])
    if track[_T_IVCOUNT] == m and track[_T_IVALS + head] > _SHORT_INTERVAL:
        track[_T_IVSLOW] -= 1
    if dt > _SHORT_INTERVAL:
        track[_T_IVSLOW] += 1
    track[_T_IVALS + head] = dt
    track[_T_IVHEAD] = (head + 1) % m
    track[_T_IVCOUNT] = min(track[_T_IVCOUNT] + 1, m)


@_jit
def _interval(track):
    """The tracker's sample interval as the limits need it: the median of its history
    (-1: empty).  While every interval in it is short enough that the limits are their
    seconds whatever the median (the newest stands in: same limits), no median is taken:
    it cost 0.15 us a sample."""
    count = int(track[_T_IVCOUNT])
    if count == 0:
        return -1.0
    if track[_T_IVSLOW] == 0:
        return track[_T_IVALS + (int(track[_T_IVHEAD]) - 1) % INTERVAL_HISTORY]
    return _median_interval(track)


@_jit
def _median_interval(track):
    """The median of the tracker's interval history (-1: empty), as smoother._Track.interval."""
    count = int(track[_T_IVCOUNT])
    if count == 0:
        return -1.0
    m = INTERVAL_HISTORY
    buf = track[_T_IVALS + m : _T_IVALS + 2 * m]
    for i in range(count):
        buf[i] = track[_T_IVALS + i]
    return _median_small(buf, count)


@_jit
def _update_lag_tolerance(track, settings):
    """track[_T_TOL] = SmootherConfig.lag_tolerance for the tracker's interval (0 without
    a lag or an interval)."""
    if settings[_S_LAG] > 0.0 and track[_T_IVCOUNT] > 0:
        track[_T_TOL] = LAG_TOLERANCE * _median_interval(track)


def _track_size(capacity: int, pending: int) -> int:
    """Length of a track array for a ring of ``capacity`` and ``pending`` queue entries."""
    return _T_HEADER + 15 * capacity + 3 * pending


@_jit
def _track_parts(track):
    """Views of a track array: the ring's store (see RingBuffer.store), its Hampel cache
    (c, 7) and the pending queue (P, 3): time, flags, row."""
    c = int(track[_T_CAP])
    p = int(track[_T_PCAP])
    a = _T_HEADER + 8 * c
    b = a + 7 * c
    store = track[_T_HEADER:a]
    cache = track[a:b].reshape((c, 7))
    pend = track[b : b + 3 * p].reshape((p, 3))
    return store, cache, pend


@_jit_inline
def _emit_oldest(track, pend, flat, settings, out, nout):
    """Smooth the oldest pending sample into ``out[nout]``; returns the new output count."""
    npend = pend.shape[0]
    ph = int(track[_T_PHEAD])
    tq = pend[ph, 0]
    fl = int(pend[ph, 1])
    row = pend[ph, 2]
    track[_T_PHEAD] = (ph + 1) % npend
    track[_T_PCOUNT] -= 1
    virtual = (fl & _F_MISSING) != 0
    f = _stream_step(track, flat, settings, tq, virtual)
    if f < 0:
        track[_T_UNREACHED] += 1  # out of reach of every usable window
        return nout
    track[_T_EMITTED] += 1
    if virtual:
        track[_T_INTERPOLATED] += 1
    if f & _F_FALLBACKS:
        track[_T_FALLBACKS] += 1
    point = _carve(flat, _flat_capacity(flat))[4]
    out[nout, 0] = tq
    out[nout, 1] = point[0]
    out[nout, 2] = point[1]
    out[nout, 3] = point[2]
    out[nout, 4] = fl | f
    out[nout, 5] = row
    return nout + 1


@_jit_inline
def _drain_track(track, pend, flat, settings, now, out, nout):
    """Emit the pending samples whose lag has elapsed at time ``now`` (inf: all)."""
    due = now + settings[_S_EPS] + track[_T_TOL] - settings[_S_LAG]
    while track[_T_PCOUNT] > 0 and pend[int(track[_T_PHEAD]), 0] <= due:
        nout = _emit_oldest(track, pend, flat, settings, out, nout)
    return nout


@_jit
def _push_pending(track, pend, t, flags, row):
    npend = pend.shape[0]
    at = (int(track[_T_PHEAD]) + int(track[_T_PCOUNT])) % npend
    pend[at, 0] = t
    pend[at, 1] = flags
    pend[at, 2] = row
    track[_T_PCOUNT] += 1


@_jit_inline
def _feed(track, flat, settings, t, x, y, z, flags, row, out, nout):
    """One sample into its tracker's state (the compiled StreamingSmoother.update).

    Appends the samples it releases to ``out`` from row ``nout`` and returns
    the new count, or -1 (nothing changed) when the pending queue is full and
    must grow first (see :class:`StreamTracks`).  ``row`` < 0: the sample's
    index in its tracker's stream.
    """
    store, cache, pend = _track_parts(track)
    if track[_T_PCOUNT] >= pend.shape[0]:
        return -1
    if row < 0:
        row = track[_T_RECEIVED]
    track[_T_RECEIVED] += 1
    if not math.isfinite(t):
        track[_T_NON_FINITE] += 1
        return nout
    if t <= track[_T_LAST]:
        track[_T_NON_INCREASING] += 1
        return nout
    max_gap = _limits(settings, _interval(track))[1] + settings[_S_EPS]
    measured = math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
    if measured and track[_T_IVCOUNT] == 0 and track[_T_SIZE] > 0:
        # the tracker's first interval: its rate, not a gap (as smoother._reference_update)
        max_gap = _limits(settings, t - track[_T_LAST_REAL])[1] + settings[_S_EPS]
    if not measured:
        if track[_T_SIZE] > 0 and t - track[_T_LAST_REAL] <= max_gap:
            # a dropout shorter than max_gap: bridged once the lag has elapsed
            track[_T_LAST] = t
            _push_pending(track, pend, t, flags | _F_MISSING, row)
            return _drain_track(track, pend, flat, settings, t, out, nout)
        track[_T_LAST] = t  # its time is taken, as for a bridged one (smoother._reference_update)
        track[_T_UNREACHED] += 1
        # still a sample lag after the pending ones (as smoother._reference_update)
        return _drain_track(track, pend, flat, settings, t, out, nout)
    flags &= ~_F_MISSING  # a position is a measurement, whatever its flags say
    if t - track[_T_LAST_REAL] > max_gap and track[_T_SIZE] > 0:
        nout = _drain_track(track, pend, flat, settings, np.inf, out, nout)
        track[_T_HEAD] = 0
        track[_T_SIZE] = 0
        track[_T_START] = 1.0
    if math.isfinite(track[_T_LAST_REAL]):
        _push_interval(track, t - track[_T_LAST_REAL])
        _update_lag_tolerance(track, settings)
    track[_T_LAST] = t
    track[_T_LAST_REAL] = t
    c = cache.shape[0]
    head = int(track[_T_HEAD])
    store[head] = store[head + c] = t
    pbuf = store[2 * c :].reshape((2 * c, 3))
    pbuf[head, 0] = pbuf[head + c, 0] = x
    pbuf[head, 1] = pbuf[head + c, 1] = y
    pbuf[head, 2] = pbuf[head + c, 2] = z
    track[_T_HEAD] = (head + 1) % c
    track[_T_SIZE] = min(track[_T_SIZE] + 1, c)
    if track[_T_START] > 0.0:
        flags |= _F_SEGMENT
        track[_T_START] = 0.0
        track[_T_SEGMENTS] += 1
    _push_pending(track, pend, t, flags, row)
    while track[_T_PCOUNT] >= c:
        # the lag spans more samples than the ring holds: emit the oldest early,
        # while it is still in the buffer, and count it
        track[_T_TRUNCATED] += 1
        nout = _emit_oldest(track, pend, flat, settings, out, nout)
    return _drain_track(track, pend, flat, settings, t, out, nout)


@_jit
def _feed_one(track, flat, settings, t, x, y, z, flags, out):
    """:func:`_feed` of one sample, returning (count, then the first output row's t, x, y, z,
    flags): reading scalars back costs Python less than a row of ``out``."""
    n = _feed(track, flat, settings, t, x, y, z, flags, -1.0, out, _I64(0))
    if n <= 0:
        return n, 0.0, 0.0, 0.0, 0.0, 0
    return n, out[0, 0], out[0, 1], out[0, 2], out[0, 3], int(out[0, 4])


@_jit
def _feed_block(track, flat, settings, times, points, flags, rows, first, out):
    """Samples ``first, first + 1, ...`` of a block through :func:`_feed`.

    Returns (outputs, next sample): the next sample is ``len(times)`` unless the
    pending queue must grow first.
    """
    nout = _I64(0)
    for i in range(first, times.shape[0]):
        got = _feed(
            track, flat, settings, times[i], points[i, 0], points[i, 1], points[i, 2],
            flags[i], rows[i], out, nout,
        )  # fmt: skip
        if got < 0:
            return nout, i
        nout = got
    return nout, times.shape[0]


@_jit
def _flush_track(track, flat, settings, out):
    """End of stream for one tracker: emit every pending sample into ``out``."""
    _store, _cache, pend = _track_parts(track)
    return _drain_track(track, pend, flat, settings, np.inf, out, _I64(0))


class StreamTracks:
    """The compiled streaming state machine of :class:`mlsstream.smoother.StreamingSmoother`.

    Each tracker's state (ring buffer, Hampel cache, samples held back by the
    lag, counters) is one flat array made by :meth:`new_track`; :meth:`feed`
    takes one sample and :meth:`feed_block` many, each in one compiled call
    that writes the released samples into :attr:`out` as rows of
    :data:`OUT_COLUMNS`: t (seconds), x, y, z (metres), flags, row (the
    caller's row id, or the sample's index in its tracker's stream).
    """

    def __init__(self, config: SmootherConfig, *, time_eps: float) -> None:
        self.capacity = int(config.capacity)
        self.ws = Workspace(self.capacity)
        noise = -1.0 if config.noise is None else float(config.noise)
        lag = float(config.effective_lag)
        auto_top = config.max_time_scale is None and config.time_scale is None
        self.settings = np.array(
            [
                -1.0 if auto_top else float(config.past_span), lag + time_eps, noise,
                *_params(config), lag, -1.0 if config.max_gap is None else float(config.max_gap),
                float(time_eps),
            ]
        )  # fmt: skip
        if config.max_time_scale is None:
            self.settings[_S_TOP] = -1.0
        self._flat = self.ws.flat
        self._pending = 2 * self.capacity
        #: Output rows of the last call (valid until the next).
        self.out = np.zeros((self._pending + 1, OUT_COLUMNS))

    def new_track(self) -> FloatArray:
        """The state of a new tracker."""
        return self._make(self.capacity, 2 * self.capacity)

    def _make(self, capacity: int, pending: int) -> FloatArray:
        track = np.full(_track_size(capacity, pending), np.nan)
        track[:_T_HEADER] = 0.0
        track[_T_START] = 1.0
        track[_T_LAST] = track[_T_LAST_REAL] = -np.inf
        track[_T_NOISE] = -1.0
        track[_T_CAP] = capacity
        track[_T_PCAP] = pending
        return track

    def grow(self, track: FloatArray) -> FloatArray:
        """The same state with a pending queue twice as long (a long bridged dropout)."""
        c = int(track[_T_CAP])
        old = int(track[_T_PCAP])
        bigger = self._make(c, 2 * old)
        body = _T_HEADER + 15 * c
        bigger[:body] = track[:body]
        bigger[_T_PCAP] = 2 * old
        count = int(track[_T_PCOUNT])
        order = (int(track[_T_PHEAD]) + np.arange(count)) % old
        queue = track[body:].reshape(old, 3)
        bigger[body : body + 3 * count] = queue[order].reshape(-1)
        bigger[_T_PHEAD] = 0
        self._pending = max(self._pending, 2 * old)
        if self.out.shape[0] < self._pending + 1:
            self.out = np.zeros((self._pending + 1, OUT_COLUMNS))
        return bigger

    def feed(
        self, track: FloatArray, t: float, x: float, y: float, z: float, flags: int
    ) -> tuple[int, float, float, float, float, int]:
        """One sample (seconds, metres, input flags).

        Returns the rows written to :attr:`out` (-1 when the track must
        :meth:`grow` first; nothing was changed), then the first row's t, x,
        y, z and flags.
        """
        return _feed_one(track, self._flat, self.settings, t, x, y, z, flags, self.out)

    def feed_block(
        self, track: FloatArray, times: FloatArray, points: FloatArray, flags: np.ndarray,
        rows: FloatArray, first: int,
    ) -> tuple[int, int]:  # fmt: skip
        """Samples ``first, ...`` of a block; returns (rows written to :attr:`out`, next sample).

        :attr:`out` must have room for the track's pending samples plus the block.
        """
        return _feed_block(track, self._flat, self.settings, times, points, flags, rows, first,
                           self.out)  # fmt: skip

    def reserve(self, rows: int) -> None:
        """Make :attr:`out` hold at least ``rows`` rows."""
        if self.out.shape[0] < rows:
            self.out = np.zeros((rows, OUT_COLUMNS))

    def flush(self, track: FloatArray) -> int:
        """Emit every pending sample of one tracker; returns the rows written to :attr:`out`."""
        return _flush_track(track, self._flat, self.settings, self.out)

    @staticmethod
    def pending(track: FloatArray) -> int:
        """Samples held back by the lag."""
        return int(track[_T_PCOUNT])

    @staticmethod
    def interval(track: FloatArray) -> float | None:
        """The tracker's sample interval: the median of its history (seconds), or None."""
        count = int(track[_T_IVCOUNT])
        if count == 0:
            return None
        return float(np.median(track[_T_IVALS : _T_IVALS + count]))

    @staticmethod
    def scales(track: FloatArray) -> tuple[int, float, float, float, float]:
        """The tally of the scales chosen for the tracker's outputs: (count, sum of the
        log time scales, sum of the log bandwidths, smallest and largest time scale), as
        :class:`mlsstream.smoother.ScaleTally` keeps it."""
        return (
            int(track[_T_SC_COUNT]), float(track[_T_SC_LOG_H]), float(track[_T_SC_LOG_S]),
            float(track[_T_SC_MIN_H]), float(track[_T_SC_MAX_H]),
        )  # fmt: skip

    @staticmethod
    def counters(track: FloatArray) -> dict[str, int]:
        """The tracker's counters, by :class:`mlsstream.smoother.SmootherStats` field."""
        return {
            "received": int(track[_T_RECEIVED]),
            "emitted": int(track[_T_EMITTED]),
            "non_finite_time": int(track[_T_NON_FINITE]),
            "non_increasing_time": int(track[_T_NON_INCREASING]),
            "missing": int(track[_T_UNREACHED]),
            "segments": int(track[_T_SEGMENTS]),
            "fallbacks": int(track[_T_FALLBACKS]),
            "lag_truncated": int(track[_T_TRUNCATED]),
            "interpolated": int(track[_T_INTERPOLATED]),
        }


@_jit_counted
def _smoothed_scales(times, scales, pools, out, stats):
    """Kernel twin of mlsstream.local.smoothed_scales: ``out`` (n,) seconds, NaN where
    ``scales`` is; ``pools`` (n,) bool; ``stats`` (n,) the corner statistics (0: none)."""
    n = times.shape[0]
    logs = np.empty(n)
    for i in range(n):
        logs[i] = math.log(scales[i]) if np.isfinite(scales[i]) and pools[i] else np.nan
    for j in range(n):
        out[j] = np.nan
        if not np.isfinite(scales[j]):
            continue
        sd = SCALE_SMOOTHING * scales[j]
        lo = np.searchsorted(times, times[j] - 3.0 * sd, side="left")
        hi = np.searchsorted(times, times[j] + 3.0 * sd, side="right")
        sw = 0.0
        sl = 0.0
        for i in range(lo, hi):
            if np.isfinite(logs[i]):
                x = (times[i] - times[j]) / sd
                w = math.exp(-0.5 * x * x)
                sw += w
                sl += w * logs[i]
        if sw > 0.0:
            out[j] = math.exp(sl / sw)
            for i in range(max(0, j - CORNER_SEP), min(n, j + CORNER_SEP + 1)):
                if stats[i] > SUSPECTED_CORNER * CORNER_CHI2:  # keep the ladder's dip
                    out[j] = min(out[j], scales[j])
                    break


@_jit
def _offline_stats(times, points, noise, params, seg, small):
    """The segment-wide Hampel statistics ``seg`` (a window's sample with its whole
    neighbourhood inside the window has the segment's; only the two at each end differ)
    and, when corners are detected, its outlier mask and the times from its start.
    Returns whether corners are detected (offline only, corners_on, as local.estimate)."""
    n = times.shape[0]
    _hampel_stats(times, points, n, seg, small, 0, n)
    if not (noise > 0.0 and params[10]):
        return False
    _hampel_mask(n, noise, seg)
    tau = seg[_TAU]
    for i in range(n):
        tau[i] = times[i] - times[0]
    return True


@_jit
def _offline_corners(points, noise, params, seg, small, corners, first, stop):
    """The corner statistics (local.segment_corner_statistics) of samples ``first <= i <
    stop`` of a segment: corners (3, n), the statistic and the samples before and after."""
    n = points.shape[0]
    gamma = GAMMA * params[2]
    for i in range(first, stop):
        st, le, ri = _corner_stat(seg[_TAU], n, points, seg[_MASK], i, noise, gamma, small)
        corners[0, i] = st
        corners[1, i] = le
        corners[2, i] = ri


@_jit
def _offline_pass(
    times, points, noise, past_span, params, smooth_scales, npass, seg, corners, second,
    sides, out, flags_out, scale_out, bw_out, two, rows, small, cand, first, stop,
):  # fmt: skip
    """Pass ``npass`` (0, or 1: at the smoothed scales ``second``) of the two-sided
    estimate over samples ``first <= j < stop`` of a segment.  Each sample's work reads
    only the segment's statistics and writes only its own entries, so disjoint ranges
    may run at once in threads, each with its own ``rows``, ``small`` and ``cand``
    (a workspace's; separate small arrays would share cache lines between cores)."""
    for j in range(first, stop):
        if npass == 1 and not second[j] > 0.0:  # no second pass (a corner fit)
            continue
        lo = np.searchsorted(times, times[j] - past_span, side="left")
        hi = np.searchsorted(times, times[j] + past_span, side="right")
        m = hi - lo
        for r in (_MED, _MED + 1, _MED + 2, _DEV, _ALLOW):
            for i in range(HAMPEL_HALF, m - HAMPEL_HALF):
                rows[r, i] = seg[r, lo + i]
        window = points[lo:hi]
        tw = times[lo:hi]
        _hampel_stats(tw, window, m, rows, small, 0, min(HAMPEL_HALF, m))
        _hampel_stats(tw, window, m, rows, small, max(HAMPEL_HALF, m - HAMPEL_HALF), m)
        f, h, s, _g, h_two = _estimate(
            times[lo:hi],
            window,
            j - lo,
            _BOOL(False),
            noise,
            params,
            cand,
            rows,
            small,
            _BOOL(True),
            corners,
            lo,
            second[j],
            sides[j if smooth_scales else 0],
            npass + 1 if smooth_scales else 0,
        )
        for d in range(3):
            out[j, d] = cand[d]
        flags_out[j] = f
        scale_out[j] = h
        bw_out[j] = s
        two[j] = h_two


#: Segments shorter than this (samples) are smoothed in one thread: below it, starting
#: threads costs more than it saves.
PARALLEL_MIN_SAMPLES = 400


def default_workers() -> int:
    """The threads offline smoothing uses by default: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


#: Ranges per thread: the work per sample varies (the corner test, the ladder's climb),
#: so each thread takes the next range when done with one.
_RANGES_PER_WORKER = 4


def _in_threads(work, n: int, workers: int) -> None:
    """Run ``work(first, stop, k)`` over ``range(n)`` cut into contiguous ranges, in
    ``workers`` threads (the compiled calls release the GIL); ``k`` is the index of
    the workspace the call may use, held by no other call meanwhile.  In this thread
    alone when one worker is asked for or the range is short."""
    if workers <= 1 or n < PARALLEL_MIN_SAMPLES:
        work(0, n, 0)
        return
    free: queue.SimpleQueue[int] = queue.SimpleQueue()
    for k in range(workers):
        free.put(k)

    def one(first: int, stop: int) -> None:
        k = free.get()
        try:
            work(first, stop, k)
        finally:
            free.put(k)

    cuts = np.linspace(0, n, workers * _RANGES_PER_WORKER + 1).astype(int).tolist()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(one, a, b) for a, b in pairwise(cuts) if b > a]
        for future in futures:
            future.result()


def smooth_segment(
    times: FloatArray,
    points: FloatArray,
    *,
    noise: float,
    config: SmootherConfig,
    workers: int | None = None,
) -> tuple[FloatArray, np.ndarray, FloatArray, FloatArray]:
    """Offline two-sided smoothing of one gap-free segment in compiled loops (two
    passes when ``config.smooths_scales``, as the reference engine's segment).

    ``workers``: threads sharing the corner statistics and each pass, by contiguous
    ranges of samples (default: :func:`default_workers`); every sample's result is
    the same whatever their number.  Returns the smoothed points (n, 3), flags (n,),
    and the time scale (seconds) and bandwidth (metres) used per sample.
    """
    t = np.ascontiguousarray(times, dtype=np.float64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    n = t.shape[0]
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    span = config.past_span
    width = (
        int(
            np.max(
                np.searchsorted(t, t + span, side="right")
                - np.searchsorted(t, t - span, side="left")
            )
        )
        if n
        else 1
    )
    spaces = [Workspace(width) for _ in range(workers if n >= PARALLEL_MIN_SAMPLES else 1)]
    params = _params(config)
    smooth_scales = bool(config.smooths_scales)
    out = np.empty((n, 3))
    flags = np.zeros(n, dtype=np.int64)
    scales = np.empty(n)
    bws = np.empty(n)
    seg = np.empty((_D2, n))  # the rows a segment's statistics use
    corners = np.zeros((3, n))  # per sample: statistic, samples before, after (0: none)
    two = np.empty(n)  # the two-sided family's time scale of the first pass
    second = np.zeros(n)  # the second pass's (local.smoothed_scales); 0: the ladder
    sides = np.zeros((n if smooth_scales else 1, 2, 8))  # the first pass's one-sided
    if _offline_stats(t, p, noise, params, seg, spaces[0].small):

        def corner_range(first: int, stop: int, k: int) -> None:
            _offline_corners(p, noise, params, seg, spaces[k].small, corners, first, stop)

        _in_threads(corner_range, n, len(spaces))
    for npass in range(2 if smooth_scales else 1):
        if npass == 1:  # an outlier's choice does not pool (local.smoothed_scales)
            _smoothed_scales(t, two, (flags & _F_OUTLIER) == 0, second, corners[0])

        def pass_range(first: int, stop: int, k: int, npass: int = npass) -> None:
            ws = spaces[k]
            _offline_pass(
                t, p, noise, span, params, smooth_scales, npass, seg, corners, second, sides,
                out, flags, scales, bws, two, ws.rows, ws.small, ws.out, first, stop,
            )  # fmt: skip

        _in_threads(pass_range, n, len(spaces))
    return out, flags, scales, bws


refresh_stale_cache()
