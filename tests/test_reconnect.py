"""The shared reopen-with-back-off policy of the live sources (adapters.reconnect)."""

from __future__ import annotations

import threading

import pytest

from adapters.reconnect import Backoff, reopen
from mlsstream.errors import ConfigError
from mlsstream.sources import SourceStats


class FlakyDevice:
    """Fails to open ``failures`` times, then opens; records the order of events."""

    def __init__(self, failures: int, events: list[str], closed: threading.Event | None = None):
        self.failures = failures
        self.events = events
        self.closed = closed

    def open(self) -> None:
        if self.failures > 0:
            self.failures -= 1
            self.events.append("fail")
            raise OSError("not there")
        self.events.append("open")


def test_backoff_doubles_up_to_the_longest_and_resets():
    b = Backoff(0.1, 0.5)
    assert [b.next() for _ in range(5)] == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])
    b.reset()
    assert b.next() == 0.1


@pytest.mark.parametrize(
    ("first", "longest"), [(0.0, 1.0), (-1.0, 1.0), (2.0, 1.0), (float("nan"), 1.0)]
)
def test_backoff_rule_names_the_parameters(first, longest):
    with pytest.raises(ConfigError, match=r"backoff must be positive and at most max_backoff"):
        Backoff(first, longest, names=("backoff", "max_backoff"))


@pytest.mark.parametrize(
    ("wait_first", "expected"),
    [
        (False, ["fail", 0.1, "fail", 0.2, "fail", 0.4, "open"]),
        (True, [0.1, "fail", 0.2, "fail", 0.4, "fail", 0.8, "open"]),
    ],
)
def test_reopen_waits_between_attempts_and_counts_the_reconnect(wait_first, expected):
    events: list[object] = []
    stats = SourceStats()
    backoff = Backoff(0.1, 5.0)
    failures: list[tuple[str, float]] = []
    ok = reopen(
        FlakyDevice(3, events).open,
        backoff,
        closed=threading.Event(),
        sleep=events.append,
        errors=(OSError,),
        stats=stats,
        wait_first=wait_first,
        on_failure=lambda err, delay: failures.append((str(err), delay)),
    )
    assert ok
    assert events == pytest.approx(expected)
    assert stats.reconnects == 1
    assert backoff.delay == 0.1  # reset for the next loss
    # the failure callback is told the wait that comes next
    waits = [e for e in expected if not isinstance(e, str)]
    assert [d for _, d in failures] == pytest.approx(waits[-3:])


def test_reopen_stops_when_closed_during_a_wait():
    closed = threading.Event()
    events: list[object] = []
    stats = SourceStats()

    def sleep(delay: float) -> None:
        events.append(delay)
        if len(events) >= 3:
            closed.set()

    ok = reopen(
        FlakyDevice(100, events).open,
        Backoff(0.1, 5.0),
        closed=closed,
        sleep=sleep,
        errors=(OSError,),
        stats=stats,
    )
    assert not ok
    assert stats.reconnects == 0
    assert events.count("fail") == 2  # no attempt after the wait in which it was closed


def test_other_errors_propagate():
    def attempt() -> None:
        raise ConfigError("port refused")

    with pytest.raises(ConfigError):
        reopen(
            attempt,
            Backoff(0.1, 1.0),
            closed=threading.Event(),
            sleep=lambda _: None,
            errors=(OSError,),
            stats=SourceStats(),
        )


class FakeClock:
    """A monotonic clock that only the waits advance; records them."""

    def __init__(self, start: float = 100.0) -> None:
        self.now = start
        self.waits: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.waits.append(seconds)
        self.now += seconds


def reopen_by(deadline: float, fails: int, clock: FakeClock, *, wait_first: bool = True):
    """``reopen`` of a device that fails ``fails`` times, with a deadline on ``clock``:
    (reopened, the device's events, the stats)."""
    events: list[object] = []
    stats = SourceStats()
    ok = reopen(
        FlakyDevice(fails, events).open,
        Backoff(0.1, 5.0),
        closed=threading.Event(),
        sleep=clock.sleep,
        errors=(OSError,),
        stats=stats,
        wait_first=wait_first,
        deadline=deadline,
        clock=clock,
    )
    return ok, events, stats


def test_a_deadline_cuts_the_last_wait_and_gives_up():
    """No attempt after the deadline, and no wait beyond it (CAN's idle_timeout)."""
    clock = FakeClock()
    ok, events, stats = reopen_by(102.0, 100, clock)
    assert not ok
    assert clock.waits == pytest.approx([0.1, 0.2, 0.4, 0.8, 0.5])
    assert clock.now == pytest.approx(102.0)
    assert events.count("fail") == 4  # none at the deadline itself
    assert stats.reconnects == 0


def test_a_deadline_already_passed_makes_no_attempt():
    clock = FakeClock()
    ok, events, _ = reopen_by(99.0, 0, clock, wait_first=False)
    assert not ok
    assert events == []
    assert clock.waits == []


def test_a_device_back_before_the_deadline_is_reopened():
    clock = FakeClock()
    ok, events, stats = reopen_by(102.0, 2, clock)
    assert ok
    assert events == ["fail", "fail", "open"]
    assert clock.waits == pytest.approx([0.1, 0.2, 0.4])
    assert stats.reconnects == 1
