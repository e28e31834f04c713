"""The reference (controller.reference, reference_parts, reference_eval, trajectories): the
rest-to-rest profile's limits and joins, derivative chains against finite differences, rest at the
ends, continuity (C^3) across retargets, queued poses, streams, holds and folds, the attitude
chain's algebra, and the paper's two trajectories. A Retargetable is sampled at non-decreasing
times, as its contract asks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st
from oracle import SETTINGS
from oracle.strategies import rotations, vectors

from controller.reference import Retargetable
from controller.reference_eval import H_FACTORS, H_SEGMENTS, REFERENCE, compose, compose_basis
from controller.reference_parts import (JERK_PEAK, STREAM_ACC_PEAK_P, STREAM_ACC_PEAK_V, ExpPoly, MotionLimits,
                                        RestToRestProfile, brake_limit, euler_chain, euler_derivatives, euler_xyz,
                                        orthonormalize, relative_rates, stream_rate)
from controller.rotations import euler_rpy_to_rot, rot_x, rot_y, rot_z, so3_exp, so3_log, vee
from controller.trajectories import (PAPER_SIM1_ANGLE_RAD, PAPER_SIM2_LIMITS, PAPER_SIM2_VERTICES, PoseTrajectory,
                                     paper_simulation_1, paper_simulation_2)

FIELDS = REFERENCE.names
RATES = ("v_W_mps", "a_W_mps2", "j_W_mps3", "omega_D_radps", "omega_dot_D_radps2", "omega_ddot_D_radps3")
LIMITS = MotionLimits(v_max_mps=1.0, a_max_mps2=1.0, w_max_radps=1.0, wdot_max_radps2=0.5)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return so3_exp(rng.normal(size=3) * 1.2)


def fd_errors(sample, t: float, h: float = 2e-6) -> dict[str, float]:
    """Central differences of each quantity against the next one in its chain (sampled at t - h,
    t, t + h in that order)."""
    sm, s0, sp = sample(t - h).copy(), sample(t).copy(), sample(t + h).copy()

    def d(field: str) -> np.ndarray:
        return (sp[field] - sm[field]) / (2.0 * h)

    return {
        "v": float(np.max(np.abs(d("p_W_m") - s0["v_W_mps"]))),
        "a": float(np.max(np.abs(d("v_W_mps") - s0["a_W_mps2"]))),
        "j": float(np.max(np.abs(d("a_W_mps2") - s0["j_W_mps3"]))),
        # omega_D = vee(R^T dR/dt)
        "w": float(np.max(np.abs(vee(s0["R_WD"].T @ d("R_WD")) - s0["omega_D_radps"]))),
        "wd": float(np.max(np.abs(d("omega_D_radps") - s0["omega_dot_D_radps2"]))),
        "wdd": float(np.max(np.abs(d("omega_dot_D_radps2") - s0["omega_ddot_D_radps3"]))),
    }


def assert_derivatives(sample, times, tol: float, h: float = 2e-6) -> None:
    for t in sorted(times):
        errors = fd_errors(sample, float(t), h)
        assert max(errors.values()) < tol, (t, errors)


def max_field_gap(a: np.void, b: np.void) -> float:
    return max(float(np.max(np.abs(a[f] - b[f]))) for f in FIELDS)


def assert_rest(s: np.void) -> None:
    for f in RATES:
        assert np.all(s[f] == 0.0), f


def assert_no_jump(before: np.void, ref: Retargetable, t: float, tol: float = 1e-9, h: float = 1e-9,
                   slope: float = 1e5) -> None:
    """`before` was sampled at t before a change at t: the value at t is unchanged and the new
    piece starts from it (nothing moves by more than slope*h = 1e-4 within h)."""
    assert max_field_gap(before, ref.sample(t)) < tol
    assert max_field_gap(before, ref.sample(t + h)) < slope * h


def assert_orthonormal(r: np.ndarray) -> None:
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


def new_reference(p=(0.0, 0.0, 1.0), r=None, limits=LIMITS, **kwargs) -> Retargetable:
    return Retargetable(np.array(p, dtype=float), np.eye(3) if r is None else r, limits, **kwargs)


def counts(ref: Retargetable) -> tuple[int, int]:
    """(position segments, attitude factors) in the reference's present program."""
    return int(ref.program[H_SEGMENTS]), int(ref.program[H_FACTORS])


# ------------------------------------------------------------------------------ the profile


@pytest.mark.parametrize("distance", [5.0, 0.3, 1.875, 1e-6])
def test_profile_limits_endpoints_and_rest(distance: float) -> None:
    prof = RestToRestProfile(distance, 1.0, 1.0)
    ts = np.linspace(-1.0, prof.duration_s + 1.0, 4001)
    values = np.array([prof.sample(t) for t in ts])
    assert np.max(np.abs(values[:, 1])) <= 1.0 + 1e-12
    assert np.max(np.abs(values[:, 2])) <= 1.0 + 1e-12
    assert np.all(np.diff(values[:, 0]) >= 0.0)
    assert prof.sample(0.0) == (0.0, 0.0, 0.0, 0.0)
    assert prof.sample(-3.0) == (0.0, 0.0, 0.0, 0.0)
    assert prof.sample(prof.duration_s) == (distance, 0.0, 0.0, 0.0)
    assert prof.sample(prof.duration_s + 3.0) == (distance, 0.0, 0.0, 0.0)
    # approaching the ends, every derivative goes to zero (C^3 at the joins)
    peaks = np.max(np.abs(values[:, 1:]), axis=0)
    eps = 1e-5 * prof.duration_s
    for t in (eps, prof.duration_s - eps):
        assert np.all(np.abs(prof.sample(t)[1:]) < 1e-3 * peaks)


def test_profile_long_distance_cruises_at_v_max_and_reaches_a_max() -> None:
    prof = RestToRestProfile(5.0, 1.0, 1.0)
    assert prof.v_peak == 1.0
    assert prof.t_accel_s == pytest.approx(1.875)
    assert prof.t_cruise_s == pytest.approx(5.0 - 1.875)
    assert prof.sample(prof.duration_s / 2)[1] == pytest.approx(1.0)
    assert prof.sample(prof.t_accel_s / 2)[2] == pytest.approx(1.0)            # peak acceleration
    assert prof.sample(prof.duration_s - prof.t_accel_s / 2)[2] == pytest.approx(-1.0)


def test_profile_short_distance_lowers_peak_speed() -> None:
    prof = RestToRestProfile(0.3, 1.0, 2.0)
    assert prof.v_peak == pytest.approx(math.sqrt(0.3 * 2.0 / 1.875))
    assert prof.t_cruise_s == 0.0
    assert prof.sample(prof.duration_s / 2)[1] == pytest.approx(prof.v_peak)
    assert prof.sample(prof.t_accel_s / 2)[2] == pytest.approx(2.0)


