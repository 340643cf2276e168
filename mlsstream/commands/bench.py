"""``mlsstream bench``: the benchmark against peer filters (1 euro, Kalman, SG, Butterworth,
GCV spline), writing a Markdown report, results.json and PNG plots into ``--out``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from mlsstream.commands.options import positive_int, ratio_below_one


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` command."""
    p = subparsers.add_parser(
        "bench",
        help="benchmark mlsstream against peer filters",
        description="Run every method on synthetic and recorded cases under protocols "
        "(a) defaults, (b) oracle-tuned, (c) matched jitter; print a table and "
        "write report.md, results.json and plots into --out.",
    )
    p.add_argument(
        "--out", default="bench-out", metavar="DIR", help="output folder (default: bench-out)"
    )
    p.add_argument("--quick", action="store_true", help="small case set, under a minute")
    p.add_argument(
        "--no-real",
        action="store_true",
        help="skip the ../shared/data recordings (synthetic cases only)",
    )
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--cases", metavar="TEXT", help="only cases whose name contains TEXT")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=min(2, os.cpu_count() or 1),
        metavar="N",
        help="worker processes running cases side by side (default: 2, or 1 on a single core)",
    )
    p.add_argument(
        "--speed",
        action="store_true",
        help="run only the speed benchmark of issue 9 (writes speed.md)",
    )
    p.add_argument(
        "--jitter-ratio",
        type=ratio_below_one,
        default=0.3,
        metavar="R",
        help="protocol (c) target jitter J_out/J_in, in (0, 1) (default 0.3)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; prints the table, then the report's path."""
    from mlsstream.atomic import check_folder
    from mlsstream.bench import format_console
    from mlsstream.bench import run as run_bench

    check_folder(args.out, "--out")  # before the benchmark, which takes minutes, not after it

    argv = ["mlsstream", "bench", "--out", args.out]
    for flag, on in (
        ("--quick", args.quick),
        ("--no-real", args.no_real),
        ("--no-plots", args.no_plots),
    ):
        if on:
            argv.append(flag)
    if args.speed:
        argv.append("--speed")
    if not args.speed:
        argv += ["--jobs", str(args.jobs)]
    if args.cases:
        argv += ["--cases", args.cases]
    if args.jitter_ratio != 0.3:
        argv += ["--jitter-ratio", str(args.jitter_ratio)]

    if args.speed:
        return _speed(args, shlex.join(argv))

    def progress(msg: str) -> None:
        if args.verbose:
            print(msg, file=sys.stderr)

    result, path = run_bench(
        args.out,
        quick=args.quick,
        real=not args.no_real,
        jitter_ratio=args.jitter_ratio,
        plots=not args.no_plots,
        select=args.cases,
        command=shlex.join(argv),
        progress=progress,
        jobs=args.jobs,
    )
    print(format_console(result))
    print(f"report: {path}")
    return 0


def _speed(args: argparse.Namespace, command: str) -> int:
    import datetime as dt
    from pathlib import Path

    from mlsstream.atomic import atomic_text_writer
    from mlsstream.bench.report import machine_info
    from mlsstream.bench.speed import render_speed, run_speed

    sizes = {"samples": 600, "frames": 50} if args.quick else {}
    res = run_speed(**sizes)
    text = render_speed(
        res,
        machine=machine_info(),
        command=command,
        date=dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_text_writer(out / "speed.md") as f:
        f.write(text)
    print(text)
    print(f"report: {out / 'speed.md'}")
    return 0
