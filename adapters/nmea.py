"""NMEA 0183 GGA fixes from GNSS/RTK receivers, as local east-north-up metres (protocol ``nmea``).

URL (see :mod:`adapters.serialport`): ``serial:/dev/ttyUSB0?protocol=nmea&baudrate=9600&quality=4,5``.

Wire format: ``$<talker>GGA,hhmmss.ss,ddmm.mmmm,N|S,dddmm.mmmm,E|W,q,nn,hdop,alt,M,sep,M,age,sta*HH\\r\\n``
from any talker (GP, GN, GL, GA, GB, ...).  Sentences are framed on ``$`` ...
``\\n``, so binary frames interleaved with NMEA (u-blox UBX) are skipped and the
reader resynchronises on the next ``$``.  Other sentence types are counted as
``unused_sentence``.

* The checksum is enforced (pynmea2, ``check=True``): ``bad_checksum``, ``missing_checksum``.
* Fix-quality gate: quality 0 or an empty position is ``no_fix``; with
  ``quality=...`` only the listed qualities pass (others: ``quality_excluded``).
* Height: ellipsoidal (WGS-84) = altitude + geoid separation, in metres.  GGA defines
  both unit fields as ``M``; a height in any other unit (``F``) is refused as
  ``bad_units`` rather than guessed at.  A stream that switches between sentences
  with and without a separation is refused (``inconsistent_geoid_separation``),
  since the two heights differ by tens of metres.
* Position: east, north, up in metres about the first good fix (or ``origin=lat,lon,h``),
  through :class:`adapters.geodesy.LocalENU` (pymap3d).
* Time: the sentence's UTC time of day in seconds, unwrapped across midnight
  (the first day is day 0): a fix is put on the day that brings it nearest the last fix's
  time plus the host time since, so hours without a fix (a night indoors) keep the days.

Other rejections: ``line_too_long``, ``truncated`` (a ``$`` inside a sentence),
``not_ascii``, ``bad_field`` (a field that is not a number, hemisphere or time as
required), ``non_finite``, ``out_of_range``, ``no_time``, ``no_altitude``, ``bad_units``,
``non_increasing_time``, ``garbage`` (bytes outside sentences).

Extra: ``nmea`` (pynmea2, pymap3d).
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Mapping
from dataclasses import dataclass

from adapters.framing import Decoded, RecordError, TimeGate, parse_float, parse_int
from mlsstream.errors import AdapterUnavailableError, ConfigError
from mlsstream.sample import Sample
from mlsstream.sources import check_tracker_name

try:
    import pynmea2
except ImportError:  # pragma: no cover - depends on the environment
    pynmea2 = None

#: Longest accepted sentence.  The standard says 82 characters, but high-precision
#: receivers (Trimble, u-blox HPG) send about 90.
MAX_SENTENCE = 128
_WHITESPACE = b" \t\r\n\x00"


def _require_pynmea2() -> None:
    if pynmea2 is None:
        raise AdapterUnavailableError("the NMEA decoder (pynmea2)", "nmea")


@dataclass(frozen=True, slots=True)
class GgaFix:
    """One decoded GGA fix.

    Attributes
    ----------
    time_of_day : float
        UTC seconds since midnight.
    lat_deg, lon_deg : float
        WGS-84 latitude and longitude in signed decimal degrees.
    altitude_m : float
        Altitude above mean sea level, metres.
    geoid_sep_m : float or None
        Geoid separation (ellipsoid minus geoid), metres; None when the field is empty.
    quality : int
        Fix quality (1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, ...).
    talker : str
        Talker id (``GP``, ``GN``, ...).
    """

    time_of_day: float
    lat_deg: float
    lon_deg: float
    altitude_m: float
    geoid_sep_m: float | None
    quality: int
    talker: str

    @property
    def height_m(self) -> float:
        """Ellipsoidal height in metres (altitude + geoid separation, when present)."""
        return self.altitude_m + (self.geoid_sep_m or 0.0)


def _dm_to_deg(value: str, direction: str, deg_digits: int, negative: str) -> float:
    if len(value) < deg_digits + 2 or not value[:deg_digits].isdigit():
        raise RecordError("bad_field", f"coordinate {value!r}")
    try:
        minutes = float(value[deg_digits:])
    except ValueError:
        raise RecordError("bad_field", f"coordinate {value!r}") from None
    if not math.isfinite(minutes):
        raise RecordError("non_finite", f"coordinate {value!r}")
    if not 0.0 <= minutes < 60.0:
        raise RecordError("out_of_range", f"minutes in {value!r}")
    deg = int(value[:deg_digits]) + minutes / 60.0
    return -deg if direction == negative else deg


def parse_gga(sentence: str) -> GgaFix:
    """Decode one GGA sentence (checksum enforced) into a :class:`GgaFix`.

    Parameters
    ----------
    sentence : str
        ``$..GGA,...*HH``, without the line terminator.

    Raises
    ------
    RecordError
        ``bad_checksum``, ``missing_checksum``, ``unused_sentence``, ``no_fix``,
        ``bad_field``, ``non_finite``, ``out_of_range``, ``no_time``, ``no_altitude``,
        ``bad_units``.

    Examples
    --------
    >>> fix = parse_gga("$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,"
    ...                 "278.161,M,-31.442,M,6.6,0133*6A")
    >>> round(fix.lat_deg, 7), round(fix.lon_deg, 7), round(fix.height_m, 3), fix.quality
    (41.5749659, -93.7505719, 246.719, 2)
    """
    _require_pynmea2()
    if len(sentence) < 7 or sentence[3:6] != "GGA":
        raise RecordError("unused_sentence", sentence[:6])
    try:
        msg = pynmea2.parse(sentence, check=True)
    except pynmea2.ChecksumError as err:
        missing = "missing" in str(err)
        raise RecordError("missing_checksum" if missing else "bad_checksum") from None
    except (pynmea2.ParseError, ValueError, TypeError):
        raise RecordError("bad_field", sentence) from None
    if not isinstance(msg, pynmea2.GGA):
        raise RecordError("unused_sentence", sentence[:6])
    # pynmea2's typed fields give None when empty and the text as received when unconvertible
    quality = msg.gps_qual
    if quality is not None and (not isinstance(quality, int) or quality < 0):
        raise RecordError("bad_field", f"quality {quality!r}")
    if not quality or not msg.lat or not msg.lon:
        raise RecordError("no_fix")
    if msg.lat_dir not in ("N", "S") or msg.lon_dir not in ("E", "W"):
        raise RecordError("bad_field", "hemisphere")
    lat = _dm_to_deg(msg.lat, msg.lat_dir, 2, "S")
    lon = _dm_to_deg(msg.lon, msg.lon_dir, 3, "W")
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        raise RecordError("out_of_range", f"lat {lat}, lon {lon}")
    try:
        stamp = msg.timestamp
        altitude = msg.altitude
        sep = float(msg.geo_sep) if msg.geo_sep else None
    except (ValueError, TypeError, AttributeError):
        raise RecordError("bad_field", sentence) from None
    if stamp is None:
        raise RecordError("no_time")
    if not isinstance(stamp, datetime.time):
        raise RecordError("bad_field", f"time {stamp!r}")
    if altitude is None:
        raise RecordError("no_altitude")
    if not isinstance(altitude, float):
        raise RecordError("bad_field", f"altitude {altitude!r}")
    # GGA fixes both unit fields to M; another letter is a non-conforming receiver or a
    # corrupted field, so it is refused rather than guessed (feet? survey feet?)
    if msg.altitude_units != "M":
        raise RecordError("bad_units", f"altitude unit {msg.altitude_units!r}, not M")
    if sep is not None and msg.geo_sep_units != "M":
        raise RecordError("bad_units", f"separation unit {msg.geo_sep_units!r}, not M")
    if not math.isfinite(altitude) or (sep is not None and not math.isfinite(sep)):
        raise RecordError("non_finite", "altitude or separation")
    if not -2000.0 <= altitude <= 1e5 or (sep is not None and abs(sep) > 200.0):
        raise RecordError("out_of_range", f"altitude {altitude}, separation {sep}")
    tod = stamp.hour * 3600 + stamp.minute * 60 + stamp.second + stamp.microsecond * 1e-6
    return GgaFix(tod, lat, lon, altitude, sep, quality, msg.talker)


def _dm_text(value_deg: float, deg_digits: int, decimals: int) -> str:
    scale = 10**decimals
    total = round(abs(value_deg) * 60.0 * scale)  # integer units of minutes / scale
    deg, rem = divmod(total, 60 * scale)
    minutes = rem / scale
    return f"{deg:0{deg_digits}d}{minutes:0{3 + decimals}.{decimals}f}"


def format_gga(
    time_of_day: float,
    lat_deg: float,
    lon_deg: float,
    altitude_m: float,
    *,
    geoid_sep_m: float | None = 0.0,
    quality: int = 1,
    satellites: int = 10,
    hdop: float = 0.9,
    talker: str = "GP",
    decimals: int = 8,
) -> bytes:
    """Encode one GGA sentence, checksum and ``\\r\\n`` included.

    Parameters
    ----------
    time_of_day : float
        UTC seconds since midnight (taken modulo one day; two decimals are sent).
    lat_deg, lon_deg : float
        Signed decimal degrees.
    altitude_m : float
        Altitude above mean sea level, metres (three decimals).
    geoid_sep_m : float or None
        Geoid separation in metres; None leaves the field empty.
    quality, satellites, hdop, talker
        The remaining GGA fields.
    decimals : int
        Decimals of the minutes (8 gives about 0.02 mm).

    Examples
    --------
    >>> format_gga(48499.6, 41.574965909833, -93.750571901333, 278.161, geoid_sep_m=-31.442,
    ...            quality=2, talker="GN")
    b'$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,278.161,M,-31.442,M,,*45\\r\\n'
    """
    _require_pynmea2()
    centis = round(time_of_day * 100) % 8_640_000
    h, rem = divmod(centis, 360_000)
    m, rem = divmod(rem, 6000)
    fields = [
        f"{h:02d}{m:02d}{rem / 100:05.2f}",
        _dm_text(lat_deg, 2, decimals),
        "S" if lat_deg < 0 else "N",
        _dm_text(lon_deg, 3, decimals),
        "W" if lon_deg < 0 else "E",
        str(quality),
        f"{satellites:02d}",
        f"{hdop:.1f}",
        f"{altitude_m:.3f}",
        "M",
        "" if geoid_sep_m is None else f"{geoid_sep_m:.3f}",
        "M",
        "",
        "",
    ]
    return (str(pynmea2.GGA(talker, "GGA", fields)) + "\r\n").encode("ascii")


def _check_origin(origin: tuple[float, float, float]) -> tuple[float, float, float]:
    try:
        lat, lon, height = (float(v) for v in origin)
    except (TypeError, ValueError):
        raise ConfigError(f"origin must be (lat_deg, lon_deg, height_m), got {origin!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(height)):
        raise ConfigError(f"origin must be three finite numbers, got {origin!r}")
    if not -90.0 <= lat <= 90.0:
        raise ConfigError(f"origin latitude must be within -90 to 90 degrees, got {lat}")
    if not -180.0 <= lon <= 180.0:
        raise ConfigError(f"origin longitude must be within -180 to 180 degrees, got {lon}")
    return lat, lon, height


class NmeaDecoder:
    """Stateful decoder of an NMEA byte stream into local ENU samples.

    Parameters
    ----------
    qualities : collection of int, optional
        Accepted fix qualities; default any quality above 0.
    origin : (lat_deg, lon_deg, height_m), optional
        Fixed ENU origin (WGS-84 degrees within ±90 and ±180, ellipsoidal height in
        metres); default the first good fix.
    tracker : str
        Tracker id of the samples.
    max_line : int
        Longest accepted sentence in bytes.

    Raises
    ------
    ConfigError
        ``origin`` not three finite numbers or off the globe, ``max_line`` below 16.
    """

    OPTIONS = ("quality", "origin", "tracker", "max_line")

    def __init__(
        self,
        qualities: frozenset[int] | set[int] | None = None,
        origin: tuple[float, float, float] | None = None,
        tracker: str = "0",
        max_line: int = MAX_SENTENCE,
    ) -> None:
        _require_pynmea2()
        from adapters.geodesy import LocalENU

        if max_line < 16:
            raise ConfigError(f"max_line must be at least 16, got {max_line}")
        self.qualities = None if qualities is None else frozenset(qualities)
        self.tracker = check_tracker_name(tracker)
        self.max_line = max_line
        self.enu = LocalENU(None if origin is None else _check_origin(origin))
        self._times = TimeGate(absolute=True)  # UTC: a receiver's clock never restarts
        self._buf = bytearray()
        self._in_sentence = False
        self._garbage = False
        self._quiet = False  # skipping the rest of a rejected over-long sentence
        self._day = 0
        self._last_tod: float | None = None  # of the last fix taken, with its host time
        self._last_host = 0.0
        self._with_sep: bool | None = None

    @classmethod
    def from_options(cls, options: Mapping[str, str]) -> NmeaDecoder:
        """Build from URL query options: ``quality=1,2,4``, ``origin=lat,lon,h``, ...."""
        kw: dict = {}
        if "quality" in options:
            try:
                kw["qualities"] = frozenset(int(q) for q in options["quality"].split(","))
            except ValueError:
                raise ConfigError(
                    f"quality must be a comma-separated list of integers, got {options['quality']!r}"
                ) from None
        if "origin" in options:
            parts = options["origin"].split(",")
            if len(parts) != 3:
                raise ConfigError(f"origin must be lat,lon,height, got {options['origin']!r}")
            kw["origin"] = tuple(parse_float("origin", p) for p in parts)
        if "tracker" in options:
            kw["tracker"] = options["tracker"]
        if "max_line" in options:
            kw["max_line"] = parse_int("max_line", options["max_line"], minimum=16)
        return cls(**kw)

    def feed(self, data: bytes, t_read: float) -> Decoded:
        """Consume bytes; return the GGA samples completed and the rejections."""
        out = Decoded()
        i, n = 0, len(data)
        while i < n:
            if not self._in_sentence:
                j = data.find(b"$", i)
                stop = n if j < 0 else j
                if not self._quiet and data[i:stop].strip(_WHITESPACE):
                    self._garbage = True
                if j < 0:
                    break
                if self._garbage:
                    out.rejects.append("garbage")
                self._garbage = self._quiet = False
                self._in_sentence = True
                self._buf[:] = b"$"
                i = j + 1
                continue
            k = data.find(b"\n", i)
            d = data.find(b"$", i)
            if d >= 0 and (k < 0 or d < k):  # a new sentence starts before this one ended
                out.rejects.append("truncated")
                self._buf[:] = b"$"
                i = d + 1
                continue
            if k < 0:
                self._buf += data[i:]
                if len(self._buf) > self.max_line + 1:
                    out.rejects.append("line_too_long")
                    self._in_sentence, self._quiet = False, True
                break
            self._buf += data[i:k]
            i = k + 1
            self._in_sentence = False
            line = bytes(self._buf).rstrip(b"\r")
            if len(line) > self.max_line:
                out.rejects.append("line_too_long")
                continue
            try:
                out.samples.append(self._sample(line, t_read))
            except RecordError as rej:
                out.rejects.append(rej.reason)
        return out

    def _sample(self, line: bytes, t_read: float) -> Sample:
        if not line.isascii():
            raise RecordError("not_ascii")
        fix = parse_gga(line.decode("ascii"))
        if self.qualities is not None and fix.quality not in self.qualities:
            raise RecordError("quality_excluded", str(fix.quality))
        has_sep = fix.geoid_sep_m is not None
        if self._with_sep is not None and has_sep != self._with_sep:
            raise RecordError("inconsistent_geoid_separation")
        day = self._day
        if self._last_tod is not None:
            # the day whose time is nearest the last fix's plus the host time since: a
            # midnight passed (within 12 h of the last fix when no host time has passed)
            # or whole days without a fix (a receiver indoors overnight)
            elapsed = max(0.0, t_read - self._last_host)
            ahead = self._last_tod + elapsed - fix.time_of_day
            day = max(day, self._day + round(ahead / 86_400.0))
        t = self._times.device(self.tracker, day * 86_400.0 + fix.time_of_day, t_host=t_read)
        self._day, self._last_tod, self._last_host = day, fix.time_of_day, t_read
        self._with_sep = has_sep
        position = self.enu.to_enu(fix.lat_deg, fix.lon_deg, fix.height_m)
        return Sample(t, position, self.tracker)

    def flush(self, t_read: float) -> Decoded:
        """Drop a half-received sentence (after a disconnect) and restart the time gate."""
        self._times.restart()
        out: list[str] = []
        if self._in_sentence:
            out.append("truncated")
        elif self._garbage:
            out.append("garbage")
        self._buf.clear()
        self._in_sentence = self._garbage = self._quiet = False
        return Decoded(rejects=out)

    def setup_commands(self) -> list[bytes]:
        """GNSS receivers stream GGA by default: no set-up."""
        return []
