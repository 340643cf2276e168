"""Core sinks: pure formatting, the atomic CSV file, stdout, UDP on loopback, URL parsing."""

from __future__ import annotations

import io
import json
import math
import socket

import pytest

from adapters.recordings import read_recording
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, Sample
from mlsstream.sinks import (
    CsvFileSink,
    StdoutSink,
    UdpJsonSink,
    format_csv_row,
    format_json,
    open_sink,
    open_sinks,
)


def _samples(rng, n=20):
    out = [Sample(i * 0.01 + 1e-7 * i, tuple(rng.normal(size=3).tolist()), "t1", Flag(i % 4))
           for i in range(n)]
    if n > 5:
        out[5] = Sample(out[5].t, (math.nan,) * 3, "t1", Flag.MISSING)
    return out


def test_format_json_round_trips_exactly_and_writes_gaps_as_null(rng):
    for s in _samples(rng):
        record = json.loads(format_json(s))
        assert record["t"] == s.t
        assert record["id"] == s.tracker
        assert record["flags"] == int(s.flags)
        if s.flags & Flag.MISSING:
            assert (record["x"], record["y"], record["z"]) == (None, None, None)
        else:
            assert (record["x"], record["y"], record["z"]) == s.position


def test_format_json_writes_infinite_coordinates_as_null_too():
    """JSON has no inf: an infinite coordinate is null, as a gap's is, not a ValueError."""
    record = json.loads(format_json(Sample(1.0, (float("inf"), 0.5, float("-inf")), "1")))
    assert (record["x"], record["y"], record["z"]) == (None, 0.5, None)


def test_format_csv_row_quotes_ids_with_commas_and_refuses_newlines():
    """Ids with a comma or a quote were refused: their samples lost from a csv file."""
    import csv

    for tracker in ("a,b", 'say "hi"', '"', "a, b, c"):
        row = format_csv_row(Sample(0.0, (0.0, 0.0, 0.0), tracker), with_flags=True)
        assert next(csv.reader([row])) == ["0.0", "0.0", "0.0", "0.0", tracker, "0"]
    for tracker in ("a\nb", "a\rb"):
        with pytest.raises(ConfigError, match="tracker id must not contain newlines"):
            format_csv_row(Sample(0.0, (0.0, 0.0, 0.0), tracker))


def test_csv_file_sink_is_atomic_and_complete(tmp_path, rng):
    path = tmp_path / "out.csv"
    sink = CsvFileSink(path)
    samples = _samples(rng)
    for s in samples:
        sink.write(s)
    sink.flush()
    assert not path.exists()  # nothing at the target until close
    temps = list(tmp_path.glob(".out.csv.*"))
    assert len(temps) == 1
    sink.close()
    sink.close()  # idempotent
    assert sink.rows == len(samples)
    assert not temps[0].exists()
    back = read_recording(path)
    assert [(s.t, s.tracker, s.flags) for s in back] == [(s.t, s.tracker, s.flags) for s in samples]
    assert [s.position for s in back if not s.flags & Flag.MISSING] == [
        s.position for s in samples if not s.flags & Flag.MISSING]


def test_csv_file_sink_refuses_a_folder_at_start(tmp_path):
    """It used to fail only at the rename at the end, after the whole run."""
    with pytest.raises(ConfigError, match=r"^csv sink PATH '.*' is a folder, not a file$"):
        CsvFileSink(tmp_path)
    with pytest.raises(ConfigError, match=r"^csv sink PATH '.*': the folder '.*' does not exist$"):
        CsvFileSink(tmp_path / "missing" / "out.csv")
    assert list(tmp_path.iterdir()) == []


def test_csv_file_sink_that_cannot_be_renamed_into_place_deletes_its_temp_file(tmp_path, rng):
    path = tmp_path / "out.csv"
    sink = CsvFileSink(path)
    for s in _samples(rng):
        sink.write(s)
    path.mkdir()  # something took the name meanwhile: the rename must fail
    with pytest.raises(IsADirectoryError):
        sink.close()
    sink.close()  # finished (unsuccessfully): nothing more to do
    assert list(tmp_path.iterdir()) == [path]
    assert list(path.iterdir()) == []


def test_stdout_sink_csv_and_jsonl(rng):
    samples = _samples(rng, 3)
    text = io.StringIO()
    sink = StdoutSink("csv", text)
    for s in samples:
        sink.write(s)
    sink.close()
    lines = text.getvalue().splitlines()
    assert lines[0] == "t,x,y,z,id,flags"
    assert lines[1] == format_csv_row(samples[0], with_flags=True)
    text = io.StringIO()
    sink = StdoutSink("jsonl", text)
    for s in samples:
        sink.write(s)
    assert [json.loads(line)["t"] for line in text.getvalue().splitlines()] == [s.t for s in samples]


