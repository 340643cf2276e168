"""Peer filters that a user would pick instead of mlsstream (pure numerics).

Every function takes ``times`` (n,) in seconds and ``points`` (n, 3) in
metres (one to three columns work), and returns an array of the same shape.
Rows of ``points`` that contain NaN are *missing* input samples (dropouts);
each filter treats them the way its users usually do, as documented per
function, and always returns a finite value for every row once at least one
valid sample has been seen.

The filters, after ../shared/docs/peers.md section 1:

* :class:`OneEuroFilter` and :func:`one_euro` -- the 1 euro filter (Casiez,
  Roussel and Vogel, CHI 2012) exactly as the reference implementation
  behaves, one filter per axis, derivative from the previous *filtered* value.
  :func:`one_euro` also runs a whole grid of parameters at once.
* :func:`kalman_cv` -- constant-velocity Kalman filter with variable dt
  (white-acceleration process noise), causal or fixed-lag (Rauch-Tung-Striebel
  over a trailing window).
* :func:`savgol_lagged` (causal and fixed-lag) and :func:`savgol_centred`.
* :func:`butterworth_zero_lag` and :func:`residual_cutoff` (Winter's residual
  analysis, automated).
* :func:`gcv_spline` -- ``scipy.interpolate.make_smoothing_spline``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.interpolate import make_smoothing_spline
from scipy.signal import butter, savgol_coeffs, savgol_filter, sosfiltfilt

from mlsstream.sample import FloatArray

ArrayLike = npt.ArrayLike

#: Winter's correction for a 2nd-order Butterworth run twice (forward and
#: backward): design at ``cutoff / TWO_PASS_CORRECTION`` so that the -3 dB
#: point of the two-pass response is at ``cutoff``.
TWO_PASS_CORRECTION = (2.0**0.5 - 1.0) ** 0.25


def _as_points(points: ArrayLike) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"points must have shape (n, d), got {arr.shape}")
    return arr


def _valid_rows(points: FloatArray) -> npt.NDArray[np.bool_]:
    return np.all(np.isfinite(points), axis=1)


def fill_missing(times: ArrayLike, points: ArrayLike, *, causal: bool) -> FloatArray:
    """Fill missing rows (any NaN) the way users prepare data for uniform filters.

    Parameters
    ----------
    times : (n,) array_like
        Sample times in seconds.
    points : (n, d) array_like
        Positions in metres; rows with NaN are missing.
    causal : bool
        True: hold the last valid row (what a live filter can do).  False:
        linear interpolation in time between the valid neighbours (the usual
        offline practice, e.g. freemocap before Butterworth filtering).
        Leading missing rows take the first valid row in both cases.

    Returns
    -------
    (n, d) ndarray
        A copy without NaN (unless no row is valid).
    """
    t = np.asarray(times, dtype=np.float64)
    x = _as_points(points).copy()
    ok = _valid_rows(x)
    if ok.all() or not ok.any():
        return x
    if causal:
        idx = np.where(ok, np.arange(len(x)), -1)
        idx = np.maximum.accumulate(idx)
        idx[idx < 0] = int(np.argmax(ok))
        return x[idx]
    for a in range(x.shape[1]):
        x[:, a] = np.interp(t, t[ok], x[ok, a])
    return x


# --------------------------------------------------------------------------- 1 euro


class _LowPass:
    """The reference's ``LowPassFilter``: first call returns the input unchanged."""

    __slots__ = ("_initialised", "_s")

    def __init__(self) -> None:
        self._initialised = False
        self._s = 0.0

    def __call__(self, value: float, alpha: float) -> float:
        if self._initialised:
            self._s = alpha * value + (1.0 - alpha) * self._s
        else:
            self._s = value
            self._initialised = True
        return self._s

    @property
    def last(self) -> float:
        return self._s

    @property
    def initialised(self) -> bool:
        return self._initialised


