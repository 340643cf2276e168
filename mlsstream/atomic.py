"""Atomic file output: write to a temporary file beside the target, then rename.

A failed or interrupted run leaves either the old file or no file, never a
half-written one.  The one place of the project that does this:
:func:`atomic_path` for code that writes a path itself (or hands it to a
library), :func:`atomic_text_writer` for a text stream, :func:`temp_beside`
and :func:`commit_temp` for writers that stay open (sinks, capture writers),
:func:`commit_temp_new` for a file that must not replace anything, and
:func:`replace_symlink` for a link that must never be missing;
:func:`check_target` refuses a path none of them could write, before the work
(:func:`check_folder` an output folder that could not be made).

Files get the mode a plain ``open(path, "w")`` would give them (or keep the
mode of the file they replace), not the private 0600 of a temporary file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from mlsstream.errors import ConfigError


def _new_file_mode(target: Path) -> int:
    """The mode a plain ``open(target, "w")`` would give (mkstemp makes files 0600)."""
    try:
        return target.stat().st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def _names_a_descriptor(path: str | os.PathLike[str]) -> bool:
    """Whether ``path``, through its symlinks, names an open file descriptor.

    ``/dev/stdout``, ``/dev/fd/N`` and ``/proc/self/fd/N`` lead into ``/proc``;
    the descriptor's own link then names whatever it has open, a regular file
    when the shell redirected it to one, so that the file test passes and the
    rename replaces the link (``/dev/stdout`` itself, as root).
    """
    current = os.path.abspath(path)
    for _ in range(40):  # the kernel's limit on nested symlinks
        parent = os.path.realpath(os.path.dirname(current))
        if parent == "/proc" or parent.startswith("/proc/"):
            return True
        leaf = os.path.join(parent, os.path.basename(current))
        if not os.path.islink(leaf):
            return False
        current = os.path.abspath(os.path.join(parent, os.readlink(leaf)))
    return False


def check_target(path: str | os.PathLike[str], name: str) -> None:
    """Refuse an output path that cannot be written, before any work is done.

    Parameters
    ----------
    path : path-like
        The file to be written (it may exist: it will be replaced).
    name : str
        How the user gave it (``-o``, ``--sink csv:``), for the message.

    Raises
    ------
    ConfigError
        ``path`` is a folder, or something else that is not a regular file (a
        device such as ``/dev/null``, a pipe, a socket: the rename would replace
        it with a file), or a file descriptor such as ``/dev/stdout`` (whatever it
        has open), or its folder does not exist.
    """
    target = Path(path)
    if target.is_dir():
        raise ConfigError(f"{name} {str(path)!r} is a folder, not a file")
    if _names_a_descriptor(path):
        raise ConfigError(
            f"{name} {str(path)!r} is a file descriptor (such as /dev/stdout), not a file, "
            "which the output, written to a temporary file and renamed, would replace"
        )
    if target.exists() and not target.is_file():
        raise ConfigError(
            f"{name} {str(path)!r} is not a regular file (a device, pipe or socket), which "
            "the output, written to a temporary file and renamed, would replace"
        )
    if not target.parent.is_dir():
        raise ConfigError(f"{name} {str(path)!r}: the folder {str(target.parent)!r} does not exist")


def check_folder(path: str | os.PathLike[str], name: str) -> None:
    """Refuse an output folder that cannot be made, before any work is done.

    Parameters
    ----------
    path : path-like
        The folder to write into; it and its missing parents are made later
        (``mkdir(parents=True, exist_ok=True)``).
    name : str
        How the user gave it (``--out``), for the message.

    Raises
    ------
    ConfigError
        ``path``, or the nearest of its parents that exists, is not a folder.
    """
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise ConfigError(f"{name} {str(path)!r} is a file, not a folder")
    for parent in target.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(
                    f"{name} {str(path)!r}: {str(parent)!r} is a file, not a folder"
                )
            return


def _through_link(path: str | os.PathLike[str]) -> Path:
    """The file a write to ``path`` lands in: the one a symlink names (``out.csv ->
    /data/run42.csv`` writes run42.csv and keeps the link; the rename replaced the link
    itself with a new file and left run42.csv as it was), else ``path``."""
    return Path(os.path.realpath(path)) if os.path.islink(path) else Path(path)


def temp_beside(path: str | os.PathLike[str]) -> Path:
    """Create an empty temporary file next to ``path`` (same ending) and return its path;
    next to the file a symlink ``path`` names.

    Parameters
    ----------
    path : path-like
        The file that :func:`commit_temp` will later replace.
    """
    target = _through_link(path)
    fd, temp = tempfile.mkstemp(
        dir=target.parent, prefix=f".{target.name}.", suffix=f".tmp{target.suffix}"
    )
    os.close(fd)
    return Path(temp)


def commit_temp(temp: Path, path: str | os.PathLike[str]) -> None:
    """Give ``temp`` the usual file mode and rename it onto ``path``.

    Parameters
    ----------
    temp : Path
        A finished temporary file from :func:`temp_beside`.
    path : path-like
        The target; replaced in one step (a symlink's file, the link kept).
    """
    target = _through_link(path)
    os.chmod(temp, _new_file_mode(target))
    os.replace(temp, target)


def commit_temp_new(temp: Path, path: str | os.PathLike[str]) -> None:
    """Give ``temp`` the usual file mode and move it to ``path``, which must not exist.

    ``path`` appears complete or not at all, and a file that appeared there
    meanwhile is never replaced (a check before :func:`commit_temp` could not
    promise that).

    Parameters
    ----------
    temp : Path
        A finished temporary file from :func:`temp_beside`.
    path : path-like
        The target.

    Raises
    ------
    FileExistsError
        ``path`` exists; ``temp`` is left as it was.
    """
    os.chmod(temp, _new_file_mode(Path(path)))
    try:
        os.link(temp, path)  # fails if path exists: the one no-clobber rename POSIX offers
    except FileExistsError:
        raise
    except OSError:  # no hard links here (FAT, some network shares): claim the name first
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        os.replace(temp, path)
        return
    os.unlink(temp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file keeps the target's ending (some libraries insist on
    it) and is removed if the body raises.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.bin"
    >>> with atomic_path(target) as temp:
    ...     _ = temp.write_bytes(b"abc")
    >>> target.read_bytes()
    b'abc'
    """
    temp = temp_beside(path)
    try:
        yield temp
        commit_temp(temp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temp)
        raise


@contextlib.contextmanager
def atomic_text_writer(path: str | os.PathLike[str], *, newline: str = "") -> Iterator[TextIO]:
    """Open a UTF-8 text file for writing that appears at ``path`` only if the block succeeds.

    The file is flushed and synced to disk before the rename.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.csv"
    >>> with atomic_text_writer(target) as f:
    ...     _ = f.write("t,x,y,z\\n")
    >>> target.read_text()
    't,x,y,z\\n'
    """
    with atomic_path(path) as temp, open(temp, "w", newline=newline, encoding="utf-8") as f:
        yield f
        f.flush()
        os.fsync(f.fileno())


def replace_symlink(link: str | os.PathLike[str], target: str | os.PathLike[str]) -> None:
    """Point the symlink ``link`` at ``target`` in one step (it is never missing meanwhile).

    Parameters
    ----------
    link : path-like
        The link to create or repoint (e.g. a stable name for a pseudo-terminal).
    target : path-like
        What it should name.
    """
    link = Path(link)
    tmp = link.with_name(link.name + ".new")
    tmp.unlink(missing_ok=True)
    os.symlink(target, tmp)
    os.replace(tmp, link)
