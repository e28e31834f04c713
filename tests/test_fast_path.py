"""The compiled fast path (controller.law_fast, controller.trajectory_fast, firmware_sim.plant_fast,
firmware_sim.tick_fast) against the specification (controller.law, controller.trajectory,
firmware_sim.plant, firmware_sim.mixer, firmware_sim.actuators): single evaluations at random
points, then closed-loop flights."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller import law
from controller import jit, law_fast, trajectory_fast
from controller.law_fast import FastLaw
from controller.rotations import quat_to_rot, rot_to_quat, rot_x, so3_exp
from controller.trajectory import (MotionLimits, ReferenceSample, Retargetable, Trajectory, Waypoint,
                                   paper_simulation_1, paper_simulation_2)
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel
from firmware_sim import tick_fast
from firmware_sim.actuators import EscBank, ServoBank
from firmware_sim.mixer import Mixer
from firmware_sim.params import ParameterTable
from firmware_sim.plant import Plant, PlantState, PropellerInputs
from firmware_sim.plant_fast import FastPlant
from firmware_sim.trajectory_flight import IDEAL_ACTUATORS, fly_trajectory
from firmware_sim.vehicle import Vehicle

MODEL = VehicleModel()
GAINS = law.Gains()
DT_S = 0.001


def max_rel(actual, expected):
    """Normwise relative difference max|a - e| / max|e|."""
    return float(np.max(np.abs(np.asarray(actual) - np.asarray(expected))) / np.max(np.abs(expected)))


def random_law_inputs(rng):
    speeds = MODEL.hover_rotor_speed_radps * rng.uniform(0.55, 1.6, 4) * SPIN_DIRECTION
    state = law.ControllerState(w=speeds * np.abs(speeds), alpha_rad=rng.uniform(-2.5, 2.5, 4))
    meas = law.Measurement(rng.normal(size=3), rng.normal(size=3), so3_exp(rng.normal(size=3)), rng.normal(size=3))
    ref = ReferenceSample(*(rng.normal(size=3) for _ in range(4)), so3_exp(rng.normal(size=3)),
                          *(rng.normal(size=3) for _ in range(3)))
    return state, meas, ref


VARIANTS = ["paper", "torque_feedforward", "measured_a", "measured_a_and_omega_dot"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_law_matches_the_specification_at_random_states_and_references(variant):
    rng = np.random.default_rng(VARIANTS.index(variant))
    fast = FastLaw(MODEL, GAINS)
    for _ in range(100):
        state, meas, ref = random_law_inputs(rng)
        torque = 0.02 * rng.normal(size=3) if variant != "paper" else None
        if variant.startswith("measured"):
            omega_dot = rng.normal(size=3) if variant == "measured_a_and_omega_dot" else None
            meas = dataclasses.replace(meas, a_W_mps2=rng.normal(size=3), omega_dot_B_radps2=omega_dot)
        spec = law.compute(MODEL, GAINS, state, meas, ref, torque)
        out = fast.compute(state, meas, ref, torque)
        for name in ("jerk_ref_W_mps3", "omega_ddot_ref_radps3", "e_p_W_m", "e_R_rad"):
            assert max_rel(getattr(out, name), getattr(spec, name)) < 1e-9, name
        assert abs(out.H - spec.H) <= 1e-9 * spec.H
        assert abs(out.sigma_min_A - spec.sigma_min_A) <= 1e-9 * spec.sigma_min_A
        assert max_rel(out.w_dot, spec.w_dot) < 1e-9
        assert max_rel(out.tilt_rate_radps, spec.tilt_rate_radps) < 1e-9


def test_law_refuses_where_A_loses_rank_like_the_specification():
    state = law.ControllerState(w=np.zeros(4))
    meas = law.Measurement(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3))
    ref = ReferenceSample.at_rest(np.zeros(3), np.eye(3))
    with pytest.raises(np.linalg.LinAlgError):
        law.compute(MODEL, GAINS, state, meas, ref)
    with pytest.raises(np.linalg.LinAlgError):
        FastLaw(MODEL, GAINS).compute(state, meas, ref)


def test_law_update_repacks_model_and_gains():
    rng = np.random.default_rng(4)
    state, meas, ref = random_law_inputs(rng)
    fast = FastLaw(MODEL, GAINS)
    before = fast.compute(state, meas, ref)
    model = dataclasses.replace(MODEL, mass_kg=1.3, I_B_kgm2=np.diag([0.03, 0.02, 0.05]))
    gains = dataclasses.replace(GAINS, k_p1=9.0, k_w3=20.0, k_h=1.0e4)
    fast.update(model, gains)
    spec = law.compute(model, gains, state, meas, ref)
    out = fast.compute(state, meas, ref)
    assert max_rel(out.jerk_ref_W_mps3, before.jerk_ref_W_mps3) > 1e-3
    assert max_rel(out.jerk_ref_W_mps3, spec.jerk_ref_W_mps3) < 1e-9
    assert max_rel(out.omega_ddot_ref_radps3, spec.omega_ddot_ref_radps3) < 1e-9
    assert abs(out.sigma_min_A - spec.sigma_min_A) <= 1e-9 * spec.sigma_min_A


def test_compute_arrays_writes_the_flat_layout_and_rejects_other_dtypes():
    rng = np.random.default_rng(5)
    state, meas, ref = random_law_inputs(rng)
    fast = FastLaw(MODEL, GAINS)
    expected = fast.compute(state, meas, ref)
    x = np.concatenate([state.w, state.alpha_rad])
    flat_meas, flat_ref = np.zeros(law_fast.N_MEAS), np.zeros(law_fast.N_REF)
    law_fast.pack_measurement(meas, flat_meas)
    law_fast.pack_reference(ref, flat_ref)
    out = np.full(law_fast.N_OUT, np.nan)
    fast.compute_arrays(x, flat_meas, flat_ref, np.zeros(law_fast.N_DIST), out)
    np.testing.assert_array_equal(out[law_fast.O_W_DOT], expected.w_dot)
    np.testing.assert_array_equal(out[law_fast.O_TILT_RATE], expected.tilt_rate_radps)
    np.testing.assert_array_equal(out[law_fast.O_E_R], expected.e_R_rad)
    assert out[law_fast.O_SIGMA_MIN] == expected.sigma_min_A
    # Eagerly compiled for float64: another dtype is refused, never compiled inside the loop.
    with pytest.raises(TypeError):
        fast.compute_arrays(x.astype(np.float32), flat_meas, flat_ref, np.zeros(law_fast.N_DIST), out)


def random_plant_state(rng):
    return PlantState(np.array([*rng.normal(size=2), rng.uniform(-0.05, 0.1)]), rng.normal(size=3),
                      rot_to_quat(so3_exp(rng.normal(size=3))), 2.0 * rng.normal(size=3))


def random_inputs(rng, lifting=False):
    """Random propeller motion; lifting: upright arms at high speed, thrust well above the weight."""
    speed = rng.uniform(450.0, 650.0, 4) * SPIN_DIRECTION if lifting else rng.uniform(-650.0, 650.0, 4)
    tilt = rng.uniform(-0.3, 0.3, 4) if lifting else rng.uniform(-3.0, 3.0, 4)
    return PropellerInputs(rotor_speed_radps=speed, rotor_accel_radps2=500.0 * rng.normal(size=4),
                           tilt_rad=tilt, tilt_rate_radps=2.0 * rng.normal(size=4),
                           tilt_accel_radps2=5.0 * rng.normal(size=4),
                           thrust_scale=np.ones(4) if lifting else rng.uniform(0.5, 1.0, 4))


def test_plant_derivatives_and_wrench_match_the_specification():
    rng = np.random.default_rng(6)
    spec, fast = Plant(MODEL), FastPlant(MODEL)
    for _ in range(300):
        state, inputs = random_plant_state(rng), random_inputs(rng)
        for a, b in zip(fast.derivatives(state, inputs), spec.derivatives(state, inputs)):
            assert max_rel(a, b) < 1e-12
        for a, b in zip(fast.wrench(inputs), spec.wrench(inputs)):
            assert max_rel(a, b) < 1e-12


def test_plant_steps_match_the_specification_in_the_air_and_on_the_ground():
    rng = np.random.default_rng(7)
    branches = {"air": 0, "resting": 0, "lifting": 0}
    for k in range(300):
        state, inputs = random_plant_state(rng), random_inputs(rng, lifting=k % 2 == 1)
        on_ground = bool(rng.integers(2))
        spec, fast = Plant(MODEL, state.copy()), FastPlant(MODEL, state.copy())
        spec.on_ground = fast.on_ground = on_ground
        new_spec, new_fast = spec.step(inputs, DT_S), fast.step(inputs, DT_S)
        assert fast.on_ground == spec.on_ground
        for name in ("p_W_m", "v_W_mps", "q_WB", "omega_B_radps"):
            a, b = getattr(new_fast, name), getattr(new_spec, name)
            assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.max(np.abs(b))), name
        for name in ("a_W_mps2", "specific_force_B_mps2"):
            a, b = getattr(fast, name), getattr(spec, name)
            assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.max(np.abs(b))), name
        if new_spec.p_W_m[2] > 0.0:
            branches["air"] += 1
        else:
            branches["resting" if not np.any(new_spec.omega_B_radps) else "lifting"] += 1
    assert min(branches.values()) > 10, branches


def test_plant_state_semantics_follow_the_specification():
    fast = FastPlant(MODEL, ground=False)
    inputs = PropellerInputs(rotor_speed_radps=MODEL.hover_rotor_speed_radps * SPIN_DIRECTION * 1.01)
    fast.state.p_W_m[:] = [0.1, 0.2, 1.0]                       # in-place edits reach the plant
    held = fast.step(inputs, DT_S)
    held_p = held.p_W_m.copy()
    assert held_p[0] == 0.1 and held_p[2] > 1.0
    fast.step(inputs, DT_S)
    np.testing.assert_array_equal(held.p_W_m, held_p)          # a state handed out keeps its values
    fast.state = PlantState(p_W_m=np.array([5.0, 0.0, 2.0]))    # a replaced state is picked up
    assert fast.step(inputs, DT_S).p_W_m[0] == 5.0
    fast.state.v_W_mps = np.array([1.0, 0.0, 0.0])              # so is a replaced array
    assert fast.step(inputs, DT_S).p_W_m[0] == pytest.approx(5.0 + DT_S)
    heavy = dataclasses.replace(MODEL, mass_kg=2.0)
    fast.model = heavy                                          # a new model is repacked
    spec = Plant(heavy, fast.state.copy(), ground=False)
    np.testing.assert_allclose(fast.step(inputs, DT_S).v_W_mps, spec.step(inputs, DT_S).v_W_mps, rtol=0, atol=1e-12)


def fly(compute, plant, ticks):
    """Closed loop at 1 kHz: law -> dynamic extension -> ideal actuators -> plant; (p, R) per tick."""
    state = law.ControllerState.hover(MODEL)
    ref = ReferenceSample.at_rest(np.array([0.3, -0.2, 1.2]), rot_x(0.5))
    tilt_rate = np.zeros(4)
    positions, attitudes = np.empty((ticks, 3)), np.empty((ticks, 3, 3))
    for k in range(ticks):
        s = plant.state
        out = compute(state, law.Measurement(s.p_W_m, s.v_W_mps, quat_to_rot(s.q_WB), s.omega_B_radps), ref)
        state, _ = law.integrate(state, out, DT_S, MODEL)
        speed = np.sign(state.w) * np.sqrt(np.abs(state.w))
        plant.step(PropellerInputs(rotor_speed_radps=speed, rotor_accel_radps2=out.w_dot / (2.0 * np.abs(speed)),
                                   tilt_rad=state.alpha_rad, tilt_rate_radps=out.tilt_rate_radps,
                                   tilt_accel_radps2=(out.tilt_rate_radps - tilt_rate) / DT_S), DT_S)
        tilt_rate = out.tilt_rate_radps
        positions[k] = plant.state.p_W_m
        attitudes[k] = quat_to_rot(plant.state.q_WB)
    return positions, attitudes


def test_closed_loop_flight_of_fast_path_follows_the_specification():
    """10 s at 1 kHz from hover at 1 m towards p_d offset by (0.3, -0.2, 0.2) m with R_d = Rx(0.5)."""
    ticks = 10_000
    start = PlantState(p_W_m=np.array([0.0, 0.0, 1.0]))
    p_spec, r_spec = fly(lambda s, m, r: law.compute(MODEL, GAINS, s, m, r), Plant(MODEL, start.copy()), ticks)
    p_fast, r_fast = fly(FastLaw(MODEL, GAINS).compute, FastPlant(MODEL, start.copy()), ticks)
    assert np.max(np.abs(p_spec[-1] - p_spec[0])) > 0.1              # it flew somewhere
    assert np.max(np.abs(p_fast - p_spec)) < 1e-9
    rotation_error = np.einsum("kji,kjl->kil", r_spec, r_fast)       # R_spec^T R_fast
    skew = 0.5 * (rotation_error - rotation_error.transpose(0, 2, 1))
    angle = np.linalg.norm(np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=1), axis=1)   # sin(angle)
    assert np.max(angle) < 1e-9


# ---- reference sampling, mixer, actuator models, the fused headless loop (firmware_sim.tick_fast) ----

def flat_reference(sample):
    out = np.zeros(law_fast.N_REF)
    law_fast.pack_reference(sample, out)
    return out


def test_trajectory_sampler_matches_the_specification():
    for trajectory in (paper_simulation_1(), paper_simulation_2(), Trajectory([Waypoint(np.ones(3), rot_x(0.3))],
                                                                              MotionLimits(1.0, 1.0, 1.0, 1.0))):
        program, out = trajectory_fast.pack_trajectory(trajectory), np.zeros(law_fast.N_REF)
        for t in np.arange(-0.5, trajectory.duration_s + 0.5, 0.0173):
            trajectory_fast.sample_trajectory(program, t, out)
            np.testing.assert_allclose(out, flat_reference(trajectory.sample(t)), rtol=0, atol=1e-13)


def test_retargetable_sampler_matches_the_specification_through_every_kind_of_change():
    rng = np.random.default_rng(8)
    ref = Retargetable(ReferenceSample.at_rest(np.zeros(3), np.eye(3)), MotionLimits(1.0, 1.0, 1.0, 0.5))
    out, shapes = np.zeros(law_fast.N_REF), set()
    for k in range(12_000):
        t = k * DT_S
        if k == 100:                # one attitude factor, from rest
            ref.retarget_orientation(t, rot_x(0.2))
        if k % 500 == 250:
            what = k // 500 % 6
            if what == 0:           # a retarget during a move: two segments at once
                ref.retarget_position(t, rng.normal(size=3))
                ref.retarget_position(t, rng.normal(size=3))
            elif what == 1:         # and two attitude factors
                ref.retarget_orientation(t, so3_exp(rng.normal(size=3)))
                ref.retarget_orientation(t, so3_exp(rng.normal(size=3)))
            elif what == 2:
                ref.stream_position(t, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3))
            elif what == 3:
                ref.stream_orientation(t, so3_exp(rng.normal(size=3)), rng.normal(size=3))
            elif what == 4:
                ref.retarget_pose(t, rng.normal(size=3), so3_exp(rng.normal(size=3)))
            else:
                ref.hold_position(t)
                ref.hold_orientation(t)
        if t >= ref.next_fold_s:
            ref.fold(t)
        program = trajectory_fast.pack_retargetable(ref)
        assert t < program[0]
        shapes.add((program[1] > 0, program[2], program[3], program[4]))
        trajectory_fast.sample_retargetable(program, t, out)
        expected = flat_reference(ref.sample(t))
        np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12 * max(1.0, np.max(np.abs(expected))))
    # at rest, a stream, segments, one and several attitude factors were all met
    assert {s[0] for s in shapes} == {False, True} and {s[2] for s in shapes} >= {0, 1, 2}
    assert {min(s[3], 2) for s in shapes} == {0, 1, 2}


MIXER_CASES = [{}, {"PWM_MAIN_REV": 0b1010_0101, "SRV_ANG_LIM_EN": 1, "SRV_ANG_MIN": -0.7, "SRV_ANG_MAX": 2.5},
               {"PWM_MAIN_MIN1": 1100, "PWM_MAIN_TRIM6": 1620, "SRV_RAD_PER_US": 0.004}]


@pytest.mark.parametrize("overrides", MIXER_CASES)
def test_mixer_kernel_matches_the_mixer_bit_for_bit(overrides):
    mixer = Mixer(ParameterTable(overrides))
    cal = tick_fast.pack_mixer(mixer)
    rng = np.random.default_rng(9)
    outputs, saturated, speed, tilt = np.zeros(8, dtype=np.int64), np.zeros(8, dtype=bool), np.zeros(4), np.zeros(4)
    # random commands, whole and half pulses (rounding), beyond the ends, the wrong spin, NaN
    commands = [(rng.uniform(-800, 800, 4), rng.uniform(-4, 4, 4)) for _ in range(300)]
    commands += [(SPIN_DIRECTION * (0.7 * np.array([100.5, 200.5, 300.5, 1.5])),
                  np.pi / 500 * np.array([0.5, 1.5, -0.5, 2.5])),
                 (np.array([np.nan, 1.0, -1.0, np.nan]), np.array([np.nan, 0.0, np.nan, 1.0]))]
    for rotor_cmd, tilt_cmd in commands:
        expected = mixer.to_outputs(rotor_cmd, tilt_cmd)
        n_sat = tick_fast.mixer_kernel(cal, rotor_cmd, tilt_cmd, outputs, saturated, speed, tilt)
        np.testing.assert_array_equal(outputs, expected.outputs_us)
        np.testing.assert_array_equal(saturated, expected.saturated)
        np.testing.assert_array_equal(speed, expected.rotor_speed_radps)
        np.testing.assert_array_equal(tilt, expected.tilt_rad)
        assert n_sat == expected.saturated.sum()


@pytest.mark.parametrize("overrides", [{}, IDEAL_ACTUATORS, {"SRV_ANG_LIM_EN": 1, "SRV_ANG_MIN": -0.3,
                                                              "SRV_RATE_MAX": 2.0, "ESC_TAU": 0.01}])
def test_actuator_kernels_match_the_banks_bit_for_bit_with_faults(overrides):
    params = ParameterTable(overrides)
    esc, servo = EscBank(params), ServoBank(params)
    fast_esc, fast_servo = EscBank(params), ServoBank(params)
    for bank in (esc, fast_esc):
        bank.set_fault(1, stopped=True)
        bank.set_fault(2, thrust_scale=0.5)
    for bank in (servo, fast_servo):
        bank.set_stuck(3, 0.2)
    act, u = tick_fast.pack_actuators(fast_esc, fast_servo, DT_S), np.zeros(24)
    rng = np.random.default_rng(10)
    for k in range(400):
        speeds, tilts = rng.uniform(-800, 800, 4), rng.uniform(-2, 2, 4)
        esc.step(speeds, DT_S)
        servo.step(tilts, DT_S)
        tick_fast.actuators_kernel(act, fast_esc.state, fast_servo.state, speeds, tilts, u)
        np.testing.assert_array_equal(fast_esc.state, esc.state)
        np.testing.assert_array_equal(fast_servo.state, servo.state)
    np.testing.assert_array_equal(u, np.concatenate([esc.rotor_speed_radps, esc.rotor_accel_radps2, servo.tilt_rad,
                                                     servo.tilt_rate_radps, servo.tilt_accel_radps2,
                                                     esc.thrust_scale]))


@pytest.mark.parametrize("case", ["mixer_and_lags", "feedforward_model_accelerations", "ideal_actuators"])
def test_headless_flight_on_the_fused_kernel_follows_the_specification_for_10_s(case):
    overrides, kwargs = {"mixer_and_lags": ({}, {"with_mixer": True}),
                         "feedforward_model_accelerations": ({"CTL_ACC_FB": 0}, {"compensate": True}),
                         "ideal_actuators": (IDEAL_ACTUATORS, {})}[case]
    trajectory, params = paper_simulation_2(), ParameterTable(overrides)
    fast = fly_trajectory(trajectory, params, fast=True, duration_s=10.0, **kwargs)
    spec = fly_trajectory(trajectory, params, fast=False, duration_s=10.0, **kwargs)
    assert np.max(np.abs(spec.p_W_m[-1] - spec.p_W_m[0])) > 1.0         # it flew somewhere
    assert np.max(np.abs(fast.p_W_m - spec.p_W_m)) < 1e-9
    for name in ("e_R_rad", "e_p_W_m", "tilt_rad", "rotor_speed_radps"):
        assert np.max(np.abs(getattr(fast, name) - getattr(spec, name))) < 1e-9, name
    assert max_rel(fast.w, spec.w) < 1e-9 and max_rel(fast.H, spec.H) < 1e-9
    assert max_rel(fast.sigma_min_A, spec.sigma_min_A) < 1e-9
    assert (fast.saturations, fast.rotor_min_clamps) == (spec.saturations, spec.rotor_min_clamps)


def test_vehicle_on_the_compiled_tick_follows_the_specification_for_10_s():
    """The firmware (vehicle logic, live reference, law, mixer, actuators, plant) armed on the ground, spun
    up and flown in OFFBOARD to the paper's square (position and attitude setpoints at 50 Hz) for 10 s."""
    from tools.bench import fly_square_offboard

    logs = {}
    for fast in (True, False):
        vehicle = Vehicle(ParameterTable(), fast=fast)
        fly_square_offboard(vehicle)
        rows = []
        for _ in range(10_000):
            vehicle.step()
            s, internals = vehicle.snapshot(), vehicle.internals
            rows.append(np.concatenate([s.p_W_m, s.v_W_mps, s.q_WB, s.omega_B_radps, s.rotor_speed_radps, s.tilt_rad,
                                        s.outputs_us, s.p_d_W_m, s.q_d_WB, internals["w"] / 1e5,
                                        [internals["H"] / 1e5, internals["sigma_min_A"]]]))
        logs[fast] = (np.array(rows), dict(vehicle.counters), vehicle.phase, vehicle.mode)
    (fast, fast_counters, *fast_state), (spec, spec_counters, *spec_state) = logs[True], logs[False]
    assert fast_state == spec_state and fast_counters == spec_counters
    assert spec[-1, 2] > 1.0                                        # it took off and flew
    np.testing.assert_allclose(fast, spec, rtol=0, atol=1e-9)


