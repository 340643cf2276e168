"""Generate the small recordings shipped in ``recordings/`` (deterministic).

Usage::

    python scripts/make_recordings.py [--out recordings]

Each recording ``NAME.csv`` (noisy, what a tracker would send) comes with
``NAME_truth.csv`` (the clean motion at the same times), so that demos and
tests can print the error before and after smoothing.  Files are the
project CSV (``t,x,y,z[,id]``; seconds, metres), written through
``adapters.recordings.write_csv``.  The noise generator is seeded with
:data:`SEED`; running the script again reproduces the files byte for byte.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from adapters.recordings import write_csv
from mlsstream.sample import Flag, FloatArray, Sample

SEED = 20260908
#: Rounding of the written values: 1 microsecond and 1 micrometre.
DECIMALS = 6


def helix_hand(times: FloatArray) -> FloatArray:
    """A hand tracing a helix at varying speed: radius 0.15 m, rising 0.4 m in 10 s.

    The angular speed swings between 1.8 and 3.2 rad/s (0.27 to 0.48 m/s along
    the path), like a hand speeding up and slowing down.
    """
    phase = 2.5 * times + 0.8 * np.sin(0.9 * times)
    return np.column_stack(
        [0.15 * np.cos(phase), 0.15 * np.sin(phase), 1.0 + 0.04 * times]
    )


def left_hand(times: FloatArray) -> FloatArray:
    """A figure-eight (Lissajous 1:2) in a vertical plane, 0.2 m wide, one loop per 4 s."""
    w = 2 * np.pi / 4.0
    return np.column_stack(
        [-0.3 + 0.2 * np.sin(w * times), 0.4 + 0.0 * times, 1.2 + 0.1 * np.sin(2 * w * times)]
    )


def right_hand(times: FloatArray) -> FloatArray:
    """A horizontal circle of radius 0.12 m, one turn per 3 s."""
    w = 2 * np.pi / 3.0
    return np.column_stack(
        [0.3 + 0.12 * np.cos(w * times), 0.4 + 0.12 * np.sin(w * times), 1.1 + 0.0 * times]
    )


def min_jerk(s: FloatArray) -> FloatArray:
    """Minimum-jerk profile from 0 to 1 for s in [0, 1] (clipped outside)."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def reach_and_hold(times: FloatArray) -> FloatArray:
    """Rest 0.5 s, reach 0.4 m forward and 0.1 m up in 0.8 s, hold 2 s, return in 0.8 s, rest."""
    start = np.array([0.0, 0.2, 1.0])
    target = np.array([0.4, 0.2, 1.1])
    out = min_jerk((times - 0.5) / 0.8) - min_jerk((times - 3.3) / 0.8)
    return start + out[:, None] * (target - start)


def samples(times: FloatArray, points: FloatArray, tracker: str, gaps=None) -> list[Sample]:
    """Rounded samples of one tracker; rows where ``gaps`` is True become Flag.MISSING gaps."""
    times = np.round(times, DECIMALS)
    points = np.round(points, DECIMALS)
    out = []
    for i, (t, p) in enumerate(zip(times.tolist(), points.tolist(), strict=True)):
        if gaps is not None and gaps[i]:
            out.append(Sample(t, (np.nan, np.nan, np.nan), tracker, Flag.MISSING))
        else:
            out.append(Sample(t, (p[0], p[1], p[2]), tracker))
    return out


def interleave(*tracks: list[Sample]) -> list[Sample]:
    """Merge per-tracker lists into one stream ordered by time (stable across trackers)."""
    return sorted((s for track in tracks for s in track), key=lambda s: s.t)


def make_one(
    out: Path,
    name: str,
    rng: np.random.Generator,
    rate: float,
    duration: float,
    motions: dict[str, Callable[[FloatArray], FloatArray]],
    noise: float,
    gaps: dict[str, tuple[float, float]] | None = None,
) -> None:
    """Write ``name.csv`` (noisy, with gaps) and ``name_truth.csv`` (clean)."""
    times = np.arange(round(rate * duration)) / rate
    noisy, clean = [], []
    for tracker, motion in motions.items():
        truth = motion(times)
        measured = truth + rng.normal(0.0, noise, truth.shape)
        hole = None
        if gaps and tracker in gaps:
            lo, hi = gaps[tracker]
            hole = (times >= lo) & (times < hi)
        noisy.append(samples(times, measured, tracker, hole))
        clean.append(samples(times, truth, tracker))
    with_id = len(motions) > 1
    # As a tracker logs them: a gap is a row of NaN (read back as MISSING), no flags column.
    write_csv(out / f"{name}.csv", interleave(*noisy), with_id=with_id, with_flags=False)
    write_csv(out / f"{name}_truth.csv", interleave(*clean), with_id=with_id, with_flags=False)


def make_all(out: Path) -> None:
    """Write every shipped recording into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    make_one(out, "demo_helix", rng, 120.0, 10.0, {"0": helix_hand}, noise=0.002)
    make_one(out, "two_hands", rng, 90.0, 8.0, {"left": left_hand, "right": right_hand},
             noise=0.0015, gaps={"left": (3.0, 3.25)})
    make_one(out, "reach_hold", rng, 120.0, 6.0, {"0": reach_and_hold}, noise=0.001)


def main(argv: list[str] | None = None) -> int:
    """Command line: write the recordings into ``--out``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "recordings")
    args = parser.parse_args(argv)
    make_all(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
