"""The live pipeline: sources -> smoother -> sinks, with threads, bounded queues and accounting.

Layout::

    source 1 --reader thread--\\                          /--> queue --writer thread--> sink 1
    source 2 --reader thread--- > input queue -> smoother - --> queue --writer thread--> sink 2
                               /  (calling thread)        \\--> ...

* One reader thread per source, so a source is read as soon as it has data
  whatever the sinks do.
* One writer thread and one bounded queue per sink, so a slow or blocked
  sink never stalls the sources or the other sinks.
* Every queue is bounded and drops its **oldest** sample when full; each drop
  is counted (input drops in :attr:`RunStats.dropped`, per-sink drops in
  :attr:`SinkStats.dropped`).  End markers are never dropped, so a run ends
  when its sources end however hard another source floods the queue.
* Several sources never share a tracker id silently: the smoother keeps one
  track per id, so two devices both calling their tracker ``0`` would be
  smoothed as one jumping track.  :func:`run` refuses such sources (see its
  ``Raises``); each source's ``tracker=NAME`` option gives its ids a name.
* Setting ``stop`` (for example from SIGINT/SIGTERM via
  :func:`stop_on_signals`) ends reading; what was already read is smoothed
  (for at most ``drain_timeout`` seconds, the rest counted as dropped), the
  smoother's fixed-lag tail is flushed and written, and every sink is closed.

Accounting: ``received == emitted + sum(rejected) + sum(dropped) + pending``,
where ``received`` counts every record the sources saw (including the ones
they rejected), ``rejected`` is by reason (source reasons and the smoother's),
and ``pending`` is what the smoother still held at the end (0 after a
flush).  Each sink gets every emitted sample and accounts for it as
written, dropped (its queue was full), failed (by error) or skipped (taken
but not sent, by the sink's reason: see :class:`SinkStats`).  Latency is
measured from the moment a reader got the input sample that triggered an
output to the moment a sink's ``write`` returned, on the host's monotonic
clock.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from mlsstream.errors import ConfigError
from mlsstream.sample import FALLBACK_FLAGS, Sample
from mlsstream.sinks import abort_sinks
from mlsstream.smoother import describe_scales


class Smoother(Protocol):
    """What the pipeline needs from a smoother.

    ``update`` takes one sample and returns what became ready: ``None``, one
    :class:`Sample`, or a list of samples (a fixed-lag smoother may release
    several at once).  ``flush`` returns everything still held back.
    """

    def update(self, sample: Sample) -> Sample | Sequence[Sample] | None: ...

    def flush(self) -> Sequence[Sample]: ...


class PassThroughSmoother:
    """A smoother that smooths nothing: every sample comes straight out.

    For recording or forwarding raw data through the same pipeline
    (``mlsstream run --raw``).
    """

    def update(self, sample: Sample) -> Sample:
        """Return the sample unchanged."""
        return sample

    def flush(self) -> list[Sample]:
        """Nothing is held back."""
        return []


# --------------------------------------------------------------------------- queues


class DropOldestQueue:
    """A bounded FIFO that drops its oldest sample when full, and counts the drops.

    ``put`` never blocks; ``get_batch`` blocks up to ``timeout`` for at least
    one item and returns everything queued.  After :meth:`close`, ``put``
    refuses items (returns False and counts them in ``refused``).

    Control items (end markers, ``put(item, counted=False)``) are never
    dropped and take no room: the capacity bounds the samples only.  A
    reader's end marker evicted by another source's flood would leave the
    run waiting forever for that reader to finish.

    With ``block``, a full queue makes ``put`` wait for room instead (until it
    is closed): nothing is dropped, and the producer is slowed instead.
    """

    def __init__(self, capacity: int, *, block: bool = False) -> None:
        if capacity < 1:
            raise ValueError(f"queue capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.block = block
        # (is_control, item): the flag lets eviction skip control items
        self._items: deque[tuple[bool, Any]] = deque()
        self._samples = 0  # items that are not control items
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._room = threading.Condition(self._lock)  # a blocking put waits on it
        self.dropped = 0
        self.refused = 0
        self.closed = False
        self.high_water = 0

    def put(self, item: Any, *, counted: bool = True) -> bool:
        """Append ``item``; drop the oldest sample first if full.  False if closed.

        ``counted=False`` marks a control item (an end marker): it is never
        dropped, never makes room by dropping a sample, and its refusal is
        not counted.
        """
        with self._lock:
            while counted and self.block and self._samples >= self.capacity and not self.closed:
                self._room.wait()
            if self.closed:
                self.refused += counted
                return False
            if counted:
                if self._samples >= self.capacity:
                    self._drop_oldest_sample()
                self._samples += 1
            self._items.append((not counted, item))
            self.high_water = max(self.high_water, len(self._items))
            self._ready.notify()
        return True

    def _drop_oldest_sample(self) -> None:
        """Remove the oldest non-control item (the lock is held; at least one exists)."""
        if not self._items[0][0]:  # the usual case: no control item in front
            self._items.popleft()
        else:
            # control items are few (one end marker per reader): a short scan
            index = next(i for i, (control, _) in enumerate(self._items) if not control)
            del self._items[index]
        self._samples -= 1
        self.dropped += 1

    def get_batch(self, timeout: float | None = None) -> list[Any]:
        """Everything queued, waiting up to ``timeout`` s for the first item ([] on timeout)."""
        with self._lock:
            if not self._items and not self.closed:
                self._ready.wait(timeout)
            items = [item for _, item in self._items]
            self._items.clear()
            self._samples = 0
            self._room.notify_all()
            return items

    def close(self) -> None:
        """Refuse further items and wake waiting readers and writers."""
        with self._lock:
            self.closed = True
            self._ready.notify_all()
            self._room.notify_all()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


# --------------------------------------------------------------------------- statistics


class LatencyHistogram:
    """Latency counts in logarithmic bins (1 us to 1000 s, 1 % wide), for quantiles.

    Examples
    --------
    >>> h = LatencyHistogram()
    >>> for d in (0.001, 0.002, 0.003):
    ...     h.add(d)
    >>> round(h.quantile(0.5) * 1000, 1)
    2.0
    """

    LOW = 1e-6
    PER_DECADE = 230  # bins per factor of 10: about 1 % each
    DECADES = 9

    def __init__(self) -> None:
        self.counts = [0] * (self.PER_DECADE * self.DECADES + 1)
        self.count = 0
        self.total = 0.0
        self.maximum = 0.0

    def add(self, seconds: float) -> None:
        """Count one latency in seconds."""
        self.count += 1
        self.total += seconds
        self.maximum = max(self.maximum, seconds)
        if seconds <= self.LOW:
            index = 0
        else:
            index = min(int(math.log10(seconds / self.LOW) * self.PER_DECADE), len(self.counts) - 1)
        self.counts[index] += 1

    def merge(self, other: LatencyHistogram) -> None:
        """Add another histogram's counts to this one."""
        self.counts = [a + b for a, b in zip(self.counts, other.counts, strict=True)]
        self.count += other.count
        self.total += other.total
        self.maximum = max(self.maximum, other.maximum)

    def quantile(self, q: float) -> float:
        """The ``q`` quantile in seconds (bin centre, never above the largest latency
        seen); NaN when empty."""
        if not self.count:
            return math.nan
        rank = q * (self.count - 1)
        seen = 0
        for index, n in enumerate(self.counts):
            seen += n
            if seen > rank:
                return min(self.LOW * 10 ** ((index + 0.5) / self.PER_DECADE), self.maximum)
        return self.maximum


