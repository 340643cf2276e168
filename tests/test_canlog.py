"""Replay of python-can logs: pacing with an injected clock, every log format, channel filter."""

from __future__ import annotations

import gzip
import re

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import can
import numpy as np

from adapters.canbus import open_url
from adapters.canlog import paced, read_log
from adapters.canmap import encode_sample, load_mapping, raw_mapping
from mlsstream.errors import ConfigError, InputError
from mlsstream.sample import Sample
from tests.canfixtures import helix, write_tracker_files


class FakeClock:
    """A monotonic clock that only moves when slept on; ``late`` adds a wake-up delay."""

    def __init__(self, late=None):
        self.now = 100.0
        self.late = late or (lambda: 0.0)
        self.requests: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, delay: float) -> None:
        self.requests.append(delay)
        self.now += delay + self.late()


def write_log(path, frames):
    with can.Logger(str(path)) as writer:
        for f in frames:
            writer.on_message_received(f)
    return path


def irregular_frames(rng, n=100, *, mapping=None, channel=None):
    """Frames of a helix with seeded irregular gaps of 1 to 20 ms."""
    mapping = mapping or raw_mapping("int16mm")
    t = 1_700_000_000.0 + np.cumsum(rng.uniform(0.001, 0.020, n))
    out = []
    for i, ti in enumerate(t):
        (f,) = encode_sample(mapping, Sample(float(ti), helix(n)[i][1]), counter=i)
        f.channel = channel
        out.append(f)
    return out


def test_original_timing_with_absolute_deadlines(tmp_path, rng):
    frames = irregular_frames(rng)
    path = write_log(tmp_path / "rig.log", frames)
    # the wake-ups are late by 0..3 ms each, as on a loaded machine
    late = np.random.default_rng(7).uniform(0.0, 0.003, 1000)
    clock = FakeClock(late=iter(late).__next__)
    source = open_url(
        f"log:{path}?raw=int16mm&speed=1", pace_clock=clock.clock, pace_sleep=clock.sleep
    )
    arrivals, times = [], []
    for s in source:
        arrivals.append(clock.now)
        times.append(s.t)
    original = np.array([f.timestamp for f in frames])
    assert times == pytest.approx(list(original), abs=1e-6)  # candump keeps us timestamps
    arrivals = np.array(arrivals)
    ideal = arrivals[0] + (original - original[0])
    lag = arrivals - ideal
    # never early, late only by the last wake-up: no drift accumulates over 100 frames
    assert lag.min() >= -1e-9
    assert lag.max() <= 0.003 + 1e-9
    gaps = np.diff(arrivals) - np.diff(original)
    assert np.abs(gaps).max() < 0.0035  # inter-frame delays within a few ms
    assert source.stats.good == 100
    assert source.samples.emitted == 100


def test_speed_scales_the_delays(tmp_path, rng):
    frames = irregular_frames(rng, 30)
    path = write_log(tmp_path / "rig.log", frames)
    clock = FakeClock()
    arrivals = [
        clock.now
        for _ in open_url(
            f"log:{path}?raw=int16mm&speed=4", pace_clock=clock.clock, pace_sleep=clock.sleep
        )
    ]
    original = np.array([f.timestamp for f in frames])
    assert np.diff(arrivals) == pytest.approx(np.diff(original) / 4, abs=1e-6)


def test_speed_zero_never_sleeps_and_max_gap_caps_pauses(tmp_path, rng):
    frames = irregular_frames(rng, 20)
    for f in frames[10:]:
        f.timestamp += 3600.0  # the logger was paused for an hour
    path = write_log(tmp_path / "rig.log", frames)
    clock = FakeClock()
    assert (
        len(
            list(
                open_url(
                    f"log:{path}?raw=int16mm&speed=0",
                    pace_clock=clock.clock,
                    pace_sleep=clock.sleep,
                )
            )
        )
        == 20
    )
    assert clock.requests == []
    start = clock.now
    samples = list(
        open_url(
            f"log:{path}?raw=int16mm&max_gap=0.5", pace_clock=clock.clock, pace_sleep=clock.sleep
        )
    )
    assert len(samples) == 20
    pause = frames[10].timestamp - frames[9].timestamp
    span = frames[-1].timestamp - frames[0].timestamp
    assert clock.now - start == pytest.approx(span - pause + 0.5, abs=1e-6)
    assert samples[10].t - samples[9].t > 3600  # sample times keep the recorded clock


