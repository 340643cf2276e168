"""The compiled streaming state machine (kernel.StreamTracks) against the reference one.

``StreamingSmoother(engine="reference")`` keeps the slow, obvious state
machine in Python (deque of pending samples, ring buffer object, counters);
the compiled engine runs the same rules on flat arrays in one call per
sample, or per block of samples.  Hostile random streams (duplicate,
backward and NaN times, missing positions, dropouts longer than the pending
queue, gaps that start new segments, a lag longer than the ring) must give
the same outputs, flags and counters in both, sample by sample and in blocks.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from mlsstream.config import SmootherConfig
from mlsstream.errors import ConfigError
from mlsstream.offline import smooth_timed
from mlsstream.sample import Flag, Sample
from mlsstream.smoother import StreamingSmoother

_CARRIED = (0, int(Flag.FRAME_ARBITRARY), int(Flag.CORNER))  # input flags carried through


def _hostile_stream(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Times, points, input flags and tracker ids of two interleaved trackers."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.004, 0.012, n))
    t[rng.random(n) < 0.03] += 0.4  # gaps longer than max_gap: new segments
    t = np.maximum.accumulate(t)
    phase = t * 4.0
    p = np.column_stack([0.2 * np.cos(phase), 0.2 * np.sin(phase), 0.05 * t])
    p += rng.normal(0.0, 0.002, p.shape)
    p[rng.random(n) < 0.02] += 0.05  # spikes
    bad = rng.random(n)
    t[bad < 0.03] = t[np.maximum(np.flatnonzero(bad < 0.03) - 1, 0)]  # duplicate times
    t[(bad >= 0.03) & (bad < 0.05)] -= 0.02  # backwards
    t[(bad >= 0.05) & (bad < 0.06)] = np.nan
    starts = rng.choice(n, 3, replace=False)
    for s, length in zip(starts, rng.integers(1, 30, 3), strict=True):
        p[s : s + length] = np.nan  # dropouts, some longer than the pending queue
    flags = rng.choice(_CARRIED, n)
    ids = rng.choice(["a", "b"], n).tolist()
    return t, p, flags, ids


def _key(samples: list[Sample]) -> list[tuple[str, float, int]]:
    return [(s.tracker, s.t, int(s.flags)) for s in samples]


def _assert_same(fast: list[Sample], ref: list[Sample]) -> None:
    assert _key(fast) == _key(ref)
    np.testing.assert_allclose(
        np.array([s.position for s in fast]).reshape(-1, 3),
        np.array([s.position for s in ref]).reshape(-1, 3),
        rtol=0,
        atol=1e-9,
    )


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    mode=st.sampled_from(["causal", "fixed-lag"]),
    capacity=st.integers(6, 40),
)
# A bridged sample with one measured sample in reach (no noise estimate): the engines'
# estimates at two scales differed by rounding (1e-17 m) and one of them took it for a
# disagreement (see local.ROUNDING_NOISE).
@example(seed=360000, mode="causal", capacity=6)
# Extrapolating past one exact sample (no noise estimate): the bridge is that sample up to
# rounding, and the bridge guard compared the 1e-17 m difference with an allowance of 0.
@example(seed=411383818, mode="causal", capacity=6)
def test_hostile_streams_give_the_reference_outputs_flags_and_counters(seed, mode, capacity):
    t, p, flags, ids = _hostile_stream(seed, 120)
    samples = [
        Sample(float(t[i]), tuple(p[i].tolist()), ids[i], Flag(int(flags[i])))
        for i in range(t.size)
    ]
    lag = 0.06 if mode == "fixed-lag" else 0.0  # at 8 ms steps: more than a small ring holds
    outs, stats, pending, chosen = [], [], [], []
    for engine in ("compiled", "reference"):
        sm = StreamingSmoother(
            mode=mode, lag=lag, capacity=capacity, max_gap=0.25, engine=engine
        )
        out = sm.update_many(samples)
        pending.append(sm.pending)
        out += sm.flush()
        outs.append(out)
        stats.append(sm.stats)
        chosen.append(sm.chosen_scales())
        st_ = sm.stats
        assert st_.received == len(samples) == st_.emitted + sum(st_.rejected.values())
    _assert_same(*outs)
    assert stats[0] == stats[1]
    assert pending[0] == pending[1]
    assert chosen[0].keys() == chosen[1].keys()
    for tracker, fast in chosen[0].items():  # sums of logs: equal to rounding
        assert fast == pytest.approx(chosen[1][tracker], rel=1e-9), tracker


@pytest.mark.parametrize(("seed", "capacity"), [(1, 8), (3, 12), (13, 8), (28, 20)])
def test_short_fixed_lag_windows_give_the_reference_outputs(seed, capacity):
    """Streams on which the two engines once differed by up to 1 mm: a fit through all of
    its samples has a gain of exactly 3, the agreement test's bound, and rounding put it
    on either side of it in each engine (see local.GAIN_MARGIN)."""
    t, p, flags, ids = _hostile_stream(seed, 120)
    samples = [
        Sample(float(t[i]), tuple(p[i].tolist()), ids[i], Flag(int(flags[i])))
        for i in range(t.size)
    ]
    outs = []
    for engine in ("compiled", "reference"):
        sm = StreamingSmoother(
            mode="fixed-lag", lag=0.06, capacity=capacity, max_gap=0.25, engine=engine
        )
        outs.append(sm.update_many(samples) + sm.flush())
    _assert_same(*outs)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["causal", "fixed-lag"]))
def test_blocks_in_random_chunks_equal_sample_by_sample(seed, mode):
    """update_block, cut anywhere, gives update's outputs with the caller's row ids."""
    rng = np.random.default_rng(seed)
    t, p, flags, ids = _hostile_stream(seed, 150)
    lag = 0.05 if mode == "fixed-lag" else 0.0
    for engine in ("compiled", "reference"):
        one = StreamingSmoother(mode=mode, lag=lag, capacity=12, max_gap=0.25, engine=engine)
        blocks = StreamingSmoother(mode=mode, lag=lag, capacity=12, max_gap=0.25, engine=engine)
        for tracker in ("a", "b"):
            rows = np.flatnonzero(np.array(ids) == tracker)
            expected = one.update_many(
                Sample(float(t[i]), tuple(p[i].tolist()), tracker, Flag(int(flags[i])))
                for i in rows
            )
            expected += one.flush()
            got_t, got_p, got_f, got_rows = [], [], [], []
            cuts = np.sort(rng.choice(rows.size + 1, 4))
            pieces = [rows[a:b] for a, b in zip([0, *cuts], [*cuts, rows.size], strict=True)]
            for piece in pieces:
                block = blocks.update_block(
                    t[piece], p[piece], tracker=tracker, flags=flags[piece], rows=piece
                )
                got_t += block.times.tolist()
                got_p += block.points.tolist()
                got_f += block.flags.tolist()
                got_rows += block.rows.tolist()
            last = blocks.flush_block(tracker)
            got_t += last.times.tolist()
            got_p += last.points.tolist()
            got_f += last.flags.tolist()
            got_rows += last.rows.tolist()
            assert got_t == [s.t for s in expected]
            assert got_f == [int(s.flags) for s in expected]
            np.testing.assert_allclose(
                np.array(got_p).reshape(-1, 3),
                np.array([s.position for s in expected]).reshape(-1, 3),
                rtol=0,
                atol=1e-12,
            )
            np.testing.assert_array_equal(t[got_rows], got_t)  # each output on its own row
        assert blocks.stats == one.stats


def test_a_dropout_longer_than_the_pending_queue_grows_it_and_is_bridged():
    """Missing samples within max_gap wait in the pending queue (twice the ring's
    capacity when made); a longer dropout must grow it, not lose or reorder samples."""
    t = np.arange(200) * 0.001
    p = np.column_stack([t, 0 * t, 0 * t])
    p[50:120] = np.nan  # 70 missing samples > 2 x capacity 16, within max_gap 0.25 s
    outs = []
    for engine in ("compiled", "reference"):
        sm = StreamingSmoother(mode="fixed-lag", lag=0.01, capacity=16, max_gap=0.25, engine=engine)
        outs.append(sm.update_many(Sample(float(a), tuple(b)) for a, b in zip(t, p, strict=True)))
        outs[-1] += sm.flush()
        assert sm.stats.received == 200
        assert sm.stats.emitted + sum(sm.stats.rejected.values()) == 200
    _assert_same(*outs)
    bridged = [s for s in outs[0] if s.flags & Flag.INTERPOLATED]
    assert len(bridged) > 0
    assert [s.t for s in outs[0]] == sorted(s.t for s in outs[0])


def test_reset_keeps_the_counts_of_forgotten_trackers():
    sm = StreamingSmoother(mode="fixed-lag", lag=0.02)
    sm.update_block(np.arange(10) * 0.01, np.zeros((10, 3)))
    held = sm.pending
    assert held > 0
    sm.reset()
    assert sm.pending == 0
    assert sm.stats.received == 10
    assert sm.stats.emitted == 10 - held
    assert sm.stats.rejected == {"reset": held}  # dropped by the reset, and counted


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_reset_counts_what_it_drops_in_both_engines(engine):
    sm = StreamingSmoother(mode="fixed-lag", lag=0.05, engine=engine)
    for i in range(20):
        sm.update(Sample(i / 100, (i / 100, 0.0, 0.0)))
    sm.reset()
    st = sm.stats
    assert st.rejected["reset"] == 5
    assert st.received == st.emitted + sum(st.rejected.values()) + sm.pending


@pytest.mark.parametrize("mode", ["offline", "causal", "fixed-lag"])
@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_rows_behind_an_unbridged_dropout_are_rejected_in_every_mode(mode, engine):
    """A missing row at 5 s (too far from any measured one to bridge), then rows at 0.00 ..
    0.03 s: every mode rejects those rows as not increasing, as offline did; the streaming
    modes smoothed them and flagged them REJECTED too, counting more rows than there were."""
    t = np.array([5.0, 0.00, 0.01, 0.02, 0.03])
    p = np.array([[np.nan] * 3] + [[0.01 * i, 0.0, 0.0] for i in range(4)])
    r = smooth_timed(t, p, mode=mode, engine=engine)
    assert r.flags.tolist() == [int(Flag.MISSING)] + [int(Flag.REJECTED)] * 4
    assert np.isnan(r.points).all()
    c = r.counts
    assert c["emitted"] - c["interpolated"] + c["missing"] + c["rejected"] == 5


@pytest.mark.parametrize("lag", [0.05, 0.5])
@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_no_fix_samples_beyond_max_gap_release_the_lagged_outputs(lag, engine):
    """A tracker that loses tracking and sends no-fix (NaN) samples for a minute: they are
    samples ``lag`` after the held-back ones, and release them as they arrive, as the
    outputs a flush gives.  Those beyond ``max_gap`` released nothing, so the last lag's
    outputs (0.25 s of measurements with a 0.5 s lag) waited until tracking came back, or
    the end of the run."""
    t = np.concatenate([np.arange(200) / 100.0, 2.0 + np.arange(6000) / 100.0])
    p = np.column_stack([np.sin(t), np.cos(t), 0.1 * t])
    p[200:] = np.nan
    sm = StreamingSmoother(mode="fixed-lag", lag=lag, engine=engine)
    live = []
    for i in range(t.size):
        for out in sm.update(Sample(t[i], tuple(p[i]))):
            assert t[i] - out.t <= lag + 0.01 + 1e-9  # on time, to one interval
            live.append(out)
    assert sm.pending == 0
    assert sm.flush() == []
    batch = StreamingSmoother(mode="fixed-lag", lag=lag, engine=engine)
    ends = [batch.update_block(t, p), batch.flush_block()]
    assert [(s.t, s.position, s.flags) for s in live] == [
        (s.t, s.position, s.flags) for block in ends for s in block.samples()
    ]


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_finite_position_flagged_missing_is_smoothed_as_a_measurement(engine):
    """A file written by mlsstream smooth flags its bridged rows MISSING|INTERPOLATED, with
    their finite estimate: replayed, such a row is a measurement, not a time to bridge."""
    t = np.arange(100) / 100.0
    p = np.column_stack([np.sin(3 * t), np.cos(3 * t), t])
    outs = []
    for flagged in (True, False):
        sm = StreamingSmoother(mode="causal", engine=engine)
        got = []
        for i in range(100):
            flags = Flag.MISSING | Flag.INTERPOLATED if flagged and i == 50 else Flag(0)
            got += sm.update(Sample(t[i], tuple(p[i]), flags=flags))
        outs.append(got)
        assert sm.stats.interpolated == 0
    assert [s.position for s in outs[0]] == [s.position for s in outs[1]]
    assert not outs[0][50].flags & Flag.MISSING


def test_samples_of_other_number_types_do_not_compile_a_new_kernel():
    """An int or float32 position reached numba as its own type: a new specialisation was
    compiled in the middle of the stream (about 6 s).  Such a sample gives float64's output."""
    from mlsstream import kernel

    sm = StreamingSmoother(mode="causal")
    ref = StreamingSmoother(mode="causal")
    for i in range(10):
        ref.update(Sample(i / 100, (float(i), 2.0, 3.0)))
    before = len(kernel._feed_one.signatures)
    outs = []
    for i in range(10):
        value = np.float32(i) if i % 2 else int(i)
        outs += sm.update(Sample(np.float32(i / 100) if i % 3 else i / 100, (value, 2, np.int32(3))))
    assert len(kernel._feed_one.signatures) == before
    assert len(outs) == 10


