"""CAN signal mapping: DBC loading, the x/y/z mapping config, raw layouts, the sample assembler.

Pure decoding, no bus and no clock: frames (``can.Message``) in, :class:`~mlsstream.sample.Sample`
out.  :mod:`adapters.canbus` puts a bus or a log reader in front of it.

Mapping file (TOML)
-------------------
A ``[can.map]`` table (or ``[map]``, or the top level of the file) names, per axis, a DBC
message (by name, or by frame id when names repeat) and a signal::

    dbc = "tracker.dbc"                 # optional; relative to this file; ?dbc= overrides
    [can.map]
    x = { message = "TRK_POS_XY", signal = "PosX" }
    y = { message = "TRK_POS_XY", signal = "PosY", scale = -1.0 }  # per-axis scale (see Units)
    z = { message = 785, signal = "PosZ" }                         # frame id also works
    # an extended-id message by id: the DBC notation 0x80000000 | id (e.g. 2147484433 for
    # extended 0x311), or the plain id when no standard message has the same number
    counter = { message = "TRK_POS_Z", signal = "Counter" }        # or a list, one per message
    # scale_to_m = 0.001   # metres per DBC unit, every axis; see Units (default: the DBC unit)
    window = 0.05         # s; pairing window for split samples without a counter in every part
    tracker = "0"
    max_abs_m = 1e5       # m; samples with a larger coordinate are rejected as out_of_range
    # optional:
    # timestamp = { message = "TRK_POS_FD", signal = "TimeUs", scale = 1e-6 }  # device time, s
    # valid = { message = "gnss_pos", signal = "PositionValid" }  # frames with 0 are rejected
    # x = { message = "TRK_POS_MUX", signal = "PosX", mux = 0 }  # multiplexer value (optional
    #                                 # when the DBC gives the signal exactly one)

Geodetic sources use ``lat``, ``lon`` and optionally ``alt`` instead of ``x``, ``y``, ``z``
(physical values in degrees and metres after ``scale``), plus an optional fixed
``origin = [lat_deg, lon_deg, height_m]``; they are converted to local east-north-up metres
about the first fix by :class:`adapters.geodesy.LocalENU`.  A fix with ``|lat| > 90`` or
``|lon| > 180`` (such as the "not available" raw value 0x7FFFFFFF at 1e-7 deg) is rejected
as ``out_of_range`` and never becomes the origin.

Units
-----
A length axis (``x``, ``y``, ``z``, ``alt``) is converted to metres by the metres per unit of
its DBC signal: ``axis value = physical DBC value * scale * scale_to_m``, where

* the signal's unit is ``m``, ``cm``, ``mm``, ``in`` or ``ft`` (case-insensitive; the table of
  :data:`adapters.framing.UNITS_TO_M` plus ``ft``): ``scale`` and ``scale_to_m`` may be left
  out and the unit gives the factor (``mm`` -> 0.001).  When either is given, their product
  must equal that factor with either sign (``scale = -0.001`` flips a ``mm`` axis); any other
  product is a :class:`~mlsstream.errors.ConfigError` naming the key, the signal and its unit;
* the signal has no unit: ``scale`` and ``scale_to_m`` (both default 1) give the factor, so
  the values are taken as metres unless told otherwise;
* the unit is anything else (``um``, ``counts``...): ``scale`` or ``scale_to_m`` must be given
  (metres per DBC unit), else ConfigError.

``lat`` and ``lon`` are degrees times ``scale``; their unit is not checked.

The device ``timestamp`` is converted to seconds the same way, by its signal's unit: ``s``,
``ms``, ``us`` (or ``µs``) and ``ns`` give the factor, and a given ``scale`` must agree with it;
without a unit ``scale`` (default 1) is seconds per DBC unit; any other unit needs ``scale``.
An unsigned integer timestamp wraps (a 32-bit microsecond counter every 4295 s): a time that
falls back by about the counter's period, as the frames' own times (the bus's receive times,
or a log's recorded ones) since the last timestamp say, is unwrapped; one that falls back
otherwise is a restarted device clock, re-based as the serial adapters do
(:class:`adapters.framing.TimeGate`; one sample lost).

Assembly
--------
Each mapped (message, multiplexer value) is a *part*.  A sample is emitted once every part has
arrived: matched by counter value when every part carries a counter, otherwise within
``window`` seconds of the first part.  Matched by counter, the frames of several samples may
interleave (the next sample's XY frame before this one's Z frame, as CAN arbitration sends
them), up to :data:`MAX_OPEN` samples at once; a sample still missing a part when a newer
sample's frame of that part's id arrives has lost it (a node sends one id in order).  A
sample that never completes is counted ``incomplete``.
Its time is the device ``timestamp`` signal when mapped, else the timestamp of its first frame.
A complete sample is then rejected as ``out_of_range`` (a coordinate beyond ``max_abs_m``
metres, as in the serial adapters, or a latitude/longitude beyond +-90/+-180 degrees),
``non_finite`` (a NaN or infinite time) or ``non_increasing_time``.

Raw layouts (no DBC), see :func:`raw_mapping`
---------------------------------------------
``int16mm``  classic frame, 8 bytes little-endian: int16 x, y, z in mm, uint8 counter, uint8
             reserved (send 0).  Range +-32.767 m at 1 mm.
``float32``  CAN FD frame, 12 bytes little-endian: float32 x, y, z in metres.

Requires the ``can`` extra (python-can, cantools; pymap3d for geodetic mappings).
"""

from __future__ import annotations

import logging
import math
import re
import struct
import tomllib
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from adapters.framing import (
    CLOCK_JUMP_S,
    CLOCK_RESTART_S,
    UNITS_TO_M,
    RecordError,
    TimeGate,
    check_position,
)
from mlsstream.errors import AdapterUnavailableError, ConfigError, InputError
from mlsstream.sample import Sample
from mlsstream.sources import SourceStats

try:
    import can
    import cantools
    from cantools.database.can import Database, Message
except ImportError as _err:  # pragma: no cover - depends on the environment
    raise AdapterUnavailableError("the CAN adapter", "can") from _err