def test_pipeline_accounts_for_samples_the_assembler_drops(tmp_path):
    """can_run.py: 10 split samples (19 frames: one Z lost, one sample stamped in the past)
    through ``mlsstream.pipeline.run``: the two dropped samples are in its rejected counts."""
    from mlsstream.pipeline import PassThroughSmoother, run
    from mlsstream.sinks import CallbackSink

    dbc, toml = write_tracker_files(tmp_path, "split")
    mapping = load_mapping(toml, dbc)
    frames = []
    for k, (t, p) in enumerate(helix(10)):
        part = encode_sample(mapping, Sample(t, p), counter=k)
        for f in part:
            f.timestamp = 999.0 if k == 7 else t  # sample 7 stamped in the past
        frames += part[:1] if k == 4 else part  # the Z frame of sample 4 lost on the bus
    path = write_log(tmp_path / "faults.log", frames)
    source = open_url(f"log:{path}?map={toml}&dbc={dbc}&speed=0")
    got = []
    stats = run(source, PassThroughSmoother(), [CallbackSink(got.append)])
    assert len(got) == stats.emitted == 8
    assert stats.rejected == {"incomplete": 1, "non_increasing_time": 1}
    assert stats.received == 10
    assert stats.balanced
    assert "received 10 = emitted 8 + rejected 2" in stats.summary()
    assert source.frames.received == source.frames.good == 19
    assert source.samples.received == 10


def test_paced_rejects_bad_arguments():
    with pytest.raises(ConfigError, match="speed must be >= 0"):
        paced([], -1.0)
    with pytest.raises(ConfigError, match="max_gap must be positive"):
        paced([], 1.0, max_gap=0)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".mf4"])
def test_every_log_format_drives_the_same_pipeline(tmp_path, suffix):
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    dbc, toml = write_tracker_files(tmp_path, "fd")  # CAN FD, float signals, device time
    mapping = load_mapping(toml, dbc)
    points = helix(40)
    frames = [f for t, p in points for f in encode_sample(mapping, Sample(t, p))]
    path = write_log(tmp_path / f"rig{suffix}", frames)
    source = open_url(f"log:{path}?map={toml}&dbc={dbc}&speed=0")
    samples = list(source)
    assert len(samples) == 40, source.stats
    for s, (t, p) in zip(samples, points, strict=True):
        assert s.t == pytest.approx(t, abs=1e-6)  # from the TimeUs signal, not the log clock
        assert s.position == pytest.approx(p, abs=1e-6)
    assert source.stats.rejected == {}


def test_channel_filter_counts_other_buses(tmp_path, rng):
    bus1 = irregular_frames(rng, 10, channel="can1")
    bus2 = irregular_frames(np.random.default_rng(3), 10, channel="can2")
    merged = sorted(bus1 + bus2, key=lambda f: f.timestamp)
    path = write_log(tmp_path / "two.log", merged)
    source = open_url(f"log:{path}?raw=int16mm&speed=0&channel=can2")
    samples = list(source)
    assert [s.t for s in samples] == pytest.approx([f.timestamp for f in bus2], abs=1e-6)
    assert source.stats.rejected == {"other_channel": 10}


def _two_bus_log(tmp_path, suffix, rng):
    """A log of frames on python-can's channels 0 and 1, as its writer stores them."""
    bus1 = irregular_frames(rng, 6, channel=0)
    bus2 = irregular_frames(np.random.default_rng(3), 6, channel=1)
    return bus2, write_log(
        tmp_path / f"two{suffix}", sorted(bus1 + bus2, key=lambda f: f.timestamp)
    )


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_vector_logs_keep_the_channel_numbers_they_record(tmp_path, rng, suffix):
    """Vector's ASC and BLF number channels from 1 (python-can's writer stores its channel
    1 as 2, and its reader gives 1 back): channel=2 keeps the frames the file records on
    channel 2, as CANalyzer shows them."""
    bus2, path = _two_bus_log(tmp_path, suffix, rng)
    assert b" 2  310 " in path.read_bytes() or suffix == ".blf"
    source = open_url(f"log:{path}?raw=int16mm&speed=0&channel=2")
    times = [s.t for s in source]
    expected = [f.timestamp for f in bus2]
    assert np.diff(times) == pytest.approx(np.diff(expected), abs=2e-6)  # bus 2's intervals
    assert source.stats.rejected == {"other_channel": 6}


#: Per text format: how to spoil one frame's line so that python-can's parser fails on it.
SPOIL = {
    ".log": lambda line: line.replace(b"#", b"#zz", 1),
    ".asc": lambda line: re.sub(rb" [0-9A-F]{2}(\s*)$", rb" ZZ\1", line),  # the last data byte
    ".trc": lambda line: re.sub(rb" [0-9A-F]{2}(\s*)$", rb" ZZ\1", line),
    ".csv": lambda line: line.replace(b",8,", b",Q,", 1),
}


