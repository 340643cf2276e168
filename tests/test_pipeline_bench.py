"""Load benchmark smoke run (marked ``bench``: deselected by default; figures, not assertions).

Run ``python -m pytest -m bench tests/test_pipeline_bench.py -s`` for a short
version, or ``python scripts/bench_pipeline.py`` for the full 60 s load run.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.bench
@pytest.mark.parametrize("kind", ["raw", "fixed-lag"])
def test_bench_pipeline_short(kind, capsys):
    spec = importlib.util.spec_from_file_location("bench_pipeline",
                                                  ROOT / "scripts" / "bench_pipeline.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    args = argparse.Namespace(trackers=32, rate=1000.0, duration=3.0, lag=0.05, bandwidth=0.005,
                              time_scale=None, queue_size=8192, sink=None)
    report = bench.bench(kind, args)
    with capsys.disabled():
        print("\n" + report)
    assert "UNBALANCED" not in report