log = logging.getLogger(__name__)

CARTESIAN_AXES = ("x", "y", "z")
GEODETIC_AXES = ("lat", "lon", "alt")

#: Default largest plausible coordinate in metres (the ``max_abs_m`` of the serial adapters).
MAX_ABS_M = 1e5

#: Most samples of a counted mapping assembled at once, their frames interleaved (fewer
#: with a counter of fewer than 16 values: half of them); beyond it the oldest is incomplete.
MAX_OPEN = 8

#: Raw layout names accepted by :func:`raw_mapping`, with their default frame ids.
RAW_LAYOUTS = {"int16mm": 0x310, "float32": 0x313}

#: Metres per DBC signal unit (lower case): the units the serial adapters know, plus feet.
LENGTH_UNITS: dict[str, float] = {**UNITS_TO_M, "ft": 0.3048}

_MAP_KEYS = {
    "dbc", "x", "y", "z", "lat", "lon", "alt", "counter", "scale_to_m", "window", "tracker",
    "timestamp", "valid", "origin", "max_abs_m",
}  # fmt: skip
_REF_KEYS = {"message", "signal", "scale", "mux"}


# --------------------------------------------------------------------------- DBC loading


def _drop_orphan_value_lines(text: str) -> tuple[str, int]:
    """Remove ``VAL_`` and ``SIG_VALTYPE_`` lines that name an undefined (frame id, signal)."""
    defined: set[tuple[int, str]] = set()
    frame_id: int | None = None
    for line in text.splitlines():
        words = line.split()
        if len(words) >= 2 and words[0] == "BO_":
            frame_id = int(words[1]) if words[1].isdigit() else None
        elif len(words) >= 2 and words[0] == "SG_" and frame_id is not None:
            defined.add((frame_id, words[1]))
    kept, dropped = [], 0
    for line in text.splitlines(keepends=True):
        m = re.match(r"\s*(VAL_|SIG_VALTYPE_)\s+(\d+)\s+(\w+)", line)
        if m and (int(m.group(2)), m.group(3)) not in defined:
            dropped += 1
            continue
        kept.append(line)
    return "".join(kept), dropped


