"""The emulated flight-controller board: one fixed-rate tick and the vehicle logic around it.

Tick order (each tick advances the simulated clock by 1e6 / SYS_LOOP_HZ microseconds):
  1. inputs: commands and setpoints were applied when they arrived (between ticks, from the
     tasks of the previous tick), so every input takes effect at a tick boundary;
  2. vehicle logic: offboard freshness and loss failsafe, take-off, landing detection,
     auto-disarm;
  3. reference: the sample of the reference generator at this tick's time;
  4. controller: the feedback-linearizing law (13) while flying; a rotor-speed ramp during
     spin-up and spin-down, where A is singular or about to be (Proposition 1);
  5. mixer: 4 rotor speeds + 4 tilts -> 8 quantized PWM outputs; saturation fed back into
     the law's state (anti-windup);
  6. actuator models: ESCs and tilt servos driven by what the outputs stand for;
  7. plant: the multi-body model advances one tick;
  8. state out: the clock advances, then the registered tasks (telemetry, publishing, link
     polling) run at their integer divisors of the tick rate, and the wakeups whose time
     has come (add_wakeup).
The estimator is perfect: the law sees the plant's true state, and the accelerations it
feeds back (CTL_ACC_FB = 1) are its velocity and gyro differenced over the last tick.
Two implementations of stages 3-7: `_tick` (fast=False) is the plain numpy specification;
`_ticks_fast` runs them as one numba kernel (firmware_sim/tick_fast.py), with the Python
vehicle logic and tasks around it, for one tick or a run of quiet ones (ticks on which the
logic decides nothing and no task is due); the two agree to 1e-9 (tests/test_fast_path.py).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from typing import Callable

import numpy as np

from controller import law as spec_law
from controller.feedforward import NeglectedTorqueFeedforward
from controller import law_fast, trajectory_fast
from controller.rotations import quat_to_rot, rot_to_quat, rot_z
from controller.trajectory import MotionLimits, ReferenceSample, Retargetable
from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim.actuators import EscBank, ServoBank
from firmware_sim.api import (ACCEPTED, AttitudeSetpoint, CommandResult, Event, EventKind, FlightMode,
                              LandedState, Outcome, PositionSetpoint, SetpointFrame, SetpointStatus, Severity,
                              VehicleSnapshot)
from firmware_sim.mixer import Mixer, MixerOutput
from firmware_sim.params import ParameterError, ParameterTable
from firmware_sim.plant import Plant, PlantState, PropellerInputs
from firmware_sim import plant_fast, tick_fast
from firmware_sim.plant_fast import FastPlant


class Phase(enum.Enum):
    """What drives the rotors, beneath the flight mode."""

    DISARMED = "disarmed"      # outputs at their disarmed values, rotors stopped
    IDLE = "idle"              # armed on the ground: rotors at MOT_W_IDLE, tilts at zero
    SPINUP = "spinup"          # ramp from idle to hover speed, then hand over to the law
    FLYING = "flying"          # the feedback-linearizing law
    SPINDOWN = "spindown"      # after touchdown: ramp from the law's speeds back to idle


# Landing: the reference descends this far below the ground so that contact is certain.
_LAND_TARGET_BELOW_GROUND_M = 0.5
_LANDED_SPEED_MPS = 0.05          # touchdown: vertical speed below this ...
_LANDED_LAG_M = 0.1               # ... while the reference is this far below the vehicle ...
_LANDED_TIME_S = 0.2              # ... for this long
_SPINDOWN_TIME_S = 0.5
_TAKEOFF_DONE_M = 0.05            # take-off complete within this of the take-off altitude
_MAX_LEVEL_TILT_RAD = math.radians(10.0)    # pre-arm: attitude within this of level
_UNIT_QUAT_TOLERANCE = 1e-3
_ROTOR_FAILED_FRACTION = 0.5      # ESC telemetry: a rotor below this fraction of its command ...
_ROTOR_FAILED_TIME_S = 0.05       # ... for this long has failed
_ESC_TELEMETRY_HZ = 100           # ESCs report their speed at about this rate (DShot, UAVCAN)
_NEVER = 1 << 62                  # a tick index no run reaches


def _buffer_part(name: str, part: slice = slice(0, None)) -> slice:
    """Where `part` of the compiled tick's buffer entry `name` lies in the whole buffer."""
    offset, size = tick_fast.VEHICLE_LAYOUT[name]
    start, stop, _ = part.indices(size)
    return slice(offset + start, offset + stop)


#: Snapshot fields that are views into the compiled tick's buffer (firmware_sim.tick_fast):
#: field name -> where it lies in Vehicle.compiled_state's buffer.
BUFFER_FIELDS: dict[str, slice] = {
    "p_W_m": _buffer_part("plant_x", slice(0, 3)), "v_W_mps": _buffer_part("plant_x", slice(3, 6)),
    "a_W_mps2": _buffer_part("plant_aux", slice(0, 3)), "q_WB": _buffer_part("plant_x", slice(6, 10)),
    "omega_B_radps": _buffer_part("plant_x", slice(10, 13)),
    "specific_force_B_mps2": _buffer_part("plant_aux", slice(3, 6)),
    "p_d_W_m": _buffer_part("ref", law_fast.R_P), "v_d_W_mps": _buffer_part("ref", law_fast.R_V),
    "a_d_W_mps2": _buffer_part("ref", law_fast.R_A), "omega_d_radps": _buffer_part("ref", law_fast.R_OMEGA),
    "rotor_speed_radps": _buffer_part("esc", slice(0, 4)), "tilt_rad": _buffer_part("servo", slice(0, 4)),
    "output_rotor_speed_radps": _buffer_part("mix_speed"), "output_tilt_rad": _buffer_part("mix_tilt"),
}
#: Where the reference's rotation R_WD (3, 3), row-major, lies in that buffer (q_d_WB is made from it).
BUFFER_R_WD = _buffer_part("ref", law_fast.R_R)
#: Vehicle.internals' law values (its outputs zeros until the law first runs, as there) and the
#: reference sample's other derivatives in that buffer.
BUFFER_INTERNALS: dict[str, slice] = {
    "w": _buffer_part("law_x", slice(0, 4)), "w_dot": _buffer_part("out", law_fast.O_W_DOT),
    "tilt_rate_cmd_radps": _buffer_part("out", law_fast.O_TILT_RATE),
    "tilt_cmd_rad": _buffer_part("law_x", slice(4, 8)),
    "H": _buffer_part("out", slice(law_fast.O_H, law_fast.O_H + 1)),
    "sigma_min_A": _buffer_part("out", slice(law_fast.O_SIGMA_MIN, law_fast.O_SIGMA_MIN + 1)),
    "e_p_W_m": _buffer_part("out", law_fast.O_E_P), "e_R_rad": _buffer_part("out", law_fast.O_E_R),
    "j_d_W_mps3": _buffer_part("ref", law_fast.R_J), "omega_dot_d_radps2": _buffer_part("ref", law_fast.R_OMEGA_DOT),
    "omega_ddot_d_radps3": _buffer_part("ref", law_fast.R_OMEGA_DDOT),
}


