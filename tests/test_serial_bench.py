"""Benchmark of the serial decoders (deselected by default: ``python -m pytest -m bench -s``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("serial")
pytest.importorskip("pynmea2")
pytest.importorskip("pymavlink")

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_serial.py"


@pytest.mark.bench
def test_bench_serial_decoders(capsys):
    spec = importlib.util.spec_from_file_location("bench_serial", SCRIPT)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--records", "5000", "--repeat", "2", "--pty"]) == 0
    table = capsys.readouterr().out
    with capsys.disabled():
        print("\n" + table)
    assert "mavlink" in table
