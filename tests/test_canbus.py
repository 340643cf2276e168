"""CanSource on python-can's ``virtual`` bus and on a fake SLCAN device driven by the real
``slcan`` interface: round trips, filters, fault counts, reconnect, URL options."""

from __future__ import annotations

import itertools
import struct
import threading
import time
import uuid

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")
pytest.importorskip("serial")

import can
from can.interfaces import virtual

from adapters.canbus import CanSource, bus_kwargs, open_sender, open_url
from adapters.canmap import encode_sample, load_mapping, raw_mapping
from mlsstream.errors import ConfigError, SourceError
from mlsstream.sample import Sample
from mlsstream.sources import open_source
from tests.canfixtures import (
    EXTENDED_Z_DBC,
    EXTENDED_Z_MAP,
    MAPS,
    helix,
    write_mapping_files,
    write_tracker_files,
)
from tests.fakes_slcan import FakeSlcan

QUANTUM = {
    "split": 1e-4,
    "counted": 1e-3,
    "mux": 1e-3,
    "fd": 1e-6,
    "int16mm": 1e-3,
    "float32": 1e-6,
}


@pytest.fixture
def vchannel():
    """A unique virtual channel; fails the test if a bus on it was left open."""
    name = f"mls-{uuid.uuid4().hex[:8]}"
    yield name
    assert name not in virtual.channels, "a virtual bus was not shut down"


@pytest.fixture
def device(tmp_path):
    with FakeSlcan(link=tmp_path / "ttyCAN") as dev:
        yield dev


def sender(channel):
    return can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)


def layout_spec(tmp_path, layout):
    """(URL options, mapping) for a DBC layout or a raw layout."""
    if layout in MAPS:
        dbc, toml = write_tracker_files(tmp_path, layout)
        return f"map={toml}&dbc={dbc}", load_mapping(toml, dbc)
    return f"raw={layout}", raw_mapping(layout)


def encoded(mapping, points, spacing=0.0002):
    frames = []
    for i, (t, p) in enumerate(points):
        for k, f in enumerate(encode_sample(mapping, Sample(t, p), counter=i)):
            f.timestamp = t + k * spacing
            frames.append(f)
    return frames


def check_round_trip(samples, points, layout, *, times=True):
    assert len(samples) == len(points)
    for s, (t, p) in zip(samples, points, strict=True):
        if times:
            assert s.t == pytest.approx(t, abs=1e-6)
        assert s.position == pytest.approx(p, abs=QUANTUM[layout] / 2 + 1e-9)


# ------------------------------------------------------------------ virtual bus


@pytest.mark.parametrize("layout", ["split", "counted", "mux", "fd", "int16mm", "float32"])
def test_virtual_bus_round_trip(tmp_path, vchannel, layout):
    options, mapping = layout_spec(tmp_path, layout)
    points = helix(50)
    with (
        open_url(f"virtual/{vchannel}?{options}&idle_timeout=0.3&fd=1") as source,
        sender(vchannel) as tx,
    ):
        for f in encoded(mapping, points):
            tx.send(f)
        samples = list(source)
    # preserved frame timestamps stand in for hardware receive stamps: they become sample times
    check_round_trip(samples, points, layout)
    assert source.frames.good == source.frames.received == len(points) * len(mapping.parts)
    assert source.stats.good == source.stats.received == source.samples.emitted == len(points)


def test_receive_filters_pass_only_mapped_ids(tmp_path, vchannel):
    options, mapping = layout_spec(tmp_path, "split")
    noise = [
        can.Message(timestamp=999.0, arbitration_id=i, is_extended_id=False, data=b"\1" * 8)
        for i in (0x100, 0x312, 0x7FF)
    ]
    noise.append(
        can.Message(timestamp=999.0, arbitration_id=0x310, is_extended_id=True, data=b"\1" * 8)
    )  # same number, extended id: not ours
    for filters, expected in (("1", {}), ("0", {"unknown_id": 4})):
        with (
            open_url(f"virtual/{vchannel}?{options}&idle_timeout=0.3&filters={filters}") as src,
            sender(vchannel) as tx,
        ):
            for f in noise + encoded(mapping, helix(5)):
                tx.send(f)
            assert len(list(src)) == 5
        assert src.stats.rejected == expected
        assert src.bus is None


