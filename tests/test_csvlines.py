"""CSV line protocol: pure parser, stream decoder, fuzzing, and real pyserial on a pty."""

from __future__ import annotations

from collections import Counter

import pytest

pytest.importorskip("serial")

import itertools

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adapters.csvlines import CsvDecoder, format_line, parse_csv_line, xor_checksum
from adapters.framing import Decoded, RecordError, decode_all
from adapters.serialport import open_url
from tests.fakes import (
    feed_checking_finite,
    pieces,
    random_cuts,
    reconnect_over_pty,
    stream_over_pty,
)


def test_checksum_matches_the_documented_example():
    line = b"0.008333,0.1012,-0.0031,1.2040,1*10"
    rec = parse_csv_line(line, checksum="required")
    assert rec.t == pytest.approx(0.008333)
    assert rec.position == pytest.approx((0.1012, -0.0031, 1.2040))
    assert rec.tracker == "1"
    assert xor_checksum(b"0.008333,0.1012,-0.0031,1.2040,1") == 0x10


@pytest.mark.parametrize(
    ("units", "scale"), [("m", 1.0), ("mm", 1e-3), ("cm", 1e-2), ("in", 0.0254)]
)
def test_units_round_trip(units, scale):
    line = format_line(1.25, (0.5, -0.25, 2.0), "w", units=units, precision=9)
    rec = parse_csv_line(line.rstrip(b"\r\n"), scale=scale)
    assert rec.position == pytest.approx((0.5, -0.25, 2.0), abs=1e-9)
    assert rec.t == 1.25


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (b"1,2", "bad_field_count"),
        (b"1,2,3,4,5,6", "bad_field_count"),
        (b"0.1,a,2,3", "not_numeric"),
        (b"0.1,1_000,2,3", "not_numeric"),
        (b"0.1,nan,2,3", "non_finite"),
        (b"0.1,1,inf,3", "non_finite"),
        (b"0.1,1e9,2,3", "out_of_range"),
        (b"0.1,1,2,3,bad id!", "bad_id"),
        (b"0.1,1,2,3*00", "bad_checksum"),
        (b"0.1,1,2,3*zz", "bad_checksum"),
        (b"0.1,\xff,2,3", "not_ascii"),
        # numbers, never a header, however much they look like names
        (b"nan,nan,nan", "non_finite"),
        (b"NaN,NaN,NaN,NaN", "non_finite"),
        (b"inf,INF,Infinity", "non_finite"),
    ],
)
def test_malformed_lines_name_their_reason(line, reason):
    with pytest.raises(RecordError) as info:
        parse_csv_line(line)
    assert info.value.reason == reason


def test_checksum_modes():
    good = format_line(0.1, (1.0, 2.0, 3.0), checksum=True).strip()
    plain = format_line(0.1, (1.0, 2.0, 3.0)).strip()
    assert parse_csv_line(good, checksum="required") is not None
    assert parse_csv_line(plain, checksum="auto") is not None
    with pytest.raises(RecordError, match="missing_checksum"):
        parse_csv_line(plain, checksum="required")


def test_tracker_ids_may_hold_underscores_and_dots():
    rec = parse_csv_line(b"0.1,1,2,3,left_hand.2")
    assert rec.tracker == "left_hand.2"


@pytest.mark.parametrize("line", [b"", b"   ", b"# comment", b"t,x,y,z", b"time, x, y, z, id"])
def test_comments_blank_and_header_lines_are_skipped(line):
    assert parse_csv_line(line) is None


def test_a_line_of_names_is_rejected_where_no_header_is_expected():
    with pytest.raises(RecordError) as info:
        parse_csv_line(b"ERR,NO,FIX", skip_header=False)
    assert info.value.reason == "unexpected_header"


