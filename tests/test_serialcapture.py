"""Serial captures: file format, recorder on a live pty, player pacing (injected clock), replay."""

from __future__ import annotations

import math
import threading
import time

import pytest

pytest.importorskip("serial")

from adapters.csvlines import CsvDecoder, format_line
from adapters.framing import decode_all
from adapters.polhemus import PolhemusDecoder, encode_liberty
from adapters.serialcapture import (
    MAGIC,
    CaptureSource,
    CaptureWriter,
    Chunk,
    PtyPlayer,
    chunks_from_bytes,
    play,
    read_capture,
    record,
    strip_comment_header,
    write_capture,
)
from adapters.serialport import SerialSource
from mlsstream.errors import ConfigError, InputError
from tests.fakes import Collector, PtyDevice


def test_write_read_round_trip(tmp_path, rng):
    chunks = [
        Chunk(float(t), rng.integers(0, 256, size=int(n), dtype="uint8").tobytes())
        for t, n in zip(
            sorted(rng.uniform(0, 10, size=50)), rng.integers(0, 300, size=50), strict=True
        )
    ]
    path = tmp_path / "a.mlscap"
    write_capture(path, chunks, {"port": "/dev/ttyUSB0", "baudrate": 115200})
    cap = read_capture(path)
    assert cap.chunks == chunks
    assert cap.meta == {"port": "/dev/ttyUSB0", "baudrate": 115200}
    assert not cap.truncated
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_cut_file_reads_up_to_the_last_whole_record(tmp_path):
    path = tmp_path / "cut.mlscap"
    write_capture(path, [Chunk(0.0, b"abc"), Chunk(1.0, b"defgh")])
    raw = path.read_bytes()
    path.write_bytes(raw[:-2])
    cap = read_capture(path)
    assert cap.truncated
    assert cap.chunks == [Chunk(0.0, b"abc")]


def test_not_a_capture(tmp_path):
    path = tmp_path / "x.mlscap"
    path.write_bytes(b"$GPGGA,...\r\n")
    with pytest.raises(InputError, match="bad magic"):
        read_capture(path)
    path.write_bytes(MAGIC + b"\x03\x00\x00\x00{{{")
    with pytest.raises(InputError, match="not JSON"):
        read_capture(path)


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "keep.mlscap"
    write_capture(path, [Chunk(0.0, b"old")])

    def crash():
        with CaptureWriter(path) as w:
            w.write(0.0, b"new")
            raise RuntimeError("recorder crashed")

    with pytest.raises(RuntimeError):
        crash()
    assert read_capture(path).data == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.mlscap"]
    w = CaptureWriter(path)
    w.write(1.0, b"a")
    with pytest.raises(ValueError, match="non-decreasing"):
        w.write(0.5, b"b")
    w.discard()


class FakeClock:
    """A clock that advances only by sleeping, plus optional cost per write."""

    def __init__(self, write_cost: float = 0.0) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []
        self.writes: list[tuple[float, bytes]] = []
        self.write_cost = write_cost

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds

    def write(self, data: bytes) -> None:
        self.writes.append((self.now, data))
        self.now += self.write_cost


@pytest.mark.parametrize("speed", [1.0, 2.0, 10.0])
def test_player_keeps_absolute_deadlines(speed):
    chunks = [Chunk(0.1 * k, bytes([k])) for k in range(20)]
    fake = FakeClock(write_cost=0.03)  # slow writes must not accumulate drift
    assert play(chunks, fake.write, speed=speed, clock=fake.clock, sleep=fake.sleep) == 20
    # reference: each write at its absolute deadline, or right after the previous write
    # when that one ran late; lateness never accumulates beyond what the writes cost
    expected, free_at = [], 100.0
    for chunk in chunks:
        when = max(100.0 + chunk.t / speed, free_at)
        expected.append(when)
        free_at = when + 0.03
    assert [w for w, _ in fake.writes] == pytest.approx(expected, abs=1e-9)
    assert [d for _, d in fake.writes] == [c.data for c in chunks]


def test_player_unpaced_never_sleeps():
    fake = FakeClock()
    play(
        [Chunk(5.0, b"a"), Chunk(9.0, b"b")],
        fake.write,
        speed=math.inf,
        clock=fake.clock,
        sleep=fake.sleep,
    )
    assert fake.sleeps == []
    assert [d for _, d in fake.writes] == [b"a", b"b"]


def test_player_rejects_bad_speed():
    with pytest.raises(ValueError, match="speed must be positive"):
        play([], print, speed=0.0)


def test_chunks_from_raw_log():
    data = strip_comment_header(b"# Name: x\n# more\n$GPGGA,1\r\n$GPGGA,2\r\n")
    assert data == b"$GPGGA,1\r\n$GPGGA,2\r\n"
    chunks = chunks_from_bytes(data, baudrate=9600, chunk_size=8)
    assert b"".join(c.data for c in chunks) == data
    assert [c.t for c in chunks] == pytest.approx([0.0, 8 * 10 / 9600, 16 * 10 / 9600])


