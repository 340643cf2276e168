"""``mlsstream demo``: smooth the bundled noisy recording and print a before/after summary."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from mlsstream.atomic import check_folder
from mlsstream.csvio import read_path_csv, write_path_csv
from mlsstream.errors import InputError
from mlsstream.offline import smooth_timed

#: The repository's recordings folder (the demo runs from a clone, installed editable).
RECORDINGS = Path(__file__).resolve().parents[2] / "recordings"


def _rms_mm(error: np.ndarray) -> float:
    return 1000.0 * float(np.sqrt(np.nanmean(np.sum(error**2, axis=1))))


def _along_cross_mm(
    times: np.ndarray, truth: np.ndarray, out: np.ndarray, ids: np.ndarray | None
) -> tuple[float, float]:
    """RMS error along and across the true direction of motion (mm), over the moving
    samples (faster than 5 cm/s) with a position, each tracker's velocity from its own rows
    (interleaved trackers and gaps gave NaN and numpy warnings)."""
    along_sq: list[np.ndarray] = []
    cross_sq: list[np.ndarray] = []
    for tracker in [None] if ids is None else list(dict.fromkeys(ids)):
        rows = np.isfinite(truth).all(axis=1)
        if tracker is not None:
            rows &= np.asarray(ids) == tracker
        if np.count_nonzero(rows) < 3:
            continue
        vel = np.gradient(truth[rows], times[rows], axis=0)
        speed = np.linalg.norm(vel, axis=1)
        err = out[rows] - truth[rows]
        keep = (speed > 0.05) & np.isfinite(err).all(axis=1)
        tangent = vel[keep] / speed[keep, None]
        along = np.sum(err[keep] * tangent, axis=1)
        along_sq.append(along**2)
        cross_sq.append(np.sum((err[keep] - along[:, None] * tangent) ** 2, axis=1))
    if not along_sq or not np.concatenate(along_sq).size:
        return math.nan, math.nan
    return (
        1000.0 * float(np.sqrt(np.mean(np.concatenate(along_sq)))),
        1000.0 * float(np.sqrt(np.mean(np.concatenate(cross_sq)))),
    )


def run(args: argparse.Namespace) -> int:
    """Execute ``mlsstream demo``."""
    check_folder(args.out, "--out")  # before the smoothing, not after it
    noisy_path = Path(args.recording)
    truth_path = noisy_path.with_name(noisy_path.stem + "_truth.csv")
    table = read_path_csv(noisy_path)
    if table.times is None:
        raise InputError("the demo recording needs a t column", source=str(noisy_path))
    truth = read_path_csv(truth_path).points if truth_path.exists() else None
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    print(
        f"mlsstream demo: {noisy_path} ({len(table.points)} samples, "
        f"{table.times[-1] - table.times[0]:.1f} s)"
    )
    header = f"{'mode':<22}{'RMSE mm':>9}{'along mm':>10}{'across mm':>11}   output"
    print(header)
    print("-" * len(header))
    if truth is not None:
        a, c = _along_cross_mm(table.times, truth, table.points, table.ids)
        print(f"{'raw input':<22}{_rms_mm(table.points - truth):>9.2f}{a:>10.2f}{c:>11.2f}")
    for mode, lag in (("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0)):
        res = smooth_timed(table.times, table.points, trackers=table.ids, mode=mode, lag=lag)
        name = f"{mode} (lag {1000 * lag:.0f} ms)" if mode == "fixed-lag" else mode
        target = out_dir / f"{noisy_path.stem}_{mode}.csv"
        write_path_csv(
            target,
            res.points,
            times=table.times,
            ids=table.ids,
            extra={"flags": [int(f) for f in res.flags]},
        )
        if truth is not None:
            a, c = _along_cross_mm(table.times, truth, res.points, table.ids)
            print(f"{name:<22}{_rms_mm(res.points - truth):>9.2f}{a:>10.2f}{c:>11.2f}   {target}")
        else:
            print(f"{name:<22}{'':>30}   {target}")
        if mode == "offline":
            noise = res.params["noise"]
            chosen = res.params["chosen"]
    for tid, sigma in noise.items():
        ch = chosen[tid]
        print(
            f"automatic parameters (tracker {tid}): noise {1000 * sigma:.2f} mm per axis, "
            f"time scale {1000 * ch['time_scale_min']:.0f}..{1000 * ch['time_scale_max']:.0f} ms "
            f"(median {1000 * ch['time_scale_median']:.0f}), "
            f"bandwidth median {1000 * ch['bandwidth_median']:.1f} mm"
        )
    if truth is None:
        print(f"(no {truth_path.name} beside the recording: errors not shown)", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    p = sub.add_parser(
        "demo",
        help="smooth the bundled noisy recording and print before/after",
        description="Smooth recordings/demo_helix.csv in the three modes, write the "
        "results and compare them with the recording's ground truth.",
    )
    p.add_argument(
        "--recording",
        default=str(RECORDINGS / "demo_helix.csv"),
        help="a t,x,y,z CSV (default: the bundled demo_helix.csv); a NAME_truth.csv "
        "beside it gives the error figures",
    )
    p.add_argument("--out", default="out", help="output folder (default: ./out)")
    p.set_defaults(func=run)
