"""Reopening a lost device: the exponential back-off policy shared by the live sources.

:class:`adapters.serialport.SerialSource` and :class:`adapters.canbus.CanSource` both
reopen a port or bus that disappeared (an unplugged adapter, a closed pty) with the same
policy: wait ``first`` seconds, double the wait after each failed attempt up to
``longest``, stop as soon as the source is closed, and count each successful reopen in
``stats.reconnects``.  This module holds that policy once; the sources supply how to
open their device and which errors mean "not there yet", and may set a deadline after
which reopening is given up (CAN's ``idle_timeout``).

Only the standard library is needed: no extra.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from mlsstream.errors import ConfigError
from mlsstream.sources import SourceStats


class Backoff:
    """Exponential back-off between reopening attempts.

    Parameters
    ----------
    first : float
        Seconds of the first wait; ``0 < first <= longest``.
    longest : float
        Seconds of the longest wait (the doubling stops there).
    names : tuple of 2 str
        The caller's parameter names for ``first`` and ``longest``, for the message of a
        :class:`ConfigError` when the rule is broken.

    Raises
    ------
    ConfigError
        ``first`` is not positive or exceeds ``longest`` (the message names both).

    Examples
    --------
    >>> b = Backoff(0.1, 0.3)
    >>> [b.next() for _ in range(4)]
    [0.1, 0.2, 0.3, 0.3]
    """

    def __init__(
        self, first: float, longest: float, *, names: tuple[str, str] = ("backoff", "backoff_max")
    ) -> None:
        if not 0 < first <= longest:
            raise ConfigError(
                f"{names[0]} must be positive and at most {names[1]} ({longest}), got {first}"
            )
        self.first = first
        self.longest = longest
        self.delay = first

    def next(self) -> float:
        """Return the wait to use now (seconds) and double the one after it, up to ``longest``."""
        delay = self.delay
        self.delay = min(2.0 * delay, self.longest)
        return delay

    def reset(self) -> None:
        """Start again from ``first`` (after a successful reopen)."""
        self.delay = self.first


def reopen(
    attempt: Callable[[], object],
    backoff: Backoff,
    *,
    closed: threading.Event,
    sleep: Callable[[float], object],
    errors: tuple[type[BaseException], ...],
    stats: SourceStats,
    wait_first: bool = False,
    on_failure: Callable[[BaseException, float], object] | None = None,
    deadline: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Call ``attempt`` until it succeeds, ``closed`` is set or ``deadline`` passes, waiting
    ``backoff`` between tries.

    Parameters
    ----------
    attempt : callable
        Opens the device and installs it in the source; raises one of ``errors`` while
        the device is not there.  Other exceptions propagate.
    backoff : Backoff
        The waits; :meth:`Backoff.reset` is called after a success.
    closed : threading.Event
        Set when the source is closed: no further attempt is made.
    sleep : callable
        Waits the given number of seconds (usually ``closed.wait``, so that closing cuts
        the wait short).
    errors : tuple of exception types
        What a failed attempt raises.
    stats : SourceStats
        A success adds one to ``stats.reconnects``.
    wait_first : bool
        Wait once before the first attempt (a device that has just gone rarely comes back
        at once); otherwise the first attempt is immediate.
    on_failure : callable, optional
        Called with the error and the coming wait (seconds) after each failed attempt.
    deadline : float, optional
        Time on ``clock`` (seconds) after which no attempt is made: a wait that would pass
        it is cut to end there, and reopening is then given up.
    clock : callable
        The monotonic clock of ``deadline``; injectable for tests.

    Returns
    -------
    bool
        True once ``attempt`` succeeded, False when ``closed`` was set or ``deadline``
        passed first.

    Examples
    --------
    A device that never comes back, given up 1 s from now (a fake clock that the waits
    advance):

    >>> now = [0.0]
    >>> waits = []
    >>> def sleep(seconds):
    ...     waits.append(seconds)
    ...     now[0] += seconds
    >>> def attempt():
    ...     raise OSError("no such device")
    >>> reopen(attempt, Backoff(0.1, 5.0), closed=threading.Event(), sleep=sleep,
    ...        errors=(OSError,), stats=SourceStats(), wait_first=True,
    ...        deadline=1.0, clock=lambda: now[0])
    False
    >>> [round(w, 6) for w in waits]
    [0.1, 0.2, 0.4, 0.3]
    """

    def past_deadline() -> bool:
        return deadline is not None and clock() >= deadline

    pending_wait = wait_first
    while not closed.is_set() and not past_deadline():
        if pending_wait:
            delay = backoff.next()
            if deadline is not None:
                delay = min(delay, deadline - clock())
            sleep(delay)
            if closed.is_set() or past_deadline():
                break
        pending_wait = True
        try:
            attempt()
        except errors as err:
            if on_failure is not None:
                on_failure(err, backoff.delay)
            continue
        backoff.reset()
        stats.reconnects += 1
        return True
    return False
