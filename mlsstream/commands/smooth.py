"""``mlsstream smooth IN.csv -o OUT.csv``: smooth a recorded path file.

With a ``t`` column the timed smoother runs in ``--mode offline`` (default),
``fixed-lag`` or ``causal``; without one (or with ``--geometric``) the
paper's purely geometric MLS projection runs, with optional marked corners,
each tracker of an ``id`` column as a path of its own.
Its flags (``--corners``, ``--unordered``, ``--closed``, ``--solver``) are an
error with timed smoothing, which has no use for them.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy.spatial import cKDTree

from mlsstream.atomic import check_target
from mlsstream.commands.options import (
    add_smoother_arguments,
    named,
    positive_int,
    smoother_params,
)
from mlsstream.config import MODES, SmootherConfig
from mlsstream.csvio import PathTable, read_path_csv, write_path_csv
from mlsstream.errors import ConfigError, InputError
from mlsstream.geometric import smooth
from mlsstream.offline import smooth_timed
from mlsstream.smoother import describe_scales


def _corners(text: str | None, unordered: bool) -> list[int] | np.ndarray | None:
    if not text:
        return None
    try:
        if unordered:
            pts = [[float(v) for v in c.split(",")] for c in text.split(";") if c.strip()]
            if any(len(p) != 3 for p in pts):
                raise ValueError
            return np.array(pts)
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        rule = "x,y,z;x,y,z;... coordinates" if unordered else "comma-separated row indices"
        raise ConfigError(f"--corners must be {rule}, got {text!r}") from None


def _flags_column(flags: np.ndarray) -> dict[str, list[int]]:
    return {"flags": [int(f) for f in flags]}


def _run_geometric(args: argparse.Namespace, table: PathTable, params: dict) -> int:
    degree = params.pop("degree", 2)
    bandwidth = params.pop("bandwidth", "4.5x")  # from --config: the flag's meaning
    if args.bandwidth is not None:
        bandwidth = args.bandwidth
    if args.workers is not None:
        params["workers"] = args.workers  # named with the timed-only flags below
    if params:
        names = ", ".join(named(args, k) for k in params)
        why = "--geometric smooths without it" if table.times is not None else "this file has none"
        verb = "needs" if len(params) == 1 else "need"
        raise ConfigError(f"{names} {verb} a t column (timed smoothing); {why}")
    corners = _corners(args.corners, args.unordered)
    rows = _tracker_rows(table)
    if len(rows) == 1:
        results = [(None, next(iter(rows.values())), corners)]
    else:  # each tracker is a path of its own: rows of two trackers are never neighbours
        results = list(_corners_by_tracker(corners, rows, table.points, args.unordered))
    points = np.full_like(table.points, np.nan)
    flags = np.zeros(len(table.points), dtype=np.int64)
    counts = {"missing": 0, "fallback": 0, "corners": 0}
    scales = []
    for tid, where, own_corners in results:
        try:
            result = smooth(
                table.points[where],
                bandwidth=bandwidth,
                degree=degree,
                ordered=not args.unordered,
                closed=args.closed,
                corners=own_corners,
                solver=args.solver or "fast",
            )
        except ConfigError as err:
            if tid is None:
                raise
            raise ConfigError(f"tracker {tid!r}: {err}") from None
        points[where] = result.points
        flags[where] = result.flags
        counts = {k: v + result.counts[k] for k, v in counts.items()}
        scales.append(
            ("" if tid is None else f"tracker {tid}: ")
            + f"bandwidth {result.bandwidth:.6g} m (median spacing {result.spacing:.6g} m)"
        )
    write_path_csv(
        args.output,
        points,
        times=table.times,
        ids=table.ids,
        extra=_flags_column(flags),
    )
    c = counts
    paths = "" if len(rows) == 1 else f", each of its {len(rows)} trackers as a path of its own"
    print(
        f"smoothed {len(table.points)} rows of {table.source} geometrically{paths} "
        f"({c['missing']} missing, {c['fallback']} fallbacks, {c['corners']} corners) with "
        f"{'; '.join(scales)} -> {args.output}",
        file=sys.stderr,
    )
    return 0


def _tracker_rows(table: PathTable) -> dict[str | None, np.ndarray]:
    """The file rows of each tracker (the id column), in order of appearance; one path without."""
    if table.ids is None:
        return {None: np.arange(len(table.points))}
    ids = np.asarray(table.ids, dtype=object)
    return {tid: np.flatnonzero(ids == tid) for tid in dict.fromkeys(table.ids)}


def _corners_by_tracker(corners, rows: dict, points: np.ndarray, unordered: bool):
    """``(tracker, rows, corners)`` for each tracker, its corners given as ``smooth`` takes them.

    Ordered corners are file row indices, made indices into the tracker's rows; unordered
    ones are coordinates, each given to the tracker of the point nearest to it.
    """
    n = len(points)
    if corners is None or len(corners) == 0:
        for tid, where in rows.items():
            yield tid, where, None
        return
    if unordered:
        finite = np.flatnonzero(np.isfinite(points).all(axis=1))
        if not np.isfinite(corners).all():
            raise ConfigError("corners must be finite x, y, z coordinates in metres")
        _, near = cKDTree(points[finite]).query(corners)
        owner = finite[np.atleast_1d(near)]
        for tid, where in rows.items():
            mine = np.isin(owner, where)
            yield tid, where, corners[mine] if mine.any() else None
        return
    outside = [c for c in corners if not 0 <= c < n]
    if outside:
        raise ConfigError(f"corner index must be within 0..{n - 1}, got {outside[0]}")
    for tid, where in rows.items():
        local = np.flatnonzero(np.isin(where, corners))
        yield tid, where, [int(k) for k in local] or None


def _run_timed(args: argparse.Namespace, table: PathTable, params: dict) -> int:
    geometric_only = [
        flag
        for flag, given in (
            ("--corners", bool(args.corners)),
            ("--unordered", args.unordered),
            ("--closed", args.closed),
            ("--solver", args.solver is not None),
        )
        if given
    ]
    if geometric_only:
        verb = "applies" if len(geometric_only) == 1 else "apply"
        raise ConfigError(
            f"{', '.join(geometric_only)} {verb} to geometric smoothing (add --geometric); "
            "this file has a t column"
        )
    if args.bandwidth is not None:
        try:
            params["bandwidth"] = float(args.bandwidth)
        except ValueError:
            raise ConfigError(
                f"--bandwidth must be metres for timed smoothing (multiples of the spacing "
                f"are for geometric smoothing), got {args.bandwidth!r}"
            ) from None
    params.setdefault("mode", "offline")
    if args.workers is not None and params["mode"] != "offline":
        raise ConfigError(
            f"--workers applies to offline smoothing; --mode {params['mode']} smooths each "
            "tracker's samples in order, as a live stream does"
        )
    config = SmootherConfig(**params)
    res = smooth_timed(
        table.times, table.points, trackers=table.ids, config=config, workers=args.workers
    )
    write_path_csv(
        args.output, res.points, times=table.times, ids=table.ids, extra=_flags_column(res.flags)
    )
    c = res.counts
    noise = res.params["noise"]
    chosen = res.params.get("chosen", {})
    limits = res.params.get("limits", {})
    parts = []
    if not isinstance(noise, dict):
        parts.append(
            "noise "
            + (
                f"{1000 * noise:.3g} mm (given)"
                if noise
                else "estimated per window, bandwidth and time scale per sample"
            )
        )
        noise = {}
        for tid in sorted(limits.keys() | chosen.keys()):
            said = [describe_scales(chosen[tid])] if tid in chosen else []
            limit_text = _limits_text(limits.get(tid))
            said += [limit_text[2:]] if limit_text else []
            if said:
                parts.append(f"tracker {tid}: {', '.join(said)}")
    for tid, sigma in noise.items():
        text = f"tracker {tid}: noise {1000 * sigma:.3g} mm"
        if tid in chosen:
            ch = chosen[tid]
            text += (
                f", time scale median {1000 * ch['time_scale_median']:.0f} ms, "
                f"bandwidth median {1000 * ch['bandwidth_median']:.3g} mm"
            )
        parts.append(text + _limits_text(limits.get(tid)))
    print(
        f"smoothed {len(table.points)} rows of {table.source} in {config.mode} mode "
        f"(lag {config.effective_lag:g} s): {c['emitted']} emitted, {c['missing']} missing "
        f"({c['interpolated']} of them bridged), "
        f"{c['rejected']} rejected (non-increasing time), {c['segments']} segments, "
        f"{c['fallbacks']} fallbacks; {'; '.join(parts)} -> {args.output}",
        file=sys.stderr,
    )
    return 0


def _limits_text(lim: dict | None) -> str:
    """The automatic limits of a tracker, when its sample interval moved them off 0.25 s."""
    if not lim or not lim["interval"] or (lim["max_time_scale"], lim["max_gap"]) == (0.25, 0.25):
        return ""
    return (
        f", sample interval {1000 * lim['interval']:.3g} ms: max time scale "
        f"{lim['max_time_scale']:.3g} s, max gap {lim['max_gap']:.3g} s"
    )


def run(args: argparse.Namespace) -> int:
    """Execute ``mlsstream smooth``."""
    params = smoother_params(args, skip=("bandwidth",))
    check_target(args.output, "-o")  # before the smoothing, not after it
    table = read_path_csv(args.input)
    finite = int(np.count_nonzero(np.isfinite(table.points).all(axis=1)))
    if finite < 2:
        raise InputError(
            f"too few points: need at least 2 rows with a position, got {finite}",
            source=table.source,
        )
    if table.times is not None and not args.geometric:
        return _run_timed(args, table, params)
    return _run_geometric(args, table, params)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``smooth`` command."""
    p = sub.add_parser(
        "smooth",
        help="smooth a recorded path file (CSV with header t?,x,y,z,id?)",
        description="Smooth a CSV path file. With a t column: timed smoothing in --mode offline "
        "(default), fixed-lag or causal (each row gets the value a live stream would emit for "
        "it). Without one: the paper's geometric MLS projection, each tracker (id) a path of its "
        "own. Output: the same rows in the "
        "same order, with the same t and id columns, smoothed x,y,z and a flags column. "
        "Written atomically (temporary file, then rename).",
    )
    p.add_argument(
        "input",
        metavar="IN.csv",
        help="input CSV: header naming x,y,z (metres), optional t (seconds) and id",
    )
    p.add_argument("-o", "--output", metavar="OUT.csv", required=True, help="output CSV")
    p.add_argument(
        "--bandwidth",
        default=None,
        help="Gaussian weight standard deviation s in metres; for geometric smoothing also Kx "
        "= K times the median point spacing (default 4.5x geometric, automatic timed). "
        "The paper's h is 2*s**2.",
    )
    p.add_argument(
        "--geometric",
        action="store_true",
        help="ignore the t column: the paper's purely geometric smoothing",
    )
    p.add_argument(
        "--corners",
        help="geometric: sharp corners, row indices '12,40' (ordered) or "
        "coordinates 'x,y,z;x,y,z' (with --unordered)",
    )
    p.add_argument(
        "--unordered",
        action="store_true",
        help="geometric: rows are an unordered point set (k-d tree neighbourhoods)",
    )
    p.add_argument("--closed", action="store_true", help="geometric: the path is a closed loop")
    p.add_argument(
        "--solver",
        choices=("fast", "powell"),
        default=None,
        help="geometric: reference-line solver (default fast; powell: the paper's, slow, "
        "reference)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="offline: threads sharing each long segment (default: one per core this "
        "process may use); the output does not depend on it",
    )
    add_smoother_arguments(p, modes=MODES, default_mode="offline", skip=("bandwidth",))
    p.set_defaults(func=run)