@SETTINGS
@given(st.floats(1e-3, 10.0), st.floats(0.1, 3.0), st.floats(0.1, 3.0))
def test_profile_derivatives_and_phase_joins(distance, v_max, a_max) -> None:
    prof = RestToRestProfile(distance, v_max, a_max)
    peaks = np.max(np.abs([prof.sample(t) for t in np.linspace(0.0, prof.duration_s, 1001)]), axis=0)
    h = 1e-7 * prof.duration_s
    for t in np.linspace(0.013, 0.987, 23) * prof.duration_s:      # t = T/2 is a join
        s0, sp, sm = prof.sample(t), prof.sample(t + h), prof.sample(t - h)
        for k in range(3):
            assert abs((sp[k] - sm[k]) / (2 * h) - s0[k + 1]) <= 1e-5 * peaks[k + 1]
    for t_join in (prof.t_accel_s, prof.t_accel_s + prof.t_cruise_s):
        left, right = prof.sample(t_join * (1 - 1e-12)), prof.sample(t_join * (1 + 1e-12))
        assert np.max(np.abs(np.subtract(left, right)[:3])) < 1e-9 * (1.0 + distance)


def test_profile_stretched_keeps_shape_and_limits() -> None:
    prof = RestToRestProfile(2.0, 1.0, 1.0)
    k = 1.7
    slow = prof.stretched(k * prof.duration_s)
    assert slow.duration_s == pytest.approx(k * prof.duration_s)
    assert slow.distance == prof.distance
    for t in np.linspace(0.0, prof.duration_s, 23):
        s, v, a, j = prof.sample(t)
        assert slow.sample(k * t) == pytest.approx((s, v / k, a / k**2, j / k**3), abs=1e-12)
    values = np.array([slow.sample(t) for t in np.linspace(0.0, slow.duration_s, 5001)])
    assert np.max(np.abs(values[:, 1])) <= 1.0 / k + 1e-12
    assert np.max(np.abs(values[:, 2])) <= 1.0 / k**2 + 1e-12
    assert prof.stretched(prof.duration_s).sample(0.7) == prof.sample(0.7)
    with pytest.raises(ValueError):
        prof.stretched(0.9 * prof.duration_s)


def test_profile_zero_distance_and_bad_arguments() -> None:
    prof = RestToRestProfile(0.0, 1.0, 1.0)
    assert prof.duration_s == 0.0
    assert prof.sample(0.5) == (0.0, 0.0, 0.0, 0.0)
    padded = prof.stretched(2.0)
    assert padded.duration_s == 2.0
    assert padded.sample(1.0) == (0.0, 0.0, 0.0, 0.0)
    for args in ((-1.0, 1.0, 1.0), (1.0, 0.0, 1.0), (1.0, 1.0, -2.0), (math.inf, 1.0, 1.0)):
        with pytest.raises(ValueError):
            RestToRestProfile(*args)
    for args in ((1.0, 0.0, 1.0, 1.0), (1.0, 1.0, math.nan, 1.0), (1.0, 1.0, 1.0, math.inf)):
        with pytest.raises(ValueError):
            MotionLimits(*args)


# --------------------------------------------------------------- the parts of attitude chains


@SETTINGS
@given(rotations(), vectors(3, -2.0, 2.0), vectors(3, -2.0, 2.0), vectors(3, -2.0, 2.0), st.integers(0, 2),
       st.floats(-4.0, 4.0), vectors(3, -2.0, 2.0))
def test_compose_basis_is_compose_about_a_basis_axis(R_WA, omega_A, omega_dot_A, omega_ddot_A, axis, phi_rad, d):
    """Appending B = exp([e_axis]^ phi) to a chain R_WA with rates omega_A, ' and '' (in A), phi's
    derivatives d: the general and the basis-axis forms agree, and the attitude is R_WA B."""
    rates = (omega_A, omega_dot_A, omega_ddot_A)
    r_general, rates_general = R_WA.ravel().copy(), [v.copy() for v in rates]
    r_basis, rates_basis = R_WA.ravel().copy(), [v.copy() for v in rates]
    u = np.eye(3)[axis]
    compose(r_general, *rates_general, *u, phi_rad, *d)
    compose_basis(r_basis, *rates_basis, axis, phi_rad, *d)
    np.testing.assert_allclose(r_basis, r_general, rtol=0.0, atol=1e-14)
    np.testing.assert_allclose(r_general.reshape(3, 3), R_WA @ so3_exp(u * phi_rad), rtol=0.0, atol=1e-14)
    for got, expected in zip(rates_basis, rates_general):
        np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-12)


@SETTINGS
@given(vectors(3, -1.0, 1.0).filter(lambda u: np.linalg.norm(u) > 0.1), st.floats(-3.0, 3.0), vectors(3, -2.0, 2.0),
       vectors(9, -2.0, 2.0))
def test_relative_rates_inverts_the_composition(u, phi, d, wa_flat):
    """relative_rates recovers B's rates from those of R_a and of R_a @ B (used to start streams)."""
    u = u / np.linalg.norm(u)
    wa = wa_flat.reshape(3, 3)
    r, o0, o1, o2 = np.eye(3).ravel(), wa[:, 0].copy(), wa[:, 1].copy(), wa[:, 2].copy()
    compose(r, o0, o1, o2, *u, phi, *d)
    got = relative_rates(np.column_stack((o0, o1, o2)), wa, so3_exp(u * phi))
    np.testing.assert_allclose(got, np.outer(u, d), rtol=0.0, atol=1e-12)


@SETTINGS
@given(st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.0, 3.0), vectors(9, -2.0, 2.0))
def test_euler_helpers_invert_each_other(a, b, c, rates_flat):
    """euler_chain builds R_X(a) R_Y(b) R_Z(c), euler_xyz recovers the angles, and the angle
    derivatives of euler_derivatives give back the rates they were asked for."""
    zero = np.zeros(3)
    r = euler_chain((a, b, c), zero, zero, zero)[0].reshape(3, 3)
    np.testing.assert_allclose(r, rot_x(a) @ rot_y(b) @ rot_z(c), rtol=0.0, atol=1e-14)
    np.testing.assert_allclose(euler_xyz(r), (a, b, c), rtol=0.0, atol=1e-9)
    w = rates_flat.reshape(3, 3)
    _, *rates = euler_chain((a, b, c), *euler_derivatives((a, b, c), w))
    np.testing.assert_allclose(np.column_stack(rates), w, rtol=0.0, atol=1e-9)


