"""The navigator: what the vehicle flies in its automatic and manual modes (PX4's navigator and
flight tasks, for this vehicle), between the commander's modes and the reference.

The commander owns modes and phases; it calls `enter` on every mode change, `airborne` when the
law takes over from the spin-up, and `step` at its rate. The navigator keeps:
- home (where the vehicle armed, or MAV_CMD_DO_SET_HOME's) and where plan positions are locally;
- the limits of every automatic move: MPC_XY_CRUISE (or DO_CHANGE_SPEED's) capped at
  MPC_XY_VEL_MAX, MPC_Z_V_AUTO_UP/DN within MPC_Z_VEL_MAX_UP/DN, MPC_ACC_HOR, MPC_ACC_UP_MAX and
  MPC_ACC_DOWN_MAX: a move is one rest-to-rest segment whose limits along its line hold each
  horizontal and vertical component to its own;
- landings (AUTO.LAND, a mission's NAV_LAND, RTL's): PX4's descent, MPC_Z_VEL_MAX_DN above
  MPC_LAND_ALT1, MPC_LAND_SPEED below MPC_LAND_ALT2 (FlightTaskAuto's _prepareLandSetpoints),
  planned as two superposed rest-to-rest moves that change from one speed to the other between
  those heights (smoothly, where PX4 interpolates linearly in the height), to LAND_TARGET_Z_W_M
  below the ground; a landing that starts lower descends at MPC_LAND_SPEED;
- AUTO.LOITER's reposition (MAV_CMD_DO_REPOSITION), AUTO.MISSION (mission_flight), AUTO.RTL (rtl),
  ORBIT (orbit), POSCTL and ALTCTL (manual), and the failsafes (failsafe).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from controller.reference_parts import S_ACC_PEAK, RestToRestProfile
from controller.rotations import rot_z
from firmware_sim.api import (ACCEPTED, CommandResult, EventKind, FlightMode, LandedState, ManualControl, Outcome,
                              Severity)
from firmware_sim.commander import Commander, Phase
from firmware_sim.failsafe import Failsafes
from firmware_sim.geodesy import local_from_geodetic
from firmware_sim.geofence import Breach, Geofence
from firmware_sim.manual import ManualFlight, ManualInput
from firmware_sim.mission import AltitudeReference, GlobalPosition, PlanKind, Plans, Position
from firmware_sim.mission_flight import MissionFlight
from firmware_sim.offboard import acceleration_bounds_mps2, along_line, retarget_orientation, retarget_position
from firmware_sim.orbit import Orbit
from firmware_sim.records import field_view
from firmware_sim.rtl import ReturnToLaunch


#: Entering these resets DO_CHANGE_SPEED's cruise speed to MPC_XY_CRUISE (PX4's navigator).
_CRUISE_RESET_MODES = (FlightMode.HOLD, FlightMode.MISSION, FlightMode.RTL, FlightMode.TAKEOFF, FlightMode.LAND)
MANUAL_MODES = (FlightMode.POSITION, FlightMode.ALTITUDE)
#: A horizontal distance below this has no direction to face [m].
_FACE_MIN_M = 1.0
_PARAMS_REPLANNING = ("MPC_XY_CRUISE", "MPC_XY_VEL_MAX")
#: PX4 arms in a mode with climb-rate control only with the throttle stick at most this far above
#: its centre (Commander::manualControlCheck's _is_throttle_above_center), while sticks are there.
_ARM_THROTTLE_MAX = 0.2
#: Landings aim this far below the ground (z = 0), so that the vehicle settles on it [m; W].
LAND_TARGET_Z_W_M = -0.5
#: PX4's pre-projected stop point lies v (v / (2 MPC_ACC_HOR) + this) ahead [s]: its
#: computeBrakingDistanceFromVelocity with the acceleration delay 0.6 MPC_JERK_AUTO, over the jerk.
_BRAKING_DELAY_S = 0.6


def heading_rad(R: np.ndarray) -> float:
    """The heading (yaw about world z, 0 north) of an attitude."""
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


def interpolate(x: float, x_low: float, x_high: float, y_low: float, y_high: float) -> float:
    """PX4's math::interpolate: y_low below x_low, y_high above x_high, linear between."""
    if x <= x_low:
        return y_low
    if x >= x_high:
        return y_high
    return y_low + (x - x_low) / (x_high - x_low) * (y_high - y_low)


