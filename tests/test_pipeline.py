"""pipeline.run: plumbing, bounded queues, accounting, stop and failures.

These tests use small stand-in smoothers defined here (a pass-through and a
fixed-lag delay line with the same ``update``/``flush``/``stats`` interface as
``mlsstream.smoother.StreamingSmoother``): they test the plumbing, not the
numerics.  The end-to-end tests with the real smoother are in test_run*.py
and test_emulate*.py.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np
import pytest

from adapters.recordings import read_recording
from adapters.replay import RecordingSource
from mlsstream.errors import SourceError
from mlsstream.pipeline import (
    DropOldestQueue,
    LatencyHistogram,
    TrackerClashError,
    run,
    status_line,
    stop_after,
)
from mlsstream.sample import Flag, Sample
from mlsstream.sinks import CallbackSink, CsvFileSink
from mlsstream.sources import SourceStats, open_source

ROOT = Path(__file__).resolve().parents[1]
HELIX = ROOT / "recordings" / "demo_helix.csv"
REACH = ROOT / "recordings" / "reach_hold.csv"


class PassThrough:
    """Stand-in smoother: returns every finite sample, rejects the rest (counted)."""

    def __init__(self) -> None:
        self.stats = type("Stats", (), {})()
        self.stats.rejected = Counter()

    def update(self, sample: Sample) -> Sample | None:
        if not sample.is_finite and not sample.flags & Flag.MISSING:
            self.stats.rejected["not_finite"] += 1
            return None
        return sample

    def flush(self) -> list[Sample]:
        return []


class DelayLine:
    """Stand-in fixed-lag smoother: emits each tracker's samples ``lag`` samples late."""

    def __init__(self, lag: int) -> None:
        self.lag = lag
        self.held: dict[str, deque[Sample]] = {}

    def update(self, sample: Sample) -> Sample | None:
        held = self.held.setdefault(sample.tracker, deque())
        held.append(sample)
        return held.popleft() if len(held) > self.lag else None

    def flush(self) -> list[Sample]:
        out = [s for held in self.held.values() for s in held]
        self.held.clear()
        return out


def _samples(n: int, trackers=("0",)) -> list[Sample]:
    return [Sample(i * 0.001, (i * 1e-3, 0.0, 1.0), tr) for i in range(n) for tr in trackers]


def test_every_sample_reaches_every_sink_in_order():
    source = RecordingSource(ROOT / "recordings" / "two_hands.csv", speed=float("inf"))
    a, b = [], []
    stats = run(source, DelayLine(5), [CallbackSink(a.append), CallbackSink(b.append)])
    expected = source.samples
    assert len(a) == len(expected) == 1440
    # per tracker, the order is kept; across trackers the delay line interleaves
    for tracker in ("left", "right"):
        assert [s for s in a if s.tracker == tracker] == [s for s in expected if s.tracker == tracker]
    assert a == b
    assert stats.received == stats.emitted == 1440
    assert stats.balanced
    assert stats.pending == 0
    assert [s.written for s in stats.sinks] == [1440, 1440]
    assert stats.latency.count == 2 * 1440


