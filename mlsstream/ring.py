"""A fixed-capacity ring buffer of timestamped 3-D samples with a zero-copy window.

Each sample is written twice, at row ``i`` and row ``i + capacity`` of a
``2 * capacity`` buffer, so that the last ``k`` samples are always one
contiguous slice: :meth:`RingBuffer.window` costs no copy.
"""

from __future__ import annotations

import numpy as np

from mlsstream.errors import ConfigError
from mlsstream.sample import FloatArray


class RingBuffer:
    """The last ``capacity`` samples (times in seconds, positions in metres).

    Parameters
    ----------
    capacity : int
        Number of samples kept; at least 1.
    span : float, optional
        Also forget samples older than ``span`` seconds before the newest
        (:meth:`window` then returns only the recent ones).

    Examples
    --------
    >>> rb = RingBuffer(3)
    >>> for k in range(5):
    ...     rb.append(float(k), (k, 0.0, 0.0))
    >>> rb.window()[0].tolist()
    [2.0, 3.0, 4.0]
    """

    def __init__(self, capacity: int, span: float | None = None) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ConfigError(f"capacity must be a whole number of samples >= 1, got {capacity!r}")
        if span is not None and not span > 0.0:
            raise ConfigError(f"span must be a positive number of seconds, got {span!r}")
        self.capacity = int(capacity)
        self.span = span
        self._t = np.zeros(2 * self.capacity)
        self._p = np.zeros((2 * self.capacity, 3))
        self._head = 0  # next write row in [0, capacity)
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def clear(self) -> None:
        """Forget every sample."""
        self._head = 0
        self._size = 0

    def append(self, t: float, position) -> None:
        """Add one sample; O(1).  The caller keeps times increasing."""
        h = self._head
        c = self.capacity
        self._t[h] = self._t[h + c] = t
        self._p[h] = self._p[h + c] = position
        self._head = (h + 1) % c
        if self._size < c:
            self._size += 1

    def rows(self) -> tuple[FloatArray, FloatArray, int, int]:
        """The raw buffers and the row range ``[start, end)`` of the kept samples, oldest first.

        For compiled consumers that slice the window themselves
        (:class:`mlsstream.kernel.StreamKernel`); the buffers are the ring's own
        storage and must not be written.  ``span`` is not applied.
        """
        end = self._head + self.capacity
        return self._t, self._p, end - self._size, end

    def window(self, count: int | None = None) -> tuple[FloatArray, FloatArray]:
        """The newest ``count`` samples (default: all kept), oldest first, as read-only views.

        Returns
        -------
        times : (k,) ndarray
        positions : (k, 3) ndarray
            Valid until the next :meth:`append`.
        """
        k = self._size if count is None else min(int(count), self._size)
        end = self._head + self.capacity  # one past the newest row in the upper copy
        start = end - k
        t = self._t[start:end]
        p = self._p[start:end]
        if self.span is not None and k:
            first = int(np.searchsorted(t, t[-1] - self.span, side="left"))
            t, p = t[first:], p[first:]
        t = t.view()
        p = p.view()
        t.flags.writeable = False
        p.flags.writeable = False
        return t, p