def test_extended_id_below_0x7ff_opens_and_filters(tmp_path, vchannel):
    """An extended-id message numbered <= 0x7FF: the source opens, its receive filter passes
    the extended frames and not the standard ones of the same number."""
    dbc, toml = write_mapping_files(tmp_path, EXTENDED_Z_DBC, EXTENDED_Z_MAP)
    mapping = load_mapping(toml, dbc)
    points = helix(5)
    frames = encoded(mapping, points, spacing=0.001)
    standard_z = [
        can.Message(timestamp=f.timestamp, arbitration_id=0x311, is_extended_id=False, data=f.data)
        for f in frames[1::2]
    ]
    with (
        open_url(f"virtual/{vchannel}?map={toml}&dbc={dbc}&idle_timeout=0.3") as source,
        sender(vchannel) as tx,
    ):
        for f in standard_z + frames:
            tx.send(f)
        samples = list(source)
    check_round_trip(samples, points, "split")
    assert source.stats.rejected == {}


def test_fault_counts_on_the_virtual_bus(tmp_path, vchannel):
    options, mapping = layout_spec(tmp_path, "counted")
    points = helix(30)
    frames = encoded(mapping, points)
    short = frames[1].__class__(
        timestamp=0.0,
        arbitration_id=frames[1].arbitration_id,
        is_extended_id=False,
        data=bytes(frames[1].data[:5]),
    )
    long_ = can.Message(
        timestamp=0.0,
        arbitration_id=frames[1].arbitration_id,
        is_extended_id=False,
        is_fd=True,
        data=bytes(frames[1].data) + b"\0" * 4,
    )
    faults = [
        (2, can.Message(timestamp=0.0, arbitration_id=0x55, is_extended_id=False, data=b"x")),
        (4, short),
        (6, long_),
        (
            8,
            can.Message(
                timestamp=0.0, is_error_frame=True, arbitration_id=0x20000004, data=b"\0" * 8
            ),
        ),
    ]
    for index, fault in reversed(faults):
        fault.timestamp = frames[index].timestamp
        frames.insert(index, fault)
    del frames[30:34]  # two samples lost: counter skips by 3
    frames.insert(40, frames[40])  # one frame repeated
    with (
        open_url(f"virtual/{vchannel}?{options}&idle_timeout=0.3&filters=0") as source,
        sender(vchannel) as tx,
    ):
        for f in frames:
            tx.send(f)
        samples = list(source)
    assert len(samples) == 28
    assert source.stats.rejected == {
        "unknown_id": 1,
        "truncated": 1,
        "wrong_dlc": 1,
        "error_frame": 1,
        "counter_repeat": 1,
    }
    assert source.samples.counter_gaps == 1
    assert source.samples.lost == 2
    assert source.frames.received == len(frames)


def test_host_time_uses_the_injected_monotonic_clock(vchannel):
    ticks = itertools.count(50.0, 0.25)
    mapping = raw_mapping("int16mm")
    with (
        open_url(
            f"virtual/{vchannel}?raw=int16mm&time=host&idle_timeout=0.3", clock=lambda: next(ticks)
        ) as source,
        sender(vchannel) as tx,
    ):
        for f in encoded(mapping, helix(4)):
            tx.send(f)
        samples = list(itertools.islice(source, 4))
    times = [s.t for s in samples]
    assert all(
        b - a == pytest.approx(0.25, abs=1e-9) or b - a > 0.25 for a, b in itertools.pairwise(times)
    )
    assert all(50.0 <= t < 100.0 for t in times)  # host clock, not the frame's epoch stamp


