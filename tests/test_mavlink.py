"""MAVLink: pymavlink-encoded frames, our resynchronising framer, faults, fuzzing, pty tests."""

from __future__ import annotations

import itertools
import struct
from collections import Counter

import pytest

pytest.importorskip("serial")
pytest.importorskip("pymavlink")

from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.framing import decode_all
from adapters.mavlink import MavlinkDecoder, MavlinkEncoder
from mlsstream.errors import ConfigError
from tests.fakes import (
    feed_checking_finite,
    pieces,
    random_cuts,
    reconnect_over_pty,
    stream_over_pty,
)


def crc_x25(data: bytes) -> int:
    """CRC-16/MCRF4XX, bit by bit: the slow obvious reference."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
    return crc


@pytest.mark.parametrize(("version", "hlen"), [(1, 6), (2, 10)])
def test_frames_have_the_documented_layout_and_crc(version, hlen):
    enc = MavlinkEncoder(system=7, component=3, version=version)
    frame = enc.local_position_ned(1000, (1.0, 2.0, -3.0), (0.5, 0.0, 0.0))
    assert frame[0] == (0xFD if version == 2 else 0xFE)
    plen = frame[1]
    assert len(frame) == hlen + plen + 2
    assert frame[hlen - 5 if version == 2 else 3] == 7  # system id
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if version == 2 else frame[5]
    assert msgid == 32
    crc = crc_x25(frame[1 : hlen + plen] + bytes([185]))  # CRC_EXTRA of LOCAL_POSITION_NED
    assert struct.unpack_from("<H", frame, hlen + plen)[0] == crc
    assert struct.unpack_from("<Ifff", frame + bytes(40), hlen)[:4] == (1000, 1.0, 2.0, -3.0)


def test_decodes_both_messages_both_versions_and_enu():
    parts = []
    for version in (1, 2):
        enc = MavlinkEncoder(system=version, version=version)
        parts.append(enc.local_position_ned(2500, (1.0, 2.0, -3.0)))
        parts.append(enc.att_pos_mocap(4_000_000, (4.0, 5.0, -6.0)))
    out = decode_all(MavlinkDecoder(enu=True), [b"".join(parts)])
    assert out.rejects == []
    got = [(s.tracker, s.t, s.position) for s in out.samples]
    assert got == [
        ("1.1:local", 2.5, (2.0, 1.0, 3.0)),
        ("1.1:mocap", 4.0, (5.0, 4.0, 6.0)),
        ("2.1:local", 2.5, (2.0, 1.0, 3.0)),
        ("2.1:mocap", 4.0, (5.0, 4.0, 6.0)),
    ]
    ned = decode_all(MavlinkDecoder(messages=("ATT_POS_MOCAP",)), [b"".join(parts)])
    assert [s.position for s in ned.samples] == [(4.0, 5.0, -6.0)] * 2
    assert ned.rejects == ["unused_message"] * 2


def test_signed_frames_are_read():
    enc = MavlinkEncoder()
    enc._mav.signing.secret_key = bytes(32)  # pymavlink's signing state
    enc._mav.signing.sign_outgoing = True
    frame = enc.local_position_ned(10, (1.0, 2.0, 3.0))
    assert frame[2] & 1
    assert len(frame) == 10 + frame[1] + 2 + 13
    out = decode_all(MavlinkDecoder(), [frame + frame[:5]])
    assert [s.t for s in out.samples] == [0.01]
    assert out.rejects == ["truncated"]


def test_dialect_frames_count_once_each():
    """CRC-valid ArduPilot AHRS frames are frames (unused), not one run of unknown bytes."""
    from pymavlink.dialects.v20 import ardupilotmega

    apm = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=1)
    ahrs = [bytes(apm.ahrs_encode(0.01 * k, 0, 0, 1.0, 0, 0, 0).pack(apm)) for k in range(20)]
    assert ahrs[0][7] == 163  # AHRS: in ardupilotmega, not in common
    enc = MavlinkEncoder()
    first, last = enc.local_position_ned(1000, (1, 0, 0)), enc.local_position_ned(2000, (2, 0, 0))
    out = decode_all(MavlinkDecoder(), [first + b"".join(ahrs) + last])
    assert [s.x for s in out.samples] == [1.0, 2.0]
    assert out.rejects == ["unused_message"] * 20
    # a message id no dialect defines cannot be CRC-checked: still one run of unusable bytes
    undefined = bytes([0xFD, 5, 0, 0, 0, 1, 1, 0x99, 0x99, 0x09]) + bytes(7)
    out = decode_all(MavlinkDecoder(), [first + undefined * 20 + last])
    assert [s.x for s in out.samples] == [1.0, 2.0]
    assert out.rejects == ["unknown_message"]


def test_autopilot_reboot_re_bases_onto_the_host_clock():
    """time_boot_ms drops from 600 s to 2 s: one frame rejected, then the stream goes on."""
    enc = MavlinkEncoder()
    dec = MavlinkDecoder()
    got, rejects = [], []
    # before: 599.0 to 600.0 s on the autopilot's clock, read at host times 50.0 to 51.0;
    # then a reboot: 2.0 s, 2.1 s, ... read from host time 70.0 on
    stream = [(599_000 + 100 * k, 50.0 + 0.1 * k) for k in range(11)]
    stream += [(2_000 + 100 * k, 70.0 + 0.1 * k) for k in range(50)]
    for i, (ms, host) in enumerate(stream):
        out = dec.feed(enc.local_position_ned(ms, (i, 0, 0)), host)
        got += out.samples
        rejects += out.rejects
    assert rejects == ["non_increasing_time"]  # the first frame after the reboot
    assert [s.x for s in got] == [i for i in range(len(stream)) if i != 11]
    times = [s.t for s in got]
    assert times[:11] == pytest.approx([599.0 + 0.1 * k for k in range(11)])
    # the first re-based frame (read at 70.1) follows the last one (51.0) by the host
    # time between them; the device clock runs on from there
    assert times[11:] == pytest.approx([600.0 + 19.1 + 0.1 * k for k in range(49)])
    from adapters.framing import time_gates

    assert [g.restarts for g in time_gates(dec)] == [1]
    # a single stray old time is rejected and does not re-base the stream
    out = decode_all(
        MavlinkDecoder(),
        [enc.local_position_ned(ms, (0, 0, 0)) for ms in (600_000, 600_100, 2_000, 600_200)],
    )
    assert [s.t for s in out.samples] == [600.0, 600.1, 600.2]
    assert out.rejects == ["non_increasing_time"]


def fault_stream(n_good: int = 60):
    enc = MavlinkEncoder()
    parts, good, expected = [], [], Counter()

    def corrupt_crc(frame: bytes) -> bytes:
        return frame[:-1] + bytes([frame[-1] ^ 0x55])

    faults = [
        # a stray MAVLink 1 start byte (the verified pitfall): the next frame's bytes are
        # read as its header, so the reason depends on them
        (b"\xfe", "any"),
        (bytes([0x13, 0xFD, 0xFE, 0xFD, 0x00, 0x41]), "bad_flags"),  # binary noise
        (corrupt_crc(enc.local_position_ned(1, (0.5, 0.5, 0.5))), "bad_crc"),
        (enc.local_position_ned(2, (0.5, 0.5, 0.5))[:15], "bad_crc"),  # truncated; next follows
        (bytes([0xFD, 5, 0, 0, 0, 1, 1, 0x99, 0x99, 0x09]) + bytes(7), "unknown_message"),
        (enc.heartbeat(), "unused_message"),
        (enc.local_position_ned(3, (float("nan"), 0, 0)), "non_finite"),
        (enc.local_position_ned(4, (1e7, 0, 0)), "out_of_range"),
        (enc.local_position_ned(5, (0, 0, 0)), "non_increasing_time"),
    ]
    for i in range(n_good):
        pos = (0.1 * i, -0.05 * i, -1.0)
        parts.append(enc.local_position_ned(1000 + 10 * i, pos))
        good.append((1.0 + 0.01 * i, pos))
        if i % 6 == 5:
            frame, reason = faults[(i // 6) % len(faults)]
            parts.append(frame)
            expected[reason] += 1
    return b"".join(parts), good, expected


def assert_rejects(got: Counter, expected: Counter) -> None:
    """Exact counts, except that ``any`` stands for one framing failure of any reason."""
    fixed = Counter({k: v for k, v in expected.items() if k != "any"})
    rest = got - fixed
    assert got - rest == fixed
    assert rest.total() == expected["any"]
    assert set(rest) <= {"bad_length", "unknown_message", "bad_crc", "bad_flags"}


def check(samples, good):
    assert [round(s.t, 6) for s in samples] == [round(t, 6) for t, _ in good]
    for s, (_, pos) in zip(samples, good, strict=True):
        assert s.position == pytest.approx(pos, abs=1e-6)


def test_faults_counted_in_any_split(rng):
    data, good, expected = fault_stream(90)
    for _ in range(5):
        chunks = random_cuts(data, rng, 60)
        out = decode_all(MavlinkDecoder(), chunks)
        check(out.samples, good)
        assert_rejects(Counter(out.rejects), expected)


def test_binary_noise_with_start_bytes_loses_no_frame(rng):
    """pymavlink's stream parser lost 49 of 50 frames behind a stray 0xFE; this framer none."""
    enc = MavlinkEncoder()
    parts = []
    for i in range(50):
        noise = rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype="uint8").tobytes()
        parts += [b"\xfe" + noise, enc.local_position_ned(i + 1, (i, 0, 0))]
    out = decode_all(MavlinkDecoder(), [b"".join(parts)])
    assert [s.x for s in out.samples] == list(range(50))


