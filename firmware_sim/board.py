"""The board tick: the one 1 kHz step of the emulated flight controller, compiled as written.

Tick order (each tick advances the simulated clock by BOARD_CONFIG.dt_us):
  1. reference: the sample of the reference program at the tick's time;
  2. controller: what drives the rotors (state.DRIVE_*): the feedback-linearizing law (13) in
     flight, its inputs bounded by the actuators' limits (controller.allocation; bounded and
     unreachable demands counted), with faster attitude gains once a rotor has failed
     (CTL_FAIL_POLE), its state integrated; a rotor-speed ramp during spin-up and
     spin-down, where A is singular or about to be (Proposition 1); idle speed or the disarmed
     outputs on the ground;
  3. mixer: 4 rotor speeds + 4 tilts -> 8 quantized outputs, saturation counted and fed back into
     the law's state (anti-windup);
  4. actuator models: ESCs and tilt servos driven by what the outputs stand for; the failure
     detector checks their feedback (firmware_sim.failure_detector) and locks a failed one in
     the law;
  5. plant: the multi-body model on its gear advances one tick; a state that leaves the valid
     range (not finite, or faster than any flight) is not taken: the plant stays where it last
     was valid, at rest, and the tick counts it for the commander to terminate the flight;
  6. sensors: the IMU samples the plant, and the magnetometer, barometer and GPS when due
     (firmware_sim.sensors);
  7. estimator: the estimate the law, the commander and the links read next: the complementary
     filter's (firmware_sim.estimator), or, with SIM_EST_TRUTH = 1 (the paper's assumption),
     the plant's true state with the accelerations the law feeds back (CTL_ACC_FB) differenced
     from the velocity and the body rate over the tick; and, at DIAGNOSTIC_HZ, sigma_min of the
     decoupling matrix.
The commander and the other tasks run between ticks (firmware_sim.scheduler): `run_ticks` runs
up to n ticks in one call, stopping before a tick at or after the reference program's next fold,
and the ticks are the same however they are batched.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller import allocation, law, reference_eval
from controller.law import make_gains, make_limits
from controller.rotations import quat_to_rot_into
from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim import actuators, estimator, failure_detector, mixer, plant, sensors
from firmware_sim.state import (BOARD_CONFIG, BOARD_STATE, DRIVE_DISARMED, DRIVE_IDLE, DRIVE_LAW, DRIVE_RAMP)

_SPIN = (1.0, -1.0, 1.0, -1.0)              # SPIN_DIRECTION
#: sigma_min(A S), a diagnostic the law does not use (zenoh's controller topic shows it), is
#: computed at this rate [Hz] (a Jacobi eigenvalue sweep costs about as much as the law).
DIAGNOSTIC_HZ = 100
#: Beyond these the plant has left any flight this vehicle can make (a numerical blow-up).
MAX_RANGE_M, MAX_SPEED_MPS, MAX_RATE_RADPS = 1e6, 500.0, 500.0


@njit(cache=True)
def estimate(cfg, s) -> None:
    """The estimate from the plant's state, and the IMU's memory for the next tick."""
    est, truth, memory = s["estimate"], s["truth"], s["imu_memory"]
    dt = cfg["dt_s"]
    for i in range(3):
        est["p_W_m"][i] = truth["p_W_m"][i]
        est["v_W_mps"][i] = truth["v_W_mps"][i]
        est["omega_B_radps"][i] = truth["omega_B_radps"][i]
        est["a_W_mps2"][i] = (truth["v_W_mps"][i] - memory["v_W_mps"][i]) / dt
        est["omega_dot_B_radps2"][i] = (truth["omega_B_radps"][i] - memory["omega_B_radps"][i]) / dt
        memory["v_W_mps"][i] = truth["v_W_mps"][i]
        memory["omega_B_radps"][i] = truth["omega_B_radps"][i]
    for i in range(4):
        est["q_WB"][i] = truth["q_WB"][i]
    quat_to_rot_into(est["q_WB"], est["R_WB"])


@njit(cache=True)
def sense_and_estimate(cfg, s) -> None:
    """Stages 6 and 7: the sensors' samples of the plant, then the estimate."""
    sensors.sample(cfg["sensors"], s["sensors"], s["truth"], s["tick"], s["time_us"])
    if cfg["estimator"]["truth"]:
        estimate(cfg, s)
    else:
        estimator.update(cfg["estimator"], s["estimator"], s["sensors"], s["estimate"], s["time_us"])


