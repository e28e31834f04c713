"""AUTO.RTL for a multicopter (PX4's navigator RTL with RtlDirect): climb where the vehicle is to
the return altitude, fly to the destination at the cruise speed (MPC_XY_CRUISE: RTL resets
DO_CHANGE_SPEED's), facing it, then land there (the navigator's descent, turned to home's
heading). With RTL_LAND_DELAY != 0 it first descends to RTL_DESCEND_ALT above the destination and
waits there that long; < 0: for ever ("RTL: completed, loitering").

The destination is home, or the closest rally point if one is more than 2 m closer and more than
10 m from home (RTL_TYPE 0; RTL::findClosestSafePoint). The return
altitude is RTL::computeReturnAltitude's: with RTL_CONE_ANG > 0, within NAV_ACC_RAD of the
destination 2 x the distance above it, within RTL_MIN_DIST under the cone (at least 2 x NAV_ACC_RAD
above it), else RTL_RETURN_ALT above it; never above RTL_RETURN_ALT, never below the present
altitude (RTL does not descend before it is there); RTL_CONE_ANG = 0: RTL_RETURN_ALT above it.
Texts: "RTL: start return at N m (M m above destination)" (AMSL, rounded up), "RTL: land at
destination". On the ground RTL does nothing.
"""

from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

import numpy as np

from controller.rotations import rot_z
from firmware_sim.api import EventKind, Severity
from firmware_sim.geodesy import horizontal_distance_m
from firmware_sim.mission import PlanKind

if TYPE_CHECKING:
    from firmware_sim.navigator import Navigator

#: PX4's rally point rules (rtl.cpp): one this close to home is not a destination, and one must be
#: closer than the best so far by this much [m, horizontally].
RALLY_MIN_FROM_HOME_M = 10.0
RALLY_CLOSER_BY_M = 2.0


class Stage(enum.Enum):
    IDLE = "idle"
    CLIMB = "climb"
    RETURN = "return"            # PX4's MOVE_TO_LOITER
    DESCEND = "descend"          # LOITER_DOWN
    WAIT = "wait"                # LOITER_HOLD
    LAND = "land"


class ReturnToLaunch:
    """RTL's state (see the module docstring)."""

    def __init__(self, navigator: Navigator) -> None:
        self._nav = navigator
        self.stage = Stage.IDLE
        self._destination = np.zeros(3)
        self._altitude_m = 0.0
        self._since_us = 0

    def reset(self) -> None:
        self.stage = Stage.IDLE

    def activate(self, now_us: int) -> None:
        nav = self._nav
        self._destination = self.destination()
        self._altitude_m = self.return_altitude_m(self._destination, nav.position_W_m)
        home_alt = nav.params["SIM_HOME_ALT"]
        nav.emit(EventKind.INFO, Severity.INFO,
                 f"RTL: start return at {math.ceil(home_alt + self._altitude_m)} m "
                 f"({math.ceil(self._altitude_m - self._destination[2])} m above destination)")
        here = nav.commander.reference.target_position
        if here[2] < self._altitude_m - nav.params["NAV_MC_ALT_RAD"]:
            nav.move_to(now_us * 1e-6, np.array([here[0], here[1], self._altitude_m]))
            self.stage = Stage.CLIMB
        else:
            self._return(now_us)

    def step(self, now_us: int) -> None:
        nav = self._nav
        p = nav.params
        z = float(nav.position_W_m[2])
        if self.stage is Stage.CLIMB and z >= self._altitude_m - p["NAV_MC_ALT_RAD"]:
            self._return(now_us)
        elif self.stage is Stage.RETURN and self._distance_m() <= p["NAV_ACC_RAD"]:
            descend_to = self._destination[2] + p["RTL_DESCEND_ALT"]
            if p["RTL_LAND_DELAY"] == 0.0:
                self._land()
            elif z > descend_to + p["NAV_MC_ALT_RAD"]:
                nav.move_to(now_us * 1e-6, np.array([*self._destination[:2], descend_to]))
                self.stage = Stage.DESCEND
            else:
                self._wait(now_us)
        elif self.stage is Stage.DESCEND and abs(z - (self._destination[2] + p["RTL_DESCEND_ALT"])) <= p[
                "NAV_MC_ALT_RAD"]:
            self._wait(now_us)
        elif (self.stage is Stage.WAIT and p["RTL_LAND_DELAY"] > 0.0
              and now_us - self._since_us >= p["RTL_LAND_DELAY"] * 1e6):
            self._land()

    # ----------------------------------------------------------------- the destination

    def destination(self) -> np.ndarray:
        """Home, or the closest rally point by PX4's rules (the module docstring) [m; W]."""
        nav = self._nav
        here, home = nav.position_W_m, nav.home_W_m
        best, best_m = home, horizontal_distance_m(home, here)
        for point in nav.plans.items(PlanKind.RALLY):
            p = nav.local(point.position)
            distance_m = horizontal_distance_m(p, here)
            if horizontal_distance_m(p, home) > RALLY_MIN_FROM_HOME_M and distance_m + RALLY_CLOSER_BY_M < best_m:
                best, best_m = p, distance_m
        return best

    def return_altitude_m(self, destination_W_m: np.ndarray, here_W_m: np.ndarray) -> float:
        """RTL::computeReturnAltitude from here_W_m to the destination (see the module docstring) [m; W z]."""
        p = self._nav.params
        here = here_W_m
        base, z = float(destination_W_m[2]), float(here[2])
        highest = base + p["RTL_RETURN_ALT"]
        if p["RTL_CONE_ANG"] <= 0:
            return max(z, highest)
        distance = horizontal_distance_m(destination_W_m, here)
        altitude = highest
        if distance <= p["NAV_ACC_RAD"]:
            altitude = base + 2.0 * distance
        else:
            if distance <= p["RTL_MIN_DIST"]:
                cone_rad = math.radians(min(max(p["RTL_CONE_ANG"], 1.0), 89.0))
                altitude = min(base + distance / math.tan(cone_rad), altitude)
            altitude = max(altitude, base + 2.0 * p["NAV_ACC_RAD"])
        return z if altitude < z else min(altitude, highest)

    # ----------------------------------------------------------------- stages

    def _return(self, now_us: int) -> None:
        nav = self._nav
        t = now_us * 1e-6
        target = np.array([*self._destination[:2], max(self._altitude_m, float(nav.position_W_m[2]))])
        nav.turn_to(t, rot_z(nav.facing(target, nav.heading_rad)))
        nav.move_to(t, target)
        self.stage = Stage.RETURN

    def _wait(self, now_us: int) -> None:
        self.stage, self._since_us = Stage.WAIT, now_us
        if self._nav.params["RTL_LAND_DELAY"] < 0.0:
            self._nav.emit(EventKind.INFO, Severity.INFO, "RTL: completed, loitering")

    def _land(self) -> None:
        nav = self._nav
        nav.emit(EventKind.INFO, Severity.INFO, "RTL: land at destination")
        nav.turn_to(nav.now_us * 1e-6, rot_z(float(nav.state["navigator"]["home_yaw_rad"])))
        nav.start_descent(float(self._destination[0]), float(self._destination[1]))
        self.stage = Stage.LAND

    def _distance_m(self) -> float:
        return horizontal_distance_m(self._destination, self._nav.position_W_m)
