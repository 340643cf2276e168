"""``mlsstream record SOURCE OUT``: capture a source's samples, unsmoothed, into a recording file."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from pathlib import Path

from mlsstream.commands.options import positive_seconds
from mlsstream.errors import ConfigError
from mlsstream.pipeline import PassThroughSmoother, run, stop_after, stop_on_signals
from mlsstream.sample import Sample
from mlsstream.sinks import CallbackSink, CsvFileSink
from mlsstream.sources import Source, open_source


def main(args: argparse.Namespace) -> int:
    """Record until the source ends, ``--duration`` passes, or SIGINT/SIGTERM."""
    from adapters.recordings import detect_format, write_recording

    kind = detect_format(args.out)
    if not Path(args.out).parent.is_dir():
        raise ConfigError(f"OUT folder {str(Path(args.out).parent)!r} does not exist")
    source = open_source(args.source)
    try:
        check_trackers_fit(kind, args.out, source)
    except ConfigError:
        with contextlib.suppress(Exception):
            source.close()
        raise
    kept: list[Sample] = []
    sink = CsvFileSink(args.out) if kind == "csv" else CallbackSink(kept.append)
    stop = threading.Event()
    with stop_after(stop, args.duration), stop_on_signals(stop) as received:
        stats = run(source, PassThroughSmoother(), [sink], stop=stop)
    if kind != "csv":
        write_recording(args.out, kept)
    if not args.quiet:
        print(stats.summary(), file=sys.stderr)
    return 130 if signal.SIGINT in received else 0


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
        device that does not know its ids is found out at the end).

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


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``record`` command."""
    parser = subparsers.add_parser(
        "record",
        help="capture a source, unsmoothed, into a recording (.csv, .tum, .c3d)",
        description="Capture the samples of a source (any `mlsstream run` SOURCE URL) into a "
        "recording file, unsmoothed. CSV is written as it arrives (temporary file, renamed "
        "at the end); TUM and C3D files are written at the end. A source that declares "
        "more trackers than OUT holds (TUM: one) is refused before anything is read.",
    )
    parser.add_argument("source", metavar="SOURCE", help="source URL, e.g. serial:/dev/ttyACM0")
    parser.add_argument("out", metavar="OUT", help="recording file: .csv, .tum/.txt or .c3d")
    parser.add_argument(
        "--duration",
        type=positive_seconds,
        metavar="SECONDS",
        help="stop cleanly after this many seconds (a positive number)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no accounting on stderr")
    parser.set_defaults(func=main)
