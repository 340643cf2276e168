"""SerialSource and the ``serial:`` URL: option rule, pyserial URL handlers, lifecycle, bad ports."""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections import Counter

import pytest

serial = pytest.importorskip("serial")

from adapters.csvlines import CsvDecoder, format_line
from adapters.serialport import SerialSource, check_url_options, open_url, split_spec
from mlsstream.errors import ConfigError, FrameError, SourceError
from mlsstream.sources import Source, open_source
from tests.fakes import Collector, PtyDevice, reconnect_over_pty


def test_split_rule_ours_out_pyserials_stay():
    assert split_spec("/dev/ttyUSB0?protocol=polhemus&baudrate=115200&units=in") == (
        "/dev/ttyUSB0",
        {"protocol": "polhemus", "baudrate": "115200"},
        {"units": "in"},
    )
    port, ours, proto = split_spec(
        "rfc2217://127.0.0.1:2217?protocol=mavlink&ign_set_control&timeout=3&enu=1"
    )
    assert port == "rfc2217://127.0.0.1:2217?ign_set_control&timeout=3"
    assert ours == {"protocol": "mavlink"}
    assert proto == {"enu": "1"}


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("/dev/ttyUSB0?protocl=csv", ["protocl", "options are"]),
        ("/dev/ttyUSB0?protocol=nmea&units=mm", ["units"]),  # a csv option on an nmea port
        ("loop://?protocol=xml", ["protocol", "csv, nmea"]),
        ("loop://?baudrate=fast", ["baudrate", "integer"]),
        # beyond a C int: on a device path pyserial's termios call raised OverflowError
        ("/dev/ttyUSB0?baudrate=99999999999", ["baudrate", "1 to 2147483647"]),
        ("loop://?units=furlong", ["units", "m, cm, mm, in"]),
        ("loop://?checksum=maybe", ["checksum", "auto"]),
        ("loop://?protocol=polhemus&variant=isotrak", ["variant", "liberty"]),
        ("loop://?protocol=polhemus&items=2,99", ["items", "99"]),
        ("loop://?protocol=mavlink&messages=HEARTBEAT", ["messages", "LOCAL_POSITION_NED"]),
        ("loop://?protocol=nmea&origin=1,2", ["origin", "lat,lon,height"]),
        # a CSV sink would refuse every sample of such a tracker
        ("loop://?protocol=csv&tracker=left,hand", ["tracker", "1 to 32 letters", "'left,hand'"]),
        ("loop://?protocol=nmea&tracker=%2C%2C", ["tracker", "1 to 32 letters", "',,'"]),
        ("loop://?parity=X", ["parity"]),
        ("loop://?stopbits=3", ["stopbits"]),
        ("loop://?backoff=-1", ["backoff", "positive"]),
        ("loop://?reconnect=perhaps", ["reconnect", "boolean"]),
        ("loop://?units=mm&units=m", ["units", "more than once"]),
        # neither ours nor pyserial's: refused before pyserial (whose loop:// and socket://
        # messages lose the name), listing ours and the scheme's
        ("loop://?bogus=1", ["'bogus'", "options are: protocol", "loop:// takes: logging"]),
        ("loop://?protocl=csv", ["'protocl'", "options are: protocol", "loop:// takes: logging"]),
        ("socket://127.0.0.1:9?protocl=csv", ["'protocl'", "socket:// takes: logging"]),
        ("SOCKET://127.0.0.1:9?protocl=csv", ["'protocl'", "socket:// takes: logging"]),
        (
            "rfc2217://127.0.0.1:9?timeot=3",
            ["'timeot'", "rfc2217:// takes: ign_set_control, logging, poll_modem, timeout"],
        ),
        ("spy:///dev/ttyUSB0?fil=x.txt", ["'fil'", "spy:// takes: all, color, file, raw"]),
        ("alt:///dev/ttyUSB0?klass=PosixPollSerial", ["'klass'", "alt:// takes: class"]),
        ("cp2110:///dev/hidraw0?units=mm&baud=9600", ["'baud'", "cp2110:// takes: none"]),
        ("loop://?logging=verbose", ["logging", "debug, info, warning, error", "'verbose'"]),
        ("socket://127.0.0.1:9?logging", ["logging", "debug, info, warning, error"]),
        ("rfc2217://127.0.0.1:9?timeout=soon", ["timeout", "number", "'soon'"]),
    ],
)
def test_bad_options_name_the_parameter(spec, words):
    with pytest.raises(ConfigError) as info:
        open_url(spec)
    message = str(info.value)
    assert all(w in message for w in words), message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("port", "words"),
    [
        ("loop://?protocol=csv", ["'protocol'", "loop:// takes: logging"]),
        ("socket://127.0.0.1:9?logging=loud", ["logging", "'loud'"]),
    ],
)
def test_serial_source_checks_pyserial_options_itself(port, words):
    """The same check for a SerialSource made directly (no URL split first)."""
    with pytest.raises(ConfigError) as info:
        SerialSource(port, "csv")
    message = str(info.value)
    assert all(w in message for w in words), message


