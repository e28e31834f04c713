"""One scenario of a campaign, flown: a lockstep Vehicle in this process (no MAVLink, no zenoh
session), its program, its fault, the figures (tools.scenarios.FIGURES) sampled by a vehicle task,
the verdict, and its recording, kept only when it did not pass.

`run_scenario` is what a campaign's worker runs, one call per scenario. The same scenario gives
bit-identical figures in any process: the vehicle is deterministic in lockstep, and everything
random here is drawn from numpy's Generator seeded by the scenario's seed, in a fixed order
(tools.scenarios.SEED_EFFECTS).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from controller.rotations import euler_rpy_to_rot, rot_to_quat
from controller.trajectories import PoseTrajectory, paper_simulation_1, paper_simulation_2
from firmware_sim.api import AttitudeSetpoint, EventKind, FlightMode, PositionSetpoint
from firmware_sim.commander import Phase
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus.publisher import StatePublisher
from tools.record import McapSink
from tools.scenarios import CRASH_SPEED_MPS, FIGURES, Action, Fault, Program, Scenario, Step

PASSED, FAILED, ERROR = "passed", "failed", "error"       # an error: the scenario raised
#: The campaign's metadata record in a kept recording (beside the recorder's own).
METADATA_NAME = "tiltquad.campaign"
#: Scripted setpoints are streamed at this rate, as a ground station would (PX4's offboard rule).
SETPOINT_STREAM_HZ = 20
_ALL = (True, True, True)


@dataclass(frozen=True)
class ScenarioResult:
    id: str
    verdict: str                     # PASSED, FAILED or ERROR
    failed_criteria: str             # every criterion not met, "; "-separated
    error: str                       # the exception, when the scenario raised
    figures: dict[str, float]        # FIGURES, NaN where not measured
    fault_at_s: float                # when the fault struck (NaN: no fault)
    vehicle_s: float                 # simulated time flown [s]
    wall_s: float
    recording: bytes | None          # the MCAP file, unless PASSED


def run_scenario(scenario: Scenario) -> ScenarioResult:
    """Fly one scenario and judge it; an exception in it is an ERROR result, not a raise."""
    started = time.perf_counter()
    figures, error, flight = dict.fromkeys(FIGURES, math.nan), "", None
    with tempfile.TemporaryDirectory(prefix="tiltquad-scenario-") as tmp:
        sink = McapSink(Path(tmp) / "scenario.mcap")
        try:
            flight = _Flight(scenario, sink)
            flight.fly()
            figures = flight.figures()
        except Exception:
            error = traceback.format_exc(limit=-3).strip()
        # A scenario that raised is judged by its error alone (its figures were never measured).
        failures = "" if error else "; ".join(filter(None, (c.failure(figures[c.figure]) for c in scenario.criteria)))
        verdict = ERROR if error else FAILED if failures else PASSED
        recording = None
        if flight is not None:                  # it flew, and recorded, for a while at least
            if verdict == PASSED:
                sink.discard()
            else:
                sink.metadata[METADATA_NAME] = {
                    "id": scenario.id, "seed": str(scenario.seed), "params": json.dumps(dict(scenario.params)),
                    "verdict": verdict, "failed_criteria": failures, "error": error, "figures": json.dumps(figures)}
            flight.publisher.close()
            recording = None if verdict == PASSED else sink.path.read_bytes()
    return ScenarioResult(scenario.id, verdict, failures, error, figures,
                          flight.fault_at_s if flight else math.nan, flight.vehicle.time_us * 1e-6 if flight else 0.0,
                          time.perf_counter() - started, recording)


class _Flight:
    """The vehicle of one scenario with its program, fault, figures and recorder attached."""

    def __init__(self, scenario: Scenario, sink: McapSink) -> None:
        self.scenario = scenario
        self.vehicle = vehicle = Vehicle(ParameterTable(dict(scenario.params)))
        self.publisher = StatePublisher(sink, vehicle)
        self.publisher.attach()
        rng = np.random.default_rng(scenario.seed)
        # Drawn first and always, so that what follows sees the same stream with or without a fault.
        fault_delay_s = scenario.fault_time_jitter_s * rng.random()
        self.fault_at_s = math.nan       # the time of the tick after which it strikes [s]
        self._sampler = _Sampler(vehicle, scenario.sample_hz, scenario.duration_s)
        self._actions: list[tuple[int, Callable[[], object]]] = []     # (tick, what happens after it)
        program = scenario.program
        if program.trajectory:
            vehicle.fly_trajectory(_trajectory(program, rng, scenario.target_jitter_m))
        else:
            script = _Script(vehicle, rng, scenario.target_jitter_m)
            self._actions += [(self._tick(step.at_s), script.action(step)) for step in program.steps]
        if scenario.fault is not None:
            fault_tick = self._tick(scenario.fault.at_s + fault_delay_s)
            self.fault_at_s = fault_tick * vehicle.dt_s
            self._actions.append((fault_tick, lambda: _inject(vehicle, scenario.fault)))
        self._actions.sort(key=lambda action: action[0])      # stable: a step before a fault at its tick

    def _tick(self, time_s: float) -> int:
        return round(time_s * self.vehicle.tick_hz)

    def fly(self) -> None:
        vehicle, end = self.vehicle, self._tick(self.scenario.duration_s)
        for tick, action in self._actions:
            if tick > end:
                break
            vehicle.step(tick - vehicle.tick_index)
            action()
        vehicle.step(end - vehicle.tick_index)

    def figures(self) -> dict[str, float]:
        return self._sampler.figures()


def _inject(vehicle: Vehicle, fault: Fault) -> None:
    result = vehicle.inject_fault(fault.kind, fault.propeller - 1, fault.value)
    if not result.accepted:
        raise RuntimeError(f"fault {fault.name} refused: {result.reason}")


def _trajectory(program: Program, rng: np.random.Generator, jitter_m: float) -> PoseTrajectory:
    """The paper's trajectory, altitude_m up, its waypoints after the first moved by the seed."""
    paper = paper_simulation_1() if program.trajectory == "sim1" else paper_simulation_2()
    lifted = paper.lifted(program.altitude_m)
    offsets = jitter_m * rng.normal(size=(len(lifted.positions_W_m), 3))
    offsets[0] = 0.0
    return dataclasses.replace(lifted, positions_W_m=tuple(
        tuple(p + d) for p, d in zip(np.array(lifted.positions_W_m), offsets)))