@pytest.mark.parametrize(
    ("suffix", "gz"),
    [(".log", False), (".log", True), (".asc", False), (".asc", True), (".trc", False), (".csv", False)],
)
def test_a_malformed_text_log_line_is_counted_and_the_replay_goes_on(tmp_path, rng, suffix, gz):
    """A byte that is not UTF-8 and lines python-can's parser fails on (the first frame,
    two in a row, one later), written into a log by python-can's own writer, are counted as
    frame rejections; every other frame is read with the times python-can reads from the
    clean file (so the header given again to each new reader is the file's), the record
    counts add up, and without a counter each is an InputError naming the line."""
    frames = irregular_frames(rng, 16)
    clean = write_log(tmp_path / f"clean{suffix}", frames)
    expected = [m.timestamp for m in can.LogReader(clean)]
    assert len(expected) == 16
    lines = clean.read_bytes().splitlines(keepends=True)
    at = [i for i, line in enumerate(lines) if b"310" in line]  # the frames' lines
    assert len(at) == 16
    for k in (0, 6, 7, 12):
        lines[at[k]] = SPOIL[suffix](lines[at[k]])
    lines[at[3]] = lines[at[3]].replace(b"310", b"3\xb50", 1)  # not UTF-8
    data = b"".join(lines)
    path = tmp_path / (f"bad{suffix}.gz" if gz else f"bad{suffix}")
    path.write_bytes(gzip.compress(data) if gz else data)
    source = open_url(f"log:{path}?raw=int16mm&speed=0")
    samples = list(source)
    kept = [t for i, t in enumerate(expected) if i not in (0, 3, 6, 7, 12)]
    assert [s.t for s in samples] == pytest.approx(kept, abs=1e-6)
    assert source.frames.rejected == {"not_utf8": 1, "malformed_frame": 4}
    assert source.frames.received == 16 == source.frames.good + 5
    stats = source.stats
    assert stats.received == stats.good + sum(stats.rejected.values())
    first = at[0] + 1
    with pytest.raises(InputError, match=rf"bad{suffix}(\.gz)?:{first}: not a frame"):
        list(read_log(path))


def test_a_trc_frame_line_cut_short_is_counted_and_the_replay_goes_on(tmp_path, rng):
    """A TRC frame line with too few columns (python-can's reader logs it and skips it) is
    counted as a malformed frame like the other formats' bad lines; the frames after it are
    read with the header's times, and without a counter it is an InputError naming it."""
    frames = irregular_frames(rng, 8)
    clean = write_log(tmp_path / "clean.trc", frames)
    expected = [m.timestamp for m in can.LogReader(clean)]
    lines = clean.read_bytes().splitlines(keepends=True)
    at = [i for i, line in enumerate(lines) if b"310" in line]
    assert len(at) == 8
    lines[at[4]] = lines[at[4]].split(b"0310")[0] + b"0310\n"  # no direction, length or data
    path = tmp_path / "cut.trc"
    path.write_bytes(b"".join(lines))
    source = open_url(f"log:{path}?raw=int16mm&speed=0")
    assert [s.t for s in source] == pytest.approx(expected[:4] + expected[5:], abs=1e-6)
    assert source.frames.rejected == {"malformed_frame": 1}
    assert source.frames.received == 8 == source.frames.good + 1
    with pytest.raises(InputError, match=rf"cut\.trc:{at[4] + 1}: not a frame .*too few columns"):
        list(read_log(path))


def test_a_long_run_of_comments_before_the_first_frame_is_kept_only_in_part(
    tmp_path, rng, monkeypatch
):
    """The lines before a text log's first frame are kept to give again to a new reader,
    up to canlog.PREAMBLE_LINES: a TRC header followed by more comment lines than that
    still replays the frames after a bad line with the header's times and columns."""
    from adapters import canlog

    monkeypatch.setattr(canlog, "PREAMBLE_LINES", 30)
    frames = irregular_frames(rng, 10)
    clean = write_log(tmp_path / "clean.trc", frames)
    expected = [m.timestamp for m in can.LogReader(clean)]
    lines = clean.read_bytes().splitlines(keepends=True)
    at = [i for i, line in enumerate(lines) if b"310" in line]
    assert at[0] < 30  # the header alone fits
    lines[at[5]] = SPOIL[".trc"](lines[at[5]])
    path = tmp_path / "chatty.trc"
    path.write_bytes(b"".join(lines[: at[0]] + [b";   note\n"] * 50 + lines[at[0] :]))
    rejected: list[str] = []
    got = [m.timestamp for m in read_log(path, reject=rejected.append)]
    assert got == pytest.approx(expected[:5] + expected[6:], abs=1e-6)
    assert rejected == ["malformed_frame"]


