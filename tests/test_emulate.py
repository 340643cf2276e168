"""Device emulation end to end, no hardware: recordings served on a pty and on a python-can bus.

The serial tests run ``mlsstream emulate`` and ``mlsstream run`` as two real
processes talking over a pseudo-terminal, with a UDP sink on 127.0.0.1; the
CAN test runs both commands in-process (python-can's ``virtual`` bus does not
cross processes).  The smoothed output must equal ``smooth_timed`` of the
recording in the same mode to 1e-9 m.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("serial")

from adapters.emulate import EmulationStats, PtyDevice, serial_encoder, serve_serial
from adapters.recordings import read_recording
from mlsstream.cli import main
from mlsstream.errors import ConfigError
from mlsstream.offline import smooth_timed
from mlsstream.sample import Flag
from mlsstream.sources import Source, open_source
from tests.canfixtures import MICROMETRE_FD_DBC, MICROMETRE_FD_MAP, write_mapping_files

ROOT = Path(__file__).resolve().parents[1]
TWO_HANDS = ROOT / "recordings" / "two_hands.csv"
HELIX = ROOT / "recordings" / "demo_helix.csv"


def first_seconds(path: Path, seconds: float, folder: Path) -> Path:
    """The first ``seconds`` of a recording, written as a CSV in ``folder`` (keeps tests short)."""
    from adapters.recordings import write_csv

    out = folder / f"{path.stem}_{seconds:g}s.csv"
    write_csv(out, [s for s in read_recording(path) if s.t < seconds])
    return out


class UdpCollector:
    """A UDP server on 127.0.0.1 collecting JSON datagrams in a thread."""

    def __init__(self) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(0.2)
        self.port = self.socket.getsockname()[1]
        self.records: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.records.append(json.loads(self.socket.recv(65536)))
            except TimeoutError:
                continue

    def close(self) -> list[dict]:
        """Stop, read what is still queued in the socket, and return every record."""
        self._stop.set()
        self._thread.join(10)
        self.socket.setblocking(False)
        try:
            while True:
                self.records.append(json.loads(self.socket.recv(65536)))
        except BlockingIOError:
            pass
        self.socket.close()
        return self.records


def offline_expectation(path: Path, mode: str, lag: float, **params: float
                        ) -> dict[str, dict[float, tuple]]:
    """tracker -> {t: smoothed position} from smooth_timed on the rows a device sends.

    An emulated device is silent during a gap, so the gap rows are left out here too.
    """
    samples = [s for s in read_recording(path) if not s.flags & Flag.MISSING]
    times = np.array([s.t for s in samples])
    points = np.array([s.position for s in samples])
    ids = [s.tracker for s in samples]
    result = smooth_timed(times, points, trackers=ids, mode=mode, lag=lag, **params)
    out: dict[str, dict[float, tuple]] = {}
    for i, s in enumerate(samples):
        if not s.flags & Flag.MISSING:
            out.setdefault(s.tracker, {})[s.t] = tuple(result.points[i])
    return out


def assert_matches(records: list[dict], expected: dict[str, dict[float, tuple]]) -> None:
    """Same trackers, same times (to 1 ns), positions within 1e-9 m."""
    expected = {tr: {round(t, 9): p for t, p in rows.items()} for tr, rows in expected.items()}
    got: dict[str, dict[float, tuple]] = {}
    for r in records:
        got.setdefault(r["id"], {})[round(r["t"], 9)] = (r["x"], r["y"], r["z"])
    assert sorted(got) == sorted(expected)
    for tracker, rows in expected.items():
        assert sorted(got[tracker]) == sorted(rows), tracker  # every sample, no extra
        err = max(max(abs(a - b) for a, b in zip(got[tracker][t], p, strict=True))
                  for t, p in rows.items())
        assert err <= 1e-9, (tracker, err)


@dataclass
class TwoProcessRun:
    """What :func:`emulate_then_run` saw: both exit codes, both stderr texts, the UDP records."""

    emulator_code: int
    emulator_err: str
    run_code: int
    run_err: str
    records: list[dict]


def emulate_then_run(
    recording: Path,
    target: str,
    source_for: Callable[[str], str],
    *,
    emulator_args: Sequence[str] = (),
    stop_emulator: bool = False,
) -> TwoProcessRun:
    """``mlsstream emulate RECORDING --as TARGET`` and ``mlsstream run SOURCE`` as two processes.

    The emulator prints its pty path; ``source_for(path)`` gives the source URL of the
    reader, which smooths in fixed-lag mode (lag 0.05 s, time scale 0.03) into a UDP
    sink on 127.0.0.1.  ``stop_emulator`` sends SIGTERM once the reader is done (for an
    emulator that lingers).
    """
    udp = UdpCollector()
    emulator = subprocess.Popen(
        [sys.executable, "-m", "mlsstream", "emulate", str(recording), "--as", target,
         "--speed", "8", "--wait", "60", *emulator_args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = emulator.stdout.readline().strip()
        assert path.startswith("/dev/")
        run = subprocess.run(
            [sys.executable, "-m", "mlsstream", "run", source_for(path),
             "--mode", "fixed-lag", "--lag", "0.05", "--time-scale", "0.03",
             "--sink", f"udp://127.0.0.1:{udp.port}"],
            cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
        if stop_emulator:
            emulator.send_signal(signal.SIGTERM)
        emulator_err = emulator.communicate(timeout=60)[1]
    finally:
        if emulator.poll() is None:
            emulator.kill()
        records = udp.close()
    return TwoProcessRun(emulator.returncode, emulator_err, run.returncode, run.stderr, records)


def emulate_and_read(
    samples: list, protocol: str, options: str = "", *, settle: float = 1.0
) -> tuple[list, EmulationStats, Source]:
    """Serve ``samples`` as a ``protocol`` device on a pty and read them back through
    ``serial:PATH?protocol=...`` (no reconnection).

    Returns what the source yielded, the emulator's statistics and the (closed) source.
    """
    device = PtyDevice()
    stop = threading.Event()
    served: list[EmulationStats] = []
    server = threading.Thread(
        target=lambda: served.append(
            serve_serial(
                samples, device, serial_encoder(protocol), speed=math.inf, stop=stop, settle=settle
            )
        )
    )
    server.start()
    source = open_source(f"serial:{device.path}?protocol={protocol}{options}&reconnect=0")
    got: list = []
    try:
        reader = threading.Thread(target=lambda: got.extend(source))
        reader.start()
        server.join(60)
        device.close()
        reader.join(60)
    finally:
        stop.set()
        source.close()
        device.close()
    return got, served[0], source


def test_pty_emulation_round_trips_csv_lines_through_the_serial_source():
    samples = [s for s in read_recording(TWO_HANDS) if not s.flags & Flag.MISSING]
    got, served, source = emulate_and_read(samples, "csv", settle=0.3)
    assert served.samples == len(samples) == 1440 - 23
    assert [(s.t, s.position, s.tracker) for s in got] == [
        (s.t, s.position, s.tracker) for s in samples]
    assert source.stats.good == len(samples)


def test_two_processes_emulated_serial_device_to_udp_equals_offline_smoothing(tmp_path):
    """`mlsstream emulate --as serial:csv` | pty | `mlsstream run ... --sink udp://` == smooth_timed.

    The first 4 s of two_hands: two trackers and the left hand's occlusion at 3.0-3.25 s.
    """
    recording = first_seconds(TWO_HANDS, 4.0, tmp_path)
    done = emulate_then_run(
        recording, "serial:csv", lambda path: f"serial:{path}?protocol=csv&reconnect=0"
    )
    assert done.emulator_code == 0, done.emulator_err
    assert done.run_code == 0, done.run_err
    assert "received 697 = emitted 697 + rejected 0 + dropped 0" in done.run_err  # 720 - 23 gaps
    assert_matches(
        done.records, offline_expectation(recording, "fixed-lag", 0.05, time_scale=0.03)
    )


def _stalled_serial_emulation(close_reader: bool) -> tuple[EmulationStats | None, int]:
    """serve_serial of many CSV lines to a reader that opens the pty and never reads; the
    reader closes it after 1 s, or ``stop`` is set (what SIGINT does).  Returns the stats
    (None when serve_serial was still blocked 15 s later) and the samples offered."""
    import os

    from mlsstream.sample import Sample

    samples = [Sample(k * 1e-3, (k * 1e-4, 0.5, 1.0)) for k in range(20000)]
    device = PtyDevice()
    stop = threading.Event()
    served: list[EmulationStats] = []
    reader = os.open(device.path, os.O_RDWR | os.O_NOCTTY)
    sender = threading.Thread(target=lambda: served.append(serve_serial(
        samples, device, serial_encoder("csv"), speed=math.inf, stop=stop, settle=0)))
    sender.start()
    try:
        stop.wait(1.0)  # the pty's buffer is full by now
        if close_reader:
            os.close(reader)
        else:
            stop.set()
        sender.join(15)
        return (served[0] if served else None), len(samples)
    finally:
        stop.set()
        if sender.is_alive():  # unblock the old blocking write: drain the pty until it ends
            drain = reader if not close_reader else os.open(device.path, os.O_RDWR | os.O_NOCTTY)
            os.set_blocking(drain, False)
            while sender.is_alive():
                with contextlib.suppress(BlockingIOError):
                    os.read(drain, 65536)
            os.close(drain)
        if not close_reader:
            os.close(reader)
        device.close()


def test_serial_emulation_ends_when_the_reader_closes_the_device_unread():
    """A reader that goes away while the pty's buffer is full: the write fails at once with
    the reason, and the summary counts the rest as not sent (the write blocked for ever)."""
    stats, offered = _stalled_serial_emulation(close_reader=True)
    assert stats is not None, "serve_serial still blocked 15 s after the reader left"
    assert stats.errors == ["write failed: [Errno 5] the reader closed the device"]
    assert 0 < stats.samples < offered


def test_serial_emulation_stops_on_a_signal_while_the_reader_does_not_read():
    """``stop`` (SIGINT/SIGTERM) ends a write that waits for a reader that does not read,
    instead of being ignored until the reader reads again."""
    stats, offered = _stalled_serial_emulation(close_reader=False)
    assert stats is not None, "serve_serial still blocked 15 s after stop was set"
    assert 0 < stats.samples < offered
    assert stats.errors == ["the reader did not read everything before the end"]


def test_polhemus_emulation_delivers_every_station():
    """Liberty binary over a pty: float32 inches, so positions agree to 1e-6 m."""
    samples = [s for s in read_recording(TWO_HANDS) if not s.flags & Flag.MISSING][:400]
    got, _, _ = emulate_and_read(samples, "polhemus")
    stations = {"left": "1", "right": "2"}
    assert len(got) == len(samples)
    for want, have in zip(samples, got, strict=True):
        assert have.tracker == stations[want.tracker]
        np.testing.assert_allclose(have.position, want.position, atol=1e-6)


def test_emulate_rejects_bad_targets(capsys):
    assert main(["emulate", str(HELIX), "--as", "serial:xmodem"]) == 2
    assert "protocol" in capsys.readouterr().err
    assert main(["emulate", str(HELIX), "--as", "usb:thing"]) == 2
    with pytest.raises(ConfigError, match="unknown"):
        serial_encoder("csv", {"colour": "red"})


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--speed", "-1", "argument --speed: must be a positive number, or 0 or max"),
        ("--wait", "-1", "argument --wait: must be a positive number of seconds, got '-1'"),
        ("--linger", "-2", "argument --linger: must be a non-negative number of seconds"),
        ("--loop", "0", "argument --loop: must be a whole number, at least 1, got '0'"),
    ],
)
def test_bad_flag_values_are_usage_errors_that_state_the_rule(flag, value, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["emulate", str(HELIX), "--as", "serial:csv", flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert message in err


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("serial:csv?units=ft", "units must be one of m, cm, mm, in, got 'ft'"),
        ("serial:csv?precision=x", "precision must be a whole number of digits"),
        ("serial:csv?checksum=maybe", "checksum must be a boolean"),
        ("serial:polhemus?units=m", "units must be one of in, cm, got 'm'"),
        ("serial:mavlink?enu=2", "enu must be a boolean"),
        ("serial:nmea", "nmea emulation carries one tracker; choose one with --tracker"),
    ],
)
def test_bad_target_options_fail_before_a_device_is_advertised(target, message, capsys):
    recording = TWO_HANDS if "nmea" in target else HELIX
    # --wait: before the fix the pty was advertised and the error came only with a reader
    assert main(["emulate", str(recording), "--as", target, "--wait", "0.2"]) == 2
    out, err = capsys.readouterr()
    assert out == ""  # no device path
    assert len(err.strip().splitlines()) == 1
    assert message in err


def test_nmea_emulation_sends_at_most_one_fix_per_gga_time_step(tmp_path):
    """A 120 Hz recording as GGA (10 ms time steps): a reader rejects no repeated time."""
    pytest.importorskip("pynmea2")
    pytest.importorskip("pymap3d")
    recording = first_seconds(HELIX, 2.0, tmp_path)  # 240 samples at 120 Hz
    done = emulate_then_run(
        recording, "serial:nmea", lambda path: f"serial:{path}?protocol=nmea&reconnect=0"
    )
    assert done.emulator_code == 0, done.emulator_err
    assert done.run_code == 0, done.run_err
    assert "dropping 40 of 240 samples that would repeat a GGA time" in done.emulator_err
    assert "sent 200 samples" in done.emulator_err
    assert "dropped 40 repeating a time" in done.emulator_err
    assert "received 200 = emitted 200 + rejected 0 + dropped 0" in done.run_err
    times = sorted(r["t"] for r in done.records)
    assert len(times) == 200
    assert np.diff(times).min() > 0.009  # at most 100 fixes a second


def test_emulation_summary_accounts_for_every_row_read(tmp_path):
    """Rows the recording reader rejected are in the emulator's summary, by reason, so that
    sent + gaps + rejected = rows read (they were left out: 'sent 240 ..., skipped 2 gaps').

    Two passes (--loop 2): later passes count their samples again, as the replay does."""
    lines = first_seconds(HELIX, 1.0, tmp_path).read_text().splitlines(keepends=True)
    bad = ["0.0851,abc,0,1\n", "0.0852,1,2,3,4\n", "0.0853,,,\n"]  # not a number, 5 fields, gap
    recording = tmp_path / "with_bad_rows.csv"
    recording.write_text("".join(lines[:12] + bad + lines[12:]))  # 120 samples + 3 rows
    done = emulate_then_run(
        recording, "serial:csv", lambda path: f"serial:{path}?protocol=csv&reconnect=0",
        emulator_args=["--loop", "2"],
    )
    assert done.emulator_code == 0, done.emulator_err
    assert done.run_code == 0, done.run_err
    summary = done.emulator_err.strip().splitlines()[-1]
    assert re.fullmatch(
        r"mlsstream emulate: read 244 rows: sent 240 samples \(240 records, \d+ bytes\), "
        r"skipped 2 gaps, rejected 2 \(field_count 1, not_a_number 1\)", summary), summary
    assert "received 240 = emitted 240 + rejected 0 + dropped 0" in done.run_err


def test_emulation_summary_counts_what_was_left_out_and_not_sent(capsys):
    """--tracker and an emulator that stops early (no reader): the summary still adds up."""
    assert main(["emulate", str(TWO_HANDS), "--as", "serial:csv", "--tracker", "left",
                 "--wait", "0.2"]) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "mlsstream emulate: read 1440 rows: sent 0 samples (0 records, 0 bytes), skipped 0 "
        "gaps, rejected 0, left out 720 of other trackers, not sent 720 (stopped before the "
        "end); no reader opened the device")


def test_distinct_gga_times_keeps_the_first_sample_of_each_step_and_every_gap():
    from adapters.emulate import distinct_gga_times
    from mlsstream.sample import Sample

    gap = Sample(0.004, (math.nan,) * 3, flags=Flag.MISSING)
    samples = [Sample(0.0, (0.0, 0.0, 0.0)), Sample(0.003, (0.0, 0.0, 0.0)), gap,
               Sample(0.012, (0.0, 0.0, 0.0)), Sample(0.014, (0.0, 0.0, 0.0)),
               # across midnight: 86399.996 s is sent as 00:00:00.00 (of the next day)
               Sample(86399.99, (0.0, 0.0, 0.0)), Sample(86399.996, (0.0, 0.0, 0.0)),
               Sample(86400.001, (0.0, 0.0, 0.0)), Sample(86400.011, (0.0, 0.0, 0.0))]
    kept, dropped = distinct_gga_times(samples)
    assert [s.t for s in kept] == [0.0, 0.004, 0.012, 86399.99, 86399.996, 86400.011]
    assert dropped == 3 == len(samples) - len(kept)  # 0.003, 0.014 and 86400.001


# --------------------------------------------------------------------------- CAN

def emulate_then_run_in_process(
    recording: str, target: str, channel: str, source: str
) -> tuple[list[int], int, list[dict]]:
    """``mlsstream emulate RECORDING --as TARGET`` (in a thread, once the reader's bus has
    joined the virtual ``channel``) and ``mlsstream run SOURCE`` smoothing in fixed-lag
    mode (lag 0.05 s, time scale 0.03) into a UDP sink on 127.0.0.1, in one process
    (python-can's virtual bus does not cross processes).  Returns the emulator's exit
    codes, the run's and the UDP records."""
    from can.interfaces import virtual

    udp = UdpCollector()
    ready = threading.Event()
    codes: list[int] = []

    def emulate():
        # start sending only once the reader's bus has joined the channel
        while not ready.wait(0.01):
            if len(virtual.channels.get(channel, ())) >= 1:
                ready.set()
        codes.append(main(["emulate", recording, "--as", target, "--speed", "10", "-q"]))

    sender = threading.Thread(target=emulate)
    sender.start()
    try:
        code = main(["run", source, "--mode", "fixed-lag", "--lag", "0.05", "--time-scale",
                     "0.03", "--sink", f"udp://127.0.0.1:{udp.port}", "-q"])  # fmt: skip
    finally:
        ready.set()
        sender.join(120)
        records = udp.close()
    return codes, code, records


def test_emulated_can_bus_to_udp_equals_offline_smoothing(tmp_path):
    """`mlsstream emulate --as can:virtual/..` and `mlsstream run can:virtual/..` in one process.

    Positions travel as int32 micrometres in one CAN FD frame (the recording
    is rounded to 1 um), the time as the frame timestamp.
    """
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    dbc, mapping = write_mapping_files(tmp_path, MICROMETRE_FD_DBC, MICROMETRE_FD_MAP)
    recording = first_seconds(HELIX, 4.0, tmp_path)
    channel = f"mlsstream-test-{uuid.uuid4().hex[:8]}"
    codes, code, records = emulate_then_run_in_process(
        str(recording),
        f"can:virtual/{channel}?map={mapping}&dbc={dbc}",
        channel,
        f"can:virtual/{channel}?map={mapping}&dbc={dbc}&idle_timeout=2",
    )
    assert codes == [0]
    assert code == 0
    assert len(records) == 480
    assert_matches(records, offline_expectation(recording, "fixed-lag", 0.05, time_scale=0.03))


def test_a_failed_can_send_ends_the_emulation_with_the_summary_not_a_traceback(capsys):
    """A reader whose queue is full makes the virtual bus's send fail (after its 5 s
    timeout): the emulation stops with exit 1, and the summary counts the samples not sent
    and names the failure (it was a CanOperationError traceback and no summary)."""
    can = pytest.importorskip("can")
    channel = f"mlsstream-test-{uuid.uuid4().hex[:8]}"
    reader = can.Bus(interface="virtual", channel=channel, rx_queue_size=3)  # never read
    try:
        code = main(["emulate", str(HELIX), "--as", f"can:virtual/{channel}?raw=int16mm",
                     "--speed", "max"])  # fmt: skip
    finally:
        reader.shutdown()
    err = capsys.readouterr().err
    assert code == 1, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (
        "mlsstream emulate: read 1200 rows: sent 3 samples (3 records, 24 bytes), skipped 0 "
        "gaps, rejected 0, not sent 1197 (stopped before the end); sending sample 4 failed: "
        "Could not send message to one or more recipients")


def test_nmea_emulation_round_trips_positions_about_the_first_fix():
    pytest.importorskip("pynmea2")
    pytest.importorskip("pymap3d")
    # GNSS rates: every 12th sample of a 120 Hz recording is 10 Hz (GGA time has 10 ms steps)
    samples = read_recording(ROOT / "recordings" / "reach_hold.csv")[::12]
    got, _, _ = emulate_and_read(samples, "nmea")
    assert len(got) == len(samples)
    first = np.array(samples[0].position)
    for want, have in zip(samples, got, strict=True):
        assert have.t == pytest.approx(want.t, abs=0.006)  # GGA time has 2 decimals
        np.testing.assert_allclose(have.position, np.array(want.position) - first, atol=1e-3)


def test_mavlink_emulation_round_trips_through_the_mavlink_decoder():
    pytest.importorskip("pymavlink")
    samples = [s for s in read_recording(TWO_HANDS) if not s.flags & Flag.MISSING][:300]
    got, _, _ = emulate_and_read(samples, "mavlink", "&enu=1")
    assert len(got) == len(samples)
    systems = {"left": "1.1:mocap", "right": "2.1:mocap"}
    for want, have in zip(samples, got, strict=True):
        assert have.tracker == systems[want.tracker]
        assert have.t == pytest.approx(want.t, abs=1e-6)  # microseconds
        np.testing.assert_allclose(have.position, want.position, atol=1e-6)  # float32


def test_mavlink_local_emulation_sends_unix_times_as_a_wrapping_time_boot_ms():
    """LOCAL_POSITION_NED carries uint32 milliseconds: a recording stamped with Unix times
    (TUM RGB-D ground truth) is sent modulo 2**32 ms, as an autopilot's counter wraps, with
    its intervals kept (it was a struct.error traceback at the first sample)."""
    pytest.importorskip("pymavlink")
    from adapters.serialport import decoder_class
    from mlsstream.sample import Sample

    times = [1305031098.6659 + 0.01 * k for k in range(5)]
    encode = serial_encoder("mavlink", {"message": "local"})
    wire = b"".join(encode(Sample(t, (1.0, 2.0, 3.0)), k) for k, t in enumerate(times))
    decoded = decoder_class("mavlink").from_options({"enu": "1"}).feed(wire, 0.0)
    assert decoded.rejects == []
    assert [s.t for s in decoded.samples] == [(round(t * 1e3) % 2**32) / 1e3 for t in times]
    assert all(s.position == pytest.approx((1.0, 2.0, 3.0)) for s in decoded.samples)


SLCAN_DBC = """VERSION ""
NS_ :
BS_:
BU_: TRK HOST
BO_ 801 TRK_XY: 8 TRK
 SG_ X : 0|24@1- (1e-06,0) [-8.388608|8.388607] "m" HOST
 SG_ Y : 24|24@1- (1e-06,0) [-8.388608|8.388607] "m" HOST
 SG_ Counter : 48|8@1+ (1,0) [0|255] "" HOST
BO_ 802 TRK_ZT: 8 TRK
 SG_ Z : 0|24@1- (1e-06,0) [-8.388608|8.388607] "m" HOST
 SG_ Counter : 24|8@1+ (1,0) [0|255] "" HOST
 SG_ TimeUs : 32|32@1+ (1,0) [0|4294967295] "us" HOST
"""

SLCAN_MAP = """[can.map]
x = { message = "TRK_XY", signal = "X" }
y = { message = "TRK_XY", signal = "Y" }
z = { message = "TRK_ZT", signal = "Z" }
counter = [{ message = "TRK_XY", signal = "Counter" }, { message = "TRK_ZT", signal = "Counter" }]
timestamp = { message = "TRK_ZT", signal = "TimeUs", scale = 1e-6 }
"""


def test_two_processes_emulated_slcan_adapter_to_udp_equals_offline_smoothing(tmp_path):
    """`mlsstream emulate --as can:slcan` (a fake USB-CAN adapter on a pty) read by
    `mlsstream run can:slcan/PTY` through python-can's real slcan interface.

    Classic frames: X, Y in one, Z with a microsecond device timestamp in the other,
    paired by counter; 24-bit micrometre signals carry the recording exactly.
    """
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    dbc, mapping = write_mapping_files(tmp_path, SLCAN_DBC, SLCAN_MAP)
    recording = first_seconds(HELIX, 4.0, tmp_path)
    done = emulate_then_run(
        recording,
        f"can:slcan?map={mapping}&dbc={dbc}",
        lambda path: (
            f"can:slcan/{path}?map={mapping}&dbc={dbc}&bitrate=500000&idle_timeout=1"
            "&sleep_after_open=0"
        ),
        emulator_args=["--linger", "10"],
        stop_emulator=True,  # the reader is done: stop lingering
    )
    assert done.emulator_code == 0, done.emulator_err
    assert "sent 480 samples (960 records" in done.emulator_err
    assert done.run_code == 0, done.run_err
    assert "emitted 480" in done.run_err
    assert_matches(
        done.records, offline_expectation(recording, "fixed-lag", 0.05, time_scale=0.03)
    )


# --------------------------------------------------------------------------- CAN logs


def _helix_can_log(folder: Path, seconds: float = 4.0) -> tuple[Path, Path, Path, Path]:
    """The helix's first seconds as a candump log of the micrometre CAN FD mapping, with a
    frame recorded on another bus and a malformed line; returns (log, recording, dbc, map)."""
    from adapters.recordings import write_can_log

    dbc, mapping = write_mapping_files(folder, MICROMETRE_FD_DBC, MICROMETRE_FD_MAP)
    recording = first_seconds(HELIX, seconds, folder)
    log = folder / "helix.log"
    write_can_log(log, read_recording(recording), map=mapping, dbc=dbc)
    lines = log.read_text().splitlines()
    t_other = lines[10].split(")")[0] + ")"
    lines[10:10] = [f"{t_other} can1 123#DEADBEEF R", "(not a frame"]
    log.write_text("\n".join(lines) + "\n")
    return log, recording, dbc, mapping


def _in_process_emulation(argv: list[str], channel: str) -> tuple[list, list[int]]:
    """Run ``mlsstream emulate`` in a thread once a reader has joined the virtual
    ``channel``; returns the frames that reader received and the exit code."""
    import can

    reader = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    codes: list[int] = []
    sender = threading.Thread(target=lambda: codes.append(main(argv)))
    sender.start()
    got = []
    try:
        while sender.is_alive() or got[-1:] != [None]:
            message = reader.recv(0.2)
            if message is None and not sender.is_alive():
                break
            if message is not None:
                got.append(message)
    finally:
        sender.join(60)
        reader.shutdown()
    return got, codes


def test_a_can_log_is_sent_frame_by_frame_as_recorded(tmp_path, capsys):
    """No mapping on the target: every frame of the kept channel goes out with its id, data,
    FD flags and recorded timestamp, the second --loop pass one span and one frame interval
    later; the malformed line and the other bus's frame are counted."""
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    from adapters.canlog import read_log

    log, _, _, _ = _helix_can_log(tmp_path)
    recorded = [m for m in read_log(log, reject=lambda reason: None) if m.channel == "vcan0"]
    channel = f"mlsstream-test-{uuid.uuid4().hex[:8]}"
    argv = ["emulate", f"{log}?channel=vcan0", "--as", f"can:virtual/{channel}",
            "--speed", "max", "--loop", "2"]  # fmt: skip
    got, codes = _in_process_emulation(argv, channel)
    assert codes == [0]
    assert len(recorded) == 480
    assert len(got) == 960
    span = recorded[-1].timestamp - recorded[0].timestamp
    step = span + span / 479
    for k in range(2):
        for sent, want in zip(got[480 * k : 480 * (k + 1)], recorded, strict=True):
            assert (sent.arbitration_id, bytes(sent.data), sent.is_fd) == (
                want.arbitration_id, bytes(want.data), want.is_fd)  # fmt: skip
            assert sent.timestamp == pytest.approx(want.timestamp + k * step, abs=1e-6)
    data = sum(len(m.data) for m in recorded)
    assert (
        f"read 482 frames: sent 960 frames ({2 * data} bytes) in 2 passes, rejected 1 "
        "(malformed_frame 1), left out 1 of other channels" in capsys.readouterr().err
    )


def test_a_can_log_sent_as_recorded_smooths_as_the_recording_does(tmp_path):
    """`mlsstream emulate drive.log --as can:virtual/..` read live by `mlsstream run` with the
    mapping: the smoothed output equals offline smoothing of the recording the log holds."""
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    log, recording, dbc, mapping = _helix_can_log(tmp_path)
    channel = f"mlsstream-test-{uuid.uuid4().hex[:8]}"
    codes, code, records = emulate_then_run_in_process(
        f"{log}?channel=vcan0",
        f"can:virtual/{channel}",
        channel,
        f"can:virtual/{channel}?map={mapping}&dbc={dbc}&idle_timeout=2",
    )
    assert codes == [0]
    assert code == 0
    assert len(records) == 480
    assert_matches(records, offline_expectation(recording, "fixed-lag", 0.05, time_scale=0.03))


def test_a_can_log_decoded_by_its_mapping_is_served_on_a_serial_device(tmp_path):
    """RECORDING?map=..&dbc=..: the log's samples go to any target, here CSV lines on a pty
    read by `mlsstream run` in another process."""
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    log, recording, dbc, mapping = _helix_can_log(tmp_path)
    done = emulate_then_run(
        f"{log}?map={mapping}&dbc={dbc}&channel=vcan0",
        "serial:csv",
        lambda path: f"serial:{path}?protocol=csv&reconnect=0",
    )
    assert done.emulator_code == 0, done.emulator_err
    assert "read 482 rows: sent 480 samples (480 records, " in done.emulator_err
    assert "rejected 2 (malformed_frame 1, other_channel 1)" in done.emulator_err
    assert done.run_code == 0, done.run_err
    assert_matches(
        done.records, offline_expectation(recording, "fixed-lag", 0.05, time_scale=0.03)
    )


def _slcan_host_goes_quiet(shut_down: bool) -> tuple[EmulationStats | None, int]:
    """serve_can_frames of many frames on an emulated SLCAN adapter whose python-can host
    reads a few and then shuts down (or, ``shut_down=False``, stops reading).  Returns the
    stats (None when the emulator was still blocked 15 s later) and the frames offered."""
    import os

    can = pytest.importorskip("can")
    from adapters.emulate import SlcanDevice, serve_can_frames

    frames = [can.Message(timestamp=k * 1e-3, arbitration_id=0x100, data=bytes(8),
                          is_extended_id=False) for k in range(5000)]  # fmt: skip
    device = SlcanDevice()
    stop = threading.Event()
    served: list[EmulationStats] = []
    host = can.Bus(interface="slcan", channel=device.path, bitrate=500000, sleep_after_open=0)
    sender = threading.Thread(target=lambda: served.append(
        serve_can_frames(frames, device, speed=math.inf, stop=stop)))
    try:
        assert device.wait_open(stop, timeout=10)
        sender.start()
        assert all(host.recv(5) is not None for _ in range(10))
        if shut_down:
            host.shutdown()  # sends C: the channel is closed
        sender.join(15)
        return (served[0] if served else None), len(frames)
    finally:
        stop.set()
        os.set_blocking(device.slave, False)
        while sender.is_alive():  # unblock an old blocking write: drain the pty
            with contextlib.suppress(BlockingIOError):
                os.read(device.slave, 65536)
        if not shut_down:
            host.shutdown()
        device.shutdown()


def test_a_can_log_on_slcan_ends_when_the_host_closes_the_channel():
    """python-can's slcan host shuts down mid-log: the next send fails with the reason and
    the rest is not sent (the adapter held its own pty open, so it wrote on, then blocked
    for ever, deaf to SIGINT, once the pty buffer was full)."""
    stats, offered = _slcan_host_goes_quiet(shut_down=True)
    assert stats is not None, "the emulator was still blocked 15 s after the host left"
    assert 10 <= stats.records < offered
    assert stats.errors == [
        f"sending frame {stats.records + 1} failed: [Errno 107] the host closed the SLCAN channel"
    ]


def test_a_can_log_on_slcan_gives_up_when_the_host_stops_reading():
    """A host that keeps the channel open and reads nothing: send honours its 5 s timeout."""
    stats, offered = _slcan_host_goes_quiet(shut_down=False)
    assert stats is not None, "the emulator was still blocked 15 s after the host stalled"
    assert 10 <= stats.records < offered
    assert stats.errors == [
        f"sending frame {stats.records + 1} failed: the host read nothing for 5 s"
    ]


def test_looped_frames_shift_each_pass_by_the_span_and_one_interval():
    import can

    from adapters.emulate import looped_frames

    frames = [can.Message(timestamp=t, arbitration_id=i) for t, i in
              [(10.0, 1), (10.0, 2), (10.5, 1), (11.0, 1), (11.0, 2)]]  # fmt: skip
    out = list(looped_frames(frames, 3))
    step = 1.0 + 1.0 / 2  # span 1 s; id 1 has 3 frames: one interval 0.5 s
    assert [m.timestamp for m in out] == [t + k * step for k in range(3) for t in
                                          (10.0, 10.0, 10.5, 11.0, 11.0)]  # fmt: skip
    assert [m.arbitration_id for m in out] == [1, 2, 1, 1, 2] * 3
    assert [m.timestamp for m in frames] == [10.0, 10.0, 10.5, 11.0, 11.0]  # not moved


@pytest.mark.parametrize(
    ("recording", "target", "extra", "message"),
    [
        ("{log}?map={map}", "can:virtual/x", [],
         "RECORDING option 'map' decodes a CAN log into samples, but the target names no mapping"),
        ("{log}", "can:virtual/x", ["--tracker", "0"],
         "--tracker selects decoded samples; a CAN log sent as recorded has none"),
        ("{log}", "can:virtual/x?map={map}&dbc={dbc}", [],
         "a CAN log is decoded into samples with its mapping: give RECORDING as PATH?map="),
        ("{log}", "serial:csv", [], "a CAN log is decoded into samples with its mapping"),
        ("{log}?speed=2", "can:virtual/x", [], "RECORDING option 'speed': give it as --speed"),
        ("{log}?channel", "can:virtual/x", [], "RECORDING"),
    ],
)
def test_can_log_emulation_errors_say_what_to_give(tmp_path, capsys, recording, target, extra,
                                                   message):  # fmt: skip
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    log, _, dbc, mapping = _helix_can_log(tmp_path, seconds=0.5)
    fill = {"log": log, "map": mapping, "dbc": dbc}
    argv = ["emulate", recording.format(**fill), "--as", target.format(**fill), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_two_processes_a_can_log_played_on_an_emulated_slcan_adapter(tmp_path):
    """`mlsstream emulate drive.log --as can:slcan` plays the log's classic frames through a
    fake USB-CAN adapter on a pty; `mlsstream run can:slcan/PTY?map=..` decodes them (the
    device timestamp signal keeps the recorded times) and smooths as offline does."""
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    from adapters.recordings import write_can_log

    dbc, mapping = write_mapping_files(tmp_path, SLCAN_DBC, SLCAN_MAP)
    recording = first_seconds(HELIX, 4.0, tmp_path)
    log = tmp_path / "slcan.log"
    assert write_can_log(log, read_recording(recording), map=mapping, dbc=dbc) == 960
    done = emulate_then_run(
        log,
        "can:slcan",
        lambda path: (
            f"can:slcan/{path}?map={mapping}&dbc={dbc}&bitrate=500000&idle_timeout=1"
            "&sleep_after_open=0"
        ),
        emulator_args=["--linger", "10"],
        stop_emulator=True,
    )
    assert done.emulator_code == 0, done.emulator_err
    assert "read 960 frames: sent 960 frames (" in done.emulator_err
    assert done.run_code == 0, done.run_err
    assert "emitted 480" in done.run_err
    assert_matches(
        done.records, offline_expectation(recording, "fixed-lag", 0.05, time_scale=0.03)
    )


def test_error_frames_of_a_can_log_are_counted_not_sent(tmp_path):
    """A candump error frame (CAN_ERR_FLAG) went out on can:slcan as a data frame with id 0;
    a controller reports errors, it does not send them."""
    pytest.importorskip("can")
    from adapters.emulate import read_log_frames
    from mlsstream.sources import SourceStats

    log = tmp_path / "errors.log"
    log.write_text(
        "(1.000000) vcan0 310#0102\n"
        "(1.010000) vcan0 20000080#0000000000000000\n"
        "(1.020000) vcan0 310#0304\n"
    )
    stats = SourceStats()
    frames = read_log_frames(log, stats, channel="vcan0")
    assert [bytes(m.data) for m in frames] == [b"\x01\x02", b"\x03\x04"]
    assert not any(m.is_error_frame for m in frames)
    assert (stats.received, stats.good, dict(stats.rejected)) == (3, 2, {"error_frame": 1})


def test_a_missing_recording_is_named_before_its_format_is_questioned(tmp_path, capsys):
    missing = tmp_path / "drive.log"
    assert main(["emulate", str(missing), "--as", "serial:csv"]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err
    assert str(missing) in err
    assert "mapping" not in err


def test_mavlink_mocap_refuses_negative_times_before_advertising_a_device(tmp_path, capsys):
    """time_usec is unsigned: a recording from t = -1 s died with a struct.error traceback at
    its first sample, after the device path had been printed for a reader."""
    recording = tmp_path / "early.csv"
    recording.write_text("t,x,y,z\n" + "".join(f"{-1 + i / 100:.2f},0,0,{i}\n" for i in range(5)))
    assert main(["emulate", str(recording), "--as", "serial:mavlink"]) == 2
    out, err = capsys.readouterr()
    assert out == ""  # no device advertised
    assert "serial:mavlink?message=mocap sends times from 0" in err
    assert "this recording starts at -1 s" in err


def test_a_recording_with_nothing_to_send_advertises_no_device(tmp_path, capsys):
    """Every row rejected (or a gap): the emulator printed a device path and waited for a
    reader it had nothing to give."""
    recording = tmp_path / "bad.csv"
    recording.write_text("t,x,y,z\n0.0,a,b,c\n0.1,nan,nan,nan\n")
    assert main(["emulate", str(recording), "--as", "serial:csv", "--wait", "30"]) == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err.strip().splitlines()[-1] == (
        "mlsstream emulate: read 2 rows: sent 0 samples (0 records, 0 bytes), skipped 1 gaps, "
        "rejected 1 (not_a_number 1); nothing to send: the recording has no sample with a "
        "position"
    )