def _dbc_text(raw: bytes) -> str:
    """A DBC file's text: UTF-8 when it is valid UTF-8, else cp1252 (what Vector's tools
    write), a byte that cp1252 leaves undefined (as in a GBK comment) replaced."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("cp1252", errors="replace")


def load_dbc(path: str | Path) -> Database:
    """Load a DBC (or any cantools format) leniently, without editing the file.

    A ``.dbc`` file is read as UTF-8 when it is valid UTF-8, else as cp1252, so that a
    ``µs`` unit reads as ``µs`` in either encoding and a comment in another encoding never
    stops the load.

    cantools 45 refuses DBC files whose ``VAL_`` or ``SIG_VALTYPE_`` lines name a signal that
    is not defined (cantools/cantools#661), even with ``strict=False``; such lines are dropped
    from the in-memory text and the number dropped is logged.

    Raises
    ------
    InputError
        The file is missing or cannot be parsed.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("DBC file not found", source=str(path))
    if path.suffix.lower() != ".dbc":
        try:
            return cantools.database.load_file(str(path), strict=False)
        except Exception as err:  # cantools raises many types for unparsable files
            raise InputError(f"cannot load CAN database: {err}", source=str(path)) from err
    text = _dbc_text(path.read_bytes())
    db = Database(strict=False)
    try:
        db.add_dbc_string(text)
        return db
    except Exception as err:  # textparser.ParseError (not a ValueError) for a syntax error
        if not (isinstance(err, ValueError) and "unused" in str(err)):
            raise InputError(f"cannot parse DBC: {err}", source=str(path)) from err
    cleaned, dropped = _drop_orphan_value_lines(text)
    log.warning("%s: ignored %d VAL_/SIG_VALTYPE_ lines naming undefined signals", path, dropped)
    db = Database(strict=False)
    try:
        db.add_dbc_string(cleaned)
    except Exception as err:
        raise InputError(f"cannot parse DBC: {err}", source=str(path)) from err
    return db


# --------------------------------------------------------------------------- mapping


@dataclass(frozen=True, slots=True)
class AxisSignal:
    """One coordinate: ``value = physical DBC value * scale`` (metres, or degrees for lat/lon);
    ``scale`` includes the DBC unit's conversion (see the module docstring, Units)."""

    axis: str
    signal: str
    scale: float


@dataclass(frozen=True, slots=True)
class Part:
    """A frame kind that carries some axes: one message, or one multiplexer value of it."""

    frame_id: int
    message: str
    mux: int | None
    mux_signal: str | None
    axes: tuple[AxisSignal, ...]
    extended: bool = False
    counter: str | None = None
    counter_modulo: int = 256
    valid: tuple[str, ...] = ()
    timestamp: str | None = None
    timestamp_scale: float = 1.0
    #: Seconds after which the timestamp signal wraps (an unsigned integer counter), 0: never.
    timestamp_period: float = 0.0


@dataclass(frozen=True)
class CanMapping:
    """A validated mapping from CAN frames to positions; build with :func:`load_mapping`.

    Attributes
    ----------
    db : cantools Database
        The messages the parts refer to.
    parts : tuple of Part
        Every (message, multiplexer value) that carries a coordinate.
    geodetic : bool
        Axes are ``lat``/``lon``/``alt`` (degrees, degrees, metres), converted to ENU.
    window : float
        Seconds within which the parts of a sample without a counter must arrive.
    max_abs_m : float
        Largest plausible coordinate in metres (altitude for geodetic mappings); samples
        beyond it are rejected as ``out_of_range``.
    """

    db: Database
    parts: tuple[Part, ...]
    geodetic: bool = False
    origin: tuple[float, float, float] | None = None
    window: float = 0.05
    tracker: str = "0"
    description: str = ""
    max_abs_m: float = MAX_ABS_M

    @property
    def frame_ids(self) -> frozenset[int]:
        """The arbitration ids that carry mapped signals (standard and extended alike)."""
        return frozenset(p.frame_id for p in self.parts)

    @property
    def frame_keys(self) -> frozenset[tuple[int, bool]]:
        """The (arbitration id, is extended) pairs that carry mapped signals."""
        return frozenset((p.frame_id, p.extended) for p in self.parts)

    @property
    def counted(self) -> bool:
        """True when every part carries a counter, so parts are matched by counter value."""
        return all(p.counter is not None for p in self.parts)

    def message(self, frame_id: int, extended: bool | None = None) -> Message:
        """The DBC message of a mapped frame id.

        Parameters
        ----------
        frame_id : int
            Arbitration id, without the DBC's extended flag.
        extended : bool, optional
            Extended (29-bit) id; by default, the message of the mapped part with this id
            (ids above 0x7FF are always extended).
        """
        if extended is None:
            extended = any(p.extended for p in self.parts if p.frame_id == frame_id)
        return self.db.get_message_by_frame_id(frame_id, force_extended_id=extended)

    def can_filters(self) -> list[dict[str, Any]]:
        """python-can receive filters that pass only the mapped ids."""
        filters = []
        for frame_id, extended in sorted(self.frame_keys):
            mask = 0x1FFFFFFF if extended else 0x7FF
            filters.append({"can_id": frame_id, "can_mask": mask, "extended": extended})
        return filters


def _find_message(db: Database, ref: object, where: str) -> Message:
    if isinstance(ref, bool) or not isinstance(ref, int | str):
        raise ConfigError(f"{where}.message must be a message name or frame id, got {ref!r}")
    if isinstance(ref, str) and re.fullmatch(r"0[xX][0-9a-fA-F]+|\d+", ref):
        ref = int(ref, 0)
    if isinstance(ref, int):
        return _find_message_by_id(db, ref, where)
    same = [m for m in db.messages if m.name == ref]
    if not same:
        raise ConfigError(f"{where}.message: no message named {ref!r} in the DBC")
    if len(same) > 1:
        ids = ", ".join(_id_text(m) for m in same)
        raise ConfigError(
            f"{where}.message: {ref!r} names several messages (frame ids {ids}); "
            "give the frame id instead"
        )
    return same[0]


_EXTENDED_FLAG = 0x80000000  # the DBC marks an extended id by setting bit 31 of BO_'s id


def _id_text(message: Message) -> str:
    """A message's id as the DBC writes it: ``785``, or ``2147484433`` for extended 0x311."""
    if message.is_extended_frame:
        return str(message.frame_id | _EXTENDED_FLAG)
    return str(message.frame_id)


def _find_message_by_id(db: Database, ref: int, where: str) -> Message:
    """The message of a frame id: ``ref`` with bit 31 set (DBC notation) is extended only;
    a plain id matches a standard or an extended message, and must not match both."""
    extended_only = bool(ref & _EXTENDED_FLAG)
    frame_id = ref & ~_EXTENDED_FLAG
    if not 0 <= frame_id <= 0x1FFFFFFF:
        raise ConfigError(f"{where}.message: {ref} is not a CAN frame id (0..0x1FFFFFFF)")
    same = [
        m
        for m in db.messages
        if m.frame_id == frame_id and (m.is_extended_frame or not extended_only)
    ]
    if not same:
        kind = "extended frame id" if extended_only else "frame id"
        raise ConfigError(
            f"{where}.message: no message with {kind} {frame_id} (0x{frame_id:X}) in the DBC"
        )
    if len(same) > 1:
        names = ", ".join(f"{m.name!r} ({_id_text(m)})" for m in same)
        raise ConfigError(
            f"{where}.message: frame id {ref} names a standard and an extended message "
            f"({names}); give the DBC id (0x80000000 | id for the extended one) or the name"
        )
    return same[0]


def _ref(db: Database, table: object, where: str) -> tuple[Message, Any, dict[str, Any]]:
    """Resolve ``{message, signal, ...}`` to the message and the signal object."""
    if not isinstance(table, Mapping):
        raise ConfigError(
            f"{where} must be a table like {{ message = ..., signal = ... }}, got {table!r}"
        )
    unknown = set(table) - _REF_KEYS
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_REF_KEYS)}"
        )
    if "message" not in table or "signal" not in table:
        raise ConfigError(f"{where} needs both 'message' and 'signal'")
    message = _find_message(db, table["message"], where)
    name = table["signal"]
    signal = next((s for s in message.signals if s.name == name), None)
    if signal is None:
        raise ConfigError(
            f"{where}.signal: signal {name!r} not found in message "
            f"{message.name!r} (frame id {_id_text(message)}) of the DBC"
        )
    return message, signal, dict(table)


def _number(value: object, where: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{where} must be positive, got {value!r}")
    return float(value)


def _metres_per_unit(
    signal: Any, scale: float | None, scale_to_m: float | None, where: str
) -> float:
    """The factor from a length signal's physical value to metres (the Units rule above).

    ``scale`` and ``scale_to_m`` are None when the mapping leaves them out.
    """
    unit = (signal.unit or "").strip()
    keys = ((f"{where}.scale", scale), ("can.map.scale_to_m", scale_to_m))
    given = [key for key, value in keys if value is not None]
    factor = (1.0 if scale is None else scale) * (1.0 if scale_to_m is None else scale_to_m)
    per_unit = LENGTH_UNITS.get(unit.lower())
    if per_unit is not None:
        if given and not math.isclose(abs(factor), per_unit, rel_tol=1e-9):
            raise ConfigError(
                f"{' * '.join(given)} = {factor:g} m per unit contradicts the DBC unit "
                f"{unit!r} of signal {signal.name!r} ({per_unit:g} m); leave it out to use "
                f"the DBC unit, or make it +-{per_unit:g}"
            )
        return math.copysign(per_unit, factor)
    if unit and not given:
        raise ConfigError(
            f"{where}: signal {signal.name!r} has the DBC unit {unit!r}, not a length unit "
            f"({', '.join(LENGTH_UNITS)}); set can.map.scale_to_m or {where}.scale to its "
            "metres per unit (1.0 if the values are metres)"
        )
    return factor


#: Seconds per DBC time unit (lower case).
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}