@pytest.mark.parametrize(
    "port",
    [
        "loop://?logging=debug",
        "socket://127.0.0.1:7000?logging=warning",
        "rfc2217://127.0.0.1:2217?ign_set_control&poll_modem&timeout=3&logging=info",
        "spy:///dev/ttyUSB0?file=spy.txt&color&raw&all",
        "alt:///dev/ttyUSB0?class=PosixPollSerial",
        "hwgrep://USB.?Serial",  # not enumerable (options follow '&'): left to pyserial
        "/dev/ttyUSB0",
    ],
)
def test_options_pyserial_takes_pass_the_check(port):
    check_url_options(port)


def test_registry_opens_a_loop_url():
    src = open_source("serial:loop://?protocol=csv&units=mm&baudrate=9600")
    try:
        assert isinstance(src, Source)
        assert src.baudrate == 9600
        assert isinstance(src.decoder, CsvDecoder)
        assert src.decoder.scale == 0.001
        src.write(format_line(0.5, (0.001, 0.002, 0.003), units="mm"))
        src.write(format_line(0.6, (0.001, 0.002, 0.003), units="mm"))  # vouches for the first
        sample = next(iter(src))
        assert sample.position == pytest.approx((0.001, 0.002, 0.003))
    finally:
        src.close()


def test_a_baud_rate_termios_cannot_hold_is_a_config_error_on_a_real_pty(tmp_path):
    """pyserial's OverflowError from the termios call was a traceback (SerialSource made
    directly, and the capture recorder); it is a ConfigError naming the port."""
    from adapters.serialcapture import record

    device = PtyDevice(tmp_path)
    try:
        with pytest.raises(ConfigError, match="refused by pyserial"):
            SerialSource(str(device.link), "csv", baudrate=2**40)
        with pytest.raises(ConfigError, match="ttyFAKE0"):
            record(str(device.link), tmp_path / "x.mlscap", baudrate=2**40, duration=0.1)
    finally:
        device.close()
    assert not (tmp_path / "x.mlscap").exists()


def test_missing_port_is_a_source_error(tmp_path):
    with pytest.raises(SourceError, match="cannot open serial port"):
        open_url(f"{tmp_path}/ttyNONE?protocol=csv")


