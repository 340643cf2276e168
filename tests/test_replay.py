"""Replay source: pacing by absolute deadlines (fake clock), URL options, loops, close."""

from __future__ import annotations

import itertools
import math
import threading
from pathlib import Path

import pytest

from adapters.replay import RecordingSource, open_url, paced, parse_speed
from mlsstream.errors import ConfigError, InputError
from mlsstream.sample import Sample
from mlsstream.sources import open_source

ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    """A clock that only moves when slept on, plus an optional per-call jitter."""

    def __init__(self, overshoot: float = 0.0):
        self.now = 100.0
        self.overshoot = overshoot
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds + self.overshoot


def _rows(times):
    return [Sample(t, (0.0, 0.0, 0.0)) for t in times]


def test_paced_requests_the_recorded_intervals_divided_by_speed():
    fake = FakeClock()
    out = list(paced(_rows([5.0, 5.1, 5.3, 5.3, 6.0]), 2.0, clock=fake.clock, sleep=fake.sleep))
    assert [s.t for s in out] == [5.0, 5.1, 5.3, 5.3, 6.0]
    assert fake.sleeps == pytest.approx([0.05, 0.1, 0.35])


def test_paced_uses_absolute_deadlines_so_overshoot_does_not_accumulate():
    fake = FakeClock(overshoot=0.004)
    times = [i * 0.01 for i in range(101)]
    list(paced(_rows(times), 1.0, clock=fake.clock, sleep=fake.sleep))
    # each sleep is shortened by the previous overshoot: the end time is 1 s + one overshoot
    assert fake.now - 100.0 == pytest.approx(1.0 + 0.004)
    assert all(s == pytest.approx(0.006) for s in fake.sleeps[1:])


def test_paced_releases_a_time_stamped_far_ahead_with_the_next_item():
    """One corrupt time far ahead of both neighbours (1e300 s: time.sleep raised
    OverflowError on it) or a NaN is not waited for, and the items after it keep the
    recorded pacing from where it was."""
    fake = FakeClock()
    times = [5.0, 5.1, 1e300, 5.3, math.nan, 5.4]
    out = list(paced(_rows(times), 1.0, clock=fake.clock, sleep=fake.sleep))
    assert len(out) == 6
    assert fake.sleeps == pytest.approx([0.1, 0.2, 0.1])  # to 5.1, 5.3 (with 1e300), 5.4
    assert fake.now - 100.0 == pytest.approx(0.4)


def test_paced_does_not_let_a_step_back_undo_a_shortened_gap():
    """A time far behind (a step back) is released at once and does not become the time
    the next gap is measured from: with max_gap the items after it keep their pacing."""
    fake = FakeClock()
    times = [0.0, 0.1, -1e9, 0.2, 10.2, 10.3]
    list(paced(_rows(times), 1.0, clock=fake.clock, sleep=fake.sleep, max_gap=1.0))
    assert fake.now - 100.0 == pytest.approx(0.3 + 1.0)  # 10 s of pause shortened to 1 s
    assert max(fake.sleeps) == pytest.approx(1.0)


def test_paced_at_max_speed_never_sleeps():
    fake = FakeClock()
    assert len(list(paced(_rows([0, 1, 2]), math.inf, clock=fake.clock, sleep=fake.sleep))) == 3
    assert fake.sleeps == []


def test_parse_speed():
    assert parse_speed("0") == math.inf
    assert parse_speed("max") == math.inf
    assert parse_speed("0.5") == 0.5
    with pytest.raises(ConfigError, match="speed"):
        parse_speed("-1")
    with pytest.raises(ConfigError, match="speed"):
        parse_speed("fast")


def test_replay_url_reads_the_recording_with_options():
    fake = FakeClock()
    source = open_url(f"{ROOT / 'recordings' / 'reach_hold.csv'}?speed=4")
    source.clock, source.sleep = fake.clock, fake.sleep
    samples = list(source)
    assert len(samples) == 720
    assert source.stats.good == 720
    assert source.progress == 1.0
    assert sum(fake.sleeps) == pytest.approx((samples[-1].t - samples[0].t) / 4, rel=1e-9)


