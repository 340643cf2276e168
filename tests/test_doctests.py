"""Run the examples in the docstrings of the core and the non-serial adapters.

They are part of the documentation a user reads; the serial adapters' and the CAN bus's
run in test_serial_doctests.py and test_canbus.py.  ``metrics.lag``'s example had printed
``np.float64(0.03)`` since NumPy 2 without a test noticing.
"""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "mlsstream.atomic",
    "mlsstream.csvio",
    "mlsstream.geometric",
    "mlsstream.local",
    "mlsstream.metrics",
    "mlsstream.mls",
    "mlsstream.offline",
    "mlsstream.peers",
    "mlsstream.pipeline",
    "mlsstream.ring",
    "mlsstream.sample",
    "mlsstream.sinks",
    "mlsstream.smoother",
    "mlsstream.sources",
    "mlsstream.commands.emulate",
    "mlsstream.commands.options",
    "adapters.canlog",
    "adapters.canmap",
    "adapters.geodesy",
    "adapters.lslsink",
    "adapters.oscsink",
    "adapters.recordings",
    "adapters.replay",
]
#: Modules whose examples need an optional extra.
NEEDS = {"adapters.canlog": "can", "adapters.canmap": "cantools", "adapters.geodesy": "pymap3d",
         "adapters.lslsink": "pylsl", "adapters.oscsink": "pythonosc",
         "mlsstream.commands.emulate": "serial"}


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    if name in NEEDS:
        pytest.importorskip(NEEDS[name])
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0
    assert result.failed == 0