def test_nan_lines_over_loop_are_counted_not_taken_for_headers():
    src = open_url("loop://?protocol=csv")
    try:
        # (the first data line of a connection waits for the next one: see CsvDecoder.feed)
        src.write(b"nan,nan,nan\nNaN,NaN,NaN,wand\n0.1,0.2,0.3\n0.2,0.2,0.3\n")
        assert next(iter(src)).position == (0.1, 0.2, 0.3)
        # four fields are t,x,y,z: "wand" is a z that is not a number
        assert src.stats.rejected == Counter(non_finite=1, not_numeric=1)
        assert src.stats.received >= 3
    finally:
        src.close()


def test_one_header_before_the_data_then_a_line_of_names_is_counted():
    dec = CsvDecoder()
    out = dec.feed(b"# boot\n\x8fnoise\nt,x,y,z\n0.1,1,2,3\nERR,NO,FIX\nt,x,y,z\n0.2,1,2,3\n", 0.0)
    assert [s.t for s in out.samples] == [0.1, 0.2]
    assert out.rejects == ["not_ascii", "unexpected_header", "unexpected_header"]
    assert dec.feed(b"x,y,z\nERR,NO,FIX\n", 0.0).rejects == ["unexpected_header"] * 2
    # a reconnection (the device may have rebooted): one header is expected again
    out = dec.flush(0.0)
    out.extend(dec.feed(b"t,x,y,z\nt,x,y,z\n0.3,1,2,3\n", 0.0))
    out.extend(dec.flush(0.0))  # the new connection's first line was held for the next
    assert [s.t for s in out.samples] == [0.3]
    assert out.rejects == ["unexpected_header"]


def test_with_checksums_required_the_header_is_still_skipped_without_a_count():
    """A header line carries no checksum: with checksum=required it is skipped as with
    auto (it was counted as missing_checksum), and a data line without one still is."""
    dec = CsvDecoder(checksum="required")
    data = b"t,x,y,z\r\n" + format_line(0.1, (1, 2, 3), checksum=True) + b"0.2,1,2,3\r\n"
    out = decode_all(dec, [data])
    assert [s.t for s in out.samples] == [0.1]
    assert out.rejects == ["missing_checksum"]


def test_host_time_when_the_line_has_none_and_times_stay_increasing():
    dec = CsvDecoder()
    out = dec.feed(b"1,2,3\n,4,5,6\n7,8,9\n", 100.0)
    assert [s.position for s in out.samples] == [(1, 2, 3), (4, 5, 6), (7, 8, 9)]
    times = [s.t for s in out.samples]
    assert times[0] == 100.0
    assert all(b > a for a, b in itertools.pairwise(times))
    assert all(t - 100.0 < 1e-9 for t in times)