@SETTINGS
@given(st.floats(0.5, 20.0), vectors(4, -2.0, 2.0), vectors(3, -2.0, 2.0))
def test_exp_poly_starts_from_its_state_and_tracks_its_target(lam, x, p):
    fn = ExpPoly(1.0, lam, x, p)
    np.testing.assert_allclose(fn.sample(1.0), x, rtol=0.0, atol=1e-14 * (1.0 + lam) ** 3)
    before, now, after = (fn.sample(1.3 + k * 1e-6) for k in (-1, 0, 1))
    for k in range(3):
        assert abs((after[k] - before[k]) / 2e-6 - now[k + 1]) <= 1e-6 * (1.0 + lam ** 3)
    late = 1.0 + 60.0 / lam
    tau = late - 1.0
    target = (p[0] + p[1] * tau + p[2] * tau ** 2, p[1] + 2 * p[2] * tau, 2 * p[2], 0.0)
    np.testing.assert_allclose(fn.sample(late), target, rtol=1e-9, atol=1e-9)
    if not (p[1] or p[2]):      # a constant target: the transient ends, once decayed below 1e-12
        assert fn.end_s < math.inf
        np.testing.assert_allclose(fn.sample(fn.end_s - 1e-9), (p[0], 0.0, 0.0, 0.0), rtol=0.0, atol=2e-12)


@SETTINGS
@given(st.floats(0.5, 20.0), vectors(4, -2.0, 2.0))
def test_braking_to_the_brake_limit_stops_there(lam, x):
    stop = brake_limit(*x, lam)
    fn = ExpPoly(0.0, lam, x, (stop, 0.0, 0.0))
    assert fn.dc[0][3] == pytest.approx(0.0, abs=1e-12 * (1.0 + lam ** 3))   # f is quadratic: no overshoot term
    np.testing.assert_allclose(fn.sample(fn.end_s - 1e-9), (stop, 0.0, 0.0, 0.0), rtol=0.0, atol=2e-12)


def test_orthonormalize_is_the_polar_factor_on_both_of_its_paths() -> None:
    """Near a rotation one Newton step, far from one the SVD: either way the nearest rotation,
    U V^T of the SVD; a reflection is refused on both."""
    rng = np.random.default_rng(3)
    for noise in (0.0, 1e-12, 1e-9, 1e-3, 0.2):          # the first three: the Newton step
        for _ in range(50):
            x = so3_exp(rng.normal(size=3) * 2.0) + rng.normal(size=(3, 3)) * noise
            u, _, vt = np.linalg.svd(x)
            got = orthonormalize(x)
            assert np.allclose(got, u @ vt, rtol=0.0, atol=1e-14)
            assert_orthonormal(got)
    for reflection in (np.diag([1.0, 1.0, -1.0]), -2.0 * np.eye(3)):
        with pytest.raises(ValueError, match="det < 0"):
            orthonormalize(reflection)


# ------------------------------------------------------------------ single moves and queued poses


def test_moves_reach_their_ends_within_limits_on_a_line_and_about_a_fixed_axis() -> None:
    rng = np.random.default_rng(1)
    r0, r1 = random_rotation(rng), random_rotation(rng)
    p0, p1 = np.array([1.0, 2.0, 3.0]), np.array([-1.0, 0.5, 2.0])
    ref = new_reference(p0, r0, MotionLimits(0.8, 0.6, 0.7, 0.3))
    start = ref.sample(1.0)
    assert np.array_equal(start["p_W_m"], p0) and np.allclose(start["R_WD"], r0, atol=1e-15)
    ref.retarget_position(2.0, p1)
    ref.retarget_orientation(2.0, r1)
    axis_D = so3_log(r0.T @ r1) / np.linalg.norm(so3_log(r0.T @ r1))
    t_end = 2.0 + max(RestToRestProfile(float(np.linalg.norm(p1 - p0)), 0.8, 0.6).duration_s,
                      RestToRestProfile(float(np.linalg.norm(so3_log(r0.T @ r1))), 0.7, 0.3).duration_s)
    for t in np.linspace(2.0, t_end, 301):
        s = ref.sample(t)
        assert np.linalg.norm(s["v_W_mps"]) <= 0.8 + 1e-12 and np.linalg.norm(s["a_W_mps2"]) <= 0.6 + 1e-12
        assert np.linalg.norm(np.cross(s["p_W_m"] - p0, p1 - p0)) < 1e-12          # on the line
        assert np.linalg.norm(s["omega_D_radps"]) <= 0.7 + 1e-12
        assert np.linalg.norm(s["omega_dot_D_radps2"]) <= 0.3 + 1e-12
        assert np.allclose(np.cross(s["omega_D_radps"], axis_D), 0.0, atol=1e-12)  # about a fixed body axis
        assert_orthonormal(s["R_WD"])
    end = ref.sample(t_end + 1.0)
    assert np.array_equal(end["p_W_m"], p1) and np.allclose(end["R_WD"], r1, atol=1e-12)
    assert_rest(end)


def test_queue_pose_synchronises_and_stretches_the_faster_motion() -> None:
    rng = np.random.default_rng(2)
    r0, r1 = random_rotation(rng), random_rotation(rng)
    p0, p1 = np.zeros(3), np.array([0.2, 0.0, 0.1])
    ref = new_reference(p0, r0)
    arrival = ref.queue_pose(1.0, p1, r1)
    turn = RestToRestProfile(float(np.linalg.norm(so3_log(r0.T @ r1))), LIMITS.w_max_radps, LIMITS.wdot_max_radps2)
    line = RestToRestProfile(float(np.linalg.norm(p1)), LIMITS.v_max_mps, LIMITS.a_max_mps2)
    assert line.duration_s < 0.5 * turn.duration_s
    assert arrival == pytest.approx(1.0 + turn.duration_s)                 # the slow one sets it
    assert_rest(ref.sample(1.0))
    # random times: exactly on a phase join (S''' jumps there) a central difference is only O(h)
    assert_derivatives(ref.sample, rng.uniform(1.0, 1.0 + line.duration_s, 8), tol=1e-7)
    s = ref.sample(1.0 + line.duration_s)           # the fast one is stretched: still under way
    assert np.linalg.norm(s["v_W_mps"]) > 0.0 and np.linalg.norm(s["omega_D_radps"]) > 0.0
    assert not np.allclose(s["p_W_m"], p1, atol=1e-3)
    assert_derivatives(ref.sample, rng.uniform(1.0 + line.duration_s, arrival, 8), tol=1e-7)
    assert not ref.is_settled(arrival - 1e-3)
    end = ref.sample(arrival)
    assert np.array_equal(end["p_W_m"], p1) and np.allclose(end["R_WD"], r1, atol=1e-12)
    assert_rest(end)
    assert ref.is_settled(arrival)


def test_a_pose_queued_later_waits_at_rest_then_moves() -> None:
    ref = new_reference()
    first = ref.queue_pose(0.0, np.array([1.0, 0.0, 1.0]), rot_z(0.3))
    second = ref.queue_pose(first + 2.0, np.array([1.0, 1.0, 1.0]), rot_z(0.3) @ rot_x(0.4))
    assert second == pytest.approx(first + 2.0 + RestToRestProfile(1.0, 1.0, 1.0).duration_s)
    assert ref.target_position.tolist() == [1.0, 1.0, 1.0]
    for t in (first, first + 1.0, first + 2.0):
        s = ref.sample(t)
        assert np.allclose(s["p_W_m"], [1.0, 0.0, 1.0], atol=1e-12) and np.allclose(s["R_WD"], rot_z(0.3), atol=1e-12)
        assert_rest(s)
    assert ref.sample(first + 2.1)["v_W_mps"][1] > 0.0
    end = ref.sample(second)
    assert np.array_equal(end["p_W_m"], [1.0, 1.0, 1.0])
    assert np.allclose(end["R_WD"], rot_z(0.3) @ rot_x(0.4), atol=1e-12)
    assert_rest(end)