def test_a_block_with_mismatched_lengths_names_the_rule():
    sm = StreamingSmoother(mode="causal")
    with pytest.raises(ConfigError, match="same length"):
        sm.update_block(np.arange(3.0), np.zeros((4, 3)))
    with pytest.raises(ConfigError, match="one value per sample"):
        sm.update_block(np.arange(3.0), np.zeros((3, 3)), rows=[1, 2])


def test_samples_and_blocks_of_one_tracker_can_be_mixed():
    """update and update_block share the tracker's state: any mix gives update's outputs."""
    t, p, flags, _ids = _hostile_stream(3, 200)
    rows = np.arange(t.size)
    samples = [Sample(float(t[i]), tuple(p[i].tolist()), "a", Flag(int(flags[i]))) for i in rows]
    whole = StreamingSmoother(mode="fixed-lag", lag=0.05, capacity=16, max_gap=0.25)
    expected = whole.update_many(samples) + whole.flush()
    mixed = StreamingSmoother(mode="fixed-lag", lag=0.05, capacity=16, max_gap=0.25)
    got = mixed.update_many(samples[:70])
    got += mixed.update_block(t[70:150], p[70:150], tracker="a", flags=flags[70:150]).samples()
    got += mixed.update_many(samples[150:])
    got += mixed.flush()
    _assert_same(got, expected)
    assert mixed.stats == whole.stats