class _Script:
    """A program's steps as actions on the vehicle, and the setpoint stream its offboard steps set."""

    def __init__(self, vehicle: Vehicle, rng: np.random.Generator, jitter_m: float) -> None:
        self._vehicle = vehicle
        self._rng = rng
        self._jitter_m = jitter_m
        self._position: PositionSetpoint | None = None
        self._attitude: AttitudeSetpoint | None = None
        vehicle.add_task(SETPOINT_STREAM_HZ, lambda _time_us: self._stream())

    def action(self, step: Step) -> Callable[[], object]:
        """What the step does (its position target moved by the seed's draw, made now, in step order)."""
        v = self._vehicle
        if step.action is Action.OFFBOARD:
            offset = self._jitter_m * self._rng.normal(size=3)
            return lambda: self._offboard(step, offset)
        return {Action.ARM: v.arm, Action.TAKEOFF: lambda: v.takeoff(step.altitude_m), Action.DISARM: v.disarm,
                Action.HOLD: lambda: self._stop_streaming(FlightMode.HOLD),
                Action.LAND: lambda: self._stop_streaming()}[step.action]

    def _offboard(self, step: Step, offset_W_m: np.ndarray) -> None:
        if step.p_W_m is not None:
            self._position = PositionSetpoint(
                position_W_m=np.array(step.p_W_m) + offset_W_m, position_valid=_ALL,
                yaw_rad=None if step.yaw_deg is None else math.radians(step.yaw_deg))
        if step.rpy_deg is not None:
            self._attitude = AttitudeSetpoint(q_WB=rot_to_quat(euler_rpy_to_rot(*np.radians(step.rpy_deg))))
        self._stream()
        self._vehicle.set_mode(FlightMode.OFFBOARD)

    def _stop_streaming(self, mode: FlightMode | None = None) -> None:
        self._position = self._attitude = None
        if mode is None:
            self._vehicle.land()
        else:
            self._vehicle.set_mode(mode)

    def _stream(self) -> None:
        if self._position is not None:
            self._vehicle.set_position_setpoint(self._position)
        if self._attitude is not None:
            self._vehicle.set_attitude_setpoint(self._attitude)