@dataclass
class SinkStats:
    """What happened to the samples handed to one sink."""

    name: str
    written: int = 0
    dropped: int = 0
    failed: Counter[str] = field(default_factory=Counter)
    #: Taken by the sink but not sent, by the sink's reason (its ``skipped`` counter).
    skipped: Counter[str] = field(default_factory=Counter)
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    #: ``close()`` returned: the sink finished (a csv file is in place).
    closed: bool = False
    #: ``close()`` raised: the sink did not finish (a csv file was not written).
    close_failed: bool = False
    #: What a failed ``flush()`` or ``close()`` said.
    close_error: str | None = None

    @property
    def handed(self) -> int:
        """Samples given to this sink's queue."""
        return (
            self.written + self.dropped + sum(self.failed.values()) + sum(self.skipped.values())
        )


#: Trackers whose chosen scales the summary lists (the rest are counted).
SHOWN = 8


@dataclass
class RunStats:
    """Final (or running) accounting of a pipeline run.

    ``received == emitted + sum(rejected.values()) + sum(dropped.values()) + pending``.
    """

    received: int = 0
    emitted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    dropped: Counter[str] = field(default_factory=Counter)
    pending: int = 0
    fallbacks: int = 0
    #: The scales the smoother chose, by tracker (StreamingSmoother.chosen_scales).
    chosen: dict[str, dict[str, float]] = field(default_factory=dict)
    sinks: list[SinkStats] = field(default_factory=list)
    seconds: float = 0.0
    stopped: bool = False

    @property
    def balanced(self) -> bool:
        """True when every received record is accounted for."""
        accounted = self.emitted + sum(self.rejected.values()) + sum(self.dropped.values())
        return self.received == accounted + self.pending

    @property
    def latency(self) -> LatencyHistogram:
        """Latencies of all sinks together."""
        merged = LatencyHistogram()
        for s in self.sinks:
            merged.merge(s.latency)
        return merged

    def close_failures(self) -> list[str]:
        """One line per sink that did not finish: its ``close()`` failed (``sink csv:out.csv:
        close: ...``), or its writer was still blocked when the run ended (its output may be
        incomplete, and what it still holds is not counted)."""
        return [
            f"sink {s.name}: {s.close_error}" if s.close_failed
            else f"sink {s.name}: not closed, its writer still blocked when the run ended"
            for s in self.sinks if s.close_failed or not s.closed
        ]

    @property
    def rate(self) -> float:
        """Emitted samples per second of run time."""
        return self.emitted / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        """A few lines of text for a person: counts by reason, rate, latency, sink drops."""

        def reasons(counter: Counter[str]) -> str:
            return ", ".join(f"{k} {v}" for k, v in sorted(counter.items())) or "none"

        lat = self.latency
        lines = [
            f"received {self.received} = emitted {self.emitted} + rejected "
            f"{sum(self.rejected.values())} + dropped {sum(self.dropped.values())}"
            + (f" + pending {self.pending}" if self.pending else "")
            + ("" if self.balanced else "  (UNBALANCED)"),
            f"  rejected by reason: {reasons(self.rejected)}",
            f"  dropped by reason: {reasons(self.dropped)}",
            f"  {self.rate:.1f} samples/s over {self.seconds:.2f} s; fallbacks {self.fallbacks}",
        ]
        trackers = sorted(self.chosen.items())
        lines += [f"  tracker {tid}: {describe_scales(rep)}" for tid, rep in trackers[:SHOWN]]
        if len(trackers) > SHOWN:
            lines.append(f"  ... and {len(trackers) - SHOWN} more trackers")
        if lat.count:
            lines.append(
                f"  latency median {lat.quantile(0.5) * 1e3:.3f} ms, p99 "
                f"{lat.quantile(0.99) * 1e3:.3f} ms, max {lat.maximum * 1e3:.3f} ms"
            )
        for s in self.sinks:
            extra = f", not sent: {reasons(s.skipped)}" if s.skipped else ""
            extra += f", failed {reasons(s.failed)}" if s.failed else ""
            extra += f", {s.close_error}" if s.close_error else ""
            extra += "" if s.closed or s.close_failed else ", NOT CLOSED (still blocked)"
            lines.append(f"  sink {s.name}: written {s.written}, dropped {s.dropped}{extra}")
        return "\n".join(lines)