_START_WITHOUT_SCIPY = """
import sys
import firmware_sim.vehicle, gcs_bridge.telemetry_fast, gcs_bridge.zenoh_publisher
assert "scipy" not in sys.modules, "loading the kernels imported scipy"
import numpy as np
from numba import njit
@njit(cache=False)
def dot(a, b):
    return np.dot(a, b)
assert dot(np.arange(3.0), np.arange(3.0)) == 5.0 and "scipy.linalg" in sys.modules
print("ok")
"""


def test_the_kernels_load_without_scipy_and_a_blas_kernel_still_compiles_after():
    """controller/jit.py starts numba with scipy hidden (0.1-0.15 s of start-up): nothing may
    need it then, and numba must still find BLAS for a kernel that asks for it later."""
    result = subprocess.run([sys.executable, "-c", _START_WITHOUT_SCIPY], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-2000:]


_START_LOADS_WHAT_IT_CALLS = """
from controller import law_fast
from firmware_sim import plant_fast, tick_fast
from firmware_sim.vehicle import Vehicle
vehicle = Vehicle()
vehicle.step(3)
spare = (law_fast.law_kernel, law_fast.sigma_min_kernel, plant_fast.wrench_kernel, plant_fast.derivatives_kernel,
         plant_fast.step_kernel)
assert tick_fast.vehicle_kernel.signatures and not any(k.signatures for k in spare), "a start loaded spare kernels"
from controller.law import Gains
law_fast.FastLaw(vehicle.params.vehicle_model(), Gains())
assert [len(k.signatures) for k in spare] == [1, 1, 0, 0, 0]
print("ok")
"""


