"""``mlsstream record SOURCE OUT``: capture a source's samples, unsmoothed, into a recording file."""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

from mlsstream.atomic import check_target, commit_temp_new, temp_beside
from mlsstream.commands.options import positive_seconds
from mlsstream.errors import ConfigError
from mlsstream.pipeline import PassThroughSmoother, run, stop_after, stop_on_signals
from mlsstream.sample import Sample
from mlsstream.sinks import CsvFileSink
from mlsstream.sources import Source, open_source


def main(args: argparse.Namespace) -> int:
    """Record until the source ends, ``--duration`` passes, or SIGINT/SIGTERM."""
    from adapters.recordings import RecordingBuffer, detect_format, write_recording

    kind = detect_format(args.out)
    if kind == "can-log":  # its writer needs a signal mapping, which record has no flag for
        raise ConfigError(
            "OUT must end in .csv, .tum, .txt, .c3d or .mlscap (a CAN log needs a signal "
            f"mapping: write_recording(..., map=...)), got {args.out!r}"
        )
    check_target(args.out, "OUT")
    source = open_source(args.source)
    try:
        check_trackers_fit(kind, args.out, source)
    except ConfigError:
        with contextlib.suppress(Exception):
            source.close()
        raise
    buffer = RecordingBuffer(kind, url=str(args.out))  # counts the gaps a .tum or .mlscap leaves out as not sent
    kept = buffer.samples
    sink = CsvFileSink(args.out) if kind == "csv" else buffer
    if kind == "csv":
        sink.url = f"csv:{args.out}"  # names the file in the accounting and in a close error
    stop = threading.Event()
    with stop_after(stop, args.duration), stop_on_signals(stop) as received:
        # a capture must not drop: full queues slow the source instead (a replayed file at
        # speed=0 filled them at once and lost three quarters of its samples), and after a
        # stop everything already read is written
        try:
            stats = run(
                source, PassThroughSmoother(), [sink], stop=stop, lossless=True,
                drain_timeout=math.inf,
            )  # fmt: skip
        except Exception:
            # the source failed (a device lost, a strict=1 rejection) after a clean shutdown:
            # a csv sink is finished, and a format written at the end is written now, so that
            # the capture is not lost with the error (it was: OUT never appeared)
            if kind != "csv":
                save_after_failure(args.out, kept, quiet=args.quiet)
            raise
        # still under the handlers: a second Ctrl-C (the first one stopped the run) made a
        # KeyboardInterrupt here, and the capture was lost with OUT not written
        if kind != "csv":
            try:
                write_recording(args.out, kept)
            except Exception as err:  # whatever failed, the capture is saved before it is reported
                failure = keep_capture(args.out, kept, err)
                # the buffer took every sample, but OUT does not hold them: say so in the summary
                stats.sinks[0].name = f"{args.out} (NOT WRITTEN, see below)"
                if not args.quiet:
                    print(stats.summary(), file=sys.stderr)
                raise failure from err
    if not args.quiet:
        print(stats.summary(), file=sys.stderr)
    failures = stats.close_failures()
    for line in failures:  # even with -q: the exit status alone would not say why
        print(f"mlsstream record: failed: {line}", file=sys.stderr)
    if failures:  # the csv recording was not written
        return 1
    return 130 if signal.SIGINT in received else 0


def save_after_failure(out: str, kept: Sequence[Sample], *, quiet: bool = False) -> None:
    """Write ``kept`` to ``out`` after the source failed; say on stderr where the samples are.

    The source's error is the run's: a failure to write ``out`` here saves the
    capture as CSV beside it (:func:`keep_capture`) and is reported in one line,
    not raised.

    Parameters
    ----------
    out : str
        The OUT argument (a format written at the end: .tum, .c3d, .mlscap).
    kept : sequence of Sample
        Everything captured before the failure.
    quiet : bool
        Leave out the line saying that ``out`` was written (a failure is always said).
    """
    from adapters.recordings import write_recording

    try:
        write_recording(out, kept)
    except Exception as err:  # noqa: BLE001 - reported; the source's error is raised after
        print(f"mlsstream record: {keep_capture(out, kept, err)}", file=sys.stderr)
        return
    if not quiet:
        print(f"mlsstream record: the {len(kept)} samples captured before the source failed "
              f"are in {out}", file=sys.stderr)


