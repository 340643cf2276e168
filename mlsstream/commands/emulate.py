"""``mlsstream emulate RECORDING --as TARGET``: serve a recording as a live serial or CAN device."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from typing import TYPE_CHECKING

from mlsstream.commands.options import non_negative_seconds, positive_int, positive_seconds
from mlsstream.errors import ConfigError, InputError
from mlsstream.pipeline import stop_on_signals
from mlsstream.sample import Flag

if TYPE_CHECKING:  # the adapters are imported when a command runs
    from adapters.emulate import EmulationStats
    from mlsstream.sources import SourceStats

EPILOG = """\
targets:
  serial:csv?units=m&checksum=0&precision=6   CSV lines t,x,y,z[,id] on a pseudo-terminal
  serial:nmea?origin=LAT,LON,H                 NMEA GGA (ENU metres about origin), one tracker
  serial:polhemus?units=in                     Polhemus Liberty binary, trackers -> stations 1..n
  serial:mavlink?message=mocap|local&enu=1     MAVLink 2 ATT_POS_MOCAP / LOCAL_POSITION_NED
  can:slcan?map=MAP.toml&dbc=F.dbc            an SLCAN USB-CAN adapter on a pty (path on stdout)
  can:INTERFACE/CHANNEL?map=MAP.toml&dbc=F.dbc frames from a DBC mapping (as the can: source)
  can:INTERFACE/CHANNEL?raw=int16mm|float32    frames in a raw layout
  can:INTERFACE/CHANNEL  or  can:slcan         a CAN log's frames as recorded (no mapping)
For serial targets the first line on stdout is the device path to read, e.g.
  mlsstream run "serial:/dev/pts/5?protocol=csv&reconnect=0" --sink udp://127.0.0.1:9870