def test_a_start_loads_only_the_kernels_it_calls():
    """Each cached kernel costs 10-20 ms to load: a vehicle's start loads its tick kernel (the
    law and the plant are linked inside it), not the per-stage kernels FastLaw and FastPlant
    call from Python; FastLaw compiles its own when made. The start is from a warm cache:
    compiling the tick kernel, on a cold one, types (and so compiles) the kernels it calls."""
    Vehicle()                           # the tick kernel in numba's cache, whatever ran before
    result = subprocess.run([sys.executable, "-c", _START_LOADS_WHAT_IT_CALLS], capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-2000:]


def test_a_change_to_one_kernel_file_removes_the_cached_kernels_of_all(tmp_path):
    """numba keys a cached kernel to its own file's contents: the tick kernel would keep the
    old law after law_fast.py changed. jit.invalidate_on_change removes every kernel file's
    cache when any of them changes."""
    sources = [tmp_path / name for name in ("law.py", "tick.py")]
    for path in sources:
        path.write_text("x = 1\n")

    def in_tree(path: Path) -> Path:
        return path.parent / "__pycache__"

    def cache_files(make: bool = False) -> list[Path]:
        files = [in_tree(path) / f"{path.stem}.kernel-{n}.py311{ext}" for path in sources
                 for n, ext in ((3, ".nbi"), (3, ".1.nbc"))]
        for f in files if make else ():
            f.parent.mkdir(exist_ok=True)
            f.write_bytes(b"cached")
        return [f for f in files if f.exists()]

    assert jit.invalidate_on_change(sources, in_tree)           # nothing recorded yet
    assert (in_tree(sources[0]) / "kernel_sources.sha256").exists()
    assert len(cache_files(make=True)) == 4
    assert not jit.invalidate_on_change(sources, in_tree) and len(cache_files()) == 4     # same contents
    sources[0].write_text("x = 2\n")
    assert jit.invalidate_on_change(sources, in_tree) and cache_files() == []
    assert not jit.invalidate_on_change(sources, in_tree)
    # Where no digest can be recorded, nothing is removed: numba would recompile on every start.
    cache_files(make=True)
    sources[1].write_text("x = 3\n")
    assert not jit.invalidate_on_change(sources, lambda path: path / "not-a-directory")
    assert not jit.invalidate_on_change(sources, lambda path: None)
    assert len(cache_files()) == 4