# --------------------------------------------------------------------------- tracker ids


class TrackerClashError(ConfigError):
    """Two sources of one run give the same tracker id (they would be smoothed as one track).

    Attributes
    ----------
    tracker : str
        The shared id.
    sources : tuple of int
        The 1-based positions of the two sources.
    stats : RunStats or None
        The accounting of the run, when it had started (the clash showed up
        while reading); None when the clash was found before reading.
    """

    def __init__(self, tracker: str, first: tuple[int, Any], second: tuple[int, Any],
                 stats: RunStats | None = None) -> None:
        self.tracker = tracker
        self.sources = (first[0] + 1, second[0] + 1)
        self.stats = stats
        when = "" if stats is None else " (seen while reading: the run was stopped)"
        super().__init__(
            f"sources {_source_label(*first)} and {_source_label(*second)} both give tracker "
            f"{tracker!r}{when}; add tracker=NAME to one source URL (e.g. ?tracker=left) "
            f"so that they are not smoothed as one tracker"
        )


def _source_label(index: int, source: Any) -> str:
    name = getattr(source, "url", None) or getattr(source, "name", None)
    return f"{index + 1} ({name})" if name else str(index + 1)


def _close_quietly(objects: Iterable[Any]) -> None:
    """Call ``close()`` on each object that has one; an error there is not the run's."""
    for obj in objects:
        close = getattr(obj, "close", None)
        if close is not None:
            with contextlib.suppress(Exception):
                close()