def test_registry_opens_can_urls(vchannel):
    source = open_source(f"can:virtual/{vchannel}?raw=float32&tracker=wand&idle_timeout=0.2")
    try:
        assert isinstance(source, CanSource)
        with sender(vchannel) as tx:
            tx.send(encode_sample(raw_mapping("float32"), Sample(1.0, (1.0, 2.0, 3.0)))[0])
            (sample,) = list(source)
        assert sample.tracker == "wand"
        assert sample.position == (1.0, 2.0, 3.0)
    finally:
        source.close()


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("virtual/x?raw=int16mm&bitrat=500000", "unknown CAN option 'bitrat'"),
        ("virtual/x?bitrate=500000", "needs map=MAP.toml"),
        ("virtual/x?raw=int16mm&map=m.toml", "raw excludes map and dbc"),
        ("virtual/x?raw=int16mm&id=zz", "id must be an integer"),
        ("virtual/x?raw=int16mm&time=gps", "time must be 'auto', 'frame' or 'host'"),
        ("virtual/x?raw=int16mm&filters=maybe", "filters must be 0 or 1"),
        ("virtual/x?raw=int16mm&window=-2", "window must be positive"),
        ("virtual/x?raw=int16mm&max_abs_m=0", "max_abs_m must be positive"),
        ("virtual/x?raw=int16mm&max_abs_m=inf", "max_abs_m must be positive"),
        ("virtual?raw=int16mm", "INTERFACE/CHANNEL"),
        ("nosuchiface/0?raw=int16mm", "CAN interface 'nosuchiface'"),
        ("log:x.log?raw=int16mm&bitrate=5", "unknown CAN option 'bitrate'"),
        ("log:x.log?raw=int16mm&speed=-1", "speed must be >= 0"),
        # a log has no bus to filter or reopen, so these were never read, and a typo passed
        ("log:x.log?raw=int16mm&filters=7", "filters must be 0 or 1"),
        ("log:x.log?raw=int16mm&reconnect=maybe", "reconnect must be 0 or 1"),
        ("virtual/x?raw=int16mm&raw=float32", "must not repeat"),
        # a virtual bus ignores these, so a typo in them was taken silently
        ("virtual/x?raw=int16mm&bitrate=abc", "bitrate must be a whole number of bit/s"),
        ("virtual/x?raw=int16mm&bitrate=0", "bitrate must be a whole number of bit/s"),
        ("virtual/x?raw=int16mm&data_bitrate=2.5", "data_bitrate must be a whole number"),
        ("virtual/x?raw=int16mm&fd=maybe", "fd must be 1/0, true/false"),
        ("virtual/x?raw=int16mm&sleep_after_open=-1", "sleep_after_open must be a number"),
    ],
)
def test_bad_urls_name_the_option(spec, fragment):
    with pytest.raises(ConfigError) as err:
        open_url(spec).close()
    assert fragment in str(err.value)


def test_bus_bitrates_may_be_written_in_exponent_form():
    assert bus_kwargs({"bitrate": "5e5", "data_bitrate": "2.5e6"}) == {
        "bitrate": 500000, "data_bitrate": 2500000}


def test_max_abs_m_option_rejects_far_positions(tmp_path):
    path = tmp_path / "far.log"
    mapping = raw_mapping("float32")
    with can.Logger(str(path)) as log:
        for t, x in enumerate([1.0, 25.0, 3e38, 2.0]):
            log.on_message_received(encode_sample(mapping, Sample(float(t), (x, 0.0, 0.0)))[0])
    for option, kept in (("", [1.0, 25.0, 2.0]), ("&max_abs_m=20", [1.0, 2.0])):
        with open_url(f"log:{path}?raw=float32&speed=0{option}") as source:
            assert [s.position[0] for s in source] == kept
        assert source.stats.rejected == {"out_of_range": 4 - len(kept)}
        assert source.stats.received == 4