def test_rejections_of_source_and_smoother_are_accounted(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("t,x,y,z\n0,1,2,3\n0.1,1,2\n0.2,1,x,3\n0.3,1,2,3\n0.3,1,2,3\n")
    got = []
    stats = run(RecordingSource(path, speed=float("inf")), PassThrough(), [CallbackSink(got.append)])
    assert len(got) == stats.emitted == 2
    assert stats.rejected == {"field_count": 1, "not_a_number": 1, "time_not_increasing": 1}
    assert stats.received == 5
    assert stats.balanced


class Smoother:
    """Rejects every third sample into stats.rejected, like the real smoother's reasons."""

    def __init__(self):
        self.n = 0
        self.stats = type("S", (), {"rejected": Counter()})()

    def update(self, s):
        self.n += 1
        if self.n % 3 == 0:
            self.stats.rejected["outlier"] += 1
            return None
        return s

    def flush(self):
        return []


def test_outputs_flagged_with_a_fallback_are_counted():
    samples = _samples(50)
    for i, flag in ((3, Flag.FALLBACK_DEGREE), (4, Flag.FALLBACK_MEAN | Flag.SEGMENT_START),
                    (20, Flag.FALLBACK_RAW), (30, Flag.CORNER)):
        samples[i] = Sample(samples[i].t, samples[i].position, "0", flag)
    stats = run(iter(samples), PassThrough(), [CallbackSink(lambda s: None)])
    assert stats.fallbacks == 3
    assert "fallbacks 3" in stats.summary()


def test_smoother_rejections_balance():
    stats = run(iter(_samples(300)), Smoother(), [CallbackSink(lambda s: None)])
    assert stats.rejected == {"outlier": 100}
    assert stats.emitted == 200
    assert stats.balanced


def test_a_smoother_that_loses_samples_unbalances_the_run():
    """``balanced`` checks the smoother: one that says it holds nothing back but lost every
    tenth sample (no output, no rejection) is reported UNBALANCED, not as pending 10."""

    class Loses(Smoother):
        pending = 0

        def update(self, s):
            self.n += 1
            return None if self.n % 10 == 0 else s

    stats = run(iter(_samples(100)), Loses(), [CallbackSink(lambda s: None)])
    assert (stats.received, stats.emitted, stats.pending) == (100, 90, 0)
    assert not stats.balanced
    assert "(UNBALANCED)" in stats.summary()


def test_a_fixed_lag_streaming_smoother_balances_at_every_status_and_at_the_end():
    from mlsstream.smoother import StreamingSmoother

    seen = []
    samples = [
        Sample(i / 120, (0.1 * np.cos(i / 50), 0.1 * np.sin(i / 50), 0.0)) for i in range(600)
    ]
    samples[100] = Sample(samples[99].t, (0.0, 0.0, 0.0))  # its time again: rejected
    sm = StreamingSmoother(mode="fixed-lag", lag=0.05, time_scale=0.03)
    stats = run(
        RecordingSource(samples, speed=float("inf")),
        sm,
        [CallbackSink(lambda s: None)],
        status=lambda st, _progress: seen.append((st.balanced, st.pending)),
        status_interval=0.0,
    )
    assert seen
    assert all(balanced for balanced, _ in seen)
    assert any(pending > 0 for _, pending in seen[:-1])  # the lag held samples back
    assert (stats.emitted, dict(stats.rejected), stats.pending) == (
        599, {"non_increasing_time": 1}, 0
    )
    assert stats.balanced


def test_blocked_sink_does_not_stall_the_source_and_its_drops_are_counted():
    release = threading.Event()
    fast, slow = [], []

    def blocked(sample):
        release.wait(30)
        slow.append(sample)

    n = 5000
    source = RecordingSource(_samples(n), speed=float("inf"))
    stats = run(source, PassThrough(), [CallbackSink(fast.append), CallbackSink(blocked)],
                sink_queue_size=[2 * n, 100], close_timeout=0.5)
    assert source.position == n  # the source was read to the end
    assert len(fast) == n        # and the healthy sink got everything
    blocked_stats = stats.sinks[1]
    assert blocked_stats.dropped >= n - 2 * 100  # queue + the batch the writer holds
    assert not blocked_stats.closed
    assert "dropped" in stats.summary()
    assert "NOT CLOSED" in stats.summary()
    expected = f"sink {blocked_stats.name}: not closed, its writer still blocked when the run ended"
    assert stats.close_failures() == [expected]  # so run exits 1
    release.set()
    for thread in threading.enumerate():
        if thread.name.startswith("sink-"):
            thread.join(30)
    assert blocked_stats.closed
    assert blocked_stats.written + blocked_stats.dropped == n
    assert len(slow) == blocked_stats.written


def test_samples_a_sink_skips_are_counted_by_its_reason_not_as_written():
    """A sink with ``write`` only (no ``write_many``) that does not send gaps."""

    class SkipsGaps:
        def __init__(self) -> None:
            self.sent: list[Sample] = []
            self.skipped: Counter[str] = Counter()

        def write(self, sample: Sample) -> None:
            if sample.is_finite:
                self.sent.append(sample)
            else:
                self.skipped["gap"] += 1

        def close(self) -> None:
            pass

    samples = _samples(100)
    for i in (10, 11, 50):
        samples[i] = Sample(samples[i].t, (float("nan"),) * 3, "0", Flag.MISSING)
    sink = SkipsGaps()
    stats = run(RecordingSource(samples, speed=float("inf")), PassThrough(), [sink])
    result = stats.sinks[0]
    assert (result.written, result.skipped) == (97, {"gap": 3})
    assert result.written == len(sink.sent)
    assert result.handed == stats.emitted == 100
    assert result.latency.count == 97
    assert "written 97, dropped 0, not sent: gap 3" in stats.summary()


@pytest.mark.parametrize("many", [False, True])
def test_a_sample_a_sink_counts_as_skipped_then_raises_on_is_not_also_failed(many):
    """A sink that counts a gap as not sent and raises for it: the sample is skipped (by the
    sink's reason), not failed as well, with ``write`` and with ``write_many`` alike."""

    class Refuses:
        def __init__(self) -> None:
            self.skipped: Counter[str] = Counter()

        def write(self, sample: Sample) -> None:
            if not sample.is_finite:
                self.skipped["gap"] += 1
                raise ValueError("no position to send")
            if sample.x > 0.09:
                raise OSError("link down")

        def close(self) -> None:
            pass

    class RefusesMany(Refuses):
        def write_many(self, samples: list[Sample]) -> None:
            errors = []
            for sample in samples:
                try:
                    self.write(sample)
                except (ValueError, OSError) as err:
                    errors.append(err)
            if errors:
                raise errors[0]

    samples = _samples(100)
    for i in (10, 11, 50, 95):
        samples[i] = Sample(samples[i].t, (float("nan"),) * 3, "0", Flag.MISSING)
    sink = RefusesMany() if many else Refuses()
    stats = run(RecordingSource(samples, speed=float("inf")), PassThrough(), [sink])
    result = stats.sinks[0]
    assert result.skipped == {"gap": 4}
    assert result.handed == stats.emitted == 100
    if many:  # a batch that raised is failed whole, less what the sink skipped in it
        assert sum(result.failed.values()) == 100 - 4 - result.written
    else:
        assert (result.written, dict(result.failed)) == (88, {"OSError": 8})


def test_a_sink_is_flushed_whenever_its_queue_runs_empty_not_only_at_the_end():
    """A csv sink's promise: a crash loses at most the rows after the last flush.  The
    writer flushes when it has emptied its queue, so a source that pauses is flushed
    while the run goes on."""
    flushed = threading.Event()
    waited = []

    class Flushes:
        def __init__(self) -> None:
            self.got: list[Sample] = []
            self.flushed_at: list[int] = []

        def write(self, sample: Sample) -> None:
            self.got.append(sample)

        def flush(self) -> None:
            self.flushed_at.append(len(self.got))
            if self.got:
                flushed.set()

        def close(self) -> None:
            pass

    def pausing():
        samples = _samples(20)
        yield from samples[:10]
        waited.append(flushed.wait(10))  # a live source with nothing to say for a while
        yield from samples[10:]

    sink = Flushes()
    stats = run(pausing(), PassThrough(), [sink])
    assert waited == [True]
    assert 0 < sink.flushed_at[0] < 20
    assert sink.flushed_at[-1] == 20 == stats.sinks[0].written


def test_a_sink_that_fails_to_close_is_reported_as_such_not_as_blocked(tmp_path):
    """A csv file whose rename fails: a close error, no temp file, not "still blocked"."""
    path = tmp_path / "out.csv"
    sink = CsvFileSink(path)
    sink.url = f"csv:{path}"
    path.mkdir()  # taken meanwhile: the rename at the end fails
    stats = run(open_source(f"replay:{HELIX}?speed=0"), PassThrough(), [sink])
    result = stats.sinks[0]
    assert (result.closed, result.close_failed) == (False, True)
    assert result.close_error.startswith("close: IsADirectoryError")
    assert stats.close_failures() == [f"sink csv:{path}: {result.close_error}"]
    summary = stats.summary()
    assert "close: IsADirectoryError" in summary
    assert "NOT CLOSED" not in summary
    assert list(tmp_path.iterdir()) == [path]  # no temp file left beside it


def test_slow_smoother_overflows_the_input_queue_drop_oldest_counted():
    gate = threading.Event()

    class Slow(PassThrough):
        def update(self, sample):
            gate.wait(30)
            return sample

    n = 2000
    source = RecordingSource(_samples(n), speed=float("inf"))
    got = []
    done = threading.Event()

    def reader_finished_then_open_gate():
        # wait until the source has been read to the end, then let the smoother go
        while source.position < n and not done.is_set():
            done.wait(0.01)
        gate.set()

    helper = threading.Thread(target=reader_finished_then_open_gate)
    helper.start()
    stats = run(source, Slow(), [CallbackSink(got.append)], queue_size=50)
    done.set()
    helper.join()
    # at most one queue-full batch is taken by the smoother before the gate opens, one stays queued
    assert stats.dropped["input_queue_full"] >= n - 2 * 50
    assert stats.emitted == len(got)
    assert stats.balanced
    # drop-oldest: the newest samples survive
    assert got[-1] == source.samples[-1]


def test_stop_event_ends_an_endless_source_cleanly_and_flushes_the_tail():
    stop = threading.Event()
    closed = []

    def endless():
        i = 0
        while True:
            yield Sample(i * 0.01, (0.0, 0.0, float(i)))
            i += 1

    got = []

    def write(sample):
        got.append(sample)
        if len(got) == 200:
            stop.set()

    stats = run(endless(), DelayLine(10), [CallbackSink(write, on_close=lambda: closed.append(1))],
                stop=stop)
    assert stats.stopped
    assert closed == [1]
    assert stats.balanced
    assert stats.pending == 0
    assert len(got) == stats.emitted
    # the tail held by the delay line was flushed: output is the input without gaps
    assert [s.z for s in got] == [float(i) for i in range(len(got))]


class Failing:
    """A source that yields some samples, then loses its device."""

    def __init__(self, n):
        self.n = n
        self.stats = SourceStats()
        self.closed = False

    def __iter__(self):
        for s in _samples(self.n):
            self.stats.accept()
            yield s
        raise SourceError("device went away")

    def close(self):
        self.closed = True


def test_failing_source_shuts_down_cleanly_then_raises():
    got, closed = [], []
    source = Failing(100)
    with pytest.raises(SourceError, match="went away"):
        run(source, DelayLine(3), [CallbackSink(got.append, on_close=lambda: closed.append(1))])
    assert len(got) == 100  # the tail was flushed and written before the error surfaced
    assert closed == [1]
    assert source.closed


class Broken:
    """A smoother that breaks at a sample and stays broken (its ``flush`` raises too)."""

    def __init__(self, at: int) -> None:
        self.at = at
        self.seen = 0

    def update(self, sample: Sample) -> Sample:
        self.seen += 1
        if self.seen > self.at:
            raise RuntimeError("smoother broke")
        return sample

    def flush(self) -> list[Sample]:
        raise RuntimeError("smoother broke")


def test_a_smoother_that_raises_still_finishes_every_sink(tmp_path):
    """The shutdown went on only while the smoother cooperated: a failure in the drain or the
    flush skipped the sinks' end, so a csv file was never written (its temporary file was
    left) and the writer threads ran on."""
    out = tmp_path / "out.csv"
    closed = []
    sinks = [CsvFileSink(out), CallbackSink(lambda s: None, on_close=lambda: closed.append(1))]
    with pytest.raises(RuntimeError, match="smoother broke"):
        run(iter(_samples(100)), Broken(50), sinks, close_timeout=30)
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]  # no temporary file
    assert [s.t for s in read_recording(out)] == [s.t for s in _samples(50)]
    assert closed == [1]
    assert not [t for t in threading.enumerate() if t.name.startswith("sink-")]


