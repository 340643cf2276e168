"""Recording readers and writers: round trips, gaps, bad rows counted, shipped files reproducible."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from adapters.recordings import (
    GAP,
    read_recording,
    split_tracks,
    write_c3d,
    write_csv,
    write_recording,
    write_tum,
)
from mlsstream.errors import ConfigError, InputError
from mlsstream.sample import Flag, Sample
from mlsstream.sources import SourceStats

ROOT = Path(__file__).resolve().parents[1]


def _random_samples(rng, n=50, trackers=("a", "b")):
    out = []
    for i in range(n):
        for tracker in trackers:
            x, y, z = rng.normal(size=3).tolist()
            out.append(Sample(i / 100.0 + rng.uniform(0, 1e-3), (x, y, z), tracker))
    return out


def test_csv_round_trip_is_exact_and_keeps_ids_flags_and_gaps(tmp_path, rng):
    samples = _random_samples(rng)
    samples[7] = Sample(samples[7].t, GAP, samples[7].tracker, Flag.MISSING)
    samples[9] = Sample(samples[9].t, samples[9].position, samples[9].tracker, Flag.OUTLIER)
    path = tmp_path / "r.csv"
    write_recording(path, samples)  # flagged samples: the flags column by default
    assert path.read_text().splitlines()[0] == "t,x,y,z,id,flags"
    back = read_recording(path)
    assert len(back) == len(samples)
    for a, b in zip(samples, back, strict=True):
        assert (a.t, a.tracker, a.flags) == (b.t, b.tracker, b.flags)
        if a.flags & Flag.MISSING:
            assert all(math.isnan(c) for c in b.position)
        else:
            assert a.position == b.position


def test_csv_without_id_column_means_tracker_0(tmp_path):
    path = tmp_path / "one.csv"
    write_csv(path, [Sample(0.0, (1.0, 2.0, 3.0)), Sample(0.5, (1.0, 2.0, 4.0))])
    assert path.read_text().splitlines()[0] == "t,x,y,z"
    assert [s.tracker for s in read_recording(path)] == ["0", "0"]


def test_csv_bad_rows_are_counted_by_reason_and_skipped(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text(
        "# comment\n"
        "t,x,y,z,id\n"
        "0.0,1,2,3,a\n"
        "0.1,1,2,a\n"          # field count
        "0.2,1,two,3,a\n"      # not a number
        "0.3,1,inf,3,a\n"      # not finite
        "0.0,1,2,3,a\n"        # time does not increase for a
        "0.05,1,2,3,b\n"       # fine: b has its own clock
        "0.4,,,,a\n"           # a gap
    )
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [(s.t, s.tracker) for s in samples] == [(0.0, "a"), (0.05, "b"), (0.4, "a")]
    assert samples[-1].flags == Flag.MISSING
    assert stats.rejected == {"field_count": 1, "not_a_number": 1, "not_finite": 1,
                              "time_not_increasing": 1}
    assert stats.received == stats.good + sum(stats.rejected.values()) == 7


def test_a_csv_with_a_byte_order_mark_reads_its_time_column(tmp_path):
    """Excel's "CSV UTF-8" starts the file with a byte-order mark: the recording reader
    refused it (no time column '\\ufefft') and the path reader took it for untimed."""
    from mlsstream.csvio import read_path_csv

    path = tmp_path / "excel.csv"
    path.write_bytes(b"\xef\xbb\xbft,x,y,z\r\n0,1,2,3\r\n0.1,1,2,3\r\n")
    assert [s.t for s in read_recording(path)] == [0.0, 0.1]
    assert read_path_csv(path).times.tolist() == [0.0, 0.1]


def test_csv_flags_that_are_not_a_set_of_flags_are_counted_not_taken(tmp_path):
    """A ``flags`` value that is negative or has bits mlsstream never writes is a bad row:
    ``-3`` read as Flag(-3) set MISSING and turned a measured row into a gap."""
    path = tmp_path / "flags.csv"
    path.write_text(
        "t,x,y,z,id,flags\n0.0,1,2,3,a,0\n0.1,1,2,3,a,-3\n0.2,1,2,3,a,99999\n0.3,1,2,3,a,66\n"
    )
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [(s.t, s.flags) for s in samples] == [
        (0.0, Flag(0)), (0.3, Flag.OUTLIER | Flag.SEGMENT_START)
    ]
    assert stats.rejected == {"bad_flags": 2}


def test_csv_rows_that_are_not_utf8_are_counted_and_the_others_read_exactly(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes(
        b"# caf\xe9: a comment in Latin-1 is still a comment\n"
        b"t,x,y,z,id\n"
        b"0.0,1,2,3,\xc2\xb5\n"       # valid UTF-8 id (micro sign): read as such
        b"0.1,1\xb5,2,3,a\n"           # a Latin-1 byte in a coordinate
        b"0.2,1,2,3,\xb5\n"             # a Latin-1 id
        b"0.3,1,2,3,\xed\xb2\x80\n"    # an encoded surrogate is not UTF-8 either
        b'0.4,1.5,2,3,"a\r\nb"\r\n'      # a quoted line break, CRLF endings
        b"0.5,4,5,6,a\n"
    )
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [(s.t, s.position, s.tracker) for s in samples] == [
        (0.0, (1.0, 2.0, 3.0), "\u00b5"), (0.4, (1.5, 2.0, 3.0), "a\r\nb"),
        (0.5, (4.0, 5.0, 6.0), "a")]
    assert stats.rejected == {"not_utf8": 3}
    assert stats.received == stats.good + sum(stats.rejected.values()) == 6


def test_csv_header_that_is_not_utf8_is_an_input_error_naming_the_file(tmp_path):
    path = tmp_path / "latin1_header.csv"
    path.write_bytes(b"# made by hand\nt,x,y,z,caf\xe9\n0.0,1,2,3,a\n")
    with pytest.raises(InputError, match=r"latin1_header\.csv:2: the header row is not UTF-8"):
        read_recording(path)


def test_tum_rows_that_are_not_utf8_are_counted_and_the_others_read(tmp_path):
    path = tmp_path / "latin1.tum"
    path.write_bytes(b"# caf\xe9\n0.0 1 2 3 0 0 0 1\n0.1 1\xb5 2 3 0 0 0 1\n0.2 1 2 4 0 0 0 1\n")
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [(s.t, s.position) for s in samples] == [(0.0, (1.0, 2.0, 3.0)), (0.2, (1.0, 2.0, 4.0))]
    assert stats.rejected == {"not_utf8": 1}
    assert stats.received == 3


def test_tum_bad_rows_are_counted_by_reason_and_skipped(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text(
        "0.0 1 2 3 0 0 0 1\n"
        "0.1 1 2 3 0 0 0\n"  # 7 fields
        "0.2 1 2 3 0 0 0 1 9\n"  # 9 fields
        "0.3 1 2\n"  # 3 fields
        "0.4 1 x 3\n"
        "0.5 1 inf 3\n"
        "nan 1 2 3\n"
        "0.6 1 nan 3 0 0 0 1\n"
        "0.7 1 2 3\n"
        "0.7 1 2 4\n"  # its time again
    )
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [(s.t, s.position) for s in samples] == [(0.0, (1.0, 2.0, 3.0)), (0.7, (1.0, 2.0, 3.0))]
    assert stats.rejected == {
        "field_count": 3,
        "not_a_number": 1,
        "not_finite": 3,
        "time_not_increasing": 1,
    }
    assert stats.received == 10


def test_csv_one_dimensional_columns(shared_data):
    path = shared_data("oneeuro") / "groundTruth.csv"
    if not path.exists():
        pytest.skip("oneeuro/groundTruth.csv absent")
    samples = read_recording(path, position_columns=("noisy",))
    assert len(samples) > 1000
    assert all(s.position[1:] == (0.0, 0.0) for s in samples)


def test_csv_without_some_default_axis_keeps_the_others_on_their_own_axes(tmp_path):
    # a t,x,z file was read with its z as y (and 0 as z): the found columns were packed
    path = tmp_path / "xz.csv"
    path.write_text("t,z,x\n0,5,1\n0.1,6,2\n0.2,,\n")
    samples = read_recording(path)
    assert [s.position for s in samples[:2]] == [(1.0, 0.0, 5.0), (2.0, 0.0, 6.0)]
    assert samples[2].flags & Flag.MISSING
    # named columns still fill x, y, z in the order given
    named = read_recording(path, position_columns=("x", "z"))
    assert [s.position for s in named[:2]] == [(1.0, 5.0, 0.0), (2.0, 6.0, 0.0)]


def test_csv_missing_columns_is_one_input_error(tmp_path):
    path = tmp_path / "nope.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="time column"):
        read_recording(path)
    with pytest.raises(InputError, match="no such file"):
        read_recording(tmp_path / "absent.csv")
    with pytest.raises(ConfigError, match="must end in"):
        read_recording(tmp_path / "x.bin")
    two = tmp_path / "two.csv"
    two.write_text("t,x,y,z,hand\n0.0,1,2,3,left\n0.0,1,2,3,right\n")
    with pytest.raises(InputError, match="no id column 'side'"):  # else both hands merged
        read_recording(two, id_column="side")


def test_tum_round_trip_and_reads_shared_file(tmp_path, rng, shared_data):
    samples = _random_samples(rng, trackers=("0",))
    path = tmp_path / "traj.txt"
    write_tum(path, samples)
    back = read_recording(path)
    assert [(s.t, s.position) for s in back] == [(s.t, s.position) for s in samples]
    with pytest.raises(ConfigError, match="one tracker"):
        write_tum(tmp_path / "two.tum", _random_samples(rng, n=2))

    stats = SourceStats()
    desk = read_recording(shared_data("tum_rgbd") / "fr2_desk_groundtruth.txt", stats=stats)
    assert stats.rejected["time_not_increasing"] >= 1  # the file has a duplicate timestamp
    assert len(desk) == stats.good
    assert np.all(np.diff([s.t for s in desk]) > 0)


def test_c3d_round_trip_with_occlusions(tmp_path, rng):
    pytest.importorskip("ezc3d")
    rate = 50.0
    samples = []
    for k in range(40):
        for marker in ("m1", "m2", "m3"):
            if marker == "m2" and 10 <= k < 17:
                samples.append(Sample(k / rate, GAP, marker, Flag.MISSING))
            else:
                samples.append(Sample(k / rate, tuple(rng.normal(size=3).tolist()), marker))
    path = tmp_path / "markers.c3d"
    assert write_c3d(path, samples) == 40
    back = read_recording(path)
    assert [(s.t, s.tracker, s.flags) for s in back] == [(s.t, s.tracker, s.flags) for s in samples]
    for a, b in zip(samples, back, strict=True):
        if not a.flags:
            np.testing.assert_allclose(b.position, a.position, rtol=1e-6, atol=1e-7)  # float32
    # and on to CSV and back: the gaps survive
    csv_path = tmp_path / "markers.csv"
    write_recording(csv_path, back)
    again = split_tracks(read_recording(csv_path))
    gaps = np.isnan(again["m2"].points).all(axis=1)
    assert np.flatnonzero(gaps).tolist() == list(range(10, 17))
    assert (again["m2"].flags[gaps] == int(Flag.MISSING)).all()


def test_c3d_off_grid_times_are_refused(tmp_path):
    pytest.importorskip("ezc3d")
    samples = [Sample(0.0, (0, 0, 0)), Sample(0.01, (0, 0, 0)), Sample(0.025, (0, 0, 0))]
    with pytest.raises(ConfigError, match="uniform"):
        write_c3d(tmp_path / "x.c3d", samples, rate=100.0)


def test_real_c3d_occlusions_round_trip_to_csv(tmp_path, shared_data):
    pytest.importorskip("ezc3d")
    import ezc3d

    path = shared_data("ktk_optitrack") / "kinematics_basket_sprint.c3d"
    raw = ezc3d.c3d(str(path))
    labels = [s.strip() for s in raw["parameters"]["POINT"]["LABELS"]["value"]]
    invalid = raw["data"]["meta_points"]["residuals"][0] < 0  # (markers, frames)

    samples = read_recording(path)
    csv_path = tmp_path / "sprint.csv"
    write_recording(csv_path, samples)
    tracks = split_tracks(read_recording(csv_path))
    assert list(tracks) == labels
    for i, label in enumerate(labels):
        gaps = np.isnan(tracks[label].points).all(axis=1)
        np.testing.assert_array_equal(gaps, invalid[i])
        assert ((tracks[label].flags & int(Flag.MISSING)) != 0).tolist() == invalid[i].tolist()
        good = ~invalid[i]
        np.testing.assert_array_equal(tracks[label].points[good], raw["data"]["points"][:3, i, good].T)
    assert invalid.any()


def test_shipped_recordings_are_reproduced_by_the_script(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "scripts" / "make_recordings.py"), "--out",
                    str(tmp_path)], check=True, timeout=120)
    shipped = sorted(p.name for p in (ROOT / "recordings").glob("*.csv"))
    assert "demo_helix.csv" in shipped
    assert "demo_helix_truth.csv" in shipped
    assert sorted(p.name for p in tmp_path.glob("*.csv")) == shipped
    for name in shipped:
        assert (tmp_path / name).read_bytes() == (ROOT / "recordings" / name).read_bytes(), name


def test_demo_helix_matches_its_description():
    noisy = split_tracks(read_recording(ROOT / "recordings" / "demo_helix.csv"))["0"]
    truth = split_tracks(read_recording(ROOT / "recordings" / "demo_helix_truth.csv"))["0"]
    np.testing.assert_array_equal(noisy.times, truth.times)
    assert len(noisy.times) == 1200
    assert np.median(np.diff(noisy.times)) == pytest.approx(1 / 120, abs=2e-6)
    rms = np.sqrt(np.mean((noisy.points - truth.points) ** 2))
    assert 0.0018 < rms < 0.0022  # 2 mm noise per axis


def test_csv_tracker_option_names_an_unnamed_file_and_prefixes_an_id_column(tmp_path):
    """Two CSV files replayed together must not both be tracker "0": ``tracker=`` names them."""
    plain = tmp_path / "plain.csv"
    plain.write_text("t,x,y,z\n0.0,1,2,3\n0.1,1,2,3\n")
    assert [s.tracker for s in read_recording(plain, tracker="wand")] == ["wand", "wand"]
    assert read_recording(ROOT / "recordings" / "two_hands.csv", tracker="p")[0].tracker == "p:left"
    ids = {s.tracker for s in read_recording(ROOT / "recordings" / "two_hands.csv", tracker="p")}
    assert ids == {"p:left", "p:right"}
    for bad in ("", "a,b", 'q"', "x" * 33, "left hand"):
        with pytest.raises(ConfigError, match="tracker must be 1 to 32 letters"):
            read_recording(plain, tracker=bad)


def test_tum_and_c3d_take_the_tracker_option(tmp_path, rng):
    pytest.importorskip("ezc3d")
    samples = _random_samples(rng, 10, trackers=("m1", "m2"))
    samples = [Sample(round(s.t, 2), s.position, s.tracker) for s in samples]  # on a 100 Hz grid
    write_c3d(tmp_path / "m.c3d", samples, rate=100.0)
    back = read_recording(tmp_path / "m.c3d", tracker="cam")
    assert [s.tracker for s in back] == [f"cam:{s.tracker}" for s in samples]
    write_tum(tmp_path / "one.tum", [s for s in samples if s.tracker == "m1"])
    assert {s.tracker for s in read_recording(tmp_path / "one.tum", tracker="imu")} == {"imu"}
    with pytest.raises(ConfigError, match="tracker must be"):
        read_recording(tmp_path / "one.tum", tracker="a b")


def test_serial_capture_tracker_option_prefixes_the_ids_a_protocol_names_itself(tmp_path):
    """Polhemus stations are ids of their own: ``tracker=dev`` makes them ``dev:1``, ``dev:2``;
    a csv capture hands ``tracker`` to its decoder as the ``serial:`` source does."""
    pytest.importorskip("serial")
    samples = [Sample(0.01 * k, (0.01 * k, 0.0, 0.1), tr) for k in range(1, 11) for tr in "12"]
    write_recording(tmp_path / "lib.mlscap", samples, protocol="polhemus")
    stats = SourceStats()
    back = read_recording(tmp_path / "lib.mlscap", protocol="polhemus", tracker="dev", stats=stats)
    assert [s.tracker for s in back] == [f"dev:{s.tracker}" for s in samples]
    assert stats.good == stats.received == 20
    write_recording(tmp_path / "c.mlscap", [Sample(0.1, (1.0, 2.0, 3.0))], protocol="csv")
    assert {s.tracker for s in read_recording(tmp_path / "c.mlscap", tracker="wand")} == {"wand"}


def test_a_row_the_csv_parser_refuses_is_counted_and_the_rows_after_it_read(tmp_path):
    """A field over csv.field_size_limit() (128 KiB) made the csv module raise mid-file."""
    path = tmp_path / "long.csv"
    path.write_text("t,x,y,z\n0.0,1,2,3\n0.1," + "9" * 200_000 + ",2,3\n0.2,4,5,6\n")
    stats = SourceStats()
    samples = read_recording(path, stats=stats)
    assert [(s.t, s.position) for s in samples] == [(0.0, (1.0, 2.0, 3.0)), (0.2, (4.0, 5.0, 6.0))]
    assert stats.rejected == {"not_csv": 1}
    assert stats.received == stats.good + 1


def test_c3d_markers_beyond_255_are_read_from_labels2(tmp_path):
    """A C3D parameter holds 255 labels; markers 256+ are named in LABELS2 and were dropped."""
    pytest.importorskip("ezc3d")
    import ezc3d

    samples = [Sample(i / 100, (0.001 * k, 0.0, 0.0), f"m{k}") for i in range(3) for k in range(300)]
    path = tmp_path / "big.c3d"
    assert write_c3d(path, samples) == 3
    point = ezc3d.c3d(str(path))["parameters"]["POINT"]
    assert len(point["LABELS"]["value"]) + len(point["LABELS2"]["value"]) == 300
    back = read_recording(path)
    assert [(s.t, s.tracker) for s in back] == [(s.t, s.tracker) for s in samples]
    np.testing.assert_allclose([s.position for s in back], [s.position for s in samples], atol=1e-7)


def test_c3d_unlabelled_marker_is_named_by_its_column(tmp_path):
    pytest.importorskip("ezc3d")
    import ezc3d

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ("a", "b", "")
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
    points = np.zeros((4, 3, 2))
    points[3] = 1.0
    c3d["data"]["points"] = points
    c3d.write(str(tmp_path / "x.c3d"))
    assert [s.tracker for s in read_recording(tmp_path / "x.c3d")] == ["a", "b", "marker3"] * 2


def test_truncated_real_c3d_counts_its_missing_frames(tmp_path, shared_data):
    """ezc3d reads a cut file quietly as fewer frames; the raw header says how many there were."""
    pytest.importorskip("ezc3d")
    whole_path = shared_data("ktk_optitrack") / "kinematics_tennis_serve.c3d"
    whole = SourceStats()
    samples = read_recording(whole_path, stats=whole)
    assert whole.rejected == {}
    assert whole.good == len(samples) == 1092 * 39
    data = whole_path.read_bytes()
    for size in (3000, 400_000):
        cut = tmp_path / f"cut{size}.c3d"
        cut.write_bytes(data[:size])
        stats = SourceStats()
        got = read_recording(cut, stats=stats)
        assert stats.good == len(got) < len(samples)
        assert stats.rejected["truncated"] == len(samples) - len(got)
        assert stats.received == len(samples)
        assert [(s.t, s.tracker) for s in got] == [(s.t, s.tracker) for s in samples[:len(got)]]


@pytest.mark.parametrize("t0", [5.0, 4725.0])  # 4725 s at 100 Hz: frame 472500, past 16 bits
def test_c3d_keeps_the_time_origin_and_a_missing_frame(tmp_path, t0):
    """Frames were numbered from t0 with no first frame stored (5.0 read back as 0.0), and
    the mean-interval rate made one missing sample of a 100 Hz stream 98.99 Hz, refused."""
    pytest.importorskip("ezc3d")
    samples = [Sample(t0 + i / 100, (0.1 * i, 0.2, 0.3), "L") for i in range(100) if i != 50]
    path = tmp_path / "t0.c3d"
    assert write_c3d(path, samples) == 100
    back = read_recording(path)
    assert len(back) == 100
    np.testing.assert_allclose([s.t for s in back], [t0 + i / 100 for i in range(100)], atol=1e-9)
    assert back[50].flags == Flag.MISSING
    np.testing.assert_allclose([s.position for s in back[:50] + back[51:]],
                               [s.position for s in samples], atol=1e-6)
    if t0 * 100 > 0xFFFF:  # the TRIAL fields, as integers (floats failed other readers)
        import ezc3d

        trial = ezc3d.c3d(str(path))["parameters"]["TRIAL"]
        for name, frame in (("ACTUAL_START_FIELD", 472501), ("ACTUAL_END_FIELD", 472600)):
            assert trial[name]["type"] == 2  # integer
            assert trial[name]["value"].tolist() == [frame & 0xFFFF, frame >> 16]


def test_c3d_negative_times_are_refused(tmp_path):
    pytest.importorskip("ezc3d")
    with pytest.raises(ConfigError, match="start at 1"):
        write_c3d(tmp_path / "n.c3d", [Sample(-0.01, (0, 0, 0)), Sample(0.0, (0, 0, 0))])


@pytest.mark.parametrize(("t0", "rate"), [(1.7e9, 100.0), (4294967.295, 1000.0)])
def test_c3d_frame_numbers_beyond_32_bits_are_refused(tmp_path, t0, rate):
    """Unix-epoch times at 100 Hz (frame 1.7e11) wrapped in the two 16-bit words of the
    TRIAL fields: written without a word, they read back 1.7e9 s -> 24962754.56 s."""
    pytest.importorskip("ezc3d")
    k0 = round(t0 * rate)
    samples = [Sample((k0 + i) / rate, (0.1 * i, 0.2, 0.3), "L") for i in range(10)]
    path = tmp_path / "epoch.c3d"
    with pytest.raises(ConfigError, match="C3D frame numbers stop at 4294967295"):
        write_c3d(path, samples, rate=rate)
    assert not path.exists()
    last = [Sample((0xFFFFFFFF - 10 + i) / 1000.0, (0.1 * i, 0.2, 0.3), "L") for i in range(10)]
    assert write_c3d(path, last, rate=1000.0) == 10  # the last frame numbers that fit
    assert [s.t for s in read_recording(path)] == [s.t for s in last]


def test_c3d_beyond_65535_frames_is_refused_not_read_short(tmp_path):
    """ezc3d writes a 70,000-frame file whole but reads back its first 65535 frames only."""
    pytest.importorskip("ezc3d")
    import ezc3d

    samples = [Sample(k / 1000.0, (k * 1e-3, 0.0, 1.0)) for k in range(70_000)]
    with pytest.raises(ConfigError, match="at most 65535 frames"):
        write_c3d(tmp_path / "long.c3d", samples, rate=1000.0)
    assert not (tmp_path / "long.c3d").exists()
    assert write_c3d(tmp_path / "full.c3d", samples[:65_535], rate=1000.0) == 65_535
    assert len(read_recording(tmp_path / "full.c3d")) == 65_535  # the longest file is read whole

    c3d = ezc3d.c3d()  # a longer file, as other software writes them
    c3d["parameters"]["POINT"]["RATE"]["value"] = [1000.0]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ("a",)
    points = np.zeros((4, 1, 70_000))
    points[3] = 1.0
    c3d["data"]["points"] = points
    c3d.write(str(tmp_path / "long.c3d"))
    assert ezc3d.c3d(str(tmp_path / "long.c3d"))["data"]["points"].shape[2] == 65_535
    with pytest.raises(InputError, match=r"holds at least 699\d\d frames, but ezc3d reads only the first 65535"):
        read_recording(tmp_path / "long.c3d")
