"""The law (controller.law): eqs (15)-(17) and the inversion (13) with the null-space term (19),
against the numpy oracle (explicit pseudo-inverse) to 1e-12, and the properties it must have
for all states: it inverts eq (11) (A u + b = [pdddot_r; omegaddot_r]), its particular part is the
minimum-norm solution in the scaled inputs, the null-space term does not disturb the outputs, and
where A loses rank it says the demand is out of reach. (Inside the actuators' limits; at them,
tests/test_allocation.py.)"""

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from oracle import SETTINGS, assert_close, normwise_error
from oracle import law as oracle
from oracle.strategies import flight_w, rotations, tilts, vectors
from scipy.spatial.transform import Rotation

from controller import allocation, law
from controller.model import decoupling_matrix, drift
from controller.nullspace import null_space_step
from controller.reference_eval import REFERENCE
from controller.rotations import rot_x
from controller.vehicle_model import hover_w, make_model

MODEL = make_model()
ODD_MODEL = make_model(mass_kg=1.3, k_f_Ns2=2.5e-5, k_m_Nms2=4e-7, arm_length_m=0.35, I_B_kgm2=(0.03, 0.02, 0.05),
                       rotor_speed_rest_radps=380.0)
GAINS = law.make_gains()
UNLIMITED = law.make_limits()
ODD_GAINS = law.make_gains(k_p1=9.0, k_p2=20.0, k_p3=12.0, k_w1=6.0, k_w2=15.0, k_w3=20.0, k_h=1e4, k_h1=2.0,
                           k_h2=5.0)
DT_S = 1e-3
ESTIMATE_FIELDS = ("p_W_m", "v_W_mps", "R_WB", "omega_B_radps", "a_W_mps2", "omega_dot_B_radps2")


def record(dtype: np.dtype, fields: dict) -> np.void:
    out = np.zeros(1, dtype)[0]
    for name, value in fields.items():
        out[name] = value
    return out


def estimate_record(est: dict) -> np.void:
    q_xyzw = Rotation.from_matrix(est["R_WB"]).as_quat()
    return record(law.ESTIMATE, {**est, "q_WB": np.roll(q_xyzw, 1)})


@st.composite
def law_inputs(draw, models=(MODEL, ODD_MODEL), gains=(GAINS, ODD_GAINS)):
    """(model, gains, w, alpha_rad, est, ref): rotors between 0.55 and 1.6 times the hover speed,
    tilts within 2.5 rad, and a random estimate and reference (dicts of arrays)."""
    model, gain = draw(st.sampled_from(models)), draw(st.sampled_from(gains))
    w = draw(flight_w(190.0, 560.0))
    alpha_rad = draw(tilts(2.5))
    est = {name: draw(vectors(3, -2.0, 2.0)) for name in ESTIMATE_FIELDS if name != "R_WB"}
    est["R_WB"] = draw(rotations())
    ref = {name: draw(vectors(3, -2.0, 2.0)) for name in REFERENCE.names if name != "R_WD"}
    ref["R_WD"] = draw(rotations())
    return model, gain, w, alpha_rad, est, ref


def run(model, gains, w, alpha_rad, est, ref, measured=False, compensate=False):
    """A started CONTROL record after one compute (no tilt limits), and the allocation's status."""
    ctl = np.zeros(1, law.CONTROL)[0]
    law.start(ctl, w, alpha_rad)
    status = law.compute(model, gains, UNLIMITED, estimate_record(est), record(REFERENCE, ref), ctl,
                         law.make_work(), measured, compensate, DT_S)
    return ctl, status


@SETTINGS
@given(law_inputs(), st.booleans(), st.booleans(), st.booleans(), vectors(4, -3e5, 3e5), vectors(4, -2.0, 2.0),
       vectors(4, -2.0, 2.0))
