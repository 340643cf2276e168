"""Polhemus Liberty/Patriot and Fastrak: encoders, framers, faults, fuzzing, pty and set-up commands."""

from __future__ import annotations

import itertools
import struct
import threading
from collections import Counter

import pytest

pytest.importorskip("serial")

from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.framing import RecordError, decode_all
from adapters.polhemus import (
    PolhemusDecoder,
    encode_fastrak_binary,
    encode_liberty,
    format_fastrak_ascii,
    parse_fastrak_ascii,
    parse_liberty,
    setup_commands,
)
from adapters.serialport import SerialSource
from mlsstream.errors import ConfigError
from tests.fakes import (
    Collector,
    PtyDevice,
    feed_checking_finite,
    pieces,
    random_cuts,
    reconnect_over_pty,
    stream_over_pty,
)

F32 = 1e-6  # float32 keeps about 7 digits: metres through inches


def test_liberty_record_layout_matches_protocols_md():
    rec = encode_liberty(3, (0.254, -0.0254, 0.0), quaternion=(1, 0, 0, 0), timestamp_ms=1234)
    assert len(rec) == 41  # 8 + 12 + 16 + 4 + 1, VRPN's report length
    assert rec[:2] == b"LY"
    assert struct.unpack_from("<h", rec, 0)[0] == 0x594C
    assert rec[2] == 3
    assert struct.unpack_from("<h", rec, 6)[0] == 33
    assert struct.unpack_from("<3f", rec, 8) == pytest.approx((10.0, -1.0, 0.0))
    assert struct.unpack_from("<I", rec, 36)[0] == 1234
    assert rec[40:] == b" "
    assert encode_liberty(1, (0, 0, 0), preamble=b"PA")[:2] == b"PA"
    assert struct.unpack_from("<h", b"PA", 0)[0] == 0x4150


@pytest.mark.parametrize(("units", "scale"), [("in", 0.0254), ("cm", 0.01)])
def test_units_to_metres(units, scale):
    rec = encode_liberty(1, (0.5, 0.25, -1.0), units=units)
    raw = struct.unpack_from("<3f", rec, 8)
    assert raw == pytest.approx((0.5 / scale, 0.25 / scale, -1.0 / scale), rel=1e-6)
    parsed = parse_liberty(rec, units=units)
    assert parsed.position_m == pytest.approx((0.5, 0.25, -1.0), abs=F32)


def test_fastrak_ascii_example_from_protocols_md():
    line = b"01   12.34  -5.60   7.00  90.00  -1.50   0.25"
    rec = parse_fastrak_ascii(line)
    assert rec.position_m == pytest.approx((12.34 * 0.0254, -5.60 * 0.0254, 7.00 * 0.0254))
    assert rec.orientation == (90.0, -1.5, 0.25)
    assert len(line) + 2 == 47