def test_failing_sink_is_counted_and_others_continue():
    good = []

    def bad(sample):
        if sample.x > 0.05:
            raise OSError("disk full")

    stats = run(iter(_samples(100)), PassThrough(), [CallbackSink(bad), CallbackSink(good.append)])
    assert len(good) == 100
    assert stats.sinks[0].failed == {"OSError": 49}
    assert stats.sinks[0].written == 51


def test_several_sources_are_merged():
    a = RecordingSource(_samples(300, trackers=("a",)), speed=float("inf"))
    b = RecordingSource(_samples(200, trackers=("b",)), speed=float("inf"))
    got = []
    stats = run([a, b], PassThrough(), [CallbackSink(got.append)])
    assert Counter(s.tracker for s in got) == {"a": 300, "b": 200}
    assert stats.received == 500
    assert stats.balanced


def test_a_lossless_run_stopped_while_its_reader_waits_for_room_loses_nothing():
    """A reader blocked on the full input queue of a lossless run (a capture whose sink is
    slower than its source) was left waiting while the shutdown joined it: the stop hung for
    close_timeout, then the reader's sample was refused and counted as after_stop."""

    def endless():
        for i in itertools.count():
            yield Sample(i * 1e-3, (0.0, 0.0, 1.0))

    got = []

    def slow(sample):
        time.sleep(0.0005)
        got.append(sample)

    stop = threading.Event()
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    start = time.monotonic()
    stats = run([endless()], PassThrough(), [CallbackSink(slow)], stop=stop, lossless=True,
                drain_timeout=float("inf"), queue_size=50, sink_queue_size=50, close_timeout=20)
    assert time.monotonic() - start < 15  # not close_timeout
    assert stats.dropped == Counter()
    assert stats.received == stats.emitted == len(got) > 0
    assert [s.t for s in got] == [i * 1e-3 for i in range(len(got))]


