"""Measured figures of the timed smoother on the test motions (2 mm noise, 120 Hz).

    python scripts/streaming_figures.py

Still-tracker jitter per mode, RMSE along and across the motion per mode for a
helix and minimum-jerk reaches, and the cost of irregular timestamps.  The tests
assert thresholds on the same quantities (tests/test_smoother.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mlsstream.offline import smooth_timed
from tests.motions import along_cross, helix, jitter, noisy, reaches, rms, still

MODES = (("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0))


def main() -> None:
    sigma = 0.002
    t, clean = still()
    pts = noisy(clean, sigma, 3)
    print("still tracker, 2 mm noise: input jitter / output jitter")
    for mode, lag in MODES:
        out = smooth_timed(t, pts, mode=mode, lag=lag).points
        print(f"  {mode:<10} {jitter(pts[100:]) / jitter(out[100:]):.2f}x")
    for name, motion in (("helix 0.85 m/s", helix), ("min-jerk reaches", reaches)):
        t, clean = motion()
        pts = noisy(clean, sigma, 4)
        a, c = along_cross(t, clean, pts)
        print(f"{name}: RMSE mm (along, across) input {1000 * rms(pts - clean):.2f} "
              f"({1000 * a:.2f}, {1000 * c:.2f})")
        for mode, lag in MODES:
            out = smooth_timed(t, pts, mode=mode, lag=lag).points
            a, c = along_cross(t, clean, out)
            print(f"  {mode:<10} {1000 * rms(out - clean):.2f} ({1000 * a:.2f}, {1000 * c:.2f})"
                  f"  input/output {rms(pts - clean) / rms(out - clean):.2f}x")
    rng = np.random.default_rng(12345)
    t, clean = helix()
    regular = rms(smooth_timed(t, noisy(clean, sigma, 5)).points - clean)
    jittered = np.cumsum(np.r_[0.0, np.diff(t).mean() * rng.uniform(0.8, 1.2, t.size - 1)])
    w = 0.85 / 0.15
    clean_j = np.column_stack([0.15 * np.cos(w * jittered), 0.15 * np.sin(w * jittered),
                               0.05 * jittered])
    irregular = rms(smooth_timed(jittered, noisy(clean_j, sigma, 5)).points - clean_j)
    print(f"helix offline RMSE, regular {1000 * regular:.3f} mm, intervals jittered +-20 % "
          f"{1000 * irregular:.3f} mm (ratio {irregular / regular:.3f})")


if __name__ == "__main__":
    main()
