"""Replay a recording as a live source, at its recorded pacing.

URL format
    ``replay:PATH?speed=1&format=csv&loop=1&tracker=NAME``

    ``PATH``   a recording (``.csv``, ``.tum``/``.txt``, ``.c3d``; see
               :mod:`adapters.recordings`).
    ``speed``  playback speed factor (default 1: the recorded pacing);
               ``0`` or ``max`` replays as fast as possible.
    ``format`` force the recording format instead of guessing it from the ending.
    ``loop``   replay this many times in total (default 1); later passes are
               shifted in time by whole recording durations, so timestamps
               keep increasing.
    ``tracker`` the tracker id of a recording that names none (CSV without
               an id column, TUM, CAN log, ``csv``/``nmea`` serial capture),
               else the prefix of its ids, ``NAME:ID`` (CSV id column, C3D
               markers, ``polhemus``/``mavlink`` captures); 1 to 32 letters,
               digits or ``_.:-``.  Give each recording its own when several
               are replayed in one run: :func:`mlsstream.pipeline.run` refuses
               two sources with the same tracker id.
    others     go to the format's reader: ``protocol`` and the protocol's
               options for serial captures (``replay:walk.mlscap?protocol=nmea``),
               ``map``/``dbc``/``raw``... for CAN logs
               (``replay:drive.log?map=map.toml``), ``position_columns`` (comma
               separated), ``time_column``, ``id_column`` for CSV.

Wire format
    None: samples keep their recorded timestamps (the source clock).

Required extra
    None for CSV and TUM; ``c3d`` (ezc3d) for C3D files; ``serial`` for serial
    captures; ``can`` for CAN logs.

Pacing (:func:`paced`) uses absolute deadlines: sample ``i`` is released at
``start + (t_i - t_0) / speed`` on the host's monotonic clock, so sleep
overshoot never accumulates.  The clock and sleep are injectable for tests.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TypeVar
from urllib.parse import parse_qsl

from adapters.recordings import iter_recording, reader_options
from mlsstream.errors import ConfigError
from mlsstream.sample import Sample
from mlsstream.sources import SourceStats, check_tracker_name, parse_options

T = TypeVar("T")


def parse_speed(value: str | float) -> float:
    """Turn a ``speed`` option into a factor; ``0``/``max`` become ``math.inf``.

    Examples
    --------
    >>> parse_speed("2"), parse_speed("max"), parse_speed(0)
    (2.0, inf, inf)
    """
    if isinstance(value, str) and value.strip().lower() in ("max", "inf"):
        return math.inf
    try:
        speed = float(value)
    except ValueError:
        raise ConfigError(f"replay speed must be a positive number, 0 or max, got {value!r}") from None
    if speed == 0:
        return math.inf
    if not speed > 0:
        raise ConfigError(f"replay speed must be a positive number, 0 or max, got {value!r}")
    return speed


#: The longest wait for one item (seconds): a recorded pause longer than a day, or a time
#: stamped far ahead that the next item's does not vouch for, is not slept through.
MAX_WAIT = 86400.0


def _sample_time(sample: Sample) -> float:
    return sample.t


def paced(
    items: Iterable[T],
    speed: float = 1.0,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], object] = time.sleep,
    max_gap: float | None = None,
    time_of: Callable[[T], float] = _sample_time,  # type: ignore[assignment]
) -> Iterator[T]:
    """Yield recorded ``items`` no earlier than their recorded offsets divided by ``speed``.

    The one pacer of recordings, samples and CAN frames alike.  Item ``i`` waits for
    ``start + (p_i - p_0 - shift) / speed`` on the monotonic clock (absolute deadlines:
    sleep overshoot never accumulates), where its pacing time ``p_i`` is the earlier of
    its time and the next item's, and never earlier than ``p_(i-1)``.  So a step back in
    time is released at once, and one time stamped far ahead of both neighbours (a
    corrupt stamp) is released with the next item instead of stalling the replay; a
    non-finite time is not waited for.  Items are read one ahead: for recordings, not
    for live streams.

    Parameters
    ----------
    items : iterable
        In replay order.
    speed : float
        Playback factor (> 0); ``math.inf`` releases everything at once.
    clock, sleep
        Monotonic clock in seconds and a sleep function (injectable for tests).
    max_gap : float, optional
        Seconds: a longer recorded pause is shortened to it (``shift`` above).  A wait
        is at most :data:`MAX_WAIT` in any case.
    time_of : callable
        An item's recorded time in seconds (default: a :class:`Sample`'s ``t``).

    Examples
    --------
    >>> now = [0.0]
    >>> waits = []
    >>> def fake_sleep(d): waits.append(d); now[0] += d
    >>> rows = [Sample(t, (0.0, 0.0, 0.0)) for t in (10.0, 10.5, 11.0)]
    >>> [s.t for s in paced(rows, 2.0, clock=lambda: now[0], sleep=fake_sleep)]
    [10.0, 10.5, 11.0]
    >>> waits
    [0.25, 0.25]
    """
    if speed == math.inf:
        yield from items
        return
    start = first = previous = -math.inf
    shift = 0.0  # recorded time removed by max_gap
    rest = iter(items)
    item = next(rest, _END)
    while item is not _END:
        ahead = next(rest, _END)
        times = [time_of(item)] if ahead is _END else [time_of(item), time_of(ahead)]
        finite = [x for x in times if math.isfinite(x)]
        if finite:
            pace = max(previous, min(finite))
            if start == -math.inf:
                start, first = clock(), pace
            elif max_gap is not None and pace - previous > max_gap:
                shift += pace - previous - max_gap
            previous = pace
            delay = start + (pace - first - shift) / speed - clock()
            if delay > 0:
                sleep(min(delay, MAX_WAIT))
        yield item  # type: ignore[misc]
        item = ahead


_END = object()


def loop_shift(times: Sequence[float], keys: Sequence[object]) -> float:
    """Seconds by which each later pass of a looped replay is shifted: the recording's span
    plus one interval of the most frequent key (a tracker, a CAN frame id), so that the
    next pass starts one interval after the end; 1 s for a recording of one instant.

    One interval of a key, not of all items interleaved: two trackers gave a join of half
    their interval.

    Examples
    --------
    >>> loop_shift([0.0, 0.0, 0.5, 1.0, 1.0], ["a", "b", "a", "a", "b"])
    1.5
    """
    span = max(times) - min(times)
    per_key = max(Counter(keys).values())
    return span + (span / max(per_key - 1, 1) if span > 0 else 1.0)


class RecordingSource:
    """A recording served as a live source (iterable of samples, ``stats``, ``close()``).

    The whole recording is read when the source is built, so a missing or
    unusable file fails at once; rejected rows are already counted in
    ``stats``.

    Parameters
    ----------
    recording : path-like or sequence of Sample
        A recording file or samples already in memory.
    speed : float
        Playback factor, ``math.inf`` for as fast as possible.
    loop : int
        Number of passes (``>= 1``).
    format : str, optional
        Forced recording format (``csv``, ``tum``, ``c3d``).
    clock, sleep : optional
        Injectable monotonic clock and sleep.  The default sleep returns early
        when :meth:`close` is called.
    options : dict, optional
        Options for the format's reader (see :func:`adapters.recordings.iter_recording`).
    """

    def __init__(
        self,
        recording: str | os.PathLike[str] | Sequence[Sample],
        *,
        speed: float = 1.0,
        loop: int = 1,
        format: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], object] | None = None,
        options: dict[str, object] | None = None,
    ) -> None:
        if not speed > 0:
            raise ConfigError(f"replay speed must be positive (math.inf for max), got {speed}")
        if loop < 1:
            raise ConfigError(f"replay loop must be at least 1, got {loop}")
        self.stats = SourceStats()
        if isinstance(recording, (str, os.PathLike)):
            self.name = os.fspath(recording)
            self.samples = list(iter_recording(recording, format=format, stats=self.stats,
                                               **(options or {})))
        else:
            self.name = "<samples>"
            self.samples = list(recording)
            for _ in self.samples:
                self.stats.accept()
        #: The tracker ids this source yields (known before it is read).
        self.tracker_ids = frozenset(s.tracker for s in self.samples)
        self.speed = speed
        self.loop = loop
        self.clock = clock
        self._closed = threading.Event()
        self.sleep = sleep if sleep is not None else self._closed.wait
        #: Samples yielded so far (for progress displays).
        self.position = 0

    def __len__(self) -> int:
        """Number of samples one full replay yields."""
        return len(self.samples) * self.loop

    @property
    def progress(self) -> float:
        """Fraction of the replay done, 0 to 1."""
        return self.position / len(self) if len(self) else 1.0

    def _passes(self) -> Iterator[Sample]:
        if not self.samples:
            return
        step = loop_shift([s.t for s in self.samples], [s.tracker for s in self.samples])
        for k in range(self.loop):
            shift = k * step
            for s in self.samples:
                yield s if k == 0 else Sample(s.t + shift, s.position, s.tracker, s.flags)

    def __iter__(self) -> Iterator[Sample]:
        first_pass = len(self.samples)
        for sample in paced(self._passes(), self.speed, clock=self.clock, sleep=self.sleep):
            if self._closed.is_set():
                return
            self.position += 1
            if self.position > first_pass:
                self.stats.accept()  # later passes count as freshly received records
            yield sample

    def close(self) -> None:
        """Stop the replay (wakes the default sleep)."""
        self._closed.set()


def open_url(spec: str) -> RecordingSource:
    """Open ``replay:PATH?speed=1&format=csv&loop=1&tracker=NAME`` (``spec``: after ``replay:``)."""
    path, _, query = spec.partition("?")
    ours = {"speed": str, "format": str, "loop": int}
    extra = [key for key, _ in parse_qsl(query, keep_blank_values=True) if key not in ours]
    _, options = parse_options(spec, ours | dict.fromkeys(extra, str), what="replay source")
    if not path:
        raise ConfigError("replay source needs a path: replay:PATH?speed=1")
    known = reader_options(path, options.get("format"))
    unknown = [key for key in extra if known is not None and key not in known]
    if unknown:
        names = ", ".join([*ours, *(known or ())])
        raise ConfigError(f"replay source option {unknown[0]!r} is unknown (known: {names})")
    if "tracker" in options:
        check_tracker_name(options["tracker"], what="replay source option tracker")
    return RecordingSource(
        path,
        speed=parse_speed(options.pop("speed", "1")),
        loop=options.pop("loop", 1),
        format=options.pop("format", None),
        options=options,
    )
