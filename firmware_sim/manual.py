"""Manual control: the sticks' input (MANUAL_CONTROL, RC_CHANNELS_OVERRIDE) and what they fly in
POSCTL and ALTCTL, shaped as PX4 shapes them (lib/sticks; flight tasks ManualAltitude and
ManualAcceleration).

Input: valid while newer than COM_RC_LOSS_T, from the sources COM_RC_IN_MODE takes: 0 RC only,
1 MAVLink only (PX4 SITL), 2 either (the present one kept while valid), 3 the first ever seen,
4 none, 5-8 either. Each axis is shaped by expo(deadzone(stick, MAN_DEADZONE), 0.6).
- Vertical, both modes: climb at throttle x MPC_Z_VEL_MAX_UP, descend at x MPC_Z_VEL_MAX_DN; the
  throttle centred and the climb rate below MPC_HOLD_MAX_Z: hold the altitude.
- POSCTL: the stick vector (pitch forward, roll right, in the heading frame, at most 1 long)
  accelerates the setpoint at 2 MPC_ACC_HOR against a drag of 2 MPC_ACC_HOR / MPC_VEL_MANUAL, so
  full stick settles at MPC_VEL_MANUAL (StickAccelerationXY); centred, below MPC_HOLD_MAX_XY, the
  position is held.
- ALTCTL: the stick tilts the body up to MPC_MAN_TILT_MAX and accelerates the vehicle as a
  multicopter tilted so would, g tan(tilt); nothing slows it down but the sticks (no drag here).
- Yaw, both: the stick turns at up to MPC_MAN_Y_MAX (clockwise positive, seen from above).
Speed changes are jerk-limited (MPC_JERK_MAX), as PX4 smooths them, and streamed into the
reference; once all is held the reference brakes and holds.
"""

from __future__ import annotations

import math

import numpy as np

from controller.reference import Retargetable
from controller.rotations import rot_x, rot_y, rot_z
from firmware_sim.api import FlightMode, ManualControl

#: PX4's stick expo, hard-coded since its MPC_*_EXPO parameters went (lib/sticks/Sticks.hpp).
STICK_EXPO = 0.6
#: The sources of manual control (PX4's manual_control_setpoint SOURCE_RC, SOURCE_MAVLINK_*).
SOURCES = ("rc", "mavlink")
_RC_ONLY, _MAVLINK_ONLY, _EITHER_KEEP, _FIRST_SEEN, _NONE = 0, 1, 2, 3, 4


def deadzone(x: float, zone: float) -> float:
    """PX4's math::deadzone: 0 within the zone, rescaled to reach 1 at 1 outside it."""
    if abs(x) <= zone:
        return 0.0
    return (x - math.copysign(zone, x)) / (1.0 - zone)


def expo(x: float, e: float) -> float:
    """PX4's math::expo: (1 - e) x + e x^3 on x clamped to -1..1."""
    x = min(max(x, -1.0), 1.0)
    return (1.0 - e) * x + e * x * x * x


def shaped(stick: float, zone: float) -> float:
    return expo(deadzone(stick, zone), STICK_EXPO)


def jerk_limited(v: float, a: float, v_target: float, a_max: float, j_max: float, dt_s: float) -> tuple[float, float]:
    """One step of a speed v (accelerating at a) towards v_target under |a| <= a_max and |da/dt| <=
    j_max: the acceleration eases off along a^2 = 2 j_max |error|, the error taken one step ahead so
    that the discrete steps do not overshoot; returns the new (v, a)."""
    error = v_target - v
    step = j_max * dt_s
    if abs(error) <= 0.5 * step * dt_s and abs(a) <= step:
        return v_target, 0.0
    ahead = error - a * dt_s
    a_wanted = math.copysign(min(a_max, math.sqrt(2.0 * j_max * abs(ahead))), ahead) if ahead else 0.0
    a_next = a + min(max(a_wanted - a, -step), step)
    return v + 0.5 * (a + a_next) * dt_s, a_next


class ManualInput:
    """The last manual control input accepted, and whether it is still valid."""

    def __init__(self, params) -> None:
        self._params = params
        self._sticks: ManualControl | None = None
        self._stamp_us: int | None = None
        self._source: str | None = None
        self._first_source: str | None = None

    def offer(self, sticks: ManualControl, source: str, now_us: int) -> str:
        """Take an input from `source` (one of SOURCES) if COM_RC_IN_MODE does; '' or why not.
        Inputs of a source the mode passes over for another one are dropped without a word."""
        mode = int(self._params["COM_RC_IN_MODE"])
        if mode == _NONE:
            return "COM_RC_IN_MODE is 4: manual control disabled"
        if (mode, source) in ((_RC_ONLY, "mavlink"), (_MAVLINK_ONLY, "rc")):
            return f"COM_RC_IN_MODE is {mode}: {'RC' if mode == _RC_ONLY else 'MAVLink'} only"
        values = (sticks.pitch, sticks.roll, sticks.yaw, sticks.throttle)
        if not all(math.isfinite(v) and -1.0 <= v <= 1.0 for v in values):
            return f"sticks {values} not within -1..1"
        self._first_source = self._first_source or source
        if mode == _FIRST_SEEN and source != self._first_source:
            return ""
        if mode == _EITHER_KEEP and self.sticks(now_us) is not None and source != self._source:
            return ""
        self._sticks, self._stamp_us, self._source = sticks, now_us, source
        return ""

    def sticks(self, now_us: int) -> ManualControl | None:
        """The sticks, if the input is valid (newer than COM_RC_LOSS_T)."""
        if self._stamp_us is None or now_us - self._stamp_us > self._params["COM_RC_LOSS_T"] * 1e6:
            return None
        return self._sticks


