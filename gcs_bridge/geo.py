"""Local NED position -> geodetic coordinates around a fixed origin (home).

The azimuthal equidistant projection on a sphere that PX4 uses (its MapProjection), so
that GLOBAL_POSITION_INT agrees with what a PX4 vehicle would report for the same flight.
Compiled: the telemetry kernels call it (its inverse is a test oracle, in tests/).
"""

from __future__ import annotations

import math

from numba import njit

#: PX4's CONSTANTS_RADIUS_OF_EARTH [m].
EARTH_RADIUS_M = 6371000.0


@njit(cache=True)
def geodetic_from_local(lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Local north/east offsets [m] from the origin (lat0, lon0) [deg] -> (lat, lon) [deg]."""
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c == 0.0:
        return lat0_deg, lon0_deg
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), (math.degrees(lon) + 180.0) % 360.0 - 180.0
