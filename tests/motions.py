"""Small ground-truth motions for the smoother tests (seconds, metres)."""

from __future__ import annotations

import numpy as np


def still(n: int = 1200, rate: float = 120.0):
    """A tracker held still at (0.1, 0.2, 0.3) m."""
    t = np.arange(n) / rate
    return t, np.tile([0.1, 0.2, 0.3], (n, 1))


def helix(duration: float = 5.0, rate: float = 120.0, radius: float = 0.15, speed: float = 0.85):
    """A helix of the given radius travelled at about ``speed`` m/s."""
    t = np.arange(int(duration * rate)) / rate
    w = speed / radius
    return t, np.column_stack([radius * np.cos(w * t), radius * np.sin(w * t), 0.05 * t])


def reaches(rate: float = 120.0, count: int = 5, seed: int = 7):
    """Minimum-jerk reaching movements (0.6 s, ~0.2 m) separated by 0.5 s holds."""
    rng = np.random.default_rng(seed)
    pos = np.zeros(3)
    ts, ps, t0 = [], [], 0.0
    for _ in range(count):
        hold = np.arange(0.0, 0.5, 1 / rate)
        ts.append(t0 + hold)
        ps.append(np.tile(pos, (hold.size, 1)))
        t0 += 0.5
        target = pos + rng.normal(0.0, 0.2, 3)
        move = np.arange(0.0, 0.6, 1 / rate)
        s = move / 0.6
        f = 10 * s**3 - 15 * s**4 + 6 * s**5
        ts.append(t0 + move)
        ps.append(pos + f[:, None] * (target - pos))
        t0 += 0.6
        pos = target
    return np.concatenate(ts), np.vstack(ps)


def noisy(points: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """Add isotropic Gaussian noise of per-axis standard deviation ``sigma`` (m)."""
    return points + np.random.default_rng(seed).normal(0.0, sigma, points.shape)


def rms(error: np.ndarray) -> float:
    """Root mean square of the 3-D error norms (m)."""
    return float(np.sqrt(np.nanmean(np.sum(error**2, axis=1))))


def along_cross(times: np.ndarray, truth: np.ndarray, output: np.ndarray, min_speed: float = 0.05):
    """RMS of the error along the direction of motion and across it (m), where moving."""
    vel = np.gradient(truth, times, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    moving = speed > min_speed
    tangent = vel[moving] / speed[moving, None]
    err = (output - truth)[moving]
    e_along = np.sum(err * tangent, axis=1)
    e_cross = err - e_along[:, None] * tangent
    return float(np.sqrt(np.mean(e_along**2))), float(np.sqrt(np.mean(np.sum(e_cross**2, axis=1))))


def jitter(points: np.ndarray) -> float:
    """RMS distance to the mean (m)."""
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))