def _seconds_per_unit(signal: Any, scale: float | None, where: str) -> float:
    """The factor from the timestamp signal's physical value to seconds (module docs, Units)."""
    unit = (signal.unit or "").strip()
    per_unit = TIME_UNITS.get(unit.lower())
    if per_unit is not None:
        if scale is not None and not math.isclose(scale, per_unit, rel_tol=1e-9):
            raise ConfigError(
                f"{where}.scale = {scale:g} s per unit contradicts the DBC unit {unit!r} of "
                f"signal {signal.name!r} ({per_unit:g} s); leave it out to use the DBC unit"
            )
        return per_unit
    if unit and scale is None:
        raise ConfigError(
            f"{where}: signal {signal.name!r} has the DBC unit {unit!r}, not a time unit "
            f"({', '.join(TIME_UNITS)}); set {where}.scale to its seconds per unit"
        )
    return 1.0 if scale is None else scale


def _ref_list(value: object) -> list[object]:
    return list(value) if isinstance(value, list) else [value]


def mapping_from_dict(cfg: Mapping[str, Any], db: Database, *, description: str = "") -> CanMapping:
    """Validate a mapping table (see the module docstring) against a database.

    Raises
    ------
    ConfigError
        A key is unknown, a message or signal is missing from the DBC (the message names it),
        a multiplexer value does not select the signal, a number breaks its rule, or a
        length axis's scale contradicts its DBC unit (or is missing for an unknown unit).
    """
    unknown = set(cfg) - _MAP_KEYS
    if unknown:
        raise ConfigError(
            f"can.map: unknown key(s) {sorted(unknown)}; allowed: {sorted(_MAP_KEYS)}"
        )
    geodetic = "lat" in cfg or "lon" in cfg
    names = GEODETIC_AXES if geodetic else CARTESIAN_AXES
    other = CARTESIAN_AXES if geodetic else GEODETIC_AXES
    mixed = [a for a in other if a in cfg]
    if mixed:
        raise ConfigError(f"can.map: use either x/y/z or lat/lon/alt, not both (got {mixed})")
    required = ("lat", "lon") if geodetic else CARTESIAN_AXES
    missing = [a for a in required if a not in cfg]
    if missing:
        raise ConfigError(f"can.map: missing axis {missing[0]!r} (need {', '.join(required)})")
    scale_to_m = None
    if "scale_to_m" in cfg:
        scale_to_m = _number(cfg["scale_to_m"], "can.map.scale_to_m", positive=True)

    parts: dict[tuple[int, bool, int | None], dict[str, Any]] = {}
    for axis in names:
        if axis not in cfg:
            continue
        where = f"can.map.{axis}"
        message, signal, table = _ref(db, cfg[axis], where)
        scale = _number(table["scale"], f"{where}.scale") if "scale" in table else None
        if scale == 0:
            raise ConfigError(f"{where}.scale must be non-zero, got 0")
        if axis in ("lat", "lon"):
            scale = 1.0 if scale is None else scale
        else:
            scale = _metres_per_unit(signal, scale, scale_to_m, where)
        mux = table.get("mux")
        mux_signal = None
        if signal.multiplexer_ids:
            mux_signal = signal.multiplexer_signal
            if mux is None:
                if len(signal.multiplexer_ids) != 1:
                    raise ConfigError(
                        f"{where}.mux: signal {signal.name!r} is multiplexed by "
                        f"values {signal.multiplexer_ids}; choose one"
                    )
                mux = signal.multiplexer_ids[0]
            if (
                isinstance(mux, bool)
                or not isinstance(mux, int)
                or mux not in signal.multiplexer_ids
            ):
                raise ConfigError(
                    f"{where}.mux must be one of {signal.multiplexer_ids} for "
                    f"signal {signal.name!r}, got {mux!r}"
                )
        elif mux is not None:
            raise ConfigError(f"{where}.mux: signal {signal.name!r} is not multiplexed")
        part = parts.setdefault(
            (message.frame_id, bool(message.is_extended_frame), mux),
            {
                "message": message,
                "mux": mux,
                "mux_signal": mux_signal,
                "axes": [],
                "valid": [],
                "counter": None,
                "timestamp": None,
                "timestamp_scale": 1.0,
            },
        )
        part["axes"].append(AxisSignal(axis, signal.name, scale))
    for fid, extended, mux in parts:
        muxed = [p for (f, e, m), p in parts.items() if (f, e) == (fid, extended) and m is not None]
        if mux is None and muxed:  # every frame would feed the plain part, none the others
            plain = parts[(fid, extended, None)]
            raise ConfigError(
                f"can.map: message {plain['message'].name!r} has axes "
                f"{', '.join(a.axis for a in plain['axes'])} on plain signals and "
                f"{', '.join(a.axis for q in muxed for a in q['axes'])} behind its multiplexer; "
                "a frame feeds one part of a sample, so map all of its axes behind the "
                "multiplexer or none"
            )

    def parts_of(message: Message, signal: Any, where: str) -> list[dict[str, Any]]:
        hits = [
            p
            for (fid, extended, mux), p in parts.items()
            if (fid, extended) == (message.frame_id, bool(message.is_extended_frame))
            and (not signal.multiplexer_ids or mux in signal.multiplexer_ids)
        ]
        if not hits:
            raise ConfigError(f"{where}: message {message.name!r} carries no mapped axis")
        return hits

    for i, table in enumerate(_ref_list(cfg.get("counter", []))):
        where = "can.map.counter" + (f"[{i}]" if isinstance(cfg.get("counter"), list) else "")
        message, signal, _ = _ref(db, table, where)
        if signal.is_float or signal.scale != 1 or signal.offset != 0:
            raise ConfigError(
                f"{where}: counter {signal.name!r} must be an unscaled integer signal"
            )
        for p in parts_of(message, signal, where):
            p["counter"], p["counter_modulo"] = signal.name, 2**signal.length
    for i, table in enumerate(_ref_list(cfg.get("valid", []))):
        where = "can.map.valid" + (f"[{i}]" if isinstance(cfg.get("valid"), list) else "")
        message, signal, _ = _ref(db, table, where)
        for p in parts_of(message, signal, where):
            p["valid"].append(signal.name)
    if "timestamp" in cfg:
        message, signal, table = _ref(db, cfg["timestamp"], "can.map.timestamp")
        given = table.get("scale")
        if given is not None:
            given = _number(given, "can.map.timestamp.scale", positive=True)
        ts_scale = _seconds_per_unit(signal, given, "can.map.timestamp")
        wraps = not signal.is_float and not signal.is_signed
        period = 2.0**signal.length * abs(signal.scale) * ts_scale if wraps else 0.0
        for p in parts_of(message, signal, "can.map.timestamp"):
            p["timestamp"], p["timestamp_scale"] = signal.name, ts_scale
            p["timestamp_period"] = period

    origin = cfg.get("origin")
    if origin is not None:
        if not geodetic:
            raise ConfigError("can.map.origin applies only to lat/lon/alt mappings")
        if not isinstance(origin, list) or len(origin) != 3:
            raise ConfigError(
                f"can.map.origin must be [lat_deg, lon_deg, height_m], got {origin!r}"
            )
        origin = tuple(_number(v, "can.map.origin") for v in origin)
        if abs(origin[0]) > 90 or abs(origin[1]) > 180:
            raise ConfigError(
                f"can.map.origin needs |lat| <= 90 and |lon| <= 180 degrees, got {list(origin)}"
            )
    window = _number(cfg.get("window", 0.05), "can.map.window", positive=True)
    max_abs_m = _number(cfg.get("max_abs_m", MAX_ABS_M), "can.map.max_abs_m", positive=True)
    tracker = str(cfg.get("tracker", "0"))
    built = tuple(
        Part(
            frame_id=p["message"].frame_id,
            extended=bool(p["message"].is_extended_frame),
            message=p["message"].name,
            mux=p["mux"],
            mux_signal=p["mux_signal"],
            axes=tuple(p["axes"]),
            counter=p["counter"],
            counter_modulo=p.get("counter_modulo", 256),
            valid=tuple(p["valid"]),
            timestamp=p["timestamp"],
            timestamp_scale=p["timestamp_scale"],
            timestamp_period=p.get("timestamp_period", 0.0),
        )
        for p in parts.values()
    )
    return CanMapping(
        db=db,
        parts=built,
        geodetic=geodetic,
        origin=origin,
        window=window,
        tracker=tracker,
        description=description,
        max_abs_m=max_abs_m,
    )