def test_retarget_pose_arrives_together_and_says_when() -> None:
    ref = new_reference()
    arrival = ref.retarget_pose(1.0, np.array([0.3, 0.0, 1.0]), rot_z(1.5))
    prof = RestToRestProfile(1.5, 1.0, 0.5)
    assert arrival == pytest.approx(1.0 + prof.duration_s)
    mid = ref.sample(1.0 + 0.9 * prof.duration_s)
    assert np.linalg.norm(mid["v_W_mps"]) > 0.0 and np.linalg.norm(mid["omega_D_radps"]) > 0.0
    assert not ref.is_settled(arrival - 1e-3) and ref.is_settled(arrival)


@pytest.mark.parametrize("short_of_pi_rad", [1e-2, 2e-6])
def test_a_turn_of_nearly_half_a_revolution_ends_on_its_target_without_a_jump(short_of_pi_rad) -> None:
    """At the end of a turn the finished factor folds into the base, which is then set to the target:
    the geodesic must end there. It ends where exp(log(R_target)) does (test_rotations:
    test_log_is_accurate_near_pi)."""
    axis = np.array([0.3, -0.5, 0.8]) / math.sqrt(0.98)
    target = so3_exp(axis * (math.pi - short_of_pi_rad))
    ref = new_reference()
    ref.retarget_orientation(0.0, target)
    t_end = ref.next_fold_s
    before = ref.sample(t_end - 1e-9).copy()
    after = ref.sample(t_end)
    assert counts(ref)[1] == 0
    assert np.allclose(after["R_WD"], target, rtol=0.0, atol=1e-12)
    assert np.max(np.abs(after["R_WD"] - before["R_WD"])) < 1e-10
    assert max_field_gap(before, after) < 1e-8           # the rates were nearly at rest already


# ---------------------------------------------------------------------------- trajectories


def test_paper_simulation_1_rotates_about_x_within_limits() -> None:
    traj = paper_simulation_1()
    ref, arrivals = traj.reference()
    turn = RestToRestProfile(PAPER_SIM1_ANGLE_RAD, 1.0, 0.5)
    assert arrivals[0] == 0.0 and arrivals[1] == pytest.approx(1.0 + turn.duration_s)
    assert traj.duration_s == pytest.approx(arrivals[1] + 3.0)
    s_start = ref.sample(0.0)
    assert_rest(s_start)
    assert np.array_equal(s_start["R_WD"], np.eye(3))
    assert_rest(ref.sample(0.999))
    for t in np.arange(0.0, traj.duration_s, 2e-3):
        s = ref.sample(t)
        assert not np.any(s["p_W_m"]) and not np.any(s["v_W_mps"])
        theta = math.atan2(s["R_WD"][2, 1], s["R_WD"][1, 1])
        theta = theta if theta >= -0.5 else theta + 2 * math.pi
        assert np.allclose(s["R_WD"], rot_x(theta), atol=1e-12)
        assert abs(s["omega_D_radps"][0]) <= 1.0 + 1e-12 and abs(s["omega_dot_D_radps2"][0]) <= 0.5 + 1e-12
        assert not np.any(s["omega_D_radps"][1:])
    s_end = ref.sample(traj.duration_s)
    assert_rest(s_end)
    assert np.allclose(s_end["R_WD"], rot_x(PAPER_SIM1_ANGLE_RAD), atol=1e-12)


def test_paper_simulation_2_reaches_each_vertex_at_rest_within_limits() -> None:
    traj = paper_simulation_2()
    ref, arrivals = traj.reference()
    assert len(arrivals) == len(PAPER_SIM2_VERTICES) == 5
    for t, (p, eta) in zip(arrivals, PAPER_SIM2_VERTICES):
        s = ref.sample(t)
        assert np.allclose(s["p_W_m"], p, atol=1e-12)
        assert np.allclose(s["R_WD"], euler_rpy_to_rot(*eta), atol=1e-12)
        assert_rest(s)
        if t == arrivals[1]:    # the convention R = R_Z(yaw) R_Y(pitch) R_X(roll), checked by hand
            assert np.allclose(s["R_WD"], rot_y(-math.pi / 2), atol=1e-12)
        if t == arrivals[2]:
            assert np.allclose(s["R_WD"], rot_z(-math.pi / 4) @ rot_x(-math.pi / 4), atol=1e-12)
    assert arrivals[-1] == pytest.approx(traj.duration_s - 3.0)
    lim = PAPER_SIM2_LIMITS
    ref, _ = traj.reference()
    for t in np.arange(0.0, traj.duration_s, 5e-3):
        s = ref.sample(t)
        assert np.linalg.norm(s["v_W_mps"]) <= lim.v_max_mps + 1e-12
        assert np.linalg.norm(s["a_W_mps2"]) <= lim.a_max_mps2 + 1e-12
        assert np.linalg.norm(s["omega_D_radps"]) <= lim.w_max_radps + 1e-12
        assert np.linalg.norm(s["omega_dot_D_radps2"]) <= lim.wdot_max_radps2 + 1e-12
    ref, _ = traj.reference()
    assert_derivatives(ref.sample, np.random.default_rng(3).uniform(0.0, traj.duration_s, 40), tol=1e-6)