def _declared_clash(
    sources: Sequence[Any], owner: dict[str, int], shared: Collection[str]
) -> tuple[str, int, int] | None:
    """Fill ``owner`` (id -> source index) from the ids sources declare; the first clash."""
    for index, source in enumerate(sources):
        declared = getattr(source, "tracker_ids", None)
        if not isinstance(declared, frozenset | set):  # not known before reading
            continue
        for tracker in sorted(declared):
            first = owner.setdefault(tracker, index)
            if first != index and tracker not in shared:
                return tracker, first, index
    return None


# --------------------------------------------------------------------------- threads


_DONE = object()


def _read(
    source: Iterable[Sample],
    index: int,
    inbox: DropOldestQueue,
    stop: threading.Event,
    clock: Callable[[], float],
    counts: list[int],
    errors: list[BaseException],
) -> None:
    """Reader thread: move samples from one source into the input queue."""
    try:
        for sample in source:
            counts[0] += 1
            inbox.put((sample, clock(), index))
            if stop.is_set():
                break
    except BaseException as err:  # noqa: BLE001 - re-raised by run() after the shutdown
        errors.append(err)
    finally:
        inbox.put(_DONE, counted=False)


def _newly_skipped(sink: Any, stats: SinkStats) -> int:
    """How many samples the sink skipped since the last call; copies its counts into ``stats``.

    A sink may take samples it does not send (an OSC sink's gaps and trackers
    beyond its slots) and count them, by reason, in a ``skipped`` Counter;
    those are not written, so the summary must not say they were.
    """
    skipped = getattr(sink, "skipped", None)
    if skipped is None:
        return 0
    before = sum(stats.skipped.values())
    stats.skipped = Counter(skipped)
    return sum(stats.skipped.values()) - before


def _write(sink: Any, queue: DropOldestQueue, stats: SinkStats, clock: Callable[[], float]) -> None:
    """Writer thread: move samples from one sink's queue into the sink, then close it."""
    write_many = getattr(sink, "write_many", None)
    flush = getattr(sink, "flush", None)
    try:
        while True:
            batch = queue.get_batch(0.2)
            done = bool(batch) and batch[-1] is _DONE
            if done:
                batch.pop()
            if write_many is not None and batch:
                try:
                    write_many([sample for sample, _ in batch])
                except Exception as err:  # noqa: BLE001 - a failing sink must not end the run
                    # the samples a sink says went out before the failure (``err.written``)
                    sent = getattr(err, "written", 0)
                    sent = sent if isinstance(sent, int) and 0 <= sent <= len(batch) else 0
                    stats.written += sent
                    if failed := len(batch) - _newly_skipped(sink, stats) - sent:
                        stats.failed[type(err).__name__] += failed
                else:
                    now = clock()
                    for _, arrived in batch:
                        stats.latency.add(now - arrived)
                    stats.written += len(batch) - _newly_skipped(sink, stats)
            else:
                for sample, arrived in batch:
                    try:
                        sink.write(sample)
                    except Exception as err:  # noqa: BLE001 - a failing sink must not end the run
                        if not _newly_skipped(sink, stats):
                            stats.failed[type(err).__name__] += 1
                        continue
                    if _newly_skipped(sink, stats):
                        continue  # taken but not sent: counted in stats.skipped
                    stats.latency.add(clock() - arrived)
                    stats.written += 1
            if flush is not None and (done or not len(queue)):
                try:
                    flush()
                except Exception as err:  # noqa: BLE001 - reported in SinkStats
                    stats.close_error = f"flush: {err}"
            if done or (queue.closed and not len(queue)):
                return
    finally:
        try:
            sink.close()
            stats.closed = True
        except Exception as err:  # noqa: BLE001 - reported in SinkStats
            stats.close_error = f"close: {type(err).__name__}: {err}"
            stats.close_failed = True


