"""``mlsstream run`` and ``mlsstream sources``: in-process CLI and a SIGTERM subprocess test.

Tests that need the streaming smoother use the real ``mlsstream.smoother``
when it is in this build and otherwise run with ``--raw`` (pass-through),
which exercises the same plumbing.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from adapters.recordings import read_recording, split_tracks
from mlsstream.cli import main

ROOT = Path(__file__).resolve().parents[1]
HELIX = ROOT / "recordings" / "demo_helix.csv"
HAVE_SMOOTHER = importlib.util.find_spec("mlsstream.smoother") is not None
# a fixed time scale keeps the smoother well ahead of 120 Hz on a loaded 2-core machine
SMOOTHING = (["--mode", "fixed-lag", "--lag", "0.05", "--time-scale", "0.03"] if HAVE_SMOOTHER
             else ["--raw"])


def test_run_replay_to_csv_file_raw_is_the_recording(tmp_path, capsys):
    out = tmp_path / "out.csv"
    assert main(["run", f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=max", "--raw",
                 "--sink", f"csv:{out}"]) == 0
    err = capsys.readouterr().err
    assert "received 1440 = emitted 1440 + rejected 0 + dropped 0" in err
    got = read_recording(out)
    want = read_recording(ROOT / "recordings" / "two_hands.csv")
    assert [(s.t, s.tracker, s.flags) for s in got] == [(s.t, s.tracker, s.flags) for s in want]


def test_run_to_stdout_jsonl(capsys):
    assert main(["run", f"replay:{HELIX}?speed=0", "--raw", "--sink", "stdout:?format=jsonl",
                 "-q"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert len(lines) == 1200
    assert json.loads(lines[0])["id"] == "0"
    assert captured.err == ""


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "nowhere.csv", "--raw"], "SCHEME:SPEC"),
        (["run", "replay:/nonexistent.csv", "--raw"], "no such file"),
        (["run", f"replay:{HELIX}?speed=fast", "--raw"], "speed"),
        (["run", f"replay:{HELIX}", "--raw", "--sink", "tcp://x"], "sink must look like"),
        (["run", f"replay:{HELIX}", "--raw", "--sink", "udp://127.0.0.1:0"], "port"),
        (["run", f"replay:{HELIX}?speed", "--raw"], "replay source options must look like"),
        (["run", f"replay:{HELIX}", "--raw", "--sink", "csv:o.csv?flags"], "key=value"),
    ],
)
def test_run_bad_arguments_are_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert message in err


@pytest.mark.parametrize(("where", "message"), [
    ("", "is a folder, not a file"),  # the run used to end with exit 0
    ("missing/out.csv", "does not exist"),
])
def test_a_csv_path_that_cannot_be_a_file_is_refused_at_start(tmp_path, capsys, where, message):
    assert main(["run", f"replay:{HELIX}?speed=0", "--raw", "--sink",
                 f"csv:{tmp_path / where}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"mlsstream run: error: csv sink PATH '{tmp_path / where}'")
    assert err.endswith(message)
    assert list(tmp_path.iterdir()) == []  # no temp file either


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", f"replay:{HELIX}", "--raw", "--duration", "-1"],
         "argument --duration: must be a positive number of seconds, got '-1'"),
        (["run", f"replay:{HELIX}", "--raw", "--duration", "inf"],
         "argument --duration: must be a positive number of seconds, got 'inf'"),
        (["record", f"replay:{HELIX}", "/nonexistent/out.csv", "--duration", "-3"],
         "argument --duration: must be a positive number of seconds, got '-3'"),
        (["run", f"replay:{HELIX}", "--raw", "--queue-size", "x"],
         "argument --queue-size: must be a whole number, at least 1, got 'x'"),
    ],
)
def test_bad_flag_values_are_usage_errors_that_state_the_rule(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert message in err


def test_run_help_lists_only_the_modes_run_accepts(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--mode {causal,fixed-lag} causal or fixed-lag (default fixed-lag)" in text


@pytest.mark.skipif(not HAVE_SMOOTHER, reason="mlsstream.smoother is not in this build")
def test_verbose_run_shows_the_effective_smoother_configuration(capsys):
    # the source is missing: -v reports the smoother, then the run stops before smoothing
    assert main(["-v", "run", "replay:/nonexistent.csv", "--mode", "causal"]) == 2
    line = capsys.readouterr().err.splitlines()[0]
    assert line == (
        "mlsstream run: smoother (seconds, metres): mode=causal lag=0 bandwidth=auto "
        "time_scale=auto smoothness=1 min_time_scale=0.004 max_time_scale=auto degree=2 "
        "time_degree=2 max_gap=auto capacity=256 noise=auto"
    )


def test_run_help_documents_every_scheme(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    for scheme in ("serial:", "can:", "replay:", "stdout:", "csv:", "udp://", "osc://", "lsl:"):
        assert scheme in text


def test_sources_lists_kinds_and_availability(capsys):
    assert main(["sources"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line for line in out.splitlines()[1:]}
    assert set(rows) >= {"serial", "can", "replay", "stdout", "csv", "udp", "osc", "lsl"}
    assert " ok " in rows["replay"]
    expected_osc = "ok" if importlib.util.find_spec("pythonosc") else "missing"
    assert expected_osc in rows["osc"]


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGTERM, 0), (signal.SIGINT, 130)])
def test_sigterm_loses_nothing_already_smoothed(tmp_path, signum, code):
    """SIGTERM (or Ctrl-C) mid-run: every sample emitted (seen on UDP) is in a complete CSV."""
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(60)
    port = listener.getsockname()[1]
    out = tmp_path / "out.csv"
    command = [sys.executable, "-m", "mlsstream", "run", f"replay:{HELIX}?speed=1", *SMOOTHING,
               "--sink", f"csv:{out}", "--sink", f"udp://127.0.0.1:{port}"]
    proc = subprocess.Popen(command, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        seen = [json.loads(listener.recv(65536)) for _ in range(200)]  # ~1.7 s of 10 s
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
        listener.settimeout(0.5)
        try:
            while True:
                seen.append(json.loads(listener.recv(65536)))
        except TimeoutError:
            pass
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == code, err
    emitted = int(re.search(r"emitted (\d+)", err).group(1))
    assert "UNBALANCED" not in err
    assert 200 <= emitted < 1200  # stopped early
    assert not list(tmp_path.glob(".out.csv.*"))  # no temporary file left behind
    lines = out.read_text().splitlines()
    assert lines[0] == "t,x,y,z,id,flags"
    assert all(len(line.split(",")) == 6 for line in lines[1:])  # no torn last row
    rows = read_recording(out)
    assert len(rows) == emitted
    # everything sent is in the file, in order (UDP itself may drop a datagram under load,
    # so the file may hold more than was seen, never less)
    seen_t = [r["t"] for r in seen]
    assert seen_t[:200] == [s.t for s in rows[:200]]
    seen_set = set(seen_t)
    assert seen_t == [s.t for s in rows if s.t in seen_set]


@pytest.mark.parametrize("name", ["run", "record"])
def test_a_csv_file_that_cannot_be_finished_fails_the_run(tmp_path, name):
    """The rename at the end fails (PATH became a folder meanwhile): exit 1, no temp file."""
    out = tmp_path / "out.csv"
    where = ["--raw", "--sink", f"csv:{out}"] if name == "run" else [str(out)]
    argv = [sys.executable, "-m", "mlsstream", name, f"replay:{HELIX}?speed=1&loop=100", *where,
            "--duration", "1", "-q"]
    proc = subprocess.Popen(argv, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".out.csv.*")) and time.monotonic() < deadline:
            time.sleep(0.01)  # the sink is open (and the 1 s run about to start)
        out.mkdir()
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    # even with -q, one line says which sink failed
    assert re.search(rf"^mlsstream {name}: failed: sink csv:{re.escape(str(out))}: close: "
                     r"IsADirectoryError", err, re.MULTILINE), err
    assert list(tmp_path.iterdir()) == [out]  # no temp file left
    assert list(out.iterdir()) == []


def test_duration_stops_a_run(tmp_path, capsys):
    start = time.monotonic()
    out = tmp_path / "o.csv"
    assert main(["run", f"replay:{HELIX}?speed=1", "--raw", "--duration", "0.3", "--sink",
                 f"csv:{out}"]) == 0
    assert time.monotonic() - start < 30
    assert 0 < len(read_recording(out)) < 1200


@pytest.mark.skipif(not HAVE_SMOOTHER, reason="mlsstream.smoother is not in this build")
@pytest.mark.parametrize("mode", ["causal", "fixed-lag"])
def test_run_replay_equals_offline_smoothing_in_the_same_mode(tmp_path, capsys, mode):
    """The live pipeline emits exactly what smooth_timed computes for the recording."""
    from adapters.recordings import split_tracks, write_csv
    from mlsstream.offline import smooth_timed

    # 2.9 to 3.7 s of two_hands: two trackers, and the left hand's occlusion at 3.0-3.25 s
    recording = tmp_path / "two_hands_part.csv"
    write_csv(recording, [s for s in read_recording(ROOT / "recordings" / "two_hands.csv")
                          if 2.9 <= s.t < 3.7])
    out = tmp_path / "out.csv"
    assert main(["run", f"replay:{recording}?speed=max", "--mode", mode, "--lag", "0.05",
                 "--sink", f"csv:{out}"]) == 0
    err = capsys.readouterr().err
    assert "UNBALANCED" not in err
    samples = read_recording(recording)
    import numpy as np

    times = np.array([s.t for s in samples])
    points = np.array([s.position for s in samples])
    ids = [s.tracker for s in samples]
    assert np.isnan(points).any()  # the occlusion is in the slice
    expected = smooth_timed(times, points, trackers=ids, mode=mode, lag=0.05)
    got = split_tracks(read_recording(out))
    for tracker in ("left", "right"):
        # every row the offline smoother gives a value (gap rows it bridges included)
        rows = [i for i, tid in enumerate(ids)
                if tid == tracker and np.isfinite(expected.points[i]).all()]
        np.testing.assert_array_equal(got[tracker].times, times[rows])
        np.testing.assert_allclose(got[tracker].points, expected.points[rows], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(got[tracker].flags, expected.flags[rows])


def test_record_captures_a_source_unsmoothed(tmp_path, capsys):
    out = tmp_path / "copy.csv"
    assert main(["record", f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=max",
                 str(out)]) == 0
    assert "received 1440" in capsys.readouterr().err
    want = read_recording(ROOT / "recordings" / "two_hands.csv")
    got = read_recording(out)
    assert [(s.t, s.tracker, s.flags) for s in got] == [(s.t, s.tracker, s.flags) for s in want]


def test_record_of_a_file_replayed_as_fast_as_possible_keeps_every_sample(tmp_path, capsys):
    """A replay at speed=max outruns the writer: the pipeline's full queues dropped three
    quarters of a large file's samples and record still exited 0; a capture now slows the
    source instead of dropping."""
    out = tmp_path / "copy.csv"
    src = f"replay:{ROOT / 'recordings' / 'demo_helix.csv'}?speed=max&loop=80"
    assert main(["record", src, str(out)]) == 0
    err = capsys.readouterr().err
    assert "received 96000 = emitted 96000 + rejected 0 + dropped 0" in err
    assert len(read_recording(out)) == 96000


def test_record_to_c3d_keeps_the_gaps(tmp_path):
    pytest.importorskip("ezc3d")
    out = tmp_path / "copy.c3d"
    assert main(["record", f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=max",
                 str(out), "-q"]) == 0
    got = read_recording(out)
    assert sum(1 for s in got if s.flags) == 23
    assert len(got) == 1440


def test_record_refuses_a_tum_out_for_a_source_declaring_two_trackers(tmp_path, capsys):
    """A replay declares its trackers: a TUM OUT (one trajectory) is refused in one line
    before anything is read (it used to fail only after the whole capture, writing nothing)."""
    out = tmp_path / "two.tum"
    assert main(["record", f"replay:{ROOT / 'recordings' / 'two_hands.csv'}?speed=max",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [  # one line, no accounting: nothing was read
        f"mlsstream record: error: OUT {str(out)!r}: TUM files hold one tracker, SOURCE gives 2: "
        + "['left', 'right']; record to .csv or .c3d"]
    assert list(tmp_path.iterdir()) == []


def test_record_refuses_a_can_log_out_before_anything_is_read(tmp_path, capsys):
    """A CAN log is written through a signal mapping record cannot be given: refused at
    once (it used to fail after the whole capture)."""
    out = tmp_path / "drive.log"
    assert main(["record", f"replay:{HELIX}?speed=max", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [
        "mlsstream record: error: OUT must end in .csv, .tum, .txt, .c3d or .mlscap (a CAN log "
        + f"needs a signal mapping: write_recording(..., map=...)), got {str(out)!r}"]
    assert list(tmp_path.iterdir()) == []


def test_record_saves_the_capture_as_csv_beside_an_out_it_cannot_write(tmp_path, capsys):
    """Times off any frame grid cannot be a C3D file: the capture is saved as CSV at a free
    name beside OUT (an existing OUT.csv is kept), the accounting printed, exit 2."""
    pytest.importorskip("ezc3d")
    from adapters.recordings import write_csv
    from mlsstream.sample import Sample

    jittered = [Sample(t, (t, 0.0, 1.0), "0") for t in (0.0, 0.01, 0.02, 0.035, 0.05)]
    recording = tmp_path / "jittered.csv"
    write_csv(recording, jittered)
    out = tmp_path / "take.c3d"
    taken = tmp_path / "take.c3d.csv"
    taken.write_text("someone else's file\n")
    assert main(["record", f"replay:{recording}?speed=max", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    saved = tmp_path / "take.c3d.1.csv"
    assert err[-1] == (f"mlsstream record: error: {out} not written: C3D frames are uniform: "
                       f"t=0.01 is not on the 80.0 Hz grid; the 5 captured samples are saved "
                       f"in {saved}")
    assert "received 5 = emitted 5 + rejected 0 + dropped 0" in "\n".join(err[:-1])
    # the summary said "sink take.c3d: written 5" for the file it then did not write
    assert f"  sink {out} (NOT WRITTEN, see below): written 5, dropped 0" in err
    assert taken.read_text() == "someone else's file\n"
    assert [(s.t, s.position, s.tracker, s.flags) for s in read_recording(saved)] == [
        (s.t, s.position, s.tracker, s.flags) for s in jittered]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "jittered.csv", "take.c3d.1.csv", "take.c3d.csv"]  # no OUT, no temporary file


@pytest.mark.parametrize("out_name", ["ids.csv", "ids.c3d"])
def test_record_keeps_tracker_ids_with_commas_and_quotes(tmp_path, capsys, out_name):
    """A CSV id such as "Rigid Body, 1" (quoted) was refused by the project CSV writer: a
    .csv OUT lost its samples ("failed ConfigError 2", exit 0), and the CSV a .c3d OUT that
    could not be written is saved to failed too: the whole capture lost, one line naming
    neither OUT nor the loss.  Such ids are now quoted as CSV quotes a field."""
    if out_name.endswith(".c3d"):
        pytest.importorskip("ezc3d")
    from mlsstream.sample import Sample

    names = ('Rigid Body, 1', 'say "hi"', "plain")
    times = (0.0, 0.01, 0.025)  # off any frame grid: a .c3d OUT is saved as CSV beside it
    samples = [Sample(t, (t, 0.5, 1.0), name) for t in times for name in names]
    recording = tmp_path / "in.csv"
    recording.write_text("t,x,y,z,id\n" + "".join(
        f'{s.t!r},{s.x!r},{s.y!r},{s.z!r},"{s.tracker.replace(chr(34), 2 * chr(34))}"\n'
        for s in samples))
    assert [s.tracker for s in read_recording(recording)] == [s.tracker for s in samples]
    out = tmp_path / out_name
    code = main(["record", "-q", f"replay:{recording}?speed=max", str(out)])
    err = capsys.readouterr().err
    kept = out if out_name.endswith(".csv") else tmp_path / f"{out_name}.csv"
    assert code == (0 if kept == out else 2), err
    assert [(s.t, s.position, s.tracker) for s in read_recording(kept)] == [
        (s.t, s.position, s.tracker) for s in samples]


def test_record_says_so_when_the_csv_beside_out_cannot_hold_the_capture(tmp_path, capsys):
    """A tracker id with a newline cannot be a CSV row: the ConfigError of the CSV beside
    OUT escaped alone, naming neither OUT nor the samples lost."""
    pytest.importorskip("ezc3d")
    recording = tmp_path / "in.csv"
    recording.write_text('t,x,y,z,id\n0.0,0,0,1,"two\nlines"\n0.01,0,0,1,"two\nlines"\n'
                         '0.025,0,0,1,"two\nlines"\n')
    out = tmp_path / "nl.c3d"
    assert main(["record", "-q", f"replay:{recording}?speed=max", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [(f"mlsstream record: failed: {out} not written: C3D frames are uniform: "
                   "t=0.01 is not on the 80.0 Hz grid; saving the 3 captured samples failed "
                   "too: tracker id must not contain newlines, got 'two\\nlines'")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]


def test_record_of_a_live_device_with_two_trackers_to_tum_keeps_the_capture(tmp_path, capsys):
    """A serial device (a real pty) does not declare its trackers, so a second one is seen
    only at the end: every captured sample is in OUT.csv, with its tracker id."""
    pytest.importorskip("serial")
    from adapters.emulate import PtyDevice, serial_encoder, serve_serial
    from mlsstream.sample import Flag

    samples = [s for s in read_recording(ROOT / "recordings" / "two_hands.csv")
               if not s.flags & Flag.MISSING][:300]
    device = PtyDevice()
    stop = threading.Event()

    def serve() -> None:
        try:
            serve_serial(samples, device, serial_encoder("csv"), speed=float("inf"), stop=stop,
                         settle=0.3, reader_timeout=30)
        finally:
            device.close()  # the reader sees the device go away: the capture ends

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    out = tmp_path / "hands.tum"
    try:
        code = main(["record", f"serial:{device.path}?protocol=csv&reconnect=0", str(out)])
    finally:
        stop.set()
        server.join(30)
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    saved = tmp_path / "hands.tum.csv"
    assert err[-1] == (f"mlsstream record: error: {out} not written: TUM files hold one "
                       f"tracker, got 2: ['left', 'right']; the 300 captured samples are saved "
                       f"in {saved}")
    assert "received 300 = emitted 300 + rejected 0 + dropped 0" in "\n".join(err[:-1])
    assert [(s.t, s.position, s.tracker) for s in read_recording(saved)] == [
        (s.t, s.position, s.tracker) for s in samples]
    assert not out.exists()


def test_status_line_is_written_when_asked(capsys):
    assert main(["run", f"replay:{HELIX}?speed=10", "--raw", "--sink", "stdout:",
                 "--status", "always"]) == 0
    err = capsys.readouterr().err
    assert "\r[" in err  # the progress bar of a replay, rewritten in place
    assert "samples/s" in err


def test_run_two_replays_needs_a_tracker_name_each(tmp_path, capsys):
    """Two id-less recordings are both tracker "0": refused in one line, not smoothed as one
    track (which rejected the second's samples as non_increasing_time); tracker= separates them."""
    reach = ROOT / "recordings" / "reach_hold.csv"
    out = tmp_path / "out.csv"
    assert main(["run", f"replay:{HELIX}?speed=0", f"replay:{reach}?speed=0", *SMOOTHING,
                 "--sink", f"csv:{out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "both give tracker '0'" in err
    assert "tracker=NAME" in err
    assert main(["run", f"replay:{HELIX}?speed=0&tracker=helix",
                 f"replay:{reach}?speed=0&tracker=reach", *SMOOTHING, "--sink", f"csv:{out}"]) == 0
    err = capsys.readouterr().err
    assert "received 1920 = emitted 1920 + rejected 0 + dropped 0" in err
    for name, outputs in (("helix", 1200), ("reach", 720)):  # the scales each was given
        assert re.search(rf"tracker {name}: time scale [\d.]+ ms \([\d.]+\.\.[\d.]+ ms\), "
                         rf"bandwidth [\d.]+ mm \(geometric means of {outputs} outputs\)", err)
    counts = {tracker: len(track.times) for tracker, track in split_tracks(read_recording(out)).items()}
    assert counts == {"helix": 1200, "reach": 720}


@pytest.mark.parametrize(("second_source", "second_sink"), [
    ([], ["--sink", "bogus:x"]),  # a bad second sink
    ([f"replay:{ROOT / 'recordings' / 'reach_hold.csv'}?speed=0"], []),  # both tracker "0"
])
def test_a_run_that_fails_to_start_leaves_an_existing_csv_file_untouched(
    tmp_path, capsys, second_source, second_sink
):
    """The csv sink was closed, so its header-only temp file replaced the user's file."""
    keep = tmp_path / "keep.csv"
    keep.write_text("precious\n")
    assert main(["run", f"replay:{HELIX}?speed=0", *second_source, "--raw",
                 "--sink", f"csv:{keep}", *second_sink]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert keep.read_text() == "precious\n"
    assert list(tmp_path.iterdir()) == [keep]


def test_a_clash_seen_while_reading_prints_the_accounting_then_the_error(tmp_path, capsys):
    """Two live CSV devices (real ptys) both send id-less lines: the run stops at the second
    device's first sample of tracker "0", prints what it did, then the one-line error."""
    from adapters.csvlines import format_line
    from tests.fakes import PtyDevice

    devices = [PtyDevice(tmp_path, f"ttyFAKE{k}") for k in range(2)]
    stop = threading.Event()

    def feed() -> None:
        # pyserial flushes the input queue just after opening, so bytes written in that window
        # are lost: each device streams until the run ends instead of sending one burst.
        # Device 0 is read first (its lines are drained before device 1 starts).
        with contextlib.suppress(OSError, TimeoutError):
            for device in devices:
                deadline = time.monotonic() + 10
                while not device.host_has_open() and time.monotonic() < deadline:
                    time.sleep(0.01)
            for i in range(1, 100_000):
                if stop.is_set():
                    return
                for k, device in enumerate(devices):
                    if k == 0 or i > 20:
                        device.write(format_line(0.01 * i, (float(k), 0.0, 1.0)), timeout=1.0)
                if i == 20:
                    devices[0].drain()
                time.sleep(0.005)

    writer = threading.Thread(target=feed, daemon=True)
    writer.start()
    urls = [f"serial:{d.path}?protocol=csv&reconnect=0" for d in devices]
    try:
        code = main(["run", *urls, "--raw", "--duration", "20", "--sink", f"csv:{tmp_path / 'o.csv'}"])
    finally:
        stop.set()
        writer.join(5)
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "both give tracker '0' (seen while reading: the run was stopped)" in err[-1]
    summary = "\n".join(err[:-1])
    assert "tracker_collision" in summary
    assert re.search(r"received (\d+) = emitted (\d+) \+ rejected (\d+)", summary)


@pytest.mark.parametrize("recording", ["demo_helix.csv", "two_hands.csv"])
def test_demo_prints_finite_errors_that_smoothing_lowers(tmp_path, capsys, recording):
    """``mlsstream demo`` (the README's first command) on the bundled recordings: every error
    figure is a number, each mode is below the raw input, and the three outputs are written.
    Two interleaved trackers gave NaN along/across figures and numpy warnings."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main(["demo", "--recording", str(ROOT / "recordings" / recording),
                     "--out", str(tmp_path)])
    assert code == 0
    rows = {}
    for line in capsys.readouterr().out.splitlines():
        parts = line.split()
        if parts and parts[0] in ("raw", "offline", "fixed-lag", "causal"):
            numbers = [float(x) for x in parts if re.fullmatch(r"-?\d+\.\d+|nan", x)]
            rows[parts[0]] = numbers[-3:]
    assert set(rows) == {"raw", "offline", "fixed-lag", "causal"}
    assert all(math.isfinite(v) for row in rows.values() for v in row)
    for mode in ("offline", "fixed-lag", "causal"):
        assert rows[mode][0] < rows["raw"][0]
        assert (tmp_path / f"{Path(recording).stem}_{mode}.csv").exists()


@pytest.mark.parametrize("name", ["g.tum", "g.mlscap"])
def test_record_to_a_format_without_gaps_does_not_count_the_gaps_as_written(tmp_path, name):
    """TUM and serial captures cannot hold a gap; the summary said ``written 5`` for a
    file of 3 samples.  The gaps are now reported as not sent."""
    if name.endswith(".mlscap"):
        pytest.importorskip("serial")
    recording = tmp_path / "g.csv"
    recording.write_text("t,x,y,z\n0,1,2,3\n0.01,nan,nan,nan\n0.02,1,2,3\n0.03,,,\n0.04,1,2,3\n")
    out = tmp_path / name
    done = subprocess.run([sys.executable, "-m", "mlsstream", "record",
                           f"replay:{recording}?speed=0", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, check=True)
    assert f"sink {out}: written 3, dropped 0, not sent: gap 2" in done.stderr  # named by OUT
    options = {"protocol": "csv"} if name.endswith(".mlscap") else {}
    assert [s.t for s in read_recording(out, **options)] == pytest.approx([0.0, 0.02, 0.04])


def test_a_sink_whose_extra_is_missing_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    """python-osc missing: the AdapterUnavailableError (an ImportError) escaped main() as a
    traceback; it is one line naming the extra, exit 1, and the csv sink opened before it
    leaves its existing file as it was."""
    for name in ("pythonosc", "pythonosc.osc_bundle_builder", "pythonosc.osc_message_builder",
                 "pythonosc.udp_client"):
        monkeypatch.setitem(sys.modules, name, None)  # import of it raises ImportError
    kept = tmp_path / "kept.csv"
    kept.write_text("old\n")
    code = main(["run", f"replay:{HELIX}?speed=0", "--raw", "--sink", f"csv:{kept}",
                 "--sink", "osc://127.0.0.1:9000"])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert err == ("mlsstream run: failed: the OSC sink needs the optional extra: "
                   "pip install 'mlsstream[osc]'")
    assert kept.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.csv"]


@pytest.mark.parametrize("command", [["demo"], ["bench", "--quick", "--no-real"],
                                     ["bench", "--speed", "--quick"]])
@pytest.mark.parametrize("where", ["taken", "taken/sub"])
def test_an_out_folder_that_is_a_file_is_refused_before_the_work(
    tmp_path, capsys, monkeypatch, command, where
):
    """``--out`` onto a file: demo failed at mkdir with "[Errno 17] File exists" (exit 1),
    bench only after the whole benchmark had run (minutes); now one line, exit 2, at once."""
    import mlsstream.bench
    import mlsstream.bench.speed

    def no_work(*args, **kwargs):
        raise AssertionError("the work ran before --out was checked")

    monkeypatch.setattr(mlsstream.bench, "run", no_work)
    monkeypatch.setattr(mlsstream.bench.speed, "run_speed", no_work)
    monkeypatch.setattr("mlsstream.commands.demo.smooth_timed", no_work)
    (tmp_path / "taken").write_text("mine\n")
    out = tmp_path / where
    assert main([*command, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"mlsstream {command[0]}: error: --out {str(out)!r}"
                   + (" is a file, not a folder" if where == "taken"
                      else f": {str(tmp_path / 'taken')!r} is a file, not a folder"))
    assert (tmp_path / "taken").read_text() == "mine\n"


@contextlib.contextmanager
def _device_with_a_bad_record(samples, bad_index):
    """A pty serial device sending ``samples`` as CSV lines, record ``bad_index`` garbled; it
    goes away after the last one.  Yields its path."""
    pytest.importorskip("serial")
    from adapters.emulate import PtyDevice, serial_encoder, serve_serial

    encode = serial_encoder("csv")
    device = PtyDevice()
    stop = threading.Event()

    def serve() -> None:
        try:
            serve_serial(samples, device,
                         lambda s, i: b"0.6,x,0,1\n" if i == bad_index else encode(s, i),
                         speed=float("inf"), stop=stop, settle=0.3, reader_timeout=30)
        finally:
            device.close()

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    try:
        yield device.path
    finally:
        stop.set()
        server.join(30)


def test_a_strict_source_that_rejects_a_record_is_one_line_and_exit_2(tmp_path, capsys):
    """``strict=1`` raises FrameError at the first bad record: the run shuts down cleanly
    (what was read is in the csv file) and says so in one line; it was a traceback."""
    from mlsstream.sample import Sample

    samples = [Sample(0.01 * i, (0.1 * i, 0.0, 1.0)) for i in range(100)]
    out = tmp_path / "out.csv"
    with _device_with_a_bad_record(samples, 60) as path:
        code = main(["run", f"serial:{path}?protocol=csv&reconnect=0&strict=1", "--raw",
                     "--sink", f"csv:{out}", "-q"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"mlsstream run: error: {path}: rejected record (not_numeric); "), err
    rows = read_recording(out)
    assert len(rows) >= 60  # the read that held the bad record is delivered too
    assert [s.t for s in rows[:60]] == pytest.approx([s.t for s in samples[:60]], abs=1e-9)


def test_a_source_failing_mid_run_prints_the_accounting_before_its_error(tmp_path, capsys):
    """Without -q the run's summary comes first (what was read, emitted, sent to each sink),
    then the error line; only the error line was printed, and the counts were lost."""
    from mlsstream.sample import Sample

    samples = [Sample(0.01 * i, (0.1 * i, 0.0, 1.0)) for i in range(100)]
    out = tmp_path / "out.csv"
    with _device_with_a_bad_record(samples, 60) as path:
        code = main(["run", f"serial:{path}?protocol=csv&reconnect=0&strict=1", "--raw",
                     "--sink", f"csv:{out}", "--status", "never"])  # fmt: skip
    err = capsys.readouterr().err.splitlines()
    assert code == 2, err
    assert err[-1].startswith(f"mlsstream run: error: {path}: rejected record (not_numeric)")
    rows = len(read_recording(out))
    assert err[0] == f"received {rows + 1} = emitted {rows} + rejected 1 + dropped 0", err
    assert err[1] == "  rejected by reason: not_numeric 1"
    assert any(line.strip().startswith(f"sink csv:{out}: written {rows}") for line in err), err


def test_a_source_failing_mid_record_still_writes_a_format_written_at_the_end(tmp_path, capsys):
    """A .tum OUT is written from the capture at the end; a source that failed (here strict=1
    at a bad record) made record raise before that, and every captured sample was lost."""
    from mlsstream.sample import Sample

    samples = [Sample(0.01 * i, (0.1 * i, 0.0, 1.0)) for i in range(100)]
    out = tmp_path / "take.tum"
    with _device_with_a_bad_record(samples, 60) as path:
        code = main(["record", f"serial:{path}?protocol=csv&reconnect=0&strict=1", str(out)])
    err = capsys.readouterr().err.splitlines()
    assert code == 2, err
    assert err[-1].startswith(f"mlsstream record: error: {path}: rejected record"), err
    rows = read_recording(out)
    assert err[-2] == (f"mlsstream record: the {len(rows)} samples captured before the source "
                       f"failed are in {out}")
    assert len(rows) >= 60
    assert [s.t for s in rows[:60]] == pytest.approx([s.t for s in samples[:60]], abs=1e-9)
    assert [p.name for p in tmp_path.iterdir()] == ["take.tum"]  # no temporary file


def test_a_source_failing_mid_record_into_an_out_that_cannot_hold_it_saves_csv(tmp_path, capsys):
    """Two trackers from a device that then fails: the TUM OUT cannot hold them, so the capture
    is saved beside it, said in one line, and the source's error is still the run's."""
    from mlsstream.sample import Sample

    samples = [Sample(0.01 * i, (0.1 * i, 0.0, 1.0), "ab"[i % 2]) for i in range(100)]
    out = tmp_path / "take.tum"
    with _device_with_a_bad_record(samples, 60) as path:
        code = main(["record", f"serial:{path}?protocol=csv&reconnect=0&strict=1", str(out),
                     "-q"])
    err = capsys.readouterr().err.splitlines()
    assert code == 2, err
    saved = tmp_path / "take.tum.csv"
    rows = read_recording(saved)
    assert len(err) == 2, err
    assert err[0] == (f"mlsstream record: {out} not written: TUM files hold one tracker, got 2: "
                      f"['a', 'b']; the {len(rows)} captured samples are saved in {saved}")
    assert err[-1].startswith(f"mlsstream record: error: {path}: rejected record"), err
    assert len(rows) >= 60
    assert [p.name for p in tmp_path.iterdir()] == ["take.tum.csv"]


def test_a_second_ctrl_c_while_record_writes_out_does_not_lose_the_capture(
    tmp_path, capsys, monkeypatch
):
    """A .tum OUT is written after the run; the signal handlers ended with the run, so a
    second Ctrl-C (the first stopped it) raised KeyboardInterrupt inside the writer: OUT was
    not written and nothing was saved."""
    from adapters import recordings

    write = recordings.write_recording

    def interrupted_write(*args, **kwargs):
        signal.raise_signal(signal.SIGINT)  # Ctrl-C again while OUT is written
        return write(*args, **kwargs)

    monkeypatch.setattr(recordings, "write_recording", interrupted_write)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    out = tmp_path / "helix.tum"
    try:
        code = main(["record", f"replay:{HELIX}?speed=max", str(out), "-q"])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert code == 130, capsys.readouterr().err
    assert len(read_recording(out)) == 1200
    assert [p.name for p in tmp_path.iterdir()] == ["helix.tum"]


TERM_WHILE_A_SINK_OPENS = """
import signal, sys
from mlsstream import sinks
from mlsstream.cli import main

def open_term(spec):  # a sink that takes a while to open (pylsl loads for 0.1 s): SIGTERM then
    signal.raise_signal(signal.SIGTERM)
    return sinks.CallbackSink(lambda sample: None)

sinks.SINKS["term"] = "__main__:open_term"
sys.exit(main(["run", sys.argv[1], "--raw", "--sink", "csv:" + sys.argv[2], "--sink", "term:"]))
"""


def test_sigterm_while_the_sinks_open_leaves_no_temporary_file(tmp_path):
    """The handlers were set only when the run began: SIGTERM after the csv sink had made
    its temporary file, while a later sink opened, killed the process and left it behind."""
    out = tmp_path / "out.csv"
    out.write_text("t,x,y,z\n0,1,2,3\n")
    done = subprocess.run([sys.executable, "-c", TERM_WHILE_A_SINK_OPENS, f"replay:{HELIX}",
                           str(out)], check=False, cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines()[-1] == (
        "mlsstream run: stopped before the run began; nothing was read")
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]  # no temporary file
    assert out.read_text() == "t,x,y,z\n0,1,2,3\n"  # left as it was