def test_setup_commands_follow_the_manuals():
    assert setup_commands("liberty", "in", (2, 7, 8, 0), 1) == [
        b"F1\r",
        b"U0\r",
        b"O*,2,7,8,0\r",
        b"C\r",
    ]
    assert setup_commands("fastrak-ascii", "cm", (2, 4, 1), 1) == [b"F", b"u", b"O1,2,4,1\r", b"C"]


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (encode_liberty(17, (0, 0, 0)), "bad_station"),
        (encode_liberty(1, (0, 0, 0))[:-1], "bad_length"),
        (encode_liberty(1, (0, 0, 0), items=(2, 7, 0)), "bad_length"),
        (encode_liberty(1, (0, 0, 0))[:-1] + b"X", "bad_terminator"),
        (encode_liberty(1, (float("nan"), 0, 0)), "non_finite"),
        (encode_liberty(1, (25.0, 0, 0)), "out_of_range"),
    ],
)
def test_bad_liberty_frames(frame, reason):
    with pytest.raises(RecordError) as info:
        parse_liberty(frame)
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("variant", "encode", "bad", "reason"),
    [
        ("liberty", encode_liberty, (25.0, 0, 0), "out_of_range"),  # beyond max_abs_m = 20
        ("liberty", encode_liberty, (float("nan"), 0, 0), "non_finite"),
        ("fastrak", encode_fastrak_binary, (float("nan"), 0, 0), "non_finite"),
        ("fastrak", encode_fastrak_binary, (0, 25.0, 0), "out_of_range"),
    ],
)
def test_each_well_framed_record_with_bad_values_counts_once(variant, encode, bad, reason):
    """A run of complete, well-framed records is not a run of garbage: one rejection each."""
    stamp = {"timestamp_ms": 1} if variant == "liberty" else {}
    recs = [encode(1, (0.1, 0, 0), **stamp)]
    for k in range(100):
        recs.append(encode(1, bad, **({"timestamp_ms": 2 + k} if stamp else {})))
    recs.append(encode(1, (0.2, 0, 0), **({"timestamp_ms": 200} if stamp else {})))
    out = decode_all(PolhemusDecoder(variant=variant), [b"".join(recs)])
    assert [s.x for s in out.samples] == pytest.approx([0.1, 0.2], abs=F32)
    assert out.rejects == [reason] * 100
    # line noise while hunting for a record still counts once per run
    noisy = b"".join(recs[:1]) + b"\x13\x88noise\xff" * 10 + b"".join(recs[-1:])
    assert decode_all(PolhemusDecoder(variant=variant), [noisy]).rejects == ["garbage"]


@pytest.mark.parametrize("field", [b"   12_4", b"  1_0.0", b"   -1_2"])
def test_fastrak_ascii_refuses_underscores_in_numbers(field):
    """float() reads 12_4 as 124 (3.15 m); the CSV contract and this one refuse it."""
    line = format_fastrak_ascii(1, (0.1, 0.2, 0.3))[:-2]
    bad = line[:3] + field + line[10:]
    with pytest.raises(RecordError) as info:
        parse_fastrak_ascii(bad)
    assert info.value.reason == "not_numeric"
    out = decode_all(PolhemusDecoder(variant="fastrak-ascii"), [bad + b"\r\n"])
    assert (out.samples, out.rejects) == ([], ["not_numeric"])


