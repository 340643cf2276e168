"""Benchmark of the numeric core: reference-line solvers and the timed smoother per mode.

Prints (1) microseconds per projection of the fast fixed-point solver and the
bounded Powell reference, with their agreement, on noisy helices and
circles; (2) microseconds per sample of the timed smoother in each mode, for
a 1-tracker and a 32-tracker stream, with the compiled kernel and (on a
shorter stream) the numpy reference.  Figures are for comparison within one
run; absolute times on a shared machine are noisy.

    python scripts/bench_core.py [--quick]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from mlsstream.mls import project
from mlsstream.offline import smooth_timed
from mlsstream.sample import Sample
from mlsstream.smoother import StreamingSmoother


def _curve(kind: str, rng: np.random.Generator, n: int = 600):
    t = np.linspace(0.0, 4 * np.pi, n)
    if kind == "helix":
        clean = np.column_stack([np.cos(t), np.sin(t), 0.15 * t])
    else:
        clean = np.column_stack([np.cos(t / 2), np.sin(t / 2), 0 * t])
    spacing = float(np.median(np.linalg.norm(np.diff(clean, axis=0), axis=1)))
    return clean + rng.normal(0.0, 0.5 * spacing, clean.shape), 4.5 * spacing


def bench_solvers(queries: int) -> None:
    print("reference-line solvers (noise 0.5 x spacing, bandwidth 4.5 x spacing)")
    print(f"{'curve':<8}{'fast us':>10}{'powell us':>11}{'max obj ratio-1':>17}{'max |dp|/s':>12}")
    rng = np.random.default_rng(1)
    for kind in ("helix", "circle"):
        pts, s = _curve(kind, rng)
        idx = np.linspace(50, 550, queries).astype(int)
        hoods = [pts[np.linalg.norm(pts - pts[i], axis=1) < 3 * s] for i in idx]
        t0 = time.perf_counter()
        fast = [project(h, pts[i], bandwidth=s) for h, i in zip(hoods, idx, strict=True)]
        t_fast = (time.perf_counter() - t0) / len(idx)
        t0 = time.perf_counter()
        ref = [project(h, pts[i], bandwidth=s, solver="powell")
               for h, i in zip(hoods, idx, strict=True)]
        t_ref = (time.perf_counter() - t0) / len(idx)
        obj = max(f.objective / r.objective - 1 for f, r in zip(fast, ref, strict=True))
        dp = max(np.linalg.norm(f.point - r.point) / s for f, r in zip(fast, ref, strict=True))
        print(f"{kind:<8}{1e6 * t_fast:>10.0f}{1e6 * t_ref:>11.0f}{obj:>17.2e}{dp:>12.2e}")


def _stream(trackers: int, seconds: float, rate: float, rng: np.random.Generator):
    t = np.arange(int(seconds * rate)) / rate
    samples = []
    for k in range(trackers):
        w = 2 * np.pi * (0.5 + 0.1 * k)
        pts = np.column_stack([0.15 * np.cos(w * t), 0.15 * np.sin(w * t), 0.05 * t])
        pts += rng.normal(0.0, 0.002, pts.shape)
        samples.append([Sample(float(a), tuple(b), str(k)) for a, b in zip(t, pts, strict=True)])
    # interleave frame by frame, as a mocap system sends them
    return [s for frame in zip(*samples, strict=True) for s in frame]


def bench_modes(seconds: float) -> None:
    print("\ntimed smoother, microseconds per sample (120 Hz, 2 mm noise, helix-like paths)")
    print(f"{'engine':<10}{'trackers':>9}{'offline':>10}{'fixed-lag':>11}{'causal':>9}")
    rng = np.random.default_rng(2)
    for engine, secs in (("compiled", seconds), ("reference", min(seconds, 2.0))):
        for trackers in (1, 32):
            stream = _stream(trackers, secs if trackers == 1 else secs / 4, 120.0, rng)
            row = []
            for mode, lag in (("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0)):
                if mode == "offline":
                    t = np.array([s.t for s in stream])
                    p = np.array([s.position for s in stream])
                    ids = [s.tracker for s in stream]
                    t0 = time.perf_counter()
                    smooth_timed(t, p, trackers=ids, engine=engine)
                else:
                    sm = StreamingSmoother(mode=mode, lag=lag, engine=engine)
                    sm.update_many(stream[:50])  # compile / warm up outside the timing
                    sm = StreamingSmoother(mode=mode, lag=lag, engine=engine)
                    t0 = time.perf_counter()
                    sm.update_many(stream)
                    sm.flush()
                row.append(1e6 * (time.perf_counter() - t0) / len(stream))
            print(f"{engine:<10}{trackers:>9}{row[0]:>10.1f}{row[1]:>11.1f}{row[2]:>9.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer queries, shorter streams")
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    smooth_timed(np.arange(60) / 120.0, np.zeros((60, 3)))  # load the compiled kernel
    bench_solvers(6 if args.quick else 30)
    bench_modes(2.0 if args.quick else 10.0)


if __name__ == "__main__":
    main()