def test_missing_signal_is_a_config_error_at_start(tmp_path):
    dbc, toml = write_tracker_files(tmp_path, "split")
    toml.write_text(toml.read_text().replace('"PosZ"', '"PosZed"'))
    with pytest.raises(ConfigError, match="signal 'PosZed' not found in message 'TRK_POS_Z'"):
        open_url(f"virtual/x?map={toml}&dbc={dbc}")


# ------------------------------------------------------------------ SLCAN over a pty


def slcan_url(device, options):
    return f"slcan/{device.path}?bitrate=500000&sleep_after_open=0&idle_timeout=1.0&{options}"


@pytest.mark.parametrize("layout", ["int16mm", "split", "mux", "fd"])
def test_slcan_round_trip(tmp_path, device, layout):
    options, mapping = layout_spec(tmp_path, layout)
    points = helix(40)
    device.send(encoded(mapping, points))
    # host receive stamps jitter with the scheduler: pair split parts within 0.5 s, not 5 ms
    with open_url(slcan_url(device, f"{options}&window=0.5")) as source:
        samples = list(itertools.islice(source, len(points)))
    # SLCAN has no hardware stamps: sample times come from the host's monotonic clock, except
    # with a mapped device timestamp signal (fd layout), which reproduces the original times
    check_round_trip(samples, points, layout, times=layout == "fd")
    if layout != "fd":
        assert abs(samples[0].t - time.monotonic()) < 60
    assert all(b.t > a.t for a, b in itertools.pairwise(samples))
    assert device.commands[:3] == [b"C", b"S6", b""]
    assert b"O" in device.commands
    assert source.stats.rejected == {}


def test_slcan_struct_written_by_hand(device):
    """A microcontroller that packs <hhhBB itself, as documented for raw=int16mm."""
    for i in range(5):
        payload = struct.pack("<hhhBB", 100 * i, -200, 1500 + i, i, 0)
        device.send_raw(b"t310%d%s\r" % (len(payload), payload.hex().upper().encode()))
    with open_url(slcan_url(device, "raw=int16mm")) as source:
        samples = list(itertools.islice(source, 5))
    expected = [(0.1 * i, -0.2, 1.5 + 0.001 * i) for i in range(5)]
    for s, p in zip(samples, expected, strict=True):
        assert s.position == pytest.approx(p)


def test_slcan_garbled_lines_are_counted(device):
    mapping = raw_mapping("int16mm")
    frames = encoded(mapping, helix(10))
    device.send(frames[:3])
    device.send_raw(b"tZZZ8\r")  # python-can's parser raises ValueError
    device.send_raw(b"t31\r")  # ... and IndexError
    device.send_raw(b"t3108001122\r")  # DLC 8 with 3 data bytes
    device.send_raw(b"r3108\r")  # remote frame
    device.send(frames[3:])
    with open_url(slcan_url(device, "raw=int16mm")) as source:
        samples = list(source)
    assert len(samples) == 10
    assert source.stats.rejected == {"malformed_frame": 2, "truncated": 1, "remote_frame": 1}


def test_slcan_line_noise_that_is_not_ascii_is_counted_and_the_bus_kept(device):
    """A line with a byte that is not ASCII (python-can's slcan reader raises a
    CanOperationError for it and keeps the bytes) is one malformed frame: the bus is not
    dropped, even with reconnect=0, and every later frame is read."""
    mapping = raw_mapping("int16mm")
    frames = encoded(mapping, helix(10))
    device.send(frames[:3])
    device.send_raw(b"t310\xff\r")
    device.send(frames[3:])
    with open_url(slcan_url(device, "raw=int16mm&reconnect=0")) as source:
        samples = list(source)
    assert len(samples) == 10
    assert source.stats.rejected == {"malformed_frame": 1}
    assert source.frames.received == 11
    assert source.stats.reconnects == 0


