"""Atomic file output (mlsstream.atomic): all or nothing, usual file mode, no stray temp files."""

from __future__ import annotations

import os

import pytest

from mlsstream.atomic import (
    atomic_path,
    atomic_text_writer,
    check_target,
    commit_temp_new,
    replace_symlink,
    temp_beside,
)
from mlsstream.errors import ConfigError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_text_writer_gives_a_new_file_the_mode_of_a_plain_open(tmp_path):
    target = tmp_path / "out.csv"
    with atomic_text_writer(target) as f:
        f.write("t,x,y,z\n")
    plain = tmp_path / "plain.csv"
    plain.write_text("")
    assert target.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777 == 0o666 & ~_umask()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv", "plain.csv"]


def test_a_replaced_file_keeps_its_mode(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    target.chmod(0o640)
    with atomic_path(target) as temp:
        assert temp.parent == tmp_path
        assert temp.suffix == ".bin"  # some libraries pick the format by the ending
        temp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    assert target.stat().st_mode & 0o777 == 0o640


def test_a_failing_block_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old\n")

    def interrupted_write() -> None:
        with atomic_text_writer(target) as f:
            f.write("half")
            raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        interrupted_write()
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_replace_symlink_repoints_a_link(tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    first.write_text("a")
    second.write_text("b")
    link = tmp_path / "dev"
    replace_symlink(link, first)
    assert link.read_text() == "a"
    replace_symlink(link, second)
    assert link.read_text() == "b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "dev"]


def test_commit_temp_new_never_replaces_a_file(tmp_path):
    target = tmp_path / "saved.csv"
    temp = temp_beside(target)
    temp.write_text("new\n")
    target.write_text("theirs\n")
    with pytest.raises(FileExistsError):
        commit_temp_new(temp, target)
    assert target.read_text() == "theirs\n"
    assert temp.read_text() == "new\n"  # still there for the caller to put elsewhere
    other = tmp_path / "saved.1.csv"
    commit_temp_new(temp, other)
    assert other.read_text() == "new\n"
    assert other.stat().st_mode & 0o777 == 0o666 & ~_umask()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["saved.1.csv", "saved.csv"]


def test_check_target_refuses_a_path_that_is_not_a_regular_file(tmp_path):
    # `-o /dev/stdout` or `--sink csv:/dev/null` used to pass, and the rename at the end
    # replaced the device (as root) or failed after the work; a FIFO stands in for both
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match=r"^-o '.*pipe.csv' is not a regular file"):
        check_target(fifo, "-o")
    link = tmp_path / "link.csv"
    link.symlink_to(fifo)
    with pytest.raises(ConfigError, match="is not a regular file"):
        check_target(link, "-o")
    check_target(tmp_path / "new.csv", "-o")  # absent, or a file: fine
    (tmp_path / "old.csv").write_text("x")
    check_target(tmp_path / "old.csv", "-o")
    assert fifo.exists()
    assert not fifo.is_file()


def test_check_target_refuses_a_descriptor_that_has_a_regular_file_open(tmp_path):
    # `mlsstream smooth IN.csv -o /dev/stdout > out.csv` passed: /dev/stdout leads through
    # /proc/self/fd/1 to out.csv, a regular file, and the rename at the end replaced the
    # /dev/stdout symlink itself with the output (as root). A link of our own to a
    # descriptor open on a regular file stands in for /dev/stdout.
    redirected = tmp_path / "redirected.csv"
    with open(redirected, "w") as f:
        link = tmp_path / "stdout"
        link.symlink_to(f"/proc/self/fd/{f.fileno()}")
        assert link.is_file()  # what let it through
        for path in (link, f"/dev/fd/{f.fileno()}", f"/proc/self/fd/{f.fileno()}"):
            with pytest.raises(ConfigError, match=r"is a file descriptor \(such as /dev/stdout\)"):
                check_target(path, "-o")
    assert link.is_symlink()
    real = tmp_path / "real.csv"
    real.write_text("x")
    (tmp_path / "alias.csv").symlink_to(real)
    check_target(tmp_path / "alias.csv", "-o")  # a link to a file is not a descriptor


def test_an_output_named_by_a_symlink_is_written_through_it(tmp_path):
    """``-o out.csv`` with ``out.csv -> runs/run42.csv``: the rename replaced the link itself
    with a new file and left run42.csv as it was."""
    runs = tmp_path / "runs"
    runs.mkdir()
    real = runs / "run42.csv"
    real.write_text("old\n")
    link = tmp_path / "out.csv"
    link.symlink_to(real)
    with atomic_text_writer(link) as f:
        f.write("new\n")
    assert link.is_symlink()
    assert real.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv", "runs"]
    assert [p.name for p in runs.iterdir()] == ["run42.csv"]  # no temporary file left
    dangling = tmp_path / "next.csv"  # a link to a file still to be written
    dangling.symlink_to(runs / "run43.csv")
    with atomic_text_writer(dangling) as f:
        f.write("first\n")
    assert dangling.is_symlink()
    assert (runs / "run43.csv").read_text() == "first\n"
