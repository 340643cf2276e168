"""``mlsstream smooth IN.csv -o OUT.csv``: smooth a recorded path file."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from mlsstream.csvio import read_path_csv, write_path_csv
from mlsstream.errors import ConfigError, InputError
from mlsstream.geometric import smooth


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


def run(args: argparse.Namespace) -> int:
    """Execute ``mlsstream smooth``."""
    table = read_path_csv(args.input)
    finite = int(np.count_nonzero(np.isfinite(table.points).all(axis=1)))
    if finite < 2:
        raise InputError(
            f"too few points: need at least 2 rows with a position, got {finite}",
            source=table.source,
        )
    corners = _corners(args.corners, args.unordered)
    result = smooth(
        table.points,
        bandwidth=args.bandwidth,
        degree=args.degree,
        ordered=not args.unordered,
        closed=args.closed,
        corners=corners,
        solver=args.solver,
    )
    write_path_csv(
        args.output,
        result.points,
        times=table.times,
        ids=table.ids,
        extra={"flags": [int(f) for f in result.flags]},
    )
    c = result.counts
    print(
        f"smoothed {len(table.points)} rows of {table.source} ({c['missing']} missing, "
        f"{c['fallback']} fallbacks, {c['corners']} corners) with bandwidth "
        f"{result.bandwidth:.6g} m (median spacing {result.spacing:.6g} m) -> {args.output}",
        file=sys.stderr,
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``smooth`` command."""
    p = sub.add_parser(
        "smooth",
        help="smooth a recorded path file (CSV with header t?,x,y,z,id?)",
        description="Smooth a CSV path file. Output: the same rows in the same order, with the "
        "same t and id columns, smoothed x,y,z and a flags column. Written atomically.",
    )
    p.add_argument(
        "input", metavar="IN.csv", help="input CSV: header with x,y,z (m), optional t (s), id"
    )
    p.add_argument("-o", "--output", metavar="OUT.csv", required=True, help="output CSV")
    p.add_argument(
        "--bandwidth",
        default="4.5x",
        help="Gaussian weight standard deviation s in metres, or Kx = K times the median "
        "point spacing (default 4.5x). The paper's h is 2*s**2.",
    )
    p.add_argument(
        "--corners",
        help="sharp corners: row indices '12,40' (ordered) or coordinates "
        "'x,y,z;x,y,z' (with --unordered)",
    )
    p.add_argument(
        "--unordered",
        action="store_true",
        help="treat rows as an unordered point set (k-d tree neighbourhoods)",
    )
    p.add_argument("--closed", action="store_true", help="the path is a closed loop")
    p.add_argument(
        "--degree", type=int, default=2, help="cross-track polynomial degree (default 2)"
    )
    p.add_argument(
        "--solver",
        choices=("fast", "powell"),
        default="fast",
        help="reference-line solver (powell: the paper's, slow, for reference)",
    )
    p.set_defaults(func=run)
