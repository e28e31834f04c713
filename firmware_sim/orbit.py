"""ORBIT (MAV_CMD_DO_ORBIT), as PX4's FlightTaskOrbit flies it for a multicopter: circle a centre
at a radius (positive: clockwise seen from above) and a tangential speed, at an altitude.

Unset values keep the orbit's present ones (at first: 1 m, 1 m/s, PX4's); the centre defaults to
where the vehicle is, the altitude to its present one. The radius must lie in 1..MC_ORBIT_RAD_MAX
("Orbit radius limit exceeded"); the speed is limited to MPC_XY_VEL_MAX and to what MPC_ACC_HOR
allows as centripetal acceleration. The vehicle first flies to the circle (the point nearest to
it), then speeds up along it at MPC_ACC_HOR. Heading (ORBIT_YAW_BEHAVIOUR): 0 front to the centre,
1 the heading it had, 2 uncontrolled (held), 3 along the tangent, 4 (RC) as 0; 5 unchanged.
"""

from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

import numpy as np

from controller.rotations import rot_z
from firmware_sim.api import ACCEPTED, CommandResult, FlightMode, Outcome

if TYPE_CHECKING:
    from firmware_sim.navigator import Navigator

#: PX4's starting radius and speed (FlightTaskOrbit).
DEFAULT_RADIUS_M = 1.0
DEFAULT_SPEED_MPS = 1.0
YAW_FRONT_TO_CENTRE, YAW_INITIAL, YAW_UNCONTROLLED, YAW_TANGENT, YAW_RC, YAW_UNCHANGED = range(6)
#: Close enough to the circle to start along it [m].
_ON_CIRCLE_M = 0.3


class Stage(enum.Enum):
    IDLE = "idle"
    APPROACH = "approach"
    CIRCLE = "circle"


class Orbit:
    """The orbit's parameters and its progress."""

    def __init__(self, navigator: Navigator) -> None:
        self._nav = navigator
        self.requested = False               # a DO_ORBIT asked for it (ORBIT is not selectable otherwise)
        self.radius_m = DEFAULT_RADIUS_M     # signed: > 0 clockwise
        self.speed_mps = DEFAULT_SPEED_MPS
        self.yaw_behaviour = YAW_FRONT_TO_CENTRE
        self._centre = np.zeros(3)
        self._stage = Stage.IDLE
        self._angle_rad = 0.0
        self._speed_now_mps = 0.0
        self._heading_rad = 0.0

    def request(self, radius_m: float, speed_mps: float, yaw_behaviour: float, x_W_m: float, y_W_m: float,
                z_W_m: float) -> CommandResult:
        """MAV_CMD_DO_ORBIT in the local frame (NaN: unset; a yaw behaviour not finite too); switches to ORBIT."""
        nav = self._nav
        p = nav.params
        radius = self.radius_m if math.isnan(radius_m) else radius_m
        if not 1.0 <= abs(radius) <= p["MC_ORBIT_RAD_MAX"]:
            return nav.refuse(Outcome.DENIED, f"Orbit radius limit exceeded: {radius:g} m (1 to "
                                              f"MC_ORBIT_RAD_MAX = {p['MC_ORBIT_RAD_MAX']:g} m)")
        if not nav.commander.armed:          # PX4: any mode may be chosen disarmed (arming is then refused)
            return nav.commander.set_mode(FlightMode.ORBIT)
        if not nav.flying:
            return nav.refuse(Outcome.TEMPORARILY_REJECTED, "Orbit command rejected: not flying")
        here = nav.position_W_m
        centre = np.array([here[0] if math.isnan(x_W_m) else x_W_m, here[1] if math.isnan(y_W_m) else y_W_m,
                           here[2] if math.isnan(z_W_m) else z_W_m])
        if nav.breach(centre).value:
            return nav.refuse(Outcome.DENIED, "Orbit command rejected: the centre is outside the geofence")
        self.radius_m = radius
        if not math.isnan(speed_mps):
            self.speed_mps = abs(speed_mps)
        # Not finite: not given, as PX4 reads it (PX4_ISFINITE); int() of an infinity would raise.
        behaviour = int(yaw_behaviour) if math.isfinite(yaw_behaviour) else YAW_UNCHANGED
        if behaviour != YAW_UNCHANGED:
            self.yaw_behaviour = YAW_FRONT_TO_CENTRE if behaviour not in range(YAW_RC) else behaviour
        self._centre = centre
        self.requested = True
        if nav.commander.mode is FlightMode.ORBIT:
            self.activate(nav.now_us)
            return ACCEPTED
        result = nav.commander.set_mode(FlightMode.ORBIT)
        return result if result.accepted else CommandResult(Outcome.TEMPORARILY_REJECTED, "Orbit command rejected")

    def reset(self) -> None:
        self.requested = False
        self._stage = Stage.IDLE

    def activate(self, now_us: int) -> None:
        nav = self._nav
        here = nav.position_W_m
        d = here[:2] - self._centre[:2]
        self._angle_rad = math.atan2(float(d[1]), float(d[0])) if np.any(d) else 0.0
        self._heading_rad = nav.heading_rad
        self._speed_now_mps = 0.0
        nav.move_to(now_us * 1e-6, self._point(self._angle_rad))
        self._stage = Stage.APPROACH

    def step(self, now_us: int, dt_s: float) -> None:
        nav = self._nav
        t = now_us * 1e-6
        if self._stage is Stage.APPROACH:
            if np.linalg.norm(nav.position_W_m - self._point(self._angle_rad)) <= _ON_CIRCLE_M:
                self._stage = Stage.CIRCLE
            return
        if self._stage is not Stage.CIRCLE:
            return
        p = nav.params
        r = abs(self.radius_m)
        target = min(self.speed_mps, p["MPC_XY_VEL_MAX"], math.sqrt(p["MPC_ACC_HOR"] * r))
        change = min(max(target - self._speed_now_mps, -p["MPC_ACC_HOR"] * dt_s), p["MPC_ACC_HOR"] * dt_s)
        self._speed_now_mps += change
        direction = -1.0 if self.radius_m > 0.0 else 1.0          # clockwise seen from above: about -z
        rate = direction * self._speed_now_mps / r
        self._angle_rad += rate * dt_s
        c, s = math.cos(self._angle_rad), math.sin(self._angle_rad)
        tangent = direction * np.array([-s, c])
        velocity = np.array([*(tangent * self._speed_now_mps), 0.0])
        tangential = change / dt_s if dt_s > 0.0 else 0.0
        acceleration = np.array([*(-r * rate * rate * np.array([c, s]) + tangential * tangent), 0.0])
        nav.commander.reference.stream_position(t, self._point(self._angle_rad), velocity, acceleration)
        heading, yaw_rate = self._heading(rate)
        nav.commander.reference.stream_orientation(t, rot_z(heading), np.array([0.0, 0.0, yaw_rate]))

    def _heading(self, rate: float) -> tuple[float, float]:
        if self.yaw_behaviour in (YAW_FRONT_TO_CENTRE, YAW_RC):
            return self._angle_rad + math.pi, rate
        if self.yaw_behaviour == YAW_TANGENT:
            return self._angle_rad + math.copysign(math.pi / 2.0, rate), rate
        return self._heading_rad, 0.0

    def _point(self, angle_rad: float) -> np.ndarray:
        r = abs(self.radius_m)
        return self._centre + np.array([r * math.cos(angle_rad), r * math.sin(angle_rad), 0.0])