@njit(cache=True)
def _drive(cfg, s) -> None:
    """The tick's commands (stage 2) and outputs (stage 3)."""
    drive, cmd, ctl, out = s["drive"], s["commands"], s["control"], s["outputs"]
    mode = drive["mode"]
    if mode == DRIVE_LAW:
        gains = cfg["gains_degraded"] if ctl["rotor_locked"].any() else cfg["gains"]
        status = law.compute(cfg["model"], gains, cfg["limits"], s["estimate"], s["reference"], ctl, s["work"]["law"],
                             cfg["measured_accelerations"] != 0, cfg["compensate"] != 0, cfg["dt_s"])
        if status == allocation.BOUNDED:
            s["counters"]["allocation_bounded"] += 1
        elif status == allocation.UNREACHABLE:
            s["counters"]["allocation_unreachable"] += 1
        if not _finite(ctl["w_dot"]) or not _finite(ctl["tilt_rate_radps"]):
            # A NaN in the estimate or the reference: the law holds its state, the commander terminates.
            s["counters"]["control_invalid"] += 1
            ctl["w_dot"][:] = 0.0
            ctl["tilt_rate_radps"][:] = 0.0
        law.integrate(ctl, cfg["dt_s"])
        for i in range(4):
            w = ctl["w"][i]
            cmd["rotor_speed_radps"][i] = math.copysign(math.sqrt(abs(w)), w)
            cmd["tilt_rad"][i] = ctl["alpha_rad"][i]
    elif mode == DRIVE_RAMP:
        x = min(max((s["time_us"] - drive["ramp_start_us"]) * 1e-6 / drive["ramp_duration_s"], 0.0), 1.0)
        x = x * x * (3.0 - 2.0 * x)
        for i in range(4):
            start = drive["ramp_from_radps"][i]
            cmd["rotor_speed_radps"][i] = start + x * (drive["ramp_to_radps"][i] - start)
            cmd["tilt_rad"][i] = (1.0 - x) * drive["ramp_tilt_from_rad"][i]
    else:
        speed = drive["idle_speed_radps"] if mode == DRIVE_IDLE else 0.0
        for i in range(4):
            cmd["rotor_speed_radps"][i] = _SPIN[i] * speed
            cmd["tilt_rad"][i] = 0.0
    if mode == DRIVE_DISARMED:
        mixer.disarmed(cfg["mixer"], out)
        return
    n_saturated = mixer.mix(cfg["mixer"], cmd["rotor_speed_radps"], cmd["tilt_rad"], out)
    s["counters"]["saturations"] += n_saturated
    if n_saturated and mode == DRIVE_LAW:
        # Anti-windup: the law continues from what the outputs can deliver.
        for i in range(4):
            if out["saturated"][i]:
                speed = out["rotor_speed_radps"][i]
                ctl["w"][i] = speed * abs(speed)
            if out["saturated"][4 + i]:
                ctl["alpha_rad"][i] = out["tilt_rad"][i]


@njit(cache=True)
def _finite(values: np.ndarray) -> bool:
    for v in values:
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True)
def _plant_valid(truth) -> bool:
    """Finite, and inside any flight: within MAX_RANGE_M of the origin, slower than MAX_SPEED_MPS
    and MAX_RATE_RADPS."""
    p, v, w = truth["p_W_m"], truth["v_W_mps"], truth["omega_B_radps"]
    if not (_finite(p) and _finite(v) and _finite(truth["q_WB"]) and _finite(w)):
        return False
    return (p[0] ** 2 + p[1] ** 2 + p[2] ** 2 < MAX_RANGE_M ** 2
            and v[0] ** 2 + v[1] ** 2 + v[2] ** 2 < MAX_SPEED_MPS ** 2
            and w[0] ** 2 + w[1] ** 2 + w[2] ** 2 < MAX_RATE_RADPS ** 2)


