"""The geofence, as PX4's navigator checks it (navigator/geofence.cpp): the largest distance and
altitude from home (GF_MAX_HOR_DIST, GF_MAX_VER_DIST, 0: none) and the uploaded zones, every one
of which must hold: inside each inclusion polygon and circle, outside each exclusion one (PX4
ANDs them all; an empty fence passes). Polygons are tested by PNPOLY in the local frame, their
vertices projected around the local origin as the vehicle's position is.

A new fence is taken as PX4's Geofence::_updateFence takes it: a zone home breaks is dropped
("Geofence invalid, doesn't contain Home position"), and so is one the vehicle breaks while in
the air with a GF_ACTION ("... doesn't contain current vehicle position"); the plan itself keeps
every item (a download gives them all back).
"""

from __future__ import annotations

import enum
import math
from typing import Callable

import numpy as np

from firmware_sim.geodesy import local_from_geodetic
from firmware_sim.mission import PlanKind, Plans


class Breach(enum.Enum):
    """Why a point is outside the fence, with PX4's text (checks/geofenceCheck.cpp)."""

    NONE = ""
    DISTANCE = "Geofence: exceeding maximum distance to Home"
    ALTITUDE = "Geofence: exceeding maximum altitude above Home"
    ZONE = "Geofence: approaching or outside geofence"


def inside_polygon(x: float, y: float, vertices_xy: list[tuple[float, float]]) -> bool:
    """PNPOLY (W. R. Franklin), as PX4's Geofence::insidePolygon."""
    inside = False
    j = len(vertices_xy) - 1
    for i, (xi, yi) in enumerate(vertices_xy):
        xj, yj = vertices_xy[j]
        if (yi > y) != (yj > y) and x < (xj - xi) * (y - yi) / (yj - yi) + xi:
            inside = not inside
        j = i
    return inside


class Geofence:
    """The fence of a vehicle's plans, in its local frame (re-projected when the fence changes)."""

    def __init__(self, plans: Plans, params, context: Callable[[], tuple[np.ndarray, np.ndarray | None]],
                 say: Callable[[str], None]) -> None:
        """context(): home (3,) [m; W], and the position a new zone must hold too (None unless in
        the air with a GF_ACTION); say: tells why a zone was dropped."""
        self._plans = plans
        self._params = params
        self._context = context
        self._say = say
        self._projected: tuple = ()          # (fence id, origin) the zones were projected for
        self._polygons: list[tuple[list[tuple[float, float]], bool]] = []
        self._circles: list[tuple[float, float, float, bool]] = []

    @property
    def is_empty(self) -> bool:
        """Whether there is nothing to breach: no distance or altitude limit and no zones."""
        p = self._params
        if p["GF_MAX_HOR_DIST"] > 0.0 or p["GF_MAX_VER_DIST"] > 0.0:
            return False
        self._project()
        return not (self._polygons or self._circles)

    def breach(self, p_W_m: np.ndarray, home_W_m: np.ndarray) -> Breach:
        """Why the point p_W_m (3,) [m; W] breaks the fence, or Breach.NONE."""
        p = self._params
        x, y, z = p_W_m.tolist()
        hx, hy, hz = home_W_m.tolist()
        if p["GF_MAX_HOR_DIST"] > 0.0 and math.hypot(x - hx, y - hy) > p["GF_MAX_HOR_DIST"]:
            return Breach.DISTANCE
        if p["GF_MAX_VER_DIST"] > 0.0 and z - hz > p["GF_MAX_VER_DIST"]:
            return Breach.ALTITUDE
        self._project()
        for vertices, inclusion in self._polygons:
            if not _polygon_holds(vertices, inclusion, x, y):
                return Breach.ZONE
        for circle in self._circles:
            if not _circle_holds(*circle, x, y):
                return Breach.ZONE
        return Breach.NONE

    def _project(self) -> None:
        key = (self._plans.plan_id(PlanKind.FENCE), self._params["SIM_HOME_LAT"], self._params["SIM_HOME_LON"])
        if key == self._projected:
            return
        self._projected = key
        polygons, circles = self._plans.fence_zones()
        home, position = self._context()
        self._polygons = [zone for zone in (([self._xy(v.lat_deg, v.lon_deg) for v in polygon.vertices],
                                             polygon.inclusion) for polygon in polygons)
                          if self._admits(_polygon_holds, zone, home, position)]
        self._circles = [zone for zone in ((*self._xy(c.position.lat_deg, c.position.lon_deg), c.radius_m, c.inclusion)
                                           for c in circles)
                         if self._admits(_circle_holds, zone, home, position)]

    def _admits(self, holds: Callable[..., bool], zone: tuple, home: np.ndarray, position: np.ndarray | None) -> bool:
        if not holds(*zone, float(home[0]), float(home[1])):
            self._say("Geofence invalid, doesn't contain Home position")
            return False
        if position is not None and not holds(*zone, float(position[0]), float(position[1])):
            self._say("Geofence invalid, doesn't contain current vehicle position")
            return False
        return True

    def _xy(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return local_from_geodetic(self._params["SIM_HOME_LAT"], self._params["SIM_HOME_LON"], lat_deg, lon_deg)


def _polygon_holds(vertices: list[tuple[float, float]], inclusion: bool, x: float, y: float) -> bool:
    """Whether (x, y) [m; W] is as the zone wants it: inside an inclusion polygon, outside an exclusion one."""
    return inside_polygon(x, y, vertices) == inclusion


def _circle_holds(cx: float, cy: float, radius_m: float, inclusion: bool, x: float, y: float) -> bool:
    """Whether (x, y) [m; W] is as the zone wants it: inside an inclusion circle, outside an exclusion one."""
    return (math.hypot(x - cx, y - cy) < radius_m) == inclusion