def load_mapping(map_path: str | Path, dbc_path: str | Path | None = None) -> CanMapping:
    """Load a TOML mapping file and its DBC, validating everything once.

    Parameters
    ----------
    map_path : path
        TOML file with a ``[can.map]`` table (see the module docstring).
    dbc_path : path, optional
        DBC file; defaults to the mapping's ``dbc`` key, relative to the TOML file.

    Raises
    ------
    ConfigError
        No DBC given, or the mapping breaks a rule (names the key and signal).
    InputError
        A file is missing or unparsable.
    """
    map_path = Path(map_path)
    if not map_path.is_file():
        raise InputError("mapping file not found", source=str(map_path))
    try:
        doc = tomllib.loads(map_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:  # TOML is UTF-8 by definition
        raise InputError(f"not UTF-8 text, as TOML must be: {err}", source=str(map_path)) from err
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"invalid TOML: {err}", source=str(map_path)) from err
    can_table = doc.get("can") if isinstance(doc.get("can"), dict) else {}
    cfg = can_table.get("map", doc.get("map", doc))
    if not isinstance(cfg, dict):
        raise ConfigError(f"{map_path}: can.map must be a table, got {cfg!r}")
    cfg = dict(cfg)
    # the DBC may be named in the map table, in [can], or at the top level
    dbc_key = cfg.pop("dbc", None) or can_table.get("dbc") or doc.get("dbc")
    if dbc_path is None:
        if dbc_key is None:
            raise ConfigError(f'{map_path}: no DBC given (set dbc = "file.dbc" or ?dbc=PATH)')
        dbc_path = map_path.parent / str(dbc_key)
    return mapping_from_dict(cfg, load_dbc(dbc_path), description=f"{map_path} + {dbc_path}")


def raw_mapping(layout: str, frame_id: int | None = None, *, tracker: str = "0") -> CanMapping:
    """A mapping for a fixed raw layout without DBC (see the module docstring).

    Parameters
    ----------
    layout : {"int16mm", "float32"}
        Frame layout.
    frame_id : int, optional
        Arbitration id; default 0x310 (int16mm) or 0x313 (float32).  Ids above 0x7FF are
        extended.

    Examples
    --------
    >>> m = raw_mapping("int16mm")
    >>> hex(m.parts[0].frame_id), m.parts[0].counter
    ('0x310', 'Counter')
    """
    if layout not in RAW_LAYOUTS:
        raise ConfigError(f"raw must be one of {', '.join(RAW_LAYOUTS)}, got {layout!r}")
    fid = RAW_LAYOUTS[layout] if frame_id is None else int(frame_id)
    if not 0 <= fid <= 0x1FFFFFFF:
        raise ConfigError(f"id must be a CAN id in 0..0x1FFFFFFF, got {fid}")
    extended = fid > 0x7FF
    dbc_id = fid | 0x80000000 if extended else fid
    if layout == "int16mm":
        body = (
            f"BO_ {dbc_id} RAW_INT16MM: 8 Vector__XXX\n"
            + "".join(
                f' SG_ {a} : {16 * i}|16@1- (0.001,0) [-32.768|32.767] "m" Vector__XXX\n'
                for i, a in enumerate("XYZ")
            )
            + ' SG_ Counter : 48|8@1+ (1,0) [0|255] "" Vector__XXX\n'
            + ' SG_ Reserved : 56|8@1+ (1,0) [0|255] "" Vector__XXX\n'
        )
        cfg = {a.lower(): {"message": fid, "signal": a} for a in "XYZ"}
        cfg["counter"] = {"message": fid, "signal": "Counter"}
    else:
        fmt = 15 if extended else 14
        body = (
            f"BO_ {dbc_id} RAW_FLOAT32: 12 Vector__XXX\n"
            + "".join(
                f' SG_ {a} : {32 * i}|32@1- (1,0) [0|0] "m" Vector__XXX\n'
                for i, a in enumerate("XYZ")
            )
            + 'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","r","r","r","r",'
            '"r","r","r","r","r","r","r","r","StandardCAN_FD","ExtendedCAN_FD";\n'
            + 'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";\n'
            + f'BA_ "VFrameFormat" BO_ {dbc_id} {fmt};\n'
            + "".join(f"SIG_VALTYPE_ {dbc_id} {a} : 1;\n" for a in "XYZ")
        )
        cfg = {a.lower(): {"message": fid, "signal": a} for a in "XYZ"}
    db = Database(strict=False)
    db.add_dbc_string(f'VERSION ""\nNS_ :\nBS_:\nBU_:\n{body}')
    cfg["tracker"] = tracker
    return mapping_from_dict(cfg, db, description=f"raw {layout} id 0x{fid:X}")


