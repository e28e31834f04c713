"""The local world frame W (x north, y west, z up) <-> geodetic coordinates around its origin
(SIM_HOME_LAT, SIM_HOME_LON, SIM_HOME_ALT: the local origin, as PX4's EKF origin).

The azimuthal equidistant projection on a sphere that PX4 uses (its MapProjection), so that
positions agree with what a PX4 vehicle reports and flies for the same coordinates. Compiled:
the telemetry kernels call it.
"""

from __future__ import annotations

import math

from numba import njit

#: PX4's CONSTANTS_RADIUS_OF_EARTH [m].
EARTH_RADIUS_M = 6371000.0


def horizontal_distance_m(a_W_m, b_W_m) -> float:
    """The horizontal distance between two points (3,) [m; W]."""
    return math.hypot(float(a_W_m[0] - b_W_m[0]), float(a_W_m[1] - b_W_m[1]))


@njit(cache=True)
def geodetic_from_local(lat0_deg: float, lon0_deg: float, x_W_m: float, y_W_m: float) -> tuple[float, float]:
    """A horizontal position (x north, y west [m]) from the origin (lat0, lon0) [deg] -> (lat, lon) [deg]."""
    x = x_W_m / EARTH_RADIUS_M
    y = -y_W_m / EARTH_RADIUS_M            # east
    c = math.hypot(x, y)
    if c == 0.0:
        return lat0_deg, lon0_deg
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), (math.degrees(lon) + 180.0) % 360.0 - 180.0


@njit(cache=True)
def local_from_geodetic(lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(lat, lon) [deg] -> the horizontal position (x north, y west [m]) from the origin (lat0, lon0):
    PX4's map_projection_reproject, with the angle c taken by atan2 rather than acos, which loses
    half its digits near the origin (a waypoint 1 m away would be off by millimetres)."""
    lat0, lat = math.radians(lat0_deg), math.radians(lat_deg)
    d_lon = math.radians(lon_deg - lon0_deg)
    north = math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(d_lon)
    east = math.cos(lat) * math.sin(d_lon)
    sin_c = math.hypot(north, east)
    if sin_c == 0.0:
        return 0.0, 0.0
    c = math.atan2(sin_c, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(d_lon))
    k = c / sin_c * EARTH_RADIUS_M
    return k * north, -k * east
