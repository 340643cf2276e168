"""A fixed-capacity ring buffer of timestamped 3-D samples with a zero-copy window.

Each sample is written twice, at row ``i`` and row ``i + capacity`` of a
``2 * capacity`` buffer, so that the last ``k`` samples are always one
contiguous slice: :meth:`RingBuffer.window` costs no copy.  Times and
positions share one flat array, :attr:`RingBuffer.store`; the compiled
streaming state machine (:class:`mlsstream.kernel.StreamTracks`) keeps each
tracker's ring in the same layout inside its state array.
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
        c = self.capacity
        #: Times (rows ``[0, 2 c)``) then positions (``2 c`` rows of 3), flat.
        self.store = np.zeros(8 * c)
        self._t = self.store[: 2 * c]
        self._p = self.store[2 * c :].reshape(2 * c, 3)
        #: Next write row in ``[0, capacity)``.
        self.head = 0
        #: Samples kept.
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def clear(self) -> None:
        """Forget every sample."""
        self.head = 0
        self.size = 0

    def append(self, t: float, position) -> None:
        """Add one sample; O(1).  The caller keeps times increasing."""
        h = self.head
        c = self.capacity
        self._t[h] = self._t[h + c] = t
        self._p[h] = self._p[h + c] = position
        self.head = (h + 1) % c
        if self.size < c:
            self.size += 1

    def window(self, count: int | None = None) -> tuple[FloatArray, FloatArray]:
        """The newest ``count`` samples (default: all kept), oldest first, as read-only views.

        Returns
        -------
        times : (k,) ndarray
        positions : (k, 3) ndarray
            Valid until the next :meth:`append`.
        """
        k = self.size if count is None else min(int(count), self.size)
        end = self.head + self.capacity  # one past the newest row in the upper copy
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