def test_drop_oldest_queue():
    q = DropOldestQueue(3)
    for i in range(5):
        q.put(i)
    assert q.dropped == 2
    assert q.get_batch(0) == [2, 3, 4]
    q.close()
    assert not q.put(9)
    assert q.refused == 1
    assert q.get_batch(1.0) == []


def test_drop_oldest_queue_never_drops_a_control_item():
    """A full queue makes room by dropping its oldest sample, never an end marker before it."""
    done = object()
    q = DropOldestQueue(2)
    q.put(1)
    q.put(done, counted=False)
    for i in range(2, 6):
        q.put(i)
    assert q.dropped == 3
    assert q.get_batch(0) == [done, 4, 5]
    q.put(done, counted=False)  # a control item takes no room: the samples keep their two
    q.put(6)
    q.put(7)
    assert (q.dropped, q.get_batch(0)) == (3, [done, 6, 7])


def test_a_blocking_queue_waits_for_room_instead_of_dropping():
    """block=True (run(lossless=True), for record): a put on a full queue waits until a
    batch is taken, drops nothing, and is refused (counted) when the queue closes."""
    import threading

    q = DropOldestQueue(2, block=True)
    assert q.put(1)
    assert q.put(2)
    done = threading.Event()
    worker = threading.Thread(target=lambda: (q.put(3), done.set()), daemon=True)
    worker.start()
    assert not done.wait(0.2)  # full: the third put waits
    assert q.get_batch(0) == [1, 2]
    assert done.wait(5)
    assert (q.get_batch(0), q.dropped) == ([3], 0)
    q.put(4)
    q.put(5)
    late = threading.Thread(target=q.put, args=(6,), daemon=True)
    late.start()
    q.close()
    late.join(5)
    assert not late.is_alive()
    assert q.refused == 1