The emulator waits for a reader to open the device, then sends at the recorded pacing
(scaled by --speed) and closes the device at the end, which a reader sees as the device
going away. python-can's virtual bus is in-process only: from the command line use an
interface that both sides can open (socketcan, slcan, udp_multicast, ...).
A CAN log sent to a target without map=/raw= is played frame by frame as recorded
(canplayer); RECORDING?channel=N keeps one channel of a multi-bus log. Decoded with
RECORDING?map=MAP.toml, it is served as samples on any target, like other recordings.
"""


def _speed(text: str) -> float:
    """argparse type of ``--speed``: the replay's rule, stated after the flag's name."""
    from adapters.replay import parse_speed

    try:
        return parse_speed(text)
    except ConfigError:
        raise argparse.ArgumentTypeError(
            f"must be a positive number, or 0 or max for no pauses, got {text!r}"
        ) from None


def main(args: argparse.Namespace) -> int:
    """Serve the recording until it ends, or until SIGINT/SIGTERM."""
    from adapters.replay import RecordingSource

    kind, sep, spec = args.target.partition(":")
    if not sep or kind not in ("serial", "can"):
        raise ConfigError(
            f"--as must be serial:PROTOCOL?... or can:INTERFACE/CHANNEL?..., got {args.target!r}"
        )
    path, options = recording_options(args.recording)
    if not os.path.isfile(path):  # before any question of its format's options
        raise InputError("no such file", source=path)
    fmt = options.pop("format", None)
    is_log = _is_can_log(path, fmt)
    if is_log and kind == "can" and not _mapped(spec):
        return _can_log(path, options, spec, args)
    if is_log and not {"map", "raw"} & options.keys():
        raise ConfigError(
            "a CAN log is decoded into samples with its mapping: give RECORDING as "
            "PATH?map=MAP.toml&dbc=F.dbc (or PATH?raw=int16mm); sent to a CAN target "
            "without map= or raw=, its frames go out as recorded"
        )
    recording = RecordingSource(path, speed=math.inf, loop=args.loop, format=fmt, options=options)
    samples = list(recording)
    everything = len(samples)
    if args.tracker is not None:
        samples = [s for s in samples if s.tracker == args.tracker]
        if not samples:
            raise ConfigError(f"--tracker {args.tracker!r} has no samples in {args.recording}")
    if not any(not (s.flags & Flag.MISSING) for s in samples):  # no device for nothing
        from adapters.emulate import EmulationStats

        stats = EmulationStats(skipped_gaps=len(samples))
        stats.errors.append("nothing to send: the recording has no sample with a position")
        _say(args, account_line(stats, recording.stats))
        return 1
    stop = threading.Event()
    with stop_on_signals(stop) as received:
        if kind == "serial":
            stats = _serial(spec, samples, args, stop)
        else:
            stats = _can(spec, samples, args, stop)
    _say(args, account_line(stats, recording.stats, everything - len(samples)))
    if signal.SIGINT in received:
        return 130
    return 1 if stats.errors else 0


def recording_options(text: str) -> tuple[str, dict[str, str]]:
    """RECORDING as a path, or as ``PATH?NAME=VALUE&...``: the options of its reader, as
    ``replay:`` takes them (``format``, ``tracker``, a CAN log's ``map``, ``dbc``,
    ``raw``, ``channel``, a capture's ``protocol``, CSV columns, ...).  A file whose
    name has a ``?`` is taken whole.

    Examples
    --------
    >>> recording_options("drive.log?map=gnss.toml&channel=2")
    ('drive.log', {'map': 'gnss.toml', 'channel': '2'})
    """
    from urllib.parse import parse_qsl

    from mlsstream.sources import parse_options

    if "?" not in text or os.path.exists(text):
        return text, {}
    path, _, query = text.partition("?")
    names = [key for key, _ in parse_qsl(query, keep_blank_values=True)]
    for key in ("speed", "loop"):
        if key in names:
            raise ConfigError(f"RECORDING option {key!r}: give it as --{key} to emulate")
    _, options = parse_options(text, dict.fromkeys(names, str), what="RECORDING")
    if not path:
        raise ConfigError(f"RECORDING needs a path before '?', got {text!r}")
    return path, options


def _is_can_log(path: str, fmt: str | None) -> bool:
    from adapters.recordings import detect_format

    return detect_format(path, fmt) == "can-log"


def _mapped(spec: str) -> bool:
    """Whether a CAN target names a mapping (its frames are then encoded from samples)."""
    from urllib.parse import parse_qsl

    from adapters.emulate import CAN_MAPPING_OPTIONS

    query = spec.partition("?")[2]
    return any(key in CAN_MAPPING_OPTIONS for key, _ in parse_qsl(query, keep_blank_values=True))


def _can_log(path: str, options: dict[str, str], spec: str, args: argparse.Namespace) -> int:
    """Send a CAN log's frames as they were recorded (no mapping on the target)."""
    from adapters.canbus import open_bus
    from adapters.emulate import (
        looped_frames,
        parse_can_target,
        read_log_frames,
        serve_can_frames,
    )
    from mlsstream.sources import SourceStats

    for key in options:
        if key != "channel":
            raise ConfigError(
                f"RECORDING option {key!r} decodes a CAN log into samples, but the target "
                "names no mapping, so the log's frames are sent as recorded (give the "
                "target map= or raw= to send the decoded samples instead)"
            )
    if args.tracker is not None:
        raise ConfigError(
            "--tracker selects decoded samples; a CAN log sent as recorded has none "
            "(decode it with RECORDING?map=MAP.toml and give the target a map=)"
        )
    interface, channel, _, kwargs = parse_can_target(spec, mapped=False)
    read = SourceStats()
    frames = read_log_frames(path, read, channel=options.get("channel"))
    stop = threading.Event()
    with stop_on_signals(stop) as received:

        def serve(bus) -> EmulationStats:
            sequence = looped_frames(frames, args.loop)
            return serve_can_frames(sequence, bus, speed=args.speed, stop=stop)

        if not channel:
            stats = _slcan_pty(serve, args, stop)
        else:
            bus = open_bus(interface, channel, None, **kwargs)
            try:
                _say(args, f"{path}: {len(frames)} frames as recorded on can {interface}/{channel}")
                stats = serve(bus)
            finally:
                bus.shutdown()
    _say(args, frames_account_line(stats, read, args.loop))
    if signal.SIGINT in received:
        return 130
    return 1 if stats.errors else 0


def frames_account_line(stats: EmulationStats, read: SourceStats, loop: int = 1) -> str:
    """What became of every frame read from a CAN log sent as recorded, in one line.

    Examples
    --------
    >>> from adapters.emulate import EmulationStats
    >>> from mlsstream.sources import SourceStats
    >>> read = SourceStats()
    >>> for reason in (None, None, "malformed_frame", "other_channel"):
    ...     read.accept() if reason is None else read.reject(reason)
    >>> frames_account_line(EmulationStats(records=4, bytes=32), read, loop=2)
    'read 4 frames: sent 4 frames (32 bytes) in 2 passes, rejected 1 (malformed_frame 1), left out 1 of other channels'
    """
    other = read.rejected.get("other_channel", 0)
    bad = {k: v for k, v in read.rejected.items() if k != "other_channel"}
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(bad.items()))
    unsent = read.good * loop - stats.records
    return (
        f"read {read.received} frames: sent {stats.records} frames ({stats.bytes} bytes)"
        + (f" in {loop} passes" if loop > 1 else "")
        + f", rejected {sum(bad.values())}"
        + (f" ({reasons})" if reasons else "")
        + (f", left out {other} of other channels" if other else "")
        + (f", not sent {unsent} (stopped before the end)" if unsent else "")
        + "".join(f"; {e}" for e in stats.errors)
    )


