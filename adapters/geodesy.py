"""Geodetic (WGS-84 latitude, longitude, ellipsoidal height) to local east-north-up metres.

Shared by the NMEA and CAN adapters.  The conversion itself is pymap3d's
(extra ``geo``, pulled in by ``nmea`` and ``can``); this module only keeps the
local origin: the first good fix a source sees.
"""

from __future__ import annotations

from mlsstream.errors import AdapterUnavailableError


class LocalENU:
    """Convert geodetic fixes to east-north-up metres about the first fix.

    Parameters
    ----------
    origin : (lat_deg, lon_deg, height_m), optional
        Fixed origin.  When omitted, the first fix passed to :meth:`to_enu`
        becomes the origin (and maps to ``(0, 0, 0)``).

    Notes
    -----
    Heights are ellipsoidal (WGS-84).  NMEA GGA gives altitude above mean sea
    level plus the geoid separation; their sum is the ellipsoidal height.

    Examples
    --------
    >>> enu = LocalENU()
    >>> enu.to_enu(48.0, 11.0, 500.0)
    (0.0, 0.0, 0.0)
    >>> e, n, u = enu.to_enu(48.0 + 1e-5, 11.0, 500.0)
    >>> round(n, 3), round(abs(e), 6)
    (1.112, 0.0)
    """

    def __init__(self, origin: tuple[float, float, float] | None = None) -> None:
        try:
            import pymap3d
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise AdapterUnavailableError("geodetic to ENU conversion", "geo") from err
        self._geodetic2enu = pymap3d.geodetic2enu
        self.origin = origin

    def to_enu(self, lat_deg: float, lon_deg: float, height_m: float) -> tuple[float, float, float]:
        """Return ``(east, north, up)`` in metres of a fix relative to the origin."""
        if self.origin is None:
            self.origin = (float(lat_deg), float(lon_deg), float(height_m))
        lat0, lon0, h0 = self.origin
        e, n, u = self._geodetic2enu(lat_deg, lon_deg, height_m, lat0, lon0, h0)
        return float(e), float(n), float(u)