def _within(a: np.ndarray, b: np.ndarray, tolerance: float) -> bool:
    """max |a - b| <= tolerance, elementwise over arrays of one shape."""
    return all(abs(x - y) <= tolerance for x, y in zip(a.ravel().tolist(), b.ravel().tolist()))


def _used_entries(values, valid: tuple[bool, bool, bool]) -> list[float] | None:
    """The entries of a 3-vector where valid is True, as floats (None: not 3 values)."""
    values = np.asarray(values, dtype=float)
    if values.shape != (3,):
        return None
    if True not in valid:
        return []
    return [v for v, ok in zip(values.tolist(), valid) if ok]


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class Vehicle:
    """One emulated vehicle: board, actuators and plant, stepped tick by tick."""

    def __init__(self, params: ParameterTable | None = None, system_id: int = 1,
                 fast: bool = True, ground: bool = True) -> None:
        self.params = params or ParameterTable()
        self.system_id = system_id
        self.tick_hz = int(self.params["SYS_LOOP_HZ"])
        if 1_000_000 % self.tick_hz:
            raise ValueError(f"SYS_LOOP_HZ = {self.tick_hz} does not divide one second in whole microseconds")
        self.dt_us = 1_000_000 // self.tick_hz
        self.dt_s = self.dt_us * 1e-6
        self.time_us = 0
        self.tick_index = 0
        self._fast = fast
        self._tasks: list[tuple[int, Callable[[int], None]]] = []
        self._next_task_index = _NEVER     # the next tick index at which a periodic task is due
        self._wakeups: list[tuple[Callable[[], float], Callable[[int], None]]] = []
        self._listeners: list[Callable[[Event], None]] = []
        self.events: deque[Event] = deque(maxlen=1000)
        self.counters: dict[str, int] = {"ticks": 0, "saturations": 0, "refusals": 0, "late_ticks": 0,
                                         "overruns": 0, "failsafes": 0, "rotor_min_clamps": 0}
        plant_cls = FastPlant if fast else Plant
        self._plant = plant_cls(self.params.plant_model(), PlantState(), ground=ground)
        self._esc = EscBank(self.params)
        self._servo = ServoBank(self.params)
        self._mixer = Mixer(self.params)
        self._mix = MixerOutput()
        self._inputs = PropellerInputs()
        self._load_params()
        self.params.subscribe(self._on_param_changed)

        self.mode = FlightMode.HOLD
        self.phase = Phase.DISARMED
        self.failsafe = False
        self._law_state = spec_law.ControllerState.hover(self._model)
        self._last_out: spec_law.ControlOutput | None = None
        self._ref = self._new_reference(self._plant.state)
        self._ref_sample = self._ref.sample(0.0)
        self._phase_start_us = 0
        self._armed_at_us: int | None = None
        self._landed_at_us: int | None = 0
        self._took_off = False
        self._landing_candidate_us: int | None = None
        self._takeoff_altitude_m = 0.0
        self._spin_from = np.zeros(4)
        self._tilt_from = np.zeros(4)
        self._rotor_cmd = np.zeros(4)
        self._tilt_cmd = np.zeros(4)
        self._feedforward = NeglectedTorqueFeedforward(self.dt_s)
        self._rotor_failed = [False] * 4
        self._rotor_slow_since_us: list[int | None] = [None] * 4
        self._esc_report_ticks = max(1, self.tick_hz // _ESC_TELEMETRY_HZ)
        self._prev_v_W_mps = np.zeros(3)
        self._prev_omega_B_radps = np.zeros(3)
        self._pos_sp: PositionSetpoint | None = None
        self._pos_sp_us: int | None = None
        self._att_sp: AttitudeSetpoint | None = None
        self._att_sp_us: int | None = None
        self._setpoints: SetpointStatus | None = None
        self._setpoints_targets_of: tuple = (None, -1)      # (reference, its revision) of _setpoints' targets
        # (reference, its revision, the setpoint's values) after the last fixed target applied
        self._steady_position: tuple = (None, -1)
        self._steady_attitude: tuple = (None, -1)
        self._snapshot: VehicleSnapshot | None = None
        self._apply_outputs()
        if fast:
            self._init_fast()

    # ----------------------------------------------------------------- configuration

    def _load_params(self) -> None:
        p = self.params
        self._model = p.vehicle_model()
        self._gains = spec_law.Gains(k_p1=p["CTL_KP1"], k_p2=p["CTL_KP2"], k_p3=p["CTL_KP3"], k_w1=p["CTL_KW1"],
                                     k_w2=p["CTL_KW2"], k_w3=p["CTL_KW3"], k_h=p["CTL_KH"], k_h1=p["CTL_KH1"],
                                     k_h2=p["CTL_KH2"])
        self._plant_model = p.plant_model()

    def _on_param_changed(self, name: str, value: float) -> None:
        self._load_params()
        self._plant.model = self._plant_model
        self._esc.reload()
        self._servo.reload()
        self._mixer.reload()
        if self._fast:
            self._pack_fast_params()

    def set_parameter(self, name: str, value: float) -> float:
        """Set a parameter live (range-checked); SYS_LOOP_HZ takes effect at the next start."""
        spec = self.params.spec(name)
        if name.startswith(("VEH_", "SIM_")) and self.phase is not Phase.DISARMED and name not in (
                "SIM_HOME_LAT", "SIM_HOME_LON", "SIM_HOME_ALT"):
            raise ParameterError(f"{name}: the vehicle's physics can only change while disarmed")
        stored = self.params.set(name, value)
        if not spec.live:
            self._emit(EventKind.INFO, Severity.NOTICE, f"{name} takes effect after restart")
        return stored

    def add_task(self, rate_hz: float, fn: Callable[[int], None]) -> None:
        """Run fn(time_us) after every tick whose index is a multiple of tick_hz / rate_hz."""
        divisor = self.tick_hz / rate_hz if rate_hz > 0 else 0.0
        if rate_hz <= 0 or abs(divisor - round(divisor)) > 1e-9 or round(divisor) < 1:
            raise ValueError(f"task rate {rate_hz} Hz is not an integer divisor of the {self.tick_hz} Hz tick")
        divisor = int(round(divisor))
        self._tasks.append((divisor, fn))
        self._next_task_index = min(self._next_task_index, (self.tick_index // divisor + 1) * divisor)

    def add_wakeup(self, due_us: Callable[[], float], fn: Callable[[int], None]) -> None:
        """Run fn(time_us) after every tick that ends at or after due_us() (simulated time
        [us], math.inf: not due; asked after every tick, and before a run of quiet ticks,
        which stops there)."""
        self._wakeups.append((due_us, fn))

    def add_event_listener(self, fn: Callable[[Event], None]) -> None:
        self._listeners.append(fn)

    def inject_fault(self, kind: str, index: int, value: float | None = None) -> CommandResult:
        """Actuator faults: "motor_stop", "thrust_scale" (value = k_f factor), "servo_stuck"
        (value = angle [rad], None = where it is), "clear"."""
        if kind == "motor_stop":
            self._esc.set_fault(index, stopped=True)
        elif kind == "thrust_scale":
            self._esc.set_fault(index, thrust_scale=float(value if value is not None else 0.0))
        elif kind == "servo_stuck":
            self._servo.set_stuck(index, float(self._servo.tilt_rad[index] if value is None else value))
        elif kind == "clear":
            self._esc.clear_faults()
            for i in range(4):
                self._servo.set_stuck(i, None)
            self._emit(EventKind.FAULT, Severity.NOTICE, "actuator faults cleared")
            return ACCEPTED
        else:
            return CommandResult(Outcome.UNSUPPORTED, f"unknown fault kind {kind!r}")
        self._emit(EventKind.FAULT, Severity.CRITICAL, "fault: " + "; ".join(self._esc.faults + self._servo.faults))
        return ACCEPTED

    # ----------------------------------------------------------------- events

    def _emit(self, kind: EventKind, severity: Severity, text: str) -> None:
        event = Event(self.time_us, kind, severity, text)
        self.events.append(event)
        for fn in self._listeners:
            fn(event)

    def _refuse(self, outcome: Outcome, reason: str) -> CommandResult:
        self.counters["refusals"] += 1
        self._emit(EventKind.REFUSED, Severity.WARNING, reason)
        return CommandResult(outcome, reason)

    # ----------------------------------------------------------------- commands

    @property
    def armed(self) -> bool:
        return self.phase is not Phase.DISARMED

    @property
    def in_air(self) -> bool:
        return self.phase is Phase.FLYING or (self.phase is not Phase.DISARMED and not self._plant.on_ground)

    def prearm_check(self) -> str:
        """'' when the vehicle may arm, else the reason it may not."""
        p = self.params
        if not p["MOT_W_MIN"] < p["MOT_W_REST"] < p["MOT_W_MAX"] <= p["ESC_W_MAX_HW"]:
            return "rotor speeds: need MOT_W_MIN < MOT_W_REST < MOT_W_MAX <= ESC_W_MAX_HW"
        hover = self._model.hover_rotor_speed_radps
        if not p["MOT_W_MIN"] < hover < p["MOT_W_MAX"]:
            return f"hover speed {hover:.0f} rad/s outside MOT_W_MIN..MOT_W_MAX"
        if not self._plant.on_ground:
            return "not on the ground"
        faults = self._esc.faults + self._servo.faults
        if faults:
            return "actuator fault: " + "; ".join(faults)
        R = quat_to_rot(self._plant.state.q_WB)
        if math.acos(min(1.0, R[2, 2])) > _MAX_LEVEL_TILT_RAD:
            return "attitude not level"
        return ""

    def arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return ACCEPTED
        reason = self.prearm_check()
        if reason and not force:
            return self._refuse(Outcome.DENIED, f"Arming denied: {reason}")
        self.phase = Phase.IDLE
        self._armed_at_us = self.time_us
        self._landed_at_us = None
        self._took_off = False
        self.failsafe = False
        self._emit(EventKind.ARMED, Severity.INFO, "Armed" + (" (forced)" if force else ""))
        return ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return ACCEPTED
        if self.phase in (Phase.SPINUP, Phase.FLYING, Phase.SPINDOWN) and not force:
            return self._refuse(Outcome.DENIED, "Disarming denied: in flight (land first, or force)")
        self._do_disarm("Disarmed" + (" (forced)" if force else ""))
        return ACCEPTED

    def _do_disarm(self, text: str) -> None:
        self.phase = Phase.DISARMED
        self._armed_at_us = None
        if self.mode in (FlightMode.LAND, FlightMode.TAKEOFF, FlightMode.OFFBOARD):
            self.mode = FlightMode.HOLD
        self._emit(EventKind.DISARMED, Severity.INFO, text)

    def set_mode(self, mode: FlightMode) -> CommandResult:
        if mode is self.mode:
            return ACCEPTED
        if mode is FlightMode.OFFBOARD and not self._offboard_ready():
            return self._refuse(Outcome.TEMPORARILY_REJECTED,
                                "Offboard denied: no setpoints streaming (send setpoints first)")
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(None)
        if mode is FlightMode.LAND:
            return self.land()
        self._enter_mode(mode)
        return ACCEPTED

    def takeoff(self, altitude_m: float | None = None) -> CommandResult:
        altitude = self.params["MIS_TAKEOFF_ALT"] if altitude_m is None or not math.isfinite(altitude_m) else altitude_m
        if not 0.2 <= altitude <= self.params["REF_POS_MAX"]:
            return self._refuse(Outcome.DENIED, f"Takeoff denied: altitude {altitude:g} m out of range")
        if not self.armed:
            return self._refuse(Outcome.TEMPORARILY_REJECTED, "Takeoff denied: arm first")
        self._takeoff_altitude_m = altitude
        self._enter_mode(FlightMode.TAKEOFF)
        if self.phase is Phase.FLYING:
            self._retarget_position(np.array([*self._ref.target_position[:2], altitude]))
        return ACCEPTED

    def land(self) -> CommandResult:
        self._enter_mode(FlightMode.LAND)
        return ACCEPTED

    def _enter_mode(self, mode: FlightMode) -> None:
        previous = self.mode
        self.mode = mode
        if mode in (FlightMode.HOLD, FlightMode.POSITION) and self.phase is Phase.FLYING:
            self._hold_here()
        if mode is FlightMode.LAND and self.phase is Phase.FLYING:
            target = self._plant.state.p_W_m.copy()
            target[2] = -_LAND_TARGET_BELOW_GROUND_M
            self._ref.set_limits(v_max_mps=self.params["LNDMC_Z_VEL_MAX"])
            self._retarget_position(target)
            self._landing_candidate_us = None
        if mode is not FlightMode.LAND:
            self._ref.set_limits(v_max_mps=self.params["REF_VEL_MAX"])
        if mode is FlightMode.OFFBOARD and self.phase is Phase.FLYING:
            # Fly to the setpoints already streaming, not only to the next ones.
            self._apply_fresh_setpoints()
        self._emit(EventKind.MODE_CHANGED, Severity.INFO, f"Mode {previous.value} -> {mode.value}")

    # ----------------------------------------------------------------- setpoints

    def _offboard_ready(self) -> bool:
        return self._fresh(self._pos_sp_us) or self._fresh(self._att_sp_us)

    def _fresh(self, stamp_us: int | None) -> bool:
        return stamp_us is not None and self.time_us - stamp_us <= self.params["COM_OF_LOSS_T"] * 1e6

    def set_position_setpoint(self, sp: PositionSetpoint) -> CommandResult:
        """Validate and store a position target; used in OFFBOARD, proof of life in every mode."""
        reason = self._check_position_setpoint(sp)
        if reason:
            return self._refuse(Outcome.DENIED, f"Setpoint refused: {reason}")
        self._pos_sp, self._pos_sp_us = sp, self.time_us
        if self.mode is FlightMode.OFFBOARD and self.phase is Phase.FLYING:
            self._apply_position_setpoint()
        return ACCEPTED

    def _check_position_setpoint(self, sp: PositionSetpoint) -> str:
        # Loops on Python floats, not numpy: a setpoint stream runs this at 50 Hz or more.
        p = self.params
        fields = ((_used_entries(sp.position_W_m, sp.position_valid), "position", "REF_POS_MAX = ",
                   p["REF_POS_MAX"], " m"),
                  (_used_entries(sp.velocity_W_mps, sp.velocity_valid), "velocity", "", 4.0 * p["REF_VEL_MAX"],
                   " m/s"),
                  (_used_entries(sp.acceleration_W_mps2, sp.acceleration_valid), "acceleration", "",
                   4.0 * p["REF_ACC_MAX"], " m/s^2"))
        if (True not in sp.position_valid and True not in sp.velocity_valid and True not in sp.acceleration_valid
                and sp.yaw_rad is None and sp.yaw_rate_radps is None):
            return "every field ignored"
        for used, what, *_ in fields:
            if used is None:
                return f"{what} needs 3 values"
            for v in used:
                if not math.isfinite(v):
                    return f"{what} not finite"
        for value, what in ((sp.yaw_rad, "yaw"), (sp.yaw_rate_radps, "yaw rate")):
            if value is not None and not math.isfinite(value):
                return f"{what} not finite"
        for used, what, name, limit, unit in fields:
            for v in used:
                if abs(v) > limit:
                    return f"{what} beyond {name}{limit:g}{unit}"
        if sp.yaw_rate_radps is not None and abs(sp.yaw_rate_radps) > 4.0 * p["REF_ANGVEL_MAX"]:
            return "yaw rate beyond limits"
        return ""

    def set_attitude_setpoint(self, sp: AttitudeSetpoint) -> CommandResult:
        """Validate and store an attitude target (tracked while fresh, independently of position)."""
        reason = self._check_attitude_setpoint(sp)
        if reason:
            return self._refuse(Outcome.DENIED, f"Attitude setpoint refused: {reason}")
        self._att_sp, self._att_sp_us = sp, self.time_us
        if self.mode is FlightMode.OFFBOARD and self.phase is Phase.FLYING:
            self._apply_attitude_setpoint()
        return ACCEPTED

    def _check_attitude_setpoint(self, sp: AttitudeSetpoint) -> str:
        if sp.q_WB is None and True not in sp.omega_valid and sp.thrust_B is None:
            return "every field ignored"
        if sp.q_WB is not None:
            q = np.asarray(sp.q_WB, dtype=float)
            if q.shape != (4,):
                return "quaternion needs 4 values"
            w, x, y, z = q.tolist()
            if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                return "quaternion not finite"
            norm = math.sqrt(w * w + x * x + y * y + z * z)
            if abs(norm - 1.0) > _UNIT_QUAT_TOLERANCE:
                return f"quaternion not unit (norm {norm:.4f})"
        omega = _used_entries(sp.omega_B_radps, sp.omega_valid)
        if omega is None:
            return "body rates need 3 values"
        rate_limit = 4.0 * self.params["REF_ANGVEL_MAX"]
        for v in omega:
            if not math.isfinite(v):
                return "body rates not finite"
        for v in omega:
            if abs(v) > rate_limit:
                return f"body rate beyond {rate_limit:g} rad/s"
        if sp.thrust_B is not None:
            t = np.asarray(sp.thrust_B, dtype=float)
            if t.shape != (3,) or not np.all(np.isfinite(t)) or np.any(np.abs(t) > 1.0):
                return "thrust_body must be 3 finite values in -1..1"
        return ""

    def _apply_fresh_setpoints(self) -> None:
        if self._fresh(self._pos_sp_us):
            self._apply_position_setpoint()
        if self._fresh(self._att_sp_us):
            self._apply_attitude_setpoint()

    def _apply_position_setpoint(self) -> None:
        sp = self._pos_sp
        steady = None
        if (sp.frame is SetpointFrame.WORLD and True not in sp.velocity_valid and True not in sp.acceleration_valid
                and sp.yaw_rate_radps is None):
            # A fixed target, as a stream repeats it: while the reference is as the last such
            # setpoint left it, the same one again changes nothing.
            steady = (self._ref, self._ref.revision, _used_entries(sp.position_W_m, sp.position_valid),
                      sp.position_valid, sp.yaw_rad, self._fresh(self._att_sp_us))
            if steady == self._steady_position:
                return
        t = self._t()
        now = self._ref_sample
        if sp.frame is SetpointFrame.BODY:
            heading = rot_z(math.atan2(self._ref.target_orientation[1, 0], self._ref.target_orientation[0, 0]))
            base = self._plant.state.p_W_m
            position = base + heading @ np.asarray(sp.position_W_m, dtype=float)
            velocity = heading @ np.asarray(sp.velocity_W_mps, dtype=float)
            acceleration = heading @ np.asarray(sp.acceleration_W_mps2, dtype=float)
        else:
            position = np.asarray(sp.position_W_m, dtype=float)
            velocity = np.asarray(sp.velocity_W_mps, dtype=float)
            acceleration = np.asarray(sp.acceleration_W_mps2, dtype=float)
        streams = any(sp.velocity_valid) or any(sp.acceleration_valid)
        if streams:
            p = np.where(sp.position_valid, position, now.p_W_m)
            v = np.where(sp.velocity_valid, velocity, 0.0)
            a = np.where(sp.acceleration_valid, acceleration, 0.0)
            self._ref.stream_position(t, p, v, a)
        elif any(sp.position_valid):
            self._retarget_position(np.where(sp.position_valid, position, self._ref.target_position))
        if not self._fresh(self._att_sp_us):
            if sp.yaw_rad is not None:
                self._retarget_orientation(rot_z(sp.yaw_rad))
            elif sp.yaw_rate_radps is not None:
                self._ref.stream_orientation(t, now.R_WD, np.array([0.0, 0.0, sp.yaw_rate_radps]))
        if steady is not None:
            self._steady_position = (self._ref, self._ref.revision, *steady[2:])

    def _apply_attitude_setpoint(self) -> None:
        sp = self._att_sp
        t = self._t()
        if sp.q_WB is not None:
            q = np.asarray(sp.q_WB, dtype=float)
            if True in sp.omega_valid:
                self._ref.stream_orientation(t, quat_to_rot(q / np.linalg.norm(q)),
                                             np.where(sp.omega_valid, sp.omega_B_radps, 0.0))
            else:
                # As for a fixed position target (_apply_position_setpoint).
                steady = (self._ref, self._ref.revision, q.tolist())
                if steady != self._steady_attitude:
                    self._retarget_orientation(quat_to_rot(q / np.linalg.norm(q)))
                    self._steady_attitude = (self._ref, self._ref.revision, steady[2])
        elif any(sp.omega_valid):
            self._ref.stream_orientation(t, self._ref_sample.R_WD, np.where(sp.omega_valid, sp.omega_B_radps, 0.0))
        if sp.thrust_B is not None and not self._fresh(self._pos_sp_us):
            # Force mode: the body-frame force (normalised to twice the weight) drives the
            # translational reference directly; the law tracks the resulting motion.
            m = self._model
            force_B = np.asarray(sp.thrust_B, dtype=float) * 2.0 * m.mass_kg * m.gravity_mps2
            a = quat_to_rot(self._plant.state.q_WB) @ force_B / m.mass_kg - np.array([0.0, 0.0, m.gravity_mps2])
            now = self._ref_sample
            self._ref.stream_position(t, now.p_W_m, now.v_W_mps, a)

    # ----------------------------------------------------------------- reference helpers

    def _t(self) -> float:
        return self.time_us * 1e-6

    def _new_reference(self, state: PlantState) -> Retargetable:
        p = self.params
        R = quat_to_rot(state.q_WB)
        limits = MotionLimits(v_max_mps=p["REF_VEL_MAX"], a_max_mps2=p["REF_ACC_MAX"],
                              w_max_radps=p["REF_ANGVEL_MAX"], wdot_max_radps2=p["REF_ANGACC_MAX"])
        return Retargetable(ReferenceSample.at_rest(state.p_W_m.copy(), R), limits, self.time_us * 1e-6)

    # A streamed setpoint repeats its target: these compare on plain floats before retargeting.

    def _retarget_position(self, target_W_m: np.ndarray) -> None:
        if not _within(target_W_m, self._ref.target_position, 1e-6):
            self._ref.retarget_position(self._t(), target_W_m)

    def _retarget_orientation(self, R_target: np.ndarray) -> None:
        if not _within(R_target, self._ref.target_orientation, 1e-9):
            self._ref.retarget_orientation(self._t(), R_target)

    def _hold_here(self) -> None:
        """Brake the reference smoothly and hold position and attitude where it stops."""
        self._ref.hold_position(self._t())
        self._ref.hold_orientation(self._t())

    # ----------------------------------------------------------------- the tick

    def step(self, ticks: int = 1) -> None:
        """Run `ticks` ticks of the loop.

        With fast=True, ticks on which the vehicle logic has nothing to decide and after which
        no task is due run in one call of the compiled kernel: the same ticks, bit for bit, as
        one call each (tests/test_vehicle.py), without the Python around every one.
        """
        if not self._fast:
            for _ in range(ticks):
                self._tick()
            return
        while ticks > 0:
            ticks -= self._ticks_fast(ticks)

    def _tick(self) -> None:
        self._update_logic()
        self._ref_sample = self._ref.sample(self._t())
        self._run_controller()
        self._apply_outputs()
        self._remember_rates()
        self._plant.step(self._inputs, self.dt_s)
        self._end_ticks(1)

    def _update_logic(self) -> None:
        now = self.time_us
        if self.mode is FlightMode.OFFBOARD and not self._offboard_ready():
            self.counters["failsafes"] += 1
            self.failsafe = True
            self._emit(EventKind.FAILSAFE, Severity.CRITICAL,
                       f"Offboard setpoints lost for {self.params['COM_OF_LOSS_T']:g} s: holding position")
            self._enter_mode(FlightMode.HOLD)
        if self.phase is Phase.IDLE:
            if self.mode is FlightMode.TAKEOFF or (self.mode is FlightMode.OFFBOARD and self._offboard_wants_air()):
                self._start_phase(Phase.SPINUP)
            elif self._landed_at_us is not None:
                limit = self.params["COM_DISARM_LAND"]
                if limit >= 0 and now - self._landed_at_us >= limit * 1e6:
                    self._do_disarm("Disarmed after landing")
            elif self._armed_at_us is not None:
                limit = self.params["COM_DISARM_PRFLT"]
                if limit >= 0 and now - self._armed_at_us >= limit * 1e6:
                    self._do_disarm(f"Disarmed: no take-off within {limit:g} s of arming")
        elif self.phase is Phase.SPINUP:
            if now - self._phase_start_us >= self.params["MOT_SPINUP_T"] * 1e6:
                self._hand_over_to_law()
        elif self.phase is Phase.FLYING:
            if self.tick_index % self._esc_report_ticks == 0:
                self._detect_rotor_failures(now)
            self._flying_logic(now)
        elif self.phase is Phase.SPINDOWN:
            if now - self._phase_start_us >= _SPINDOWN_TIME_S * 1e6:
                self.phase = Phase.IDLE
                self._landed_at_us = now
                self._emit(EventKind.LANDED, Severity.INFO, "Landed")

    def _detect_rotor_failures(self, now: int) -> None:
        """ESC telemetry (at its own rate): a rotor far below its command for a while has failed.

        Three rotors keep rank(A) = 6 (the paper's Appendix), but with this geometry they
        cannot hold a level hover: without rotor 2 or 4 nothing balances the x force, without
        1 or 3 nothing the y force. So the vehicle says so and lands at once.
        """
        speed, cmd = self._esc.rotor_speed_radps.tolist(), self._rotor_cmd.tolist()    # floats: once a tick
        for i in range(4):
            if self._rotor_failed[i]:
                continue
            if abs(speed[i]) < _ROTOR_FAILED_FRACTION * abs(cmd[i]):
                since = self._rotor_slow_since_us[i]
                if since is None:
                    self._rotor_slow_since_us[i] = now
                elif now - since >= _ROTOR_FAILED_TIME_S * 1e6:
                    self._rotor_failed[i] = True
                    self.failsafe = True
                    self.counters["failsafes"] += 1
                    self._emit(EventKind.FAILSAFE, Severity.EMERGENCY,
                               f"Rotor {i + 1} failed (ESC reports {abs(speed[i]):.0f} rad/s): landing")
                    if self.mode is not FlightMode.LAND:
                        self._enter_mode(FlightMode.LAND)
            else:
                self._rotor_slow_since_us[i] = None

    def _offboard_wants_air(self) -> bool:
        if self._fresh(self._pos_sp_us) and self._pos_sp is not None:
            sp = self._pos_sp
            if sp.position_valid[2] and sp.position_W_m[2] > 0.2:
                return True
            if sp.velocity_valid[2] and sp.velocity_W_mps[2] > 0.05:
                return True
        return False

    def _flying_logic(self, now: int) -> None:
        if self.mode is FlightMode.TAKEOFF:
            p = self._plant.state.p_W_m
            if abs(p[2] - self._takeoff_altitude_m) < _TAKEOFF_DONE_M and self._ref.is_settled(self._t()):
                self._emit(EventKind.TAKEOFF, Severity.INFO, f"Takeoff complete at {p[2]:.2f} m")
                self._enter_mode(FlightMode.HOLD)
        elif self.mode is FlightMode.LAND:
            p = self._plant.state.p_W_m
            lag = p[2] - self._ref_sample.p_W_m[2]
            v_z = self._plant.state.v_W_mps[2]
            if abs(v_z) < _LANDED_SPEED_MPS and lag > _LANDED_LAG_M and p[2] < 0.2:
                if self._landing_candidate_us is None:
                    self._landing_candidate_us = now
                elif now - self._landing_candidate_us >= _LANDED_TIME_S * 1e6:
                    self._start_phase(Phase.SPINDOWN)
            else:
                self._landing_candidate_us = None

    def _start_phase(self, phase: Phase) -> None:
        self.phase = phase
        self._phase_start_us = self.time_us
        self._spin_from = self._rotor_cmd.copy()
        self._tilt_from = self._tilt_cmd.copy()
        if phase is Phase.SPINUP:
            self._took_off = True
            self._landed_at_us = None

    def _hand_over_to_law(self) -> None:
        """Spin-up done: the law starts from the speeds the ramp reached, at rest where we are."""
        self.phase = Phase.FLYING
        self._law_state = spec_law.ControllerState(w=self._rotor_cmd * np.abs(self._rotor_cmd),
                                                   alpha_rad=self._tilt_cmd.copy())
        self._last_out = None
        self._feedforward.reset()
        self._ref = self._new_reference(self._plant.state)
        if self.mode is FlightMode.TAKEOFF:
            target = self._plant.state.p_W_m.copy()
            target[2] = self._takeoff_altitude_m
            self._retarget_position(target)
        elif self.mode is FlightMode.OFFBOARD:
            self._apply_fresh_setpoints()

    def _run_controller(self) -> None:
        phase = self.phase
        if phase is Phase.FLYING:
            self._run_law()
            return
        if phase is Phase.DISARMED:
            self._rotor_cmd[:] = 0.0
            self._tilt_cmd[:] = 0.0
        elif phase is Phase.IDLE:
            self._rotor_cmd[:] = self.params["MOT_W_IDLE"] * SPIN_DIRECTION
            self._tilt_cmd[:] = 0.0
        else:
            target, duration_s = self._ramp()
            x = _smoothstep((self.time_us - self._phase_start_us) * 1e-6 / duration_s)
            self._rotor_cmd[:] = self._spin_from + x * (target - self._spin_from)
            self._tilt_cmd[:] = (1.0 - x) * self._tilt_from

    def _ramp(self) -> tuple[np.ndarray, float]:
        """This phase's ramp (spin-up or spin-down): the rotor speeds it ends at (4,) [rad/s,
        signed] and its duration [s]; the tilts go to zero."""
        if self.phase is Phase.SPINUP:
            return self._model.hover_rotor_speed_radps * SPIN_DIRECTION, self.params["MOT_SPINUP_T"]
        return self.params["MOT_W_IDLE"] * SPIN_DIRECTION, _SPINDOWN_TIME_S

    def _run_law(self) -> None:
        state = self._plant.state
        if self.params["CTL_ACC_FB"]:
            # The IMU's accelerations: velocity and gyro differenced over the last tick.
            meas = spec_law.Measurement(state.p_W_m, state.v_W_mps, quat_to_rot(state.q_WB), state.omega_B_radps,
                                        (state.v_W_mps - self._prev_v_W_mps) / self.dt_s,
                                        (state.omega_B_radps - self._prev_omega_B_radps) / self.dt_s)
        else:
            meas = spec_law.Measurement(state.p_W_m, state.v_W_mps, quat_to_rot(state.q_WB), state.omega_B_radps)
        disturbance = None
        if self.params["CTL_COMP"]:
            disturbance = self._feedforward.update(self._model, self._law_state, self._last_out, meas)
        out = spec_law.compute(self._model, self._gains, self._law_state, meas, self._ref_sample, disturbance)
        self._last_out = out
        ls, held = spec_law.integrate(self._law_state, out, self.dt_s, self._model)
        self.counters["rotor_min_clamps"] += held
        self._law_state = ls
        self._rotor_cmd[:] = np.sign(ls.w) * np.sqrt(np.abs(ls.w))
        self._tilt_cmd[:] = ls.alpha_rad

    def _remember_rates(self) -> None:
        state = self._plant.state
        self._prev_v_W_mps[:] = state.v_W_mps
        self._prev_omega_B_radps[:] = state.omega_B_radps

    def _apply_outputs(self) -> None:
        """Mixer, saturation feedback, actuator models."""
        if self.phase is Phase.DISARMED:
            self._mix.outputs_us[:] = self._mixer.disarmed_outputs()
            self._mix.saturated[:] = False
            self._mix.rotor_speed_radps[:], self._mix.tilt_rad[:] = self._mixer.to_physical(self._mix.outputs_us)
        else:
            self._mixer.to_outputs(self._rotor_cmd, self._tilt_cmd, out=self._mix)
            if self._mix.saturated.any():
                self.counters["saturations"] += int(self._mix.saturated.sum())
                if self.phase is Phase.FLYING:
                    # Anti-windup: the law continues from what the outputs can deliver.
                    sat_rotor = self._mix.saturated[:4]
                    speed = self._mix.rotor_speed_radps
                    self._law_state.w[sat_rotor] = (speed * np.abs(speed))[sat_rotor]
                    sat_tilt = self._mix.saturated[4:]
                    self._law_state.alpha_rad[sat_tilt] = self._mix.tilt_rad[sat_tilt]
        self._esc.step(self._mix.rotor_speed_radps, self.dt_s)
        self._servo.step(self._mix.tilt_rad, self.dt_s)
        inp = self._inputs
        inp.rotor_speed_radps = self._esc.rotor_speed_radps
        inp.rotor_accel_radps2 = self._esc.rotor_accel_radps2
        inp.thrust_scale = self._esc.thrust_scale
        inp.tilt_rad = self._servo.tilt_rad
        inp.tilt_rate_radps = self._servo.tilt_rate_radps
        inp.tilt_accel_radps2 = self._servo.tilt_accel_radps2

    # ----------------------------------------------------------------- the compiled tick
    #
    # With fast=True, steps 3-7 of the tick run in one numba kernel (firmware_sim.tick_fast,
    # the same arithmetic as the plain path below it). Everything it touches lives in one
    # float64 buffer: the plant state, the law state, the actuator banks, the mixer's physical
    # outputs, the commands and the reference sample are views into it, so the vehicle logic
    # reads and writes them as on the plain path. What the logic replaces (a new law state at
    # hand-over, a new reference, a new PlantState) is copied in before the next tick.

    def _init_fast(self) -> None:
        layout = tick_fast.VEHICLE_LAYOUT
        self._f = f = np.zeros(tick_fast.N_VEHICLE)
        self._iv = np.zeros(tick_fast.N_VEHICLE_INTS, dtype=np.int64)
        self._iv[tick_fast.V_DT_US] = self.dt_us
        self._iv[tick_fast.V_GROUND] = int(self._plant.ground)

        def view(name: str) -> np.ndarray:
            offset, size = layout[name]
            return f[offset:offset + size]

        self._fv = {name: view(name) for name in layout}
        self._pack_fast_params()
        x = self._fv["plant_x"]
        plant_fast.pack_state(self._plant.state, x)
        self._plant.state = plant_fast.state_view(x)
        self._fast_plant_state = self._plant.state
        aux = self._fv["plant_aux"]
        aux[:3], aux[3:] = self._plant.a_W_mps2, self._plant.specific_force_B_mps2
        self._plant.a_W_mps2, self._plant.specific_force_B_mps2 = aux[:3], aux[3:]
        self._esc.use_storage(self._fv["esc"])
        self._servo.use_storage(self._fv["servo"])
        mix_speed, mix_tilt = self._fv["mix_speed"], self._fv["mix_tilt"]
        mix_speed[:], mix_tilt[:] = self._mix.rotor_speed_radps, self._mix.tilt_rad
        self._mix = MixerOutput(self._mix.outputs_us.copy(), self._mix.saturated.copy(), mix_speed, mix_tilt)
        cmd = self._fv["cmd"]
        cmd[:4], cmd[4:] = self._rotor_cmd, self._tilt_cmd
        self._rotor_cmd, self._tilt_cmd = cmd[:4], cmd[4:]
        law_x = self._fv["law_x"]
        self._fast_law_state = spec_law.ControllerState(w=law_x[:4], alpha_rad=law_x[4:])
        self._sync_law_state()
        ref = self._fv["ref"]
        law_fast.pack_reference(self._ref_sample, ref)
        self._ref_sample = law_fast.reference_view(ref)
        out = self._fv["out"]
        self._fast_out = spec_law.ControlOutput(out[law_fast.O_W_DOT], out[law_fast.O_TILT_RATE],
                                                out[law_fast.O_JERK], out[law_fast.O_OMEGA_DDOT],
                                                out[law_fast.O_E_P], out[law_fast.O_E_R], 0.0, 0.0)
        self._prog = trajectory_fast.pack_retargetable(self._ref)
        self._prog_ref, self._prog_revision = self._ref, self._ref.revision
        # Load the compiled kernel now (zero ticks), not in the first tick of a real-time run.
        tick_fast.vehicle_kernel(f, self._prog, self._iv, self._mix.outputs_us, self._mix.saturated, 0)

    def _pack_fast_params(self) -> None:
        fv = self._fv
        fv["law_p"][:] = law_fast.pack_params(self._model, self._gains)
        fv["plant_p"][:] = plant_fast.pack_params(self._plant_model)
        fv["mix_cal"][:] = tick_fast.pack_mixer(self._mixer)
        fv["act"][:] = tick_fast.pack_actuators(self._esc, self._servo, self.dt_s)
        fv["ff"][:] = tick_fast.pack_feedforward(self._model, self.dt_s)
        self._iv[tick_fast.V_ACC_FB] = int(self.params["CTL_ACC_FB"])
        self._iv[tick_fast.V_COMPENSATE] = int(self.params["CTL_COMP"])

    def _sync_law_state(self) -> None:
        """A law state the logic made (hand-over) goes into the buffer; the views stay."""
        fast = self._fast_law_state
        if self._law_state is not fast:
            fast.w[:] = self._law_state.w
            fast.alpha_rad[:] = self._law_state.alpha_rad
            self._law_state = fast

    def _quiet_ticks(self, limit: int) -> int:
        """How many ticks from this one on (at most limit) may run in one kernel call: the
        logic, which has run for this tick, would decide nothing on the others, and no task
        is due before the last of them."""
        index, mode = self.tick_index, self.mode
        n = min(limit, self._next_task_index - index)
        phase = self.phase
        if phase is Phase.FLYING:
            if mode is FlightMode.TAKEOFF or mode is FlightMode.LAND:
                return 1            # take-off and landing are decided on every tick
            n = min(n, self._esc_report_ticks - index % self._esc_report_ticks)
        elif phase is Phase.SPINUP or phase is Phase.SPINDOWN:
            # Up to the end of the ramp the kernel follows (written for this tick); then the
            # logic starts the next phase.
            ramp = self._fv["ramp"]
            ends_us = ramp[tick_fast.RAMP_START_US] + ramp[tick_fast.RAMP_DURATION_S] * 1e6
            n = min(n, max(1, int((ends_us - self.time_us) // self.dt_us)))
        elif phase is not Phase.DISARMED:
            return 1                # idle: its timers are decided on every tick
        if n <= 1:
            return 1
        for due_us, _ in self._wakeups:
            wait_us = due_us() - self.time_us
            if wait_us < math.inf:
                n = min(n, max(1, int(-(-wait_us // self.dt_us))))      # ticks until due, rounded up
        if mode is FlightMode.OFFBOARD:
            # Ticks on which a setpoint is sure to be still fresh, one spare against rounding.
            pos_us, att_us = self._pos_sp_us, self._att_sp_us
            newest_us = att_us if pos_us is None else pos_us if att_us is None else max(pos_us, att_us)
            if newest_us is None:
                return 1
            fresh_ticks = int((self.params["COM_OF_LOSS_T"] * 1e6 - (self.time_us - newest_us)) // self.dt_us)
            n = min(n, max(1, fresh_ticks))
        return n

    def _ticks_fast(self, limit: int) -> int:
        """One tick, or up to limit quiet ones (see _quiet_ticks) in one kernel call; returns
        how many ran."""
        self._update_logic()
        if self._law_state is not self._fast_law_state:
            self._sync_law_state()
        if self._plant.state is not self._fast_plant_state:
            x = self._fv["plant_x"]
            plant_fast.pack_state(self._plant.state, x)
            self._plant.state = self._fast_plant_state = plant_fast.state_view(x)
        ref, t = self._ref, self._t()
        if t >= ref.next_fold_s:
            ref.fold(t)
        if ref is not self._prog_ref or ref.revision != self._prog_revision:
            self._prog = trajectory_fast.pack_retargetable(ref)
            self._prog_ref, self._prog_revision = ref, ref.revision
        iv = self._iv
        phase = self.phase
        if phase is Phase.FLYING:
            iv[tick_fast.V_DRIVE] = tick_fast.DRIVE_LAW
            if self._last_out is None:       # a fresh start of the law (hand-over)
                ctrl = self._fv["ctrl"]
                ctrl[tick_fast.C_HAS_LAST] = 0.0
                ctrl[tick_fast.C_PREV_TILT_RATE:tick_fast.C_PREV_TILT_RATE + 4] = 0.0
        elif phase is Phase.DISARMED:
            iv[tick_fast.V_DRIVE] = tick_fast.DRIVE_DISARMED
        elif phase is Phase.SPINUP or phase is Phase.SPINDOWN:
            iv[tick_fast.V_DRIVE] = tick_fast.DRIVE_RAMP
            ramp = self._fv["ramp"]
            target, duration_s = self._ramp()
            ramp[tick_fast.RAMP_FROM], ramp[tick_fast.RAMP_TO] = self._spin_from, target
            ramp[tick_fast.RAMP_TILT_FROM] = self._tilt_from
            ramp[tick_fast.RAMP_START_US], ramp[tick_fast.RAMP_DURATION_S] = self._phase_start_us, duration_s
        else:
            iv[tick_fast.V_DRIVE] = tick_fast.DRIVE_COMMANDS
            self._run_controller()
        n = self._quiet_ticks(limit) if limit > 1 else 1
        iv[tick_fast.V_TIME_US] = self.time_us
        iv[tick_fast.V_ON_GROUND] = self._plant.on_ground
        done = tick_fast.vehicle_kernel(self._f, self._prog, iv, self._mix.outputs_us, self._mix.saturated, n)
        if phase is Phase.FLYING and done:
            self._last_out = self._fast_out
        self._plant.on_ground = bool(iv[tick_fast.V_ON_GROUND])
        if iv[tick_fast.V_SATURATIONS]:
            self.counters["saturations"] += int(iv[tick_fast.V_SATURATIONS])
            iv[tick_fast.V_SATURATIONS] = 0
        if iv[tick_fast.V_CLAMPS]:
            self.counters["rotor_min_clamps"] += int(iv[tick_fast.V_CLAMPS])
            iv[tick_fast.V_CLAMPS] = 0
        if done:
            self._end_ticks(done)
        if iv[tick_fast.V_LOST_RANK]:
            iv[tick_fast.V_LOST_RANK] = 0
            raise np.linalg.LinAlgError("Singular matrix: A(alpha, w) has lost row rank")
        return done

    def _end_ticks(self, ticks: int) -> None:
        """The clock moves on by `ticks` ticks; then the tasks due after the last of them run
        (none is due after the others: see _quiet_ticks)."""
        self.time_us += ticks * self.dt_us
        self.tick_index += ticks
        self.counters["ticks"] += ticks
        self._snapshot = None
        index, time_us = self.tick_index, self.time_us
        if index >= self._next_task_index:
            next_index = _NEVER
            for divisor, fn in self._tasks:
                if index % divisor == 0:
                    fn(time_us)
                due = (index // divisor + 1) * divisor
                if due < next_index:
                    next_index = due
            self._next_task_index = next_index
        for due_us, fn in self._wakeups:
            if time_us >= due_us():
                fn(time_us)

    # ----------------------------------------------------------------- state out

    def snapshot(self) -> VehicleSnapshot:
        """The state after the last tick (cached until the next tick)."""
        if self._snapshot is None:
            self._snapshot = self._make_snapshot()
        return self._snapshot

    @property
    def landed_state(self) -> LandedState:
        """MAVLink's landed state of the phase and mode now."""
        if self.phase is Phase.SPINUP or (self.mode is FlightMode.TAKEOFF and self.phase is Phase.FLYING):
            return LandedState.TAKEOFF
        if self.phase is Phase.FLYING and self.mode is FlightMode.LAND:
            return LandedState.LANDING
        if self.phase is Phase.FLYING:
            return LandedState.IN_AIR
        return LandedState.ON_GROUND

    def _make_snapshot(self) -> VehicleSnapshot:
        if self._fast:
            return self._make_snapshot_fast()
        s = self._plant.state
        ref = self._ref_sample
        reason = self.prearm_check() if not self.armed else ""
        return VehicleSnapshot(
            time_us=self.time_us, armed=self.armed, mode=self.mode, landed_state=self.landed_state,
            failsafe=self.failsafe, prearm_ok=not reason, prearm_reason=reason,
            p_W_m=s.p_W_m.copy(), v_W_mps=s.v_W_mps.copy(), a_W_mps2=np.array(self._plant.a_W_mps2),
            q_WB=s.q_WB.copy(), omega_B_radps=s.omega_B_radps.copy(),
            specific_force_B_mps2=np.array(self._plant.specific_force_B_mps2),
            p_d_W_m=ref.p_W_m.copy(), v_d_W_mps=ref.v_W_mps.copy(), a_d_W_mps2=ref.a_W_mps2.copy(),
            q_d_WB=rot_to_quat(ref.R_WD), omega_d_radps=ref.omega_D_radps.copy(),
            rotor_speed_radps=np.array(self._esc.rotor_speed_radps), tilt_rad=np.array(self._servo.tilt_rad),
            outputs_us=self._mix.outputs_us.copy(), output_rotor_speed_radps=self._mix.rotor_speed_radps.copy(),
            output_tilt_rad=self._mix.tilt_rad.copy(), output_saturated=self._mix.saturated.copy(),
            saturation_count=self.counters["saturations"],
            late_ticks=self.counters["late_ticks"], overruns=self.counters["overruns"],
        )

    def _make_snapshot_fast(self) -> VehicleSnapshot:
        """_make_snapshot from the compiled tick's buffer: one copy, the fields views into it."""
        f = self._f.copy()
        reason = self.prearm_check() if not self.armed else ""
        return VehicleSnapshot(
            time_us=self.time_us, armed=self.armed, mode=self.mode, landed_state=self.landed_state,
            failsafe=self.failsafe, prearm_ok=not reason, prearm_reason=reason,
            q_d_WB=rot_to_quat(f[BUFFER_R_WD].reshape(3, 3)), **{name: f[part] for name, part in BUFFER_FIELDS.items()},
            outputs_us=self._mix.outputs_us.copy(), output_saturated=self._mix.saturated.copy(),
            saturation_count=self.counters["saturations"],
            late_ticks=self.counters["late_ticks"], overruns=self.counters["overruns"],
        )

    @property
    def compiled_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        """For readers in compiled code: the compiled tick's float64 buffer (the snapshot's
        fields at BUFFER_FIELDS and BUFFER_R_WD) and the outputs (8,) int64 [us], live (they
        change with every tick; read them between ticks, never write). None on the
        specification path (fast=False)."""
        if not self._fast:
            return None
        return self._f, self._mix.outputs_us

    @property
    def setpoints(self) -> SetpointStatus:
        """The last accepted setpoints, when they arrived, and the reference's targets: the
        same object (its arrays read-only) until one of them changes."""
        ref, status = self._ref, self._setpoints
        of_ref, of_revision = self._setpoints_targets_of
        if (status is not None and of_ref is ref and of_revision == ref.revision
                and status.position is self._pos_sp and status.position_time_us == self._pos_sp_us
                and status.attitude is self._att_sp and status.attitude_time_us == self._att_sp_us):
            return status
        # Every change of the reference's targets is a change of its structure (a new revision).
        target_p, target_R = ref.target_position, ref.target_orientation
        target_p.flags.writeable = target_R.flags.writeable = False
        self._setpoints = SetpointStatus(target_p, target_R, self._pos_sp, self._pos_sp_us, self._att_sp,
                                         self._att_sp_us)
        self._setpoints_targets_of = (ref, ref.revision)
        return self._setpoints

    @property
    def internals(self) -> dict:
        """Law internals after the last tick (for publishing and tests)."""
        out = self._last_out
        ls = self._law_state
        reference = self._ref_sample
        h = sigma_min = 0.0
        if out is not None:
            h, sigma_min = out.H, out.sigma_min_A
        if self._fast:
            # The buffer's views change with every tick: hand out copies; H and sigma live there too.
            reference = law_fast.reference_view(self._fv["ref"].copy())
            if out is not None:
                h, sigma_min = float(self._fv["out"][law_fast.O_H]), float(self._fv["out"][law_fast.O_SIGMA_MIN])
        return {
            "w": ls.w.copy(), "tilt_cmd_rad": ls.alpha_rad.copy(),
            "w_dot": out.w_dot.copy() if out is not None else np.zeros(4),
            "tilt_rate_cmd_radps": out.tilt_rate_radps.copy() if out is not None else np.zeros(4),
            "H": h, "sigma_min_A": sigma_min,
            "e_p_W_m": out.e_p_W_m.copy() if out is not None else np.zeros(3),
            "e_R_rad": out.e_R_rad.copy() if out is not None else np.zeros(3),
            "reference": reference, "phase": self.phase.value,
        }