_INVALIDATES_IN_NUMBA_CACHE_DIR = """
import sys
from pathlib import Path
from numba import njit
law_fast = Path(sys.argv[1])
namespace = {}
exec(compile("def kernel():\\n    pass\\n", str(law_fast), "exec"), namespace)
cache_dir = Path(njit(cache=True)(namespace["kernel"]).stats.cache_path)   # as numba places a kernel of law_fast
assert cache_dir.is_relative_to(sys.argv[2]), cache_dir
stale = cache_dir / "law_fast.stale-7.py311.nbi"
stale.write_bytes(b"cached")
import controller.jit
print("removed" if not stale.exists() else "kept")
"""


def test_the_invalidation_reaches_the_cache_in_numba_cache_dir(tmp_path):
    """With NUMBA_CACHE_DIR set, numba caches the kernels there and not in __pycache__: a cache
    there, with no digest of the sources beside it, is removed at the first start; then kept."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    law_fast = Path(jit.__file__).resolve().parent / "law_fast.py"

    def start() -> str:
        result = subprocess.run([sys.executable, "-c", _INVALIDATES_IN_NUMBA_CACHE_DIR, str(law_fast), str(tmp_path)],
                                capture_output=True, text=True, timeout=120, env=env)
        assert result.returncode == 0, result.stderr[-2000:]
        return result.stdout.strip()

    assert start() == "removed"
    assert start() == "kept"
    assert list(tmp_path.glob("controller_*/kernel_sources.sha256"))


def test_kernel_cache_dir_follows_numba_cache_dir(tmp_path, monkeypatch):
    import numba

    source = tmp_path / "kernels.py"
    source.write_text("x = 1\n")
    assert jit.kernel_cache_dir(source) == tmp_path / "__pycache__"
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "cache"))
    assert jit.kernel_cache_dir(source).parent == tmp_path / "cache"


def test_every_file_with_kernels_is_a_kernel_source():
    root = Path(jit.__file__).resolve().parents[1]
    with_kernels = {path for package in ("controller", "firmware_sim", "gcs_bridge", "tools")
                    for path in (root / package).glob("*.py") if "@njit" in path.read_text()}
    assert with_kernels == set(jit.KERNEL_SOURCES)


def test_numba_caches_the_kernels_where_the_invalidation_looks():
    Vehicle()                           # the tick kernel: loaded from the cache, or compiled into it
    cache_dir = Path(tick_fast.vehicle_kernel.stats.cache_path)
    assert cache_dir == jit.kernel_cache_dir(Path(tick_fast.__file__).resolve())
    assert list(cache_dir.glob("tick_fast.*.nbi")) and list(cache_dir.glob("tick_fast.*.nbc"))


_START_FROM_THE_CACHE = """
import sys
from firmware_sim.vehicle import Vehicle
vehicle = Vehicle()
vehicle.arm()
vehicle.takeoff(1.0)
vehicle.step(4000)
loaded = "numba.np.arraymath" in sys.modules
sys.path.insert(0, sys.argv[1])
from other import other
snapshot = vehicle.snapshot()
print(loaded, other(1.0), "numba.np.arraymath" in sys.modules,
      repr((snapshot.p_W_m.tolist(), snapshot.rotor_speed_radps.tolist())))
