"""The control model (7)-(8), (11)-(12) against the plant and against finite differences."""

import numpy as np
import pytest

from controller import model as cm
from controller.rotations import so3_exp
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel
from firmware_sim.plant import Plant, PlantState, PropellerInputs

MODEL = VehicleModel()


def random_configuration(rng):
    alpha = rng.uniform(-np.pi, np.pi, 4)
    speeds = rng.uniform(130.0, 640.0, 4) * SPIN_DIRECTION
    return alpha, speeds * np.abs(speeds), speeds


def test_force_and_torque_of_eq8_match_the_plant():
    rng = np.random.default_rng(1)
    plant = Plant(MODEL, ground=False)
    inertia = MODEL.I_B_kgm2
    for _ in range(50):
        alpha, w, speeds = random_configuration(rng)
        inputs = PropellerInputs(rotor_speed_radps=speeds, tilt_rad=alpha)
        force_B, _ = plant.wrench(inputs)
        np.testing.assert_allclose(force_B, cm.force_matrix(MODEL, alpha) @ w, rtol=0, atol=1e-12)
        # With zero tilt and body rates the plant's angular acceleration is the model's
        # torque through the total inertia (body plus the propeller groups).
        _, _, _, omega_dot = plant.derivatives(plant.state, inputs)
        total = inertia + sum(r @ MODEL.I_P_kgm2 @ r.T for r in plant.propeller_rotations(alpha))
        np.testing.assert_allclose(total @ omega_dot, cm.torque_matrix(MODEL, alpha) @ w, rtol=0, atol=1e-12)


def test_eq8_golden_values_at_zero_tilt():
    kf, km, L = MODEL.k_f_Ns2, MODEL.k_m_Nms2, MODEL.arm_length_m
    np.testing.assert_allclose(cm.force_matrix(MODEL, np.zeros(4)), [[0, 0, 0, 0], [0, 0, 0, 0], [kf, -kf, kf, -kf]])
    np.testing.assert_allclose(cm.torque_matrix(MODEL, np.zeros(4)),
                               [[0, -L * kf, 0, L * kf], [-L * kf, 0, L * kf, 0], [-km, -km, -km, -km]])


def test_column_derivatives_match_finite_differences():
    rng = np.random.default_rng(2)
    for _ in range(20):
        alpha = rng.uniform(-3, 3, 4)
        h = 1e-6
        for i in range(4):
            d = np.zeros(4)
            d[i] = h
            fd = (cm.jbar(MODEL, alpha + d) - cm.jbar(MODEL, alpha - d))[:, i] / (2 * h)
            np.testing.assert_allclose(cm.jbar_column_derivatives(MODEL, alpha)[:, i], fd, atol=1e-12)


def test_decoupling_matrix_and_drift_match_the_time_derivative_of_eq9():
    rng = np.random.default_rng(3)
    for _ in range(20):
        alpha0, w0, _ = random_configuration(rng)
        alpha_rate, w_rate = rng.uniform(-2, 2, 4), rng.uniform(-3e4, 3e4, 4)
        omega_B = rng.uniform(-2, 2, 3)
        R0 = so3_exp(rng.uniform(-2, 2, 3))

        def y(t):  # [pddot; omega_dot] of eq (9) along the trajectory
            R = R0 @ so3_exp(omega_B * t)
            a_W, omega_dot = cm.accelerations(MODEL, R, alpha0 + alpha_rate * t, w0 + w_rate * t)
            return np.concatenate([a_W, omega_dot])

        h = 1e-5
        fd = (y(h) - y(-h)) / (2 * h)
        A = cm.decoupling_matrix(MODEL, R0, alpha0, w0)
        b = cm.drift(MODEL, R0, alpha0, w0, omega_B)
        np.testing.assert_allclose(A @ np.concatenate([w_rate, alpha_rate]) + b, fd, rtol=1e-6, atol=1e-6)