def test_socket_url_through_a_local_tcp_server():
    """``socket://`` (ser2net-style).  pyserial's open discards what already arrived
    (pitfall 2), so the server sends once the source reports the port open."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    lines = b"".join(format_line(0.01 * k, (k, 0, 0)) for k in range(1, 101))

    ready = threading.Event()

    def serve():
        conn, _ = server.accept()
        with conn:
            ready.wait(10)
            conn.sendall(lines[:777])
            conn.sendall(lines[777:])

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    src = SerialSource(f"socket://127.0.0.1:{port}", "csv", reconnect=False, on_open=ready.set)
    samples = Collector(src).join()
    thread.join(10)
    server.close()
    assert [s.x for s in samples] == list(range(1, 101))
    assert src.stats.rejected == Counter()


@pytest.mark.filterwarnings("ignore::DeprecationWarning:serial.rfc2217")  # setDaemon, setName
def test_rfc2217_remote_port():
    """``rfc2217://`` against pyserial's own in-process PortManager, backed by loop://."""
    from serial import rfc2217

    backend = serial.serial_for_url("loop://", timeout=0.05)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    stop = threading.Event()

    class Conn:  # PortManager's connection needs .write()
        def __init__(self, sock):
            self.sock = sock

        def write(self, data):
            self.sock.sendall(data)

    def serve():
        sock, _ = server.accept()
        sock.settimeout(0.05)
        manager = rfc2217.PortManager(backend, Conn(sock))
        while not stop.is_set():
            try:
                data = sock.recv(1024)
            except TimeoutError:
                data = None
            if data == b"":
                break
            if data:
                backend.write(b"".join(manager.filter(data)))
            pending = backend.read(backend.in_waiting or 0)
            if pending:
                sock.sendall(b"".join(manager.escape(pending)))
        sock.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    src = open_url(f"rfc2217://127.0.0.1:{port}?protocol=csv&baudrate=57600")
    try:
        assert backend.baudrate == 57600  # the baud rate travelled over RFC 2217
        src.write(b"".join(format_line(0.1 * k, (k, 0, 0)) for k in range(1, 6)))
        col = Collector(src)
        assert col.wait_count(5)
        assert [s.x for s in col.stop()] == [1, 2, 3, 4, 5]
    finally:
        stop.set()
        src.close()
        thread.join(10)
        server.close()


def test_device_sending_before_the_port_opens(tmp_path):
    """Bytes sent before the open are flushed (pitfall 2); the stream is picked up mid-record."""
    dev = PtyDevice(tmp_path)
    early = b"0.001,9,9,9\n0.002,9,9"
    dev.write(early)  # before anyone opened the port
    deadline = time.monotonic() + 20  # a pty hands bytes over asynchronously: let them land
    while dev.queued() < len(early) and time.monotonic() < deadline:
        time.sleep(0.01)
    stop = threading.Event()
    first_after_ready = []

    def device():  # streams continuously, like a real tracker, split mid-line
        k = 0
        while not stop.is_set():
            k += 1
            if dev.host_ready.is_set() and not first_after_ready:
                first_after_ready.append(k)
            line = format_line(0.01 * k, (1000 + k, 0, 0))
            try:
                dev.write(line[:5])
                dev.write(line[5:])
            except OSError:
                return
            if k >= 400:
                return

    thread = threading.Thread(target=device, daemon=True)
    thread.start()
    src = SerialSource(dev.path, "csv", reconnect=False, on_open=dev.mark_host_ready)
    col = Collector(src)
    thread.join(30)
    dev.unplug()  # once nothing is left queued for the host
    samples = col.join()
    xs = [int(s.x) - 1000 for s in samples]
    assert xs == sorted(xs)
    assert -991 not in xs  # the bytes sent before the open never arrive (pitfall 2)
    start = first_after_ready[0]
    assert set(range(start, 401)) <= set(xs)  # everything sent after the open arrived
    assert src.stats.rejected.total() <= 1  # at most the record cut by the open
    assert src.stats.received == len(samples) + src.stats.rejected.total()


def test_close_from_another_thread_stops_iteration(tmp_path):
    dev = PtyDevice(tmp_path)
    src = SerialSource(dev.path, "csv", on_open=dev.mark_host_ready)
    col = Collector(src)
    dev.wait_host_ready()
    dev.write(format_line(1.0, (1, 2, 3)) + format_line(1.1, (1, 2, 3)))
    assert col.wait_count(1)
    assert col.stop() == col.items
    assert not src.is_open
    dev.unplug(drain=False)


def test_one_consumer_at_a_time():
    src = SerialSource("loop://", "csv")
    first = iter(src)
    src.write(b"1,2,3\n4,5,6\n")
    next(first)
    with pytest.raises(RuntimeError, match="one consumer"):
        next(iter(src))
    src.close()