class OneEuroFilter:
    """One scalar channel of the 1 euro filter, as the reference behaves.

    Parameters
    ----------
    freq : float
        Initial sampling frequency in Hz (used until two timestamps are known,
        and throughout when no timestamps are passed); positive.
    mincutoff : float
        Minimum cutoff frequency in Hz; positive.  Reference default 1.
    beta : float
        Speed coefficient in 1 / (signal unit); with metres, 1/m.  Default 0.
    dcutoff : float
        Cutoff in Hz for the derivative; positive.  Default 1.

    Notes
    -----
    Per sample ``x`` at time ``t``: ``freq = 1/(t - t_prev)`` when a previous
    timestamp exists and ``t > t_prev`` (the C++ guard of casiez/OneEuroFilter#2;
    unlike the Python reference, a timestamp of 0.0 is a real timestamp);
    ``dx = (x - x_hat_prev) * freq`` with the previous *filtered* value
    (``dx = 0`` on the first sample); ``dx_hat = lowpass(dx, alpha(dcutoff))``;
    ``fc = mincutoff + beta |dx_hat|``; ``x_hat = lowpass(x, alpha(fc))``, where
    ``alpha(f) = 1 / (1 + tau/Te)``, ``tau = 1/(2 pi f)``, ``Te = 1/freq``.
    :meth:`reset` clears everything (the Python reference keeps the last
    filtered value; see peers.md 1.1).

    Examples
    --------
    >>> f = OneEuroFilter(120.0, mincutoff=1.0, beta=0.1)
    >>> f(0.5, 0.0)
    0.5
    """

    def __init__(
        self, freq: float, mincutoff: float = 1.0, beta: float = 0.0, dcutoff: float = 1.0
    ) -> None:
        for name, value in (("freq", freq), ("mincutoff", mincutoff), ("dcutoff", dcutoff)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        self.freq = float(freq)
        self.mincutoff = float(mincutoff)
        self.beta = float(beta)
        self.dcutoff = float(dcutoff)
        self._freq = self.freq
        self._x = _LowPass()
        self._dx = _LowPass()
        self._last_time: float | None = None

    def _alpha(self, cutoff: float) -> float:
        te = 1.0 / self._freq
        tau = 1.0 / (2.0 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / te)

    def __call__(self, x: float, timestamp: float | None = None) -> float:
        """Filter one value; returns the filtered value."""
        if self._last_time is not None and timestamp is not None and timestamp > self._last_time:
            self._freq = 1.0 / (timestamp - self._last_time)
        self._last_time = timestamp
        dx = (x - self._x.last) * self._freq if self._x.initialised else 0.0
        edx = self._dx(dx, self._alpha(self.dcutoff))
        cutoff = self.mincutoff + self.beta * abs(edx)
        return self._x(x, self._alpha(cutoff))

    def reset(self) -> None:
        """Forget all state (a fresh filter)."""
        self._freq = self.freq
        self._x = _LowPass()
        self._dx = _LowPass()
        self._last_time = None


def one_euro(
    times: ArrayLike,
    points: ArrayLike,
    *,
    mincutoff: ArrayLike = 1.0,
    beta: ArrayLike = 0.0,
    dcutoff: ArrayLike = 1.0,
    freq: float | None = None,
) -> FloatArray:
    """Run the 1 euro filter on every axis, for one or many parameter sets.

    Parameters
    ----------
    times : (n,) array_like
        Timestamps in seconds, increasing.
    points : (n, d) array_like
        Positions in metres.  Missing rows (NaN) are not fed to the filter
        (the sample never arrived); the output there holds the last value.
    mincutoff, beta, dcutoff : float or array_like
        Filter parameters (Hz, 1/m, Hz), broadcast against each other.  With
        all three scalar, the pure-Python :class:`OneEuroFilter` runs (one per
        axis, the reference cost); otherwise a vectorised recursion runs every
        parameter set at once and gives the same numbers.
    freq : float, optional
        Initial frequency in Hz; default the inverse median time step.

    Returns
    -------
    ndarray
        ``(n, d)`` for scalar parameters, otherwise ``(*grid_shape, n, d)``.
    """
    t = np.asarray(times, dtype=np.float64)
    x = _as_points(points)
    n, d = x.shape
    if freq is None:
        freq = 1.0 / float(np.median(np.diff(t))) if n > 1 else 1.0
    ok = _valid_rows(x)
    mc, be, dc = np.broadcast_arrays(
        *(np.asarray(p, dtype=np.float64) for p in (mincutoff, beta, dcutoff))
    )
    if mc.ndim == 0:
        filters = [OneEuroFilter(freq, float(mc), float(be), float(dc)) for _ in range(d)]
        out = np.empty_like(x)
        last = np.full(d, np.nan)
        for i in range(n):
            if ok[i]:
                ti = float(t[i])
                last = np.array([f(float(v), ti) for f, v in zip(filters, x[i], strict=True)])
            out[i] = last
        return out
    if np.any(mc <= 0) or np.any(dc <= 0):
        raise ValueError("mincutoff and dcutoff must be positive")
    shape = mc.shape
    mc, be, dc = (a.reshape(-1, 1) for a in (mc, be, dc))
    g = mc.shape[0]
    out = np.full((g, n, d), np.nan)
    xhat = np.zeros((g, d))
    dxhat = np.zeros((g, d))
    started = False
    cur_freq = float(freq)
    last_t: float | None = None
    two_pi = 2.0 * math.pi
    for i in range(n):
        if ok[i]:
            ti = float(t[i])
            if last_t is not None and ti > last_t:
                cur_freq = 1.0 / (ti - last_t)
            last_t = ti
            xi = x[i]
            if not started:
                xhat[:] = xi
                dxhat[:] = 0.0
                started = True
            else:
                te = 1.0 / cur_freq
                dx = (xi - xhat) * cur_freq
                a_d = 1.0 / (1.0 + 1.0 / (two_pi * dc * te))
                dxhat = a_d * dx + (1.0 - a_d) * dxhat
                cutoff = mc + be * np.abs(dxhat)
                a_x = 1.0 / (1.0 + 1.0 / (two_pi * cutoff * te))
                xhat = a_x * xi + (1.0 - a_x) * xhat
        if started:
            out[:, i] = xhat
    return out.reshape(*shape, n, d)


# --------------------------------------------------------------------------- Kalman


def kalman_cv(
    times: ArrayLike,
    points: ArrayLike,
    *,
    q: ArrayLike,
    sigma: float,
    lag: int = 0,
    initial_speed: float = 1.0,
) -> FloatArray:
    """Constant-velocity Kalman filter per axis with variable dt (own implementation).

    Parameters
    ----------
    times : (n,) array_like
        Timestamps in seconds, increasing; each step uses its own dt.
    points : (n, d) array_like
        Measured positions in metres.  Missing rows (NaN) get a prediction
        only (filterpy's ``update(None)``).
    q : float or array_like
        White-acceleration spectral density in m^2/s^3; an array runs a grid.
        Process noise ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``.
    sigma : float
        Measurement noise standard deviation in metres (``R = sigma^2``).
    lag : int
        0: causal filter output.  L > 0: fixed-lag smoother, the
        Rauch-Tung-Striebel estimate of sample k from measurements up to
        ``k + L`` (the trailing samples of the record use what exists).
    initial_speed : float
        Prior standard deviation of the initial velocity in m/s.

    Returns
    -------
    ndarray
        ``(n, d)`` for scalar ``q``, otherwise ``(*q.shape, n, d)``.

    Notes
    -----
    The covariance recursion does not depend on the measurements and is the
    same for every axis, so it runs once per parameter set.  The filter starts
    at the first valid measurement with zero velocity.
    """
    t = np.asarray(times, dtype=np.float64)
    x = _as_points(points)
    qa = np.asarray(q, dtype=np.float64)
    shape = qa.shape
    qv = qa.reshape(-1, 1)
    if np.any(qv <= 0):
        raise ValueError("q must be positive")
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    if lag < 0:
        raise ValueError(f"lag must be >= 0, got {lag}")
    n, d = x.shape
    g = qv.shape[0]
    ok = _valid_rows(x)
    r = float(sigma) ** 2
    pos = np.zeros((g, d))
    vel = np.zeros((g, d))
    p00 = np.full((g, 1), r)
    p01 = np.zeros((g, 1))
    p11 = np.full((g, 1), initial_speed**2)
    keep = lag > 0
    if keep:
        fp = np.zeros((n, g, d))
        fv = np.zeros((n, g, d))
        fcov = np.zeros((n, 3, g, 1))
        pcov = np.zeros((n, 3, g, 1))  # predicted covariance of step i
        dts = np.zeros(n)
    out = np.full((g, n, d), np.nan)
    started = False
    last_t = 0.0
    for i in range(n):
        if not started:
            if not ok[i]:
                continue
            pos[:] = x[i]
            started = True
            last_t = float(t[i])
            if keep:
                pcov[i] = (p00, p01, p11)
        else:
            dt = float(t[i]) - last_t
            last_t = float(t[i])
            pos = pos + dt * vel
            a00 = p00 + 2.0 * dt * p01 + dt * dt * p11 + qv * dt**3 / 3.0
            a01 = p01 + dt * p11 + qv * dt * dt / 2.0
            a11 = p11 + qv * dt
            p00, p01, p11 = a00, a01, a11
            if keep:
                pcov[i] = (p00, p01, p11)
                dts[i] = dt
            if ok[i]:
                s = p00 + r
                k0 = p00 / s
                k1 = p01 / s
                innov = x[i] - pos
                pos = pos + k0 * innov
                vel = vel + k1 * innov
                p11 = p11 - k1 * p01
                p01 = (1.0 - k0) * p01
                p00 = (1.0 - k0) * p00
        out[:, i] = pos
        if keep:
            fp[i] = pos
            fv[i] = vel
            fcov[i] = (p00, p01, p11)
    if keep and started:
        out = _rts_fixed_lag(fp, fv, fcov, pcov, dts, lag, first=int(np.argmax(ok)))
    return out.reshape(*shape, n, d)


def _rts_fixed_lag(fp, fv, fcov, pcov, dts, lag, *, first):
    """Fixed-lag RTS: for each j, smooth back from min(j+lag, n-1) to j."""
    n = fp.shape[0]
    # Smoother gain C_k = P_k F^T P_{k+1|k}^-1 for k = 0..n-2 (2x2 per parameter set).
    f00, f01, f11 = fcov[:-1, 0], fcov[:-1, 1], fcov[:-1, 2]
    b00, b01, b11 = pcov[1:, 0], pcov[1:, 1], pcov[1:, 2]
    dt = dts[1:, None, None]
    # M = P F^T with F = [[1, dt], [0, 1]]:  M = [[f00 + dt f01, f01], [f01 + dt f11, f11]]
    m00 = f00 + dt * f01
    m01 = f01
    m10 = f01 + dt * f11
    m11 = f11
    det = b00 * b11 - b01 * b01
    i00, i01, i11 = b11 / det, -b01 / det, b00 / det
    c00 = m00 * i00 + m01 * i01
    c01 = m00 * i01 + m01 * i11
    c10 = m10 * i00 + m11 * i01
    c11 = m10 * i01 + m11 * i11
    # predicted states of step k+1 from k
    pp = fp[:-1] + dt * fv[:-1]
    pv = fv[:-1]
    idx = np.arange(n)
    end = np.minimum(idx + lag, n - 1)
    sp = fp[end].copy()
    sv = fv[end].copy()
    for step in range(1, lag + 1):
        k = end - step
        act = k >= np.maximum(idx, first)
        if not act.any():
            break
        kk = k[act]
        ep = sp[act] - pp[kk]
        ev = sv[act] - pv[kk]
        sp[act] = fp[kk] + c00[kk] * ep + c01[kk] * ev
        sv[act] = fv[kk] + c10[kk] * ep + c11[kk] * ev
    sp[:first] = np.nan
    return np.moveaxis(sp, 0, 1)


# --------------------------------------------------------------------------- Savitzky-Golay


def savgol_lagged(points: ArrayLike, *, window: int, order: int, lag: int = 0) -> FloatArray:
    """Savitzky-Golay evaluated ``lag`` samples before the window's newest sample.

    Parameters
    ----------
    points : (n, d) array_like
        Positions in metres, assumed evenly sampled (the filter ignores time;
        missing rows must be filled first, see :func:`fill_missing`).
    window : int
        Window length W in samples, ``W > order``.
    order : int
        Polynomial order, >= 0.
    lag : int
        0 gives the causal filter (``pos = W-1``); L gives a fixed lag of L
        samples (``pos = W-1-L``), ``0 <= L <= W-1``.

    Returns
    -------
    (n, d) ndarray

    Notes
    -----
    Output k uses samples up to ``k + lag`` only.  Near the start, where fewer
    than W samples exist, the fit uses the samples available (order lowered
    to fit); at the end of the record (the streaming flush) the last full
    window is evaluated at the needed position.
    """
    x = _as_points(points)
    n = len(x)
    if order < 0 or window <= order:
        raise ValueError(f"window must exceed order ({order}), got {window}")
    if not 0 <= lag <= window - 1:
        raise ValueError(f"lag must be in [0, window-1], got {lag}")
    out = np.empty_like(x)
    if n < window:
        for k in range(n):
            out[k] = _savgol_at(x[: min(k + lag, n - 1) + 1], order, k)
        return out
    pos = window - 1 - lag
    c = savgol_coeffs(window, order, pos=pos, use="dot")
    win = np.lib.stride_tricks.sliding_window_view(x, window, axis=0)  # (n-W+1, d, W)
    out[pos : n - lag] = win @ c
    for k in range(pos):
        out[k] = _savgol_at(x[: k + lag + 1], order, k)
    for k in range(n - lag, n):
        out[k] = savgol_coeffs(window, order, pos=k - (n - window), use="dot") @ x[n - window :]
    return out


def _savgol_at(x: FloatArray, order: int, k: int) -> FloatArray:
    m = len(x)
    if m == 1:
        return x[0]
    o = min(order, m - 1)
    return savgol_coeffs(m, o, pos=k, use="dot") @ x


def savgol_centred(points: ArrayLike, *, window: int, order: int) -> FloatArray:
    """Centred Savitzky-Golay (``scipy.signal.savgol_filter``, ``mode="interp"``).

    Parameters
    ----------
    points : (n, d) array_like
        Evenly sampled positions in metres, no NaN.
    window, order : int
        Odd window length in samples and polynomial order (``window > order``).

    Returns
    -------
    (n, d) ndarray
    """
    x = _as_points(points)
    w = min(window, len(x) if len(x) % 2 else len(x) - 1)
    return savgol_filter(x, w, min(order, w - 1), axis=0, mode="interp")


# --------------------------------------------------------------------------- Butterworth


def butterworth_zero_lag(points: ArrayLike, *, cutoff: ArrayLike, rate: float) -> FloatArray:
    """Second-order Butterworth run forward and backward (``sosfiltfilt``).

    Parameters
    ----------
    points : (n, d) array_like
        Evenly sampled positions in metres, no NaN.
    cutoff : float or (d,) array_like
        Target -3 dB cutoff of the two-pass filter in Hz, one per axis or one
        for all; the single pass is designed at ``cutoff / 0.802`` (Winter's
        correction, :data:`TWO_PASS_CORRECTION`), capped below Nyquist.
    rate : float
        Sampling rate in Hz.

    Returns
    -------
    (n, d) ndarray
    """
    x = _as_points(points)
    fc = np.broadcast_to(np.asarray(cutoff, dtype=np.float64), (x.shape[1],))
    out = np.empty_like(x)
    for a in range(x.shape[1]):
        design = min(fc[a] / TWO_PASS_CORRECTION, 0.49 * rate)
        sos = butter(2, design, fs=rate, output="sos")
        out[:, a] = sosfiltfilt(sos, x[:, a])
    return out


@dataclass(frozen=True)
class ResidualAnalysis:
    """Result of :func:`residual_cutoff` for one coordinate.

    Attributes
    ----------
    cutoff : float
        Chosen cutoff in Hz (two-pass -3 dB value).
    noise_rms : float
        Intercept of the line fitted to the high-frequency residuals, in the
        signal's unit: Winter's estimate of the noise RMS.
    freqs, residuals : ndarray
        Candidate cutoffs (Hz) and RMS residual at each.
    fit_from : float
        Lowest frequency of the linear region used for the line fit, Hz.
    """

    cutoff: float
    noise_rms: float
    freqs: FloatArray
    residuals: FloatArray
    fit_from: float


def residual_cutoff(
    values: ArrayLike,
    *,
    rate: float,
    n_freqs: int = 60,
    fit_range: tuple[float, float] = (0.3, 0.6),
) -> ResidualAnalysis:
    """Winter's residual analysis, automated, for one evenly sampled coordinate.

    Parameters
    ----------
    values : (n,) array_like
        One coordinate, metres, no NaN.
    rate : float
        Sampling rate in Hz.
    n_freqs : int
        Number of candidate cutoffs, spread evenly from 0.5 Hz to 0.4 x rate
        (the highest cutoff the two-pass design can reach below Nyquist).
    fit_range : (float, float)
        The linear (noise) region as fractions of the highest candidate
        ``f_max``: the line is fitted to the residuals of the candidates in
        ``[fit_range[0] * f_max, fit_range[1] * f_max]``, i.e. 12 % to 24 % of
        the rate by default.  Above that the two-pass filter nears Nyquist and
        the residual curve bends down, which would bias the intercept upwards.

    Returns
    -------
    ResidualAnalysis

    Notes
    -----
    For each candidate ``f`` the RMS residual ``R(f)`` between raw and
    filtered data is computed.  A line is fitted to ``R`` over the upper
    region, where the residual is mostly noise; its intercept at ``f = 0``
    estimates the noise RMS, and the cutoff is the lowest ``f`` at which
    ``R(f)`` falls to that intercept (linear interpolation between candidates).
    The fixed linear region is the automation: it assumes the motion has
    little power above ``fit_range[0] * 0.4 * rate`` (12 % of the rate by
    default: 7 Hz at 60 Hz, 14 Hz at 120 Hz).
    """
    x = np.asarray(values, dtype=np.float64)
    f_max = 0.4 * rate
    freqs = np.linspace(0.5, f_max, n_freqs)
    res = np.array(
        [
            np.sqrt(np.mean((x - butterworth_zero_lag(x, cutoff=f, rate=rate)[:, 0]) ** 2))
            for f in freqs
        ]
    )
    region = (freqs >= fit_range[0] * f_max) & (freqs <= fit_range[1] * f_max)
    _slope, intercept = np.polyfit(freqs[region], res[region], 1)
    noise = float(max(intercept, 0.0))
    below = np.nonzero(res <= noise)[0]
    if len(below) == 0:
        cutoff = float(freqs[-1])
    elif below[0] == 0:
        cutoff = float(freqs[0])
    else:
        j = below[0]
        f0, f1, r0, r1 = freqs[j - 1], freqs[j], res[j - 1], res[j]
        cutoff = float(f0 + (r0 - noise) * (f1 - f0) / (r0 - r1)) if r0 != r1 else float(f1)
    return ResidualAnalysis(cutoff, noise, freqs, res, float(fit_range[0] * f_max))


# --------------------------------------------------------------------------- spline


def gcv_spline(times: ArrayLike, points: ArrayLike, *, lam: float | None = None) -> FloatArray:
    """Cubic smoothing spline per axis (``make_smoothing_spline``), GCV lambda by default.

    Parameters
    ----------
    times : (n,) array_like
        Strictly increasing times in seconds (any spacing).
    points : (n, d) array_like
        Positions in metres; missing rows are left out of the fit and the
        spline is evaluated there (bridging the gap).
    lam : float, optional
        Smoothing parameter (units m^0 s^3 for times in seconds); ``None``
        picks it by generalised cross-validation, per axis.

    Returns
    -------
    (n, d) ndarray
    """
    t = np.asarray(times, dtype=np.float64)
    x = _as_points(points)
    ok = _valid_rows(x)
    out = np.empty_like(x)
    for a in range(x.shape[1]):
        spline = make_smoothing_spline(t[ok], x[ok, a], lam=lam)
        out[:, a] = spline(t)
    return out