"""


def test_a_start_loads_the_kernels_from_the_cache_without_numba_s_registries(tmp_path):
    """A start whose kernels are cached loads them with numba's runtime alone (its registries,
    0.14-0.38 s of a start, stay unloaded) and flies the same ticks as this process; a function
    of another file that numba caches loads as numba loads it, registries and all."""
    vehicle = Vehicle()                 # the tick kernel in the cache: loaded from it, or compiled into it
    assert vehicle.arm().accepted and vehicle.takeoff(1.0).accepted
    vehicle.step(4000)
    other_source = tmp_path / "other.py"
    other_source.write_text("from numba import njit\n\n@njit(cache=True)\ndef other(x):\n    return x + 1.0\n")

    def start() -> list[str]:
        result = subprocess.run([sys.executable, "-c", _START_FROM_THE_CACHE, str(tmp_path)],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]
        return result.stdout.split(" ", 3)

    start()                             # compiles the other function into its cache
    loaded, other, other_loaded, flown = start()
    assert (loaded, other, other_loaded) == ("False", "2.0", "True")
    snapshot = vehicle.snapshot()
    assert snapshot.p_W_m[2] > 0.1
    assert flown.strip() == repr((snapshot.p_W_m.tolist(), snapshot.rotor_speed_radps.tolist()))


_START_WITH_THE_RUNTIME_CACHED = """
import controller.jit
from numba.core.runtime import nrtdynmod