def test_strict_mode_raises_after_the_read_holding_a_rejected_record():
    src = open_url("loop://?protocol=csv&strict=1")
    src.write(b"1,2,3\n1,2,nan\n4,5,6\n")
    got = []
    with pytest.raises(FrameError, match="non_finite"):
        got.extend(src)  # the good samples of that read come first
    assert [s.position for s in got] == [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]
    assert src.stats.rejected == {"non_finite": 1}
    src.close()


def test_close_delivers_what_the_decoder_still_holds():
    """Frames stuck behind a false start come out when the source is closed, and are counted."""
    pytest.importorskip("pymavlink")
    from adapters.mavlink import MavlinkEncoder

    enc = MavlinkEncoder()
    frames = b"".join(enc.att_pos_mocap(k, (k, 0, 0)) for k in (1, 2))
    false_start = bytes([0xFD, 120, 0, 0, 0, 1, 1, 138, 0, 0])  # claims 132 bytes
    src = open_url("loop://?protocol=mavlink")
    src.write(false_start + frames)
    col = Collector(src)
    assert col.wait_for(lambda _: src.bytes_read == len(false_start) + len(frames))
    samples = col.stop()
    assert [s.x for s in samples] == [1.0, 2.0]
    assert src.stats.rejected == {"truncated": 1}
    assert src.stats.good == 2


def test_a_reconnection_restarts_the_time_gate_of_any_decoder(tmp_path):
    """A board reset by the replug restarts its clock at 0.1 s: the 50 lines after it are kept.

    CsvDecoder.flush restarts its gate, and the source restarts every gate of any decoder.
    """
    before = b"".join(format_line(0.1 * k, (0.001 * k, 0, 0)) for k in range(1, 101))
    after = b"".join(format_line(0.1 * k, (0.001 * k, 0, 0)) for k in range(1, 51))
    samples, src, waits = reconnect_over_pty(tmp_path, "csv", before, after, 100, 150)
    assert len(samples) == 150
    times = [s.t for s in samples]
    assert times[:100] == [round(0.1 * k, 6) for k in range(1, 101)]
    # re-based on the host clock: the gap spans the time the device was away
    assert times[100] - times[99] >= sum(waits[:3])
    assert [round(b - a, 6) for a, b in itertools.pairwise(times[100:])] == [0.1] * 49
    assert [s.x for s in samples[100:]] == pytest.approx([0.001 * k for k in range(1, 51)])
    assert src.stats.rejected == {}
    assert (src.stats.good, src.stats.reconnects, src.stats.clock_restarts) == (150, 1, 1)


def test_lines_sent_again_after_a_reconnection_are_rejected_and_shift_nothing():
    """Lines the device (or its USB adapter's buffer) sends again after a reconnection have
    times at or just behind the last, later than any clock started during the 2 s the device
    was away could show: they are rejected, and the lines after them keep their device
    times (re-basing them once shifted every later time by those 2 s; in Unix seconds, with
    the device time as the gap, to 3.4e9 s).  A clock that could have started since is a
    reset board's and is re-based at once by the host time."""
    from adapters.framing import time_gates

    dec = CsvDecoder()
    t0 = 1.7e9 + 10.0
    lines = [format_line(t0 + 0.1 * k, (0.0, 0.0, 1.0)) for k in range(4)]
    first = dec.feed(b"".join(lines), 100.0).samples
    for gate in time_gates(dec):
        gate.restart()  # what SerialSource does after a reconnection
    again = dec.feed(lines[2] + lines[3] + format_line(t0 + 0.4, (0.0, 0.0, 1.0)), 102.0)
    assert [s.t for s in first] == pytest.approx([t0 + 0.1 * k for k in range(4)], abs=1e-6)
    assert [s.t for s in again.samples] == pytest.approx([t0 + 0.4], abs=1e-6)
    assert again.rejects == ["non_increasing_time"] * 2
    assert sum(g.restarts for g in time_gates(dec)) == 0
    for gate in time_gates(dec):
        gate.restart()
    reset = dec.feed(format_line(2.9, (0.0, 0.0, 1.0)), 105.0).samples  # 3 s away, 2.9 s up
    assert [s.t for s in reset] == pytest.approx([t0 + 0.4 + 3.0], abs=1e-6)  # host gap
    assert sum(g.restarts for g in time_gates(dec)) == 1