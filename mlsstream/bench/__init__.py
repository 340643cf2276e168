"""The benchmark against peer filters (``mlsstream bench``), as a Python API.

>>> from mlsstream.bench import run              # doctest: +SKIP
>>> result, report = run("bench-out", quick=True)  # doctest: +SKIP

:func:`run` builds the cases (:mod:`mlsstream.bench.cases`), runs every
method of the registry (:mod:`mlsstream.bench.methods`) under protocols (a)
default, (b) oracle and (c) matched jitter (:mod:`mlsstream.bench.runner`),
and writes ``report.md``, ``results.json`` and PNG plots
(:mod:`mlsstream.bench.report`, :mod:`mlsstream.bench.plots`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from mlsstream.bench.methods import Method, registry
from mlsstream.bench.report import format_console, render, write_report
from mlsstream.bench.runner import JITTER_RATIO, BenchResult, Row, run_benchmark

__all__ = [
    "BenchResult",
    "Method",
    "Row",
    "format_console",
    "registry",
    "render",
    "run",
    "run_benchmark",
    "write_report",
]


def run(
    out_dir: str | os.PathLike[str],
    *,
    quick: bool = False,
    real: bool = True,
    jitter_ratio: float = JITTER_RATIO,
    plots: bool = True,
    select: str | None = None,
    command: str | None = None,
    progress: Callable[[str], None] | None = None,
    jobs: int = 1,
) -> tuple[BenchResult, Path]:
    """Run the benchmark and write its report; returns ``(result, report_path)``.

    Parameters
    ----------
    out_dir : path
        Output folder (created); receives report.md, results.json, *.png.
    quick : bool
        The small case set (under a minute on 2 cores).
    real : bool
        Include the ../shared/data recordings when present.
    jitter_ratio : float
        Protocol (c) target J_out / J_in on the first still segment, in (0, 1).
    plots : bool
        Write PNG plots (skipped silently without matplotlib).
    select : str, optional
        Keep only cases whose name contains this text.
    command : str, optional
        The command line shown in the report.
    jobs : int
        Worker processes running cases side by side (1: in this process).
    """
    from mlsstream.bench.cases import build_cases
    from mlsstream.errors import ConfigError

    if jobs < 1:
        raise ConfigError(f"jobs must be a whole number >= 1, got {jobs}")
    if not 0.0 < jitter_ratio < 1.0:
        raise ConfigError(f"jitter_ratio must be in (0, 1), got {jitter_ratio}")
    cases = build_cases(
        quick, real=real, select=None if select is None else (lambda n: select in n)
    )
    if not cases:
        raise ConfigError(f"select (--cases) matches no case name, got {select!r}")
    result = run_benchmark(
        quick=quick,
        cases=cases,
        jitter_ratio=jitter_ratio,
        progress=progress,
        jobs=jobs,
        corner_seeds=True,
    )
    cmd = command or f"mlsstream.bench.run({str(out_dir)!r}, quick={quick})"
    return result, write_report(result, out_dir, command=cmd, plots=plots)
