"""Headless flight along a precomputed trajectory: reference -> law -> (mixer) -> actuators -> plant.

The loop of the paper's simulations (section IV) with no vehicle logic around it: the vehicle
starts in the air at the trajectory's first sample with w = w_rest, as in the paper. Used by
`tiltquad paper` and by the benchmark. The fast path runs the whole flight in one compiled
kernel (firmware_sim.tick_fast.fly_kernel); the plain path below is its specification.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller import law as spec_law
from controller.feedforward import NeglectedTorqueFeedforward
from controller import law_fast, trajectory_fast
from controller.rotations import quat_to_rot, rot_to_quat
from controller.trajectory import Trajectory
from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim.actuators import EscBank, ServoBank
from firmware_sim.mixer import Mixer, MixerOutput
from firmware_sim.params import ParameterTable
from firmware_sim.plant import Plant, PlantState, PropellerInputs
from firmware_sim import plant_fast, tick_fast

#: Actuator parameters that make the ESCs and servos ideal (the paper's assumption).
IDEAL_ACTUATORS = {"ESC_TAU": 0.0, "SRV_TAU": 0.0, "SRV_RATE_MAX": 100.0}


@dataclass
class FlightLog:
    """Samples of one flight, one row per tick (n rows)."""

    t_s: np.ndarray                 # (n,)
    p_W_m: np.ndarray               # (n, 3)
    p_d_W_m: np.ndarray             # (n, 3)
    R_WD: np.ndarray                # (n, 3, 3) reference attitude
    e_p_W_m: np.ndarray             # (n, 3) p_d - p
    e_R_rad: np.ndarray             # (n, 3) eq (16)
    tilt_rad: np.ndarray            # (n, 4) plant tilt angles
    w: np.ndarray                   # (n, 4) the law's signed squared speeds [rad^2/s^2]
    rotor_speed_radps: np.ndarray   # (n, 4) plant rotor speeds
    H: np.ndarray                   # (n,) eq (18)
    sigma_min_A: np.ndarray         # (n,)
    saturations: int = 0
    rotor_min_clamps: int = 0

    @property
    def norm_w(self) -> np.ndarray:
        return np.linalg.norm(self.w, axis=1)


def fly_trajectory(trajectory: Trajectory, params: ParameterTable, fast: bool = True, with_mixer: bool = False,
                   compensate: bool = False, log_every: int = 1, duration_s: float | None = None) -> FlightLog:
    """Fly the trajectory at SYS_LOOP_HZ from rest at its first sample; return the log.

    fast: the whole loop in one compiled kernel (firmware_sim.tick_fast); else the plain numpy
    specification, stage by stage. duration_s: stop after this long (default: the whole trajectory).
    """
    tick_hz = int(params["SYS_LOOP_HZ"])
    dt_s = 1.0 / tick_hz
    model = params.vehicle_model()
    gains = spec_law.Gains(k_p1=params["CTL_KP1"], k_p2=params["CTL_KP2"], k_p3=params["CTL_KP3"],
                           k_w1=params["CTL_KW1"], k_w2=params["CTL_KW2"], k_w3=params["CTL_KW3"],
                           k_h=params["CTL_KH"], k_h1=params["CTL_KH1"], k_h2=params["CTL_KH2"])
    start = trajectory.sample(0.0)
    plant_state = PlantState(p_W_m=start.p_W_m.copy(), q_WB=rot_to_quat(start.R_WD))
    esc, servo = EscBank(params), ServoBank(params)
    mixer = Mixer(params)
    w_rest = model.rotor_speed_rest_radps
    state = spec_law.ControllerState(w=SPIN_DIRECTION * w_rest**2, alpha_rad=np.zeros(4))
    esc.reset(SPIN_DIRECTION * w_rest)
    servo.reset(np.zeros(4))

    n_ticks = int(round((trajectory.duration_s if duration_s is None else duration_s) * tick_hz)) + 1
    n_log = (n_ticks + log_every - 1) // log_every
    log = FlightLog(np.zeros(n_log), np.zeros((n_log, 3)), np.zeros((n_log, 3)), np.zeros((n_log, 3, 3)),
                    np.zeros((n_log, 3)), np.zeros((n_log, 3)), np.zeros((n_log, 4)), np.zeros((n_log, 4)),
                    np.zeros((n_log, 4)), np.zeros(n_log), np.zeros(n_log))
    if fast:
        _fly_fast(trajectory, params, model, gains, plant_state, state, esc, servo, mixer, with_mixer, compensate,
                  dt_s, n_ticks, log_every, log)
        return log
    plant = Plant(params.plant_model(), plant_state, ground=False)
    feedforward = NeglectedTorqueFeedforward(dt_s) if compensate else None
    mix = MixerOutput()
    inputs = PropellerInputs()
    last = None
    measured_acceleration = bool(params["CTL_ACC_FB"])
    prev_v, prev_omega = np.zeros(3), np.zeros(3)
    for k in range(n_ticks):
        t = k * dt_s
        ref = trajectory.sample(t)
        s = plant.state
        if measured_acceleration:
            meas = spec_law.Measurement(s.p_W_m, s.v_W_mps, quat_to_rot(s.q_WB), s.omega_B_radps,
                                        (s.v_W_mps - prev_v) / dt_s, (s.omega_B_radps - prev_omega) / dt_s)
        else:
            meas = spec_law.Measurement(s.p_W_m, s.v_W_mps, quat_to_rot(s.q_WB), s.omega_B_radps)
        prev_v, prev_omega = s.v_W_mps.copy(), s.omega_B_radps.copy()
        disturbance = None
        if feedforward is not None:
            disturbance = feedforward.update(model, state, last, meas)
        out = spec_law.compute(model, gains, state, meas, ref, disturbance)
        if k % log_every == 0:
            i = k // log_every
            log.t_s[i] = t
            log.p_W_m[i] = s.p_W_m
            log.p_d_W_m[i] = ref.p_W_m
            log.R_WD[i] = ref.R_WD
            log.e_p_W_m[i] = out.e_p_W_m
            log.e_R_rad[i] = out.e_R_rad
            log.tilt_rad[i] = servo.tilt_rad
            log.w[i] = state.w
            log.rotor_speed_radps[i] = esc.rotor_speed_radps
            log.H[i] = out.H
            log.sigma_min_A[i] = out.sigma_min_A
        last = out
        state, held = spec_law.integrate(state, out, dt_s, model)
        log.rotor_min_clamps += held
        speed_cmd = np.sign(state.w) * np.sqrt(np.abs(state.w))
        if with_mixer:
            mixer.to_outputs(speed_cmd, state.alpha_rad, out=mix)
            if mix.saturated.any():
                log.saturations += int(mix.saturated.sum())
            speed_cmd, tilt_cmd = mix.rotor_speed_radps, mix.tilt_rad
        else:
            tilt_cmd = state.alpha_rad
        esc.step(speed_cmd, dt_s)
        servo.step(tilt_cmd, dt_s)
        inputs.rotor_speed_radps = esc.rotor_speed_radps
        inputs.rotor_accel_radps2 = esc.rotor_accel_radps2
        inputs.thrust_scale = esc.thrust_scale
        inputs.tilt_rad = servo.tilt_rad
        inputs.tilt_rate_radps = servo.tilt_rate_radps
        inputs.tilt_accel_radps2 = servo.tilt_accel_radps2
        plant.step(inputs, dt_s)
    return log


def _fly_fast(trajectory: Trajectory, params: ParameterTable, model, gains, plant_state: PlantState,
              state: spec_law.ControllerState, esc: EscBank, servo: ServoBank, mixer: Mixer, with_mixer: bool,
              compensate: bool, dt_s: float, n_ticks: int, log_every: int, log: FlightLog) -> None:
    """The loop of fly_trajectory in firmware_sim.tick_fast.fly_kernel, writing into log."""
    plant_x = np.zeros(plant_fast.N_STATE)
    plant_fast.pack_state(plant_state, plant_x)
    law_x = np.concatenate([state.w, state.alpha_rad])
    flags = np.array([with_mixer, compensate, bool(params["CTL_ACC_FB"])], dtype=np.int64)
    counters = np.zeros(3, dtype=np.int64)
    r_log = log.R_WD.reshape(len(log.t_s), 9)
    tick_fast.fly_kernel(trajectory_fast.pack_trajectory(trajectory), law_fast.pack_params(model, gains),
                         plant_fast.pack_params(params.plant_model()), tick_fast.pack_mixer(mixer),
                         tick_fast.pack_actuators(esc, servo, dt_s), tick_fast.pack_feedforward(model, dt_s), flags,
                         n_ticks, log_every, plant_x, law_x, esc.state, servo.state, counters, log.t_s, log.p_W_m,
                         log.p_d_W_m, r_log, log.e_p_W_m, log.e_R_rad, log.tilt_rad, log.w, log.rotor_speed_radps,
                         log.H, log.sigma_min_A)
    if counters[2] >= 0:
        raise np.linalg.LinAlgError(f"Singular matrix: A(alpha, w) lost row rank at tick {counters[2]}")
    log.saturations = int(counters[0])
    log.rotor_min_clamps = int(counters[1])
