"""The sample type: the fast constructor of the streaming loop makes the same frozen Sample."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mlsstream.sample import Flag, Sample, new_sample

floats = st.floats(allow_nan=False)


@given(floats, st.tuples(floats, floats, floats), st.text(max_size=5), st.integers(0, 1023))
def test_new_sample_equals_the_dataclass_constructor(t, position, tracker, bits):
    flags = Flag(bits)
    fast = new_sample(t, position, tracker, flags)
    slow = Sample(t, position, tracker, flags)
    assert type(fast) is Sample
    assert fast == slow
    assert hash(fast) == hash(slow)
    assert dataclasses.replace(fast, t=1.0) == dataclasses.replace(slow, t=1.0)


def test_new_sample_is_frozen():
    s = new_sample(0.0, (1.0, 2.0, 3.0), "0", Flag(0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.t = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("t", "position", "finite"),
    [
        (0.5, (0.1, 0.2, 0.3), True),
        (float("nan"), (0.1, 0.2, 0.3), False),
        (float("inf"), (0.1, 0.2, 0.3), False),
        (0.5, (0.1, float("nan"), 0.3), False),
        (0.5, (0.1, 0.2, float("-inf")), False),
    ],
)
def test_a_sample_is_finite_only_with_a_finite_time_and_position(t, position, finite):
    assert Sample(t, position).is_finite is finite
