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


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernel() -> None:
    """Compile the numba kernel's signatures once, before any test runs.

    On a fresh checkout numba compiles (tens of seconds) at the first call of
    each signature; without this, that cost lands inside whichever test first
    streams through a ring buffer or bridges a dropout, and a test with a
    device or socket timeout can then fail for no reason of its own.  The
    compiled code is cached on disk, so later sessions pay nothing.
    """
    try:
        from mlsstream.offline import smooth_timed
    except ImportError:  # pragma: no cover - core not importable: the tests will say why
        return
    t = np.arange(240) / 120.0
    p = np.column_stack([np.cos(t), np.sin(t), t]) * 0.1
    p = p + np.random.default_rng(0).normal(0.0, 0.002, p.shape)
    p[100:104] = np.nan
    for mode, lag in (("offline", 0.0), ("fixed-lag", 0.05), ("causal", 0.0)):
        smooth_timed(t, p, mode=mode, lag=lag)
