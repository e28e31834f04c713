"""The control model (controller.model): eqs (7)-(8) and A, b of eqs (11)-(12) against golden
values, the numpy oracle (to 1e-12) and finite differences; the rank of A (Proposition 1 and
where it fails); the untilted hover."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from oracle import SETTINGS, assert_close
from oracle import model as oracle
from oracle.strategies import flight_w, rotations, tilts, vectors

from controller import model as cm
from controller.rotations import so3_exp
from controller.vehicle_model import hover_w, make_model

MODEL = make_model()
# A model far from the default, so that no constant is right by accident.
ODD_MODEL = make_model(mass_kg=1.7, k_f_Ns2=3.1e-5, k_m_Nms2=7.7e-7, arm_length_m=0.41, I_B_kgm2=(0.031, 0.022, 0.052),
                       I_P_kgm2=(4e-5, 4e-5, 9e-5), gravity_mps2=9.78)
models = st.sampled_from((MODEL, ODD_MODEL))


def test_eq8_golden_values_at_zero_tilt():
    kf, km, L = MODEL["k_f_Ns2"], MODEL["k_m_Nms2"], MODEL["arm_length_m"]
    np.testing.assert_allclose(cm.jbar(MODEL, np.zeros(4)),
                               [[0, 0, 0, 0], [0, 0, 0, 0], [kf, -kf, kf, -kf],
                                [0, -L * kf, 0, L * kf], [-L * kf, 0, L * kf, 0], [-km, -km, -km, -km]],
                               rtol=1e-15, atol=0.0)


def test_eq8_golden_values_at_quarter_tilts():
    # alpha_i = pi/2 (sin = 1, cos = 0 in eq (8)): the thrusts lie in the body's x-y plane, across
    # their arms; the drag torques turn horizontal and the thrusts' moments are pure yaw.
    kf, km, L = MODEL["k_f_Ns2"], MODEL["k_m_Nms2"], MODEL["arm_length_m"]
    jb = cm.jbar(MODEL, np.full(4, np.pi / 2))
    np.testing.assert_allclose(jb[:3], [[0, -kf, 0, kf], [-kf, 0, kf, 0], [0, 0, 0, 0]], rtol=0.0, atol=1e-20)
    np.testing.assert_allclose(jb[3:], [[0, -km, 0, km], [km, 0, -km, 0], [-L * kf, L * kf, -L * kf, L * kf]],
                               rtol=0.0, atol=1e-20)


@SETTINGS
@given(models, tilts(), flight_w(), rotations(), vectors(3, -3.0, 3.0))
def test_model_matches_the_oracle(model, alpha_rad, w, R_WB, omega_B_radps):
    assert_close(cm.jbar(model, alpha_rad), oracle.jbar(model, alpha_rad), floor=1e-300, what="Jbar")
    assert_close(cm.jbar_column_derivatives(model, alpha_rad), oracle.jbar_column_derivatives(model, alpha_rad),
                 floor=1e-300, what="d jbar / d alpha")
    assert_close(cm.body_wrench(model, alpha_rad, w), oracle.jbar(model, alpha_rad) @ w, floor=1e-300, what="Jbar w")
    a_W, omega_dot_B = cm.accelerations(model, R_WB, alpha_rad, w)
    expected_a_W, expected_omega_dot_B = oracle.accelerations(model, R_WB, alpha_rad, w)
    assert_close(a_W, expected_a_W, what="pddot")
    assert_close(omega_dot_B, expected_omega_dot_B, what="omega_dot")
    assert_close(cm.decoupling_matrix(model, R_WB, alpha_rad, w), oracle.decoupling_matrix(model, R_WB, alpha_rad, w),
                 floor=1e-300, what="A")
    assert_close(cm.drift(model, R_WB, alpha_rad, w, omega_B_radps),
                 oracle.drift(model, R_WB, alpha_rad, w, omega_B_radps), floor=1e-300, what="b")


@SETTINGS
@given(models, tilts(), vectors(4, -650.0, 650.0), vectors(3, -3.0, 3.0), vectors(3, -20.0, 20.0),
       vectors(4, -3.0, 3.0), vectors(4, -30.0, 30.0), vectors(4, -3000.0, 3000.0))
def test_neglected_torque_matches_the_oracle(model, alpha_rad, rotor_speed_radps, omega_B_radps, omega_dot_B_radps2,
                                             tilt_rate_radps, tilt_accel_radps2, rotor_accel_radps2):
    got = cm.neglected_torque(model, omega_B_radps, tuple(omega_dot_B_radps2), alpha_rad, tilt_rate_radps,
                              tilt_accel_radps2, rotor_speed_radps, rotor_accel_radps2)
    expected = oracle.neglected_torque(model, omega_B_radps, omega_dot_B_radps2, alpha_rad, tilt_rate_radps,
                                       tilt_accel_radps2, rotor_speed_radps, rotor_accel_radps2)
    assert_close(got, expected, floor=1e-3, what="neglected torque")


@SETTINGS
@given(models, vectors(4, -3.0, 3.0))
def test_column_derivatives_match_finite_differences(model, alpha_rad):
    h = 1e-6
    derivatives = cm.jbar_column_derivatives(model, alpha_rad)
    for i in range(4):
        d = np.zeros(4)
        d[i] = h
        fd = (cm.jbar(model, alpha_rad + d) - cm.jbar(model, alpha_rad - d)) / (2 * h)
        # entries are of order k_f (1e-5); a central difference at h = 1e-6 is good to about 1e-14 of that
        np.testing.assert_allclose(derivatives[:, i], fd[:, i], rtol=0.0, atol=1e-8 * model["k_f_Ns2"])
        # column i depends on alpha_i only
        others = [k for k in range(4) if k != i]
        np.testing.assert_array_equal(fd[:, others], 0.0)


@SETTINGS
@given(models, tilts(), flight_w(), vectors(4, -2.0, 2.0), vectors(4, -3e4, 3e4), vectors(3, -2.0, 2.0),
       vectors(3, -2.0, 2.0))
def test_decoupling_matrix_and_drift_match_the_time_derivative_of_eq9(model, alpha0_rad, w0, tilt_rate_radps, w_dot,
                                                                       omega_B_radps, phi0):
    R0_WB = so3_exp(phi0)

    def y(t):  # [pddot; omega_dot] of eq (9) along alpha0 + tilt_rate t, w0 + w_dot t, R0 exp(omega t)
        a_W, omega_dot = cm.accelerations(model, R0_WB @ so3_exp(omega_B_radps * t), alpha0_rad + tilt_rate_radps * t,
                                          w0 + w_dot * t)
        return np.concatenate([a_W, omega_dot])

    h = 1e-5
    fd = (y(h) - y(-h)) / (2 * h)
    A = cm.decoupling_matrix(model, R0_WB, alpha0_rad, w0)
    b = cm.drift(model, R0_WB, alpha0_rad, w0, omega_B_radps)
    np.testing.assert_allclose(A @ np.concatenate([w_dot, tilt_rate_radps]) + b, fd, rtol=1e-6, atol=1e-6)


@SETTINGS
@given(models, tilts(), flight_w(), rotations(), st.integers(0, 3))
def test_rank_six_while_every_rotor_spins_and_with_any_one_stopped(model, alpha_rad, w, R_WB, stopped):
    assert np.linalg.matrix_rank(cm.decoupling_matrix(model, R_WB, alpha_rad, w)) == 6
    # Appendix: three spinning rotors still give rank 6.
    w[stopped] = 0.0
    assert np.linalg.matrix_rank(cm.decoupling_matrix(model, R_WB, alpha_rad, w)) == 6


@SETTINGS
@given(models, tilts(), flight_w(), rotations(), st.sampled_from(((0, 2), (1, 3))), st.sampled_from((0.0, np.pi)),
       st.floats(0.1, 3.0))
def test_two_opposite_rotors_stopped_lose_rank_when_their_tilts_align(model, alpha_rad, w, R_WB, pair, offset_rad,
                                                                      apart_rad):
    # With w_i = w_j = 0 for opposite rotors only jbar_i and jbar_j act on the force across their arm
    # and the torque about the other arm; that 2 x 2 block has det -L k_f^2 sin(alpha_i - alpha_j).
    i, j = pair
    w[[i, j]] = 0.0
    alpha_rad[j] = alpha_rad[i] + offset_rad
    assert np.linalg.matrix_rank(cm.decoupling_matrix(model, R_WB, alpha_rad, w)) == 5
    alpha_rad[j] += apart_rad
    assert np.linalg.matrix_rank(cm.decoupling_matrix(model, R_WB, alpha_rad, w)) == 6


def test_without_spin_A_is_J_and_has_rank_at_most_four():
    rng = np.random.default_rng(4)
    for _ in range(20):
        alpha = rng.uniform(-np.pi, np.pi, 4)
        A0 = cm.decoupling_matrix(MODEL, so3_exp(rng.normal(size=3)), alpha, np.zeros(4))
        assert np.linalg.matrix_rank(A0) <= 4
        np.testing.assert_array_equal(A0[:, 4:], 0.0)


def test_hover_equilibrium_of_the_model():
    w = hover_w(MODEL)
    a_W, omega_dot = cm.accelerations(MODEL, np.eye(3), np.zeros(4), w)
    np.testing.assert_allclose(a_W, 0.0, atol=1e-12)
    np.testing.assert_allclose(omega_dot, 0.0, atol=1e-12)
    # the drag torques of the two spin directions cancel, and nothing else acts
    np.testing.assert_allclose(cm.body_wrench(MODEL, np.zeros(4), w), [0, 0, MODEL["mass_kg"] * 9.81, 0, 0, 0],
                               rtol=1e-15, atol=1e-15)