def test_slcan_device_unplugged_and_replugged(device):
    mapping = raw_mapping("int16mm")
    points = helix(20)
    frames = encoded(mapping, points)
    device.send(frames[:10])
    delays = []

    def sleep(delay):
        delays.append(delay)
        if len(delays) == 3:  # the adapter re-enumerates after the third retry
            device.replug()
            device.send(frames[10:])

    source = open_url(slcan_url(device, "raw=int16mm"), sleep=sleep)
    samples = []
    try:
        for s in source:
            samples.append(s)
            if len(samples) == 10:
                device.unplug()
            if len(samples) == 20:
                break
    finally:
        source.close()
    check_round_trip(samples, points, "int16mm", times=False)
    assert delays == pytest.approx([0.1, 0.2, 0.4])  # exponential back-off
    assert source.stats.reconnects == 1
    assert device.commands.count(b"O") >= 2  # the reopened bus opened the channel again


def test_bus_that_cannot_open_at_start_is_a_source_error(tmp_path):
    with pytest.raises(SourceError, match="cannot open CAN slcan channel"):
        open_url(f"slcan/{tmp_path / 'ttyNONE'}?raw=int16mm&sleep_after_open=0")


def test_reconnect_disabled_ends_the_stream_with_counts_kept(device, caplog):
    """reconnect=0: the loss is a warning and the end of the stream, as for a serial port."""
    device.send(encoded(raw_mapping("int16mm"), helix(3)))
    samples = []
    with (
        caplog.at_level("WARNING", logger="adapters.canbus"),
        open_url(slcan_url(device, "raw=int16mm&reconnect=0")) as source,
    ):
        for s in source:
            samples.append(s)
            if len(samples) == 3:
                device.unplug()
    assert len(samples) == 3
    assert (source.stats.good, source.stats.received, source.frames.received) == (3, 3, 3)
    assert source.stats.reconnects == 0
    assert any("CAN bus lost" in r.getMessage() for r in caplog.records)


class SkippingClock:
    """``time.monotonic()`` plus the back-off waits, which are skipped, not slept."""

    def __init__(self, on_wait=None):
        self.skipped = 0.0
        self.waits = []
        self.on_wait = on_wait

    def __call__(self):
        return time.monotonic() + self.skipped

    def sleep(self, seconds):
        self.waits.append(seconds)
        self.skipped += seconds
        if self.on_wait is not None:
            self.on_wait(len(self.waits))


def test_idle_timeout_ends_the_stream_while_the_bus_is_gone(device, caplog):
    """The device never comes back: the stream ends idle_timeout after the last frame, the
    last back-off wait cut to end there."""
    now = [100.0]  # frozen while frames arrive; only the waits advance it
    waits = []
    source = None

    def sleep(delay):
        waits.append(delay)
        now[0] += delay
        if len(waits) == 20:  # still reconnecting: the idle timeout did not work
            source.close()

    source = open_url(
        f"slcan/{device.path}?bitrate=500000&sleep_after_open=0&time=frame&raw=int16mm"
        "&idle_timeout=2",
        sleep=sleep,
        clock=lambda: now[0],
    )
    device.send(encoded(raw_mapping("int16mm"), helix(5)))
    samples = []
    with caplog.at_level("WARNING", logger="adapters.canbus"), source:
        for s in source:
            samples.append(s)
            if len(samples) == 5:
                device.unplug()
    assert len(samples) == 5
    assert waits == pytest.approx([0.1, 0.2, 0.4, 0.8, 0.5])
    assert now[0] == pytest.approx(102.0)
    assert source.stats.reconnects == 0
    assert any("idle_timeout" in r.getMessage() for r in caplog.records)


