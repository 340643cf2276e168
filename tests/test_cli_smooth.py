"""``mlsstream smooth``: the CSV contract, modes, and every bad input's message and exit code."""

from __future__ import annotations

import csv
import math
import os

import numpy as np
import pytest

from mlsstream.cli import main
from mlsstream.csvio import read_path_csv
from mlsstream.sample import Flag
from tests.motions import noisy, reaches


def write(path, text):
    path.write_text(text)
    return str(path)


def circle_csv(path, n=120, with_t=False, with_id=False, nan_rows=()):
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = noisy(np.column_stack([np.cos(th), np.sin(th), 0 * th]), 0.01, 1)
    cols = (["t"] if with_t else []) + ["x", "y", "z"] + (["id"] if with_id else [])
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i, p in enumerate(pts):
            xyz = ["nan"] * 3 if i in nan_rows else [repr(float(v)) for v in p]
            w.writerow(([f"{i / 120:.6f}"] if with_t else []) + xyz + (["a"] if with_id else []))
    return str(path)


def run_cli(capsys, *argv):
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_geometric_smooth_keeps_rows_order_and_columns(tmp_path, capsys):
    src = circle_csv(tmp_path / "in.csv", with_id=True, nan_rows={5, 6})
    out = tmp_path / "out.csv"
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(out), "--closed")
    assert code == 0
    assert "2 missing" in err
    table = read_path_csv(out)
    original = read_path_csv(src)
    assert table.ids == original.ids
    assert len(table.points) == len(original.points)
    assert np.isnan(table.points[[5, 6]]).all()
    header = out.read_text().splitlines()[0].split(",")
    assert header[:4] == ["x", "y", "z", "id"]
    radial = np.abs(np.linalg.norm(table.points[:, :2], axis=1) - 1)
    radial_in = np.abs(np.linalg.norm(original.points[:, :2], axis=1) - 1)
    assert np.nanmean(radial) < 0.5 * np.nanmean(radial_in)


@pytest.mark.parametrize("mode", ["offline", "fixed-lag", "causal"])
def test_timed_modes_keep_each_rows_time(tmp_path, capsys, mode):
    t, clean = reaches(count=2)
    pts = noisy(clean, 0.002, 2)
    src = tmp_path / "in.csv"
    rows = (",".join(repr(float(v)) for v in (a, *p)) for a, p in zip(t, pts, strict=True))
    src.write_text("t,x,y,z\n" + "\n".join(rows) + "\n")
    out = tmp_path / "out.csv"
    args = ["smooth", str(src), "-o", str(out), "--mode", mode]
    if mode == "fixed-lag":
        args += ["--lag", "0.05"]
    code, _, err = run_cli(capsys, *args)
    assert code == 0, err
    table = read_path_csv(out)
    np.testing.assert_array_equal(table.times, t)
    err_in = np.sqrt(np.mean(np.sum((pts - clean) ** 2, axis=1)))
    err_out = np.sqrt(np.mean(np.sum((table.points - clean) ** 2, axis=1)))
    assert err_out < err_in
    assert "noise" in err  # automatic parameters are reported
    assert "emitted" in err
    chosen = "time scale median" if mode == "offline" else "(geometric means of 264 outputs)"
    assert chosen in err


@pytest.mark.parametrize("mode", ["offline", "causal"])
def test_a_1hz_track_reports_the_limits_its_interval_chose(tmp_path, capsys, mode):
    t = np.arange(120.0)
    pts = noisy(np.column_stack([20 * np.cos(0.05 * t), 20 * np.sin(0.05 * t), 0 * t]), 0.02, 3)
    src = tmp_path / "in.csv"
    rows = (",".join(repr(float(v)) for v in (a, *p)) for a, p in zip(t, pts, strict=True))
    src.write_text("t,x,y,z\n" + "\n".join(rows) + "\n")
    code, _, err = run_cli(capsys, "smooth", str(src), "-o", str(tmp_path / "o.csv"),
                           "--mode", mode)  # fmt: skip
    assert code == 0, err
    assert "1 segments" in err
    assert "sample interval 1e+03 ms: max time scale 15 s, max gap 4 s" in err


