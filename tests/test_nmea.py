"""NMEA GGA: parser, ENU conversion, gpsd's real captures and reference decodes, pty tests."""

from __future__ import annotations

import json
import math
import threading
from collections import Counter

import numpy as np
import pytest

pytest.importorskip("serial")
pytest.importorskip("pynmea2")
pymap3d = pytest.importorskip("pymap3d")

import itertools
import random

from hypothesis import example, given, settings
from hypothesis import strategies as st

from adapters.csvlines import xor_checksum
from adapters.framing import RecordError, decode_all
from adapters.nmea import NmeaDecoder, format_gga, parse_gga
from adapters.serialcapture import PtyPlayer, chunks_from_bytes
from adapters.serialport import SerialSource, open_url
from mlsstream.errors import ConfigError
from tests.fakes import (
    Collector,
    feed_checking_finite,
    pieces,
    random_cuts,
    reconnect_over_pty,
    stream_over_pty,
)

EXAMPLE = (
    "$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,278.161,M,-31.442,M,6.6,0133*6A"
)


def sentence(body: str) -> str:
    """``$body*HH`` with a correct checksum (so that only the tested fault is present)."""
    return f"${body}*{xor_checksum(body.encode()):02X}"


def test_worked_example_from_protocols_md():
    fix = parse_gga(EXAMPLE)
    assert fix.lat_deg == pytest.approx(41 + 34.49795459 / 60, abs=1e-12)
    assert fix.lon_deg == pytest.approx(-(93 + 45.03431408 / 60), abs=1e-12)
    assert fix.height_m == pytest.approx(246.719)
    assert fix.quality == 2
    assert fix.talker == "GN"
    assert fix.time_of_day == pytest.approx(13 * 3600 + 28 * 60 + 19.6)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (EXAMPLE[:-2] + "6B", "bad_checksum"),
        (EXAMPLE[:-3], "missing_checksum"),
        (sentence("GPGGA,,,,,,0,00,99.99,,,,,,"), "no_fix"),
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,0,08,0.9,545.4,M,46.9,M,,"), "no_fix"),
        (sentence("GPGGA,120000.00,,N,,E,1,08,0.9,545.4,M,46.9,M,,"), "no_fix"),
        (
            sentence("GPRMC,120000.00,A,4807.038,N,01131.000,E,0.0,0.0,010120,,,A"),
            "unused_sentence",
        ),
        (
            sentence("GPGGA,120000.00,4867.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            "out_of_range",
        ),
        (
            sentence("GPGGA,120000.00,9107.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            "out_of_range",
        ),
        (
            sentence("GPGGA,120000.00,4807.038,N,19131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            "out_of_range",
        ),
        (
            sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,9e9,M,46.9,M,,"),
            "out_of_range",
        ),
        (sentence("GPGGA,120000.00,nan,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (sentence("GPGGA,120000.00,48nan,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "non_finite"),
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,nan,M,46.9,M,,"), "non_finite"),
        (sentence("GPGGA,120000.00,4807.038,X,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,,M,46.9,M,,"), "no_altitude"),
        (sentence("GPGGA,,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "no_time"),
        (sentence("GPGGA,12xx00.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        # pynmea2 hands back a field it cannot convert as text: counted, never a ValueError
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,X,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (
            sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1.5,08,0.9,545.4,M,46.9,M,,"),
            "bad_field",
        ),
        (
            sentence("GPGGA,120000.00,4807.038,N,01131.000,E,-1,08,0.9,545.4,M,46.9,M,,"),
            "bad_field",
        ),
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,-,M,46.9,M,,"), "bad_field"),
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,5e,M,46.9,M,,"), "bad_field"),
        # GGA defines both unit fields as M (metres): anything else would be taken for metres
        (
            sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,1789.4,F,46.9,M,,"),
            "bad_units",
        ),
        (sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,,46.9,M,,"), "bad_units"),
        (
            sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,153.9,F,,"),
            "bad_units",
        ),
    ],
)
def test_bad_sentences_name_their_reason(text, reason):
    with pytest.raises(RecordError) as info:
        parse_gga(text)
    assert info.value.reason == reason


@settings(max_examples=200, deadline=None)
@given(
    lat=st.floats(-89.99, 89.99),
    lon=st.floats(-179.99, 179.99),
    alt=st.floats(-400, 9000),
    sep=st.floats(-100, 100),
    tod=st.floats(0, 86399.99),
    talker=st.sampled_from(["GP", "GN", "GL", "GA", "GB"]),
)
@example(lat=0.0, lon=0.0, alt=0.0, sep=0.0, tod=0.005, talker="GP")  # an exact half centisecond
@example(lat=0.0, lon=0.0, alt=0.0, sep=0.0, tod=86399.995, talker="GP")  # rounds to midnight
def test_format_then_parse_round_trip(lat, lon, alt, sep, tod, talker):
    fix = parse_gga(format_gga(tod, lat, lon, alt, geoid_sep_m=sep, talker=talker).decode().strip())
    assert fix.lat_deg == pytest.approx(lat, abs=1e-9)  # 8 decimals of minutes
    assert fix.lon_deg == pytest.approx(lon, abs=1e-9)
    assert fix.height_m == pytest.approx(alt + round(sep, 3), abs=1e-3)
    assert fix.talker == talker
    # hhmmss.ss: the nearest centisecond (either neighbour at an exact half), modulo a day
    apart = (fix.time_of_day - tod) % 86400.0
    assert min(apart, 86400.0 - apart) <= 0.005 + 1e-6
    assert fix.time_of_day * 100 == pytest.approx(round(fix.time_of_day * 100), abs=1e-6)


def test_enu_check_values_and_origin_at_first_fix():
    dec = NmeaDecoder()
    rows = [
        format_gga(100.0, 56.0, 10.0, 50.0),
        format_gga(101.0, 56.0 + 1e-5, 10.0, 50.0),
        format_gga(102.0, 56.0, 10.0, 51.0),
    ]
    out = dec.feed(b"".join(rows), 0.0)
    assert [s.t for s in out.samples] == [100.0, 101.0, 102.0]
    assert out.samples[0].position == (0.0, 0.0, 0.0)
    e, n, _u = out.samples[1].position
    assert n == pytest.approx(1.113, abs=1e-3)
    assert abs(e) < 1e-6
    assert out.samples[2].position == pytest.approx((0.0, 0.0, 1.0), abs=1e-6)


def test_heights_in_feet_are_counted_not_taken_for_metres():
    feet = sentence("GPGGA,000002.00,0100.000,N,00200.000,E,1,08,0.9,1640.4,F,,,,")
    no_sep_unit = sentence("GPGGA,000003.00,0100.000,N,00200.000,E,1,08,0.9,503.0,M,,,,")
    dec = NmeaDecoder()
    out = dec.feed(
        format_gga(1.0, 1.0, 2.0, 500.0, geoid_sep_m=None)
        + f"{feet}\r\n{no_sep_unit}\r\n".encode(),
        0.0,
    )
    assert [s.t for s in out.samples] == [1.0, 3.0]  # no separation: its unit field is moot
    assert out.samples[1].z == pytest.approx(3.0, abs=1e-6)
    assert out.rejects == ["bad_units"]


def test_ellipsoidal_height_uses_the_geoid_separation():
    dec = NmeaDecoder(origin=(41.0, -93.0, 0.0))
    s = dec.feed(format_gga(1.0, 41.0, -93.0, 278.161, geoid_sep_m=-31.442), 0.0).samples[0]
    assert s.z == pytest.approx(246.719, abs=1e-6)


@pytest.mark.parametrize(
    ("origin", "words"),
    [
        ("95,0,0", ["origin", "latitude", "-90 to 90"]),
        ("-90.5,0,0", ["origin", "latitude", "-90 to 90"]),
        ("48,181,0", ["origin", "longitude", "-180 to 180"]),
        ("48,-540,0", ["origin", "longitude", "-180 to 180"]),
        ("nan,11,0", ["origin", "finite"]),
        ("48,11,inf", ["origin", "finite"]),
    ],
)
def test_origin_off_the_globe_is_refused_by_url_and_by_constructor(origin, words):
    with pytest.raises(ConfigError) as info:
        open_url(f"loop://?protocol=nmea&origin={origin}")
    assert all(w in str(info.value) for w in words), str(info.value)
    with pytest.raises(ConfigError) as info:
        NmeaDecoder(origin=tuple(float(v) for v in origin.split(",")))
    assert all(w in str(info.value) for w in words), str(info.value)
    assert NmeaDecoder(origin=(-90.0, 180.0, -50.0)).enu.origin == (-90.0, 180.0, -50.0)


def test_time_unwraps_across_midnight_and_quality_gate():
    dec = NmeaDecoder(qualities={4, 5})
    data = b"".join(
        [
            format_gga(86399.8, 1.0, 2.0, 3.0, quality=4),
            format_gga(86399.9, 1.0, 2.0, 3.0, quality=1),  # excluded quality
            format_gga(0.1, 1.0, 2.0, 3.0, quality=5),
        ]
    )
    out = dec.feed(data, 0.0)
    assert [round(s.t, 6) for s in out.samples] == [86399.8, 86400.1]
    assert out.rejects == ["quality_excluded"]


def test_the_day_after_a_night_without_a_fix_is_counted_from_the_host_time():
    """14 h without a fix (no-fix sentences only, from 18:00 to 08:00): the next fixes are
    the next day's, found from the host time since the last fix; by the time of day alone
    (a drop of more than 12 h) they were taken for the same day and all rejected."""
    fix = lambda tod, q=1: format_gga(tod, 48.0, 11.0, 500.0, quality=q)
    dec = NmeaDecoder()
    assert len(dec.feed(fix(64800) + fix(64801), 0.0).samples) == 2
    night = b"".join(fix((64802 + k) % 86400, 0) for k in range(0, 50400, 600))
    assert set(dec.feed(night, 100.0).rejects) == {"no_fix"}
    out = dec.feed(fix(28800) + fix(28801) + fix(43200), 50400.0)
    assert out.rejects == []
    assert [s.t for s in out.samples] == pytest.approx([115200.0, 115201.0, 129600.0])


def test_mixing_sentences_with_and_without_separation_is_refused():
    dec = NmeaDecoder()
    out = dec.feed(
        format_gga(1.0, 1.0, 2.0, 3.0, geoid_sep_m=40.0)
        + format_gga(2.0, 1.0, 2.0, 3.0, geoid_sep_m=None),
        0.0,
    )
    assert len(out.samples) == 1
    assert out.rejects == ["inconsistent_geoid_separation"]


def fault_stream(n_good: int = 60) -> tuple[bytes, list[float], Counter]:
    parts, times, expected = [], [], Counter()
    faults = [
        (EXAMPLE[:-2].encode() + b"00\r\n", "bad_checksum"),
        (format_gga(5.0, 1.0, 2.0, 3.0)[:30], "truncated"),  # cut, next sentence follows
        (b"\xb5\x62\x01\x22\x14\x00" + bytes(range(200, 240)), "garbage"),  # UBX-like binary
        (sentence("GPGGA,,,,,,0,00,99.99,,,,,,").encode() + b"\r\n", "no_fix"),
        (b"$GPGGA," + b"9" * 300 + b"\r\n", "line_too_long"),
        (sentence("GNGSA,A,3,01,02,,,,,,,,,,,1.0,1.0,1.0").encode() + b"\r\n", "unused_sentence"),
        (format_gga(0.5, 1.0, 2.0, 3.0), "non_increasing_time"),
    ]
    for i in range(n_good):
        t = 1000.0 + 0.1 * i
        parts.append(
            format_gga(
                t,
                41.5 + 1e-6 * i,
                -93.75 - 1e-6 * i,
                270.0 + 0.01 * i,
                geoid_sep_m=-31.4,
                quality=4,
                talker="GN",
            )
        )
        times.append(round(t, 2))
        if i % 6 == 5:
            fault, reason = faults[(i // 6) % len(faults)]
            parts.append(fault)
            expected[reason] += 1
    return b"".join(parts), times, expected


def test_decoder_counts_every_fault_in_any_split(rng):
    data, times, expected = fault_stream()
    for _ in range(5):
        chunks = random_cuts(data, rng, 40)
        out = decode_all(NmeaDecoder(), chunks)
        assert [round(s.t, 2) for s in out.samples] == times
        assert Counter(out.rejects) == expected


# --------------------------------------------------------------------------- fuzzing


def test_unparsable_quality_is_counted_and_the_live_stream_goes_on():
    src = open_url("loop://?protocol=nmea")
    try:
        src.write(format_gga(3600.0, 48.0, 11.0, 500.0))
        src.write(
            sentence("GPGGA,010001.00,4800.0000,N,01100.0000,E,X,08,0.9,500.0,M,47.0,M,,").encode()
            + b"\r\n"
        )
        src.write(format_gga(3602.0, 48.0, 11.0, 500.0))
        stream = iter(src)
        assert [next(stream).t, next(stream).t] == [3600.0, 3602.0]
        assert src.stats.good == 2
        assert src.stats.rejected == Counter(bad_field=1)
    finally:
        src.close()


#: What a corrupted field may turn into: digits, signs, letters pynmea2 and NMEA use, blanks,
#: and commas (which shift the fields behind them).
FUZZ_ALPHABET = "0123456789.-+eENSWMFXxnaif ,"


def mutated_gga(rnd: random.Random, i: int) -> bytes:
    """A GGA sentence with 1 to 3 fields replaced by random text, with a correct checksum."""
    good = format_gga(1000.0 + i, 48.0 + 1e-6 * i, 11.0, 500.0, geoid_sep_m=47.0, quality=4)
    fields = good[1 : good.index(b"*")].decode().split(",")
    for _ in range(rnd.randint(1, 3)):
        k = rnd.randrange(1, len(fields))
        fields[k] = "".join(rnd.choice(FUZZ_ALPHABET) for _ in range(rnd.randint(0, 6)))
    return (sentence(",".join(fields)) + "\r\n").encode()


def test_fuzz_checksummed_mutations_through_loop_are_each_a_fix_or_a_counted_rejection():
    """Every sentence that passes the checksum either yields a fix or is counted once by
    reason: a field pynmea2 could not convert used to raise ValueError out of the source."""
    rnd = random.Random(2024)
    n = 3000
    data = b"".join(
        format_gga(1000.0 + i, 48.0, 11.0, 500.0, geoid_sep_m=47.0)
        if i % 4 == 0
        else mutated_gga(rnd, i)
        for i in range(n)
    )
    src = open_url("loop://?protocol=nmea")
    got = Collector(src)
    try:
        for k in range(0, len(data), 1024):  # loop:// holds 4096 bytes
            if got.done.is_set():
                break
            src.write(data[k : k + 1024])
        got.wait_for(lambda _: src.bytes_read >= len(data))
    finally:
        samples = got.stop()
    assert src.bytes_read == len(data)
    assert all(s.is_finite for s in samples)
    assert src.stats.received == n  # one fix or one rejection per sentence
    assert src.stats.good == len(samples) >= n // 4
    assert src.stats.received == src.stats.good + sum(src.stats.rejected.values())
    assert src.stats.rejected["bad_field"] > 100


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=2000), split=st.integers(1, 64))
def test_fuzz_arbitrary_bytes_never_raise(data, split):
    feed_checking_finite(NmeaDecoder(), pieces(data, split))


@settings(max_examples=200, deadline=None)
@given(
    fixes=st.lists(st.tuples(st.floats(-80, 80), st.floats(-170, 170)), min_size=1, max_size=6),
    garbage=st.lists(st.binary(max_size=120), min_size=1, max_size=7),
    split=st.integers(1, 50),
)
def test_fuzz_every_valid_sentence_in_garbage_is_found(fixes, garbage, split):
    # NMEA resynchronises on '$', so a sentence may follow garbage directly
    parts, expect = [], []
    for i, (lat, lon) in enumerate(fixes):
        parts += [garbage[i % len(garbage)], format_gga(10.0 + i, lat, lon, 100.0)]
        expect.append(10.0 + i)
    parts.append(garbage[-1])
    data = b"".join(parts)
    out = decode_all(NmeaDecoder(), pieces(data, split))
    assert [s.t for s in out.samples] == expect


# --------------------------------------------------------------------------- gpsd's real captures


def gpsd_reference(chk_path) -> list[tuple[str, list[dict]]]:
    """(GGA sentence, TPV reports gpsd emitted before the next GGA) pairs from a ``.chk`` file."""
    windows: list[tuple[str, list[dict]]] = []
    for line in chk_path.read_text().splitlines():
        if line.startswith("$") and line[3:6] == "GGA":
            windows.append((line, []))
        elif line.startswith("{") and windows:
            report = json.loads(line)
            if report.get("class") == "TPV" and "lat" in report:
                windows[-1][1].append(report)
    return windows


def test_nmea_rtk_log_matches_gpsd_reference_decode(shared_data):
    folder = shared_data("gpsd_serial")
    data = (folder / "nmea-rtk.log").read_bytes()
    windows = gpsd_reference(folder / "nmea-rtk.log.chk")
    assert len(windows) == 122
    dec = NmeaDecoder()
    out = decode_all(dec, [data[i : i + 512] for i in range(0, len(data), 512)])
    assert len(out.samples) == len(windows)
    # the comment header is the only non-sentence text; RMC sentences are unused
    assert Counter(out.rejects) == Counter(garbage=1, unused_sentence=122)
    lat0, lon0, h0 = dec.enu.origin
    checked = 0
    for sample, (gga, reports) in zip(out.samples, windows, strict=True):
        fix = parse_gga(gga)
        # back from local ENU to geodetic, through pymap3d's inverse
        lat, lon, h = pymap3d.enu2geodetic(*sample.position, lat0, lon0, h0)
        assert reports, gga
        for rep in reports:
            assert fix.lat_deg == pytest.approx(rep["lat"], abs=1e-7)
            assert fix.lon_deg == pytest.approx(rep["lon"], abs=1e-7)
            assert fix.height_m == pytest.approx(rep["altHAE"], abs=1e-3)
            assert lat == pytest.approx(rep["lat"], abs=1e-7)
            assert lon == pytest.approx(rep["lon"], abs=1e-7)
            assert h == pytest.approx(rep["altHAE"], abs=1e-3)
            checked += 1
    assert checked == 123
    times = [s.t for s in out.samples]
    assert all(b > a for a, b in itertools.pairwise(times))


def test_ublox_mixed_binary_and_nmea_resynchronises(shared_data):
    data = (shared_data("gpsd_serial") / "ublox-zed-f9p_hpg1.11.log").read_bytes()
    out = decode_all(NmeaDecoder(), [data[i : i + 1000] for i in range(0, len(data), 1000)])
    assert len(out.samples) == 655  # every GGA fix (SOURCE.md), none lost to the UBX frames
    assert out.rejects.count("garbage") > 600
    assert all(s.is_finite for s in out.samples)


def test_gpsd_capture_replayed_through_a_pty(shared_data):
    data = (shared_data("gpsd_serial") / "nmea-rtk.log").read_bytes()
    expected = decode_all(NmeaDecoder(), [data]).samples
    ready = threading.Event()
    chunks = chunks_from_bytes(data, baudrate=115200, chunk_size=97)
    player = PtyPlayer(chunks, speed=math.inf, ready=ready)
    src = SerialSource(player.path, "nmea", reconnect=False, on_open=ready.set)
    player.start()
    got = Collector(src).join()
    player.join(10)
    assert got == expected


# --------------------------------------------------------------------------- real pyserial on a pty


def test_pty_round_trip_with_faults(tmp_path):
    data, times, expected = fault_stream(120)
    samples, src = stream_over_pty(tmp_path, NmeaDecoder(), data)
    assert [round(s.t, 2) for s in samples] == times
    assert src.stats.rejected == expected
    assert src.stats.good == len(times)


def test_pty_reconnection(tmp_path):
    first = b"".join(format_gga(10.0 + i, 1.0, 2.0, 3.0) for i in range(8))
    second = b"".join(format_gga(20.0 + i, 1.0, 2.0 + 1e-6 * i, 3.0) for i in range(8))
    samples, src, _ = reconnect_over_pty(
        tmp_path, "nmea", first + first[:25] + b"\x00", second, 8, 16
    )
    assert [s.t for s in samples] == [10.0 + i for i in range(8)] + [20.0 + i for i in range(8)]
    assert src.stats.reconnects == 1
    assert src.stats.rejected == Counter(truncated=1)
    # the ENU origin survives the reconnection
    assert samples[8].position == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


@pytest.mark.parametrize(
    ("name", "segments"), [("bundg_zeus_9.log", 1), ("ublox-zed-f9p_hpg1.11.log", 1)]
)
def test_1hz_receiver_logs_are_smoothed_not_cut_into_single_fixes(shared_data, name, segments):
    """Real 1 Hz logs (a boat under way with a 3 s gap; a static antenna's wander). With
    limits in seconds only every fix, 1 s after the last, started a segment of its own and
    came out raw; the automatic limits follow the receiver's interval."""
    from mlsstream.offline import smooth_timed

    data = (shared_data("gpsd_serial") / name).read_bytes()
    fixes = decode_all(NmeaDecoder(), [data]).samples
    t = np.array([s.t for s in fixes])
    p = np.array([s.position for s in fixes])
    res = smooth_timed(t, p)
    assert res.counts["segments"] == segments
    assert res.params["limits"]["0"]["max_time_scale"] == pytest.approx(15.0)

    def second_differences(q: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum(np.diff(q, 2, axis=0) ** 2, axis=1))))

    assert second_differences(res.points) < 0.9 * second_differences(p)
    assert np.linalg.norm(res.points - p, axis=1).max() < 0.5  # metres: follows the fixes


def test_a_fix_sent_again_after_a_reconnection_is_rejected_not_a_clock_restart():
    """GGA times are UTC: a receiver's clock never restarts, so an old fix after a
    reconnection is non_increasing_time and the fixes after it keep their own times."""
    dec = NmeaDecoder()
    assert [s.t for s in dec.feed(format_gga(3600.0, 48.0, 11.0, 500.0), 10.0).samples] == [3600.0]
    dec.flush(11.0)  # the port went away and came back
    again = dec.feed(format_gga(3600.0, 48.0, 11.0, 500.0) + format_gga(3601.0, 48.0, 11.0, 500.0), 12.0)
    assert again.rejects == ["non_increasing_time"]
    assert [s.t for s in again.samples] == [3601.0]