class Navigator:
    """The navigator of one board (see the module docstring); the commander calls its hooks."""

    def __init__(self, commander: Commander, plans: Plans, params, state: np.void,
                 emit: Callable[[EventKind, Severity, str], None], refuse: Callable[[Outcome, str], CommandResult],
                 count: Callable[[str], None]) -> None:
        self.commander = commander
        self.plans = plans
        self.params = params
        self.state = state
        self._p_W_m, self._home_p_W_m = field_view(state, "estimate.p_W_m"), field_view(state, "navigator.home_p_W_m")
        self._reference_p_W_m = field_view(state, "reference.p_W_m")
        self._reference_v_W_mps = field_view(state, "reference.v_W_mps")
        self.emit = emit
        self.refuse = refuse
        self.count = count
        self.geofence = Geofence(plans, params, self._fence_context,
                                 lambda text: self.emit(EventKind.REFUSED, Severity.CRITICAL, text))
        self.manual = ManualInput(params)
        self.failsafes = Failsafes(self)
        self.mission = MissionFlight(self)
        self.rtl = ReturnToLaunch(self)
        self.orbit = Orbit(self)
        self._manual_flight = ManualFlight(params)
        self._cruise_mps: float | None = None
        # The speeds the move under way was given (move_to's speed_xy_mps, up_mps), which a
        # replanning keeps: PX4's triplet carries them, so a PARAM_SET of MPC_XY_CRUISE changes
        # neither a reposition's own speed nor a takeoff's climb at MPC_TKO_SPEED.
        self._move_speeds: tuple[float | None, float | None] = (None, None)
        self._descending = False                         # a landing's descent is planned
        self._last_step_us = commander.now_us
        self._was_armed = False
        self._manual_home = False
        self._set_home(state["estimate"]["p_W_m"].copy(), heading_rad(state["estimate"]["R_WB"]))
        params.subscribe(self._on_param_changed)
        # Load (or compile) the projection now, not on the first mission's first waypoint.
        local_from_geodetic(params["SIM_HOME_LAT"], params["SIM_HOME_LON"], params["SIM_HOME_LAT"],
                            params["SIM_HOME_LON"])

    # ----------------------------------------------------------------- where things are

    @property
    def now_us(self) -> int:
        return self.commander.now_us

    @property
    def flying(self) -> bool:
        """Whether the law flies the vehicle (the commander's phase FLYING)."""
        return self.commander.phase is Phase.FLYING

    @property
    def position_W_m(self) -> np.ndarray:
        return self._p_W_m.copy()

    @property
    def heading_rad(self) -> float:
        return heading_rad(self.state["estimate"]["R_WB"])

    @property
    def home_W_m(self) -> np.ndarray:
        return self._home_p_W_m.copy()

    @property
    def home_altitude_amsl_m(self) -> float:
        return self.params["SIM_HOME_ALT"] + float(self.state["navigator"]["home_p_W_m"][2])

    def local(self, position: Position) -> np.ndarray:
        """A plan's position in the local frame (3,) [m; W]: global ones projected around the local
        origin (SIM_HOME_*), their altitudes above sea level or above home."""
        if not isinstance(position, GlobalPosition):
            return np.array(position.p_W_m, dtype=float)
        x, y = local_from_geodetic(self.params["SIM_HOME_LAT"], self.params["SIM_HOME_LON"], position.lat_deg,
                                   position.lon_deg)
        if position.altitude is AltitudeReference.AMSL:
            z = position.alt_m - self.params["SIM_HOME_ALT"]
        else:
            z = float(self.state["navigator"]["home_p_W_m"][2]) + position.alt_m
        return np.array([x, y, z])

    def _fence_context(self) -> tuple[np.ndarray, np.ndarray | None]:
        """What a new fence's zones must hold (Geofence): home, and where the vehicle is while in
        the air with a GF_ACTION."""
        checked = self.flying and self.params["GF_ACTION"] != 0
        return self.home_W_m, self.position_W_m if checked else None

    def breach(self, p_W_m: np.ndarray) -> Breach:
        return self.geofence.breach(p_W_m, self.home_W_m)

    # ----------------------------------------------------------------- the commander's hooks

    def enter(self, previous: FlightMode, mode: FlightMode) -> None:
        """The commander changed the mode (after its own braking for HOLD and POSITION)."""
        self._leave(previous)
        self._move_speeds = (None, None)
        if mode in _CRUISE_RESET_MODES:
            self._cruise_mps = None
        if mode is not FlightMode.LAND:
            self.commander.reference.set_limits(a_max_mps2=self.params["REF_ACC_MAX"])
        if self.flying:
            self._activate(mode)

    def airborne(self) -> None:
        """The law took over from the spin-up with a new reference: fly the mode from here."""
        self.enter(self.commander.mode, self.commander.mode)

    def wants_air(self) -> bool:
        """Whether the mode asks an armed vehicle on the ground to take off."""
        mode = self.commander.mode
        if mode is FlightMode.MISSION:
            return self.mission.wants_air()
        if mode in MANUAL_MODES:
            sticks = self.manual.sticks(self.now_us)
            return sticks is not None and self._manual_flight.climb_stick(sticks) > 0.0
        return False

    @property
    def auto_landing(self) -> bool:
        """Whether an automatic landing descends (LAND, RTL's, a mission's): PX4's LAND setpoint."""
        return self._descending

    @property
    def auto_takeoff(self) -> bool:
        """Whether a mission's take-off item climbs: PX4's TAKEOFF setpoint (the TAKEOFF mode is the
        commander's)."""
        return self.commander.mode is FlightMode.MISSION and self.mission.taking_off

    @property
    def landing(self) -> bool:
        """Whether a landing descends (LAND, an automatic landing, a manual descent): failsafes
        that would land only warn. The land detector itself watches in every mode."""
        return self._descending or (self.commander.mode in MANUAL_MODES and self._manual_flight.descending)

    def mode_unavailable(self, mode: FlightMode) -> str:
        """'' if `mode` can run now, else why not (PX4's mode requirements: a mode that cannot run
        is refused in the air, and prevents arming)."""
        if mode is FlightMode.MISSION and not self.mission.available():
            return "no valid mission"
        if mode in MANUAL_MODES and self.manual.sticks(self.now_us) is None:
            return "no manual control (MANUAL_CONTROL)"
        if mode is FlightMode.ORBIT and not self.orbit.requested:
            return "send MAV_CMD_DO_ORBIT"
        return ""

    def mission_in_progress(self) -> bool:
        """AUTO.MISSION with a mission not finished (PX4's _mission_in_progress: no auto-disarm)."""
        return self.commander.mode is FlightMode.MISSION and self.mission.in_progress()

    def mode_reselected(self) -> None:
        """The mode flown was requested again: as any mode request, a takeover of an acting failsafe."""
        self.failsafes.taken_over()

    def prearm_check(self) -> str:
        """'' if the navigator's checks let the vehicle arm, else why not."""
        return self.failsafes.prearm_check()

    def sticks_refuse_arming(self) -> str:
        """'' unless PX4's arm() refuses on the sticks (before its health checks, and not when
        forced): in POSITION and ALTITUDE, with manual control there, the throttle above centre."""
        sticks = self.manual.sticks(self.now_us)
        if self.commander.mode in MANUAL_MODES and sticks is not None and sticks.throttle > _ARM_THROTTLE_MAX:
            return "throttle above center"
        return ""

    @property
    def failsafe_active(self) -> bool:
        return self.failsafes.active

    def reboot(self) -> None:
        """The firmware restarted (the commander's reboot): no failsafe survives it, not even Terminate."""
        self.failsafes.reboot()

    def step(self, now_us: int) -> None:
        """At the commander's rate, before its phase logic."""
        dt_s = (now_us - self._last_step_us) * 1e-6
        self._last_step_us = now_us
        self._track_arming()
        self.failsafes.step(now_us)
        mode = self.commander.mode
        if self.flying:
            if mode is FlightMode.RTL:
                self.rtl.step(now_us)
            elif mode is FlightMode.ORBIT:
                self.orbit.step(now_us, dt_s)
            elif mode in MANUAL_MODES:
                self._manual_flight.step(self.commander.reference, now_us * 1e-6, dt_s, mode,
                                         self.manual.sticks(now_us), self.params["VEH_GRAVITY"])
        else:
            self._descending = False
        if mode is FlightMode.MISSION:
            self.mission.step(now_us)
        self.failsafes.write_state()

    # ----------------------------------------------------------------- moves

    @property
    def cruise_mps(self) -> float:
        """The horizontal speed of automatic moves: DO_CHANGE_SPEED's, else MPC_XY_CRUISE; at most
        MPC_XY_VEL_MAX."""
        speed = self.params["MPC_XY_CRUISE"] if self._cruise_mps is None else self._cruise_mps
        return min(speed, self.params["MPC_XY_VEL_MAX"])

    def move_to(self, t_s: float, target_W_m: np.ndarray, speed_xy_mps: float | None = None,
                up_mps: float | None = None) -> None:
        """A rest-to-rest move of the reference to target_W_m (3,) under the auto limits (see the
        module docstring), at speed_xy_mps horizontally (default: cruise_mps), climbing at up_mps
        (default: MPC_Z_V_AUTO_UP)."""
        ref = self.commander.reference
        self._move_speeds = (speed_xy_mps, up_mps)
        v_max, a_max = self._auto_limits(np.asarray(target_W_m, dtype=float) - ref.target_position, speed_xy_mps,
                                         up_mps)
        ref.set_limits(v_max_mps=v_max, a_max_mps2=a_max)
        retarget_position(ref, t_s, np.asarray(target_W_m, dtype=float))

    def _auto_limits(self, d_W_m: np.ndarray, speed_xy_mps: float | None = None,
                     up_mps: float | None = None) -> tuple[float, float]:
        """(speed [m/s], acceleration [m/s^2]) limits along d_W_m (3,) of a move as move_to plans it."""
        p = self.params
        v_xy = self._horizontal_speed(speed_xy_mps)
        v_up = min(p["MPC_Z_V_AUTO_UP"] if up_mps is None else up_mps, p["MPC_Z_VEL_MAX_UP"])
        return (along_line(d_W_m, v_xy, v_up, min(p["MPC_Z_V_AUTO_DN"], p["MPC_Z_VEL_MAX_DN"])),
                along_line(d_W_m, *acceleration_bounds_mps2(p)))

    def _horizontal_speed(self, speed_xy_mps: float | None) -> float:
        """A move's horizontal speed: its own (None: cruise_mps), at most MPC_XY_VEL_MAX."""
        return self.cruise_mps if speed_xy_mps is None else min(speed_xy_mps, self.params["MPC_XY_VEL_MAX"])

    def turn_to(self, t_s: float, R_WD: np.ndarray) -> None:
        retarget_orientation(self.commander.reference, t_s, R_WD)

    def facing(self, target_W_m: np.ndarray, otherwise_rad: float) -> float:
        """The heading from the reference's target towards target_W_m (PX4's MPC_YAW_MODE 0), or
        otherwise_rad when it is right above or below."""
        d = np.asarray(target_W_m, dtype=float) - self.commander.reference.target_position
        if math.hypot(float(d[0]), float(d[1])) < _FACE_MIN_M:
            return otherwise_rad
        return math.atan2(float(d[1]), float(d[0]))

    def takeoff_reached(self, target_z_m: float) -> bool:
        """Whether a take-off to target_z_m [m; W z] is reached (PX4's MissionBlock for a
        multicopter): the estimate above it less NAV_MC_ALT_RAD, or less half the take-off's height
        above home if that height is below NAV_MC_ALT_RAD."""
        radius = self.params["NAV_MC_ALT_RAD"]
        height = target_z_m - float(self.home_W_m[2])
        if 0.0 < height < radius:
            radius = 0.5 * height
        return float(self.position_W_m[2]) > target_z_m - radius

    def hold_here(self, t_s: float) -> None:
        """Hold in flight as PX4's Loiter does for a multicopter: brake within PX4's accelerations
        (MPC_ACC_HOR, MPC_ACC_DOWN_MAX or MPC_ACC_UP_MAX against the motion) and hold the
        pre-projected stop point (Navigator::preproject_stop_point, along the horizontal course) at
        the altitude the vehicle had, so that a climb or a descent overshoots and comes back."""
        ref, p = self.commander.reference, self.params
        ref.hold_position(t_s, a_max_mps2=along_line(-self._reference_v_W_mps, *acceleration_bounds_mps2(p)))
        target, v_W_mps = self.position_W_m, self.state["estimate"]["v_W_mps"]
        vx, vy = v_W_mps.item(0), v_W_mps.item(1)
        speed = math.hypot(vx, vy)
        if speed > 0.0:
            ahead_m = speed * (speed / (2.0 * p["MPC_ACC_HOR"]) + _BRAKING_DELAY_S)
            target[0] += ahead_m * vx / speed
            target[1] += ahead_m * vy / speed
        self.move_to(t_s, target)

    def start_descent(self, x_W_m: float, y_W_m: float) -> None:
        """Land at (x, y) with PX4's descent profile, planned (see the module docstring)."""
        p, ref, t = self.params, self.commander.reference, self.now_us * 1e-6
        if ref.is_streaming_position:
            ref.hold_position(t)
        fast, slow = p["MPC_Z_VEL_MAX_DN"], p["MPC_LAND_SPEED"]
        home_z = float(self.state["navigator"]["home_p_W_m"][2])
        high, low = home_z + max(p["MPC_LAND_ALT1"], p["MPC_LAND_ALT2"]), home_z + p["MPC_LAND_ALT2"]
        R, start = rot_z(heading_rad(ref.target_orientation)), ref.target_position    # land level
        ground = np.array([x_W_m, y_W_m, LAND_TARGET_Z_W_M])
        transition_s = 2.0 * (high - low) / (fast + slow)    # the speed change's time over its span
        end_fast = high - 0.5 * fast * transition_s          # where the fast part would come to rest
        if fast > slow and transition_s > 0.0 and start[2] > end_fast:
            # The fast part decelerates to rest at end_fast while the slow part accelerates from where
            # the deceleration starts, over the same time: their sum slows from fast to slow between
            # MPC_LAND_ALT1 and MPC_LAND_ALT2, and is the slow speed below.
            first = np.array([x_W_m, y_W_m, end_fast])
            a_fast = min(p["MPC_ACC_DOWN_MAX"], S_ACC_PEAK * fast / transition_s)
            ref.set_limits(v_max_mps=fast, a_max_mps2=a_fast)
            end_s = ref.queue_pose(t, first, R)
            slowing_s = RestToRestProfile(float(np.linalg.norm(first - start)), fast, a_fast).t_accel_s
            ref.set_limits(v_max_mps=slow, a_max_mps2=min(p["MPC_ACC_DOWN_MAX"], S_ACC_PEAK * slow / slowing_s))
            ref.queue_pose(end_s - slowing_s, ground, R)
        else:
            ref.set_limits(v_max_mps=slow, a_max_mps2=p["MPC_ACC_DOWN_MAX"])
            ref.queue_pose(t, ground, R)
        self._descending = True

    # ----------------------------------------------------------------- commands

    def manual_control(self, sticks: ManualControl, source: str) -> CommandResult:
        """A manual control input (MANUAL_CONTROL: source "mavlink"; RC_CHANNELS_OVERRIDE: "rc")."""
        reason = self.manual.offer(sticks, source, self.now_us)
        if reason:
            return self.refuse(Outcome.DENIED, f"Manual control refused: {reason}")
        return ACCEPTED

    def gcs_heartbeat(self) -> None:
        """A ground station's heartbeat arrived (the GCS connection's proof of life)."""
        self.failsafes.gcs_heartbeat(self.now_us)

    def set_home(self, lat_deg: float | None = None, lon_deg: float | None = None, alt_amsl_m: float | None = None,
                 yaw_rad: float | None = None) -> CommandResult:
        """MAV_CMD_DO_SET_HOME: here (no coordinates), or at a global position (all three finite)."""
        if not self.params["COM_HOME_EN"]:
            return self.refuse(Outcome.DENIED, "Set home denied: COM_HOME_EN is 0")
        if lat_deg is None and lon_deg is None and alt_amsl_m is None:
            self._manual_home = False
            self._set_home(self.position_W_m, self.heading_rad)
        else:
            values = (lat_deg, lon_deg, alt_amsl_m)
            if any(v is None or not math.isfinite(v) for v in values) or abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0:
                return self.refuse(Outcome.DENIED, f"Set home denied: position {values} not finite or out of range")
            p = self.local(GlobalPosition(lat_deg, lon_deg, alt_amsl_m, AltitudeReference.AMSL))
            self._manual_home = True
            self._set_home(p, self.state["navigator"]["home_yaw_rad"] if yaw_rad is None else yaw_rad)
        home = self.home_W_m
        self.emit(EventKind.INFO, Severity.INFO, f"Home set: {home[0]:.1f} m north, {-home[1]:.1f} m east, "
                                                 f"{self.home_altitude_amsl_m:.1f} m above sea level")
        return ACCEPTED

    def start_mission(self, first_seq: int | None) -> CommandResult:
        """MAV_CMD_MISSION_START: from item first_seq (None: the current one), in AUTO.MISSION, armed."""
        if not self.mission.available():
            return self.refuse(Outcome.DENIED, "Mission start denied! No valid mission")
        if first_seq is not None:
            count = self.plans.count(PlanKind.MISSION)
            if not 0 <= first_seq < count:
                return self.refuse(Outcome.DENIED,
                                   f"Mission start denied: no item {first_seq} (the mission has {count})")
            self.plans.set_current(first_seq)
        for result in (self.commander.set_mode(FlightMode.MISSION), self.commander.arm()):
            if not result.accepted:
                return CommandResult(Outcome.TEMPORARILY_REJECTED, result.reason)
        return ACCEPTED

    def reposition(self, x_W_m: float, y_W_m: float, z_W_m: float, speed_mps: float, yaw_rad: float) -> CommandResult:
        """MAV_CMD_DO_REPOSITION in the local frame, NaN where not given: to (x, y) at z (NaN: the
        present altitude); without x, y, a new altitude and/or heading where the vehicle is going;
        nothing given: stop. At speed_mps (not > 0: cruise) and heading yaw_rad (NaN: facing the
        target). Switches to AUTO.LOITER; flown only in the air."""
        entering_hold = self.commander.mode is not FlightMode.HOLD
        if entering_hold:
            result = self.commander.set_mode(FlightMode.HOLD)         # in the air: Hold's stop point
            if not result.accepted:
                return result
        ref, t = self.commander.reference, self.now_us * 1e-6
        if not self.flying:
            self.emit(EventKind.INFO, Severity.INFO, "Reposition ignored: not flying")
            return ACCEPTED
        if all(math.isnan(v) for v in (x_W_m, y_W_m, z_W_m, yaw_rad)):
            if not entering_hold:
                self.hold_here(t)           # PX4's pause: Hold's stop point, as entering Hold has
            return ACCEPTED
        target = ref.target_position
        if not (math.isnan(x_W_m) or math.isnan(y_W_m)):
            target[:2] = x_W_m, y_W_m
        if not math.isnan(z_W_m):
            target[2] = z_W_m
        if np.linalg.norm(target - self.home_W_m) > self.params["REF_POS_MAX"]:
            return self.refuse(Outcome.DENIED,
                               f"Reposition refused: beyond REF_POS_MAX = {self.params['REF_POS_MAX']:g} m")
        if self.breach(target) is not Breach.NONE:
            self.emit(EventKind.REFUSED, Severity.CRITICAL, "Reposition is outside geofence")
            return ACCEPTED
        heading = self.facing(target, heading_rad(ref.target_orientation)) if math.isnan(yaw_rad) else yaw_rad
        self.turn_to(t, rot_z(heading))
        self.move_to(t, target, speed_mps if speed_mps > 0.0 else None)
        return ACCEPTED

    def change_speed(self, speed_mps: float, ground_speed: bool) -> CommandResult:
        """MAV_CMD_DO_CHANGE_SPEED (or the mission item): a cruise speed > 0, else back to
        MPC_XY_CRUISE; a ground speed > 0 applies to the move under way at once, even to one that
        was given its own speed (PX4's FlightModeManager), any other from the next move."""
        self._cruise_mps = speed_mps if speed_mps > 0.0 else None
        if ground_speed and speed_mps > 0.0:
            self._move_speeds = (None, self._move_speeds[1])
            self._replan()
        return ACCEPTED

    # ----------------------------------------------------------------- internals

    def _activate(self, mode: FlightMode) -> None:
        t = self.now_us * 1e-6
        ref = self.commander.reference
        if mode is FlightMode.TAKEOFF:
            ref.set_limits(v_max_mps=min(self.params["MPC_TKO_SPEED"], self.params["MPC_Z_VEL_MAX_UP"]))
        elif mode is FlightMode.LAND:
            p = self.position_W_m
            self.start_descent(float(p[0]), float(p[1]))
        elif mode is FlightMode.MISSION:
            self.mission.activate(self.now_us)
        elif mode is FlightMode.RTL:
            self.rtl.activate(self.now_us)
        elif mode is FlightMode.ORBIT:
            self.orbit.activate(self.now_us)
        elif mode in MANUAL_MODES:
            ref.hold_position(t)               # as the commander brakes for POSITION, for ALTITUDE too
            ref.hold_orientation(t)
            self._manual_flight.activate(ref, t, self.heading_rad)

    def _leave(self, mode: FlightMode) -> None:
        self._descending = False
        if mode is FlightMode.RTL:
            self.rtl.reset()
        elif mode is FlightMode.ORBIT:
            self.orbit.reset()
        elif mode is FlightMode.MISSION:
            self.mission.left()

    def _replan(self) -> None:
        """The move under way at the present speeds (its own, if it was given them): one cruising,
        or speeding up to less than the new speed, changes speed smoothly (Retargetable.change_speed);
        any other brakes and is planned again from where it stops, but not once it is slowing down
        to its end within them (replanned, its last centimetres would be a new move at full
        acceleration); a braking alone (a hold) has nothing to change."""
        ref, t = self.commander.reference, self.now_us * 1e-6
        v, speed_xy = self._reference_v_W_mps, self._horizontal_speed(self._move_speeds[0])
        if ref.is_slowing_to_rest(t) and math.hypot(v.item(0), v.item(1)) <= speed_xy:
            return
        if (self.commander.mode in (FlightMode.HOLD, FlightMode.MISSION, FlightMode.RTL) and self.flying
                and not self._descending and not ref.is_streaming_position and ref.has_position_move(t)):
            target = ref.target_position
            v_max, a_max = self._auto_limits(target - self._reference_p_W_m, *self._move_speeds)
            if ref.change_speed(t, v_max, a_max):
                ref.set_limits(v_max_mps=v_max, a_max_mps2=a_max)
                return
            ref.hold_position(t)
            self.move_to(t, target, *self._move_speeds)

    def _on_param_changed(self, name: str, _value: float) -> None:
        if name in _PARAMS_REPLANNING:
            self._replan()       # PX4's flight tasks read the speeds on every update

    def _track_arming(self) -> None:
        armed = self.commander.armed
        if armed and not self._was_armed:
            if self.params["COM_HOME_EN"] and not self._manual_home:
                self._set_home(self.position_W_m, self.heading_rad)
            self.mission.on_arming()
            self.failsafes.on_arming()
        elif self._was_armed and not armed:
            self.failsafes.on_disarm()
        elif not armed and self.params["COM_HOME_EN"] and not self._manual_home:
            self._follow_the_landed_vehicle()
        self._was_armed = armed

    def _follow_the_landed_vehicle(self) -> None:
        """PX4's HomePosition::update: disarmed on the ground, home moves to the vehicle once it is
        farther than max(2 eph, 1 m) horizontally or max(2 epv, 1.5 m) vertically (it landed
        elsewhere, or was carried)."""
        status = self.state["estimator"]["status"]
        if self.commander.landed_state is not LandedState.ON_GROUND or not status["horizontal_valid"]:
            return
        d = self.position_W_m - self.home_W_m
        if (math.hypot(float(d[0]), float(d[1])) > max(2.0 * float(status["pos_horiz_accuracy_m"]), 1.0)
                or abs(float(d[2])) > max(2.0 * float(status["pos_vert_accuracy_m"]), 1.5)):
            self._set_home(self.position_W_m, self.heading_rad)

    def _set_home(self, p_W_m: np.ndarray, yaw_rad: float) -> None:
        record = self.state["navigator"]
        record["home_p_W_m"], record["home_yaw_rad"], record["home_time_us"] = p_W_m, yaw_rad, self.now_us