def test_latency_histogram_quantiles_match_sorted_reference(rng):
    values = rng.lognormal(mean=-7, sigma=1.0, size=5000)
    h = LatencyHistogram()
    for v in values:
        h.add(float(v))
    ordered = sorted(values)
    for q in (0.5, 0.9, 0.99):
        reference = ordered[round(q * (len(ordered) - 1))]
        assert h.quantile(q) == pytest.approx(reference, rel=0.02)


def test_latency_histograms_merge_counts_and_maximum_and_give_the_middle_value():
    a, b = LatencyHistogram(), LatencyHistogram()
    for d in (0.001, 0.003):
        a.add(d)
    b.add(0.002)
    a.merge(b)
    assert (a.count, a.maximum) == (3, 0.003)
    assert a.total == pytest.approx(0.006)
    assert a.quantile(0.5) == pytest.approx(0.002, rel=0.01)
    b.merge(a)
    assert b.maximum == 0.003


def test_latency_quantiles_never_exceed_the_largest_latency():
    """A bin's centre can lie above every value in it: one sample of 0.206 ms was reported
    with a median of 0.207 ms, above its own maximum."""
    h = LatencyHistogram()
    h.add(0.000206)
    assert h.quantile(0.5) <= h.maximum == 0.000206
    assert h.quantile(0.99) <= h.maximum