def test_trajectory_dwell_hover_and_joins_between_moves() -> None:
    traj = paper_simulation_2(hover_start_s=2.0, hover_end_s=1.0, dwell_s=1.5)
    ref, arrivals = traj.reference()
    assert ref.sample(-5.0)["p_W_m"].tolist() == [0.0, 0.0, 0.0]
    starts = [2.0] + [t + 1.5 for t in arrivals[1:-1]]
    assert_rest(ref.sample(1.999))
    for k, start in enumerate(starts):
        if k:
            assert_rest(ref.sample(arrivals[k] + 0.7))
            assert_rest(ref.sample(start))
        before, after = ref.sample(start - 1e-9).copy(), ref.sample(start + 1e-9)
        assert max_field_gap(before, after) < 1e-8
        moving = ref.sample(start + 0.2)
        assert np.any(moving["v_W_mps"]) or np.any(moving["omega_D_radps"])
        assert arrivals[k + 1] > start + 0.2
    assert traj.duration_s == pytest.approx(arrivals[-1] + 1.0)
    single = PoseTrajectory(((1.0, 1.0, 1.0),), (np.eye(3),), LIMITS, hover_end_s=2.0)
    assert single.duration_s == 2.0 and np.array_equal(single.reference()[0].sample(1.0)["p_W_m"], np.ones(3))
    lifted = traj.lifted(1.5)
    assert lifted.duration_s == pytest.approx(traj.duration_s)
    assert [p[2] - 1.5 for p in lifted.positions_W_m] == [p[2] for p in traj.positions_W_m]
    with pytest.raises(ValueError):
        PoseTrajectory(((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), (np.eye(3),), LIMITS)
    with pytest.raises(ValueError):
        PoseTrajectory(((0.0, 0.0, 0.0),), (np.eye(3),), LIMITS, dwell_s=-1.0)


# ------------------------------------------------------------------------------ retargetable


def test_retargetable_at_rest_and_single_moves() -> None:
    ref = new_reference()
    assert ref.is_settled(0.0)
    assert np.array_equal(ref.sample(0.5)["p_W_m"], [0.0, 0.0, 1.0])
    revision = ref.revision
    ref.retarget_position(1.0, np.array([0.0, 0.0, 1.0]))        # same target: nothing starts
    assert ref.is_settled(1.0) and counts(ref) == (0, 0)
    ref.retarget_position(1.0, np.array([2.0, -1.0, 1.5]))
    assert ref.revision > revision and counts(ref) == (1, 0)
    prof = RestToRestProfile(float(np.linalg.norm([2.0, -1.0, 0.5])), 1.0, 1.0)
    assert not ref.is_settled(1.0 + prof.duration_s - 1e-3)
    for t in np.arange(1.0, 1.0 + prof.duration_s, 1e-2):
        s = ref.sample(t)
        assert np.linalg.norm(s["v_W_mps"]) <= 1.0 + 1e-12 and np.linalg.norm(s["a_W_mps2"]) <= 1.0 + 1e-12
    end = ref.sample(1.0 + prof.duration_s)
    assert np.array_equal(end["p_W_m"], [2.0, -1.0, 1.5]) and ref.is_settled(1.0 + prof.duration_s)
    assert_rest(end)
    ref.retarget_orientation(10.0, rot_z(2.0))
    for t in np.arange(10.0, 20.0, 1e-2):
        s = ref.sample(t)
        assert np.linalg.norm(s["omega_D_radps"]) <= 1.0 + 1e-12
        assert np.linalg.norm(s["omega_dot_D_radps2"]) <= 0.5 + 1e-12
    assert ref.is_settled(20.0)
    assert np.allclose(ref.sample(20.0)["R_WD"], rot_z(2.0), atol=1e-14)
    assert np.allclose(ref.target_orientation, rot_z(2.0), atol=1e-14)


def test_retargets_while_moving_are_continuous_and_differentiable() -> None:
    rng = np.random.default_rng(4)
    ref = new_reference()
    times = [0.0, 0.7, 1.1, 2.3, 2.9, 4.0]
    for k, t in enumerate(times):
        before = ref.sample(t).copy()
        if k % 2 == 0:
            ref.retarget_position(t, rng.uniform(-3.0, 3.0, 3))
            ref.retarget_orientation(t, random_rotation(rng))
        else:
            ref.retarget_orientation(t, random_rotation(rng))
        assert_no_jump(before, ref, t)
        # differentiable on the new piece, on both sides of the next retarget time
        assert_derivatives(ref.sample, [t + 0.05, t + 0.2, t + 0.31], tol=1e-6)
        assert_orthonormal(ref.sample(t + 0.32)["R_WD"])
    final_p, final_r = ref.target_position, ref.target_orientation
    t_end = 60.0
    assert ref.is_settled(t_end)
    s = ref.sample(t_end)
    assert np.array_equal(s["p_W_m"], final_p) and np.array_equal(s["R_WD"], final_r)
    assert_rest(s)


def test_attitude_composition_derivatives_through_a_long_chain() -> None:
    """Five overlapping geodesics: omega, omega', omega'' of the composed chain against R(t)."""
    rng = np.random.default_rng(5)
    ref = new_reference(limits=MotionLimits(1.0, 1.0, 2.0, 3.0))
    for t in (0.0, 0.2, 0.45, 0.6, 0.9):
        ref.retarget_orientation(t, random_rotation(rng))
    assert counts(ref) == (0, 5)
    assert_derivatives(ref.sample, rng.uniform(0.95, 1.6, 14), tol=1e-6)


def test_folding_of_finished_segments() -> None:
    ref = new_reference()
    ref.retarget_position(0.0, np.array([5.0, 0.0, 1.0]))           # long
    ref.retarget_position(0.5, np.array([5.0, 0.2, 1.0]))           # short, ends first
    ref.retarget_orientation(0.0, rot_x(1.5))
    ref.retarget_orientation(0.5, rot_x(1.5) @ rot_y(0.1))
    assert counts(ref) == (2, 2)
    t_fold = 0.5 + RestToRestProfile(0.2, 1.0, 1.0).duration_s
    assert ref.next_fold_s == pytest.approx(t_fold)
    before = ref.sample(t_fold - 1e-9).copy()
    after = ref.sample(t_fold + 1e-9)
    # the short position move folded into the base; the short turn waits for the first one (order matters)
    assert counts(ref) == (1, 2)
    assert max_field_gap(before, after) < 1e-7
    assert_derivatives(ref.sample, [t_fold + 0.01, t_fold + 0.5], tol=1e-6)
    end = ref.sample(30.0)
    assert counts(ref) == (0, 0) and ref.is_settled(30.0) and ref.next_fold_s == math.inf
    assert np.array_equal(end["p_W_m"], [5.0, 0.2, 1.0])


def test_after_overlapping_retargets_the_reference_rests_exactly_on_the_target() -> None:
    """The segments' displacements need not sum to the target in floating point (in order they give
    1 + 1.1 - 4.9 + 4.2 - 3.3 = -1.9000000000000008): the last fold puts the base on the target."""
    ref = new_reference(p=(1.0, 0.0, 0.0))
    for t, x in zip((0.0, 0.5, 1.0, 1.5), (2.1, -2.8, 1.4, -1.9)):
        ref.sample(t)
        ref.retarget_position(t, np.array([x, 0.0, 0.0]))
    assert ref.is_settled(40.0)
    assert ref.sample(40.0)["p_W_m"].tolist() == [-1.9, 0.0, 0.0]


def test_the_program_is_fixed_until_the_next_fold() -> None:
    ref = new_reference()
    ref.retarget_pose(0.0, np.array([1.0, 0.0, 1.0]), rot_z(0.5))
    program, revision = ref.program, ref.revision
    assert program[0] == ref.next_fold_s
    ref.sample(0.5 * ref.next_fold_s)
    assert ref.program is program and ref.revision == revision
    ref.sample(ref.next_fold_s)
    assert ref.program is not program and ref.revision > revision


def test_set_limits_applies_to_new_moves() -> None:
    ref = new_reference()
    ref.set_limits(v_max_mps=0.25)
    ref.retarget_position(0.0, np.array([0.0, 0.0, 5.0]))
    speeds = [np.linalg.norm(ref.sample(t)["v_W_mps"]) for t in np.arange(0.0, 25.0, 0.05)]
    assert max(speeds) == pytest.approx(0.25)
    assert ref.limits.a_max_mps2 == 1.0


def cruising_move(v0: float, a_max: float, distance: float) -> tuple[Retargetable, RestToRestProfile]:
    """A reference starting a move of `distance` along x at t = 0 under (v0, a_max), and its profile."""
    ref = new_reference(limits=MotionLimits(v0, a_max, 1.0, 1.0))
    ref.retarget_position(0.0, np.array([distance, 0.0, 1.0]))
    return ref, RestToRestProfile(distance, v0, a_max)


@SETTINGS
@given(st.floats(0.5, 8.0), st.floats(0.5, 8.0), st.floats(1.0, 6.0), st.floats(0.0, 1.0))
def test_change_speed_while_cruising_goes_smoothly_to_the_new_speed_and_stops_on_the_target(v0, v1, a_max, when):
    ref, profile = cruising_move(v0, a_max, 200.0)
    ramp_s = 1.875 * max(v0, v1) / a_max
    # The latest change with room left: half a ramp of v0 and two of v1 before the target.
    latest_s = 1.5 * profile.t_accel_s + profile.t_cruise_s - (0.5 + v1 / v0) * ramp_s - 1e-6
    t_change = profile.t_accel_s + when * (latest_s - profile.t_accel_s)
    before = ref.sample(t_change).copy()
    assert ref.change_speed(t_change, v1, a_max)
    assert_no_jump(before, ref, t_change)
    ts = t_change + np.linspace(0.0, ramp_s, 400)
    samples = [ref.sample(t).copy() for t in ts]
    speeds = np.array([s["v_W_mps"][0] for s in samples])
    steps = np.diff(speeds) * np.sign(v1 - v0)
    assert np.all(steps >= -1e-9), "the speed goes one way only: no dip, no overshoot"
    assert speeds[-1] == pytest.approx(v1, abs=1e-9)
    assert max(abs(s["a_W_mps2"][0]) for s in samples) <= a_max * (1.0 + 1e-9)
    assert_derivatives(ref.sample, [t_change + 0.3 * ramp_s, t_change + 0.7 * ramp_s], tol=1e-5)
    t_end = t_change + 300.0 / min(v0, v1)
    assert ref.is_settled(t_end)
    assert np.array_equal(ref.sample(t_end)["p_W_m"], [200.0, 0.0, 1.0])


@SETTINGS
@given(st.floats(0.5, 8.0), st.floats(0.5, 8.0), st.floats(1.0, 6.0), st.floats(0.0, 1.0))
def test_the_same_speed_again_in_the_middle_of_a_change_changes_nothing(v0, v1, a_max, when):
    """A DO_CHANGE_SPEED repeated while the first still takes effect (MAVSDK resends a command whose
    ACK is late): the move goes on as the first made it. Replanned, it braked and sped up at once,
    and the sum went back up (2.32 m/s rising while it slowed from 2.5 to 1)."""
    assume(not math.isclose(v0, v1, rel_tol=1e-3))
    once, profile = cruising_move(v0, a_max, 400.0)
    twice, _ = cruising_move(v0, a_max, 400.0)
    t_change = profile.t_accel_s + 0.01
    ramp_s = 1.875 * max(v0, v1) / a_max
    t_again = t_change + when * ramp_s
    assume(once.change_speed(t_change, v1, a_max))          # room left for it
    assert twice.change_speed(t_change, v1, a_max)
    assert twice.change_speed(t_again, v1, a_max)
    for t in t_again + np.linspace(0.0, ramp_s, 50):
        assert max_field_gap(twice.sample(t), once.sample(t).copy()) == 0.0


@SETTINGS
@given(st.floats(0.5, 6.0), st.one_of(st.floats(1.0001, 1.01), st.floats(1.01, 3.0)), st.floats(1.0, 6.0),
       st.floats(0.0, 1.0), st.floats(0.3, 3.0))
def test_change_speed_while_speeding_up_goes_on_to_the_faster_speed_and_a_later_change_still_is_smooth(
        v0, faster, a_max, when, v2):
    v1 = faster * v0
    ref, profile = cruising_move(v0, a_max, 400.0)
    t_change = when * profile.t_accel_s * (1.0 - 1e-9)
    before = ref.sample(t_change).copy()
    assert ref.change_speed(t_change, v1, a_max)
    assert_no_jump(before, ref, t_change)
    jerk_max = JERK_PEAK * v0 / profile.t_accel_s ** 2                     # the ramp's own
    ramp_s = max(1.875 * (v1 - v0) / a_max, math.sqrt(JERK_PEAK * (v1 - v0) / jerk_max))
    ramps_end_s = profile.t_accel_s + ramp_s
    ts = np.linspace(t_change, ramps_end_s, 400)
    samples = [ref.sample(t).copy() for t in ts]
    speeds = np.array([s["v_W_mps"][0] for s in samples])
    assert np.all(np.diff(speeds) >= -1e-9), "the speed only rises: no dip on the way to v1"
    assert speeds[-1] == pytest.approx(v1, abs=1e-9)
    assert max(abs(s["a_W_mps2"][0]) for s in samples) <= a_max * (1.0 + 1e-9)
    assert max(abs(s["j_W_mps3"][0]) for s in samples) <= jerk_max * (1.0 + 1e-6), "a small step is no jolt"
    assert_derivatives(ref.sample, [0.5 * (profile.t_accel_s + ramps_end_s)], tol=1e-5)
    snap_max = 60.0 * max(v0 / profile.t_accel_s ** 3, (v1 - v0) / ramp_s ** 3)   # where the ramps meet: the snap
    h = 1e-10
    assert max_field_gap(ref.sample(profile.t_accel_s - h), ref.sample(profile.t_accel_s + h)) < 2 * h * snap_max + 1e-9
    # Cruising at v1 on the two moves it made, a second change is smooth too.
    t_second = ramps_end_s + 1.0
    before = ref.sample(t_second).copy()
    assert ref.change_speed(t_second, v2, a_max)
    assert_no_jump(before, ref, t_second)
    ts = t_second + np.linspace(0.0, 1.875 * max(v1, v2) / a_max, 400)
    speeds = np.array([ref.sample(t)["v_W_mps"][0] for t in ts])
    assert np.all(np.diff(speeds) * np.sign(v2 - v1) >= -1e-9) and speeds[-1] == pytest.approx(v2, abs=1e-9)
    t_end = t_second + 500.0 / min(v0, v2)
    assert ref.is_settled(t_end)
    assert np.array_equal(ref.sample(t_end)["p_W_m"], [400.0, 0.0, 1.0])


def test_a_move_sped_up_is_slowing_to_rest_as_soon_as_its_speed_starts_to_fall() -> None:
    """After a speed-up the final slowing is two ramps down, one after the other: from the first,
    the speed only falls, and a speed change then leaves the move alone."""
    ref, _ = cruising_move(2.0, 1.0, 100.0)
    assert ref.change_speed(1.0, 4.0, 1.0)
    falling = False
    for t in np.arange(8.0, 40.0, 0.01):
        speed = ref.sample(t)["v_W_mps"][0]
        falling = falling or speed < 4.0 - 1e-9
        assert ref.is_slowing_to_rest(t) == falling, t
    assert falling


@SETTINGS
@given(st.lists(st.tuples(st.floats(0.0, 4.0), st.floats(-20.0, 20.0), st.floats(-20.0, 20.0),
                          st.sampled_from(("retarget", "brake", "speed"))), min_size=1, max_size=5),
       st.floats(0.0, 20.0))
@example([(0.0, 10.0, 0.0, "retarget"), (1.5, 0.0, 0.0, "brake")], 0.0)          # braking while speeding up
def test_slowing_to_rest_means_the_speed_only_falls_from_then_on(commands, after_s):
    """Whatever retargets, brakes and speed changes came before: once is_slowing_to_rest says so,
    the speed never rises again."""
    ref = new_reference(limits=MotionLimits(2.0, 1.0, 1.0, 1.0))
    t = 0.0
    for dt, x, y, kind in commands:
        t += dt
        if kind == "brake":
            ref.hold_position(t)
        elif kind == "speed":
            ref.change_speed(t, 1.0 + abs(x) / 10.0, 1.0)
        else:
            ref.retarget_position(t, np.array([x, y, 1.0]))
    t += after_s
    if ref.is_slowing_to_rest(t):
        speeds = [np.linalg.norm(ref.sample(u)["v_W_mps"]) for u in t + np.arange(0.0, 60.0, 0.02)]
        assert np.all(np.diff(speeds) <= 1e-9), max(np.diff(speeds))


def test_change_speed_leaves_what_it_cannot_plan_alone() -> None:
    a_max, v0 = 1.0, 2.0
    speeding_up = cruising_move(v0, a_max, 50.0)[0]                 # still speeding up at 1 s: not slower
    no_room = cruising_move(v0, a_max, 10.0)[0]                     # speeding up, no room to go faster
    short = cruising_move(v0, a_max, 12.0)[0]                       # cruising at 6 s, but too close to its end
    overlapping = cruising_move(v0, a_max, 50.0)[0]
    overlapping.retarget_position(5.0, np.array([50.0, 10.0, 1.0]))
    streaming = new_reference()
    streaming.stream_position(0.0, np.array([1.0, 0.0, 1.0]))
    for ref, t, v1 in ((speeding_up, 1.0, 1.0), (no_room, 1.0, 4.0), (short, 6.0, 4.0), (overlapping, 6.0, 4.0),
                       (streaming, 0.5, 4.0)):
        ref.fold(t)
        revision = ref.revision
        assert not ref.change_speed(t, v1, a_max)
        assert ref.revision == revision
    for ref, t in ((cruising_move(v0, a_max, 50.0)[0], 6.0), (cruising_move(v0, a_max, 50.0)[0], 1.0)):
        ref.fold(t)
        revision = ref.revision
        assert ref.change_speed(t, v0 * (1.0 + 1e-12), a_max) and ref.revision == revision   # at that speed already


def test_stream_position_is_continuous_and_follows_a_consistent_stream() -> None:
    ref = new_reference()
    ref.retarget_position(0.0, np.array([2.0, 0.0, 1.0]))
    p0, v, a = np.array([0.5, 0.5, 1.0]), np.array([0.4, -0.2, 0.1]), np.array([0.0, 0.05, -0.02])
    t0 = 1.0
    for k in range(100):                                  # 20 Hz, each sample on the extrapolation
        t = t0 + 0.05 * k
        tau = t - t0
        before = ref.sample(t).copy()
        ref.stream_position(t, p0 + v * tau + 0.5 * a * tau**2, v + a * tau, a)
        assert_no_jump(before, ref, t)
        assert ref.is_streaming_position and not ref.is_settled(t)
        if k in (0, 1, 2, 50):
            assert_derivatives(ref.sample, [t + 0.003, t + 0.02, t + 0.047], tol=1e-6)
    tau = t + 0.02 - t0
    s = ref.sample(t + 0.02)
    assert np.allclose(s["p_W_m"], p0 + v * tau + 0.5 * a * tau**2, atol=1e-9)
    assert np.allclose(s["v_W_mps"], v + a * tau, atol=1e-9)
    assert np.allclose(s["a_W_mps2"], a, atol=1e-9) and np.allclose(s["j_W_mps3"], 0.0, atol=1e-9)


def test_stream_position_nan_axis_follows_velocity() -> None:
    ref = new_reference(p=(1.0, 2.0, 3.0))
    ref.stream_position(0.0, np.array([np.nan, 2.0, 3.0]), np.array([0.5, np.nan, 0.0]))
    s = ref.sample(10.0)
    assert s["p_W_m"][0] == pytest.approx(1.0 + 0.5 * 10.0)       # the filter tracks a ramp without lag
    assert s["v_W_mps"][0] == pytest.approx(0.5) and s["v_W_mps"][1] == pytest.approx(0.0)
    assert ref.target_position[1:].tolist() == [2.0, 3.0]


@SETTINGS
@given(speed=st.floats(0.0, 30.0), distance=st.floats(0.0, 50.0), acc_max=st.floats(1.0, 15.0),
       which=st.sampled_from(["speed", "distance"]))
@example(speed=12.0, distance=0.0, acc_max=9.81, which="speed")        # a 12 m/s velocity step at PX4's tilt
def test_a_stream_given_a_bound_starts_within_it_from_a_velocity_or_a_position_step(speed, distance, acc_max, which):
    """stream_rate: the filter's response to a step of one kind keeps within acc_max, and within
    the bandwidth when the step is small."""
    ref = new_reference(p=(0.0, 0.0, 1.0))
    bandwidth = ref.stream_bandwidth_radps
    speed, distance = (speed, 0.0) if which == "speed" else (0.0, distance)
    lam = stream_rate(speed, distance, acc_max, bandwidth)
    if STREAM_ACC_PEAK_V * bandwidth * speed <= acc_max and STREAM_ACC_PEAK_P * bandwidth**2 * distance <= acc_max:
        assert lam == bandwidth                                     # a small step: the filter's own pace
    ref.stream_position(0.0, np.array([distance if distance else np.nan, 0.0, 1.0]), np.array([speed, 0.0, 0.0]),
                        acc_max_mps2=acc_max)
    times = np.linspace(0.0, 12.0 / lam, 6001)                       # past the peak, at 1.4/lam (velocity step)
    peak = max(np.linalg.norm(ref.sample(t)["a_W_mps2"]) for t in times)
    assert peak <= acc_max * (1.0 + 1e-3)


def test_hold_brakes_within_a_max_without_coming_back() -> None:
    ref = new_reference()
    v = np.array([2.0, 0.0, 0.0])
    ref.stream_position(0.0, np.array([0.0, 0.0, 1.0]), v)
    t_hold = 5.0
    before = ref.sample(t_hold).copy()
    assert np.allclose(before["v_W_mps"], v, atol=1e-12)
    stop = ref.hold_position(t_hold)
    assert_no_jump(before, ref, t_hold)
    assert not ref.is_streaming_position
    xs, accel = [], []
    for t in np.arange(t_hold, t_hold + 20.0, 2e-3):
        s = ref.sample(t)
        xs.append(s["p_W_m"][0])
        accel.append(np.linalg.norm(s["a_W_mps2"]))
    assert max(accel) <= LIMITS.a_max_mps2 * (1.0 + 1e-6)
    assert max(accel) > 0.99 * LIMITS.a_max_mps2
    assert np.all(np.diff(xs) >= -1e-12)                 # stops without coming back
    assert xs[-1] == pytest.approx(stop[0], abs=1e-9) and stop[0] > before["p_W_m"][0]
    assert ref.is_settled(t_hold + 60.0)
    assert np.array_equal(ref.sample(t_hold + 60.0)["p_W_m"], stop)


def test_retarget_during_a_stream_brakes_then_moves() -> None:
    ref = new_reference()
    ref.stream_position(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.8, 0.0]), np.array([0.0, 0.0, 0.3]))
    before = ref.sample(2.0).copy()
    ref.retarget_position(2.0, np.array([1.0, 1.0, 1.0]))
    assert_no_jump(before, ref, 2.0)
    assert not ref.is_streaming_position
    assert_derivatives(ref.sample, [2.05, 3.0, 5.0], tol=1e-6)
    assert np.array_equal(ref.target_position, [1.0, 1.0, 1.0])
    t_end = 80.0
    assert ref.is_settled(t_end) and np.array_equal(ref.sample(t_end)["p_W_m"], [1.0, 1.0, 1.0])