BAD = [
    ("x,y\n1,2\n3,4\n", "missing column(s) z", 1),
    ("x,y,z\n1,2,3\n1,abc,3\n", "'abc' is not a number", 3),
    ("x,y,z\n1,2,3\n1,inf,3\n", "infinite", 3),
    ("x,y,z\n1,2,3\n1,nan,3\n", "some but not all", 3),
    ("", "empty file", None),
    ("x,y,z\n", "no data rows", None),
    ("t,x,y,z\n0,1,2,3\nnan,1,2,3\n", "'t' must be a finite number", 3),
    ("x,y,z\n1,2,3\n", "too few points", None),
    ("x,y,z\n1,2\n", "expected 3 fields", 2),
    # an unquoted comma in an id: read as id 'left', 'left,hand' and 'left,foot' were one
    # tracker (half the rows rejected as non-increasing time), exit 0
    ("t,x,y,z,id\n0,1,2,3,left,hand\n0,5,2,3,left,foot\n",
     "expected 5 fields, got 6 (quote a field that holds a comma)", 2),
]


@pytest.mark.parametrize(("text", "message", "line"), BAD)
def test_bad_input_gets_one_line_naming_file_and_line_and_exit_2(
    tmp_path, capsys, text, message, line
):
    src = write(tmp_path / "bad.csv", text)
    out = tmp_path / "out.csv"
    code, _stdout, err = run_cli(capsys, "smooth", src, "-o", str(out))
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert message in err
    assert src + (f":{line}:" if line else ":") in err
    assert not out.exists()
    assert not list(tmp_path.glob(".out.csv.*"))  # no temporary left behind


@pytest.mark.parametrize(
    ("with_t", "flag", "value", "message"),
    [
        (True, "--bandwidth", "0", "bandwidth must be a number of metres >= 1e-09"),
        (False, "--bandwidth", "0", "bandwidth must be a number of metres >= 1e-09"),
        # 2 s**2 underflowed to 0: a ZeroDivisionError (timed), LinAlgError (geometric)
        (True, "--bandwidth", "1e-200", "bandwidth must be a number of metres >= 1e-09"),
        (False, "--bandwidth", "1e-200", "bandwidth must be a number of metres >= 1e-09"),
        (True, "--capacity", "100000000000000000000", "capacity must be a whole number"),
        (True, "-o", "/nonexistent/out.csv", "the folder '/nonexistent' does not exist"),
        (False, "--bandwidth", "-3x", "bandwidth"),
        (True, "--bandwidth", "3x", "--bandwidth must be metres for timed smoothing"),
        (True, "--lag", "-1", "lag must be"),
        (True, "--time-scale", "0", "time_scale must be a positive"),
        (False, "--lag", "0.05", "--lag needs a t column"),
        (False, "--workers", "2", "--workers needs a t column"),
        (True, "--closed", None, "--closed applies to geometric smoothing (add --geometric)"),
        (True, "--unordered", None, "--unordered applies to geometric smoothing"),
        (True, "--solver", "powell", "--solver applies to geometric smoothing"),
        # the default solver, named: ignored before, though a t column makes it an error
        (True, "--solver", "fast", "--solver applies to geometric smoothing"),
    ],
)
def test_bad_arguments_get_one_line_naming_the_parameter_and_exit_2(
    tmp_path, capsys, with_t, flag, value, message
):
    src = circle_csv(tmp_path / "in.csv", with_t=with_t)
    out = tmp_path / "out.csv"
    code, _, err = run_cli(
        capsys, "smooth", src, "-o", str(out), flag if value is None else f"{flag}={value}"
    )
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_an_output_that_is_not_a_regular_file_is_refused_before_the_work(tmp_path, capsys):
    # `-o /dev/stdout` (or /dev/null) passed the check; the rename at the end replaced the
    # device with a file when run as root. A FIFO stands in for the device.
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(fifo))
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert f"-o '{fifo}' is not a regular file" in err
    assert not fifo.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv", "pipe.csv"]


@pytest.mark.parametrize("mode", ["causal", "fixed-lag"])
def test_workers_in_a_streaming_mode_is_refused_not_ignored(tmp_path, capsys, mode):
    """The streaming modes run each tracker's samples in order, in one thread: --workers
    was accepted and silently did nothing."""
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    out = tmp_path / "out.csv"
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(out), "--mode", mode,
                           "--workers", "2")  # fmt: skip
    assert code == 2
    assert err.strip().endswith(
        f"--workers applies to offline smoothing; --mode {mode} smooths each tracker's "
        "samples in order, as a live stream does"
    )
    assert not out.exists()
    assert run_cli(capsys, "smooth", src, "-o", str(out), "--workers", "2")[0] == 0