def test_a_fault_in_a_text_logs_header_is_an_input_error_naming_the_file(tmp_path, rng):
    """A TRC 2.1 file without its column list: no line is to blame, so the replay stops with
    the file named (after counting the lines no reader could take)."""
    clean = write_log(tmp_path / "clean.trc", irregular_frames(rng, 5))
    path = tmp_path / "headless.trc"
    path.write_text(
        "".join(x for x in clean.read_text().splitlines(keepends=True) if "COLUMNS" not in x)
    )
    rejected: list[str] = []
    with pytest.raises(InputError, match=r"headless\.trc: malformed CAN log: .*no column information"):
        list(read_log(path, reject=rejected.append))
    assert rejected == ["malformed_frame"] * 5


def _flipped_blf(tmp_path, rng):
    path = tmp_path / "damaged.blf"
    with can.Logger(str(tmp_path / "clean.blf")) as writer:
        for frame in irregular_frames(rng, 2000):
            writer.on_message_received(frame)
    data = bytearray((tmp_path / "clean.blf").read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside a zlib-compressed block of frames
    path.write_bytes(bytes(data))
    return path, r"damaged\.blf: damaged CAN log: zlib\.error"


def _cut_gzip(tmp_path, rng):
    data = gzip.compress(write_log(tmp_path / "clean.log", irregular_frames(rng, 500)).read_bytes())
    path = tmp_path / "cut.log.gz"
    path.write_bytes(data[: len(data) // 2])
    return path, r"cut\.log\.gz: damaged CAN log: EOFError"


def _split_trc_columns(tmp_path, rng):
    text = write_log(tmp_path / "clean.trc", irregular_frames(rng, 5)).read_text()
    path = tmp_path / "split.trc"
    path.write_text(text.replace(",T,", ",\n;T,", 1))  # the column list cut in two
    return path, r"split\.trc: malformed CAN log: KeyError"


@pytest.mark.parametrize("damage", [_flipped_blf, _cut_gzip, _split_trc_columns])
def test_a_damaged_log_file_is_an_input_error_naming_it(tmp_path, rng, damage):
    """A damaged compressed block (BLF, gzip cut short) or a header python-can trips on with
    an error other than ValueError (a TRC column list cut in two: KeyError) is an InputError
    naming the file, not a traceback from inside python-can."""
    path, message = damage(tmp_path, rng)
    with pytest.raises(InputError, match=message):
        list(open_url(f"log:{path}?raw=int16mm&speed=0"))


def test_missing_or_unknown_log_is_input_error(tmp_path):
    with pytest.raises(InputError, match="CAN log not found"):
        open_url(f"log:{tmp_path / 'none.log'}?raw=int16mm")
    (tmp_path / "x.foo").write_text("")
    with pytest.raises(InputError, match="unsupported CAN log format"):
        read_log(tmp_path / "x.foo")


def test_a_recorded_rig_drives_a_live_bus_source(tmp_path, rng):
    """send_log(paced(read_log(...))) onto the virtual bus gives the live source the same
    samples as decoding the log directly."""
    import uuid

    from adapters.canlog import send_log

    dbc, toml = write_tracker_files(tmp_path, "counted")
    mapping = load_mapping(toml, dbc)
    frames = [
        f
        for i, (t, p) in enumerate(helix(30))
        for f in encode_sample(mapping, Sample(t, p), counter=i)
    ]
    path = write_log(tmp_path / "rig.blf", frames)
    direct = list(open_url(f"log:{path}?map={toml}&dbc={dbc}&speed=0"))
    channel = f"mls-{uuid.uuid4().hex[:8]}"
    clock = FakeClock()
    with (
        open_url(f"virtual/{channel}?map={toml}&dbc={dbc}&idle_timeout=0.3") as live,
        can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as tx,
    ):
        sent = send_log(paced(read_log(path), 1.0, clock=clock.clock, sleep=clock.sleep), tx)
        samples = list(live)
    assert sent == 60
    assert samples == direct
    assert clock.now - 100.0 == pytest.approx(frames[-1].timestamp - frames[0].timestamp)


def test_two_can_logs_with_one_tracker_id_are_refused_before_reading(tmp_path, rng):
    """CanSource declares its id (the mapping's), so a clash stops the run at start."""
    from mlsstream.pipeline import PassThroughSmoother, TrackerClashError, run
    from mlsstream.sinks import CallbackSink

    path = write_log(tmp_path / "rig.log", irregular_frames(rng, 5))
    same = [open_url(f"log:{path}?raw=int16mm&speed=0") for _ in range(2)]
    got = []
    with pytest.raises(TrackerClashError, match="both give tracker '0'"):
        run(same, PassThroughSmoother(), [CallbackSink(got.append)])
    assert got == []
    named = [open_url(f"log:{path}?raw=int16mm&speed=0&tracker={n}") for n in ("a", "b")]
    stats = run(named, PassThroughSmoother(), [CallbackSink(got.append)])
    assert stats.emitted == 10
    assert stats.balanced
    assert sorted({s.tracker for s in got}) == ["a", "b"]