def _circle(t: np.ndarray) -> np.ndarray:
    """3 m radius, 0.3 rad/s (0.9 m/s): 0.3 rad a sample at 1 Hz."""
    return np.column_stack([np.cos(0.3 * t), np.sin(0.3 * t), 0.01 * t]) * 3.0


def _changing_rate_stream(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One tracker whose rate jumps between 1 and 120 Hz, with dropouts, outages and
    samples stamped a second early (their positions belong to the right time): times,
    points (1 cm noise) and which samples are mis-stamped."""
    rng = np.random.default_rng(seed)
    rates = rng.choice([1.0, 4.0, 15.0, 120.0], 4)
    steps = np.concatenate([np.full(n // 4, 1.0 / r) for r in rates])
    steps *= rng.uniform(0.9, 1.1, steps.size)
    steps[rng.random(steps.size) < 0.02] += rng.uniform(0.5, 20.0)  # outages
    t = np.cumsum(steps)
    p = _circle(t) + rng.normal(0.0, 0.01, (t.size, 3))
    p[rng.random(t.size) < 0.05] = np.nan  # dropouts of a sample or two
    early = rng.random(t.size) < 0.02
    t[early] -= 1.0  # backwards, or forwards but a second early
    return t, p, early


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["causal", "fixed-lag"]))
def test_automatic_limits_follow_a_changing_rate_as_in_the_reference(seed, mode):
    """max_time_scale and max_gap left automatic: both engines track the sample interval
    (the median of the last intervals) the same way, through rate changes, outages
    (segment breaks, which keep the interval) and dropouts (bridged or not by it)."""
    t, p, _early = _changing_rate_stream(seed, 120)
    lag = 0.5 if mode == "fixed-lag" else 0.0
    outs, stats, limits = [], [], []
    for engine in ("compiled", "reference"):
        sm = StreamingSmoother(mode=mode, lag=lag, capacity=32, engine=engine)
        out = []
        seen = []
        for i in range(t.size):
            out += sm.update(Sample(float(t[i]), tuple(p[i].tolist()), "a"))
            seen.append(sm.limits("a"))
        out += sm.flush()
        outs.append(out)
        stats.append(sm.stats)
        limits.append(seen)
    _assert_same(*outs)
    assert stats[0] == stats[1]
    for fast, ref in zip(*limits, strict=True):
        assert fast.keys() == ref.keys()
        for key in fast:
            if ref[key] is None:  # no interval before the second measured sample
                assert fast[key] is None, key
            else:
                assert fast[key] == pytest.approx(ref[key], rel=1e-12), key


@pytest.mark.parametrize(("mode", "lag"), [("causal", 0.0), ("fixed-lag", 0.5), ("offline", 0.0)])
def test_mis_stamped_neighbours_never_make_the_output_run_away(mode, lag):
    """A fit through a sample stamped a second early extrapolates wildly; an outlier's
    replacement or a bridged estimate built on it was passed on (52 m, 4 km and 11 m
    on such streams).  Now a replacement farther from the neighbours than the sample is
    dropped for the sample, and a bridge straying from its neighbours for the straight
    line.  What is left is honest extrapolation across gaps of up to 4 s of a 3 m circle
    (causal), within 1.5 m; every measured sample stays within 0.5 m."""
    worst_measured = worst_bridged = 0.0
    for seed in range(40):
        t, p, early = _changing_rate_stream(seed, 200)
        res = smooth_timed(t, p, mode=mode, lag=lag)
        truth = _circle(t)
        out = np.isfinite(res.points).all(axis=1) & ~early
        err = np.linalg.norm(res.points[out] - truth[out], axis=1)
        bridged = (res.flags[out] & int(Flag.INTERPOLATED)) != 0
        worst_measured = max(worst_measured, float(err[~bridged].max()))
        if bridged.any():
            worst_bridged = max(worst_bridged, float(err[bridged].max()))
    assert worst_measured < 0.5
    assert worst_bridged < 1.5


def test_hostile_120hz_streams_stay_near_their_input():
    """Duplicate, backward and NaN times, bursts of equal times, 5 cm spikes: a fixed-lag
    output once landed 52 m from its input (an outlier replaced by a runaway fit).  The
    worst left (0.163 m, seed 13 offline) is a spike on a segment's first sample, after
    a 0.4 s gap, whose next samples all carry rejected duplicate times: its replacement
    lies 9.8 cm from the true path, the spiked sample 8.7 cm."""
    worst = 0.0
    for seed in range(30):
        t, p, _flags, ids = _hostile_stream(seed, 300)
        for mode, lag in (("causal", 0.0), ("fixed-lag", 0.06), ("offline", 0.0)):
            res = smooth_timed(t, p, trackers=ids, mode=mode, lag=lag)
            both = np.isfinite(res.points).all(axis=1) & np.isfinite(p).all(axis=1)
            worst = max(worst, float(np.linalg.norm(res.points[both] - p[both], axis=1).max()))
    assert worst < 0.2  # a 5 cm spike and the motion past it


@pytest.mark.parametrize("mode", ["causal", "fixed-lag"])
@pytest.mark.parametrize("time_scale", [None, 0.01])
def test_compiled_streaming_allocates_nothing_per_sample(mode, time_scale):
    """Issue 9: no per-call allocation in streaming.  Counted by numba's runtime (its
    allocation statistics), which sees every array a compiled function allocates; the
    offline path, which does allocate, shows that the count works."""
    nrt = pytest.importorskip("numba.core.runtime._nrt_python")
    from numba.core.runtime import rtsys

    rng = np.random.default_rng(5)
    t = np.arange(2400) / 1000.0
    p = np.column_stack([np.cos(t), np.sin(t), 0.1 * t]) + rng.normal(0.0, 0.002, (t.size, 3))
    p[1500] += 0.05  # a spike, and a dropout to bridge
    p[1700:1720] = np.nan
    sm = StreamingSmoother(
        mode=mode, lag=0.01 if mode == "fixed-lag" else 0.0, capacity=32, time_scale=time_scale
    )
    sm.update_block(t[:1000], p[:1000])  # compiled and warm
    was_on = nrt.memsys_stats_enabled()
    nrt.memsys_enable_stats()
    try:
        before = rtsys.get_allocation_stats().alloc
        block = sm.update_block(t[1000:2000], p[1000:2000])
        for i in range(2000, 2200):
            sm.update(Sample(float(t[i]), tuple(p[i].tolist()), "0"))
        streaming = rtsys.get_allocation_stats().alloc - before
        before = rtsys.get_allocation_stats().alloc
        smooth_timed(t[:300], p[:300])
        offline = rtsys.get_allocation_stats().alloc - before
    finally:
        if not was_on:
            nrt.memsys_disable_stats()
    assert len(block.times) > 900
    assert np.any(block.flags & int(Flag.INTERPOLATED))
    assert streaming == 0
    assert offline > 0


@pytest.mark.parametrize(
    ("missing", "moved"),
    [
        (0.70, (0.3, 0.5)),  # two breaks before it, the earlier segment moved
        (0.67, (0.3, 0.5)),  # the sample before it is the first of its segment
        (0.39, (0.6, 2.1)),  # the sample after it is the last of its segment
    ],
)
def test_a_bridged_sample_does_not_depend_on_a_segment_beyond_a_break(missing, moved):
    """Offline, a dropout's bridging window stops at segment breaks: with two breaks before
    it, the window was cut at the wrong indices and took in the earlier segment, so moving
    that segment by 5 cm moved the bridged row.  The same next to a break on either side."""
    rng = np.random.default_rng(1)
    a, b = np.arange(0, 0.105, 0.01), np.arange(0.36, 0.405, 0.01)
    c = np.arange(0.66, 2.005, 0.01)
    t = np.round(np.concatenate([a, b, c]), 6)
    p = rng.normal(0, 1e-3, (t.size, 3))
    k = int(np.flatnonzero(np.isclose(t, missing))[0])
    p[k] = np.nan
    bridged = []
    for shift in (0.0, 0.05):
        q = p.copy()
        q[(t > moved[0]) & (t < moved[1])] += [shift, 0.0, 0.0]
        r = smooth_timed(t, q)
        assert r.flags[k] & Flag.INTERPOLATED
        bridged.append(r.points[k])
    assert bridged[0] == pytest.approx(bridged[1], abs=1e-12)


def test_engines_agree_on_a_bridge_far_from_any_measured_sample_at_a_small_bandwidth():
    """The bridged guess is left out of the fits (weight 0), but at a 1 mm bandwidth it is so
    much closer to the query than any measured sample that its Gaussian overflowed: inf * 0
    gave NaN in the compiled engine, which then fell back to the straight line."""
    t = np.array([0.0, 1.0, 4.0])
    p = np.array([[0.0, 0.0, 0.0], [np.nan] * 3, [0.3, 0.0, 0.0]])
    got = [smooth_timed(t, p, bandwidth=0.001, engine=e) for e in ("compiled", "reference")]
    assert got[0].points[1] == pytest.approx(got[1].points[1], abs=1e-9)
    assert got[0].flags.tolist() == got[1].flags.tolist()


def _two_column_points():
    t = np.arange(100) / 100.0
    return t, np.column_stack([t, t])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: smooth_timed(*_two_column_points()), r"points must be an \(n, 3\) array"),
        (lambda: StreamingSmoother().update_block(*_two_column_points()), r"\(n, 3\) array"),
        (lambda: _geometric(ordered=False, corners=[0, 50]), r"corners must be an \(n, 3\)"),
        (lambda: _geometric(ordered=False, corners=[[np.nan, 0, 0]]), "corners must be finite"),
        (lambda: _geometric(corners=["a"]), "corner indices must be whole numbers"),
        (lambda: _geometric(degree=2.5), "degree must be a whole number"),
        (lambda: smooth_timed(*_line(50), noise=1e-200), "noise must be at least 1e-12"),
        (lambda: SmootherConfig(lag=True), "lag must be a non-negative number"),
    ],
)
def test_bad_arguments_are_one_config_error_naming_the_rule(call, message):
    """Each of these escaped as a numpy, scipy, numba or Python error (a reshape into the
    wrong rows, scipy's 'x must be finite', a ZeroDivisionError in the compiled kernel)."""
    with pytest.raises(ConfigError, match=message):
        call()


def _stamped(n):
    t0 = np.datetime64("2024-01-01T00:00:00", "ns")
    return t0 + (np.arange(n) * 1e7).astype("timedelta64[ns]")


@pytest.mark.parametrize(
    "call",
    [
        lambda: smooth_timed(_stamped(50), _line(50)[1]),
        lambda: smooth_timed(_stamped(50) - _stamped(1)[0], _line(50)[1], mode="causal"),
        lambda: StreamingSmoother().update_block(_stamped(50), _line(50)[1]),
        lambda: _project(times=_stamped(50)),
    ],
)
def test_datetimes_are_refused_as_times(call):
    """numpy converted datetime64 and timedelta64 times to their counts of nanoseconds,
    which were smoothed as seconds (a 100 Hz stream as one sample every 10 million
    seconds: the fixed lag then reached no later sample, twice the error, silently)."""
    with pytest.raises(ConfigError, match=r"times must be numbers of seconds, got .*64\[ns\]"):
        call()


def test_times_that_are_not_numbers_are_a_config_error_naming_them():
    """They escaped as numpy's 'could not convert string to float', naming nothing."""
    for call in (
        lambda: smooth_timed(["a"] * 50, _line(50)[1]),
        lambda: StreamingSmoother().update_block(["a"] * 50, _line(50)[1]),
        lambda: _project(times=["a"] * 50),
    ):
        with pytest.raises(ConfigError, match=r"times must be an \(n,\) array of numbers"):
            call()


def _project(**kw):
    from mlsstream.mls import project

    t, p = _line(50)
    return project(p, p[25], bandwidth=0.1, **{"times": t, "query_time": t[25], **kw})


def _line(n):
    t = np.arange(n) / 100.0
    return t, np.column_stack([t, t, t])


def _geometric(**kw):
    from mlsstream.geometric import smooth

    return smooth(_line(100)[1], **kw)


def test_numpy_scalar_parameters_are_taken_as_python_numbers():
    """A noise from np.std of float32 data, a capacity from np.int64 arithmetic: numpy's
    scalars are no float or int subclasses, and each was refused with a message that
    contradicted itself ("lag must be a non-negative number of seconds, got
    np.float32(0.05)").  They are stored as Python numbers: a float32 lag added to epoch
    seconds would round in float32."""
    given = SmootherConfig(
        lag=np.float32(0.05), bandwidth=np.float32(0.01), noise=np.float32(0.002),
        smoothness=np.float64(2.0), degree=np.int64(2), time_degree=np.int32(3),
        capacity=np.int64(64),
    )  # fmt: skip
    plain = SmootherConfig(
        lag=float(np.float32(0.05)), bandwidth=float(np.float32(0.01)),
        noise=float(np.float32(0.002)), smoothness=2.0, degree=2, time_degree=3, capacity=64,
    )  # fmt: skip
    assert given == plain
    assert all(type(v) in (str, float, int) or v is None for v in given.as_dict().values())
    t, p = _line(60)
    for engine in ("compiled", "reference"):
        a = smooth_timed(t + 1.7e9, p, config=given, engine=engine)
        b = smooth_timed(t + 1.7e9, p, config=plain, engine=engine)
        np.testing.assert_array_equal(a.points, b.points)
    assert smooth_timed(t, p, workers=np.int64(2)).counts["emitted"] == 60
