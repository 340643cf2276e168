"""MAVLink positions from autopilots and mocap bridges (protocol ``mavlink``).

URL (see :mod:`adapters.serialport`): ``serial:/dev/ttyACM0?protocol=mavlink&baudrate=57600&enu=1``.

Options: ``enu=1`` converts NED to ENU, (east, north, up) = (y, x, -z);
``messages`` = comma-separated subset of ``LOCAL_POSITION_NED,ATT_POS_MOCAP``
(default both); ``max_abs_m`` (default 1e5).

Wire format: MAVLink 1 (``0xFE``, 6-byte header) and MAVLink 2 (``0xFD``, 10-byte
header, optional 13-byte signature) frames with a CRC-16/MCRF4XX over the
frame and the message's CRC_EXTRA (../shared/docs/protocols.md section 2.5).
Decoding and CRC checking are pymavlink's (``MAVLink.decode``, ``all``
dialect: ``common`` plus ArduPilot's, PX4's and the other published dialects,
so that a CRC-valid AHRS or other dialect frame is a frame, counted
``unused_message`` once each).  Framing is ours: pymavlink's own stream parser
consumes a whole claimed frame length after a stray start byte in line noise,
swallowing the good frames behind it (a verified pitfall), whereas this framer
checks the header against the message table and, after any failed candidate,
resumes one byte later.  A message id that no dialect defines cannot be
CRC-checked (its CRC_EXTRA is unknown), so it is not taken as a frame: its bytes
are resynchronised over like line noise, and a run of them between two frames
counts once (``unknown_message``, see :mod:`adapters.framing`).

* LOCAL_POSITION_NED (id 32): time = ``time_boot_ms`` / 1000 s; position x, y, z (m, NED).
* ATT_POS_MOCAP (id 138): time = ``time_usec`` / 1e6 s; position x, y, z (m, NED).
* Tracker id: ``"<system>.<component>:local"`` or ``"<system>.<component>:mocap"``
  (the two messages run on different clocks).
* Reboots: MAVLink has no reboot signal in these messages (``time_boot_ms`` simply
  starts again), so a time that jumps back by more than ``framing.CLOCK_RESTART_S``
  (1 s) and is confirmed by the tracker's next frame is a reboot: that next frame
  starts a new clock segment, re-based onto the host clock, and
  ``stats.clock_restarts`` counts it; the first frame after the reboot is rejected
  (``non_increasing_time``).  After a reconnection the first frame that goes back
  starts a new segment at once.  See :class:`adapters.framing.TimeGate`.

Telemetry logs (``.tlog``, as QGroundControl and MAVProxy write them: each
record an 8-byte big-endian microsecond Unix timestamp, then one raw frame):
:func:`tlog_chunks` turns one into capture chunks, so that
:class:`adapters.serialcapture.CaptureSource` decodes it offline and
:class:`adapters.serialcapture.PtyPlayer` replays it at its original pacing;
:func:`write_tlog` writes one.

Rejections: ``bad_crc``, ``bad_length``, ``bad_flags``, ``unknown_message``,
``bad_frame``, ``unused_message`` (a good frame of another type), ``non_finite``,
``out_of_range``, ``non_increasing_time``, ``garbage``, ``truncated``.

Extra: ``mavlink`` (pymavlink).
"""

from __future__ import annotations

import importlib
import re
import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from adapters.framing import (
    CLOCK_JUMP_S,
    CLOCK_RESTART_S,
    Decoded,
    RecordError,
    RegionCounter,
    TimeGate,
    check_position,
    parse_bool,
    parse_float,
    scan_frames,
)
from adapters.serialcapture import Chunk
from mlsstream.atomic import atomic_path
from mlsstream.errors import AdapterUnavailableError, ConfigError, InputError
from mlsstream.sample import Sample
from mlsstream.sources import check_tracker_name

MESSAGES = ("LOCAL_POSITION_NED", "ATT_POS_MOCAP")
_START = re.compile(b"[\xfd\xfe]")
_SIGNATURE_LEN = 13


def _dialects(name: str = "common"):
    """pymavlink's MAVLink 1 and 2 modules of dialect ``name``."""
    try:
        v1 = importlib.import_module(f"pymavlink.dialects.v10.{name}")
        v2 = importlib.import_module(f"pymavlink.dialects.v20.{name}")
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise AdapterUnavailableError("the MAVLink decoder (pymavlink)", "mavlink") from err
    return v1, v2