def test_stream_orientation_is_continuous_and_converges_to_the_streamed_rate() -> None:
    rng = np.random.default_rng(6)
    ref = new_reference()
    ref.retarget_orientation(0.0, random_rotation(rng))
    ref.retarget_orientation(0.4, random_rotation(rng))
    omega = np.array([0.3, -0.2, 0.5])
    r0 = random_rotation(rng)
    t0 = 1.0
    for k in range(60):
        t = t0 + 0.05 * k
        before = ref.sample(t).copy()
        # jitter the stream a little so each sample starts a new transient
        target = r0 @ so3_exp(omega * (t - t0)) @ so3_exp(rng.normal(size=3) * 1e-3)
        ref.stream_orientation(t, target, omega)
        assert_no_jump(before, ref, t)
        assert ref.is_streaming_orientation
        if k in (0, 1, 30):
            assert_derivatives(ref.sample, [t + 0.01, t + 0.03], tol=1e-5)
        assert_orthonormal(ref.sample(t + 0.04)["R_WD"])
    # no more samples: the reference converges to the last one's extrapolation
    t_late = t + 8.0
    s = ref.sample(t_late)
    assert np.allclose(s["R_WD"], target @ so3_exp(omega * (t_late - t)), atol=1e-9)
    assert np.allclose(s["omega_D_radps"], omega, atol=1e-9)
    assert np.allclose(s["omega_dot_D_radps2"], 0.0, atol=1e-9)