def test_law_matches_the_oracle(inputs, measured, compensate, has_output, last_w_dot, last_tilt_rate_radps,
                                prev_tilt_rate_radps):
    model, gains, w, alpha_rad, est, ref = inputs
    ctl = np.zeros(1, law.CONTROL)[0]
    # garbage in the law's memory, which start() must clear (unequal: equal tilt accelerations cancel)
    for name in ("w_dot", "tilt_rate_radps", "prev_tilt_rate_radps"):
        ctl[name] = [7.0, -3.0, 5.0, 11.0]
    ctl["has_output"] = 1
    law.start(ctl, w, alpha_rad)
    if has_output:                       # as after an earlier compute
        ctl["w_dot"], ctl["tilt_rate_radps"] = last_w_dot, last_tilt_rate_radps
        ctl["prev_tilt_rate_radps"], ctl["has_output"] = prev_tilt_rate_radps, 1
    else:
        last_w_dot, last_tilt_rate_radps, prev_tilt_rate_radps = np.zeros(4), np.zeros(4), np.zeros(4)
    assert law.compute(model, gains, UNLIMITED, estimate_record(est), record(REFERENCE, ref), ctl,
                       law.make_work(), measured, compensate, DT_S) == allocation.EXACT

    torque = None
    if compensate:
        torque = oracle.feed_forward_torque(model, w, alpha_rad, est["R_WB"], est["omega_B_radps"], last_w_dot,
                                            last_tilt_rate_radps, prev_tilt_rate_radps, DT_S)
        assert_close(ctl["torque_ff_B_Nm"], torque, floor=1e-3, what="feedforward torque")
        np.testing.assert_array_equal(ctl["prev_tilt_rate_radps"], last_tilt_rate_radps)
    else:
        np.testing.assert_array_equal(ctl["torque_ff_B_Nm"], 0.0)
    expected = oracle.compute(model, gains, w, alpha_rad, est, ref, measured=measured, torque_ff_B_Nm=torque)
    for name in ("jerk_ref_W_mps3", "omega_ddot_ref_radps3", "e_p_W_m", "e_R_rad", "w_dot", "tilt_rate_radps"):
        assert_close(ctl[name], expected[name], what=name)
    assert_close(ctl["H"], expected["H"], what="H")
    np.testing.assert_array_equal(ctl["w"], w)              # compute does not integrate
    np.testing.assert_array_equal(ctl["alpha_rad"], alpha_rad)
    assert ctl["has_output"] == 1


@SETTINGS
@given(law_inputs(), st.booleans())
def test_the_law_inverts_eq11_with_the_minimum_norm_particular_part(inputs, measured):
    model, gains, w, alpha_rad, est, ref = inputs
    ctl, status = run(model, gains, w, alpha_rad, est, ref, measured=measured)
    assert status == allocation.EXACT
    u = np.concatenate([ctl["w_dot"], ctl["tilt_rate_radps"]])
    A = decoupling_matrix(model, est["R_WB"], alpha_rad, w)
    b = drift(model, est["R_WB"], alpha_rad, w, est["omega_B_radps"])
    r = np.concatenate([ctl["jerk_ref_W_mps3"], ctl["omega_ddot_ref_radps3"]])
    assert normwise_error(A @ u + b, r, floor=1e-3) < 1e-9, (A @ u + b, r)
    # S^-1 (u - z) lies in the row space of A_s = A S: it is the least-norm solution in scaled inputs.
    scale = oracle.input_scale(model)
    x = (u - null_space_step(w, model, gains)) / scale
    A_s = A * scale
    in_null_space = x - np.linalg.pinv(A_s) @ (A_s @ x)
    assert np.linalg.norm(in_null_space) <= 1e-9 * np.linalg.norm(x)


@SETTINGS
@given(law_inputs(gains=(GAINS,)))
def test_the_null_space_term_leaves_the_outputs_alone_and_lowers_H(inputs):
    model, gains, w, alpha_rad, est, ref = inputs
    with_z, _ = run(model, gains, w, alpha_rad, est, ref)
    without_z, _ = run(model, law.make_gains(k_h=0.0), w, alpha_rad, est, ref)
    du = np.concatenate([with_z["w_dot"] - without_z["w_dot"],
                         with_z["tilt_rate_radps"] - without_z["tilt_rate_radps"]])
    A = decoupling_matrix(model, est["R_WB"], alpha_rad, w)
    scale = oracle.input_scale(model)
    A_s = A * scale
    z = null_space_step(w, model, gains)
    # rounding: relative to the scaled size of what was computed
    size = max(np.linalg.norm(np.concatenate([with_z["w_dot"], with_z["tilt_rate_radps"]]) / scale),
               np.linalg.norm(z / scale))
    assert np.linalg.norm(A @ du) <= 1e-9 * np.linalg.norm(A_s) * size
    # du is z projected onto the null space of A_s (in scaled inputs): S P S^-1 z
    projected = scale * (z / scale - np.linalg.pinv(A_s) @ (A_s @ (z / scale)))
    assert np.linalg.norm((du - projected) / scale) <= 1e-9 * size
    # With z = -k_H [grad H; 0], grad H . du = -(w_rest^4 / k_H) |P S^-1 z|^2 <= 0: it descends H.
    grad_H = -z[:4] / gains["k_h"]
    assert grad_H @ du[:4] <= 1e-9 * np.linalg.norm(grad_H) * scale[0] * size