def account_line(stats: EmulationStats, read: SourceStats, other_trackers: int = 0) -> str:
    """What became of every row read from the recording, in one line that adds up.

    Parameters
    ----------
    stats : EmulationStats
        What the emulator sent, skipped (gaps) and dropped (repeated GGA times).
    read : SourceStats
        The recording's reader: every row read (later ``--loop`` passes count
        their samples again, as the replay source does) and the rows it
        rejected, by reason.
    other_trackers : int
        Samples left out by ``--tracker``.

    Returns
    -------
    str
        ``read N rows: sent ..., skipped ... gaps, rejected ... (by reason)``;
        samples not sent because the emulator stopped early (a signal, no
        reader, a failed write) are counted as ``not sent``, the errors follow.

    Examples
    --------
    >>> from adapters.emulate import EmulationStats
    >>> from mlsstream.sources import SourceStats
    >>> read = SourceStats()
    >>> for reason in (None, None, None, "not_a_number"):
    ...     read.accept() if reason is None else read.reject(reason)
    >>> account_line(EmulationStats(samples=2, skipped_gaps=1, records=2, bytes=40), read)
    'read 4 rows: sent 2 samples (2 records, 40 bytes), skipped 1 gaps, rejected 1 (not_a_number 1)'
    """
    rejected = sum(read.rejected.values())
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(read.rejected.items()))
    accounted = stats.samples + stats.skipped_gaps + stats.dropped_times + rejected + other_trackers
    unsent = read.received - accounted  # the samples still to send when the emulator stopped
    return (
        f"read {read.received} rows: "
        f"sent {stats.samples} samples ({stats.records} records, {stats.bytes} bytes), "
        f"skipped {stats.skipped_gaps} gaps, rejected {rejected}"
        + (f" ({reasons})" if reasons else "")
        + (f", left out {other_trackers} of other trackers" if other_trackers else "")
        + (f", dropped {stats.dropped_times} repeating a time" if stats.dropped_times else "")
        + (f", not sent {unsent} (stopped before the end)" if unsent else "")
        + "".join(f"; {e}" for e in stats.errors)
    )


def _say(args: argparse.Namespace, text: str) -> None:
    """A progress message on stderr, unless ``--quiet``."""
    if not args.quiet:
        print(f"mlsstream emulate: {text}", file=sys.stderr, flush=True)


