"""The sample type that every adapter yields and every sink receives.

Units are fixed here, once, for the whole project: time in seconds on the
source's clock, positions in metres.  Adapters convert on the way in.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from mlsstream.errors import ConfigError

FloatArray = npt.NDArray[np.float64]


def as_points(points: npt.ArrayLike, name: str = "points") -> FloatArray:
    """``points`` as a float64 (n, 3) array of metres (one point may be given as (3,)).

    Raises
    ------
    ConfigError
        Not numbers, or not three coordinates per row (a (n, 2) array was reshaped into
        the wrong rows, or failed inside numpy).
    """
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an (n, 3) array of numbers (metres)") from None
    if p.shape == (3,):
        p = p.reshape(1, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ConfigError(
            f"{name} must be an (n, 3) array of x, y, z in metres, got shape {p.shape}"
        )
    return p


def as_times(times: npt.ArrayLike, name: str = "times") -> FloatArray:
    """``times`` as a float64 (n,) array of seconds (any shape is flattened).

    Raises
    ------
    ConfigError
        Not numbers, or numpy datetimes or durations: converted as they are,
        their counts of the dtype's unit (nanoseconds from pandas) were taken
        for seconds.
    """
    try:
        a = np.asarray(times)
        if a.dtype.kind not in "mM":
            return np.asarray(a, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an (n,) array of numbers (seconds)") from None
    raise ConfigError(
        f"{name} must be numbers of seconds, got {a.dtype} values "
        f"(convert them: (t - t[0]) / np.timedelta64(1, 's'))"
    )


class Flag(enum.IntFlag):
    """What happened to a sample on its way through mlsstream.

    Flags combine (``Flag.FALLBACK_DEGREE | Flag.SEGMENT_START``); ``Flag(0)``
    means a normal, fully smoothed sample.
    """

    #: Written by the smoother at a time where the input had no sample (a bridged gap).
    INTERPOLATED = enum.auto()
    #: The input sample was judged an outlier and left out of every fit.
    OUTLIER = enum.auto()
    #: The local fit used a lower polynomial degree than asked (too few or degenerate points);
    #: with INTERPOLATED: a bridged estimate strayed from its neighbours and was replaced
    #: by the straight line between them (see local.implausible_bridge).
    FALLBACK_DEGREE = enum.auto()
    #: No reference line could be fitted (identical points); the weighted mean was used.
    FALLBACK_MEAN = enum.auto()
    #: No usable neighbours; the raw input position was passed through.  With OUTLIER: the
    #: replacement lay farther from the neighbours than the sample (local.implausible_replacement).
    FALLBACK_RAW = enum.auto()
    #: The query lay on its reference line, so the frame's second axis was chosen arbitrarily.
    #: The projection does not depend on that choice; the flag is informational.
    FRAME_ARBITRARY = enum.auto()
    #: First sample after a reset (stream start or a gap longer than the limit).
    SEGMENT_START = enum.auto()
    #: A sharp corner (marked by the user or detected) at or next to this sample.
    CORNER = enum.auto()
    #: The position is missing (NaN); carried through unsmoothed.
    MISSING = enum.auto()
    #: The sample was rejected (duplicate or backward timestamp) and not smoothed.
    REJECTED = enum.auto()


#: Flags that mean the output is not a full-quality smoothed value.
FALLBACK_FLAGS = Flag.FALLBACK_DEGREE | Flag.FALLBACK_MEAN | Flag.FALLBACK_RAW


@dataclass(frozen=True, slots=True)
class Sample:
    """One timestamped 3-D position of one tracker.

    Parameters
    ----------
    t : float
        Time in seconds on the source's clock (the device's own timestamp when
        it sends one, otherwise ``time.monotonic()`` taken at read time).
    position : tuple of 3 floats
        Position in metres.  ``nan`` components mean "no position" (an
        occluded marker); such samples are carried with ``Flag.MISSING``.
    tracker : str
        Tracker, station or marker id; ``"0"`` for single-tracker sources.
    flags : Flag
        Processing flags, ``Flag(0)`` for a plain input sample.

    Examples
    --------
    >>> s = Sample(0.5, (0.1, 0.2, 0.3), tracker="wand")
    >>> s.x, s.tracker
    (0.1, 'wand')
    """

    t: float
    position: tuple[float, float, float]
    tracker: str = "0"
    flags: Flag = field(default=Flag(0))

    @property
    def x(self) -> float:
        """East / x coordinate in metres."""
        return self.position[0]

    @property
    def y(self) -> float:
        """North / y coordinate in metres."""
        return self.position[1]

    @property
    def z(self) -> float:
        """Up / z coordinate in metres."""
        return self.position[2]

    @property
    def is_finite(self) -> bool:
        """True when the time and all three coordinates are finite numbers."""
        return math.isfinite(self.t) and all(math.isfinite(c) for c in self.position)


_new = object.__new__
_SET_T, _SET_POSITION, _SET_TRACKER, _SET_FLAGS = (
    Sample.__dict__[name].__set__ for name in ("t", "position", "tracker", "flags")
)


def new_sample(
    t: float, position: tuple[float, float, float], tracker: str, flags: Flag
) -> Sample:
    """``Sample(t, position, tracker, flags)`` at about half the cost, for per-sample loops.

    A frozen dataclass's ``__init__`` sets each field through
    ``object.__setattr__``; this sets the slots directly.  Neither converts
    or checks anything, and the result is the same frozen :class:`Sample`.
    """
    s = _new(Sample)
    _SET_T(s, t)
    _SET_POSITION(s, position)
    _SET_TRACKER(s, tracker)
    _SET_FLAGS(s, flags)
    return s