def test_status_line_shows_progress_rate_and_drops():
    stats = run(iter(_samples(50)), PassThrough(), [CallbackSink(lambda s: None)])
    line = status_line(stats, 0.5)
    assert "50%" in line
    assert "samples/s" in line
    assert "dropped 0 in, 0 out" in line


def test_after_stop_a_backlog_is_smoothed_for_drain_timeout_then_counted():
    """Fake clock: 1 ms per reading, so a 0.1 s drain smooths about 100 queued samples."""
    import itertools

    n = 1000
    first_seen = threading.Event()
    gate = threading.Event()
    stop = threading.Event()
    ticks = itertools.count()

    def clock():
        return next(ticks) * 0.001

    def source():
        samples = _samples(n)
        yield samples[0]
        first_seen.wait(30)  # the smoother holds sample 0; the rest pile up in the queue
        yield from samples[1:]
        stop.set()
        gate.set()

    class Gated(PassThrough):
        def update(self, sample):
            first_seen.set()
            gate.wait(30)
            return sample

    got = []
    stats = run(source(), Gated(), [CallbackSink(got.append)], stop=stop, clock=clock,
                drain_timeout=0.1)
    unprocessed = stats.dropped["unprocessed_at_stop"]
    assert 0 < unprocessed < n - 1
    assert stats.emitted == len(got) == n - unprocessed
    assert stats.balanced
    assert got == _samples(n)[: len(got)]  # the oldest were smoothed, in order


def test_stop_after_sets_the_event_unless_the_block_ends_first():
    stop = threading.Event()
    with stop_after(stop, None):
        pass
    with stop_after(stop, 0.01):
        assert stop.wait(30)  # set by the timer
    early = threading.Event()
    with stop_after(early, 0.05):
        pass  # ends first: the timer is cancelled
    assert not early.wait(0.5)


# --------------------------------------------------------------------------- tracker ids


def test_two_replays_with_the_same_tracker_id_are_refused_before_reading():
    """Both recordings are tracker "0": merged they were one track with times going back."""
    a = open_source(f"replay:{HELIX}?speed=0")
    b = open_source(f"replay:{REACH}?speed=0")
    got, closed = [], []
    with pytest.raises(TrackerClashError) as caught:
        run([a, b], PassThrough(), [CallbackSink(got.append, on_close=lambda: closed.append(1))])
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith("sources 1 (")
    assert "and 2 (" in message
    assert "tracker '0'" in message
    assert "tracker=NAME" in message
    assert (caught.value.tracker, caught.value.sources, caught.value.stats) == ("0", (1, 2), None)
    assert got == []
    assert closed == [1]
    assert a.position == b.position == 0  # nothing was read, so nothing is lost


def test_a_clash_found_before_reading_leaves_an_existing_csv_file_untouched(tmp_path):
    keep = tmp_path / "keep.csv"
    keep.write_text("precious\n")
    sources = [open_source(f"replay:{HELIX}?speed=0"), open_source(f"replay:{REACH}?speed=0")]
    with pytest.raises(TrackerClashError):
        run(sources, PassThrough(), [CsvFileSink(keep)])
    assert keep.read_text() == "precious\n"
    assert list(tmp_path.iterdir()) == [keep]  # and no temp file is left beside it


def test_two_replays_with_their_own_tracker_ids_are_smoothed_apart():
    a = open_source(f"replay:{HELIX}?speed=0&tracker=helix")
    b = open_source(f"replay:{REACH}?speed=0&tracker=reach")
    got = []
    stats = run([a, b], PassThrough(), [CallbackSink(got.append)])
    assert Counter(s.tracker for s in got) == {"helix": 1200, "reach": 720}
    for tracker, source in (("helix", a), ("reach", b)):
        mine = [s for s in got if s.tracker == tracker]
        assert [s.t for s in mine] == [s.t for s in source.samples]
        assert all(q.t > p.t for p, q in itertools.pairwise(mine))
    assert stats.received == stats.emitted == 1920
    assert stats.rejected == {}
    assert stats.balanced


