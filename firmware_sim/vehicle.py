"""One emulated vehicle: the board (its state and the compiled tick), the commander, the
scheduler, and the interface the edges use (MAVLink, zenoh, the pytest harness, the tools).

`step(n)` runs n ticks of the board; between them the scheduler runs the commander at its rate
and the other tasks and wakeups at theirs, and the board runs the ticks between in one call of
its kernel: the same ticks, bit for bit, however they are batched. Commands and setpoints act
when they arrive (between ticks). Readers take `state`, a read-only view of the board's typed
record (firmware_sim.state).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable

import numpy as np

from controller.rotations import rot_to_quat
from controller.trajectories import PoseTrajectory
from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim import actuators, sensors
from firmware_sim.api import (ACCEPTED, AttitudeSetpoint, CommandResult, Event, EventKind, FailsafeAction,
                              FailsafeCause, FlightMode, LandedState, ManualControl, Outcome, PositionSetpoint,
                              SetpointStatus, Severity)
from firmware_sim import board
from firmware_sim.battery import BATTERY_MAX_HZ, Battery
from firmware_sim.calibration import Calibration
from firmware_sim.board import Board
from firmware_sim.commander import Commander, Phase, commander_hz
from firmware_sim.mission import Plans
from firmware_sim.navigator import Navigator
from firmware_sim.params import ParameterError, ParameterTable
from firmware_sim.scheduler import Scheduler

_FAULT_KINDS = ("motor_stop", "motor_stuck", "thrust_scale", "servo_stuck", "servo_slow")
#: "<sensor>_<kind>": gyro_off, baro_drift, gps_stuck, ... ("<sensor>_ok" clears one).
SENSOR_FAULT_KINDS = tuple(f"{name}_{kind}" for name in sensors.SENSOR_NAMES for kind in sensors.FAULT_KINDS)
#: The battery's: its monitor reads it empty (PX4 SITL's battery simulator), or no longer.
BATTERY_FAULT_KINDS = ("battery_empty", "battery_ok")
#: The faults of a unit the vehicle has one of (index 0): a sensor's, the battery's.
SINGLE_UNIT_FAULT_KINDS = (*SENSOR_FAULT_KINDS, *BATTERY_FAULT_KINDS)
#: Every fault kind Vehicle.inject_fault takes.
FAULT_KINDS = (*_FAULT_KINDS, "clear", *SINGLE_UNIT_FAULT_KINDS)
#: Parameters of the physics that may not change in flight (the geodetic home may).
_LIVE_IN_FLIGHT = ("SIM_HOME_LAT", "SIM_HOME_LON", "SIM_HOME_ALT")


def fault_refusal(kind: str, index: int, value: float | None = None) -> str | None:
    """Why Vehicle.inject_fault would refuse this fault whatever the vehicle's state (None: it
    would not), so that a fault scheduled for later is refused when it is given."""
    if kind not in FAULT_KINDS:
        return f"unknown fault kind {kind!r} (one of {', '.join(_FAULT_KINDS)}, clear, <sensor>_<kind>)"
    if value is not None and not math.isfinite(value):
        return f"{kind}: value must be finite, got {value}"
    if kind in BATTERY_FAULT_KINDS and value is not None:
        return f"{kind} takes no value, got {value:g}"
    if kind in SINGLE_UNIT_FAULT_KINDS:
        unit = kind.partition("_")[0]
        return None if index == 0 else f"{unit} index {index}: the vehicle has one (index 0)"
    if kind != "clear" and index not in range(4):
        return f"actuator index {index} outside 0..3"
    if kind == "thrust_scale" and (value is None or value < 0.0):
        return f"thrust_scale must be given and >= 0, got {value}"
    if kind == "servo_slow" and value is not None and not 0.0 < value <= 1.0:
        return f"servo_slow: the rate factor must be in (0, 1], got {value}"
    return None


class Vehicle:
    """One emulated vehicle, stepped tick by tick; disarmed on the ground at the origin."""

    def __init__(self, params: ParameterTable | None = None, system_id: int = 1, ground: bool = True,
                 commander_phase_ticks: int = 0) -> None:
        """commander_phase_ticks: the commander runs after the ticks that are this modulo its
        period (a real-time fleet staggers its vehicles' commanders over the ticks)."""
        self.params = params or ParameterTable()
        self.system_id = system_id
        self.params.set("MAV_SYS_ID", system_id)
        self._board = Board(self.params, ground=ground, system_id=system_id)
        self.tick_hz = self._board.tick_hz
        self.dt_us = self._board.dt_us
        self.dt_s = self.dt_us * 1e-6
        self._s = self._board.state[0]
        # The clock as 1-element arrays: .item() reads one in a tenth of a record field's time,
        # and step() reads both on every call (a real-time fleet: once per vehicle per tick).
        self._time_us, self._tick = self._board.state["time_us"], self._board.state["tick"]
        view = self._board.state.view()
        view.flags.writeable = False
        self.state = view[0]
        """The board's BOARD_STATE record, read-only: a live view (it changes with every tick)."""
        self._listeners: list[Callable[[Event], None]] = []
        self.events: deque[Event] = deque(maxlen=1000)
        self._counters = {"refusals": 0, "late_ticks": 0, "overruns": 0, "failsafes": 0}
        self._scheduler = Scheduler(self.tick_hz, self.dt_us)
        self.plans = Plans()
        self.commander = Commander(self.params, self._s, lambda: self._board.config[0]["model"], self._emit,
                                   self._refuse, self._count)
        self.navigator = Navigator(self.commander, self.plans, self.params, self._s, self._emit, self._refuse,
                                   self._count)
        self.commander.navigator = self.navigator
        self._scheduler.add_task(commander_hz(self.tick_hz), self.commander.step, 0, commander_phase_ticks)
        self.battery = Battery(self.params, self._s, lambda: self._board.config[0]["plant"])
        # On the commander's ticks (a divisor of its rate): no extra break in a lockstep run of ticks.
        battery_hz = max(r for r in range(1, BATTERY_MAX_HZ + 1) if commander_hz(self.tick_hz) % r == 0)
        self._scheduler.add_task(battery_hz, self.battery.step, 0, commander_phase_ticks)
        self.calibration = Calibration(self._s, self.set_parameter, self.params,
                                       lambda: self._board.config[0]["sensors"], self._emit)
        self._scheduler.add_task(commander_hz(self.tick_hz), self.calibration.step, 0, commander_phase_ticks)
        self.params.subscribe(self._on_param_changed)
        self.commander.sync_status()
        self._board.run(self.commander.reference.program, 0)   # loads (or compiles) the tick now

    # ----------------------------------------------------------------- the clock and the tick

    @property
    def time_us(self) -> int:
        return self._time_us.item()

    @property
    def tick_index(self) -> int:
        return self._tick.item()

    def step(self, ticks: int = 1) -> None:
        """Run `ticks` ticks; the tasks due between them run after the tick they are due after,
        the step ends (add_step_end) after the last."""
        run, config, state = board.run_ticks, self._board.config, self._board.state
        scheduler, commander, dt_us = self._scheduler, self.commander, self.dt_us
        tick, time_us = self.tick_index, self.time_us
        while ticks > 0:
            reference = commander.reference
            if time_us * 1e-6 >= reference.next_fold_s:
                reference.fold(time_us * 1e-6)
            done = run(config, state, reference.program, scheduler.ticks_until_due(tick, time_us, ticks))
            ticks -= done
            tick += done
            time_us += done * dt_us
            if done:
                scheduler.run_due(tick, time_us)
        scheduler.end_step()

    def add_task(self, rate_hz: float, fn: Callable[[int], None], phase_ticks: int = 0) -> None:
        """Run fn(time_us) after every tick whose index is phase_ticks modulo tick_hz / rate_hz."""
        self._scheduler.add_task(rate_hz, fn, self.tick_index, phase_ticks)

    def add_wakeup(self, due_us: Callable[[], float], fn: Callable[[int], None]) -> None:
        """Run fn(time_us) after every tick that ends at or after due_us() [us, simulated;
        math.inf: not due]."""
        self._scheduler.add_wakeup(due_us, fn)

    def add_step_end(self, fn: Callable[[], None]) -> None:
        """Run fn() at the end of every step() (Scheduler.end_step): an edge sends what it queued."""
        self._scheduler.add_step_end(fn)

    # ----------------------------------------------------------------- status

    @property
    def mode(self) -> FlightMode:
        return self.commander.mode

    @property
    def phase(self) -> Phase:
        return self.commander.phase

    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def in_air(self) -> bool:
        return self.commander.in_air

    @property
    def armed_time_us(self) -> int | None:
        """When the vehicle armed [us, simulated]; None while disarmed."""
        return self.commander.armed_time_us

    @property
    def takeoff_time_us(self) -> int | None:
        """When it last took off since arming [us, simulated]; None before that, and disarmed."""
        return self.commander.takeoff_time_us

    @property
    def failsafe(self) -> bool:
        return self.commander.failsafe or self.navigator.failsafe_active

    @property
    def failsafe_cause(self) -> tuple[FailsafeCause, FailsafeAction]:
        """The navigator's failsafe that acts (or only warned last), and its action."""
        return self.navigator.failsafes.cause, self.navigator.failsafes.action

    @property
    def landed_state(self) -> LandedState:
        return self.commander.landed_state

    def prearm_check(self) -> str:
        """'' when the vehicle may arm, else the reason it may not."""
        return self.commander.prearm_check()

    @property
    def counters(self) -> dict[str, int]:
        """Ticks run, outputs saturated, commands refused, ticks late and overrun (real-time
        pacing), failsafes, ticks whose allocation had inputs at a limit or was out of reach,
        bursts of offboard setpoints flown at the vehicle's limits (OffboardInput)."""
        c = self._s["counters"]
        return {"ticks": self.tick_index, "saturations": int(c["saturations"]), **self._counters,
                "allocation_bounded": int(c["allocation_bounded"]),
                "allocation_unreachable": int(c["allocation_unreachable"]),
                "offboard_constrained": self.commander.offboard.constrained_bursts}

    def count(self, name: str, n: int = 1) -> None:
        """Add to a counter of the pacing (late_ticks, overruns)."""
        self._counters[name] += n

    @property
    def setpoints(self) -> SetpointStatus:
        """The last accepted setpoints, when they arrived, and the reference's targets."""
        return self.commander.offboard.status(self.commander.reference)

    @property
    def faults(self) -> tuple[str, ...]:
        """One line per faulty actuator and sensor."""
        return actuators.fault_lines(self._s["esc"], self._s["servo"]) + tuple(
            f"{name}: {kind}" + ("" if np.isnan(value) else f" {value:g}")
            for name, (kind, value) in sensors.sensor_faults(self._s).items()) + (
            ("battery: read empty",) if self.battery.forced_empty else ())

    # ----------------------------------------------------------------- commands

    def arm(self, force: bool = False) -> CommandResult:
        return self._command(self.commander.arm(force))

    def calibrate(self, kind: str) -> CommandResult:
        """A pre-flight calibration, on the ground: "gyro" or "level" (firmware_sim.calibration);
        it runs on, saying how it goes, after the call."""
        result = self.calibration.start(kind, self.time_us)
        return result if result.accepted else self._refuse(result.outcome, result.reason)

    def cancel_calibration(self) -> None:
        """Stop the calibration running, if any, writing nothing (QGroundControl's Cancel)."""
        self.calibration.cancel()

    def disarm(self, force: bool = False) -> CommandResult:
        return self._command(self.commander.disarm(force))

    def set_mode(self, mode: FlightMode) -> CommandResult:
        return self._command(self.commander.set_mode(mode))

    def takeoff(self, altitude_m: float | None = None) -> CommandResult:
        return self._command(self.commander.takeoff(altitude_m))

    def land(self) -> CommandResult:
        return self._command(self.commander.land())

    def start_mission(self, first_seq: int | None = None) -> CommandResult:
        """MAV_CMD_MISSION_START: AUTO.MISSION from item first_seq (None: the current one), armed."""
        return self._command(self.navigator.start_mission(first_seq))

    def set_home(self, lat_deg: float | None = None, lon_deg: float | None = None, alt_amsl_m: float | None = None,
                 yaw_rad: float | None = None) -> CommandResult:
        """MAV_CMD_DO_SET_HOME: where the vehicle is (no coordinates), or there."""
        return self._command(self.navigator.set_home(lat_deg, lon_deg, alt_amsl_m, yaw_rad))

    def reposition(self, x_W_m: float, y_W_m: float, z_W_m: float, speed_mps: float = math.nan,
                   yaw_rad: float = math.nan) -> CommandResult:
        """MAV_CMD_DO_REPOSITION in the local frame (NaN: not given; see Navigator.reposition)."""
        return self._command(self.navigator.reposition(x_W_m, y_W_m, z_W_m, speed_mps, yaw_rad))

    def change_speed(self, speed_mps: float, ground_speed: bool = True) -> CommandResult:
        """MAV_CMD_DO_CHANGE_SPEED: the cruise speed of automatic flight (<= 0: MPC_XY_CRUISE)."""
        return self._command(self.navigator.change_speed(speed_mps, ground_speed))

    def orbit(self, radius_m: float, speed_mps: float = math.nan, yaw_behaviour: float = math.nan,
              x_W_m: float = math.nan, y_W_m: float = math.nan, z_W_m: float = math.nan) -> CommandResult:
        """MAV_CMD_DO_ORBIT in the local frame (NaN: not given; see firmware_sim.orbit)."""
        return self._command(self.navigator.orbit.request(radius_m, speed_mps, yaw_behaviour, x_W_m, y_W_m, z_W_m))

    def manual_control(self, sticks: ManualControl, source: str = "mavlink") -> CommandResult:
        """A manual control input: MANUAL_CONTROL ("mavlink") or RC_CHANNELS_OVERRIDE ("rc")."""
        return self.navigator.manual_control(sticks, source)

    def gcs_heartbeat(self) -> None:
        """A ground station's heartbeat arrived (the GCS connection's proof of life, NAV_DLL_ACT)."""
        self.navigator.gcs_heartbeat()

    def _command(self, result: CommandResult) -> CommandResult:
        self.commander.sync_status()
        return result

    def set_position_setpoint(self, sp: PositionSetpoint) -> CommandResult:
        return self.commander.set_position_setpoint(sp)

    def set_attitude_setpoint(self, sp: AttitudeSetpoint) -> CommandResult:
        return self.commander.set_attitude_setpoint(sp)

    def fly_trajectory(self, trajectory: PoseTrajectory) -> None:
        """Start in the air at rest on the trajectory's first waypoint, as the paper does (w =
        w_rest, tilts zero, rotors at rest speed), and fly it in TRAJECTORY mode."""
        s = self._s
        truth = s["truth"]
        truth["p_W_m"], truth["v_W_mps"], truth["omega_B_radps"] = trajectory.positions_W_m[0], 0.0, 0.0
        truth["q_WB"] = rot_to_quat(np.ascontiguousarray(trajectory.attitudes_R_WD[0], dtype=float))
        truth["on_ground"] = 0
        w_rest = float(self._board.config[0]["model"]["rotor_speed_rest_radps"])
        s["esc"]["speed_radps"] = SPIN_DIRECTION * w_rest
        s["servo"]["tilt_rad"] = 0.0
        self._board.restart_estimator()
        self.commander.start_flying(SPIN_DIRECTION * w_rest ** 2)
        self.commander.follow(trajectory)
        self.commander.sync_status()

    def set_parameter(self, name: str, value: float) -> float:
        """Set a parameter live (range-checked); SYS_LOOP_HZ and ZN_RATE_* take effect at the
        next start; the physics (VEH_*, SIM_*) only while disarmed."""
        spec = self.params.spec(name)
        if name.startswith(("VEH_", "SIM_")) and self.armed and name not in _LIVE_IN_FLIGHT:
            raise ParameterError(f"{name}: the vehicle's physics can only change while disarmed")
        stored = self.params.set(name, value)
        if not spec.live:
            self._emit(EventKind.INFO, Severity.NOTICE, f"{name} takes effect after restart")
        return stored

    def _on_param_changed(self, _name: str, _value: float) -> None:
        self._board.configure(self.params)
        self.commander.sync_status()

    def inject_fault(self, kind: str, index: int, value: float | None = None) -> CommandResult:
        """A fault of the simulated hardware, propeller group `index` (0..3): "motor_stop",
        "motor_stuck" (value: speed [rad/s], None: where it is), "thrust_scale" (value: the factor
        on k_f), "servo_stuck" (value: angle [rad], None: where it is), "servo_slow" (value: the
        factor on the servo's rate limit, default 0.2); "clear" (every actuator healthy). Or of a
        sensor (SENSOR_FAULT_KINDS, index 0: each has one): off, stuck, garbage (value: amplitude),
        drift (value: rate per second), in the reading's unit (firmware_sim.sensors); ok clears.
        Or the battery's (index 0): "battery_empty" (its monitor reads it empty), "battery_ok"."""
        refusal = fault_refusal(kind, index, value)
        if refusal is not None:
            return CommandResult(Outcome.UNSUPPORTED if kind not in FAULT_KINDS else Outcome.DENIED, refusal)
        esc, servo = self._s["esc"], self._s["servo"]
        if kind == "clear":
            actuators.healthy(esc, servo)
            self._emit(EventKind.FAULT, Severity.NOTICE, "actuator faults cleared")
            return self._command(ACCEPTED)
        if kind in BATTERY_FAULT_KINDS:
            self.battery.forced_empty = kind == "battery_empty"
            if self.battery.forced_empty:
                self._emit(EventKind.FAULT, Severity.CRITICAL, "fault injected: battery read empty")
            else:
                self._emit(EventKind.FAULT, Severity.NOTICE, "battery fault cleared")
            return self._command(ACCEPTED)
        if kind in SENSOR_FAULT_KINDS:
            sensor, _, what = kind.partition("_")
            sensors.set_sensor_fault(self._s, sensor, 1, what, value)
            if what == "ok":
                self._emit(EventKind.FAULT, Severity.NOTICE, f"{sensor} fault cleared")
            else:
                self._emit(EventKind.FAULT, Severity.CRITICAL, "fault injected: " + "; ".join(self.faults))
            return self._command(ACCEPTED)
        if kind == "motor_stop":
            esc["stopped"][index] = 1
        elif kind == "motor_stuck":
            speed = abs(float(esc["speed_radps"][index])) if value is None else abs(float(value))
            esc["stuck"][index], esc["stuck_radps"][index] = 1, SPIN_DIRECTION[index] * speed
        elif kind == "thrust_scale":
            esc["thrust_scale"][index] = value
        elif kind == "servo_stuck":
            angle = float(servo["tilt_rad"][index]) if value is None else float(value)
            servo["stuck"][index], servo["stuck_rad"][index] = 1, angle
        else:
            servo["rate_scale"][index] = 0.2 if value is None else float(value)
        self._emit(EventKind.FAULT, Severity.CRITICAL, "fault injected: " + "; ".join(self.faults))
        return self._command(ACCEPTED)

    def terminate_flight(self) -> CommandResult:
        """MAV_CMD_DO_FLIGHTTERMINATION: armed, the outputs off where the vehicle is (it falls)."""
        return self._command(self.commander.terminate_flight())

    def reboot(self) -> CommandResult:
        """Restart the firmware (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN): crashed, terminated and the
        failed actuators it knew of are forgotten, the estimator aligns again as at power-on; the
        simulated vehicle stays as it is."""
        result = self.commander.reboot()
        if result.accepted:
            self.calibration.cancel(say=False)          # the firmware that ran it is gone
            self._board.power_on_estimator()
        return self._command(result)

    # ----------------------------------------------------------------- events

    def add_event_listener(self, fn: Callable[[Event], None]) -> None:
        self._listeners.append(fn)

    def _emit(self, kind: EventKind, severity: Severity, text: str) -> None:
        event = Event(self.time_us, kind, severity, text)
        self.events.append(event)
        for fn in self._listeners:
            fn(event)

    def _refuse(self, outcome: Outcome, reason: str) -> CommandResult:
        self._counters["refusals"] += 1
        self._emit(EventKind.REFUSED, Severity.WARNING, reason)
        return CommandResult(outcome, reason)

    def _count(self, name: str) -> None:
        self._counters[name] += 1