def refuse(ctx):
    raise AssertionError("numba's runtime was compiled, not loaded")


nrtdynmod.create_nrt_module = refuse
from firmware_sim.vehicle import Vehicle
vehicle = Vehicle()
vehicle.arm()
vehicle.takeoff(1.0)
vehicle.step(4000)
snapshot = vehicle.snapshot()
print(repr((snapshot.p_W_m.tolist(), snapshot.rotor_speed_radps.tolist())))
"""


def test_a_start_loads_numba_s_runtime_from_its_object_code_in_the_cache():
    from numba.core.registry import cpu_target
    from numba.core.runtime import rtsys
    vehicle = Vehicle()                 # numba's runtime: loaded from the cache, or compiled into it
    assert vehicle.arm().accepted and vehicle.takeoff(1.0).accepted
    vehicle.step(4000)
    path = jit.runtime_cache_path(cpu_target.target_context.codegen())
    assert path.parent == jit.kernel_cache_dir(jit.KERNEL_SOURCES[0]) and rtsys.library is not None
    assert path.exists()
    result = subprocess.run([sys.executable, "-c", _START_WITH_THE_RUNTIME_CACHED], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    snapshot = vehicle.snapshot()
    assert snapshot.p_W_m[2] > 0.1
    assert result.stdout.strip() == repr((snapshot.p_W_m.tolist(), snapshot.rotor_speed_radps.tolist()))


class _Codegen:
    """numba's codegen as _load_runtime sees it: records what it is asked to load."""

    def __init__(self) -> None:
        self.asked = []

    def unserialize_library(self, state):
        self.asked.append(state)
        return "library"