def test_timed_parameter_with_geometric_names_geometric_not_a_missing_t(tmp_path, capsys):
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(tmp_path / "o.csv"), "--geometric",
                           "--lag", "0.05")
    assert code == 2
    assert err.strip().endswith("--lag needs a t column (timed smoothing); --geometric smooths "
                                "without it")
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(tmp_path / "o.csv"), "--geometric",
                           "--lag", "0.05", "--workers", "2")
    assert code == 2
    assert "--lag, --workers need a t column (timed smoothing)" in err


def test_usage_errors_exit_2(tmp_path, capsys):
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    with pytest.raises(SystemExit) as exc:
        main(["smooth", src, "-o", str(tmp_path / "o.csv"), "--mode", "sideways"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_missing_input_file_is_exit_2(tmp_path, capsys):
    code, _, err = run_cli(
        capsys, "smooth", str(tmp_path / "nope.csv"), "-o", str(tmp_path / "o.csv")
    )
    assert code == 2
    assert "nope.csv" in err


def test_failed_run_leaves_an_existing_output_untouched(tmp_path, capsys):
    out = tmp_path / "out.csv"
    out.write_text("previous result\n")
    src = write(tmp_path / "bad.csv", "x,y,z\n1,2,3\n1,abc,3\n")
    code, _, _ = run_cli(capsys, "smooth", src, "-o", str(out))
    assert code == 2
    assert out.read_text() == "previous result\n"


def test_output_file_values_round_trip_exactly(tmp_path, capsys):
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    out = tmp_path / "out.csv"
    assert main(["smooth", src, "-o", str(out), "--mode", "offline"]) == 0
    capsys.readouterr()
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert all(math.isfinite(float(r["x"])) for r in rows)
    assert [r["t"] for r in rows] == [f"{float(f'{i / 120:.6f}')!r}" for i in range(len(rows))]


@pytest.mark.parametrize("cached", [False, True])
def test_a_first_compile_is_announced_on_stderr_and_only_then(tmp_path, capsys, monkeypatch, cached):
    from mlsstream import kernel

    monkeypatch.setattr(kernel, "compiled_on_disk", lambda: cached)
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(tmp_path / "out.csv"))
    assert code == 0
    assert ("compiling the numeric kernel" in err) is not cached


def test_a_bandwidth_from_the_config_file_serves_geometric_smoothing_as_the_flag_does(
    tmp_path, capsys
):
    """``bandwidth`` in ``--config``'s [smoother] table means what ``--bandwidth`` means
    for a file without a t column (it was refused: "--bandwidth need a t column")."""
    src = circle_csv(tmp_path / "in.csv")
    config = tmp_path / "bw.toml"
    config.write_text("[smoother]\nbandwidth = 0.3\n")
    by_flag, by_file = tmp_path / "flag.csv", tmp_path / "file.csv"
    assert run_cli(capsys, "smooth", src, "-o", str(by_flag), "--bandwidth", "0.3")[0] == 0
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(by_file), "--config", str(config))
    assert code == 0, err
    assert "with bandwidth 0.3 m" in err
    assert by_file.read_text() == by_flag.read_text()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\xff\xfe[\x00s\x00", "not a TOML file (TOML is UTF-8 text)"),  # a UTF-16 save
        (b"[smoother]\nlag = 0.05 # \xb5s\n", "not a TOML file (TOML is UTF-8 text)"),
        (b"[smoother\n", "Expected ']'"),
        (b"[smoother]\nlag = 1\nwobble = 2\n", "unknown [smoother] key(s) wobble"),
        # settings outside the [smoother] table were ignored: smoothed offline, exit 0
        (b'mode = "causal"\n', "unknown key(s) or table(s) mode; the smoother settings go"),
        (b'[smother]\nmode = "causal"\n', "unknown key(s) or table(s) smother;"),
        (b'lag = 0.1\n[smoother]\nmode = "causal"\n', "unknown key(s) or table(s) lag;"),
    ],
)
def test_a_config_file_that_is_not_a_smoother_table_is_one_line_and_exit_2(
    tmp_path, capsys, content, message
):
    """A --config file that is not UTF-8 ended in a UnicodeDecodeError traceback, exit 1;
    one with settings beside its [smoother] table was used without them."""
    src = circle_csv(tmp_path / "in.csv", with_t=True)
    config = tmp_path / "smoother.toml"
    config.write_bytes(content)
    out = tmp_path / "out.csv"
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(out), "--config", str(config))
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert err.startswith(f"mlsstream smooth: error: --config {config}: ")
    assert message in err
    assert not out.exists()