def test_a_source_that_ends_while_another_floods_the_queue_still_ends_the_run():
    """Real replays: the short one ends while the long one keeps the input queue full.

    Its end marker used to be dropped as the oldest entry of the full queue; the
    run then waited for that source for ever and counted the marker as a sample.
    """

    class Slow(PassThrough):
        def update(self, sample):
            time.sleep(0.0002)  # slower than a speed=0 replay: the queue stays full
            return sample

    short = open_source(f"replay:{REACH}?speed=0&tracker=reach")
    long = open_source(f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=0&loop=20")
    got, result, stop = [], [], threading.Event()
    runner = threading.Thread(
        target=lambda: result.append(
            run([short, long], Slow(), [CallbackSink(got.append)], stop=stop, queue_size=4)
        )
    )
    runner.start()
    runner.join(20)  # it takes well under a second
    stop.set()  # only matters if the run hangs: then it ends, and the asserts say so
    runner.join(30)
    stats = result[0]
    assert not stats.stopped  # it ended because its sources ended
    assert stats.received == 720 + 20 * 1440
    assert stats.pending == 0
    assert stats.balanced
    assert stats.dropped["input_queue_full"] > 0  # the queue really overflowed
    assert stats.emitted == len(got) == stats.sinks[0].written


def test_a_clash_seen_while_reading_stops_the_run_and_every_sample_is_accounted():
    """Live sources reveal their ids as they go: the second source to give an id stops the run."""
    first_queued = threading.Event()

    def device_a():
        yield Sample(0.0, (0.0, 0.0, 1.0), "0")
        first_queued.set()  # runs once the reader has queued the sample above
        for i in range(1, 50):
            yield Sample(i * 0.01, (0.0, 0.0, 1.0), "0")

    def device_b():
        assert first_queued.wait(10)
        yield Sample(0.0, (1.0, 0.0, 1.0), "b")
        for i in range(1, 1000):
            yield Sample(i * 0.01, (1.0, 0.0, 1.0), "0")

    got = []
    with pytest.raises(TrackerClashError, match="while reading") as caught:
        run([device_a(), device_b()], PassThrough(), [CallbackSink(got.append)])
    err = caught.value
    assert (err.tracker, err.sources) == ("0", (1, 2))
    stats = err.stats
    assert stats.balanced
    assert stats.stopped
    assert stats.rejected["tracker_collision"] >= 1
    assert set(stats.rejected) == {"tracker_collision"}
    mine = Counter(s.position[0] for s in got if s.tracker == "0")
    assert set(mine) <= {0.0}  # no sample of source 2 joined source 1's track
    assert Counter(s.tracker for s in got)["b"] == 1
    assert stats.received == stats.emitted + stats.rejected["tracker_collision"] + sum(
        stats.dropped.values()
    )


def test_shared_trackers_merge_sources_on_request():
    a = RecordingSource(_samples(10), speed=float("inf"))
    b = RecordingSource([Sample(1.0 + i, (0.0, 0.0, 0.0)) for i in range(5)], speed=float("inf"))
    got = []
    stats = run([a, b], PassThrough(), [CallbackSink(got.append)], shared_trackers={"0"})
    assert len(got) == 15
    assert {s.tracker for s in got} == {"0"}
    assert stats.balanced


def test_two_serial_devices_without_ids_are_not_merged():
    """Two csv devices (pyserial ``loop://``) both send id-less lines: tracker "0" twice."""
    pytest.importorskip("serial")
    from adapters.csvlines import format_line

    devices = [open_source("serial:loop://?protocol=csv") for _ in range(2)]
    for k, device in enumerate(devices):
        device.write(b"".join(format_line(0.01 * i, (float(k), 0.0, 1.0)) for i in range(1, 21)))
    got, stop = [], threading.Event()
    with stop_after(stop, 20), pytest.raises(TrackerClashError, match="both give tracker '0'") as caught:
        run(devices, PassThrough(), [CallbackSink(got.append)], stop=stop)  # loop:// never ends
    stats = caught.value.stats
    assert stats.balanced
    assert stats.rejected["tracker_collision"] >= 1
    owner = caught.value.sources[0] - 1
    assert {s.position[0] for s in got} == {float(owner)}  # one device's track, unmixed
