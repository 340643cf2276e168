"""``mlsstream run SOURCE ... [--sink SINK ...]``: smooth live (or replayed) streams into sinks."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any

from mlsstream.commands.options import (
    add_smoother_arguments,
    named,
    positive_int,
    positive_seconds,
    smoother_params,
    smoother_text,
)
from mlsstream.errors import ConfigError
from mlsstream.pipeline import (
    PassThroughSmoother,
    TrackerClashError,
    _close_quietly,
    run,
    status_line,
    stop_after,
    stop_on_signals,
)
from mlsstream.sinks import abort_sinks, open_sinks
from mlsstream.sources import open_source

EPILOG = """\
sources (SCHEME:SPEC; `mlsstream sources` shows which are usable here):
  serial:PORT?protocol=P&baudrate=B   a serial device or pyserial URL (serial:loop://);
                                      protocol csv (t,x,y,z[,id] lines), nmea, polhemus, ...
                                      e.g. serial:/dev/ttyUSB0?protocol=polhemus&baudrate=115200
  can:INTERFACE/CHANNEL?dbc=F&map=F   a python-can bus decoded with a DBC and a signal map
                                      e.g. can:virtual/0?dbc=tracker.dbc&map=map.toml
  replay:PATH?speed=1&loop=1          a recording (.csv, .tum/.txt, .c3d; .mlscap serial capture
                                      with protocol=P; CAN log with map=F&dbc=F) at recorded
                                      pacing; speed=2 twice as fast, speed=0 or max: no pauses
sinks (--sink, repeatable; default stdout:):
  stdout:?format=csv|jsonl            CSV t,x,y,z,id,flags with a header, or JSON lines ("-")
  csv:PATH?flags=1                    a CSV file, written to a temporary file and renamed at
                                      the end (also after SIGTERM/Ctrl-C): complete or absent
  udp://HOST:PORT                     one JSON datagram per sample (default 127.0.0.1:9870):
                                      {"t":..,"x":..,"y":..,"z":..,"id":"0","flags":0}
  osc://HOST:PORT?axes=x,z,y&trackers=ID:SLOT,...
                                      VRChat /tracking/trackers/N/position (default :9000)
  lsl:NAME?rate=HZ&format=float32&unit=meters
                                      Lab Streaming Layer MoCap outlet per tracker
units: seconds and metres. SIGINT/SIGTERM stop cleanly: what was read is smoothed (for at
most 2 s; a longer backlog is counted as unprocessed_at_stop), the fixed-lag tail is flushed,
every sink is closed, and the accounting is printed on stderr (received = emitted +
rejected + dropped). Exit 0, 130 after Ctrl-C, or 1 when a sink could not be finished
(e.g. a csv file that could not be renamed into place: PATH is then left as it was).
"""


def build_smoother(args: argparse.Namespace) -> Any:
    """The smoother the flags ask for: pass-through with ``--raw``, else StreamingSmoother."""
    if args.raw:
        return PassThroughSmoother()
    params = smoother_params(args)
    if params.get("mode") == "offline":
        raise ConfigError(
            f"{named(args, 'mode')} must be causal or fixed-lag for a live run "
            "(offline: use smooth)"
        )
    try:
        from mlsstream.smoother import StreamingSmoother
    except ModuleNotFoundError as err:
        if err.name != "mlsstream.smoother":
            raise
        raise RuntimeError("the streaming smoother is not in this build; use --raw") from None
    try:
        return StreamingSmoother(**params)
    except TypeError as err:
        raise ConfigError(f"smoother option: {err}") from None


class StatusPrinter:
    """Rewrite one status line on a terminal; prints nothing when not enabled."""

    def __init__(self, stream, enabled: bool) -> None:
        self.stream = stream
        self.enabled = enabled
        self.width = 0

    def __call__(self, stats, progress) -> None:
        if not self.enabled:
            return
        line = status_line(stats, progress)
        self.stream.write("\r" + line.ljust(self.width))
        self.stream.flush()
        self.width = len(line)

    def clear(self) -> None:
        if self.enabled and self.width:
            self.stream.write("\r" + " " * self.width + "\r")
            self.stream.flush()


def main(args: argparse.Namespace) -> int:
    """Open everything from its URL, run, print the accounting."""
    smoother = build_smoother(args)
    if args.verbose and not args.raw:
        print(
            f"mlsstream run: smoother (seconds, metres): {smoother_text(smoother.config)}",
            file=sys.stderr,
        )
    sources = []
    try:
        for url in args.source:
            sources.append(open_source(url))
    except BaseException:
        _close_quietly(sources)
        raise
    stop = threading.Event()
    show = {"auto": sys.stderr.isatty(), "always": True, "never": False}[args.status]
    printer = StatusPrinter(sys.stderr, show and not args.quiet)
    # the handlers are set before the sinks open: a SIGTERM while a later sink opened (pylsl
    # takes 0.1 s to load) killed the process and left a csv sink's temporary file behind
    with stop_on_signals(stop) as received:
        try:
            sinks = open_sinks(args.sink or ["stdout:"])
        except BaseException:
            _close_quietly(sources)
            raise
        if stop.is_set():  # stopped before the run began: nothing read, every output as it was
            _close_quietly(sources)
            abort_sinks(sinks)
            if not args.quiet:
                print("mlsstream run: stopped before the run began; nothing was read",
                      file=sys.stderr)
            return 130 if signal.SIGINT in received else 0
        try:
            with stop_after(stop, args.duration):
                stats = run(
                    sources,
                    smoother,
                    sinks,
                    stop=stop,
                    queue_size=args.queue_size,
                    sink_queue_size=args.sink_queue_size,
                    status=printer,
                )
        except TrackerClashError as err:
            printer.clear()
            if err.stats is not None and not args.quiet:  # seen while reading: what was done
                print(err.stats.summary(), file=sys.stderr)
            raise
        except Exception as err:  # a source failed: its accounting, then its error line
            printer.clear()
            done = getattr(err, "run_stats", None)
            if done is not None and not args.quiet:
                print(done.summary(), file=sys.stderr)
            raise
        finally:
            printer.clear()
    if not args.quiet:
        print(stats.summary(), file=sys.stderr)
    failures = stats.close_failures()
    for line in failures:  # even with -q: the exit status alone would not say which sink
        print(f"mlsstream run: failed: {line}", file=sys.stderr)
    if failures:  # a sink's output is missing or incomplete: not a success
        return 1
    return 130 if signal.SIGINT in received else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run`` command."""
    parser = subparsers.add_parser(
        "run",
        help="smooth live or replayed tracker streams into sinks",
        description="Read one or more sources, smooth every tracker with the streaming MLS "
        "smoother and write the result to the sinks.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source", nargs="+", metavar="SOURCE", help="source URL(s), see below")
    parser.add_argument(
        "--sink", action="append", metavar="SINK", help="sink URL, repeatable (default stdout:)"
    )
    parser.add_argument(
        "--raw",
        action="store_true",
        help="no smoothing: pass samples through (smoother flags are ignored)",
    )
    add_smoother_arguments(parser, modes=("causal", "fixed-lag"))
    run_group = parser.add_argument_group("running")
    run_group.add_argument(
        "--queue-size",
        type=positive_int,
        default=8192,
        metavar="N",
        help="input queue capacity in samples; the oldest is dropped when full",
    )
    run_group.add_argument(
        "--sink-queue-size",
        type=positive_int,
        default=8192,
        metavar="N",
        help="per-sink queue capacity; the oldest is dropped when full",
    )
    run_group.add_argument(
        "--duration",
        type=positive_seconds,
        metavar="SECONDS",
        help="stop cleanly after this many seconds (a positive number)",
    )
    run_group.add_argument(
        "--status",
        choices=("auto", "always", "never"),
        default="auto",
        help="live status line on stderr (auto: when it is a terminal)",
    )
    run_group.add_argument(
        "-q", "--quiet", action="store_true", help="no status line and no final accounting"
    )
    parser.set_defaults(func=main)