class MavlinkEncoder:
    """Encode position messages with pymavlink, one sequence counter per encoder.

    Parameters
    ----------
    system, component : int
        Source system and component ids.
    version : {1, 2}
        MAVLink protocol version of the frames.

    Examples
    --------
    >>> enc = MavlinkEncoder()
    >>> frame = enc.local_position_ned(1000, (1.0, 2.0, -3.0))
    >>> frame[0] == 0xFD, frame[7]
    (True, 32)
    """

    def __init__(self, system: int = 1, component: int = 1, version: int = 2) -> None:
        if version not in (1, 2):
            raise ConfigError(f"version must be 1 or 2, got {version}")
        v1, v2 = _dialects()
        dialect = v2 if version == 2 else v1
        self._mav = dialect.MAVLink(None, srcSystem=system, srcComponent=component)

    def local_position_ned(
        self,
        time_boot_ms: int,
        position_ned_m: tuple[float, float, float],
        velocity_ned_ms: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> bytes:
        """One LOCAL_POSITION_NED frame (time in ms since boot, metres, m/s)."""
        msg = self._mav.local_position_ned_encode(time_boot_ms, *position_ned_m, *velocity_ned_ms)
        return bytes(msg.pack(self._mav))

    def att_pos_mocap(
        self,
        time_usec: int,
        position_ned_m: tuple[float, float, float],
        quaternion: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    ) -> bytes:
        """One ATT_POS_MOCAP frame (time in microseconds, quaternion w, x, y, z, metres)."""
        msg = self._mav.att_pos_mocap_encode(time_usec, list(quaternion), *position_ned_m)
        return bytes(msg.pack(self._mav))

    def heartbeat(self) -> bytes:
        """One HEARTBEAT frame (a message the decoder counts as unused)."""
        msg = self._mav.heartbeat_encode(6, 8, 0, 0, 0)  # GCS, invalid autopilot
        return bytes(msg.pack(self._mav))


def _reason(message: str) -> str:
    text = message.lower()
    if "crc" in text:
        return "bad_crc"
    if "length" in text:
        return "bad_length"
    return "bad_frame"


class MavlinkDecoder:
    """Stateful decoder of a MAVLink byte stream into position samples.

    Parameters
    ----------
    enu : bool
        Convert NED to ENU.
    messages : sequence of str
        Message types that become samples.
    max_abs_m : float
        Largest plausible absolute coordinate in metres.
    tracker : str, optional
        A name for this link: its trackers become ``NAME:<sys>.<comp>:<kind>``, so
        two autopilots of the same system id in one run stay apart.
    """

    OPTIONS = ("enu", "messages", "max_abs_m", "tracker")

    def __init__(
        self,
        enu: bool = False,
        messages: Sequence[str] = MESSAGES,
        max_abs_m: float = 1e5,
        tracker: str | None = None,
    ) -> None:
        unknown = [m for m in messages if m not in MESSAGES]
        if unknown or not messages:
            raise ConfigError(
                f"messages must be drawn from {', '.join(MESSAGES)}, got {list(messages)}"
            )
        _v1, v2 = _dialects("all")
        self._v2 = v2
        self._mav = v2.MAVLink(None)
        self._map = v2.mavlink_map
        self._ids = {
            v2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "local",
            v2.MAVLINK_MSG_ID_ATT_POS_MOCAP: "mocap",
        }
        wanted = {"LOCAL_POSITION_NED": "local", "ATT_POS_MOCAP": "mocap"}
        self._wanted = {wanted[m] for m in messages}
        self.enu = enu
        self.messages = tuple(messages)
        self.max_abs_m = max_abs_m
        self.prefix = "" if tracker is None else check_tracker_name(tracker) + ":"
        self._buf = bytearray()
        self._region = RegionCounter()
        self._times = TimeGate(restart_after=CLOCK_RESTART_S, jump_after=CLOCK_JUMP_S)

    @classmethod
    def from_options(cls, options: Mapping[str, str]) -> MavlinkDecoder:
        """Build from URL query options (strings)."""
        kw: dict = {}
        if "enu" in options:
            kw["enu"] = parse_bool("enu", options["enu"])
        if "messages" in options:
            kw["messages"] = tuple(m.strip().upper() for m in options["messages"].split(","))
        if "max_abs_m" in options:
            kw["max_abs_m"] = parse_float("max_abs_m", options["max_abs_m"], positive=True)
        if "tracker" in options:
            kw["tracker"] = options["tracker"]
        return cls(**kw)

    def setup_commands(self) -> list[bytes]:
        """Autopilots stream by themselves: no set-up."""
        return []

    def _frame_length(self, pos: int, n: int) -> int | str | None:
        """Length of the frame starting at ``pos``, a rejection reason, or None (need bytes)."""
        buf = self._buf
        v2 = buf[pos] == 0xFD
        hlen = 10 if v2 else 6
        if n - pos < hlen:
            return None
        plen = buf[pos + 1]
        if v2:
            flags = buf[pos + 2]
            if flags & ~1:
                return "bad_flags"
            msgid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
        else:
            msgid = buf[pos + 5]
        cls = self._map.get(msgid)
        if cls is None:
            return "unknown_message"
        if plen > cls.unpacker.size or plen == 0:
            return "bad_length"
        return hlen + plen + 2 + (_SIGNATURE_LEN if v2 and buf[pos + 2] & 1 else 0)

    def feed(self, data: bytes, t_read: float, *, final: bool = False) -> Decoded:
        """Consume bytes; return the samples completed and the rejections.

        With ``final`` a candidate that still lacks bytes is given up (counted
        ``truncated``) and the bytes behind it are searched for frames.
        """
        out = Decoded()
        self._buf += data
        scan_frames(
            self._buf,
            self._region,
            _START,
            self._frame_length,
            self._decode,
            lambda msg: self._emit(msg, t_read, out),
            out.rejects,
            final=final,
        )
        return out

    def _decode(self, frame: bytearray):
        """pymavlink's decoding and CRC check of one complete frame."""
        try:
            return self._mav.decode(bytearray(frame))
        except self._v2.MAVError as err:
            raise RecordError(_reason(err.message)) from None

    def _emit(self, msg, t_read: float, out: Decoded) -> None:
        kind = self._ids.get(msg.get_msgId())
        if kind is None or kind not in self._wanted:
            out.rejects.append("unused_message")
            return
        t = msg.time_boot_ms / 1000.0 if kind == "local" else msg.time_usec / 1000000.0
        x, y, z = msg.x, msg.y, msg.z
        position = (y, x, -z) if self.enu else (x, y, z)
        tracker = f"{self.prefix}{msg.get_srcSystem()}.{msg.get_srcComponent()}:{kind}"
        try:
            check_position(position, self.max_abs_m)
            t = self._times.device(tracker, t, t_host=t_read)
        except RecordError as rej:
            out.rejects.append(rej.reason)
            return
        out.samples.append(
            Sample(t, (float(position[0]), float(position[1]), float(position[2])), tracker)
        )

    def flush(self, t_read: float) -> Decoded:
        """End of stream: decode what is complete behind any false start, drop the rest.

        The time gate restarts: the autopilot may have rebooted before the next stream
        (:meth:`adapters.framing.TimeGate.restart`).
        """
        out = self.feed(b"", t_read, final=True)
        out.rejects += self._region.flush(False)
        self._buf.clear()
        self._times.restart()
        return out


_TLOG_STAMP = struct.Struct(">Q")


def write_tlog(path: str | Path, records: Iterable[tuple[float, bytes]]) -> None:
    """Write a ``.tlog`` (atomically): ``(unix_time_s, frame)`` pairs, frames as encoded.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "flight.tlog"
    >>> enc = MavlinkEncoder()
    >>> write_tlog(p, [(1.7e9, enc.local_position_ned(1, (1.0, 0.0, 0.0))),
    ...                (1.7e9 + 0.1, enc.local_position_ned(101, (2.0, 0.0, 0.0)))])
    >>> [(round(c.t, 6), len(c.data)) for c in tlog_chunks(p)]
    [(0.0, 20), (0.1, 20)]
    """
    with atomic_path(path) as temp, open(temp, "wb") as f:
        f.writelines(_TLOG_STAMP.pack(round(t * 1e6)) + frame for t, frame in records)


def tlog_chunks(path: str | Path) -> list[Chunk]:
    """Read a ``.tlog`` into chunks (one frame each, ``t`` = seconds since the first record).

    A record cut short at the end of the file is dropped.  Chunk times never go back (as in
    a capture file, :func:`adapters.serialcapture.read_capture`): a record stamped before
    the previous one (the logger's clock stepped back, a damaged stamp) keeps its frame, at
    the previous record's time.

    Raises
    ------
    InputError
        A record does not start with a MAVLink start byte (not a tlog).
    """
    raw = Path(path).read_bytes()
    chunks: list[Chunk] = []
    off, t0 = 0, None
    while len(raw) - off >= 8 + 3:
        (usec,) = _TLOG_STAMP.unpack_from(raw, off)
        start = off + 8
        magic, plen = raw[start], raw[start + 1]
        if magic == 0xFD:
            flen = 12 + plen + (_SIGNATURE_LEN if raw[start + 2] & 1 else 0)
        elif magic == 0xFE:
            flen = 8 + plen
        else:
            raise InputError(f"no MAVLink frame at byte {start} (not a .tlog)", source=str(path))
        if len(raw) - start < flen:
            break
        t0 = usec if t0 is None else t0
        t = (usec - t0) / 1e6
        if chunks and t < chunks[-1].t:
            t = chunks[-1].t
        chunks.append(Chunk(t, raw[start : start + flen]))
        off = start + flen
    return chunks