@njit(cache=True)
def run_ticks(config: np.ndarray, state: np.ndarray, program: np.ndarray, n_ticks: int) -> int:
    """Up to n_ticks ticks of the board (config, state: 1-record arrays of BOARD_CONFIG,
    BOARD_STATE; program: the reference's), stopping before a tick at or after the program's next
    fold. Returns the ticks run."""
    cfg, s = config[0], state[0]
    done = 0
    while done < n_ticks:
        t_s = s["time_us"] * 1e-6
        if done > 0 and t_s >= program[reference_eval.H_FOLD]:
            break
        reference_eval.sample(program, t_s, s["reference"])
        _drive(cfg, s)
        actuators.esc_step(cfg["actuators"], s["esc"], s["outputs"]["rotor_speed_radps"])
        actuators.servo_step(cfg["actuators"], s["servo"], s["outputs"]["tilt_rad"])
        if failure_detector.step(cfg["fd"], cfg["actuators"], cfg["model"], s["fd"], s["esc"], s["servo"],
                                 s["outputs"], s["control"], s["sensors"]["imu"]["accel_B_mps2"],
                                 s["drive"]["mode"] == DRIVE_LAW):
            s["counters"]["actuator_failures"] += 1
        actuators.propeller_motion(s["esc"], s["servo"], s["propellers"])
        truth = s["truth"]
        p, q = truth["p_W_m"], truth["q_WB"]
        last_p, last_q = (p[0], p[1], p[2]), (q[0], q[1], q[2], q[3])
        plant.step(cfg["plant"], cfg["ground"], s["propellers"], truth, s["work"]["plant"], cfg["dt_s"])
        if not _plant_valid(truth):
            s["counters"]["plant_invalid"] += 1
            for i in range(3):
                truth["p_W_m"][i] = last_p[i]
                truth["v_W_mps"][i] = truth["omega_B_radps"][i] = truth["a_W_mps2"][i] = 0.0
            for i in range(4):
                truth["q_WB"][i] = last_q[i]
        s["time_us"] += cfg["dt_us"]
        s["tick"] += 1
        sense_and_estimate(cfg, s)
        if s["drive"]["mode"] == DRIVE_LAW and s["tick"] % cfg["diagnostic_ticks"] == 0:
            ctl = s["control"]
            ctl["sigma_min_A"] = law.sigma_min_scaled(cfg["model"], s["estimate"]["R_WB"], ctl["alpha_rad"], ctl["w"],
                                                      s["work"]["law"])
        done += 1
    return done


#: The tick's stages, as run_stage runs them alone.
STAGES = ("reference", "law_mixer", "actuators", "plant", "sensors", "sensors_estimator")


@njit(cache=True)
def run_stage(config: np.ndarray, state: np.ndarray, program: np.ndarray, stage: int, n: int) -> None:
    """One stage of the tick (its index in STAGES), n times over, on the records: the benchmark's
    cost of each (on a copy of a vehicle's state: the repetitions change it). The sensors and the
    estimator advance the clock as the tick does, so that their samples fall due as in flight."""
    cfg, s = config[0], state[0]
    for _ in range(n):
        if stage == 0:
            reference_eval.sample(program, s["time_us"] * 1e-6, s["reference"])
        elif stage == 1:
            _drive(cfg, s)
        elif stage == 2:
            actuators.esc_step(cfg["actuators"], s["esc"], s["outputs"]["rotor_speed_radps"])
            actuators.servo_step(cfg["actuators"], s["servo"], s["outputs"]["tilt_rad"])
            actuators.propeller_motion(s["esc"], s["servo"], s["propellers"])
        elif stage == 3:
            plant.step(cfg["plant"], cfg["ground"], s["propellers"], s["truth"], s["work"]["plant"], cfg["dt_s"])
        else:
            s["time_us"] += cfg["dt_us"]
            s["tick"] += 1
            if stage == 4:
                sensors.sample(cfg["sensors"], s["sensors"], s["truth"], s["tick"], s["time_us"])
            else:
                sense_and_estimate(cfg, s)