def _sink_queue_sizes(sink_queue_size: int | Sequence[int], sinks: Sequence[Any]) -> list[int]:
    """One queue capacity per sink, from one number for all or a sequence of them."""
    sizes = (
        [sink_queue_size] * len(sinks)
        if isinstance(sink_queue_size, int)
        else list(sink_queue_size)
    )
    if len(sizes) != len(sinks):
        raise ValueError(
            f"sink_queue_size needs one size per sink ({len(sinks)}), got {len(sizes)}"
        )
    return sizes


def _sink_name(sink: Any) -> str:
    return getattr(sink, "url", None) or type(sink).__name__


# --------------------------------------------------------------------------- run


def run(
    sources: Any,
    smoother: Smoother,
    sinks: Sequence[Any],
    *,
    stop: threading.Event | None = None,
    queue_size: int = 8192,
    sink_queue_size: int | Sequence[int] = 8192,
    status: Callable[[RunStats, float | None], object] | None = None,
    status_interval: float = 0.5,
    clock: Callable[[], float] = time.monotonic,
    close_timeout: float = 5.0,
    drain_timeout: float = 2.0,
    shared_trackers: Collection[str] = (),
    lossless: bool = False,
) -> RunStats:
    """Run sources through a smoother into sinks until the sources end or ``stop`` is set.

    Parameters
    ----------
    sources : Source or sequence of Source
        Iterables of :class:`~mlsstream.sample.Sample`; a ``stats``
        (:class:`~mlsstream.sources.SourceStats`) and ``close()`` are used when present.
    smoother : Smoother
        Anything with ``update(sample)`` (returning None, a Sample or a list)
        and ``flush()``; called from the calling thread only.  ``smoother.stats.rejected``
        (a mapping reason -> count), when present, is folded into the accounting, and
        ``smoother.pending`` (the samples it holds back), when present, is counted as
        pending: :attr:`RunStats.balanced` then checks the smoother's outputs too.
    sinks : sequence of Sink
        Each gets its own queue and writer thread; each is closed at the end.
        When the run fails before reading (a bad argument, clashing ids) they
        are aborted instead (:func:`~mlsstream.sinks.abort_sinks`).
    stop : threading.Event, optional
        Set it to end the run cleanly (what was read is still smoothed and written).
    queue_size, sink_queue_size : int
        Capacities of the input queue and of each sink's queue (one number for
        all sinks, or one per sink), in samples; when full, the oldest entry
        is dropped and counted.
    status : callable(RunStats, progress), optional
        Called every ``status_interval`` s, and once at the end, with the
        running statistics and the replay progress (0..1, or None when no
        source knows its length).
    clock : callable
        Monotonic clock in seconds, used for latencies and the run time.
    close_timeout : float
        Seconds to wait for each reader and writer thread at shutdown.
    drain_timeout : float
        After ``stop``, seconds to go on smoothing the samples already queued;
        what is left then is dropped and counted (``unprocessed_at_stop``).
        Samples already smoothed are always written.  When the sources end
        by themselves, everything queued is smoothed.
    shared_trackers : collection of str
        Tracker ids that several sources may feed into one track, on purpose
        (default none: see Raises).
    lossless : bool
        Full queues make the readers (and the smoothing loop) wait instead of
        dropping samples: for recording, where a sample lost is worse than a
        slowed reader.  A live device read too slowly then loses bytes in the
        operating system's buffer instead, uncounted; the default drops and counts.

    Returns
    -------
    RunStats
        The final accounting.  A source that failed (for example a device
        that disappeared) has its error re-raised after the clean shutdown,
        with the accounting as its ``run_stats`` attribute; so has a smoother
        that raised (every sink is still closed).

    Raises
    ------
    TrackerClashError
        Two sources give the same tracker id (not in ``shared_trackers``).
        Samples of different sources are never merged into one track, and
        ids are never renamed behind the user's back (sinks address trackers
        by id: CSV ids, OSC slots, LSL stream names).  Instead:

        * When the sources declare their ids up front (a ``tracker_ids``
          attribute, as replayed recordings have), the clash is found before
          anything is read: the sources are closed, the sinks aborted (a csv
          sink leaves an existing file as it was) and nothing is lost.
        * Otherwise an id belongs to the first source that yields it; the
          first sample of that id from another source stops the run as
          ``stop`` does (what was read is smoothed and written, every sink is
          closed) and the error is raised afterwards with the accounting in
          its ``stats``.  That source's samples of the id are counted as
          rejected, ``tracker_collision``; its other ids and the other
          sources' samples are smoothed as usual.
    """
    if hasattr(sources, "__iter__") and not isinstance(sources, (list, tuple)):
        sources = [sources]
    sources = list(sources)
    stop = stop if stop is not None else threading.Event()
    stats = RunStats()
    started = clock()
    counts = [[0] for _ in sources]
    errors: list[BaseException] = []
    shared = frozenset(shared_trackers)
    owner: dict[str, int] = {}  # tracker id -> index of the source that gives it
    try:
        inbox = DropOldestQueue(queue_size, block=lossless)
        sink_queues = [
            DropOldestQueue(size, block=lossless)
            for size in _sink_queue_sizes(sink_queue_size, sinks)
        ]
        declared = _declared_clash(sources, owner, shared)
        if declared is not None:
            tracker, first, second = declared
            raise TrackerClashError(tracker, (first, sources[first]), (second, sources[second]))
    except BaseException:
        # Nothing was read: abort, not close, so a csv sink leaves an existing file as it was
        _close_quietly(sources)
        abort_sinks(sinks)
        raise
    check_ids = len(sources) > 1
    clash: tuple[str, int, int] | None = None
    collisions = 0
    stats.sinks = [SinkStats(_sink_name(s)) for s in sinks]
    writers = [
        threading.Thread(
            target=_write, args=(sink, q, st, clock), name=f"sink-{st.name}", daemon=True
        )
        for sink, q, st in zip(sinks, sink_queues, stats.sinks, strict=True)
    ]
    readers = [
        threading.Thread(
            target=_read,
            args=(src, i, inbox, stop, clock, n, errors),
            name=f"source-{i}",
            daemon=True,
        )
        for i, (src, n) in enumerate(zip(sources, counts, strict=True))
    ]
    smoothed_out = 0

    def emit(sample: Sample, arrived: float) -> None:
        nonlocal smoothed_out
        smoothed_out += 1
        if sample.flags & FALLBACK_FLAGS:
            stats.fallbacks += 1
        item = (sample, arrived)
        for q in sink_queues:
            q.put(item)

    unprocessed = 0
    smoothed_in = 0  # samples handed to smoother.update

    def process(batch: list[Any], deadline: float = math.inf) -> int:
        nonlocal unprocessed, clash, collisions, smoothed_in
        finished = 0
        for item in batch:
            if item is _DONE:
                finished += 1
                continue
            if deadline < math.inf and clock() > deadline:
                unprocessed += 1
                continue
            sample, arrived, index = item
            if check_ids:
                first = owner.setdefault(sample.tracker, index)
                if first != index and sample.tracker not in shared:
                    collisions += 1
                    if clash is None:
                        clash = (sample.tracker, first, index)
                        stop.set()
                    continue
            smoothed_in += 1
            out = smoother.update(sample)
            if out is None:
                continue
            if isinstance(out, Sample):
                emit(out, arrived)
            else:
                for ready in out:
                    emit(ready, arrived)
        return finished

    def refresh() -> None:
        source_rejected: Counter[str] = Counter()
        for src in sources:
            src_stats = getattr(src, "stats", None)
            if src_stats is not None:
                source_rejected.update(getattr(src_stats, "rejected", {}))
        smoother_rejected: Counter[str] = Counter(
            getattr(getattr(smoother, "stats", None), "rejected", None) or {}
        )
        yielded = sum(n[0] for n in counts)
        stats.received = yielded + sum(source_rejected.values())
        stats.rejected = source_rejected + smoother_rejected
        if collisions:
            stats.rejected["tracker_collision"] += collisions
        stats.dropped = Counter(
            {
                k: v
                for k, v in (
                    ("input_queue_full", inbox.dropped),
                    ("after_stop", inbox.refused),
                    ("unprocessed_at_stop", unprocessed),
                )
                if v
            }
        )
        stats.emitted = smoothed_out
        chosen = getattr(smoother, "chosen_scales", None)
        if callable(chosen):
            stats.chosen = chosen()
        # queued (not yet smoothed) samples count as pending too
        queued = yielded - inbox.dropped - inbox.refused - unprocessed - collisions - smoothed_in
        held = getattr(smoother, "pending", None)
        if not isinstance(held, int):  # a smoother that does not say: what it kept, inferred
            held = smoothed_in - smoothed_out - sum(smoother_rejected.values())
        stats.pending = queued + held
        stats.seconds = clock() - started
        for q, st in zip(sink_queues, stats.sinks, strict=True):
            st.dropped = q.dropped

    def progress() -> float | None:
        known = [
            (src.position, len(src))
            for src in sources
            if hasattr(src, "position") and hasattr(src, "__len__")
        ]
        if not known or len(known) != len(sources):
            return None
        total = sum(n for _, n in known)
        return sum(p for p, _ in known) / total if total else 1.0

    for w in writers:
        w.start()
    for r in readers:
        r.start()
    try:
        running = len(readers)
        next_status = started + status_interval
        while running and not stop.is_set():
            running -= process(inbox.get_batch(0.1))
            if status is not None and clock() >= next_status:
                refresh()
                status(stats, progress())
                next_status = clock() + status_interval
    finally:
        stats.stopped = stop.is_set()
        stop.set()
        _close_quietly(sources)
        # After a stop, smooth what is queued for at most drain_timeout seconds (a
        # backlog behind a slow smoother could take minutes); the rest is counted.
        deadline = clock() + drain_timeout if stats.stopped else math.inf
        try:
            for r in readers:
                # take from the queue while waiting: a reader blocked on a full one (lossless)
                # waited out close_timeout, then lost the sample it held (after_stop)
                give_up = time.monotonic() + close_timeout
                while r.is_alive() and (left := give_up - time.monotonic()) > 0:
                    process(inbox.get_batch(min(left, 0.05)), deadline)
            inbox.close()
            while len(inbox):
                process(inbox.get_batch(0), deadline)
            for out in smoother.flush():
                emit(out, clock())
        finally:  # even when the smoother raised: every sink is finished, no temp file is left
            inbox.close()
            for q in sink_queues:
                q.put(_DONE, counted=False)
                q.close()
            for w in writers:
                w.join(close_timeout)
            refresh()
            if status is not None:
                status(stats, progress())  # the final state, at least once
    if errors:  # a source failed: what the run did until then goes with its error
        with contextlib.suppress(AttributeError):  # (an exception type with __slots__)
            errors[0].run_stats = stats
        raise errors[0]
    if clash is not None:
        tracker, first, second = clash
        raise TrackerClashError(
            tracker, (first, sources[first]), (second, sources[second]), stats
        )
    return stats