def _send_and_receive(sink, server, samples):
    """Write ``samples`` to ``sink``; return the datagrams ``server`` got, then close both."""
    try:
        for s in samples:
            sink.write(s)
        return [server.recv(65536) for _ in samples]
    finally:
        sink.close()
        server.close()


def test_udp_sink_sends_one_datagram_per_sample_on_loopback(rng):
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(10)
    port = server.getsockname()[1]
    sink = open_sink(f"udp://127.0.0.1:{port}")
    assert isinstance(sink, UdpJsonSink)
    samples = _samples(rng, 100)
    received = _send_and_receive(sink, server, samples)
    assert received == [format_json(s) for s in samples]


def test_datagrams_the_os_refuses_are_not_counted_as_written(rng):
    """Sends that fail (here the OS refuses every one: the socket is gone) are the sink's
    ``send_error``; the run's summary shows them as not sent instead of written."""
    from mlsstream.pipeline import PassThroughSmoother, run

    sink = UdpJsonSink("127.0.0.1", 9)
    sink._socket.close()  # sendto now fails with OSError (EBADF), as on a dead interface
    stats = run(iter(_samples(rng, 20)), PassThroughSmoother(), [sink])
    (line,) = stats.sinks
    assert (line.written, line.skipped) == (0, {"send_error": 20})
    assert "not sent: send_error 20" in stats.summary()


def test_sink_urls():
    for url, address in (("udp:", ("127.0.0.1", 9870)),
                         ("udp://localhost:1234", ("localhost", 1234))):
        sink = open_sink(url)
        sink.close()
        assert sink.address == address
    assert open_sink("stdout:?format=jsonl").format == "jsonl"
    assert open_sink("-").format == "csv"
    with pytest.raises(ConfigError, match="SCHEME"):
        open_sink("ftp://x")
    with pytest.raises(ConfigError, match="port"):
        open_sink("udp://127.0.0.1:99999")
    with pytest.raises(ConfigError, match="format"):
        open_sink("stdout:?format=xml")
    with pytest.raises(ConfigError, match="does not exist"):
        open_sink("csv:/nonexistent/folder/out.csv")


@pytest.mark.parametrize("url", ["udp://127.0.0.1:notaport", "udp://127.0.0.1:0"])
def test_a_bad_udp_port_is_reported_with_the_url_as_typed(url):
    with pytest.raises(ConfigError) as exc:
        open_sink(url)
    assert "udp sink port must be an integer in 1..65535" in str(exc.value)
    assert repr(url) in str(exc.value)


def test_open_sinks_aborts_the_opened_ones_when_a_later_one_fails(tmp_path):
    """A bad second sink: the csv sink opened first leaves neither a file nor a temp file."""
    with pytest.raises(ConfigError):
        open_sinks([f"csv:{tmp_path / 'a.csv'}", "nope:"])
    assert list(tmp_path.iterdir()) == []


def test_a_failed_set_up_leaves_an_existing_csv_file_untouched(tmp_path):
    """Closing the csv sink used to rename its header-only temp file onto the user's file."""
    keep = tmp_path / "keep.csv"
    keep.write_text("precious\n")
    with pytest.raises(ConfigError):
        open_sinks([f"csv:{keep}", "bogus:x"])
    assert keep.read_text() == "precious\n"
    assert list(tmp_path.iterdir()) == [keep]


def test_csv_file_sink_abort_deletes_its_temp_file(tmp_path, rng):
    keep = tmp_path / "keep.csv"
    keep.write_text("precious\n")
    sink = CsvFileSink(keep)
    sink.write(_samples(rng)[0])
    sink.abort()
    sink.abort()  # idempotent
    sink.close()  # and nothing is left to commit
    assert keep.read_text() == "precious\n"
    assert list(tmp_path.iterdir()) == [keep]


def test_a_udp_host_that_does_not_resolve_is_refused_when_the_sink_opens():
    """``udp://nonexistent.invalid:9870`` was accepted: every sendto() looked the name up
    again (blocking the sink's writer), the run ended with the sink still blocked, 50 of
    1200 samples counted and exit 0."""
    with pytest.raises(ConfigError, match="udp sink host must be an address or a name that "
                       "resolves, got 'nonexistent\\.invalid'"):
        open_sink("udp://nonexistent.invalid:9870")


def test_a_udp_host_name_is_looked_up_once_and_the_datagrams_arrive(rng, monkeypatch):
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(10)
    port = server.getsockname()[1]
    lookups = []
    real = socket.getaddrinfo
    monkeypatch.setattr(socket, "getaddrinfo", lambda *a, **k: lookups.append(a) or real(*a, **k))
    sink = open_sink(f"udp://localhost:{port}")
    samples = _samples(rng, 5)
    received = _send_and_receive(sink, server, samples)
    assert received == [format_json(s) for s in samples]
    assert sink.address == ("localhost", port)
    assert len(lookups) == 1