class Board:
    """The records the tick runs on (`config`, `state`: 1-record arrays), configured from the
    parameter table, starting at rest on its gear at the origin, disarmed (ground=False: in free
    space, no ground at all), its estimator aligning; the sensors' noise seeded from SIM_SEED and
    the system id."""

    def __init__(self, params, ground: bool = True, system_id: int = 1) -> None:
        self.tick_hz = int(params["SYS_LOOP_HZ"])
        if 1_000_000 % self.tick_hz:
            raise ValueError(f"SYS_LOOP_HZ = {self.tick_hz} does not divide one second in whole microseconds")
        self.config = np.zeros(1, BOARD_CONFIG)
        self.state = np.zeros(1, BOARD_STATE)
        cfg, s = self.config[0], self.state[0]
        cfg["dt_us"] = 1_000_000 // self.tick_hz
        cfg["dt_s"] = cfg["dt_us"] * 1e-6
        cfg["diagnostic_ticks"] = max(1, self.tick_hz // DIAGNOSTIC_HZ)
        self._has_ground = ground
        self._powered = False
        self.configure(params)
        s["truth"] = plant.make_plant_state(gravity_mps2=cfg["plant"]["gravity_mps2"])
        s["sensors"]["rng"]["state"] = sensors.seed_state(int(params["SIM_SEED"]), system_id)
        actuators.healthy(s["esc"], s["servo"])
        law.start(s["control"], SPIN_DIRECTION * 0.0, np.zeros(4))
        s["reference"]["R_WD"] = np.eye(3)
        mixer.disarmed(cfg["mixer"], s["outputs"])
        actuators.propeller_motion(s["esc"], s["servo"], s["propellers"])
        sensors.start(cfg["sensors"], s["sensors"], s["time_us"])
        self.power_on_estimator()
        self._powered = True

    @property
    def dt_us(self) -> int:
        return int(self.config[0]["dt_us"])

    def configure(self, params) -> None:
        """Pack the parameter table into the config (after any change)."""
        cfg = self.config[0]
        cfg["model"], cfg["plant"] = params.vehicle_model(), params.plant_model()
        position = {"k_p1": params["CTL_KP1"], "k_p2": params["CTL_KP2"], "k_p3": params["CTL_KP3"],
                    "k_h": params["CTL_KH"], "k_h1": params["CTL_KH1"], "k_h2": params["CTL_KH2"]}
        cfg["gains"] = make_gains(**position, k_w1=params["CTL_KW1"], k_w2=params["CTL_KW2"], k_w3=params["CTL_KW3"])
        pole = params["CTL_FAIL_POLE"]
        cfg["gains_degraded"] = make_gains(**position, k_w1=3.0 * pole, k_w2=3.0 * pole ** 2, k_w3=pole ** 3)
        if self._has_ground:
            cfg["ground"] = plant.make_ground(cfg["plant"], params["VEH_GEAR_R"], params["VEH_GEAR_H"],
                                              params["SIM_GND_K"], params["SIM_GND_C"], params["SIM_GND_MU"])
        cfg["mixer"] = mixer.calibrate(params)
        cfg["limits"] = make_limits(*mixer.tilt_travel_rad(cfg["mixer"]), params["SRV_RATE_MAX"])
        cfg["actuators"] = actuators.configure(params, float(cfg["dt_s"]))
        cfg["fd"] = failure_detector.configure(params, float(cfg["dt_s"]))
        cfg["measured_accelerations"] = bool(params["CTL_ACC_FB"])
        cfg["compensate"] = bool(params["CTL_COMP"])
        was_truth = bool(cfg["estimator"]["truth"])
        cfg["sensors"] = sensors.configure(params, float(cfg["dt_s"]))
        cfg["estimator"] = estimator.configure(params, float(cfg["dt_s"]), sensors.EARTH_FIELD_W_GAUSS)
        if self._powered and was_truth != bool(cfg["estimator"]["truth"]):
            self.restart_estimator()        # switched: from the true state now, not a stale filter

    def power_on_estimator(self) -> None:
        """The estimator as at power-on: aligning from the sensors' next samples (the vehicle
        should be at rest), or the true state with SIM_EST_TRUTH."""
        cfg, s = self.config[0], self.state[0]
        self.restart_estimator()
        if not cfg["estimator"]["truth"]:
            estimator.start(cfg["estimator"], s["estimator"], s["sensors"], s["estimate"], s["time_us"])

    def restart_estimator(self) -> None:
        """The sensors' readings and the estimate of the plant's state now: the truth path with no
        acceleration remembered, the filter restarted from the true state (estimator.reset)."""
        cfg, s = self.config[0], self.state[0]
        sensors.resample(cfg["sensors"], s["sensors"], s["truth"], s["time_us"])
        s["imu_memory"]["v_W_mps"] = s["truth"]["v_W_mps"]
        s["imu_memory"]["omega_B_radps"] = s["truth"]["omega_B_radps"]
        if cfg["estimator"]["truth"]:
            estimate(cfg, s)
            estimator.mark_truth(s["estimator"])
        else:
            gyro_bias_B_radps, accel_bias_B_mps2 = np.empty(3), np.empty(3)
            sensors.reading_biases(cfg["sensors"], s["sensors"], gyro_bias_B_radps, accel_bias_B_mps2)
            estimator.reset(cfg["estimator"], s["estimator"], s["sensors"], s["truth"], s["estimate"], s["time_us"],
                            gyro_bias_B_radps, accel_bias_B_mps2)

    def run(self, program: np.ndarray, n_ticks: int) -> int:
        """Up to n_ticks ticks (see run_ticks); returns how many ran."""
        return run_ticks(self.config, self.state, program, n_ticks)
