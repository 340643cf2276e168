"""Run the examples in the serial adapters' docstrings (they are part of the specification)."""

from __future__ import annotations

import doctest
import importlib

import pytest

pytest.importorskip("serial")
pytest.importorskip("pynmea2")
pytest.importorskip("pymavlink")

MODULES = [
    "adapters.framing",
    "adapters.csvlines",
    "adapters.nmea",
    "adapters.polhemus",
    "adapters.mavlink",
    "adapters.serialport",
    "adapters.serialcapture",
    "adapters.reconnect",
    "adapters.emulate",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0
    assert result.failed == 0