def _serial(spec: str, samples, args: argparse.Namespace, stop: threading.Event):
    from adapters.emulate import (
        PtyDevice,
        distinct_gga_times,
        serial_encoder,
        serve_serial,
        trackers_of,
    )
    from mlsstream.sources import parse_options

    names = ("units", "checksum", "precision", "origin", "message", "enu")
    protocol, options = parse_options(spec, dict.fromkeys(names, str), what="serial emulation")
    if protocol == "mavlink" and options.get("message", "mocap") == "mocap":
        early = min((s.t for s in samples), default=0.0)
        if early < 0.0:  # time_usec is unsigned: struct.error after the device was advertised
            raise ConfigError(
                f"serial:mavlink?message=mocap sends times from 0 (time_usec is unsigned); "
                f"this recording starts at {early:g} s (message=local wraps its 32-bit ms)"
            )
    encode = serial_encoder(protocol, options)
    dropped = 0
    if protocol == "nmea":
        if len(trackers_of(samples)) > 1:
            raise ConfigError("nmea emulation carries one tracker; choose one with --tracker ID")
        total = len(samples)
        samples, dropped = distinct_gga_times(samples)
        if dropped:
            _say(args, f"nmea: dropping {dropped} of {total} samples that would repeat a GGA "
                 "time (10 ms steps: at most 100 fixes per second)")
    device = PtyDevice()
    try:
        print(device.path, flush=True)
        _say(args, f"{args.recording} as serial:{protocol} on {device.path}; waiting for a reader")
        stats = serve_serial(
            samples, device, encode, speed=args.speed, stop=stop, reader_timeout=args.wait
        )
        stats.dropped_times = dropped
        stop.wait(args.linger)
        return stats
    finally:
        device.close()


def _can(spec: str, samples, args: argparse.Namespace, stop: threading.Event):
    from adapters.canbus import open_bus
    from adapters.emulate import parse_can_target, serve_can, trackers_of

    interface, channel, mapping, kwargs = parse_can_target(spec)
    if len(trackers_of(samples)) > 1:
        raise ConfigError("a CAN mapping carries one tracker; choose one with --tracker ID")
    if not channel:
        return _slcan_pty(
            lambda device: serve_can(samples, device, mapping, speed=args.speed, stop=stop),
            args,
            stop,
        )
    bus = open_bus(interface, channel, None, **kwargs)
    try:
        _say(args, f"{args.recording} on can {interface}/{channel}")
        return serve_can(samples, bus, mapping, speed=args.speed, stop=stop)
    finally:
        bus.shutdown()


def _slcan_pty(serve, args: argparse.Namespace, stop: threading.Event):
    """An SLCAN adapter on a pty, its path on stdout; ``serve(device)`` sends once the host
    has opened the channel."""
    from adapters.emulate import EmulationStats, SlcanDevice

    device = SlcanDevice()
    try:
        print(device.path, flush=True)
        _say(
            args,
            f"{args.recording} as an SLCAN adapter on {device.path}; "
            "waiting for a host to open the channel",
        )
        if not device.wait_open(stop, timeout=args.wait):
            stats = EmulationStats()
            stats.errors.append("no host opened the SLCAN channel")
            return stats
        stats = serve(device)
        if not stats.errors and not device.wait_consumed():  # a failed send: the host is gone
            stats.errors.append("the host did not read everything before the end")
        stop.wait(args.linger)
        return stats
    finally:
        device.shutdown()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``emulate`` command."""
    parser = subparsers.add_parser(
        "emulate",
        help="serve a recording as a live serial (pty) or CAN device",
        description="Serve a recording as a live device at its recorded pacing, so an "
        "application can be tested end to end without hardware.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "recording",
        metavar="RECORDING",
        help="a .csv, .tum/.txt, .c3d, .mlscap or CAN log (.log, .asc, .blf, .trc, .mf4) "
        "file, optionally with its reader's options: PATH?map=MAP.toml&channel=2",
    )
    parser.add_argument(
        "--as",
        dest="target",
        required=True,
        metavar="TARGET",
        help="serial:PROTOCOL?... or can:INTERFACE/CHANNEL?... (see below)",
    )
    parser.add_argument(
        "--speed",
        type=_speed,
        default=1.0,
        help="pacing factor (default 1: recorded pacing; 0 or max: no pauses)",
    )
    parser.add_argument(
        "--loop",
        type=positive_int,
        default=1,
        metavar="N",
        help="send the recording N times (times keep increasing)",
    )
    parser.add_argument("--tracker", metavar="ID", help="send only this tracker's samples")
    parser.add_argument(
        "--wait",
        type=positive_seconds,
        metavar="SECONDS",
        help="give up when no reader opens the serial device in this time "
        "(a positive number; default: wait for ever)",
    )
    parser.add_argument(
        "--linger",
        type=non_negative_seconds,
        default=0.0,
        metavar="SECONDS",
        help="keep the device open this long after the last sample (default 0; a reader "
        "with an idle timeout then ends by itself instead of losing the device)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no messages on stderr")
    parser.set_defaults(func=main)