def test_idle_timeout_counts_from_the_last_frame_not_from_the_reopen(device):
    """The bus comes back but sends nothing: the stream still ends idle_timeout after the
    last frame, not idle_timeout after the reopening."""

    def replug_silently(n_waits):
        if n_waits == 3:
            device.replug()

    clock = SkippingClock(replug_silently)
    device.send(encoded(raw_mapping("int16mm"), helix(5)))
    source = open_url(
        f"slcan/{device.path}?bitrate=500000&sleep_after_open=0&raw=int16mm&idle_timeout=2",
        sleep=clock.sleep,
        clock=clock,
    )
    last_frame = None
    with source:
        for n, _ in enumerate(source, 1):
            last_frame = clock()
            if n == 5:
                device.unplug()
        ended = clock()
    assert clock.waits == pytest.approx([0.1, 0.2, 0.4])
    assert source.stats.reconnects == 1
    assert (source.stats.good, source.stats.rejected) == (5, {})
    assert 1.9 < ended - last_frame < 2.5  # the 0.7 s of reopening count (2.7 s if not)


def test_open_sender_emulates_the_device_for_open_url(tmp_path, vchannel):
    options, _ = layout_spec(tmp_path, "mux")
    points = helix(25)
    with open_url(f"virtual/{vchannel}?{options}&idle_timeout=0.3") as source:
        bus, mapping = open_sender(f"virtual/{vchannel}?{options}&bus.preserve_timestamps=1")
        try:
            for i, (t, p) in enumerate(points):
                for f in encode_sample(mapping, Sample(t, p), counter=i):
                    bus.send(f)
        finally:
            bus.shutdown()
        samples = list(source)
    check_round_trip(samples, points, "mux")


def test_close_from_another_thread_ends_a_live_stream(vchannel):
    source = open_url(f"virtual/{vchannel}?raw=int16mm")  # no idle timeout: runs until closed
    done = threading.Event()
    got = []

    def consume():
        got.extend(source)
        done.set()

    thread = threading.Thread(target=consume, daemon=True)
    thread.start()
    with sender(vchannel) as tx:
        for f in encoded(raw_mapping("int16mm"), helix(3)):
            tx.send(f)
        deadline = time.monotonic() + 10
        while len(source.stats.rejected) + source.stats.good < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    source.close()
    assert done.wait(timeout=10)
    assert len(got) == 3


# ------------------------------------------------------------------ real interfaces (skip here)


def _socketcan_available() -> bool:
    import socket

    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False  # protocols.md 4.4: hasattr(socket, "AF_CAN") is no guard
    sock.close()
    return True


@pytest.mark.skipif(not _socketcan_available(), reason="no SocketCAN in this kernel")
def test_socketcan_vcan_round_trip():
    try:
        source = open_url("socketcan/vcan0?raw=int16mm&idle_timeout=0.5")
    except SourceError as err:
        pytest.skip(f"vcan0 is not set up: {err}")
    mapping = raw_mapping("int16mm")
    with source, can.Bus(interface="socketcan", channel="vcan0") as tx:
        for f in encoded(mapping, helix(10)):
            tx.send(f)
        samples = list(source)
    check_round_trip(samples, helix(10), "int16mm", times=False)


@pytest.mark.hardware
def test_real_device_from_environment():
    """MLSSTREAM_CAN_CHANNEL=can:URL-SPEC of a device that is sending positions."""
    import os

    spec = os.environ.get("MLSSTREAM_CAN_CHANNEL")
    if not spec:
        pytest.skip(
            "set MLSSTREAM_CAN_CHANNEL, e.g. 'slcan//dev/ttyACM0?bitrate=500000&raw=int16mm'"
        )
    spec = spec.removeprefix("can:")
    with open_url(spec + ("&" if "?" in spec else "?") + "idle_timeout=5") as source:
        samples = list(itertools.islice(source, 20))
    assert samples
    assert all(s.is_finite for s in samples)


def test_docstring_examples():
    import doctest

    import adapters.canbus

    result = doctest.testmod(adapters.canbus, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 5
    assert result.failed == 0