def check_trackers_fit(kind: str, out: str, source: Source) -> None:
    """Refuse, before anything is read, a source whose declared trackers ``OUT`` cannot hold.

    Parameters
    ----------
    kind : str
        The recording format of ``out`` (:func:`adapters.recordings.detect_format`).
    out : str
        The OUT argument, for the message.
    source : Source
        The opened source; only its optional ``tracker_ids`` is looked at (a live
        device that does not know its ids is found out at the end, see
        :func:`keep_capture`).

    Raises
    ------
    ConfigError
        ``out`` is a TUM file (one trajectory) and the source declares several trackers.
    """
    declared = getattr(source, "tracker_ids", None)
    if kind != "tum" or not isinstance(declared, frozenset | set) or len(declared) <= 1:
        return
    raise ConfigError(
        f"OUT {out!r}: TUM files hold one tracker, SOURCE gives {len(declared)}: "
        f"{sorted(declared)}; record to .csv or .c3d"
    )


def keep_capture(out: str, kept: Sequence[Sample], err: Exception) -> Exception:
    """Save ``kept`` as CSV beside ``out`` (which could not be written); the error to raise.

    Parameters
    ----------
    out : str
        The recording that failed.
    kept : sequence of Sample
        Everything captured.
    err : Exception
        Why writing ``out`` failed.

    Returns
    -------
    Exception
        One line saying what failed and where the samples are: a ConfigError
        (exit 2) when the samples do not fit the format, else a RuntimeError (exit 1).
    """
    reason = f"{out} not written: {err}"
    try:
        saved = save_csv_beside(Path(out), kept)
    except (OSError, ValueError) as save_err:  # a ConfigError (a tracker id) said nothing of out
        return RuntimeError(f"{reason}; saving the {len(kept)} captured samples failed too: "
                            f"{save_err}")
    text = f"{reason}; the {len(kept)} captured samples are saved in {saved}"
    return ConfigError(text) if isinstance(err, ValueError) else RuntimeError(text)


def save_csv_beside(out: Path, samples: Sequence[Sample]) -> Path:
    """Write ``samples`` as a project CSV (ids and flags) at the first free name beside ``out``.

    The names tried are ``OUT.csv``, ``OUT.1.csv``, ``OUT.2.csv``, ...; an
    existing file is never replaced, and the file appears complete or not at all.

    Returns
    -------
    Path
        The file written.
    """
    from adapters.recordings import write_csv

    temp = temp_beside(out.with_name(out.name + ".csv"))
    try:
        write_csv(temp, samples, with_id=True, with_flags=True)
        for candidate in _names_beside(out):
            with contextlib.suppress(FileExistsError):
                commit_temp_new(temp, candidate)
                return candidate
        raise AssertionError("unreachable: the names never run out")  # pragma: no cover
    finally:
        temp.unlink(missing_ok=True)


def _names_beside(out: Path) -> Iterator[Path]:
    """``OUT.csv``, then ``OUT.1.csv``, ``OUT.2.csv``, ..."""
    yield out.with_name(out.name + ".csv")
    for k in itertools.count(1):
        yield out.with_name(f"{out.name}.{k}.csv")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``record`` command."""
    parser = subparsers.add_parser(
        "record",
        help="capture a source, unsmoothed, into a recording (.csv, .tum, .c3d, .mlscap)",
        description="Capture the samples of a source (any `mlsstream run` SOURCE URL) into a "
        "recording file, unsmoothed. CSV is written as it arrives (temporary file, renamed "
        "at the end); TUM, C3D and .mlscap files are written at the end. A source that declares "
        "more trackers than OUT holds (TUM: one) is refused before anything is read; if "
        "OUT still cannot be written at the end (several trackers, times off a C3D frame "
        "grid), the capture is saved as CSV beside it (OUT.csv, or OUT.1.csv, ... if taken).",
    )
    parser.add_argument("source", metavar="SOURCE", help="source URL, e.g. serial:/dev/ttyACM0")
    parser.add_argument(
        "out", metavar="OUT", help="recording file: .csv, .tum/.txt, .c3d or .mlscap"
    )
    parser.add_argument(
        "--duration",
        type=positive_seconds,
        metavar="SECONDS",
        help="stop cleanly after this many seconds (a positive number)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no accounting on stderr")
    parser.set_defaults(func=main)