def solves_eq11(model, gains, w, alpha_rad, est, ref, locked=()) -> bool:
    """compute meets the demand and A u + b = [pdddot_r; omegaddot_r] to 1e-6."""
    ctl = np.zeros(1, law.CONTROL)[0]
    law.start(ctl, w, alpha_rad)
    ctl["rotor_locked"][list(locked)] = 1
    status = law.compute(model, gains, UNLIMITED, estimate_record(est), record(REFERENCE, ref), ctl,
                         law.make_work(), False, False, DT_S)
    u = np.concatenate([ctl["w_dot"], ctl["tilt_rate_radps"]])
    r = np.concatenate([ctl["jerk_ref_W_mps3"], ctl["omega_ddot_ref_radps3"]])
    A = decoupling_matrix(model, est["R_WB"], alpha_rad, w)
    b = drift(model, est["R_WB"], alpha_rad, w, est["omega_B_radps"])
    met = normwise_error(A @ u + b, r, floor=1e-3) < 1e-6
    assert met == (status != allocation.UNREACHABLE)
    return met


def out_of_range(model, w, alpha_rad, est, ref, locked=()) -> bool:
    """Whether the demand r - b of these inputs lies off the range of A's movable columns."""
    ctl, _ = run(model, GAINS, w, alpha_rad, est, ref)
    A = decoupling_matrix(model, est["R_WB"], alpha_rad, w)
    A[:, list(locked)] = 0.0
    rhs = np.concatenate([ctl["jerk_ref_W_mps3"], ctl["omega_ddot_ref_radps3"]]) - drift(
        model, est["R_WB"], alpha_rad, w, est["omega_B_radps"])
    x, *_ = np.linalg.lstsq(A, rhs, rcond=1e-12)
    return np.linalg.norm(A @ x - rhs) > 1e-6 * max(1e-3, np.linalg.norm(rhs))


@SETTINGS
@given(law_inputs(), st.sampled_from(((0, 2), (1, 3))))
def test_stopped_rotors_whose_thrust_axes_align_leave_the_demand_out_of_reach(inputs, pair):
    # Opposite rotors stopped with equal tilts: rank 5 (test_model).
    model, gains, w, alpha_rad, est, ref = inputs
    i, j = pair
    w[[i, j]] = 0.0
    alpha_rad[j] = alpha_rad[i]
    assume(out_of_range(model, w, alpha_rad, est, ref))
    assert not solves_eq11(model, gains, w, alpha_rad, est, ref)


@SETTINGS
@given(law_inputs(), st.sampled_from(((0, 2), (1, 3))))
def test_two_failed_rotors_leave_the_demand_out_of_reach(inputs, pair):
    # Locked at zero, as after a failure, their tilts do nothing either: four columns for six rows.
    model, gains, w, alpha_rad, est, ref = inputs
    w[list(pair)] = 0.0
    assume(out_of_range(model, w, alpha_rad, est, ref, locked=list(pair) + [4 + k for k in pair]))
    assert not solves_eq11(model, gains, w, alpha_rad, est, ref, locked=pair)


@pytest.mark.parametrize("alpha_1_rad", [0.3, 0.0])
def test_stopped_rotors_tilted_half_a_turn_apart_leave_the_demand_out_of_reach(alpha_1_rad):
    """alpha_3 = alpha_1 + pi aligns the thrust axes as well (rank 5). At alpha_1 = 0, sin(alpha_3) is
    the rounding of sin(pi), 1.2e-16: the row of N N^T for the force across the arm is that small
    but not zero, and a pivot test relative to its own diagonal entry would take it for full rank
    (and return w_dot ~ 6e20)."""
    w = np.array([0.0, -36100.0, 0.0, -36100.0])
    alpha_rad = np.array([alpha_1_rad, 0.0, alpha_1_rad + np.pi, 0.0])
    est = {name: np.zeros(3) for name in ESTIMATE_FIELDS}
    est["R_WB"] = np.eye(3)
    ref = {name: np.zeros(3) for name in REFERENCE.names}
    ref["p_W_m"], ref["R_WD"] = np.array([0.0, 0.1, 0.0]), np.eye(3)
    singular_values = np.linalg.svd(decoupling_matrix(MODEL, np.eye(3), alpha_rad, w) * oracle.input_scale(MODEL),
                                    compute_uv=False)
    assert singular_values[-1] < 1e-15 * singular_values[0]
    assert not solves_eq11(MODEL, GAINS, w, alpha_rad, est, ref)


