"""Compiled hot path of the space-time smoother (numba), equal to the reference to 1e-9.

:func:`mlsstream.local.estimate` (on top of :func:`mlsstream.mls.project`) is
the slow, obvious reference: readable numpy, one call per time scale.  This
module computes the same thing with numba: no Python objects per sample, the
workspace preallocated once (:class:`Workspace`), and an offline driver that
runs every window of a segment in one compiled loop.  The tests compare the
two on random windows.

Compilation is cached on disk (``cache=True``), so the cost (a few seconds) is
paid once per installation, not per run.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from mlsstream.config import MAX_DEGREE, WINDOW_SCALES, SmootherConfig
from mlsstream.local import (
    GAMMA,
    HAMPEL_HALF,
    HAMPEL_NOISES,
    MIN_BANDWIDTH,
    NOISE_BANDWIDTHS,
    RAMP,
    SCALE_RATIO,
    SIDE_DEGREE,
    SIDE_PREFERENCE,
    spread_bandwidths,
)
from mlsstream.mls import _IDENTICAL_VAR, _ON_LINE, _RCOND, DEFAULT_MAX_ITER, DEFAULT_TOL
from mlsstream.sample import Flag, FloatArray

_F_DEGREE = int(Flag.FALLBACK_DEGREE)
_F_MEAN = int(Flag.FALLBACK_MEAN)
_F_OUTLIER = int(Flag.OUTLIER)
_F_INTERPOLATED = int(Flag.INTERPOLATED)
_F_RAW = int(Flag.FALLBACK_RAW)
_MAXDEG = MAX_DEGREE + 1  # coefficients of the highest degree

_jit = nb.njit(cache=True, fastmath=False, nogil=True)


@_jit
def _principal_axis(cov: np.ndarray, u: np.ndarray) -> float:
    """Largest eigenvalue of a symmetric 3 x 3 matrix and its unit eigenvector (into ``u``).

    Cyclic Jacobi rotations: accurate to rounding even for close eigenvalues,
    and far cheaper than a LAPACK call from compiled code.
    """
    a = cov.copy()
    v = np.eye(3)
    scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2]) + 1e-300
    prev_off = np.inf
    for _sweep in range(60):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        if off <= 1e-30 * scale * scale or off >= prev_off:
            break
        prev_off = off
        for pq in range(3):
            if pq == 0:
                p, q = 0, 1
            elif pq == 1:
                p, q = 0, 2
            else:
                p, q = 1, 2
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * c
            for k in range(3):
                akp = a[k, p]
                akq = a[k, q]
                a[k, p] = c * akp - sn * akq
                a[k, q] = sn * akp + c * akq
            for k in range(3):
                apk = a[p, k]
                aqk = a[q, k]
                a[p, k] = c * apk - sn * aqk
                a[q, k] = sn * apk + c * aqk
            for k in range(3):
                vkp = v[k, p]
                vkq = v[k, q]
                v[k, p] = c * vkp - sn * vkq
                v[k, q] = sn * vkp + c * vkq
    best = 0
    if a[1, 1] > a[best, best]:
        best = 1
    if a[2, 2] > a[best, best]:
        best = 2
    for k in range(3):
        u[k] = v[k, best]
    return a[best, best]


@_jit
def _eigvals_ok(m: np.ndarray, n: int) -> bool:
    """Is the n x n leading block of the symmetric matrix ``m`` well conditioned (see mls._RCOND)?

    Eigenvalues by cyclic Jacobi rotations (n <= 4).
    """
    if n == 1:
        return True
    a = np.empty((_MAXDEG, _MAXDEG))
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j]
    scale = 0.0
    for i in range(n):
        scale += abs(a[i, i])
    scale += 1e-300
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
    lo = a[0, 0]
    hi = a[0, 0]
    for i in range(1, n):
        lo = min(lo, a[i, i])
        hi = max(hi, a[i, i])
    return lo > _RCOND * hi


@_jit
def _solve_small(m: np.ndarray, rhs: np.ndarray, n: int, ncol: int, out: np.ndarray) -> None:
    """Solve the n x n SPD system m x = rhs[:, :ncol] by Cholesky, into out[:n, :ncol]."""
    lmat = np.zeros((_MAXDEG, _MAXDEG))
    for i in range(n):
        for j in range(i + 1):
            acc = m[i, j]
            for kk in range(j):
                acc -= lmat[i, kk] * lmat[j, kk]
            if i == j:
                lmat[i, i] = math.sqrt(acc) if acc > 0.0 else 1e-300
            else:
                lmat[i, j] = acc / lmat[j, j]
    for c in range(ncol):
        y = np.zeros(_MAXDEG)
        for i in range(n):
            acc = rhs[i, c]
            for kk in range(i):
                acc -= lmat[i, kk] * y[kk]
            y[i] = acc / lmat[i, i]
        for i in range(n - 1, -1, -1):
            acc = y[i]
            for kk in range(i + 1, n):
                acc -= lmat[kk, i] * out[kk, c]
            out[i, c] = acc / lmat[i, i]


@_jit
def _poly_fit(x, y, ncols, w, n, degree, scale, x0, coef, work):
    """Kernel twin of mls._poly_fit.  Returns (degree used, gain); coefficients into ``coef``."""
    m = work[0]
    rhs = work[1]
    sol = work[2]
    pw = np.empty(_MAXDEG)
    for deg in range(degree, -1, -1):
        nc = deg + 1
        m[:, :] = 0.0
        rhs[:, :] = 0.0
        for i in range(n):
            xs = x[i] / scale
            pw[0] = 1.0
            for a in range(1, nc):
                pw[a] = pw[a - 1] * xs
            for a in range(nc):
                wa = w[i] * pw[a]
                for b in range(nc):
                    m[a, b] += wa * pw[b]
                for c in range(ncols):
                    rhs[a, c] += wa * y[i, c]
        if deg == 0 or _eigvals_ok(m, nc):
            _solve_small(m, rhs, nc, ncols, coef)
            # gain: z = m^-1 powers(x0); ell_i = w_i * (v_i . z)
            e = np.zeros((_MAXDEG, 1))
            xs0 = x0 / scale
            pv = 1.0
            for a in range(nc):
                e[a, 0] = pv
                pv *= xs0
            _solve_small(m, e, nc, 1, sol)
            gain = 0.0
            for i in range(n):
                xs = x[i] / scale
                acc = 0.0
                pv = 1.0
                for a in range(nc):
                    acc += pv * sol[a, 0]
                    pv *= xs
                ell = w[i] * acc
                gain += ell * ell
            return deg, gain
    return 0, 0.0  # unreachable


@_jit
def _project(
    p, n, r, s, base, tau, degree, time_degree, cross_time, tol, max_iter, out, scratch, line
):
    """Kernel twin of mls.project with weights, times and ``init``.  Returns (flags, gain, residual).

    ``cross_time``: mls.project's ``cross_on_time``.

    ``line`` (2, 3) holds the warm-start line (origin, direction; a zero
    direction means none) on entry and the fitted line on exit.
    """
    w = scratch[0]
    t_along = scratch[1]
    cross = scratch[2]
    work = scratch[3]
    coef = scratch[4]
    tcoef = scratch[5]
    two_s2 = 2.0 * s * s
    u = np.zeros(3)
    if line[1, 0] == 0.0 and line[1, 1] == 0.0 and line[1, 2] == 0.0:
        q = r.copy()
    else:
        q0 = line[0]
        u0 = line[1]
        along0 = (r[0] - q0[0]) * u0[0] + (r[1] - q0[1]) * u0[1] + (r[2] - q0[2]) * u0[2]
        q = q0 + along0 * u0
    have_line = False
    # weights from q (rescaled so the nearest point has weight 1)
    for it in range(max_iter + 1):
        mn = np.inf
        for i in range(n):
            dx = p[i, 0] - q[0]
            dy = p[i, 1] - q[1]
            dz = p[i, 2] - q[2]
            sq = dx * dx + dy * dy + dz * dz
            w[i] = sq
            if base[i] > 0.0:
                mn = min(mn, sq)
        for i in range(n):
            w[i] = math.exp(-(w[i] - mn) / two_s2) * base[i]
        if it == max_iter:
            break
        total = 0.0
        c = np.zeros(3)
        for i in range(n):
            total += w[i]
            c[0] += w[i] * p[i, 0]
            c[1] += w[i] * p[i, 1]
            c[2] += w[i] * p[i, 2]
        c /= total
        cov = np.zeros((3, 3))
        for i in range(n):
            dx = p[i, 0] - c[0]
            dy = p[i, 1] - c[1]
            dz = p[i, 2] - c[2]
            wi = w[i]
            cov[0, 0] += wi * dx * dx
            cov[0, 1] += wi * dx * dy
            cov[0, 2] += wi * dx * dz
            cov[1, 1] += wi * dy * dy
            cov[1, 2] += wi * dy * dz
            cov[2, 2] += wi * dz * dz
        cov[1, 0] = cov[0, 1]
        cov[2, 0] = cov[0, 2]
        cov[2, 1] = cov[1, 2]
        cov /= total
        lam = _principal_axis(cov, u)
        if lam <= _IDENTICAL_VAR * s * s:
            out[:] = c
            sw = 0.0
            sw2 = 0.0
            for i in range(n):
                sw += w[i]
                sw2 += w[i] * w[i]
            return _F_MEAN, 3.0 * sw2 / (sw * sw), 0.0
        proj = (r[0] - c[0]) * u[0] + (r[1] - c[1]) * u[1] + (r[2] - c[2]) * u[2]
        qn = c + proj * u
        step = math.sqrt(((qn - q) ** 2).sum())
        q = qn
        have_line = True
        if step <= tol * s:
            # recompute weights at the final q, as the reference does
            mn = np.inf
            for i in range(n):
                dx = p[i, 0] - q[0]
                dy = p[i, 1] - q[1]
                dz = p[i, 2] - q[2]
                sq = dx * dx + dy * dy + dz * dz
                w[i] = sq
                if base[i] > 0.0:
                    mn = min(mn, sq)
            for i in range(n):
                w[i] = math.exp(-(w[i] - mn) / two_s2) * base[i]
            break
    if not have_line:  # pragma: no cover - max_iter >= 1
        out[:] = r
        return 0, 3.0, 0.0
    flags = 0
    off = r - q
    dist = math.sqrt((off * off).sum())
    if dist > _ON_LINE * s:
        e2 = off / dist
    else:
        k = 0
        if abs(u[1]) < abs(u[k]):
            k = 1
        if abs(u[2]) < abs(u[k]):
            k = 2
        e = np.zeros(3)
        e[k] = 1.0
        a = np.cross(u, e)
        e2 = a / math.sqrt((a * a).sum())
    e3 = np.cross(u, e2)
    line[0, :] = q
    line[1, :] = u
    for i in range(n):
        dx = p[i, 0] - q[0]
        dy = p[i, 1] - q[1]
        dz = p[i, 2] - q[2]
        t_along[i, 0] = dx * u[0] + dy * u[1] + dz * u[2]
        cross[i, 0] = dx * e2[0] + dy * e2[1] + dz * e2[2]
        cross[i, 1] = dx * e3[0] + dy * e3[1] + dz * e3[2]
    tscale = 1e-12
    for i in range(n):
        if base[i] > 0.0:
            tscale = max(tscale, abs(tau[i]))
    tused, gain_along = _poly_fit(tau, t_along, 1, w, n, time_degree, tscale, 0.0, tcoef, work)
    if tused < time_degree:
        flags |= _F_DEGREE
    t_star = tcoef[0, 0]
    # cross-track regressor: time (at 0) or the along-line coordinate (at t*)
    if cross_time:
        xreg = tau
        xscale = tscale
        x0 = 0.0
    else:
        xreg = t_along[:, 0]
        xscale = s
        x0 = t_star
    used, gain_cross = _poly_fit(xreg, cross, 2, w, n, degree, xscale, x0, coef, work)
    if used < degree:
        flags |= _F_DEGREE
    xs = x0 / xscale
    v = 0.0
    ww = 0.0
    pv = 1.0
    for a in range(used + 1):
        v += pv * coef[a, 0]
        ww += pv * coef[a, 1]
        pv *= xs
    out[:] = q + t_star * u + v * e2 + ww * e3
    # residual
    sw = 0.0
    acc = 0.0
    for i in range(n):
        xi = xreg[i] / xscale
        cv = 0.0
        cw = 0.0
        pv = 1.0
        for a in range(used + 1):
            cv += pv * coef[a, 0]
            cw += pv * coef[a, 1]
            pv *= xi
        ti = tau[i] / tscale
        ca = 0.0
        pv = 1.0
        for a in range(tused + 1):
            ca += pv * tcoef[a, 0]
            pv *= ti
        r2 = (cross[i, 0] - cv) ** 2 + (cross[i, 1] - cw) ** 2 + (t_along[i, 0] - ca) ** 2
        acc += w[i] * r2
        sw += w[i]
    return flags, gain_along + 2.0 * gain_cross, acc / sw


@_jit
def _median_small(v: np.ndarray, m: int) -> float:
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
def _outliers(points, n, noise, mask, medians):
    """Kernel twin of mlsstream.local.outliers (writes ``mask`` and ``medians``)."""
    for i in range(n):
        mask[i] = False
        medians[i, 0] = points[i, 0]
        medians[i, 1] = points[i, 1]
        medians[i, 2] = points[i, 2]
    if noise <= 0.0 or n < 3:
        return
    base = HAMPEL_NOISES * math.sqrt(3.0) * noise
    buf = np.empty(8)
    steps = np.empty(8)
    for i in range(n):
        a = max(0, i - HAMPEL_HALF)
        b = min(n, i + HAMPEL_HALF + 1)
        if b - a < 3:
            continue
        for c in range(3):
            m = 0
            for j in range(a, b):
                buf[m] = points[j, c]
                m += 1
            medians[i, c] = _median_small(buf, m)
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
        allowance = _median_small(steps, m)
        dx = points[i, 0] - medians[i, 0]
        dy = points[i, 1] - medians[i, 1]
        dz = points[i, 2] - medians[i, 2]
        mask[i] = math.sqrt(dx * dx + dy * dy + dz * dz) > base + allowance


@_jit
def _noise(times, points, n):
    """Kernel twin of mlsstream.local.estimate_noise."""
    if n < 3:
        return 0.0
    vals = np.empty(3 * (n - 2))
    m = 0
    for i in range(1, n - 1):
        dtp = times[i] - times[i - 1]
        dtn = times[i + 1] - times[i]
        b = dtp / (dtp + dtn)
        a = 1.0 - b
        f = math.sqrt(1.0 + a * a + b * b)
        for c in range(3):
            r = points[i, c] - (a * points[i - 1, c] + b * points[i + 1, c])
            vals[m] = abs(r / f)
            m += 1
    return 1.4826 * np.median(vals)


@_jit
def _robust_noise(times, points, n):
    """Kernel twin of mlsstream.local.robust_noise."""
    noise = _noise(times, points, n)
    mask = np.empty(n, dtype=np.bool_)
    medians = np.empty((n, 3))
    _outliers(points, n, noise, mask, medians)
    if not mask.any():
        return noise
    cleaned = points.copy()
    for i in range(n):
        if mask[i]:
            cleaned[i, 0] = medians[i, 0]
            cleaned[i, 1] = medians[i, 1]
            cleaned[i, 2] = medians[i, 2]
    return _noise(times, cleaned, n)


@_jit
def _select(
    tau_all,
    n_all,
    points,
    mask,
    pk,
    h0,
    last,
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
    virtual,
    out,
    scratch,
):
    """Kernel twin of mlsstream.local._select.  Returns (found, flags, time_scale, bandwidth, gain)."""
    wt = scratch[7][:, 0]
    out[:] = 0.0
    flags_out = 0
    mix_h = 0.0
    mix_s = 0.0
    mix_gain = 0.0
    alive = 1.0
    have_prev = False
    prev = np.empty(3)
    prev_flags = 0
    prev_h = h0
    prev_s = floor
    prev_gain = 0.0
    cand = np.empty(3)
    line = np.zeros((2, 3))
    h = h0
    first = True
    while first or h <= last:
        first = False
        left = -WINDOW_SCALES * h if side <= 0 else 0.0
        right = WINDOW_SCALES * h if side >= 0 else 0.0
        lo = np.searchsorted(tau_all[:n_all], left, side="left")
        hi = np.searchsorted(tau_all[:n_all], right, side="right")
        n = hi - lo
        sw = 0.0
        sw2 = 0.0
        sd = 0.0
        for i in range(n):
            x = tau_all[lo + i] / h
            wi = 0.0 if mask[lo + i] else math.exp(-0.5 * x * x)
            wt[i] = wi
            sw += wi
            sw2 += wi * wi
            if bandwidth <= 0.0:
                dx = points[lo + i, 0] - pk[0]
                dy = points[lo + i, 1] - pk[1]
                dz = points[lo + i, 2] - pk[2]
                sd += wi * (dx * dx + dy * dy + dz * dz)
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
        flags, gain, residual = _project(
            points[lo:hi],
            n,
            pk,
            s,
            wt,
            tau_all[lo:hi],
            degree,
            time_degree,
            cross_time,
            DEFAULT_TOL,
            DEFAULT_MAX_ITER,
            cand,
            scratch,
            line,
        )
        if have_prev:
            expected = 3.0 * noise * noise
            if expected <= 0.0:
                accept = 1.0 if residual <= 0.0 else 0.0
            else:
                n_eff = sw * sw / sw2
                z = (residual / expected - 1.0) / math.sqrt(2.0 / (3.0 * n_eff))
                accept = min(1.0, max(0.0, 0.5 * (gamma + RAMP - z) / RAMP))
            share = alive * (1.0 - accept)
            if share > 0.0:
                out[:] += share * prev
                mix_h += share * prev_h
                mix_s += share * prev_s
                mix_gain += share * prev_gain
                flags_out |= prev_flags
            alive *= accept
            if alive == 0.0:
                break
        prev[:] = cand
        prev_flags = flags
        prev_h = h
        prev_s = s
        prev_gain = gain
        have_prev = True
        if fixed_scale > 0.0:
            break
        h = h * SCALE_RATIO
    if not have_prev:
        return False, 0, 0.0, floor, 0.0
    if alive > 0.0:
        out[:] += alive * prev
        mix_h += alive * prev_h
        mix_s += alive * prev_s
        mix_gain += alive * prev_gain
        flags_out |= prev_flags
    return True, flags_out, mix_h, mix_s, mix_gain


@_jit
def _estimate(
    times,
    points,
    k,
    virtual,
    noise,
    bandwidth,
    spread,
    smoothness,
    fixed_scale,
    min_scale,
    max_scale,
    degree,
    time_degree,
    cross_time,
    out,
    scratch,
):
    """Kernel twin of mlsstream.local.estimate.  Returns (flags, time_scale, bandwidth, gain)."""
    n_all = times.shape[0]
    tk = times[k]
    mask = np.empty(n_all, dtype=np.bool_)
    medians = np.empty((n_all, 3))
    _outliers(points, n_all, noise, mask, medians)
    if virtual:
        mask[k] = True
        pk = points[k].copy()
    else:
        pk = medians[k].copy() if mask[k] else points[k].copy()
    if bandwidth > 0.0:
        floor = bandwidth
    else:
        floor = max(NOISE_BANDWIDTHS * math.sqrt(3.0) * noise, MIN_BANDWIDTH)
    gamma = GAMMA * smoothness
    # candidate scales
    if fixed_scale > 0.0:
        h0 = fixed_scale
        last = fixed_scale
    else:
        if n_all > 1:
            dts = np.empty(n_all - 1)
            for i in range(n_all - 1):
                dts[i] = times[i + 1] - times[i]
            dt = np.median(dts)
        else:
            dt = min_scale
        h0 = max(min_scale, dt)
        last = max_scale * (1 + 1e-12)
    tau_all = scratch[6][:n_all, 0]
    for i in range(n_all):
        tau_all[i] = times[i] - tk
    tdeg = time_degree
    deg = degree
    if virtual:
        ahead = False
        for i in range(n_all):
            if not mask[i] and tau_all[i] > 0.0:
                ahead = True
        if not ahead:  # extrapolation: constant velocity at most (see local.estimate)
            tdeg = min(time_degree, 1)
            if cross_time:
                deg = min(degree, 1)
    nsides = 3 if 0 < k < n_all - 1 and not virtual else 1
    pts = np.zeros((3, 3))
    fl = np.zeros(3, dtype=np.int64)
    hs = np.zeros(3)
    ss = np.zeros(3)
    gs = np.zeros(3)
    nfound = 0
    cand = np.empty(3)
    for si in range(nsides):
        side = 0 if si == 0 else (-1 if si == 1 else 1)
        found, f, h, s, g = _select(
            tau_all,
            n_all,
            points,
            mask,
            pk,
            h0,
            last,
            fixed_scale,
            side,
            noise,
            floor,
            gamma,
            bandwidth,
            spread,
            deg if side == 0 else min(deg, SIDE_DEGREE),
            tdeg if side == 0 else min(tdeg, SIDE_DEGREE),
            cross_time,
            virtual,
            cand,
            scratch,
        )
        if found:
            pts[nfound] = cand
            fl[nfound] = f
            hs[nfound] = h
            ss[nfound] = s
            gs[nfound] = g
            nfound += 1
    if nfound == 0:  # no measured sample within reach of any scale
        if virtual:  # not bridged: the dropout stays missing
            out[:] = np.nan
            return 0, 0.0, floor, np.inf
        out[:] = pk
        return _F_RAW, 0.0, floor, 3.0
    if nfound == 1 or noise <= 0.0:
        out[:] = pts[0]
        flags_out = fl[0]
        mix_h = hs[0]
        mix_s = ss[0]
        mix_gain = gs[0]
    else:
        wts = np.zeros(3)
        wts[0] = gs[0] ** -2
        for i in range(1, nfound):
            wts[i] = gs[i] ** -2 * min(1.0, max(0.0, SIDE_PREFERENCE * gs[0] / gs[i] - 1.0))
        total = 0.0
        for i in range(nfound):
            total += wts[i]
        out[:] = 0.0
        flags_out = 0
        mix_h = 0.0
        mix_s = 0.0
        mix_gain = 0.0
        for i in range(nfound):
            share = wts[i] / total
            if share == 0.0:
                continue
            out[:] += share * pts[i]
            flags_out |= fl[i]
            mix_h += share * hs[i]
            mix_s += share * ss[i]
            mix_gain += share * gs[i]
    if virtual:
        flags_out |= _F_INTERPOLATED
    elif mask[k]:
        flags_out |= _F_OUTLIER
    return flags_out, mix_h, mix_s, mix_gain


class Workspace:
    """Preallocated scratch arrays for windows of up to ``capacity`` samples."""

    def __init__(self, capacity: int) -> None:
        cap = max(int(capacity), 8)
        self.capacity = cap
        self.arrays = (
            np.zeros(cap),  # 0 weights
            np.zeros((cap, 1)),  # 1 along-line coordinate
            np.zeros((cap, 2)),  # 2 cross-track coordinates
            np.zeros((3, _MAXDEG, _MAXDEG)),  # 3 normal matrix, rhs, solution
            np.zeros((_MAXDEG, 2)),  # 4 cross coefficients
            np.zeros((_MAXDEG, 1)),  # 5 time coefficients
            np.zeros((cap, 1)),  # 6 tau
            np.zeros((cap, 1)),  # 7 time weights
        )
        self.out = np.zeros(3)

    def ensure(self, n: int) -> Workspace:
        """This workspace, or a larger one when a window exceeds the capacity."""
        return self if n <= self.capacity else Workspace(2 * n)


def _params(
    config: SmootherConfig,
) -> tuple[float, float, float, float, float, float, int, int, bool]:
    return (
        -1.0 if config.bandwidth is None else float(config.bandwidth),
        float(spread_bandwidths(config)),
        float(config.smoothness),
        -1.0 if config.time_scale is None else float(config.time_scale),
        float(config.min_time_scale),
        float(config.max_time_scale),
        int(config.fit_degree),
        int(config.fit_time_degree),
        bool(config.cross_on_time),
    )


def robust_noise(times: FloatArray, points: FloatArray) -> float:
    """Compiled twin of :func:`mlsstream.local.robust_noise`."""
    return float(_robust_noise(times, points, times.shape[0]))


def estimate(
    times: FloatArray,
    points: FloatArray,
    k: int,
    *,
    noise: float,
    config: SmootherConfig,
    workspace: Workspace,
    virtual: bool = False,
) -> tuple[FloatArray, int, float, float, float]:
    """Compiled twin of :func:`mlsstream.local.estimate`.

    Returns
    -------
    point : (3,) ndarray
        A view into the workspace, valid until the next call.
    flags : int
    time_scale, bandwidth, gain : float
    """
    ws = workspace.ensure(times.shape[0])
    bw, spread, sm, fixed, mn, mx, deg, tdeg, ctime = _params(config)
    flags, h, s, gain = _estimate(
        times,
        points,
        k,
        virtual,
        noise,
        bw,
        spread,
        sm,
        fixed,
        mn,
        mx,
        deg,
        tdeg,
        ctime,
        ws.out,
        ws.arrays,
    )
    return ws.out, int(flags), float(h), float(s), float(gain)


@_jit
def _offline_segment(
    times,
    points,
    noise,
    past_span,
    bandwidth,
    spread,
    smoothness,
    fixed_scale,
    min_scale,
    max_scale,
    degree,
    time_degree,
    cross_time,
    out,
    flags_out,
    scale_out,
    bw_out,
    scratch,
):
    n = times.shape[0]
    cand = np.empty(3)
    for j in range(n):
        lo = np.searchsorted(times, times[j] - past_span, side="left")
        hi = np.searchsorted(times, times[j] + past_span, side="right")
        f, h, s, _g = _estimate(
            times[lo:hi],
            points[lo:hi],
            j - lo,
            False,
            noise,
            bandwidth,
            spread,
            smoothness,
            fixed_scale,
            min_scale,
            max_scale,
            degree,
            time_degree,
            cross_time,
            cand,
            scratch,
        )
        out[j] = cand
        flags_out[j] = f
        scale_out[j] = h
        bw_out[j] = s


def smooth_segment(
    times: FloatArray, points: FloatArray, *, noise: float, config: SmootherConfig
) -> tuple[FloatArray, np.ndarray, FloatArray, FloatArray]:
    """Offline two-sided smoothing of one gap-free segment in one compiled loop.

    Returns the smoothed points (n, 3), flags (n,), and the time scale and
    bandwidth used per sample.
    """
    t = np.ascontiguousarray(times, dtype=np.float64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    n = t.shape[0]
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
    ws = Workspace(width)
    out = np.empty((n, 3))
    flags = np.zeros(n, dtype=np.int64)
    scales = np.empty(n)
    bws = np.empty(n)
    bw, spread, sm, fixed, mn, mx, deg, tdeg, ctime = _params(config)
    _offline_segment(
        t,
        p,
        noise,
        span,
        bw,
        spread,
        sm,
        fixed,
        mn,
        mx,
        deg,
        tdeg,
        ctime,
        out,
        flags,
        scales,
        bws,
        ws.arrays,
    )
    return out, flags, scales, bws