def two_paths_csv(path, n=80):
    """Two noisy circles 0.6 m apart, their rows interleaved as two trackers' are (no t)."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a = noisy(np.column_stack([np.cos(th), np.sin(th), 0 * th]), 0.01, 1)
    b = noisy(np.column_stack([0.6 + 0.5 * np.cos(th), 0.5 * np.sin(th), 0 * th]), 0.01, 2)
    a[7] = np.nan
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z", "id"])
        for pa, pb in zip(a, b, strict=True):
            w.writerow([*(repr(float(v)) for v in pa), "a"])
            w.writerow([*(repr(float(v)) for v in pb), "b"])
    return str(path), a, b


@pytest.mark.parametrize(
    ("flags", "corners_a", "corners_b"),
    [
        ([], None, None),
        (["--closed", "--bandwidth", "3x"], None, None),
        # file rows 20 and 41: row 10 of tracker a, row 20 of tracker b
        (["--corners", "20,41"], [10], [20]),
        (["--unordered", "--corners", "1,0,0;0.6,0.5,0"], [[1, 0, 0]], [[0.6, 0.5, 0]]),
    ],
)
def test_geometric_smoothing_keeps_each_tracker_a_path_of_its_own(
    tmp_path, capsys, flags, corners_a, corners_b
):
    """With an id column, --geometric smoothed the interleaved rows of all trackers as one
    zigzag polyline (two hands 0.6 m apart: 79 mm RMS error against 2.6 mm raw); each
    tracker is now the path that smoothing it alone gives."""
    from mlsstream.geometric import smooth

    src, a, b = two_paths_csv(tmp_path / "in.csv")
    out = tmp_path / "out.csv"
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(out), *flags)
    assert code == 0, err
    assert "each of its 2 trackers as a path of its own" in err
    table = read_path_csv(out)
    assert table.ids == ["a", "b"] * len(a)
    bandwidth = flags[flags.index("--bandwidth") + 1] if "--bandwidth" in flags else "4.5x"
    for rows, path, corners in ((slice(0, None, 2), a, corners_a),
                                (slice(1, None, 2), b, corners_b)):
        alone = smooth(path, bandwidth=bandwidth, ordered="--unordered" not in flags,
                       closed="--closed" in flags,
                       corners=None if corners is None else np.array(corners) if
                       "--unordered" in flags else corners)
        np.testing.assert_array_equal(table.points[rows], alone.points)
    written = np.loadtxt(out, delimiter=",", skiprows=1, usecols=4, dtype=int)
    corner = int(Flag.CORNER)
    assert np.count_nonzero(written & corner) == (0 if corners_a is None else 2)


def test_geometric_smoothing_names_the_tracker_that_cannot_be_smoothed(tmp_path, capsys):
    src = write(tmp_path / "in.csv", "x,y,z,id\n0,0,0,a\n1,0,0,a\n2,0,0,a\n5,5,0,b\n")
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(tmp_path / "o.csv"))
    assert code == 2
    assert err.strip() == ("mlsstream smooth: error: tracker 'b': need at least 2 finite "
                           "points to smooth, got 1")
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(tmp_path / "o.csv"),
                           "--corners", "4")
    assert code == 2
    assert "corner index must be within 0..3, got 4" in err


def test_an_error_about_a_config_setting_names_the_config_file_not_a_flag(tmp_path, capsys):
    """mode = "offline" in --config: the errors said "--mode ...", a flag never given."""
    config = tmp_path / "off.toml"
    config.write_text('[smoother]\nmode = "offline"\n')
    src = circle_csv(tmp_path / "in.csv", with_t=False)
    code, _, err = run_cli(capsys, "smooth", src, "-o", str(tmp_path / "o.csv"),
                           "--config", str(config))  # fmt: skip
    assert code == 2
    assert err.strip().endswith(
        f"mode in --config {config} needs a t column (timed smoothing); this file has none"
    )
    code, _, err = run_cli(capsys, "run", f"replay:{src}", "--config", str(config))
    assert code == 2
    assert err.strip().endswith(
        f"mode in --config {config} must be causal or fixed-lag for a live run (offline: use "
        "smooth)"
    )