class ManualFlight:
    """POSCTL and ALTCTL: the sticks move the reference (see the module docstring). The commanded
    motion is integrated here (position, velocity, acceleration), so that the reference's
    pass-through follows a consistent stream, which it does without overshoot."""

    def __init__(self, params) -> None:
        self._params = params
        self._p = np.zeros(3)                       # the commanded position [m; W]
        self._v = np.zeros(3)                       # and velocity [m/s; W]
        self._a = np.zeros(3)                       # and acceleration [m/s^2; W]
        self._heading_rad = 0.0
        self._held = [True, True]                   # horizontal, vertical
        self._streaming = False
        self.descending = False

    def climb_stick(self, sticks: ManualControl) -> float:
        """The shaped throttle: > 0 climbs (and takes off)."""
        return shaped(sticks.throttle, self._params["MAN_DEADZONE"])

    def activate(self, ref: Retargetable, t_s: float, heading_rad: float) -> None:
        """Start from the reference's present motion. Its braking (the commander's) may be under
        way: the sticks' first stream carries on from it, where one from the braking's end point at
        rest would pull the reference there at the stream's bandwidth (and braking again from that
        pull would go farther still)."""
        now = ref.sample(t_s)
        self._p, self._v, self._a = now["p_W_m"].copy(), now["v_W_mps"].copy(), now["a_W_mps2"].copy()
        self._heading_rad = heading_rad
        self._held = [True, True]
        self._streaming = self.descending = False

    def step(self, ref: Retargetable, t_s: float, dt_s: float, mode: FlightMode, sticks: ManualControl | None,
             gravity_mps2: float) -> None:
        """One step of the sticks (None: no valid input, flown as centred)."""
        p = self._params
        zone = p["MAN_DEADZONE"]
        sticks = sticks or ManualControl()          # lost: centred (the failsafe decides the rest)
        forward, right = shaped(sticks.pitch, zone), shaped(sticks.roll, zone)
        length = math.hypot(forward, right)
        if length > 1.0:
            forward, right, length = forward / length, right / length, 1.0
        c, s = math.cos(self._heading_rad), math.sin(self._heading_rad)
        stick_W = np.array([forward * c + right * s, forward * s - right * c])   # right of x north is -y
        a_xy = np.zeros(2)
        if mode is FlightMode.POSITION:
            gain = 2.0 * p["MPC_ACC_HOR"]
            a_xy = gain * stick_W - gain / p["MPC_VEL_MANUAL"] * self._v[:2]
        elif length > 0.0:
            a_xy = stick_W / length * gravity_mps2 * math.tan(length * math.radians(p["MPC_MAN_TILT_MAX"]))
        change = a_xy - self._a[:2]
        step = p["MPC_JERK_MAX"] * dt_s
        norm = math.hypot(*change)
        self._a[:2] += change * (step / norm) if norm > step else change
        speed = math.hypot(*self._v[:2])
        self._held[0] = length == 0.0 and (speed < p["MPC_HOLD_MAX_XY"] if mode is FlightMode.POSITION
                                           else speed == 0.0)
        if self._held[0]:
            self._a[:2] = self._v[:2] = 0.0
        climb = self.climb_stick(sticks)
        v_z = climb * (p["MPC_Z_VEL_MAX_UP"] if climb > 0.0 else p["MPC_Z_VEL_MAX_DN"])
        self._held[1] = climb == 0.0 and abs(float(self._v[2])) < p["MPC_HOLD_MAX_Z"]
        if self._held[1]:
            self._v[2] = self._a[2] = 0.0
        self.descending = v_z < 0.0
        yaw_rate = -shaped(sticks.yaw, zone) * math.radians(p["MPC_MAN_Y_MAX"])
        if all(self._held) and yaw_rate == 0.0 and length == 0.0:
            if self._streaming:
                ref.hold_position(t_s)
                ref.hold_orientation(t_s)
                self._p = ref.target_position
                self._streaming = False
            return
        v_z_before = float(self._v[2])
        self._p[:2] += self._v[:2] * dt_s + 0.5 * self._a[:2] * dt_s * dt_s
        self._v[:2] += self._a[:2] * dt_s
        if not self._held[1]:
            a_max = p["MPC_ACC_UP_MAX"] if v_z > v_z_before else p["MPC_ACC_DOWN_MAX"]
            self._v[2], self._a[2] = jerk_limited(v_z_before, float(self._a[2]), v_z, a_max, p["MPC_JERK_MAX"], dt_s)
            self._p[2] += 0.5 * (v_z_before + self._v[2]) * dt_s
        self._heading_rad += yaw_rate * dt_s
        R = rot_z(self._heading_rad)
        if mode is FlightMode.ALTITUDE:
            tilt_rad = math.radians(p["MPC_MAN_TILT_MAX"])
            R = R @ rot_y(forward * tilt_rad) @ rot_x(right * tilt_rad)
        ref.stream_position(t_s, self._p, self._v, self._a)
        ref.stream_orientation(t_s, R, R.T @ np.array([0.0, 0.0, yaw_rate]))
        self._streaming = True