# --------------------------------------------------------------------------- assembler


@dataclass
class SampleCounts:
    """What happened to assembled samples (frames are counted separately, in a :class:`SourceStats`).

    A sample is *assembled* once a frame starts it; it then ends emitted, or rejected under one
    of :attr:`REASONS`, so ``received == emitted + sum(rejected.values())`` at all times (a
    sample still waiting for its parts is in neither).  Without a counter in every part, the
    pieces of one device sample that were not paired in time are separate incomplete samples.

    Attributes
    ----------
    emitted : int
        Samples returned.
    incomplete : int
        Samples abandoned because a part never arrived (a newer sample's frame of that
        part's id arrived, a newer sample completed, more than :data:`MAX_OPEN` samples
        waited, the window expired, a part repeated before completion without a counter,
        or the stream ended).
    non_increasing_time : int
        Complete samples dropped because their time did not increase.
    non_finite : int
        Complete samples dropped because their time (device timestamp signal, or frame
        time) is NaN or infinite; they leave the ordering check untouched.
    out_of_range : int
        Complete samples dropped because a coordinate is beyond ``max_abs_m`` metres, or a
        latitude/longitude beyond +-90/+-180 degrees; they leave the ordering check and
        the ENU origin untouched.
    counter_gaps, lost : int
        Not part of the identity above: times the counter skipped values that no assembled
        sample carried, and the number of such values, i.e. device samples never assembled
        at all (their frames lost, or rejected and counted as frames).  Incomplete samples
        without a counter value are taken to fill a gap before it counts as lost.
    """

    #: The reasons a sample is rejected, each an attribute.
    REASONS: ClassVar[tuple[str, ...]] = (
        "incomplete", "non_increasing_time", "non_finite", "out_of_range",
    )  # fmt: skip

    emitted: int = 0
    incomplete: int = 0
    counter_gaps: int = 0
    lost: int = 0
    non_increasing_time: int = 0
    non_finite: int = 0
    out_of_range: int = 0

    @property
    def rejected(self) -> Counter[str]:
        """Rejected samples by reason (reasons with a zero count left out)."""
        return Counter({r: getattr(self, r) for r in self.REASONS if getattr(self, r)})

    @property
    def received(self) -> int:
        """Samples assembled: ``emitted + sum(rejected.values())``."""
        return self.emitted + sum(getattr(self, r) for r in self.REASONS)

    def reject(self, reason: str) -> None:
        """Count one rejected sample under ``reason``, one of :attr:`REASONS`."""
        if reason not in self.REASONS:
            raise ValueError(f"unknown sample rejection reason {reason!r}")
        setattr(self, reason, getattr(self, reason) + 1)


@dataclass
class _Pending:
    t: float
    counter: int | None
    counter_modulo: int = 256
    values: dict[str, float] = field(default_factory=dict)
    parts: set[int] = field(default_factory=set)
    device_t: float | None = None