# --------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def stop_on_signals(
    stop: threading.Event, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)
) -> Iterator[list[int]]:
    """Set ``stop`` on SIGINT/SIGTERM while the block runs; yields the signals received.

    Only the main thread can install handlers; elsewhere this does nothing.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum: int, _frame: object) -> None:
        received.append(signum)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield received
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


@contextlib.contextmanager
def stop_after(stop: threading.Event, seconds: float | None) -> Iterator[None]:
    """Set ``stop`` once ``seconds`` have passed while the block runs (None: never).

    Parameters
    ----------
    stop : threading.Event
        The event :func:`run` watches.
    seconds : float or None
        Wall-clock seconds (a ``--duration`` option); the timer is cancelled when the
        block ends first.
    """
    if seconds is None:
        yield
        return
    timer = threading.Timer(seconds, stop.set)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def progress_bar(fraction: float, width: int = 24) -> str:
    """A text progress bar such as ``[#########.......]  56%``.

    Examples
    --------
    >>> progress_bar(0.5, 10)
    '[#####.....]  50%'
    """
    fraction = min(max(fraction, 0.0), 1.0)
    filled = round(fraction * width)
    return f"[{'#' * filled}{'.' * (width - filled)}] {fraction * 100:3.0f}%"


def status_line(stats: RunStats, progress: float | None) -> str:
    """One status line: rate, latency median, input and sink drops, and a bar when known."""
    lat = stats.latency
    latency = f"{lat.quantile(0.5) * 1e3:.2f} ms" if lat.count else "-"
    sink_drops = sum(s.dropped for s in stats.sinks)
    text = (
        f"{stats.rate:8.1f} samples/s  latency {latency}  dropped "
        f"{sum(stats.dropped.values())} in, {sink_drops} out  rejected "
        f"{sum(stats.rejected.values())}"
    )
    if progress is not None:
        text = f"{progress_bar(progress)}  {text}"
    return text