def test_rank_six_while_every_rotor_spins_and_the_drop_when_stopped():
    rng = np.random.default_rng(4)
    for _ in range(100):
        alpha, w, _ = random_configuration(rng)
        R = so3_exp(rng.uniform(-2, 2, 3))
        assert np.linalg.matrix_rank(cm.decoupling_matrix(MODEL, R, alpha, w)) == 6
        # Appendix: three spinning rotors still give rank 6 (w_4 = 0).
        w3 = w.copy()
        w3[3] = 0.0
        assert np.linalg.matrix_rank(cm.decoupling_matrix(MODEL, R, alpha, w3)) == 6
    # A(alpha, 0) = J(alpha): the tilt columns vanish and rank(A) <= 4.
    alpha, _, _ = random_configuration(rng)
    A0 = cm.decoupling_matrix(MODEL, np.eye(3), alpha, np.zeros(4))
    assert np.linalg.matrix_rank(A0) <= 4
    np.testing.assert_array_equal(A0[:, 4:], 0.0)


def test_hover_equilibrium():
    w = MODEL.hover_w()
    a_W, omega_dot = cm.accelerations(MODEL, np.eye(3), np.zeros(4), w)
    np.testing.assert_allclose(a_W, 0.0, atol=1e-12)
    np.testing.assert_allclose(omega_dot, 0.0, atol=1e-12)
    plant = Plant(MODEL, ground=False)
    inputs = PropellerInputs(rotor_speed_radps=SPIN_DIRECTION * MODEL.hover_rotor_speed_radps)
    for _ in range(1000):
        plant.step(inputs, 1e-3)
    np.testing.assert_allclose(plant.state.p_W_m, 0.0, atol=1e-9)
    np.testing.assert_allclose(plant.state.omega_B_radps, 0.0, atol=1e-9)


def _angular_momentum_W(plant: Plant, inputs: PropellerInputs) -> np.ndarray:
    from controller.rotations import quat_to_rot
    s = plant.state
    R = quat_to_rot(s.q_WB)
    L_B = MODEL.I_B_kgm2 @ s.omega_B_radps
    for i, r in enumerate(plant.propeller_rotations(inputs.tilt_rad)):
        omega_P = r.T @ s.omega_B_radps + np.array([inputs.tilt_rate_radps[i], 0.0, inputs.rotor_speed_radps[i]])
        L_B = L_B + r @ (MODEL.I_P_kgm2 @ omega_P)
    return R @ L_B


@pytest.mark.parametrize("spinning", [False, True])
def test_free_flight_conserves_angular_momentum_and_energy(spinning):
    # No thrust or drag (k_f = k_m = 0): a tumbling multi-body with fixed tilts; with
    # spinning rotors held at constant speed the total angular momentum is still conserved.
    model = VehicleModel(k_f_Ns2=0.0, k_m_Nms2=0.0)
    rng = np.random.default_rng(5)
    state = PlantState(v_W_mps=np.array([1.0, -2.0, 3.0]), omega_B_radps=np.array([1.5, -0.7, 2.0]))
    plant = Plant(model, state, ground=False)
    speeds = SPIN_DIRECTION * 300.0 if spinning else np.zeros(4)
    inputs = PropellerInputs(rotor_speed_radps=speeds, tilt_rad=rng.uniform(-1, 1, 4))
    L0 = _angular_momentum_W(plant, inputs)

    def energy():
        s = plant.state
        inertia = model.I_B_kgm2 + sum(r @ model.I_P_kgm2 @ r.T for r in plant.propeller_rotations(inputs.tilt_rad))
        return 0.5 * s.omega_B_radps @ inertia @ s.omega_B_radps + 0.5 * model.mass_kg * s.v_W_mps @ s.v_W_mps \
            + model.mass_kg * model.gravity_mps2 * s.p_W_m[2]

    E0 = energy()
    for _ in range(2000):
        plant.step(inputs, 1e-3)
    np.testing.assert_allclose(_angular_momentum_W(plant, inputs), L0, rtol=1e-8, atol=1e-10)
    if not spinning:
        assert abs(energy() - E0) < 1e-8 * abs(E0)
    assert abs(np.linalg.norm(plant.state.q_WB) - 1.0) < 1e-12