class SampleAssembler:
    """Turn CAN frames into samples according to a :class:`CanMapping` (pure; no I/O).

    ``frames`` counts every frame fed: accepted when it contributed a part, otherwise rejected
    under one of ``error_frame``, ``remote_frame``, ``unknown_id``, ``truncated`` (shorter than
    the DBC length), ``wrong_dlc`` (longer), ``decode_error``, ``unmapped_mux``,
    ``non_finite``, ``invalid`` (a mapped validity signal is 0) or ``counter_repeat``.
    ``samples`` (:class:`SampleCounts`) counts the outcome of assembled samples, and
    :attr:`stats` combines both the way a source reports its records.

    Examples
    --------
    >>> m = raw_mapping("int16mm")
    >>> a = SampleAssembler(m)
    >>> frame = encode_sample(m, Sample(1.0, (0.1, -0.2, 1.5)), counter=7)[0]
    >>> a.feed(frame).position
    (0.1, -0.2, 1.5)
    """

    def __init__(self, mapping: CanMapping) -> None:
        self.mapping = mapping
        self.frames = SourceStats()
        self.samples = SampleCounts()
        self._by_id: dict[tuple[int, bool], tuple[Message, list[tuple[int, Part]]]] = {}
        for i, part in enumerate(mapping.parts):
            key = (part.frame_id, part.extended)
            msg = mapping.message(*key)
            self._by_id.setdefault(key, (msg, []))[1].append((i, part))
        self._counted = mapping.counted
        self._n_parts = len(mapping.parts)
        # samples being assembled, oldest first, by counter value (None: window pairing)
        self._open: dict[int | None, _Pending] = {}
        #: per part, the parts carried by the same frame id (itself included)
        self._same_id = [
            {j for j, q in enumerate(mapping.parts) if (q.frame_id, q.extended) == key}
            for key in ((p.frame_id, p.extended) for p in mapping.parts)
        ]
        self._max_open = (
            max(1, min(MAX_OPEN, min(p.counter_modulo for p in mapping.parts) // 2))
            if self._counted
            else 1
        )
        self._last_counter: int | None = None
        self._uncounted = 0  # samples without a counter value since the last one with
        # a device clock may restart (the device rebooted): re-based as the serial adapters'
        timed = any(part.timestamp is not None for part in mapping.parts)
        self._times = TimeGate(
            restart_after=CLOCK_RESTART_S if timed else None,
            jump_after=CLOCK_JUMP_S if timed else None,
        )
        self._clock_last: tuple[float, float] | None = None  # device time, its frame's time
        self._enu = None
        if mapping.geodetic:
            from adapters.geodesy import LocalENU

            self._enu = LocalENU(mapping.origin)

    @property
    def stats(self) -> SourceStats:
        """A snapshot of the records in the sense of :class:`mlsstream.sources.SourceStats`.

        A record is an assembled sample or a frame rejected before it joined one:
        ``good`` is the samples emitted, ``rejected`` the frame rejections plus the sample
        rejections by reason (``incomplete``, ``non_increasing_time``, ...), so ``received ==
        good + sum(rejected.values())`` and ``good`` equals the samples returned.  Frames
        accepted into a sample are not records of their own (see :attr:`frames`).
        """
        rejected = Counter(dict(self.frames.rejected))  # dict(): one atomic copy
        rejected.update(self.samples.rejected)
        good = self.samples.emitted
        return SourceStats(
            received=good + sum(rejected.values()),
            good=good,
            rejected=rejected,
            reconnects=self.frames.reconnects,
        )

    def feed(self, msg: can.Message, t: float | None = None) -> Sample | None:
        """Account for one frame; return a sample when it completes one.

        Parameters
        ----------
        msg : can.Message
            The frame.
        t : float, optional
            Receive time in seconds; defaults to ``msg.timestamp``.
        """
        if msg.is_error_frame:
            self.frames.reject("error_frame")
            return None
        if msg.is_remote_frame:
            self.frames.reject("remote_frame")
            return None
        entry = self._by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if entry is None:
            self.frames.reject("unknown_id")
            return None
        message, parts = entry
        n = len(msg.data)
        if n != message.length:
            self.frames.reject("truncated" if n < message.length else "wrong_dlc")
            return None
        try:
            values = message.decode(bytes(msg.data), decode_choices=False)
        except (cantools.database.DecodeError, ValueError, KeyError):
            self.frames.reject("decode_error")
            return None
        index, part = self._select(parts, values)
        if part is None:
            self.frames.reject("unmapped_mux")
            return None
        for name in part.valid:
            if not values.get(name):
                self.frames.reject("invalid")
                return None
        coords = {}
        for ax in part.axes:
            v = values[ax.signal] * ax.scale
            if not math.isfinite(v):
                self.frames.reject("non_finite")
                return None
            coords[ax.axis] = v
        t = msg.timestamp if t is None else t
        counter = int(values[part.counter]) if part.counter is not None else None
        return self._add(index, part, coords, counter, t, values)

    @staticmethod
    def _select(parts: list[tuple[int, Part]], values: dict[str, Any]) -> tuple[int, Part | None]:
        for index, part in parts:
            if part.mux is None or values.get(part.mux_signal) == part.mux:
                return index, part
        return -1, None

    def _add(
        self,
        index: int,
        part: Part,
        coords: dict[str, float],
        counter: int | None,
        t: float,
        values: dict[str, Any],
    ) -> Sample | None:
        if counter is not None and counter == self._last_counter:
            self.frames.reject("counter_repeat")
            return None
        key = counter if self._counted else None
        pend = self._join(index, key, t)
        if pend is None:
            self.frames.reject("counter_repeat")
            return None
        self.frames.accept()
        pend.parts.add(index)
        pend.values.update(coords)
        if counter is not None:
            pend.counter, pend.counter_modulo = counter, part.counter_modulo
        if part.timestamp is not None:
            pend.device_t = self._unwrapped(part, float(values[part.timestamp]), t)
        if len(pend.parts) < self._n_parts:
            return None
        # a sample opened before this one or older cannot complete after it (per-id order;
        # opened before but not older: the device's counter restarted)
        before = list(self._open).index(key)
        for i, other in enumerate(list(self._open)):
            if other != key and (i < before or self._older(other, key, part)):
                self._abandon(other)
        del self._open[key]
        return self._emit(pend)

    @staticmethod
    def _older(counter: int | None, than: int | None, part: Part) -> bool:
        """Whether ``counter`` is up to half the counter's range before ``than``."""
        if counter is None or than is None:
            return False
        return 0 < (than - counter) % part.counter_modulo < part.counter_modulo / 2

    def _join(self, index: int, key: int | None, t: float) -> _Pending | None:
        """The sample being assembled that part ``index`` joins (opened when new), or None
        when that sample has the part already.  ``key`` is the counter value (counted
        mappings) or None (pairing in ``window``)."""
        opened = self._open
        if key is None:
            pend = opened.get(None)
            if pend is not None and (t - pend.t > self.mapping.window or index in pend.parts):
                self._abandon(None)
            return opened.setdefault(None, _Pending(t=t, counter=None))
        pend = opened.get(key)
        if pend is not None and index in pend.parts:
            return None
        # One node sends the frames of one id in order: an older sample still missing a
        # part of this frame's id when a newer sample's frame of that id arrives has lost it.
        same_id, part = self._same_id[index], self.mapping.parts[index]
        for other in [
            k for k, p in opened.items() if self._older(k, key, part) and not same_id <= p.parts
        ]:
            self._abandon(other)
        if pend is None:
            if len(opened) >= self._max_open:
                self._abandon(next(iter(opened)))  # the oldest
            pend = opened[key] = _Pending(t=t, counter=key)
        return pend

    def _unwrapped(self, part: Part, value: float, t_frame: float) -> float:
        """The device time in seconds, with the wraps of its counter added: as many periods
        as bring it to the last device time plus the frame time since, when they do to
        within 1 % and 0.1 s (without frame times, to within half a period)."""
        seconds = value * part.timestamp_scale
        period, last = part.timestamp_period, self._clock_last
        if period > 0.0 and last is not None and math.isfinite(seconds):
            elapsed = t_frame - last[1] if math.isfinite(t_frame - last[1]) else 0.0
            expected = last[0] + max(0.0, elapsed)
            wraps = max(0, round((expected - seconds) / period))
            if wraps and (
                elapsed <= 0.0 or abs(seconds + wraps * period - expected) <= 0.01 * elapsed + 0.1
            ):
                seconds += wraps * period
        if math.isfinite(seconds):
            self._clock_last = (seconds, t_frame)
        return seconds

    def _emit(self, pend: _Pending) -> Sample | None:
        t = pend.t if pend.device_t is None else pend.device_t
        self._sequence(pend)
        v = pend.values
        try:
            self._check_range(v)
            t = self._times.device(self.mapping.tracker, t, t_host=pend.t)
        except RecordError as rej:  # out_of_range, non_finite or non_increasing_time
            self.samples.reject(rej.reason)
            return None
        if self._enu is not None:
            position = self._enu.to_enu(v["lat"], v["lon"], v.get("alt", 0.0))
        else:
            position = (v["x"], v["y"], v["z"])
        self.samples.emitted += 1
        return Sample(t, position, tracker=self.mapping.tracker)

    def _check_range(self, v: dict[str, float]) -> None:
        """Raise ``RecordError("out_of_range")`` for an implausible sample (before the ENU
        conversion, so that a bad fix never becomes the origin)."""
        limit = self.mapping.max_abs_m
        if self._enu is None:
            check_position((v["x"], v["y"], v["z"]), limit)
            return
        lat, lon, alt = v["lat"], v["lon"], v.get("alt", 0.0)
        if abs(lat) > 90.0 or abs(lon) > 180.0 or abs(alt) > limit:
            raise RecordError("out_of_range", f"lat {lat}, lon {lon}, alt {alt}")

    def _sequence(self, pend: _Pending) -> None:
        """Follow the counter through every assembled sample (emitted or not), so that only
        values no sample carried count as lost."""
        if pend.counter is None:
            self._uncounted += 1
            return
        if self._last_counter is not None:
            gap = (pend.counter - self._last_counter) % pend.counter_modulo
            missing = gap - 1 - self._uncounted
            if missing > 0:
                self.samples.counter_gaps += 1
                self.samples.lost += missing
        self._last_counter = pend.counter
        self._uncounted = 0

    def _abandon(self, key: int | None) -> None:
        pend = self._open.pop(key)
        self.samples.reject("incomplete")
        self._sequence(pend)

    def flush(self) -> None:
        """End of stream: count every sample still being assembled as incomplete."""
        for key in list(self._open):
            self._abandon(key)

    def feed_all(self, frames: Iterable[can.Message]) -> list[Sample]:
        """Feed many frames and flush; return the samples (convenience for tests and logs)."""
        out = [s for s in map(self.feed, frames) if s is not None]
        self.flush()
        return out


# --------------------------------------------------------------------------- encoder


def _default(signal: Any) -> float:
    lo, hi = signal.minimum, signal.maximum
    if lo is not None and lo > 0:
        return lo
    if hi is not None and hi < 0:
        return hi
    return 0


def encode_sample(
    mapping: CanMapping,
    sample: Sample,
    counter: int = 0,
    *,
    origin: tuple[float, float, float] | None = None,
) -> list[can.Message]:
    """Encode one sample as the frames a device with this mapping would send.

    Parameters
    ----------
    mapping : CanMapping
        The layout (DBC mapping or :func:`raw_mapping`).
    sample : Sample
        Position in metres (ENU metres about ``origin`` for geodetic mappings); ``sample.t``
        becomes the frames' timestamp (and the device timestamp signal, if mapped).
    counter : int
        Sample counter, written modulo the counter signal's range into every part with one.
    origin : (lat_deg, lon_deg, height_m), optional
        Geodetic mappings only: the ENU origin; defaults to the mapping's ``origin``.

    Returns
    -------
    list of can.Message
        One frame per part, in mapping order.  Unmapped signals are sent as 0 (or the
        nearest limit of their range), validity signals as 1.
    """
    coords: dict[str, float]
    if mapping.geodetic:
        origin = origin or mapping.origin
        if origin is None:
            raise ConfigError("encode_sample needs origin=(lat, lon, h) for a geodetic mapping")
        import pymap3d

        lat, lon, h = pymap3d.enu2geodetic(*sample.position, *origin)
        coords = {"lat": float(lat), "lon": float(lon), "alt": float(h)}
    else:
        coords = dict(zip(CARTESIAN_AXES, sample.position, strict=True))
    frames = []
    for part in mapping.parts:
        message = mapping.message(part.frame_id, part.extended)
        data: dict[str, float] = {}
        for sig in message.signals:
            if sig.multiplexer_ids and part.mux not in sig.multiplexer_ids:
                continue
            data[sig.name] = _default(sig)
        if part.mux_signal is not None:
            data[part.mux_signal] = part.mux
        for ax in part.axes:
            data[ax.signal] = coords[ax.axis] / ax.scale
        for name in part.valid:
            data[name] = 1
        if part.counter is not None:
            data[part.counter] = counter % part.counter_modulo
        if part.timestamp is not None:
            data[part.timestamp] = sample.t / part.timestamp_scale
        try:
            payload = message.encode(data, strict=False)
        except (OverflowError, cantools.database.EncodeError, struct.error) as err:
            raise ValueError(
                f"sample at t={sample.t} does not fit message {message.name!r}: {err}"
            ) from err
        frames.append(
            can.Message(
                timestamp=sample.t,
                arbitration_id=part.frame_id,
                is_extended_id=bool(message.is_extended_frame),
                is_fd=bool(message.is_fd),
                bitrate_switch=bool(message.is_fd),
                data=payload,
            )
        )
    return frames