def test_a_false_start_at_the_end_does_not_hide_complete_frames():
    enc = MavlinkEncoder()
    frames = [enc.att_pos_mocap(k, (k, 0, 0)) for k in range(1, 3)]
    # a header claiming a full 120-byte ATT_POS_MOCAP payload, then two shorter real frames
    data = bytes([0xFD, 120, 0, 0, 0, 1, 1, 138, 0, 0]) + b"".join(frames)
    dec = MavlinkDecoder()
    assert dec.feed(data, 0.0).samples == []  # waiting for the claimed 132 bytes
    out = dec.flush(0.0)
    assert [s.x for s in out.samples] == [1.0, 2.0]
    assert out.rejects == ["truncated"]


# --------------------------------------------------------------------------- fuzzing


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=2000), split=st.integers(1, 64))
def test_fuzz_arbitrary_bytes_never_raise(data, split):
    feed_checking_finite(MavlinkDecoder(), pieces(data, split))


@settings(max_examples=200, deadline=None)
@given(
    xs=st.lists(st.floats(-100, 100, width=32), min_size=1, max_size=6),
    garbage=st.lists(st.binary(max_size=100), min_size=1, max_size=7),
    split=st.integers(1, 50),
    version=st.sampled_from([1, 2]),
)
def test_fuzz_every_frame_in_garbage_is_found(xs, garbage, split, version):
    enc = MavlinkEncoder(version=version)
    parts = []
    for i, x in enumerate(xs):
        parts += [garbage[i % len(garbage)], enc.local_position_ned(i + 1, (x, 1.0, 2.0))]
    parts.append(garbage[-1])
    data = b"".join(parts)
    out = decode_all(MavlinkDecoder(), pieces(data, split))
    assert [s.t for s in out.samples] == [(i + 1) / 1000 for i in range(len(xs))]
    assert [s.x for s in out.samples] == xs