def test_a_runtime_cache_that_is_missing_damaged_or_not_whole_is_not_handed_to_llvm(tmp_path):
    import hashlib
    import pickle

    state = pickle.dumps(("nrt", "object", (b"\x7fELF", b"BC")))
    whole = pickle.dumps((hashlib.sha256(state).hexdigest(), state))
    files = {"missing": None, "garbage": b"not a pickle", "truncated": whole[:-9],
             "tampered": pickle.dumps((hashlib.sha256(state).hexdigest(), state.replace(b"ELF", b"ELG"))),
             "not_bytes": pickle.dumps(("0" * 64, 42)), "not_a_pair": pickle.dumps(state)}
    for name, content in files.items():
        path = tmp_path / f"{name}.nbo"
        if content is not None:
            path.write_bytes(content)
        codegen = _Codegen()
        assert jit._load_runtime(path, codegen) is None and not codegen.asked, name
    (tmp_path / "whole.nbo").write_bytes(whole)
    codegen = _Codegen()
    assert jit._load_runtime(tmp_path / "whole.nbo", codegen) == "library"
    assert codegen.asked == [("nrt", "object", (b"\x7fELF", b"BC"))]


def test_a_runtime_that_cannot_be_cached_is_compiled_on_every_start_without_complaint(tmp_path):
    class Library:
        def serialize_using_object_code(self):
            return ("nrt", "object", (b"\x7fELF", b"BC"))

    jit._save_runtime(tmp_path / "cache" / "numba_runtime.nbo", Library())
    assert jit._load_runtime(tmp_path / "cache" / "numba_runtime.nbo", _Codegen()) == "library"
    not_a_directory = tmp_path / "file"
    not_a_directory.write_text("")
    jit._save_runtime(not_a_directory / "cache" / "numba_runtime.nbo", Library())       # no error
    assert not_a_directory.read_text() == "" and sorted(tmp_path.iterdir()) == [tmp_path / "cache", not_a_directory]