class _Sampler:
    """The figures' raw material, from the vehicle's typed state by a task at rate_hz, and the
    flight terminations from its events."""

    def __init__(self, vehicle: Vehicle, rate_hz: int, duration_s: float) -> None:
        self._vehicle = vehicle
        n = int(duration_s * rate_hz) + 1
        self.n = 0
        self.e_p_m, self.e_R_rad = np.zeros(n), np.zeros(n)
        self.rotor_min_radps, self.rotor_max_radps = np.zeros(n), np.zeros(n)
        self.flying, self.on_ground = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        self.v_z_mps = np.zeros(n)
        self.terminations = 0
        vehicle.add_task(rate_hz, self._sample)
        vehicle.add_event_listener(self._on_event)

    def _sample(self, _time_us: int) -> None:
        i, s = self.n, self._vehicle.state
        if i == len(self.e_p_m):
            return
        speeds = np.abs(s["esc"]["speed_radps"])
        self.e_p_m[i] = np.linalg.norm(s["control"]["e_p_W_m"])
        self.e_R_rad[i] = np.linalg.norm(s["control"]["e_R_rad"])
        self.rotor_min_radps[i], self.rotor_max_radps[i] = speeds.min(), speeds.max()
        self.on_ground[i] = s["truth"]["on_ground"]
        # In flight: the law flies it and the ground does not hold it (the landing reference goes
        # on below the ground until touchdown is detected).
        self.flying[i] = self._vehicle.phase is Phase.FLYING and not self.on_ground[i]
        self.v_z_mps[i] = s["truth"]["v_W_mps"][2]
        self.n += 1

    def _on_event(self, event) -> None:
        if event.kind is EventKind.DISARMED and not self._vehicle.state["truth"]["on_ground"]:
            self.terminations += 1

    def figures(self) -> dict[str, float]:
        v, n = self._vehicle, self.n
        flying = self.flying[:n]
        e_p, e_R = self.e_p_m[:n][flying], self.e_R_rad[:n][flying]
        ground = self.on_ground[:n]
        touchdowns = np.flatnonzero(ground[1:] & ~ground[:-1])        # sample i before contact at i + 1
        touchdown_speed = float(np.max(-self.v_z_mps[touchdowns], initial=0.0))
        counters = v.counters
        out = {
            "max_e_p_m": _max(e_p), "rms_e_p_m": float(np.sqrt(np.mean(e_p ** 2))) if e_p.size else math.nan,
            "final_e_p_m": float(e_p[-1]) if e_p.size else math.nan,
            "max_e_R_rad": _max(e_R), "final_e_R_rad": float(e_R[-1]) if e_R.size else math.nan,
            "min_rotor_speed_radps": -_max(-self.rotor_min_radps[:n][flying]),
            "max_rotor_speed_radps": _max(self.rotor_max_radps[:n][flying]),
            **{name: float(counters[name]) for name in ("saturations", "allocation_bounded",
                                                        "allocation_unreachable", "failsafes", "refusals")},
            "max_touchdown_speed_mps": touchdown_speed,
            "terminated": float(self.terminations > 0),
            "crashed": float(self.terminations > 0 or touchdown_speed > CRASH_SPEED_MPS),
            "ends_disarmed": float(not v.armed and bool(v.state["truth"]["on_ground"])),
        }
        assert out.keys() == FIGURES.keys(), "tools.scenarios.FIGURES lists what is measured here"
        return out


def _max(values: np.ndarray) -> float:
    return float(values.max()) if values.size else math.nan