def liberty_faults(n_good: int = 60, preamble: bytes = b"LY"):
    """A Liberty stream with every injected fault; returns (bytes, good samples, expected)."""
    parts, good, expected = [], [], Counter()
    faults = [
        (b"\x13\x88random\xff\x00", "garbage"),  # line noise
        # a stray preamble: its "station" is the next record's 'L' (76), the region's reason
        (b"\x00LY", "bad_station"),
        (encode_liberty(9, (0.1, 0, 0))[:20], "bad_terminator"),  # truncated; next frame follows
        (encode_liberty(1, (0.1, 0, 0))[:6] + b"\x10\x00" + bytes(16), "bad_length"),
        (encode_liberty(1, (float("nan"), 0, 0), timestamp_ms=10**6), "non_finite"),
        (encode_liberty(1, (99.0, 0, 0), timestamp_ms=10**6), "out_of_range"),
        (encode_liberty(1, (0, 0, 0), timestamp_ms=1, error=ord("E")), "device_error"),
        (encode_liberty(2, (0, 0, 0), timestamp_ms=0), "non_increasing_time"),
    ]
    for i in range(n_good):
        station = 1 + i % 2
        pos = (0.3 + 0.001 * i, -0.2, 0.05 * station)
        parts.append(encode_liberty(station, pos, timestamp_ms=100 + 4 * i, preamble=preamble))
        good.append(((100 + 4 * i) / 1000, pos, str(station)))
        if i % 5 == 4:
            frame, reason = faults[(i // 5) % len(faults)]
            parts.append(frame)
            expected[reason] += 1
    return b"".join(parts), good, expected


def check(samples, good):
    assert [(s.t, s.tracker) for s in samples] == [(t, tr) for t, _, tr in good]
    for s, (_, pos, _) in zip(samples, good, strict=True):
        assert s.position == pytest.approx(pos, abs=F32)


def test_liberty_faults_counted_in_any_split(rng):
    data, good, expected = liberty_faults()
    for _ in range(5):
        chunks = random_cuts(data, rng, 50)
        out = decode_all(PolhemusDecoder(), chunks)
        check(out.samples, good)
        assert Counter(out.rejects) == expected


def test_patriot_preamble_and_centimetres():
    recs = [
        encode_liberty(1, (0.01 * k, 0, 0), units="cm", preamble=b"PA", timestamp_ms=k)
        for k in range(1, 6)
    ]
    out = decode_all(PolhemusDecoder(units="cm", stations=2), [b"".join(recs)])
    assert [s.x for s in out.samples] == pytest.approx([0.01 * k for k in range(1, 6)], abs=F32)


def test_liberty_without_timestamp_uses_host_time_and_wraps_ms_counter():
    dec = PolhemusDecoder(items=(2, 0))
    out = dec.feed(encode_liberty(1, (0, 0, 0), items=(2, 0)) * 3, 50.0)
    assert next(s.t for s in out.samples) == 50.0
    assert all(
        b > a
        for a, b in zip([s.t for s in out.samples], [s.t for s in out.samples][1:], strict=False)
    )
    dec = PolhemusDecoder()
    stamps = [2**32 - 8, 2**32 - 4, 0, 4]
    out = dec.feed(b"".join(encode_liberty(1, (0, 0, 0), timestamp_ms=s) for s in stamps), 0.0)
    assert [s.t for s in out.samples] == [
        (2**32 - 8) / 1e3,
        (2**32 - 4) / 1e3,
        2**32 / 1e3,
        (2**32 + 4) / 1e3,
    ]


def fastrak_binary_faults(n_good: int = 50):
    parts, good, expected = [], [], Counter()
    faults = [
        (b"\x55\xaa\x00noise", "garbage"),
        (encode_fastrak_binary(1, (0.1, 0, 0))[:-1] + b"!", "bad_terminator"),
        (encode_fastrak_binary(1, (float("nan"), 0, 0)), "non_finite"),
        (encode_fastrak_binary(1, (0.1, 0, 0), status=b"E"), "device_error"),
    ]
    for i in range(n_good):
        pos = (0.2 + 0.002 * i, 0.1, -0.1)
        parts.append(encode_fastrak_binary(1 + i % 4, pos))
        good.append((1 + i % 4, pos))
        if i % 4 == 3:
            frame, reason = faults[(i // 4) % len(faults)]
            parts.append(frame)
            expected[reason] += 1
    return b"".join(parts), good, expected


def test_fastrak_binary_faults_counted(rng):
    data, good, expected = fastrak_binary_faults()
    chunks = random_cuts(data, rng, 40)
    out = decode_all(PolhemusDecoder(variant="fastrak"), chunks, t_read=7.0)
    assert [s.tracker for s in out.samples] == [str(st_) for st_, _ in good]
    for s, (_, pos) in zip(out.samples, good, strict=True):
        assert s.position == pytest.approx(pos, abs=F32)
    assert Counter(out.rejects) == expected


@pytest.mark.parametrize("corruption", [0xFF000000, 0x01000000])
def test_a_corrupted_liberty_timestamp_is_rejected_and_shifts_nothing(corruption):
    """F1 records carry no checksum: a timestamp with high bits set (+4278 s, +16.8 s) ran
    ahead of the host time by far more than a read's worth; it was taken, and the next good
    record looked like a wrap of the ms counter (+49.7 days for every later time) or a
    restarted clock.  It is rejected as time_jump and the times after it are the device's."""
    stamps = [1000 + 4 * k for k in range(8)]
    stamps[3] |= corruption
    dec = PolhemusDecoder()
    out = decode_all(dec, [encode_liberty(1, (0, 0, 0), timestamp_ms=s) for s in stamps], 5.0)
    assert [s.t for s in out.samples] == pytest.approx(
        [(1000 + 4 * k) / 1e3 for k in range(8) if k != 3]
    )
    assert out.rejects == ["time_jump"]
    assert dec._times.restarts == 0


def test_fastrak_ascii_faults_counted():
    recs = [
        format_fastrak_ascii(1 + k % 2, (0.01 * k, 0.02, -0.03), euler_deg=(k, 0, 0))
        for k in range(20)
    ]
    bad = [
        (b"01   12.34  -5.60\r\n", "bad_length"),  # truncated
        (b"05   12.34  -5.60   7.00  90.00  -1.50   0.25\r\n", "bad_station"),
        (b"01   12.34    nan   7.00  90.00  -1.50   0.25\r\n", "non_finite"),
        (b"01   12.34  -5.6x   7.00  90.00  -1.50   0.25\r\n", "not_numeric"),
        (b"\x00\xff" * 200 + b"\r\n", "line_too_long"),
    ]
    data = b"".join(recs[:10]) + b"".join(b for b, _ in bad) + b"junk" + b"".join(recs[10:])
    out = decode_all(
        PolhemusDecoder(variant="fastrak-ascii"),
        [data[i : i + 13] for i in range(0, len(data), 13)],
    )
    assert [s.x for s in out.samples] == pytest.approx(
        [round(0.01 * k / 0.0254, 2) * 0.0254 for k in range(20)]
    )
    # the junk in front of record 10 is cut off and counted; so is a record that lost its
    # CRLF in front of the next one (a line longer than a record)
    assert Counter(out.rejects) == Counter(r for _, r in bad) + Counter(garbage=1)
    joined = decode_all(PolhemusDecoder(variant="fastrak-ascii"), [recs[0][:-2] + recs[1]])
    assert [s.tracker for s in joined.samples] == ["2"]
    assert joined.rejects == ["garbage"]


def test_fastrak_ascii_line_longer_than_a_record_with_none_at_its_end_counts_once():
    """A line protocol rejects each bad line once: a long line of text (a device message,
    line noise) was counted twice, garbage for its head and bad_station for its tail; a
    record cut short in front of a whole one is still garbage plus the record."""
    rec = format_fastrak_ascii(1, (0.1, 0.2, 0.3))
    noise = b"ERROR: command not recognised, see manual page 57 for the list\r\n"
    out = decode_all(PolhemusDecoder(variant="fastrak-ascii"), [noise, rec[:20] + rec, noise])
    assert len(out.samples) == 1
    assert out.rejects == ["bad_length", "garbage", "bad_length"]


# --------------------------------------------------------------------------- fuzzing


@settings(max_examples=300, deadline=None)
@given(
    data=st.binary(max_size=2000),
    split=st.integers(1, 64),
    variant=st.sampled_from(["liberty", "fastrak", "fastrak-ascii"]),
)
def test_fuzz_arbitrary_bytes_never_raise(data, split, variant):
    feed_checking_finite(PolhemusDecoder(variant=variant), pieces(data, split))


_pos = st.tuples(*[st.floats(-2.0, 2.0, width=32)] * 3)


@settings(max_examples=200, deadline=None)
@given(
    positions=st.lists(_pos, min_size=1, max_size=6),
    garbage=st.lists(st.binary(max_size=100), min_size=1, max_size=7),
    split=st.integers(1, 50),
)
def test_fuzz_every_liberty_record_in_garbage_is_found(positions, garbage, split):
    parts = []
    for i, pos in enumerate(positions):
        parts += [garbage[i % len(garbage)], encode_liberty(1, pos, timestamp_ms=i + 1)]
    parts.append(garbage[-1])
    data = b"".join(parts)
    out = decode_all(PolhemusDecoder(), pieces(data, split))
    assert [s.t for s in out.samples] == [(i + 1) / 1000 for i in range(len(positions))]


@settings(max_examples=200, deadline=None)
@given(
    positions=st.lists(_pos, min_size=1, max_size=6),
    garbage=st.lists(st.binary(max_size=100), min_size=1, max_size=7),
)
def test_fuzz_every_fastrak_record_in_garbage_is_found(positions, garbage):
    parts = []
    for i, pos in enumerate(positions):
        parts += [garbage[i % len(garbage)], encode_fastrak_binary(1, pos)]
    parts.append(garbage[-1])
    out = decode_all(PolhemusDecoder(variant="fastrak"), [b"".join(parts)])
    got = [s.position for s in out.samples]
    assert len(got) >= len(positions)
    # every record is found (a false start in garbage could add one, never remove one)
    want = [tuple(p * 0.0254 / 0.0254 for p in pos) for pos in positions]
    it = iter(got)
    assert all(any(g == pytest.approx(w, abs=F32) for g in it) for w in want)


@settings(max_examples=200, deadline=None)
@given(
    positions=st.lists(st.tuples(*[st.floats(-0.5, 0.5)] * 3), min_size=1, max_size=6),
    garbage=st.lists(st.binary(max_size=100), min_size=1, max_size=7),
    split=st.integers(1, 50),
)
def test_fuzz_every_fastrak_ascii_record_in_garbage_is_found(positions, garbage, split):
    # a line protocol: each record starts a fresh line (garbage on its own lines)
    parts = []
    for i, pos in enumerate(positions):
        parts += [garbage[i % len(garbage)], b"\n", format_fastrak_ascii(1 + i % 4, pos)]
    parts.append(garbage[-1])
    data = b"".join(parts)
    dec = PolhemusDecoder(variant="fastrak-ascii")
    out = decode_all(dec, pieces(data, split))
    got = [(s.tracker, s.position) for s in out.samples]
    want = [str(1 + i % 4) for i in range(len(positions))]
    assert [t for t, _ in got] == want
    for (_, g), pos in zip(got, positions, strict=True):
        assert g == pytest.approx(pos, abs=0.006 * 0.0254)  # 0.01 inch resolution


# --------------------------------------------------------------------------- real pyserial on a pty


def test_pty_liberty_round_trip_with_faults(tmp_path):
    data, good, expected = liberty_faults(150)
    samples, src = stream_over_pty(tmp_path, PolhemusDecoder(), data)
    check(samples, good)
    assert src.stats.rejected == expected


def test_pty_fastrak_binary_round_trip(tmp_path):
    data, good, expected = fastrak_binary_faults(80)
    samples, src = stream_over_pty(tmp_path, PolhemusDecoder(variant="fastrak"), data)
    assert [s.tracker for s in samples] == [str(st_) for st_, _ in good]
    assert src.stats.rejected == expected


def test_pty_reconnection_resends_setup(tmp_path):
    first = b"".join(encode_liberty(1, (0.1, 0, 0), timestamp_ms=k) for k in range(1, 11))
    second = b"".join(encode_liberty(1, (0.2, 0, 0), timestamp_ms=k) for k in range(11, 21))
    dec = PolhemusDecoder(setup=True)
    samples, src, _ = reconnect_over_pty(tmp_path, dec, first + first[:17], second, 10, 20)
    assert [round(s.t * 1000) for s in samples] == list(range(1, 21))
    assert src.stats.reconnects == 1
    assert src.stats.rejected == Counter(truncated=1)


def test_pty_reconnection_to_a_reset_device_re_bases_its_timestamps(tmp_path):
    """The Liberty's timestamp restarts when it is reset: the stream goes on, times increase."""
    first = b"".join(encode_liberty(1, (0.1, 0, 0), timestamp_ms=10 * k) for k in range(1, 11))
    second = b"".join(encode_liberty(1, (0.2, 0, 0), timestamp_ms=10 * k) for k in range(1, 11))
    samples, src, waits = reconnect_over_pty(tmp_path, PolhemusDecoder(), first, second, 10, 20)
    times = [s.t for s in samples]
    assert [s.x for s in samples] == pytest.approx([0.1] * 10 + [0.2] * 10, abs=F32)
    assert times[:10] == [k / 100 for k in range(1, 11)]
    assert all(b > a for a, b in itertools.pairwise(times))
    # re-based on the host clock: the gap spans the time the device was away
    assert times[10] - times[9] >= sum(waits[:3])
    assert [round(b - a, 6) for a, b in itertools.pairwise(times[10:])] == [0.01] * 9
    assert src.stats.rejected == {}
    assert (src.stats.reconnects, src.stats.clock_restarts) == (1, 1)


def test_device_receives_setup_commands_then_streams(tmp_path):
    """A fake Liberty that only streams after it saw F1, U1, the O-list and C."""
    dev = PtyDevice(tmp_path)
    dec = PolhemusDecoder(units="cm", setup=True, stations=2)
    got_commands = []

    def device():
        got_commands.append(dev.read_until(b"C\r"))
        dev.write(
            b"".join(
                encode_liberty(2, (0.01 * k, 0, 0), units="cm", timestamp_ms=k)
                for k in range(1, 31)
            )
        )

    thread = threading.Thread(target=device, daemon=True)
    thread.start()
    src = SerialSource(dev.path, dec, command_gap=0.0)
    col = Collector(src)
    assert col.wait_count(30)
    samples = col.stop()
    thread.join(10)
    dev.unplug(drain=False)
    assert got_commands == [b"F1\rU1\rO*,2,7,8,0\rC\r"]
    assert [s.x for s in samples] == pytest.approx([0.01 * k for k in range(1, 31)], abs=F32)
    assert {s.tracker for s in samples} == {"2"}


def test_a_tracker_name_keeps_the_stations_of_two_units_apart():
    """Two Liberty units both report station 1: ``tracker=NAME`` prefixes each unit's ids."""
    record = encode_liberty(1, (0.1, 0.0, 0.0), timestamp_ms=1)
    ids = [
        decode_all(PolhemusDecoder.from_options(opts), [record]).samples[0].tracker
        for opts in ({}, {"tracker": "left_unit"})
    ]
    assert ids == ["1", "left_unit:1"]
    with pytest.raises(ConfigError, match="tracker"):
        PolhemusDecoder.from_options({"tracker": "a b"})


def test_a_device_reset_after_24_days_up_is_no_wrap_of_the_ms_counter():
    """Raw timestamps above 2**31 ms, then a reset to 0: the step back was taken for a wrap
    (last - new > 2**31), every later time 49.7 days (2**32 ms) ahead and one record lost
    as time_jump.  A wrap steps forward about as far as the host clock went; a reset is a
    restart for the time gate, within a connection and after a reconnection."""
    up = 2**31 + 1000
    before = [up + 4 * k for k in range(5)]
    after = [4 * k for k in range(1, 8)]
    # within a connection: one read per record, host time advancing 4 ms a record
    dec = PolhemusDecoder()
    times, rejects = [], []
    for i, stamp in enumerate(before + after):
        out = dec.feed(encode_liberty(1, (0, 0, 0), timestamp_ms=stamp), 100.0 + 0.004 * i)
        times += [s.t for s in out.samples]
        rejects += out.rejects
    assert rejects == ["non_increasing_time"]  # the first time after the reset: a candidate
    assert len(times) == 11
    assert all(b > a for a, b in itertools.pairwise(times))
    assert times[-1] - times[0] < 1.0  # re-based on the host clock, not 2**32 ms ahead
    # after a reconnection (flush): the counter starts afresh
    dec = PolhemusDecoder()
    first = dec.feed(b"".join(encode_liberty(1, (0, 0, 0), timestamp_ms=s) for s in before), 10.0)
    dec.flush(11.0)
    again = dec.feed(b"".join(encode_liberty(1, (0, 0, 0), timestamp_ms=s) for s in after), 12.0)
    assert again.rejects == []
    t = [s.t for s in first.samples + again.samples]
    assert all(b > a for a, b in itertools.pairwise(t))
    assert t[-1] - t[0] < 10.0
    # a true wrap stays one: 2**32 - 4 then 0, 4 ms of host time apart
    dec = PolhemusDecoder()
    wrap = [dec.feed(encode_liberty(1, (0, 0, 0), timestamp_ms=s), 5.0 + 0.004 * i).samples[0].t
            for i, s in enumerate((2**32 - 4, 0, 4))]  # fmt: skip
    assert wrap == [(2**32 - 4) / 1e3, 2**32 / 1e3, (2**32 + 4) / 1e3]