# --------------------------------------------------------------------------- real pyserial on a pty


def test_pty_round_trip_with_faults(tmp_path):
    data, good, expected = fault_stream(150)
    samples, src = stream_over_pty(tmp_path, MavlinkDecoder(), data)
    check(samples, good)
    assert_rejects(src.stats.rejected, expected)


def test_pty_reconnection(tmp_path):
    enc = MavlinkEncoder()
    first = b"".join(enc.local_position_ned(k, (k, 0, 0)) for k in range(1, 11))
    second = b"".join(enc.local_position_ned(k, (k, 0, 0)) for k in range(11, 21))
    samples, src, _ = reconnect_over_pty(tmp_path, "mavlink", first + first[:9], second, 10, 20)
    assert [s.x for s in samples] == list(range(1, 21))
    assert src.stats.reconnects == 1
    assert src.stats.rejected == Counter(truncated=1)


def test_pty_reconnection_after_a_reboot_keeps_the_stream(tmp_path):
    """The autopilot rebooted while unplugged: time_boot_ms starts again, nothing is lost."""
    enc = MavlinkEncoder()
    first = b"".join(enc.local_position_ned(600_000 + k, (k, 0, 0)) for k in range(1, 11))
    second = b"".join(enc.local_position_ned(100 + k, (k, 0, 0)) for k in range(11, 21))
    samples, src, _ = reconnect_over_pty(tmp_path, "mavlink", first, second, 10, 20)
    assert [s.x for s in samples] == list(range(1, 21))
    times = [s.t for s in samples]
    assert all(b > a for a, b in itertools.pairwise(times))
    assert src.stats.rejected == {}
    assert (src.stats.reconnects, src.stats.clock_restarts) == (1, 1)


