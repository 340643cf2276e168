"""Benchmark: frames per second decoded on one core (``python -m pytest -m bench``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")


@pytest.mark.bench
def test_bench_can_script_runs(capsys):
    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_can.py"
    spec = importlib.util.spec_from_file_location("bench_can", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--samples", "5000"]) == 0
    out = capsys.readouterr().out
    print(out)
    assert "frames/s" in out