def test_record_live_pty_then_replay_into_a_pty(tmp_path):
    """Record a fake Liberty on a pty, play the capture into another pty: same samples."""
    records = b"".join(
        encode_liberty(1 + k % 2, (0.01 * k, 0.0, 0.1), timestamp_ms=10 * k) for k in range(1, 201)
    )
    dev = PtyDevice(tmp_path, "ttyLIVE")
    ready = threading.Event()
    path = tmp_path / "liberty.mlscap"
    result = {}

    def recorder():
        result["cap"] = record(dev.path, path, on_open=ready.set, max_bytes=len(records))

    thread = threading.Thread(target=recorder, daemon=True)
    thread.start()
    assert ready.wait(20)
    dev.write_split(records, [41, 7, 100, 3])
    thread.join(20)
    dev.unplug(drain=False)
    cap = read_capture(path)
    assert cap.data == records
    assert cap.chunks == result["cap"].chunks
    assert all(b.t >= a.t for a, b in zip(cap.chunks, cap.chunks[1:], strict=False))

    expected = decode_all(PolhemusDecoder(), [records]).samples
    assert len(expected) == 200
    opened = threading.Event()
    player = PtyPlayer(cap.chunks, speed=50.0, link=tmp_path / "ttyREPLAY", ready=opened)
    src = SerialSource(player.path, PolhemusDecoder(), reconnect=False, on_open=opened.set)
    player.start()
    got = Collector(src).join()
    assert player.join(20)
    assert got == expected
    assert src.stats.rejected.total() == 0


def test_player_feeds_a_csv_source_at_pace_with_injected_clock(tmp_path):
    lines = [Chunk(0.5 * k, format_line(float(k), (k, 0, 0))) for k in range(1, 11)]
    fake = FakeClock()
    opened = threading.Event()
    player = PtyPlayer(lines, speed=1000.0, ready=opened, clock=fake.clock, sleep=fake.sleep)
    src = SerialSource(player.path, "csv", reconnect=False, on_open=opened.set)
    player.start()
    got = Collector(src).join()
    assert [s.t for s in got] == [float(k) for k in range(1, 11)]
    assert fake.sleeps == pytest.approx([0.0005] * 10)  # the capture's gaps at 1000x


def test_capture_source_decodes_offline_with_capture_times(tmp_path):
    lines = [format_line(None, (k, 0, 0)) for k in range(1, 6)]
    chunks = [Chunk(0.1 * k, line) for k, line in enumerate(lines)]
    chunks.insert(2, Chunk(0.15, b"\xff\xfe garbage\n"))
    write_capture(tmp_path / "c.mlscap", chunks)
    src = CaptureSource(tmp_path / "c.mlscap", CsvDecoder())
    got = list(src)
    assert [s.x for s in got] == [1, 2, 3, 4, 5]
    assert [s.t for s in got] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert src.stats.good == 5
    assert src.stats.rejected == {"not_ascii": 1}


def test_record_names_a_misspelt_pyserial_url_option(tmp_path):
    """pyserial's own message for an unknown loop:// option loses the option's name."""
    with pytest.raises(ConfigError, match=r"unknown serial option 'protocl'.*loop:// takes: logging"):
        record("loop://?protocl=csv", tmp_path / "x.mlscap", duration=0.1)
    assert not (tmp_path / "x.mlscap").exists()


def test_records_with_damaged_host_times_keep_their_bytes_at_the_last_good_time(tmp_path):
    """A NaN, infinite or backward record time (a damaged file) became the time of the
    host-stamped samples decoded from it (t=nan in the output, nothing rejected); the bytes
    are kept at the previous record's time, and the count is reported."""
    path = tmp_path / "damaged.mlscap"
    import json
    import struct

    stamps = [0.0, math.nan, 0.5, math.inf, 0.2, 0.7]
    meta = json.dumps({"protocol": "csv"}).encode()
    records = b"".join(
        struct.pack("<dI", t, 6) + b"%d,2,3\n" % k for k, t in enumerate(stamps)
    )  # written by hand: CaptureWriter refuses such times
    path.write_bytes(MAGIC + struct.pack("<I", len(meta)) + meta + records)
    capture = read_capture(path)
    assert [c.t for c in capture.chunks] == [0.0, 0.0, 0.5, 0.5, 0.5, 0.7]
    assert capture.retimed == 3
    samples = decode_all(CsvDecoder(), [c.data for c in capture.chunks]).samples
    assert len(samples) == 6
    from adapters.recordings import read_recording

    times = [s.t for s in read_recording(path, protocol="csv")]
    assert len(times) == 6
    assert all(math.isfinite(t) for t in times)


def test_a_recording_stopped_by_ctrl_c_keeps_what_was_recorded(tmp_path):
    """Ctrl-C (KeyboardInterrupt, here raised by the recorder's clock after some reads, as
    the signal would between two) went through the writer's discard: nothing was left.

    The device streams until the recorder is done (pyserial flushes the input just after it
    opens the port, so bytes sent at once may be lost), and a stop 15 s on ends a run that
    never sees data."""
    line = format_line(0.5, (1, 0, 0))
    dev = PtyDevice(tmp_path, "ttyREC")
    ready, done = threading.Event(), threading.Event()
    stop = threading.Event()
    calls = [0]

    def clock() -> float:
        calls[0] += 1
        if calls[0] > 3:  # t0, then two chunks read
            raise KeyboardInterrupt
        return 0.001 * calls[0]

    def device() -> None:
        ready.wait(20)
        while not done.is_set():
            dev.write(line)
            time.sleep(0.005)

    path = tmp_path / "cut.mlscap"
    feeder = threading.Thread(target=device, daemon=True)
    feeder.start()
    guard = threading.Timer(15.0, stop.set)
    guard.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            record(dev.path, path, on_open=ready.set, clock=clock, read_timeout=0.05, stop=stop)
    finally:
        done.set()
        guard.cancel()
        feeder.join(20)
        dev.unplug(drain=False)
    kept = read_capture(path)
    assert kept.data
    assert kept.data in line * (len(kept.data) // len(line) + 2)  # what the device sent
