"""Shared fixtures.

``shared_data(name)`` locates a folder of ../shared/data (the public
recordings described in its INDEX.md) and skips the test when it is absent:
the project never copies those files.  Set ``MLSSTREAM_SHARED_DATA`` to point
elsewhere.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """The ../shared/data folder beside the project (or ``$MLSSTREAM_SHARED_DATA``)."""
    env = os.environ.get("MLSSTREAM_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Callable[[str], Path]:
    """Return a function mapping a folder name of ../shared/data to its path, or skip."""

    def locate(name: str) -> Path:
        path = shared_data_dir() / name
        if not path.is_dir():
            pytest.skip(f"shared data folder {path} is absent")
        return path

    return locate


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, so that every test is repeatable."""
    return np.random.default_rng(12345)
