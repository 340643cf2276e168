"""Serial captures (.mlscap) and CAN logs as recordings: write from samples, read back, replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("serial")

from adapters.recordings import read_recording, write_recording
from mlsstream.errors import ConfigError
from mlsstream.sample import Flag, Sample
from mlsstream.sources import SourceStats, open_source
from tests.canfixtures import MICROMETRE_FD_DBC, MICROMETRE_FD_MAP, write_mapping_files

ROOT = Path(__file__).resolve().parents[1]
TWO_HANDS = ROOT / "recordings" / "two_hands.csv"
HELIX = ROOT / "recordings" / "demo_helix.csv"


def test_serial_capture_round_trip_through_the_csv_decoder(tmp_path):
    samples = [s for s in read_recording(TWO_HANDS) if not s.flags & Flag.MISSING]
    path = tmp_path / "hands.mlscap"
    write_recording(path, samples, protocol="csv")
    stats = SourceStats()
    back = read_recording(path, protocol="csv", stats=stats)
    assert [(s.t, s.position, s.tracker) for s in back] == [
        (s.t, s.position, s.tracker) for s in samples]
    assert stats.good == len(samples)
    assert not stats.rejected


def test_serial_capture_replays_through_the_registry(tmp_path):
    samples = read_recording(HELIX)[:100]
    path = tmp_path / "helix.mlscap"
    write_recording(path, samples, protocol="csv", units="mm")
    source = open_source(f"replay:{path}?protocol=csv&units=mm&speed=max")
    got = list(source)
    np.testing.assert_allclose([s.position for s in got], [s.position for s in samples],
                               atol=1e-9)
    with pytest.raises(ConfigError, match="unknown for protocol"):
        read_recording(path, protocol="csv", colour="red")


def test_a_cut_serial_capture_reads_its_whole_records_and_counts_the_cut_one(tmp_path):
    samples = read_recording(HELIX)[:20]
    path = tmp_path / "cut.mlscap"
    write_recording(path, samples, protocol="csv")
    path.write_bytes(path.read_bytes()[:-3])  # the last record loses its end
    stats = SourceStats()
    back = read_recording(path, stats=stats)
    assert [s.t for s in back] == [s.t for s in samples[: len(back)]]
    assert stats.rejected == {"capture_truncated": 1}
    assert stats.received == stats.good + 1 == len(back) + 1


def test_serial_capture_counts_a_corrupted_record(tmp_path):
    samples = read_recording(HELIX)[:20]
    path = tmp_path / "bad.mlscap"
    write_recording(path, samples, protocol="csv", checksum=1)
    raw = bytearray(path.read_bytes())
    at = raw.rfind(b"1.0")  # corrupt a digit in the last record: its checksum no longer matches
    raw[at + 2] = ord("7") if raw[at + 2] != ord("7") else ord("3")
    path.write_bytes(bytes(raw))
    stats = SourceStats()
    back = read_recording(path, protocol="csv", stats=stats)
    assert len(back) == 19
    assert stats.rejected == {"bad_checksum": 1}


@pytest.mark.parametrize("ending", [".log", ".blf"])
def test_can_log_round_trip_with_a_dbc_mapping(tmp_path, ending):
    pytest.importorskip("can")
    pytest.importorskip("cantools")
    dbc, mapping = write_mapping_files(tmp_path, MICROMETRE_FD_DBC, MICROMETRE_FD_MAP)
    samples = read_recording(HELIX)[:300]
    path = tmp_path / f"helix{ending}"
    write_recording(path, samples, map=str(mapping), dbc=str(dbc))
    stats = SourceStats()
    back = read_recording(path, map=str(mapping), dbc=str(dbc), stats=stats)
    assert len(back) == len(samples)
    np.testing.assert_allclose([s.t for s in back], [s.t for s in samples], rtol=0, atol=1e-6)
    np.testing.assert_allclose([s.position for s in back], [s.position for s in samples],
                               rtol=0, atol=1e-9)  # int32 micrometres
    assert stats.good == len(samples)
    replayed = list(open_source(f"replay:{path}?map={mapping}&dbc={dbc}&speed=0"))
    assert len(replayed) == len(samples)


def test_can_log_raw_layout(tmp_path):
    pytest.importorskip("can")
    samples = read_recording(HELIX)[:50]
    path = tmp_path / "raw.log"
    write_recording(path, samples, raw="int16mm")
    back = read_recording(path, raw="int16mm")
    np.testing.assert_allclose([s.position for s in back], [s.position for s in samples],
                               atol=0.0005 + 1e-12)  # 1 mm steps
    with pytest.raises(ConfigError, match="unknown"):
        read_recording(path, raw="int16mm", speed="1")


def test_a_trc_log_of_can_fd_frames_is_refused_not_written_empty(tmp_path):
    """python-can's TRC writer drops CAN FD frames with a warning: a float32 (FD) layout gave
    a 0-byte file reported as written.  It is refused before anything is put in place."""
    pytest.importorskip("can")
    samples = read_recording(HELIX)[:5]
    path = tmp_path / "fd.trc"
    with pytest.raises(ConfigError, match=r"fd\.trc: python-can's \.trc writer cannot log CAN FD"):
        write_recording(path, samples, raw="float32")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left either
    write_recording(tmp_path / "classic.trc", samples, raw="int16mm")  # classic frames: fine
    assert len(read_recording(tmp_path / "classic.trc", raw="int16mm")) == 5


@pytest.mark.parametrize(("protocol", "tolerance"), [("mavlink", 1e-6), ("nmea", 1e-3), ("csv", 1e-6)])
def test_a_written_serial_capture_reads_back_as_it_was_written(tmp_path, protocol, tolerance):
    """A capture records its protocol and the options its decoder needs: read back without
    any, a MAVLink capture was decoded as CSV (no samples), and with protocol=mavlink its x
    and y were swapped and z negated (the encoder's enu=1 against the decoder's enu=0)."""
    if protocol == "mavlink":
        pytest.importorskip("pymavlink")
    if protocol == "nmea":
        pytest.importorskip("pynmea2")
    samples = [s for s in read_recording(HELIX)[:60] if not s.flags & Flag.MISSING]
    if protocol == "nmea":  # GGA times have 10 ms steps: one fix per step (120 Hz collide)
        samples = samples[::2]
    path = tmp_path / f"{protocol}.mlscap"
    write_recording(path, samples, protocol=protocol)
    back = read_recording(path)
    assert len(back) == len(samples)
    np.testing.assert_allclose(
        [s.position for s in back], [s.position for s in samples], atol=tolerance
    )


def test_a_csv_capture_keeps_positions_and_times_to_a_nanometre_and_a_nanosecond(tmp_path):
    """The csv lines of a capture carried the emulator's 6 decimals: 0.0010001 s came back as
    0.001 s and positions were rounded to 1 um, although a capture reads back as written."""
    samples = [Sample(0.0010001 * i, (0.1234567891, -0.5 + 3e-9 * i, 1.0)) for i in range(50)]
    path = tmp_path / "fine.mlscap"
    write_recording(path, samples, protocol="csv")
    back = read_recording(path)
    np.testing.assert_allclose([s.t for s in back], [s.t for s in samples], rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        [s.position for s in back], [s.position for s in samples], rtol=0, atol=1e-9
    )
    write_recording(path, samples, protocol="csv", precision=3)  # a given precision is kept
    assert read_recording(path)[1].t == 0.001


@pytest.mark.parametrize("tracker", ["Rigid Body 1", "hand,left", "β", "x" * 33])
def test_a_csv_capture_refuses_a_tracker_id_its_lines_cannot_carry(tmp_path, capsys, tracker):
    """Such ids were written, then every sample of them was refused on reading as bad_id:
    ``mlsstream record ... OUT.mlscap`` exited 0 with a capture that lost them (and a
    non-ASCII id escaped as a UnicodeEncodeError)."""
    from mlsstream.cli import main
    from mlsstream.sample import Sample
    from mlsstream.sinks import format_csv_row

    samples = [Sample(i / 100, (0.1 * i, 0.2, 0.3), name)
               for i in range(5) for name in ("ok", tracker)]
    path = tmp_path / "ids.mlscap"
    with pytest.raises(ConfigError, match="csv serial capture's tracker id must be 1 to 32"):
        write_recording(path, samples, protocol="csv")
    assert list(tmp_path.iterdir()) == []  # neither the capture nor a temporary file
    if "," in tracker:
        return  # the project CSV cannot hold it either: no replay of it to record
    source = tmp_path / "in.csv"
    source.write_text("t,x,y,z,id\n" + "".join(format_csv_row(s) + "\n" for s in samples))
    code = main(["record", "-q", f"replay:{source}?speed=0", str(path)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "csv serial capture's tracker id" in err
    assert "saved in" in err
    assert not path.exists()  # the capture is kept as CSV beside it, whole
    assert len(read_recording(tmp_path / "ids.mlscap.csv")) == len(samples)


def test_a_capture_of_sample_times_that_go_back_across_trackers_reads_back_whole(
    tmp_path, capsys
):
    """A file grouped by tracker (or trackers on clocks of their own) failed to write: the
    chunk times went back ("t must be finite and non-decreasing, got 0.0 after 0.02"), and
    ``mlsstream record`` saved CSV beside OUT instead, exit 2."""
    from mlsstream.cli import main
    from mlsstream.sample import Sample

    samples = [Sample(5.0 + i / 100, (0.125 * i, 0.25, 0.5), "a") for i in range(5)]
    samples += [Sample(2.0 + i / 100, (0.25, 0.125 * i, 0.5), "b") for i in range(5)]
    samples += [Sample(5.001, (1.0, 2.0, 3.0), "c")]
    path = tmp_path / "grouped.mlscap"
    assert write_recording(path, samples, protocol="csv") is None
    stats = SourceStats()
    back = read_recording(path, stats=stats)
    assert [(s.t, s.position, s.tracker) for s in back] == [
        (s.t, s.position, s.tracker) for s in samples]
    assert stats.good == len(samples)
    assert not stats.rejected
    source = tmp_path / "grouped.csv"
    write_recording(source, samples)
    recorded = tmp_path / "recorded.mlscap"
    code = main(["record", "-q", f"replay:{source}?speed=0", str(recorded)])
    assert code == 0, capsys.readouterr().err
    assert [(s.t, s.tracker) for s in read_recording(recorded)] == [
        (s.t, s.tracker) for s in samples]


def test_a_written_capture_read_with_another_protocol_is_refused_not_read_empty(tmp_path, capsys):
    """`mlsstream record SOURCE walk.mlscap` writes a csv capture; replayed as the README's
    `replay:walk.mlscap?protocol=nmea` it gave no sample, one `garbage` rejection and exit 0
    (the nmea decoder found no GGA sentence in csv lines)."""
    from mlsstream.cli import main

    path = tmp_path / "walk.mlscap"
    assert main(["record", "-q", f"replay:{HELIX}?speed=0", str(path)]) == 0
    capsys.readouterr()
    code = main(["run", "-q", "--raw", f"replay:{path}?protocol=nmea&speed=0"])
    out, err = capsys.readouterr()
    assert code == 2
    assert err.strip().splitlines() == [(
        f"mlsstream run: error: {path}: this capture was written in protocol csv (by "
        "mlsstream), not nmea; leave protocol= out to read it")]
    assert out == ""
    with pytest.raises(ConfigError, match="written in protocol csv"):
        read_recording(path, protocol="mavlink")
    assert len(read_recording(path, protocol="csv")) == len(read_recording(path)) == 1200