@SETTINGS
@given(flight_w(121.0, 640.0), tilts(), vectors(4, -3e7, 3e7), vectors(4, -3.0, 3.0))
def test_integrate_steps_w_and_the_tilts(w, alpha_rad, w_dot, tilt_rate_radps):
    ctl = np.zeros(1, law.CONTROL)[0]
    law.start(ctl, w, alpha_rad)
    ctl["w_dot"], ctl["tilt_rate_radps"] = w_dot, tilt_rate_radps
    law.integrate(ctl, DT_S)
    expected_w, expected_alpha = oracle.integrate(w, alpha_rad, w_dot, tilt_rate_radps, DT_S)
    np.testing.assert_allclose(ctl["w"], expected_w, rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(ctl["alpha_rad"], expected_alpha, rtol=1e-15, atol=1e-15)


def smallest_singular_value_of_A_S(model, R_WB, alpha_rad, w) -> float:
    return np.linalg.svd(decoupling_matrix(model, R_WB, alpha_rad, w) * oracle.input_scale(model), compute_uv=False)[-1]


@SETTINGS
@given(st.sampled_from((MODEL, ODD_MODEL)), rotations(), tilts(), flight_w())
def test_sigma_min_scaled_is_the_smallest_singular_value_of_A_S(model, R_WB, alpha_rad, w):
    expected = smallest_singular_value_of_A_S(model, R_WB, alpha_rad, w)
    assert abs(law.sigma_min_scaled(model, R_WB, alpha_rad, w, law.make_work()) - expected) <= 1e-12 * expected


def test_sigma_min_scaled_at_vanishing_tilts():
    """Tilts of 1e-200 rad leave off-diagonal entries of A_s A_s^T near 1e-200 (an attitude 1e-200
    from I does the same): the Jacobi angle's theta = (s_qq - s_pp) / (2 s_pq) is then near 1e200
    and theta^2 overflows. Compiled, the inf gives the right rotation (none); as plain Python
    (NUMBA_DISABLE_JIT=1) numpy warns, which is an error here."""
    alpha_rad = np.full(4, 1e-200)
    expected = smallest_singular_value_of_A_S(MODEL, np.eye(3), alpha_rad, hover_w(MODEL))
    assert abs(law.sigma_min_scaled(MODEL, np.eye(3), alpha_rad, hover_w(MODEL), law.make_work())
               - expected) <= 1e-12 * expected


def test_golden_reference_errors_of_eqs_15_to_17():
    """At the untilted hover (the model's accelerations vanish) a 1 m position error and a 0.5 rad
    attitude error about x ask for K_p3 m/s^3 and K_w3 sin(0.5) rad/s^3."""
    est = {name: np.zeros(3) for name in ESTIMATE_FIELDS}
    est["R_WB"] = np.eye(3)
    ref = {name: np.zeros(3) for name in REFERENCE.names}
    ref["p_W_m"], ref["R_WD"] = np.array([1.0, 0.0, 0.0]), rot_x(0.5)
    ctl, status = run(MODEL, GAINS, hover_w(MODEL), np.zeros(4), est, ref)
    assert status == allocation.EXACT
    np.testing.assert_allclose(ctl["jerk_ref_W_mps3"], [15.62, 0.0, 0.0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctl["e_R_rad"], [np.sin(0.5), 0.0, 0.0], rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(ctl["omega_ddot_ref_radps3"], [15.62 * np.sin(0.5), 0.0, 0.0], rtol=1e-12, atol=1e-12)
    # a velocity and an acceleration error enter with K_p2 and K_p1
    est["v_W_mps"], est["a_W_mps2"] = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 2.0])
    ctl, _ = run(MODEL, GAINS, hover_w(MODEL), np.zeros(4), est, ref, measured=True)
    np.testing.assert_allclose(ctl["jerk_ref_W_mps3"], [15.62, -18.75, -15.0], rtol=1e-12, atol=1e-12)