def test_replay_through_the_registry_and_errors():
    source = open_source(f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=max")
    assert len(list(source)) == 1440
    # named with the reader's options, not Python's "unexpected keyword argument" text
    with pytest.raises(ConfigError) as err:
        open_source(f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?sped=2")
    assert str(err.value) == (
        "replay source option 'sped' is unknown "
        "(known: speed, format, loop, time_column, position_columns, id_column, tracker)"
    )
    with pytest.raises(ConfigError, match="replay source option 'map' is unknown"):
        open_source(f"replay:{ROOT / 'recordings' / 'demo_helix.csv'}?format=tum&map=m.toml")
    with pytest.raises(InputError, match="no such file"):
        open_source("replay:/nonexistent/walk.csv")
    with pytest.raises(ConfigError, match="path"):
        open_source("replay:?speed=1")


def test_loop_shifts_later_passes_so_time_keeps_increasing():
    source = RecordingSource(_rows([0.0, 0.1, 0.2]), speed=math.inf, loop=3)
    times = [s.t for s in source]
    assert times == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    assert source.stats.good == 9


def test_a_looped_recording_of_two_trackers_joins_its_passes_at_their_interval():
    """Two interleaved trackers at 100 Hz: the next pass starts one interval (10 ms) after
    each tracker's last sample; the interval was taken over all samples (5 ms)."""
    rows = [Sample(0.01 * k, (0.0, 0.0, 0.0), tr) for k in range(50) for tr in ("left", "right")]
    replayed = list(RecordingSource(rows, speed=math.inf, loop=2))
    for tracker in ("left", "right"):
        times = [s.t for s in replayed if s.tracker == tracker]
        assert len(times) == 100
        assert [b - a for a, b in itertools.pairwise(times)] == pytest.approx([0.01] * 99)


def test_looped_can_log_counts_samples_not_frames(tmp_path):
    """replay_can.py: a CAN log of 10 samples in 2 frames each, replayed twice, counts 20
    records, the samples yielded (the first pass used to count its 20 frames)."""
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    from adapters.recordings import write_recording
    from tests.canfixtures import write_tracker_files

    dbc, toml = write_tracker_files(tmp_path, "split")
    path = tmp_path / "r.log"
    write_recording(path, [Sample(0.01 * k, (0.1 * k, 0, 0)) for k in range(10)],
                    map=str(toml), dbc=str(dbc))
    source = open_url(f"{path}?speed=0&loop=2&map={toml}&dbc={dbc}")
    assert source.stats.good == source.stats.received == 10
    assert len(list(source)) == 20
    assert source.stats.good == source.stats.received == 20


def test_close_wakes_a_long_sleep():
    source = RecordingSource(_rows([0.0, 1000.0]), speed=1.0)
    got = []
    reader = threading.Thread(target=lambda: got.extend(source))
    reader.start()
    while not got:
        reader.join(0.01)
    source.close()
    reader.join(10)
    assert not reader.is_alive()
    assert len(got) == 1


def test_parse_options_converts_and_names_the_bad_option():
    from mlsstream.sources import parse_options

    assert parse_options("p.csv?loop=2&raw=yes", {"loop": int, "raw": bool}) == (
        "p.csv", {"loop": 2, "raw": True})
    assert parse_options("p.csv", {"loop": int}) == ("p.csv", {})
    with pytest.raises(ConfigError, match="loop must be an integer"):
        parse_options("p.csv?loop=two", {"loop": int})
    with pytest.raises(ConfigError, match="raw must be a boolean"):
        parse_options("p.csv?raw=maybe", {"raw": bool})
    with pytest.raises(ConfigError, match="given twice"):
        parse_options("p.csv?loop=1&loop=2", {"loop": int})
    with pytest.raises(ConfigError, match="'speed' is unknown"):
        parse_options("p.csv?speed=1", {"loop": int}, what="thing")
    for query in ("loop", "loop=1&", "&"):  # urllib's ValueError escaped as a traceback
        with pytest.raises(ConfigError, match="thing options must look like key=value"):
            parse_options(f"p.csv?{query}", {"loop": int}, what="thing")


def test_replay_tracker_option_names_or_prefixes_the_recorded_ids():
    helix = open_source(f"replay:{ROOT / 'recordings' / 'demo_helix.csv'}?speed=0&tracker=helix")
    assert helix.tracker_ids == {"helix"}
    assert {s.tracker for s in helix} == {"helix"}
    hands = open_source(f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=0&tracker=p")
    assert hands.tracker_ids == {"p:left", "p:right"}
    assert len(list(hands)) == 1440
    with pytest.raises(ConfigError, match="replay source option tracker must be 1 to 32"):
        open_source(f"replay:{ROOT / 'recordings' / 'demo_helix.csv'}?tracker=a%2Cb")
