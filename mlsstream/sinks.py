"""Sinks: where the pipeline writes smoothed samples, and the sink URL registry.

A sink has ``write(sample)`` and ``close()``; it may also have ``flush()``
(called when the pipeline's queue for it runs empty),
``write_many(samples)`` (called with every batch, when present; an error it
raises may carry ``written``, the samples of the batch that went out before it,
which the pipeline counts as written and not as failed),
``abort()`` (called instead of ``close()`` when the run fails before it
starts, see :func:`abort_sinks`: a file sink then leaves no output) and
``skipped`` (a ``Counter`` of the samples it took but chose not to send, by
reason, such as an OSC sink's gaps; the pipeline counts them apart from the
written ones).  Sinks are named by URL-like strings:

``stdout:?format=csv`` or ``stdout:?format=jsonl`` (also ``-``)
    CSV rows ``t,x,y,z,id,flags`` with a header, or one JSON object per line.
``csv:PATH?flags=1``
    A project CSV file (``t,x,y,z,id[,flags]``).  Rows go to a temporary file
    beside ``PATH`` that is renamed onto ``PATH`` when the sink closes, so
    ``PATH`` is either absent or complete and valid; a run that fails to
    start leaves ``PATH`` as it was.  ``flags=0`` leaves out the flags column.
``udp://HOST:PORT`` (default ``127.0.0.1:9870``)
    One JSON datagram per sample (see :func:`format_json`).
``osc://HOST:PORT?...`` (default ``127.0.0.1:9000``), extra ``osc``
    Open Sound Control in the VRChat tracker convention; see
    :mod:`adapters.oscsink`.
``lsl:NAME?...``, extra ``lsl``
    A Lab Streaming Layer outlet per tracker, type ``MoCap``; see
    :mod:`adapters.lslsink`.

For library users, :class:`CallbackSink` calls a function with each sample.
Network sinks default to 127.0.0.1.  Formatting is pure
(:func:`format_json`, :func:`format_csv_row`), so it is tested without sockets.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Protocol, runtime_checkable
from urllib.parse import urlsplit

from mlsstream.atomic import check_target, commit_temp, temp_beside
from mlsstream.errors import ConfigError
from mlsstream.sample import Sample
from mlsstream.sources import load_factory, parse_options, scheme_registry


@runtime_checkable
class Sink(Protocol):
    """Anything the pipeline can write samples to."""

    def write(self, sample: Sample) -> None: ...

    def close(self) -> None: ...


# --------------------------------------------------------------------------- formatting


def format_float(value: float) -> str:
    """Shortest text that reads back as the same float (``nan`` for NaN).

    Examples
    --------
    >>> format_float(0.1), format_float(float("nan"))
    ('0.1', 'nan')
    """
    return "nan" if math.isnan(value) else repr(float(value))


def csv_header(*, with_id: bool, with_flags: bool) -> str:
    """The header line (no newline) of the project CSV with the chosen optional columns."""
    return "t,x,y,z" + (",id" if with_id else "") + (",flags" if with_flags else "")


def format_csv_row(sample: Sample, *, with_id: bool = True, with_flags: bool = False) -> str:
    """One project-CSV row (no newline); gaps are written as ``nan``.

    A tracker id holding a comma or a double quote is quoted as CSV quotes a field (it
    reads back as it was with any CSV reader); one holding a newline is refused.

    Examples
    --------
    >>> format_csv_row(Sample(1.5, (0.25, 0.0, -1.0), "hand"), with_flags=True)
    '1.5,0.25,0.0,-1.0,hand,0'
    >>> format_csv_row(Sample(1.5, (0.25, 0.0, -1.0), 'Rigid Body "1", left'))
    '1.5,0.25,0.0,-1.0,"Rigid Body ""1"", left"'
    """
    fields = [format_float(sample.t), *(format_float(c) for c in sample.position)]
    if with_id:
        tracker = sample.tracker
        if "\n" in tracker or "\r" in tracker:
            raise ConfigError(f"tracker id must not contain newlines, got {tracker!r}")
        if "," in tracker or '"' in tracker:  # such samples were refused: lost from a csv file
            tracker = '"' + tracker.replace('"', '""') + '"'
        fields.append(tracker)
    if with_flags:
        fields.append(str(int(sample.flags)))
    return ",".join(fields)


def _json_number(value: float) -> float | None:
    return value if math.isfinite(value) else None


def format_json(sample: Sample) -> bytes:
    """One JSON object (UTF-8, no newline) for a sample.

    Keys: ``t`` (s, source clock), ``x``, ``y``, ``z`` (m; ``null`` in a
    gap), ``id`` (tracker id, a string) and ``flags`` (the integer value of
    :class:`mlsstream.sample.Flag`).  Floats are written in full precision.

    Examples
    --------
    >>> format_json(Sample(12.5, (0.1, -0.0031, 1.204), "1"))
    b'{"t":12.5,"x":0.1,"y":-0.0031,"z":1.204,"id":"1","flags":0}'
    """
    x, y, z = sample.position
    record = {
        "t": sample.t,
        "x": _json_number(x),
        "y": _json_number(y),
        "z": _json_number(z),
        "id": sample.tracker,
        "flags": int(sample.flags),
    }
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode()


# --------------------------------------------------------------------------- sinks


class StdoutSink:
    """Write samples to a text stream (standard output by default) as CSV or JSON lines.

    Parameters
    ----------
    format : {"csv", "jsonl"}
        CSV rows ``t,x,y,z,id,flags`` after a header, or one JSON object per line.
    stream : text stream, optional
        Where to write; ``sys.stdout`` at write time when omitted.
    """

    def __init__(self, format: str = "csv", stream: IO[str] | None = None) -> None:
        if format not in ("csv", "jsonl"):
            raise ConfigError(f"stdout sink format must be csv or jsonl, got {format!r}")
        self.format = format
        self.stream = stream
        self._started = False

    def _out(self) -> IO[str]:
        return self.stream if self.stream is not None else sys.stdout

    def write(self, sample: Sample) -> None:
        """Write one sample."""
        out = self._out()
        if self.format == "jsonl":
            out.write(format_json(sample).decode() + "\n")
            return
        if not self._started:
            out.write(csv_header(with_id=True, with_flags=True) + "\n")
            self._started = True
        out.write(format_csv_row(sample, with_id=True, with_flags=True) + "\n")

    def flush(self) -> None:
        """Flush the stream."""
        self._out().flush()

    def close(self) -> None:
        """Flush; the stream itself is left open."""
        self.flush()


class CsvFileSink:
    """Write samples to a project CSV file, atomically.

    Rows go to a temporary file beside ``path``; :meth:`close` flushes,
    syncs it to disk and renames it onto ``path``.  Until then ``path`` is
    untouched.  :meth:`flush` pushes rows to the operating system, so a
    crash loses at most the rows after the last flush (in the temporary file).
    When :meth:`close` fails, or after :meth:`abort`, the temporary file is
    deleted and ``path`` is left as it was.

    Parameters
    ----------
    path : path-like
        The output file.
    with_flags : bool
        Write the ``flags`` column (default True).

    Attributes
    ----------
    rows : int
        Rows written so far (the header not counted).
    """

    def __init__(self, path: str | os.PathLike[str], *, with_flags: bool = True) -> None:
        self.path = Path(path)
        check_target(self.path, "csv sink PATH")  # now, not by the rename at the end of the run
        self.with_flags = with_flags
        self.temp = temp_beside(self.path)
        self._file: IO[str] | None = None
        try:
            self._file = open(self.temp, "w", encoding="utf-8", newline="")  # noqa: SIM115
            self._file.write(csv_header(with_id=True, with_flags=with_flags) + "\n")
        except BaseException:
            self._discard()
            raise
        self.rows = 0

    def write(self, sample: Sample) -> None:
        """Append one row."""
        if self._file is None:
            raise ValueError("csv sink is closed")
        self._file.write(format_csv_row(sample, with_id=True, with_flags=self.with_flags) + "\n")
        self.rows += 1

    def flush(self) -> None:
        """Hand buffered rows to the operating system."""
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        """Finish the file: flush, fsync and rename it onto ``path``.  Idempotent.

        Raises
        ------
        OSError
            The file could not be finished (disk full, ``path`` became a
            folder): the temporary file is deleted and ``path`` stays as it was.
        """
        if self._file is None:
            return
        handle = self._file
        try:
            handle.flush()
            os.fsync(handle.fileno())
            handle.close()
            commit_temp(self.temp, self.path)
        except BaseException:
            self._discard()  # no stray temp file: the error says the output is missing
            raise
        self._file = None

    def abort(self) -> None:
        """Give up the file: delete the temporary file; ``path`` stays as it was.  Idempotent.

        For a run that fails before it starts (a bad second sink, clashing
        tracker ids): closing would replace the user's file with a header-only one.
        """
        if self._file is not None:
            self._discard()

    def _discard(self) -> None:
        """Close the temporary file if open, quietly, and delete it; ``path`` is not touched."""
        handle, self._file = self._file, None
        if handle is not None:
            with contextlib.suppress(OSError):
                handle.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.temp)


class UdpJsonSink:
    """Send each sample as one JSON datagram (:func:`format_json`) to ``host:port``.

    Send errors (no route, buffer full) are counted in ``errors``, not raised:
    UDP promises no delivery, and a live stream must go on.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 9870) -> None:
        if not 0 < port < 65536:
            raise ConfigError(f"udp sink port must be 1..65535, got {port}")
        self.address = (host, port)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:  # once: a name given to sendto() is looked up again for every datagram
            found = socket.getaddrinfo(host, port, family, socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as err:
            reason = getattr(err, "strerror", None) or str(err)
            raise ConfigError(
                f"udp sink host must be an address or a name that resolves, got {host!r} "
                f"({reason})"
            ) from None
        self._target = found[0][4]
        self._socket = socket.socket(family, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def write(self, sample: Sample) -> None:
        """Send one datagram."""
        try:
            self._socket.sendto(format_json(sample), self._target)
            self.sent += 1
        except OSError:
            self.errors += 1

    @property
    def skipped(self) -> Counter[str]:
        """Samples taken but not sent (``send_error``), for the run's summary."""
        return +Counter({"send_error": self.errors})

    def close(self) -> None:
        """Close the socket."""
        self._socket.close()


class CallbackSink:
    """Call ``function(sample)`` for every sample (for library users).

    Examples
    --------
    >>> got = []
    >>> sink = CallbackSink(got.append)
    >>> sink.write(Sample(0.0, (1.0, 2.0, 3.0)))
    >>> got[0].position
    (1.0, 2.0, 3.0)
    """

    def __init__(
        self, function: Callable[[Sample], object], *, on_close: Callable[[], object] | None = None
    ) -> None:
        self.function = function
        self.on_close = on_close

    def write(self, sample: Sample) -> None:
        """Pass the sample on."""
        self.function(sample)

    def close(self) -> None:
        """Call ``on_close`` if given."""
        if self.on_close is not None:
            self.on_close()


# --------------------------------------------------------------------------- URLs


def split_host_port(
    spec: str, default_port: int, *, what: str, url: str | None = None
) -> tuple[str, int]:
    """Parse ``[//]HOST[:PORT]``; HOST defaults to 127.0.0.1, ``[v6]`` brackets allowed.

    ``url`` is the URL as the user typed it (``spec`` is its part after the
    scheme), shown in error messages; default ``spec``.

    Examples
    --------
    >>> split_host_port("//localhost:9001", 9000, what="osc sink")
    ('localhost', 9001)
    >>> split_host_port("", 9000, what="osc sink")
    ('127.0.0.1', 9000)
    """
    shown = spec if url is None else url
    parts = urlsplit("//" + spec.removeprefix("//"))
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"{what} port must be an integer in 1..65535, got {shown!r}") from None
    if parts.path.strip("/"):
        raise ConfigError(f"{what} must look like HOST:PORT, got {shown!r}")
    port = default_port if port is None else port
    if not 0 < port < 65536:
        raise ConfigError(f"{what} port must be an integer in 1..65535, got {port} in {shown!r}")
    return parts.hostname or "127.0.0.1", port


def open_stdout(spec: str) -> StdoutSink:
    """``stdout:?format=csv|jsonl``."""
    _, options = parse_options(spec, {"format": str}, what="stdout sink")
    return StdoutSink(options.get("format", "csv"))


def open_csv(spec: str) -> CsvFileSink:
    """``csv:PATH?flags=1``."""
    path, options = parse_options(spec, {"flags": bool}, what="csv sink")
    if not path:
        raise ConfigError("csv sink needs a path: csv:PATH")
    return CsvFileSink(path, with_flags=options.get("flags", True))


def open_udp(spec: str) -> UdpJsonSink:
    """``udp://HOST:PORT`` (default 127.0.0.1:9870)."""
    where, _ = parse_options(spec, {}, what="udp sink")
    return UdpJsonSink(*split_host_port(where, 9870, what="udp sink", url=f"udp:{spec}"))


#: Built-in sink schemes: name -> "module:factory" taking the part after ``SCHEME:``.
SINKS: dict[str, str] = {
    "stdout": "mlsstream.sinks:open_stdout",
    "csv": "mlsstream.sinks:open_csv",
    "udp": "mlsstream.sinks:open_udp",
    "osc": "adapters.oscsink:open_url",
    "lsl": "adapters.lslsink:open_url",
}


def sink_registry() -> dict[str, str]:
    """Built-in sink schemes plus those of the entry-point group ``mlsstream.sinks``."""
    return scheme_registry(SINKS, "mlsstream.sinks")


def open_sink(url: str) -> Sink:
    """Open a sink named by ``SCHEME:SPEC`` (``-`` means ``stdout:``).

    Raises
    ------
    ConfigError
        Unknown scheme or bad option.
    AdapterUnavailableError
        The sink's optional dependency is missing.
    """
    if url == "-":
        url = "stdout:"
    scheme, sep, spec = url.partition(":")
    schemes = sink_registry()
    if not sep or scheme not in schemes:
        known = ", ".join(sorted(schemes))
        raise ConfigError(
            f"sink must look like SCHEME:SPEC with SCHEME one of {known}, got {url!r}"
        )
    sink = load_factory(schemes[scheme])(spec)
    with contextlib.suppress(AttributeError):
        sink.url = url  # names the sink in the run's accounting
    return sink


def abort_sinks(sinks: Sequence[object]) -> None:
    """Abort sinks of a run that failed before it started; an error here is not the run's.

    Calls each sink's ``abort()`` when it has one (a file sink deletes its
    temporary file, so an existing output is left untouched), else ``close()``.

    Parameters
    ----------
    sinks : sequence of Sink
        Opened sinks that were never written to.
    """
    for sink in sinks:
        finish = getattr(sink, "abort", None) or getattr(sink, "close", None)
        if finish is not None:
            with contextlib.suppress(Exception):
                finish()


def open_sinks(urls: Sequence[str]) -> list[Sink]:
    """Open several sinks; aborts the ones already open if a later one fails."""
    opened: list[Sink] = []
    try:
        for url in urls:
            opened.append(open_sink(url))
    except BaseException:
        abort_sinks(opened)
        raise
    return opened
