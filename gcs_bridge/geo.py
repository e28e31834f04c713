"""Local NED position <-> geodetic coordinates around a fixed origin (home).

The azimuthal equidistant projection on a sphere that PX4 uses (its MapProjection), so
that GLOBAL_POSITION_INT agrees with what a PX4 vehicle would report for the same flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: PX4's CONSTANTS_RADIUS_OF_EARTH [m].
EARTH_RADIUS_M = 6371000.0


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic origin of the local frame: lat/lon [deg], altitude AMSL [m]."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_geodetic(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Local north/east offsets [m] -> (lat, lon) [deg]."""
        lat0 = math.radians(self.lat_deg)
        lon0 = math.radians(self.lon_deg)
        x = north_m / EARTH_RADIUS_M
        y = east_m / EARTH_RADIUS_M
        c = math.hypot(x, y)
        if c == 0.0:
            return self.lat_deg, self.lon_deg
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
        return math.degrees(lat), (math.degrees(lon) + 180.0) % 360.0 - 180.0

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(lat, lon) [deg] -> local north/east offsets [m] (the inverse of to_geodetic)."""
        lat0 = math.radians(self.lat_deg)
        lat = math.radians(lat_deg)
        d_lon = math.radians(lon_deg - self.lon_deg)
        arg = max(-1.0, min(1.0, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(d_lon)))
        c = math.acos(arg)
        k = c / math.sin(c) if c > 0.0 else 1.0
        north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(d_lon))
        east = k * math.cos(lat) * math.sin(d_lon)
        return north * EARTH_RADIUS_M, east * EARTH_RADIUS_M