def fault_stream(n_good: int = 40) -> tuple[bytes, list[tuple], Counter]:
    """Good lines interleaved with every kind of bad input; returns (bytes, good, expected rejects)."""
    good, parts, expected = [], [b"# device boot\r\n", b"t,x,y,z,id\r\n"], Counter()
    faults = [
        (b"0.5,1,2*7F\r\n", "bad_checksum"),
        (b"1.0,2.0,\r\n", "not_numeric"),  # truncated record
        (b"\x8f\x00\xfe\x13garbage\x07\r\n", "not_ascii"),  # random bytes
        (b"9.0,nan,0,0\r\n", "non_finite"),
        (b"9.0,1e12,0,0\r\n", "out_of_range"),
        (b"1" * 400 + b"\r\n", "line_too_long"),
        (b"0.0,0,0,0,a\r\n", "non_increasing_time"),  # tracker a went back in time
    ]
    for i in range(n_good):
        t = 0.01 * (i + 1)
        pos = (0.001 * i, -0.002 * i, 1.0 + 0.0005 * i)
        tracker = "a" if i % 2 else "b"
        parts.append(format_line(t, pos, tracker, units="mm", checksum=i % 3 == 0, precision=6))
        good.append((t, pos, tracker))
        if i % 5 == 4:
            line, reason = faults[(i // 5) % len(faults)]
            parts.append(line)
            expected[reason] += 1
    return b"".join(parts), good, expected


def check_samples(samples, good, abs_tol=1e-9):
    assert len(samples) == len(good)
    for s, (t, pos, tracker) in zip(samples, good, strict=True):
        assert s.t == pytest.approx(t)
        assert s.position == pytest.approx(pos, abs=abs_tol)
        assert s.tracker == tracker


def test_decoder_counts_every_fault_by_reason_in_any_split(rng):
    data, good, expected = fault_stream()
    for _ in range(5):
        chunks = random_cuts(data, rng, 30)
        out = decode_all(CsvDecoder(units="mm"), chunks)
        check_samples(out.samples, good)
        assert Counter(out.rejects) == expected


def test_partial_line_at_disconnect_is_counted_truncated():
    dec = CsvDecoder()
    assert not dec.feed(b"0.1,1,2,3\n0.2,1,", 0.0).samples  # the first line waits for the next
    end = dec.flush(0.0)
    assert end.rejects == ["truncated"]
    assert [s.t for s in end.samples] == [0.1]  # nothing came to contradict it
    assert [s.t for s in decode_all(dec, [b"0.3,1,2,3\n"]).samples] == [0.3]


def _csv_lines(times, x=0.1):
    return [format_line(t, (x, 0.2, 0.3)) for t in times]


@pytest.mark.parametrize(
    ("cut", "why"),
    [(5, "inside the time: 56789 s"), (13, "inside x: an x,y,z line, host-timed")],
)
def test_a_line_cut_by_the_port_opening_is_counted_and_holds_nothing_back(cut, why):
    """The port opened while a line was on the wire: its tail looks like a line of its own.
    It is counted (cut_line) and the lines after it are all taken; its time used to hold
    back every later line as non_increasing_time (until 15.8 h of device time, or for good
    when taken for a host-timed x,y,z line)."""
    lines = _csv_lines([123.456789 + 0.01 * k for k in range(50)])
    tail = lines[0][cut:]  # b"56789,0.100000,..." or b"00000,0.200000,0.300000"
    assert tail.count(b",") == (3 if cut == 5 else 2)
    out = decode_all(CsvDecoder(), [tail, *lines[1:]], t_read=4725.6)
    assert out.rejects == ["cut_line"]
    assert [s.t for s in out.samples] == pytest.approx([123.456789 + 0.01 * k for k in range(1, 50)])


def test_a_cut_line_is_judged_by_its_own_trackers_next_line_when_trackers_interleave():
    """Two trackers, the port opened inside tracker 1's line: the tail (t = 456789 s) was
    released by tracker 2's next line and taken, after which every tracker-1 line was
    non_increasing_time. It waits for tracker 1's next line, which shows it cut, and
    tracker 2's line waits with it: the arrival order is kept."""
    times = [123.456789 + 0.01 * k for k in range(20)]
    lines = [
        line
        for t in times
        for line in (
            format_line(t, (0.1, 0.2, 0.3), "1"),
            format_line(t + 0.005, (0.4, 0.5, 0.6), "2"),
        )
    ]
    out = decode_all(CsvDecoder(), [lines[0][4:], *lines[1:]], t_read=4725.6)
    assert out.rejects == ["cut_line"]
    expected = [(t + 0.005 * (k % 2), str(1 + k % 2)) for t in times for k in (0, 1)][1:]
    assert [s.tracker for s in out.samples] == [tracker for _, tracker in expected]
    assert [s.t for s in out.samples] == pytest.approx([t for t, _ in expected])


def test_lines_waiting_behind_a_held_first_line_are_bounded_and_all_given():
    """A held first line whose tracker sends nothing more: the other tracker's lines wait
    behind it only up to HELD_LINES_MAX, then all are taken, in arrival order; at the end
    of the stream the waiting ones are given too."""
    from adapters.csvlines import HELD_LINES_MAX

    first = format_line(1.0, (0.1, 0.2, 0.3), "quiet")
    others = [format_line(1.0 + 0.01 * k, (0.4, 0.5, 0.6), "busy") for k in range(1, 100)]
    dec = CsvDecoder()
    out = dec.feed(b"".join([first, *others[:HELD_LINES_MAX]]), 5.0)
    assert out.samples == []
    assert out.rejects == []
    out.extend(dec.feed(b"".join(others[HELD_LINES_MAX:]), 5.1))
    assert [s.tracker for s in out.samples] == ["quiet"] + ["busy"] * 99
    assert [s.t for s in out.samples] == pytest.approx([1.0 + 0.01 * k for k in range(100)])
    dec = CsvDecoder()
    out = decode_all(dec, [first, *others[:3]])
    assert [s.tracker for s in out.samples] == ["quiet", "busy", "busy", "busy"]


def test_a_cut_line_after_a_reconnection_is_not_taken_for_a_restarted_clock():
    """After 10 s away the device is back mid-line: the tail's small time ("0.100000" of
    "130.100000") would pass for a board reset and re-base every later time by 130 s; the
    next line, which continues the old clock, shows it is a cut line."""
    dec = CsvDecoder()
    first = decode_all(dec, _csv_lines([120.07, 120.08, 120.09]), t_read=50.0)
    out = dec.feed(b"".join([_csv_lines([130.1])[0][4:], *_csv_lines([130.11, 130.12])]), 60.0)
    assert [s.t for s in first.samples + out.samples] == [120.07, 120.08, 120.09, 130.11, 130.12]
    assert out.rejects == ["cut_line"]
    assert dec._times.restarts == 0


def test_a_clock_that_really_restarted_with_the_connection_is_still_rebased():
    """A board reset on reconnection (its clock starts again at 0.01 s): the first line is
    no cut one, since the next follows it; both are taken and re-based after the old ones."""
    dec = CsvDecoder()
    decode_all(dec, _csv_lines([120.08, 120.09]), t_read=50.0)
    out = decode_all(dec, _csv_lines([0.01, 0.02, 0.03]), t_read=60.0)
    assert out.rejects == []
    assert [round(s.t - 120.09, 6) for s in out.samples] == [10.0, 10.01, 10.02]
    assert dec._times.restarts == 1


def test_a_board_reset_with_the_port_open_costs_one_line_on_a_real_pty():
    """A microcontroller behind a USB-serial bridge resets (watchdog, brown-out): the port
    stays open and its clock starts again at 0.01 s. Every later line was rejected as
    non_increasing_time, so the live stream was dead until the port was reopened; the
    first line after the reset is rejected, the next ones are re-based after the old."""
    import os
    import threading
    import time

    from adapters.ptys import open_raw_pty
    from adapters.serialport import SerialSource

    master, path = open_raw_pty()
    ready = threading.Event()
    before = [100.0 + 0.01 * k for k in range(40)]
    after = [0.01 + 0.01 * k for k in range(60)]

    def device() -> None:
        ready.wait(5)
        time.sleep(0.2)  # past pyserial's flush of the input at open
        for t in before + after:
            os.write(master, format_line(t, (0.1, 0.2, 0.3)))
            time.sleep(0.002)
        time.sleep(0.3)
        os.close(master)

    threading.Thread(target=device, daemon=True).start()
    src = SerialSource(path, "csv", reconnect=False, on_open=ready.set)
    times = [s.t for s in src]
    assert src.stats.rejected == {"non_increasing_time": 1}
    assert src.stats.clock_restarts == 1
    assert len(times) == len(before) + len(after) - 1
    assert times[: len(before)] == before
    assert all(b > a for a, b in itertools.pairwise(times))
    # the new segment keeps the device's own spacing
    assert [b - a for a, b in itertools.pairwise(times[len(before) :])] == pytest.approx(
        [0.01] * (len(after) - 2)
    )


def test_a_single_stray_time_far_back_is_rejected_alone():
    """One line from the past (a glitch, no checksum) is not a restart: it is rejected and
    the lines after it keep their own times."""
    times = [100.0 + 0.01 * k for k in range(10)]
    lines = _csv_lines(times[:5]) + _csv_lines([3.0]) + _csv_lines(times[5:])
    out = decode_all(CsvDecoder(), lines, t_read=50.0)
    assert out.rejects == ["non_increasing_time"]
    assert [s.t for s in out.samples] == times


def _fed_line_by_line(dec, times, host0=50.0, dt=0.01):
    out = Decoded()
    for k, line in enumerate(_csv_lines(times)):
        out.extend(dec.feed(line, host0 + dt * k))
    out.extend(dec.flush(host0 + dt * len(times)))
    return out


def test_a_corrupted_time_far_ahead_is_rejected_and_holds_nothing_back():
    """A line without a checksum whose time lost a digit's worth (9123.46 for 123.46) runs
    ahead of the host time by far more than a read's worth: it is a time_jump, and the lines
    after it are taken (it used to be taken, and every later line was non_increasing_time)."""
    times = [123.4 + 0.01 * k for k in range(10)]
    times[4] += 9000.0
    out = _fed_line_by_line(CsvDecoder(), times)
    assert out.rejects == ["time_jump"]
    assert [s.t for s in out.samples] == pytest.approx(times[:4] + times[5:])


def test_a_device_clock_set_forward_costs_one_line():
    """The same jump followed by lines that follow it (the device's clock was set forward):
    the first of them is rejected, the next ones are taken."""
    times = [123.4 + 0.01 * k for k in range(5)] + [5000.0 + 0.01 * k for k in range(5)]
    out = _fed_line_by_line(CsvDecoder(), times)
    assert out.rejects == ["time_jump"]
    assert [s.t for s in out.samples] == pytest.approx(times[:5] + times[6:])


def test_device_times_after_host_timed_lines_start_a_clock_and_are_all_taken():
    """A device that sends ,x,y,z (host time) until its clock starts: its first device times
    (0.01 s...) are far below the host's (uptime, 4725 s) and were all non_increasing_time;
    its clock starting is a new clock segment, after the host-timed samples."""
    dec = CsvDecoder()
    host_lines = b"".join(b",0.1,0.2,0.3\n" for _ in range(3))
    out = dec.feed(host_lines, 4725.0)
    out.extend(decode_all(dec, _csv_lines([0.01, 0.02, 0.03]), t_read=4725.1))
    assert out.rejects == []
    times = [s.t for s in out.samples]
    assert len(times) == 6
    assert all(b > a for a, b in itertools.pairwise(times))
    assert times[3:] == pytest.approx([times[2] + 0.01, times[2] + 0.02, times[2] + 0.03])


def test_a_port_opened_in_the_middle_of_a_line_loses_that_line_only(tmp_path):
    """The same on a real pty: the first bytes the host reads are the tail of a line."""
    import os
    import threading
    import time

    from adapters.ptys import open_raw_pty
    from adapters.serialport import SerialSource

    master, path = open_raw_pty()
    ready = threading.Event()
    lines = _csv_lines([123.456789 + 0.01 * k for k in range(60)])

    def device() -> None:
        ready.wait(5)
        time.sleep(0.2)  # past pyserial's flush of the input at open
        os.write(master, lines[0][12:])
        for line in lines[1:]:
            os.write(master, line)
            time.sleep(0.002)
        time.sleep(0.3)
        os.close(master)

    threading.Thread(target=device, daemon=True).start()
    src = SerialSource(path, "csv", reconnect=False, on_open=ready.set)
    got = list(src)
    assert [s.t for s in got] == pytest.approx([123.456789 + 0.01 * k for k in range(1, 60)])
    assert src.stats.rejected == {"cut_line": 1}


# --------------------------------------------------------------------------- fuzzing

_lines = st.lists(
    st.tuples(
        st.floats(-100, 100, allow_nan=False),
        st.floats(-100, 100, allow_nan=False),
        st.floats(-100, 100, allow_nan=False),
    ),
    min_size=1,
    max_size=8,
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=2000), split=st.integers(1, 64))
def test_fuzz_arbitrary_bytes_never_raise(data, split):
    feed_checking_finite(CsvDecoder(max_line=64), pieces(data, split))


@settings(max_examples=200, deadline=None)
@given(positions=_lines, garbage=st.lists(st.binary(max_size=80), min_size=1, max_size=9))
def test_fuzz_every_valid_line_in_garbage_is_found(positions, garbage):
    # The line protocol resynchronises at line ends, so each record starts a fresh line.
    parts, good = [], []
    for i, pos in enumerate(positions):
        parts.append(garbage[i % len(garbage)] + b"\n")
        line = format_line(float(i + 1), pos, "k", checksum=True, precision=9)
        parts.append(line)
        good.append((float(i + 1), pos, "k"))
    parts.append(garbage[-1])
    out = decode_all(CsvDecoder(checksum="required"), [b"".join(parts)])
    check_samples(out.samples, good, abs_tol=1e-8)


# --------------------------------------------------------------------------- real pyserial on a pty


def test_pty_round_trip_with_splits_noise_and_faults(tmp_path):
    data, good, expected = fault_stream(200)
    samples, src = stream_over_pty(tmp_path, CsvDecoder(units="mm"), data)
    check_samples(samples, good)
    assert src.stats.rejected == expected
    assert src.stats.good == len(good)
    assert src.stats.received == len(good) + sum(expected.values())


def test_pty_reconnects_after_the_device_disappears(tmp_path):
    first = b"".join(format_line(0.1 * k, (k, 0, 0)) for k in range(1, 11))
    second = b"".join(format_line(0.1 * k, (k, 0, 0)) for k in range(11, 21))
    # half a line, then the cable is pulled
    samples, src, waits = reconnect_over_pty(tmp_path, "csv", first + b"1.5,9,9", second, 10, 20)
    assert [s.position[0] for s in samples] == list(range(1, 21))
    assert src.stats.reconnects == 1
    assert src.stats.rejected == Counter(truncated=1)
    assert waits[:3] == [0.01, 0.02, 0.04]
    assert max(waits) == 0.04


def test_pty_header_after_each_reconnect_is_skipped_a_mid_stream_one_counted(tmp_path):
    first = [format_line(0.1 * k, (k, 0, 0)) for k in range(1, 11)]
    second = b"".join(format_line(0.1 * k, (k, 0, 0)) for k in range(11, 21))
    first[5:5] = [b"ERR,NO,FIX\r\n", b"nan,nan,nan,nan\r\n"]  # the marker is occluded
    before = b"t,x,y,z\r\n" + b"".join(first)
    after = b"# rebooted\r\nt,x,y,z\r\n" + second
    samples, src, _ = reconnect_over_pty(tmp_path, "csv", before, after, 10, 20)
    assert [s.position[0] for s in samples] == list(range(1, 21))
    assert src.stats.reconnects == 1
    assert src.stats.rejected == Counter(unexpected_header=1, non_finite=1)
    assert src.stats.received == 22


@pytest.mark.parametrize("cut", [1, 4, 5, 7])
def test_a_cut_first_line_whose_time_falls_short_is_cut_not_the_good_line_after_it(cut):
    """The port opened inside '1.020000,1102.000000,...': its tail '.020000,1102...' (or
    '0000,1102...') reads as t = 0.02 (or 0) with the right x.  The next line, 1 s ahead
    of it on a host clock that moved 0.1 ms, was refused as time_jump and the cut line kept
    (test_device_sending_before_the_port_opens failed so, once in a while)."""
    decoder = CsvDecoder()
    line = format_line(1.02, (1102, 0, 0))
    out = decoder.feed(line[cut:], 100.0)
    got, rejects = list(out.samples), list(out.rejects)
    for k in range(103, 110):
        more = decoder.feed(format_line(0.01 * k, (1000 + k, 0, 0)), 100.0 + 1e-4 * (k - 102))
        got += more.samples
        rejects += more.rejects
    assert [round(s.position[0]) - 1000 for s in got] == list(range(103, 110))
    assert rejects == ["cut_line"]