def test_stream_orientation_large_error_and_rate_only() -> None:
    ref = new_reference()
    before = ref.sample(0.0).copy()
    ref.stream_orientation(0.0, rot_y(2.5) @ rot_x(0.5), np.array([0.0, 0.0, 0.2]))  # |pitch| > 1 rad
    assert_no_jump(before, ref, 0.0)
    assert_derivatives(ref.sample, [0.05, 0.3, 0.9], tol=1e-6)
    before = ref.sample(1.0).copy()
    ref.stream_orientation(1.0, None, np.array([0.1, 0.0, 0.0]))        # rate only, from here
    assert_no_jump(before, ref, 1.0)
    assert_derivatives(ref.sample, [1.05, 1.5], tol=1e-6)
    assert np.allclose(ref.sample(12.0)["omega_D_radps"], [0.1, 0.0, 0.0], atol=1e-9)


def test_hold_and_retarget_orientation_after_a_stream() -> None:
    ref = new_reference()
    ref.stream_orientation(0.0, np.eye(3), np.array([0.0, 0.6, 0.0]))
    before = ref.sample(3.0).copy()
    hold = ref.hold_orientation(3.0)
    assert_no_jump(before, ref, 3.0)
    assert not ref.is_streaming_orientation
    assert_derivatives(ref.sample, [3.05, 4.0, 6.0], tol=1e-6)
    rates = [np.linalg.norm(ref.sample(t)["omega_dot_D_radps2"]) for t in np.arange(3.0, 15.0, 5e-3)]
    assert max(rates) <= LIMITS.wdot_max_radps2 * (1.0 + 1e-3)
    assert np.allclose(ref.sample(60.0)["R_WD"], hold, atol=1e-12) and ref.is_settled(60.0)
    ref.stream_orientation(61.0, np.eye(3), np.array([0.4, 0.0, 0.0]))
    before = ref.sample(62.0).copy()
    ref.retarget_orientation(62.0, rot_z(0.5))
    assert_no_jump(before, ref, 62.0)
    assert_derivatives(ref.sample, [62.05, 63.0], tol=1e-6)
    assert ref.is_settled(120.0) and np.allclose(ref.sample(120.0)["R_WD"], rot_z(0.5), atol=1e-12)


