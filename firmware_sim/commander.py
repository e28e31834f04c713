"""The commander: flight modes, arming, take-off and landing, failsafes (PX4's commander and
navigator, for this vehicle). It reads the board's estimate, writes the reference and what
drives the rotors, and never touches the plant.

Phases (what drives the rotors) and their transitions; `step` decides them at the commander's
rate, commands (arm, modes, take-off, land) act when they arrive:

    DISARMED --arm--> IDLE                  prearm checks pass, the mode can run (or forced)
    IDLE --TAKEOFF, or OFFBOARD wanting air--> SPINUP   ramp idle -> hover over MOT_SPINUP_T
    IDLE --COM_DISARM_LAND after landing, MOT_SPINUP_T + COM_DISARM_PRFLT after arming--> DISARMED
    SPINUP --ramp done--> FLYING            the law starts from the ramp's speeds, at rest here
    FLYING --touchdown held 0.2 s--> SPINDOWN    any mode but TAKEOFF; ramp the speeds -> idle in 0.5 s
    SPINDOWN --ramp done--> IDLE            "Landed"
    any armed --disarm (forced in the air)--> DISARMED
    any armed --crash, flight termination--> DISARMED   crashed / terminated until a reboot

Modes: HOLD brakes and holds PX4's stop point (Navigator.hold_here), POSITION where it stops;
TAKEOFF climbs to its altitude, reached within NAV_MC_ALT_RAD below it (PX4's), then HOLD holds
that altitude; LAND descends; OFFBOARD flies streamed setpoints (offboard.OffboardInput);
TRAJECTORY flies a PoseTrajectory queued on the reference (the paper's simulations). Disarmed, any
mode may be selected, and arming needs it to be able to run; armed, one that cannot run is refused
(PX4's rule). Requesting the mode flown again takes over from a failsafe, as any mode request. What
the automatic and manual modes fly (takeoff and landing speeds, MISSION, RTL, ORBIT, POSITION and
ALTITUDE with sticks, reposition), home and the failsafes (offboard, GCS and manual control loss,
geofence, battery) are the navigator's (firmware_sim.navigator), which the hooks marked "navigator"
call.
An actuator failed (firmware_sim.failures): the allocation goes on without it (CA_FAILURE_MODE 1);
without a rotor only the heading stays free, tilted as the three-rotor hover needs (reference
constrain_tilt), and COM_ACT_FAIL_ACT acts (PX4's: 0 nothing, 1 hold, 2 land, 3 return, 4
terminate); two rotors out: land, attitude first; the estimate lost in flight: land. A crash
(impact, tipped over) disarms until a reboot; a state the tick cannot take (the law's output not
finite, the plant out of range) terminates the flight. These come first: the navigator's
failsafes then only warn.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import numpy as np

from controller import law
from controller.reference import Retargetable
from controller.reference_parts import MotionLimits
from controller.rotations import quat_to_rot, tilt_angle
from controller.trajectories import PoseTrajectory
from controller.vehicle_model import SPIN_DIRECTION, hover_rotor_speed_radps
from firmware_sim import actuators, failure_detector
from firmware_sim.failures import ActuatorFailure, FailureMonitor
from firmware_sim.api import (ACCEPTED, CommandResult, EventKind, FastEnum, FlightMode, LandedState, Outcome,
                              PositionSetpoint, AttitudeSetpoint, Severity)
from firmware_sim.offboard import OffboardInput, check_attitude, check_position, incomplete_axes, retarget_position
from firmware_sim.records import field_view
from firmware_sim.state import DRIVE_DISARMED, DRIVE_IDLE, DRIVE_LAW, DRIVE_RAMP

if TYPE_CHECKING:
    from firmware_sim.navigator import Navigator


class Phase(FastEnum):
    """What drives the rotors, beneath the flight mode."""

    DISARMED = "disarmed"
    IDLE = "idle"
    SPINUP = "spinup"
    FLYING = "flying"
    SPINDOWN = "spindown"


#: The commander's rate [Hz]: the largest divisor of the tick rate up to this (PX4's land
#: detector runs at 50 Hz).
COMMANDER_MAX_HZ = 50
_LANDED_SPEED_MPS = 0.05            # touchdown: vertical speed below this ...
_LANDED_LAG_M = 0.1                 # ... while the reference is this far below the vehicle ...
_LANDED_TIME_S = 0.2                # ... for this long
_SPINDOWN_TIME_S = 0.5
_MAX_LEVEL_TILT_RAD = math.radians(10.0)    # pre-arm: attitude within this of level
_NEAR_GROUND_M = 0.5                # the tipped-over check: the estimate within this of the ground
_FAIL_ACTIONS = {1: "HOLD", 2: "LAND", 3: "RTL", 4: "TERMINATE"}       # COM_ACT_FAIL_ACT
#: Modes that may not arm (PX4's mode_req_prevent_arming); disarming leaves them for the last other
#: mode entered, but not a take-off (PX4's _nav_state_after_disarming).
_ARMING_PREVENTED = frozenset({FlightMode.RTL, FlightMode.LAND, FlightMode.ORBIT})
_NOT_KEPT_AFTER_DISARM = _ARMING_PREVENTED | {FlightMode.TAKEOFF, FlightMode.TRAJECTORY}


_MODE_CODE = {mode: i for i, mode in enumerate(FlightMode)}
_PHASE_CODE = {phase: i for i, phase in enumerate(Phase)}


def commander_hz(tick_hz: int) -> int:
    return max(rate for rate in range(1, COMMANDER_MAX_HZ + 1) if tick_hz % rate == 0)


class Commander:
    """The vehicle logic of one board: `state` is the board's BOARD_STATE record (read the
    estimate, write the drive and the law's start), `emit(kind, severity, text)` reports."""

    def __init__(self, params, state: np.void, model: Callable[[], np.void],
                 emit: Callable[[EventKind, Severity, str], None], refuse: Callable[[Outcome, str], CommandResult],
                 count: Callable[[str], None]) -> None:
        self.params = params
        self._s = state
        self._time_us = field_view(state, "time_us")
        self._p_W_m, self._v_W_mps = field_view(state, "estimate.p_W_m"), field_view(state, "estimate.v_W_mps")
        self._reference_p_W_m = field_view(state, "reference.p_W_m")
        self._model = model
        self._emit = emit
        self._refuse = refuse
        self._count = count
        self.mode = FlightMode.HOLD
        self._mode_after_disarm = FlightMode.HOLD
        self.phase = Phase.DISARMED
        self.failsafe = False
        self.offboard = OffboardInput(params)
        self._incomplete_said = ""           # the last incomplete offboard setpoint's reason, said once
        self._tilt_constraint: np.ndarray | None = None
        self.reference = self._reference_here()
        self._phase_start_us = 0
        self._armed_at_us: int | None = None
        self.takeoff_time_us: int | None = None        # PX4's vehicle_status.takeoff_time, since arming
        self._landed_at_us: int | None = 0
        self._landing_candidate_us: int | None = None
        self._takeoff_altitude_m = 0.0
        self.failures = FailureMonitor(params, state, model)
        self.crashed = False
        self._estimate_lost = False                 # the estimator's validity lost, its failsafe taken
        self.terminated = False
        self._failure_mode: FlightMode | None = None    # the mode an actuator failure chose
        self._synced: tuple = ()
        self.navigator: Navigator           # navigator: attached by the vehicle

    # ----------------------------------------------------------------- status

    @property
    def now_us(self) -> int:
        return self._time_us.item()

    @property
    def armed(self) -> bool:
        return self.phase is not Phase.DISARMED

    @property
    def in_air(self) -> bool:
        """Whether the commander holds the vehicle in the air: the law flies it (PX4's land
        detector's not landed; a disarmed vehicle is landed to it)."""
        return self.phase is Phase.FLYING

    @property
    def armed_time_us(self) -> int | None:
        """When the vehicle armed [us, the board's clock]; None while disarmed."""
        return self._armed_at_us

    @property
    def landed_state(self) -> LandedState:
        """As PX4 reports it (EXTENDED_SYS_STATE): ON_GROUND while the land detector has it landed
        (every phase but FLYING, the spin-up included); in the air TAKEOFF or LANDING while an
        automatic take-off or landing flies (a manual descent is IN_AIR), else IN_AIR."""
        if self.phase is not Phase.FLYING:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF or self.navigator.auto_takeoff:            # navigator
            return LandedState.TAKEOFF
        if self.mode is FlightMode.LAND or self.navigator.auto_landing:               # navigator
            return LandedState.LANDING
        return LandedState.IN_AIR

    def prearm_check(self) -> str:
        """'' when the vehicle may arm, else the reason it may not."""
        p = self.params
        if self._s["status"]["calibrating"]:
            return "calibrating"                        # every arming path: a mission start's too
        if self.crashed or self.terminated:
            what = "crashed" if self.crashed else "flight terminated"
            return f"{what}: reboot the vehicle (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) to arm again"
        if failure_detector.any_failed(self._s["fd"]):
            return "an actuator failed in flight: reboot the vehicle to arm again"
        if not p["MOT_W_MIN"] < p["MOT_W_REST"] < p["MOT_W_MAX"] <= p["ESC_W_MAX_HW"]:
            return "rotor speeds: need MOT_W_MIN < MOT_W_REST < MOT_W_MAX <= ESC_W_MAX_HW"
        hover = hover_rotor_speed_radps(self._model())
        if not p["MOT_W_MIN"] < hover < p["MOT_W_MAX"]:
            return f"hover speed {hover:.0f} rad/s outside MOT_W_MIN..MOT_W_MAX"
        faults = actuators.fault_lines(self._s["esc"], self._s["servo"])
        if faults:
            return "actuator fault: " + "; ".join(faults)
        silent = self.failures.silent_sensors()
        if silent:
            return "no data from the " + ", ".join(silent)
        moving = self.failures.not_at_rest()
        if moving:
            return moving
        if tilt_angle(self._s["estimate"]["q_WB"]) > _MAX_LEVEL_TILT_RAD:
            return "attitude not level"
        if self.mode in _ARMING_PREVENTED:
            return "Mode not suitable for arming"
        missing = self._mode_requirement(self.mode)
        if missing:
            return f"{self.mode.value.capitalize()} mode not available: {missing}"
        return self.navigator.prearm_check()                                          # navigator

    # ----------------------------------------------------------------- commands

    def arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return ACCEPTED
        reason = self.navigator.sticks_refuse_arming() or self.prearm_check()        # navigator
        if reason and not force:
            return self._refuse(Outcome.DENIED, f"Arming denied: {reason}")
        self._set_phase(Phase.IDLE)
        self._armed_at_us = self.now_us
        self._landed_at_us = None
        self.failsafe = False
        self._emit(EventKind.ARMED, Severity.INFO, "Armed" + (" (forced)" if force else ""))
        return ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return ACCEPTED
        if self.phase in (Phase.SPINUP, Phase.FLYING, Phase.SPINDOWN) and not force:
            return self._refuse(Outcome.DENIED, "Disarming denied: in flight (land first, or force)")
        self._disarm("Disarmed" + (" (forced)" if force else ""))
        return ACCEPTED

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """Switch to `mode`. Armed, only to a mode that can run now; disarmed, to any (PX4's
        "always allow mode change while disarmed": arming then needs the mode to be able to run)."""
        if mode is self.mode:
            self.navigator.mode_reselected()                                          # navigator
            return ACCEPTED
        missing = self._mode_requirement(mode) if self.armed else ""
        if missing:
            text = (f"Offboard denied: {missing}" if mode is FlightMode.OFFBOARD
                    else f"Switching to {mode.value.capitalize()} is currently not available: {missing}")
            return self._refuse(Outcome.TEMPORARILY_REJECTED, text)
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(None)
        if mode is FlightMode.LAND:
            return self.land()
        if mode is FlightMode.TRAJECTORY:
            return self._refuse(Outcome.DENIED, "Trajectory mode: give the vehicle a trajectory to follow")
        self._enter_mode(mode)
        return ACCEPTED

    def takeoff(self, altitude_m: float | None = None) -> CommandResult:
        """TAKEOFF to altitude_m [m, z in W] (None or not finite: MIS_TAKEOFF_ALT above the
        vehicle), never down to it (PX4's Takeoff::set_takeoff_position). Disarmed, it selects the
        mode, and arming takes off."""
        p = self.params
        z = self._p_W_m.item(2)
        default = altitude_m is None or not math.isfinite(altitude_m)
        asked = z + p["MIS_TAKEOFF_ALT"] if default else altitude_m
        altitude = max(asked, z)
        if not 0.2 <= altitude <= p["REF_POS_MAX"]:
            where = " (the vehicle is on the ground)" if asked < z else ""
            return self._refuse(Outcome.DENIED, f"Takeoff denied: altitude {asked:g} m out of range{where}")
        if default:
            self._emit(EventKind.INFO, Severity.INFO, f"Using default takeoff altitude: {p['MIS_TAKEOFF_ALT']:.1f} m")
        elif altitude_m < z:
            self._emit(EventKind.INFO, Severity.CRITICAL, "Already higher than takeoff altitude")
        self._takeoff_altitude_m = altitude
        self._enter_mode(FlightMode.TAKEOFF)
        if self.phase is Phase.FLYING:
            retarget_position(self.reference, self.now_us * 1e-6,
                              np.array([*self.reference.target_position[:2], altitude]))
        return ACCEPTED

    def land(self) -> CommandResult:
        if self.mode is FlightMode.LAND:
            self.navigator.mode_reselected()                                          # navigator
        else:
            self._enter_mode(FlightMode.LAND)
        return ACCEPTED

    def follow(self, trajectory: PoseTrajectory) -> None:
        """Fly `trajectory` from now in TRAJECTORY mode, from wherever the vehicle is (it should
        be at the first waypoint, in the air: see start_flying)."""
        self.reference = trajectory.reference(self.now_us * 1e-6)[0]
        if self._tilt_constraint is not None:
            self.reference.constrain_tilt(self.now_us * 1e-6, self._tilt_constraint)
        self._enter_mode(FlightMode.TRAJECTORY)

    def start_flying(self, w: np.ndarray) -> None:
        """Flying where the estimate says the vehicle is (in the air, at rest), armed, the law
        running from w (4,) [rad^2/s^2] and the tilts at zero (the paper's start)."""
        s = self._s
        law.start(s["control"], np.asarray(w, dtype=float), np.zeros(4))
        failure_detector.follow(s["fd"], s["esc"], s["servo"])
        s["drive"]["mode"] = DRIVE_LAW
        self.phase = Phase.FLYING
        self._armed_at_us = self.takeoff_time_us = self.now_us
        self._landed_at_us = None
        self.reference = self._reference_here()

    def set_position_setpoint(self, sp: PositionSetpoint) -> CommandResult:
        """Validate and store a position target; flown in OFFBOARD, proof of life in every mode."""
        reason = check_position(sp, self.params)
        if reason:
            return self._refuse(Outcome.DENIED, f"Setpoint refused: {reason}")
        incomplete = incomplete_axes(sp) if self.mode is FlightMode.OFFBOARD else ""
        if incomplete and incomplete != self._incomplete_said:        # said once, not 20 times a second
            self._emit(EventKind.REFUSED, Severity.WARNING, f"Offboard setpoint: {incomplete}: stop and wait")
        self._incomplete_said = incomplete
        self.offboard.position, self.offboard.position_us = sp, self.now_us
        if self.mode is FlightMode.OFFBOARD and self.phase is Phase.FLYING:
            self.offboard.apply_position(self.reference, self.now_us, self._s)
        return ACCEPTED

    def set_attitude_setpoint(self, sp: AttitudeSetpoint) -> CommandResult:
        """Validate and store an attitude target (tracked while fresh, independently of position)."""
        reason = check_attitude(sp, self.params)
        if reason:
            return self._refuse(Outcome.DENIED, f"Attitude setpoint refused: {reason}")
        self.offboard.attitude, self.offboard.attitude_us = sp, self.now_us
        if self.mode is FlightMode.OFFBOARD and self.phase is Phase.FLYING:
            self.offboard.apply_attitude(self.reference, self.now_us, self._s, self._model())
        return ACCEPTED

    def sync_status(self) -> None:
        """The board's status record from the commander's state: after a command, and every step
        where something changed or the pre-arm checks may have (disarmed)."""
        failsafe = self.failsafe or self.navigator.failsafe_active                    # navigator
        landed_state = self.landed_state
        manual = self.navigator.manual.sticks(self.now_us) is not None                # navigator
        unset = self.offboard.position_unset(self.now_us) if (
            self.mode is FlightMode.OFFBOARD and self.phase is Phase.FLYING) else (False, False, False)
        key = (self.mode, self.phase, landed_state, failsafe, self.crashed, self.terminated, manual, unset)
        if key == self._synced and self.armed:
            return
        self._synced = key
        status = self._s["status"]
        status["armed"], status["failsafe"], status["manual_control"] = self.armed, failsafe, manual
        status["crashed"], status["terminated"] = self.crashed, self.terminated
        status["mode"], status["phase"] = _MODE_CODE[self.mode], _PHASE_CODE[self.phase]
        status["landed_state"], status["position_unset"] = landed_state.value, unset
        status["prearm_ok"] = self.armed or not self.prearm_check()

    # ----------------------------------------------------------------- the periodic logic

    def step(self, now_us: int) -> None:
        """The commander's decisions at its rate (see the module docstring)."""
        self._handle_failures(now_us)
        self._decide(now_us)
        self.sync_status()

    def _decide(self, now_us: int) -> None:
        self.navigator.step(now_us)                                                   # navigator
        phase = self.phase
        if phase is Phase.IDLE:
            offboard_climb = (self.mode is FlightMode.OFFBOARD
                              and self.offboard.wants_air(now_us, self._s, self._model()))
            if self.mode is FlightMode.TAKEOFF or offboard_climb or self.navigator.wants_air():   # navigator
                self._set_phase(Phase.SPINUP)
            elif self._landed_at_us is not None:
                limit = self.params["COM_DISARM_LAND"]
                if self.navigator.mission_in_progress():                                  # navigator
                    self._landed_at_us = now_us            # PX4: no auto-disarm while a mission is in progress
                elif limit > 0 and now_us - self._landed_at_us >= limit * 1e6:
                    self._disarm("Disarmed after landing")
            elif self._armed_at_us is not None:
                # PX4 gives the spool-up time (COM_SPOOLUP_TIME; here MOT_SPINUP_T) on top.
                limit = self.params["COM_DISARM_PRFLT"]
                wait_s = limit + self.params["MOT_SPINUP_T"]
                if limit > 0 and now_us - self._armed_at_us >= wait_s * 1e6:
                    self._disarm(f"Disarmed: no take-off within {wait_s:g} s of arming")
        elif phase is Phase.SPINUP:
            if now_us - self._phase_start_us >= self.params["MOT_SPINUP_T"] * 1e6:
                self._hand_over_to_law()
        elif phase is Phase.FLYING:
            self._flying(now_us)
        elif phase is Phase.SPINDOWN:
            if now_us - self._phase_start_us >= _SPINDOWN_TIME_S * 1e6:
                self._set_phase(Phase.IDLE)
                self._landed_at_us = now_us
                self._emit(EventKind.LANDED, Severity.INFO, "Landed")

    def _flying(self, now_us: int) -> None:
        if self.mode is FlightMode.TAKEOFF:
            # Reached below its altitude, as PX4's; Hold then holds the altitude, not where it is.
            if self.navigator.takeoff_reached(self._takeoff_altitude_m):                 # navigator
                self._emit(EventKind.TAKEOFF, Severity.INFO, f"Takeoff complete at {self._p_W_m.item(2):.2f} m")
                self._enter_mode(FlightMode.HOLD, hold_here=False)
        else:           # PX4's land detector watches in every mode: an offboard descent lands too
            z = self._p_W_m.item(2)
            lag = z - self._reference_p_W_m.item(2)
            if abs(self._v_W_mps.item(2)) < _LANDED_SPEED_MPS and lag > _LANDED_LAG_M and z < 0.2:
                if self._landing_candidate_us is None:
                    self._landing_candidate_us = now_us
                elif now_us - self._landing_candidate_us >= _LANDED_TIME_S * 1e6:
                    self._set_phase(Phase.SPINDOWN)
            else:
                self._landing_candidate_us = None

    def _handle_failures(self, now_us: int) -> None:
        for text in self.failures.clipping(now_us):
            self._emit(EventKind.FAULT, Severity.CRITICAL, text)
        on_ground = self.phase is not Phase.FLYING or self._p_W_m.item(2) < _NEAR_GROUND_M
        crash = self.failures.crash(self.armed and on_ground)
        if crash and not self.crashed:
            self.crashed = True
            self._failsafe(EventKind.CRASH, f"Crash detected: {crash}")
            if self.armed:
                self._disarm("Disarmed: crashed")
            return
        invalid = self.failures.invalid()
        if invalid and self.armed:
            self.terminate(invalid)
        if self.phase is Phase.FLYING:
            for failure in self.failures.new_actuator_failures():
                self._on_actuator_failure(failure, now_us)
        lost = self.failures.estimate_lost()
        if lost and self.phase is Phase.FLYING and not self._estimate_lost:
            # PX4's mode fallback without a position or height: descend on what is left.
            self._failsafe(EventKind.FAILSAFE, f"{lost}: descending")
            self._enter_failure_mode(FlightMode.LAND)
        self._estimate_lost = bool(lost)

    def _on_actuator_failure(self, failure: ActuatorFailure, now_us: int) -> None:
        """A failed actuator: what the vehicle can still do, and COM_ACT_FAIL_ACT."""
        stopped = self.failures.stopped_rotors()
        if self.params["CA_FAILURE_MODE"] != 1:
            self._failsafe(EventKind.FAILSAFE, f"{failure.text}: not compensated (CA_FAILURE_MODE 0)")
        elif failure.what == "rotor" and len(stopped) >= 2:
            self._failsafe(EventKind.FAILSAFE, f"{failure.text}: {len(stopped)} rotors out, attitude cannot be "
                                               "held: descending")
            self._enter_failure_mode(FlightMode.LAND)
            return
        elif failure.what == "rotor" and stopped == [failure.index]:
            hover = self.failures.three_rotor_tilt(failure.index)
            if hover is None:
                self._failsafe(EventKind.FAILSAFE, f"{failure.text}: no hover on three rotors: descending")
                self._enter_failure_mode(FlightMode.LAND)
                return
            self._tilt_constraint, tilt_rad = hover
            self.reference.constrain_tilt(now_us * 1e-6, self._tilt_constraint)
            self._failsafe(EventKind.FAILSAFE, f"{failure.text}: flying on three rotors, tilted "
                                               f"{math.degrees(tilt_rad):.1f} deg, heading free")
        else:
            self._failsafe(EventKind.FAILSAFE, f"{failure.text}: flying without it")
        action = _FAIL_ACTIONS.get(int(self.params["COM_ACT_FAIL_ACT"]))
        if action == "TERMINATE":
            self.terminate(failure.text)
        elif action is not None:
            self._enter_failure_mode(FlightMode[action])

    def _enter_failure_mode(self, mode: FlightMode) -> None:
        if self.mode is not mode:
            self._enter_mode(mode)
        self._failure_mode = mode

    @property
    def overrides_failsafes(self) -> bool:
        """Whether a crash, a flight termination or an actuator failure's action (until another mode
        is picked) decides what the vehicle does: the navigator's failsafes then only warn."""
        return self.crashed or self.terminated or (self._failure_mode is not None and self.mode is self._failure_mode)

    def terminate(self, reason: str) -> None:
        """Flight termination (PX4's): the outputs off wherever the vehicle is; it falls."""
        self.terminated = True
        self._failsafe(EventKind.FAILSAFE, f"Flight termination: {reason}")
        if self.armed:
            self._disarm("Disarmed: flight terminated")

    def terminate_flight(self) -> CommandResult:
        """MAV_CMD_DO_FLIGHTTERMINATION as PX4's commander takes it: armed, terminate (the vehicle
        falls, and stays terminated until a reboot); disarmed, DENIED."""
        if not self.armed:
            return self._refuse(Outcome.DENIED, "Flight termination denied: not armed")
        self.terminate("commanded")
        return ACCEPTED

    def reboot(self) -> CommandResult:
        """The firmware restarts (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN): what it knew of crashes,
        terminations and failed actuators is gone; the simulated vehicle stays as it is (injected
        faults and all)."""
        if self.armed:
            return self._refuse(Outcome.DENIED, "Reboot denied: disarm first")      # PX4's answer
        s = self._s
        self.crashed = self.terminated = self.failsafe = False
        s["fd"]["rotor_failed"], s["fd"]["servo_failed"] = 0, 0
        s["control"]["rotor_locked"], s["control"]["tilt_locked"] = 0, 0
        failure_detector.follow(s["fd"], s["esc"], s["servo"])
        self.failures.reset(self.now_us)
        self._tilt_constraint = self._failure_mode = None
        self.mode = self._mode_after_disarm = FlightMode.HOLD
        self.reference = self._reference_here()
        self.navigator.reboot()                                                       # navigator
        self._emit(EventKind.INFO, Severity.NOTICE, "Rebooted")
        return ACCEPTED

    def _failsafe(self, kind: EventKind, text: str) -> None:
        self.failsafe = True
        self._count("failsafes")
        self._emit(kind, Severity.EMERGENCY, text)

    # ----------------------------------------------------------------- transitions

    def _mode_requirement(self, mode: FlightMode) -> str:
        """'' if `mode` can run now, else what it lacks."""
        if mode is FlightMode.OFFBOARD and not self.offboard.streaming(self.now_us):
            return "no setpoints streaming (send setpoints first)"
        return self.navigator.mode_unavailable(mode)                                  # navigator

    def _enter_mode(self, mode: FlightMode, hold_here: bool = True) -> None:
        """Enter `mode`; HOLD and POSITION stop where the vehicle can (hold_here), or keep the
        reference's target (a take-off's altitude)."""
        previous = self.mode
        self.mode = mode
        if mode not in _NOT_KEPT_AFTER_DISARM:
            self._mode_after_disarm = mode
        if mode is not self._failure_mode:
            self._failure_mode = None
        flying = self.phase is Phase.FLYING
        t = self.now_us * 1e-6
        if mode in (FlightMode.HOLD, FlightMode.POSITION) and flying and hold_here:
            if mode is FlightMode.HOLD:
                self.navigator.hold_here(t)                                           # navigator
            else:
                self.reference.hold_position(t)
            self.reference.hold_orientation(t)
        if mode is FlightMode.LAND and flying:
            self._landing_candidate_us = None
        if mode is not FlightMode.LAND:
            self.reference.set_limits(v_max_mps=self.params["REF_VEL_MAX"])
        if mode is FlightMode.OFFBOARD and flying:
            # Fly to the setpoints already streaming, not only to the next ones.
            self.offboard.apply_fresh(self.reference, self.now_us, self._s, self._model())
        self._emit(EventKind.MODE_CHANGED, Severity.INFO, f"Mode {previous.value} -> {mode.value}")
        self.navigator.enter(previous, mode)                                          # navigator

    def _set_phase(self, phase: Phase) -> None:
        """Enter a phase and set what drives the rotors in it."""
        drive, cmd = self._s["drive"], self._s["commands"]
        self.phase = phase
        self._phase_start_us = self.now_us
        if phase is Phase.IDLE:
            drive["mode"] = DRIVE_IDLE
            drive["idle_speed_radps"] = self.params["MOT_W_IDLE"]
        elif phase in (Phase.SPINUP, Phase.SPINDOWN):
            drive["mode"] = DRIVE_RAMP
            drive["ramp_from_radps"] = cmd["rotor_speed_radps"]
            drive["ramp_tilt_from_rad"] = cmd["tilt_rad"]
            drive["ramp_start_us"] = self.now_us
            if phase is Phase.SPINUP:
                drive["ramp_to_radps"] = hover_rotor_speed_radps(self._model()) * SPIN_DIRECTION
                drive["ramp_duration_s"] = self.params["MOT_SPINUP_T"]
                self._landed_at_us = None
            else:
                drive["ramp_to_radps"] = self.params["MOT_W_IDLE"] * SPIN_DIRECTION
                drive["ramp_duration_s"] = _SPINDOWN_TIME_S

    def _hand_over_to_law(self) -> None:
        """Spin-up done: the law starts from the speeds the ramp reached, at rest where we are."""
        s = self._s
        self.phase = Phase.FLYING
        self.takeoff_time_us = self.now_us                   # PX4's land detector: not landed
        speeds = s["commands"]["rotor_speed_radps"]
        law.start(s["control"], speeds * np.abs(speeds), s["commands"]["tilt_rad"].copy())
        failure_detector.follow(s["fd"], s["esc"], s["servo"])
        s["drive"]["mode"] = DRIVE_LAW
        self.reference = self._reference_here()
        self.navigator.airborne()                                                     # navigator
        if self.mode is FlightMode.TAKEOFF:
            target = s["estimate"]["p_W_m"].copy()
            target[2] = self._takeoff_altitude_m
            retarget_position(self.reference, self.now_us * 1e-6, target)
        elif self.mode is FlightMode.OFFBOARD:
            self.offboard.apply_fresh(self.reference, self.now_us, s, self._model())

    def _disarm(self, text: str) -> None:
        self.phase = Phase.DISARMED
        self._s["drive"]["mode"] = DRIVE_DISARMED
        self._armed_at_us = self.takeoff_time_us = None
        self.params.set("COM_FLIGHT_UUID", self.params["COM_FLIGHT_UUID"] + 1)     # PX4's, at every disarm
        self._emit(EventKind.DISARMED, Severity.INFO, text)
        if self.mode is not self._mode_after_disarm:
            self._enter_mode(self._mode_after_disarm)

    def _reference_here(self) -> Retargetable:
        """A reference at rest at the estimated pose, with the REF_* limits."""
        p, est = self.params, self._s["estimate"]
        limits = MotionLimits(v_max_mps=p["REF_VEL_MAX"], a_max_mps2=p["REF_ACC_MAX"],
                              w_max_radps=p["REF_ANGVEL_MAX"], wdot_max_radps2=p["REF_ANGACC_MAX"])
        reference = Retargetable(est["p_W_m"].copy(), quat_to_rot(est["q_WB"].copy()), limits)
        if self._tilt_constraint is not None:
            reference.constrain_tilt(self.now_us * 1e-6, self._tilt_constraint)
        return reference