def test_tlog_round_trip_read_by_pymavlink_and_replayed(tmp_path):
    """Our .tlog is what pymavlink's own log reader expects; its frames decode offline."""
    from pymavlink import mavutil

    from adapters.mavlink import tlog_chunks, write_tlog
    from adapters.serialcapture import Capture, CaptureSource

    enc = MavlinkEncoder()
    t0 = 1_700_000_000.0
    records = [
        (t0 + 0.05 * k, enc.local_position_ned(10 * k + 1, (k, 0.5, -1.0))) for k in range(20)
    ]
    records.insert(5, (t0 + 0.26, enc.heartbeat()))
    path = tmp_path / "flight.tlog"
    write_tlog(path, records)
    log = mavutil.mavlink_connection(str(path))
    stamps = []
    while (msg := log.recv_match(blocking=False)) is not None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            stamps.append((msg._timestamp, msg.x))
    log.close()
    assert [x for _, x in stamps] == list(range(20))
    assert [t for t, _ in stamps] == pytest.approx([t for t, f in records if f[7] == 32], abs=1e-5)
    chunks = tlog_chunks(path)
    assert [c.data for c in chunks] == [f for _, f in records]
    # the heartbeat is stamped 10 ms after the frame behind it, which is put at its time
    stamped = list(itertools.accumulate((t - t0 for t, _ in records), max))
    assert [c.t for c in chunks] == pytest.approx(stamped, abs=1e-6)
    src = CaptureSource(Capture({"port": str(path)}, chunks), MavlinkDecoder(enu=True))
    samples = list(src)
    assert [s.position for s in samples] == [(0.5, k, 1.0) for k in range(20)]
    assert src.stats.rejected == {"unused_message": 1}


def test_a_tlog_whose_clock_stepped_back_keeps_its_times_non_decreasing(tmp_path):
    """The logger's clock stepped back 5 s mid-flight (an NTP correction): the chunk times
    went negative, so writing them to a capture file raised ValueError and decoding them
    offline lost a frame as time_jump. Each record keeps its frame, never before the last."""
    from adapters.mavlink import tlog_chunks, write_tlog
    from adapters.serialcapture import CaptureSource, read_capture, write_capture

    enc = MavlinkEncoder()
    records = [
        (
            1.7e9 + 0.1 * k - (5.0 if k >= 5 else 0.0),
            enc.local_position_ned(1000 + 100 * k, (k, 0, 0)),
        )
        for k in range(10)
    ]
    write_tlog(tmp_path / "flight.tlog", records)
    chunks = tlog_chunks(tmp_path / "flight.tlog")
    assert [c.data for c in chunks] == [f for _, f in records]
    assert all(b.t >= a.t for a, b in itertools.pairwise(chunks))
    write_capture(tmp_path / "flight.mlscap", chunks)
    src = CaptureSource(read_capture(tmp_path / "flight.mlscap"), MavlinkDecoder())
    assert [s.x for s in src] == list(range(10))
    assert not src.stats.rejected


def test_a_tracker_name_keeps_two_links_of_one_system_apart():
    """Two autopilots both system 1: ``tracker=NAME`` prefixes each link's ids."""
    frame = MavlinkEncoder(system=1).att_pos_mocap(4_000_000, (4.0, 5.0, -6.0))
    ids = [
        decode_all(MavlinkDecoder.from_options(opts), [frame]).samples[0].tracker
        for opts in ({}, {"tracker": "rover"})
    ]
    assert ids == ["1.1:mocap", "rover:1.1:mocap"]
    with pytest.raises(ConfigError, match="tracker"):
        MavlinkDecoder.from_options({"tracker": "a,b"})
