"""The core's measured figures: exactness, invariance and the paper's Fig. 3 and Fig. 5 cases.

    python scripts/paper_figures.py

Prints the figures the core issue asks for (the tests assert thresholds on the
same quantities); solver timings are in scripts/bench_core.py.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mlsstream.geometric import median_spacing, smooth
from mlsstream.mls import project


def main() -> None:
    rng = np.random.default_rng(12345)
    # Straight lines in random orientations.
    worst = 0.0
    for _ in range(20):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        line = rng.normal(size=3) * 10 + np.sort(rng.uniform(-1, 1, 40))[:, None] * u
        for i in range(40):
            got = project(line, line[i], bandwidth=0.2).point
            worst = max(worst, np.linalg.norm(got - line[i]) / np.linalg.norm(line[i]))
    print(f"noise-free lines (20 orientations x 40 queries): max relative error {worst:.2e}")
    # Circle of radius 10 bandwidths.
    s = 0.01
    th = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    circle = 10 * s * np.column_stack([np.cos(th), np.sin(th), 0 * th])
    moved = max(
        np.linalg.norm(
            project(circle[np.linalg.norm(circle - circle[i], axis=1) < 4 * s], circle[i],
                    bandwidth=s).point - circle[i])
        for i in range(0, 4000, 97)
    )
    print(f"noise-free circle, radius 10 bandwidths: max displacement {moved / s:.2e} bandwidths")
    # Rigid motion.
    t = np.linspace(0, 4 * np.pi, 600)
    helix = np.column_stack([np.cos(t), np.sin(t), 0.15 * t])
    sp = median_spacing(helix)
    noisy = helix + rng.normal(0, 0.5 * sp, helix.shape)
    rot, shift = Rotation.from_rotvec([0.3, -1.1, 0.7]), np.array([3.0, -2.0, 0.5])
    a = smooth(noisy, bandwidth="4.5x").points
    b = smooth(rot.apply(noisy) + shift, bandwidth="4.5x").points
    print(f"rotation + translation: max |R a + t - b| = {np.abs(rot.apply(a) + shift - b).max():.2e} m")
    # Fig. 3: noisy circle.
    th = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    c = np.column_stack([np.cos(th), np.sin(th), 0 * th])
    nc = c + rng.normal(0, 0.02, c.shape)
    out = smooth(nc, bandwidth="4.5x", closed=True).points

    def radial(p):
        return float(np.mean(np.abs(np.linalg.norm(p[:, :2], axis=1) - 1) + np.abs(p[:, 2])))

    print(f"Fig. 3 noisy circle (r = 1, noise 0.02): mean radial error {radial(nc):.4f} -> "
          f"{radial(out):.4f} ({radial(nc) / radial(out):.1f}x)")
    # Fig. 5: space curve at 2.5, 4.5, 6.5 x spacing.
    t = np.linspace(0, 3 * np.pi, 1500)
    curve = np.column_stack([np.cos(t), np.sin(2 * t) * 0.5, 0.3 * t])
    sp = median_spacing(curve)
    nz = curve + rng.normal(0, 0.7 * sp, curve.shape)

    def rough(p, k=2):
        a_, b_, c_ = p[: -2 * k], p[k:-k], p[2 * k:]
        u = (c_ - a_) / np.linalg.norm(c_ - a_, axis=1)[:, None]
        d = b_ - a_
        d -= np.sum(d * u, axis=1)[:, None] * u
        return float(np.mean(np.linalg.norm(d, axis=1)))

    vals = [rough(nz)] + [rough(smooth(nz, bandwidth=f"{k}x").points) for k in (2.5, 4.5, 6.5)]
    print("Fig. 5 space curve, cross-track roughness / spacing: input {:.3f}, 2.5x {:.4f}, "
          "4.5x {:.4f}, 6.5x {:.4f} (clean curve {:.4f})".format(
              *(v / sp for v in vals), rough(curve) / sp))
    # Rectangle with and without marked corners.
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 0.6, 0], [0, 0.6, 0]], float)
    pts, idx = [], []
    for k in range(4):
        idx.append(len(pts))
        pts.extend(verts[k] + f * (verts[(k + 1) % 4] - verts[k])
                   for f in np.linspace(0, 1, 50, endpoint=False))
    rect = np.array(pts)
    nr = rect + rng.normal(0, 0.004, rect.shape)
    near = np.concatenate([np.arange(c - 2, c + 3) % len(rect) for c in idx])
    for name, kw in (("marked", {"corners": idx}), ("unmarked", {})):
        o = smooth(nr, bandwidth="4.5x", closed=True, **kw).points
        e = np.linalg.norm(o - rect, axis=1)
        print(f"rectangle (noise 4 mm), corners {name}: max error near corners "
              f"{1000 * e[near].max():.1f} mm, at the corners {1000 * e[idx].max():.1f} mm")


if __name__ == "__main__":
    main()