def test_holding_during_a_queued_move_brakes_from_it() -> None:
    traj = paper_simulation_2()
    ref, arrivals = traj.reference()
    t = arrivals[1] + 2.0                           # in the middle of the second move
    moving = ref.sample(t).copy()
    assert np.linalg.norm(moving["v_W_mps"]) > 0.1 and np.linalg.norm(moving["omega_D_radps"]) > 0.05
    p_stop, r_stop = ref.hold_position(t), ref.hold_orientation(t)
    assert_no_jump(moving, ref, t)
    assert_derivatives(ref.sample, [t + 0.05, t + 1.0], tol=1e-6)
    assert np.array_equal(ref.target_position, p_stop) and np.allclose(ref.target_orientation, r_stop, atol=1e-15)
    assert ref.is_settled(t + 200.0)
    s = ref.sample(t + 200.0)
    assert np.array_equal(s["p_W_m"], p_stop) and np.allclose(s["R_WD"], r_stop, atol=1e-12)
    # it went on in the direction it was moving, and stopped short of the vertex it was heading to
    assert np.dot(p_stop - moving["p_W_m"], moving["v_W_mps"]) > 0.0
    assert np.dot(so3_log(moving["R_WD"].T @ r_stop), moving["omega_D_radps"]) > 0.0
    assert not np.allclose(p_stop, PAPER_SIM2_VERTICES[2][0], atol=1e-3)
