"""Reference generation: derivative chains, limits, rest at the ends, continuity across retargets
and streams, folding, stretching, and the paper's two trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.rotations import euler_rpy_to_rot, rot_x, rot_y, rot_z, so3_exp, so3_log, vee
from controller.trajectory import (
    PAPER_SIM1_ANGLE_RAD,
    PAPER_SIM2_LIMITS,
    PAPER_SIM2_VERTICES,
    MotionLimits,
    Move,
    OrientationSegment,
    PositionSegment,
    ReferenceSample,
    RestToRestProfile,
    Retargetable,
    Trajectory,
    Waypoint,
    paper_simulation_1,
    paper_simulation_2,
)

FIELDS = ("p_W_m", "v_W_mps", "a_W_mps2", "j_W_mps3", "R_WD", "omega_D_radps", "omega_dot_D_radps2",
          "omega_ddot_D_radps3")
LIMITS = MotionLimits(v_max_mps=1.0, a_max_mps2=1.0, w_max_radps=1.0, wdot_max_radps2=0.5)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return so3_exp(rng.normal(size=3) * 1.2)


def fd_errors(sample, t: float, h: float = 2e-6) -> dict[str, float]:
    """Central differences of each quantity against the next one in its chain."""
    s0, sp, sm = sample(t), sample(t + h), sample(t - h)

    def d(field: str) -> np.ndarray:
        return (getattr(sp, field) - getattr(sm, field)) / (2.0 * h)

    return {
        "v": float(np.max(np.abs(d("p_W_m") - s0.v_W_mps))),
        "a": float(np.max(np.abs(d("v_W_mps") - s0.a_W_mps2))),
        "j": float(np.max(np.abs(d("a_W_mps2") - s0.j_W_mps3))),
        # omega_D = vee(R^T dR/dt)
        "w": float(np.max(np.abs(vee(s0.R_WD.T @ d("R_WD")) - s0.omega_D_radps))),
        "wd": float(np.max(np.abs(d("omega_D_radps") - s0.omega_dot_D_radps2))),
        "wdd": float(np.max(np.abs(d("omega_dot_D_radps2") - s0.omega_ddot_D_radps3))),
    }


def assert_derivatives(sample, times, tol: float, h: float = 2e-6) -> None:
    for t in times:
        errors = fd_errors(sample, float(t), h)
        assert max(errors.values()) < tol, (t, errors)


def max_field_gap(a: ReferenceSample, b: ReferenceSample) -> float:
    return max(float(np.max(np.abs(getattr(a, f) - getattr(b, f)))) for f in FIELDS)


def assert_rest(s: ReferenceSample) -> None:
    for f in FIELDS[1:4] + FIELDS[5:]:
        assert np.all(getattr(s, f) == 0.0), f


def assert_no_jump(before: ReferenceSample, ref: Retargetable, t: float, tol: float = 1e-9,
                   h: float = 1e-9, slope: float = 1e5) -> None:
    """`before` was sampled at t before a change at t: the value at t is unchanged and the new
    piece starts from it (nothing moves by more than slope*h = 1e-4 within h)."""
    assert max_field_gap(before, ref.sample(t)) < tol
    assert max_field_gap(before, ref.sample(t + h)) < slope * h


def assert_orthonormal(r: np.ndarray) -> None:
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


# ------------------------------------------------------------------------------ the profile


@pytest.mark.parametrize("distance", [5.0, 0.3, 1.875, 1e-6])
def test_profile_limits_endpoints_and_rest(distance: float) -> None:
    prof = RestToRestProfile(distance, 1.0, 1.0)
    ts = np.linspace(-1.0, prof.duration_s + 1.0, 20001)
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


def test_profile_derivatives_and_phase_joins() -> None:
    prof = RestToRestProfile(4.0, 1.2, 0.8)
    h = 1e-5
    for t in np.linspace(0.01, prof.duration_s - 0.01, 57):
        s0, sp, sm = prof.sample(t), prof.sample(t + h), prof.sample(t - h)
        for k in range(3):
            assert (sp[k] - sm[k]) / (2 * h) == pytest.approx(s0[k + 1], abs=1e-7)
    for t_join in (prof.t_accel_s, prof.t_accel_s + prof.t_cruise_s):
        left, right = prof.sample(t_join - 1e-9), prof.sample(t_join + 1e-9)
        assert np.max(np.abs(np.subtract(left, right))) < 1e-8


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
    with pytest.raises(ValueError):
        MotionLimits(1.0, 0.0, 1.0, 1.0)


# ------------------------------------------------------------------ segments and moves


def test_segments_reach_their_ends_within_limits() -> None:
    rng = np.random.default_rng(1)
    r0, r1 = random_rotation(rng), random_rotation(rng)
    pos = PositionSegment(np.array([1.0, 2.0, 3.0]), np.array([-1.0, 0.5, 2.0]), 2.0, 0.8, 0.6)
    rot = OrientationSegment(r0, r1, 2.0, 0.7, 0.3)
    p, v, a, j = pos.sample(pos.end_s)
    assert np.allclose(p, [-1.0, 0.5, 2.0], atol=1e-12) and not np.any(v) and not np.any(a) and not np.any(j)
    assert np.array_equal(pos.sample(0.0)[0], [1.0, 2.0, 3.0])
    r, w0, w1, w2 = rot.sample(rot.end_s + 1.0)
    assert np.allclose(r, r1, atol=1e-12)
    assert np.allclose(rot.sample(1.0)[0], r0, atol=1e-15)
    for t in np.linspace(2.0, rot.end_s, 301):
        r, w0, w1, w2 = rot.sample(t)
        assert np.linalg.norm(w0) <= 0.7 + 1e-12 and np.linalg.norm(w1) <= 0.3 + 1e-12
        assert np.allclose(np.cross(w0, rot.axis_D), 0.0, atol=1e-12)      # about a fixed body axis
        assert_orthonormal(r)


def test_move_synchronises_and_stretches_the_faster_segment() -> None:
    rng = np.random.default_rng(2)
    r0, r1 = random_rotation(rng), random_rotation(rng)
    p0, p1 = np.zeros(3), np.array([0.2, 0.0, 0.1])
    move = Move.between(p0, r0, p1, r1, 1.0, LIMITS)
    alone = OrientationSegment(r0, r1, 1.0, LIMITS.w_max_radps, LIMITS.wdot_max_radps2)
    assert move.duration_s == pytest.approx(alone.duration_s)          # the slow one sets it
    assert move.position.duration_s == pytest.approx(move.duration_s)  # the fast one is stretched
    end = move.sample(move.end_s)
    assert np.allclose(end.p_W_m, p1, atol=1e-12) and np.allclose(end.R_WD, r1, atol=1e-12)
    assert_rest(end)
    assert_rest(move.sample(1.0))
    mid = move.sample(1.0 + 0.5 * move.duration_s)
    assert np.linalg.norm(mid.v_W_mps) > 0.0 and np.linalg.norm(mid.omega_D_radps) > 0.0
    # random times: exactly on a phase join (S''' jumps there) a central difference is only O(h)
    assert_derivatives(move.sample, rng.uniform(1.0, move.end_s, 17), tol=1e-7)
    with pytest.raises(ValueError):
        Move(PositionSegment(p0, p1, 0.0, 1.0, 1.0), OrientationSegment(r0, r1, 0.5, 1.0, 1.0))


# ---------------------------------------------------------------------------- trajectories


def test_paper_simulation_1_rotates_about_x_within_limits() -> None:
    traj = paper_simulation_1()
    s_start, s_end = traj.sample(0.0), traj.sample(traj.duration_s)
    assert_rest(s_start) and assert_rest(s_end)
    assert np.array_equal(s_start.R_WD, np.eye(3))
    assert np.allclose(s_end.R_WD, rot_x(PAPER_SIM1_ANGLE_RAD), atol=1e-12)
    move = traj.moves[0]
    assert move.start_s == 1.0 and traj.duration_s == pytest.approx(move.end_s + 3.0)
    assert_rest(traj.sample(0.999))
    for t in np.arange(0.0, traj.duration_s, 2e-3):
        s = traj.sample(t)
        assert not np.any(s.p_W_m) and not np.any(s.v_W_mps)
        theta = math.atan2(s.R_WD[2, 1], s.R_WD[1, 1])
        theta = theta if theta >= -0.5 else theta + 2 * math.pi
        assert np.allclose(s.R_WD, rot_x(theta), atol=1e-12)
        assert abs(s.omega_D_radps[0]) <= 1.0 + 1e-12 and abs(s.omega_dot_D_radps2[0]) <= 0.5 + 1e-12
        assert not np.any(s.omega_D_radps[1:])


def test_paper_simulation_2_reaches_each_vertex_at_rest_within_limits() -> None:
    traj = paper_simulation_2()
    assert len(traj.arrival_times_s) == len(PAPER_SIM2_VERTICES) == 5
    for t, (p, eta) in zip(traj.arrival_times_s, PAPER_SIM2_VERTICES):
        s = traj.sample(t)
        assert np.allclose(s.p_W_m, p, atol=1e-12)
        assert np.allclose(s.R_WD, euler_rpy_to_rot(*eta), atol=1e-12)
        assert_rest(s)
    # the convention R = R_Z(yaw) R_Y(pitch) R_X(roll), checked on two vertices by hand
    assert np.allclose(traj.sample(traj.arrival_times_s[1]).R_WD, rot_y(-math.pi / 2), atol=1e-12)
    assert np.allclose(traj.sample(traj.arrival_times_s[2]).R_WD, rot_z(-math.pi / 4) @ rot_x(-math.pi / 4),
                       atol=1e-12)
    assert traj.arrival_times_s[-1] == pytest.approx(traj.duration_s - 3.0)
    lim = PAPER_SIM2_LIMITS
    for t in np.arange(0.0, traj.duration_s, 5e-3):
        s = traj.sample(t)
        assert np.linalg.norm(s.v_W_mps) <= lim.v_max_mps + 1e-12
        assert np.linalg.norm(s.a_W_mps2) <= lim.a_max_mps2 + 1e-12
        assert np.linalg.norm(s.omega_D_radps) <= lim.w_max_radps + 1e-12
        assert np.linalg.norm(s.omega_dot_D_radps2) <= lim.wdot_max_radps2 + 1e-12
    assert_derivatives(traj.sample, np.random.default_rng(3).uniform(0.0, traj.duration_s, 40), tol=1e-6)


def test_trajectory_dwell_hover_and_joins_between_moves() -> None:
    traj = paper_simulation_2(hover_start_s=2.0, hover_end_s=1.0, dwell_s=1.5)
    moves = traj.moves
    assert moves[0].start_s == 2.0
    for a, b in zip(moves[:-1], moves[1:]):
        assert b.start_s == pytest.approx(a.end_s + 1.5)
        for t in (a.end_s + 0.7, b.start_s):
            assert_rest(traj.sample(t))
        assert max_field_gap(traj.sample(b.start_s - 1e-9), traj.sample(b.start_s + 1e-9)) < 1e-8
    assert traj.end_s == pytest.approx(moves[-1].end_s + 1.0)
    assert traj.sample(-5.0).p_W_m.tolist() == [0.0, 0.0, 0.0]
    single = Trajectory([Waypoint(np.ones(3), np.eye(3))], LIMITS, hover_end_s=2.0)
    assert single.duration_s == 2.0 and np.array_equal(single.sample(1.0).p_W_m, np.ones(3))


# ------------------------------------------------------------------------------ retargetable


def new_reference(p=(0.0, 0.0, 1.0), r=None, limits=LIMITS, **kwargs) -> Retargetable:
    return Retargetable(ReferenceSample.at_rest(np.array(p), np.eye(3) if r is None else r), limits, **kwargs)


def test_retargetable_at_rest_and_single_moves() -> None:
    ref = new_reference()
    assert ref.is_settled(0.0)
    assert np.array_equal(ref.sample(3.0).p_W_m, [0.0, 0.0, 1.0])
    ref.retarget_position(1.0, np.array([0.0, 0.0, 1.0]))        # same target: nothing starts
    assert ref.is_settled(1.0)
    ref.retarget_position(1.0, np.array([2.0, -1.0, 1.5]))
    prof = RestToRestProfile(float(np.linalg.norm([2.0, -1.0, 0.5])), 1.0, 1.0)
    assert not ref.is_settled(1.0 + prof.duration_s - 1e-3)
    for t in np.arange(1.0, 1.0 + prof.duration_s, 1e-2):
        s = ref.sample(t)
        assert np.linalg.norm(s.v_W_mps) <= 1.0 + 1e-12 and np.linalg.norm(s.a_W_mps2) <= 1.0 + 1e-12
    end = ref.sample(1.0 + prof.duration_s)
    assert np.array_equal(end.p_W_m, [2.0, -1.0, 1.5]) and ref.is_settled(1.0 + prof.duration_s)
    assert_rest(end)
    ref.retarget_orientation(10.0, rot_z(2.0))
    for t in np.arange(10.0, 20.0, 1e-2):
        s = ref.sample(t)
        assert np.linalg.norm(s.omega_D_radps) <= 1.0 + 1e-12
        assert np.linalg.norm(s.omega_dot_D_radps2) <= 0.5 + 1e-12
    assert ref.is_settled(20.0)
    assert np.allclose(ref.sample(20.0).R_WD, rot_z(2.0), atol=1e-14)
    assert np.allclose(ref.target_orientation, rot_z(2.0), atol=1e-14)


def test_retargets_while_moving_are_continuous_and_differentiable() -> None:
    rng = np.random.default_rng(4)
    ref = new_reference()
    times = [0.0, 0.7, 1.1, 2.3, 2.9, 4.0]
    for k, t in enumerate(times):
        before = ref.sample(t)
        if k % 2 == 0:
            ref.retarget_position(t, rng.uniform(-3.0, 3.0, 3))
            ref.retarget_orientation(t, random_rotation(rng))
        else:
            ref.retarget_orientation(t, random_rotation(rng))
        assert_no_jump(before, ref, t)
        # differentiable on the new piece, on both sides of the next retarget time
        assert_derivatives(ref.sample, [t + 0.05, t + 0.2, t + 0.31], tol=1e-6)
        assert_orthonormal(ref.sample(t + 0.1).R_WD)
    final_p, final_r = ref.target_position, ref.target_orientation
    t_end = 60.0
    assert ref.is_settled(t_end)
    s = ref.sample(t_end)
    assert np.array_equal(s.p_W_m, final_p) and np.array_equal(s.R_WD, final_r)
    assert_rest(s)


def test_attitude_composition_derivatives_through_a_long_chain() -> None:
    """Five overlapping geodesics: omega, omega', omega'' of the composed chain against R(t)."""
    rng = np.random.default_rng(5)
    ref = new_reference(limits=MotionLimits(1.0, 1.0, 2.0, 3.0))
    for t in (0.0, 0.2, 0.45, 0.6, 0.9):
        ref.retarget_orientation(t, random_rotation(rng))
    assert len(ref._factors) == 5
    assert_derivatives(ref.sample, rng.uniform(0.95, 1.6, 14), tol=1e-6)


def test_folding_of_finished_segments() -> None:
    ref = new_reference()
    ref.retarget_position(0.0, np.array([5.0, 0.0, 1.0]))           # long
    ref.retarget_position(0.5, np.array([5.0, 0.2, 1.0]))           # short, ends first
    ref.retarget_orientation(0.0, rot_x(1.5))
    ref.retarget_orientation(0.5, rot_x(1.5) @ rot_y(0.1))
    assert len(ref._p_segments) == 2 and len(ref._factors) == 2
    t_fold = 0.5 + RestToRestProfile(0.2, 1.0, 1.0).duration_s
    before = ref.sample(t_fold - 1e-9)
    after = ref.sample(t_fold + 1e-9)
    assert len(ref._p_segments) == 1               # the short position move folded into the base
    assert len(ref._factors) == 2                  # the short turn waits for the first one (order matters)
    assert max_field_gap(before, after) < 1e-7
    assert_derivatives(ref.sample, [t_fold + 0.01, t_fold + 0.5], tol=1e-6)
    end = ref.sample(30.0)
    assert ref._p_segments == [] and ref._factors == [] and ref.is_settled(30.0)
    assert np.array_equal(end.p_W_m, [5.0, 0.2, 1.0])


def test_retarget_pose_arrives_together() -> None:
    ref = new_reference()
    ref.retarget_pose(1.0, np.array([0.3, 0.0, 1.0]), rot_z(1.5))
    prof = RestToRestProfile(1.5, 1.0, 0.5)
    t_end = 1.0 + prof.duration_s
    mid = ref.sample(1.0 + 0.9 * prof.duration_s)
    assert np.linalg.norm(mid.v_W_mps) > 0.0 and np.linalg.norm(mid.omega_D_radps) > 0.0
    assert not ref.is_settled(t_end - 1e-3) and ref.is_settled(t_end)


def test_set_limits_applies_to_new_moves() -> None:
    ref = new_reference()
    ref.set_limits(v_max_mps=0.25)
    ref.retarget_position(0.0, np.array([0.0, 0.0, 5.0]))
    speeds = [np.linalg.norm(ref.sample(t).v_W_mps) for t in np.arange(0.0, 25.0, 0.05)]
    assert max(speeds) == pytest.approx(0.25)
    assert ref.limits.a_max_mps2 == 1.0


def test_stream_position_is_continuous_and_follows_a_consistent_stream() -> None:
    ref = new_reference()
    ref.retarget_position(0.0, np.array([2.0, 0.0, 1.0]))
    p0, v, a = np.array([0.5, 0.5, 1.0]), np.array([0.4, -0.2, 0.1]), np.array([0.0, 0.05, -0.02])
    t0 = 1.0
    for k in range(100):                                  # 20 Hz, each sample on the extrapolation
        t = t0 + 0.05 * k
        tau = t - t0
        before = ref.sample(t)
        ref.stream_position(t, p0 + v * tau + 0.5 * a * tau**2, v + a * tau, a)
        assert_no_jump(before, ref, t)
        assert ref.is_streaming_position and not ref.is_settled(t)
        if k in (0, 1, 2, 50):
            assert_derivatives(ref.sample, [t + 0.003, t + 0.02, t + 0.047], tol=1e-6)
    tau = t + 0.02 - t0
    s = ref.sample(t + 0.02)
    assert np.allclose(s.p_W_m, p0 + v * tau + 0.5 * a * tau**2, atol=1e-9)
    assert np.allclose(s.v_W_mps, v + a * tau, atol=1e-9)
    assert np.allclose(s.a_W_mps2, a, atol=1e-9) and np.allclose(s.j_W_mps3, 0.0, atol=1e-9)


def test_stream_position_nan_axis_follows_velocity() -> None:
    ref = new_reference(p=(1.0, 2.0, 3.0))
    ref.stream_position(0.0, np.array([np.nan, 2.0, 3.0]), np.array([0.5, np.nan, 0.0]))
    s = ref.sample(10.0)
    assert s.p_W_m[0] == pytest.approx(1.0 + 0.5 * 10.0)       # the filter tracks a ramp without lag
    assert s.v_W_mps[0] == pytest.approx(0.5) and s.v_W_mps[1] == pytest.approx(0.0)
    assert ref.target_position[1:].tolist() == [2.0, 3.0]


def test_hold_brakes_within_a_max_without_coming_back() -> None:
    ref = new_reference()
    v = np.array([2.0, 0.0, 0.0])
    ref.stream_position(0.0, np.array([0.0, 0.0, 1.0]), v)
    t_hold = 5.0
    before = ref.sample(t_hold)
    assert np.allclose(before.v_W_mps, v, atol=1e-12)
    stop = ref.hold_position(t_hold)
    assert_no_jump(before, ref, t_hold)
    assert not ref.is_streaming_position
    xs, accel = [], []
    for t in np.arange(t_hold, t_hold + 20.0, 2e-3):
        s = ref.sample(t)
        xs.append(s.p_W_m[0])
        accel.append(np.linalg.norm(s.a_W_mps2))
    assert max(accel) <= LIMITS.a_max_mps2 * (1.0 + 1e-6)
    assert max(accel) > 0.99 * LIMITS.a_max_mps2
    assert np.all(np.diff(xs) >= -1e-12)                 # stops without coming back
    assert xs[-1] == pytest.approx(stop[0], abs=1e-9) and stop[0] > before.p_W_m[0]
    assert ref.is_settled(t_hold + 60.0)
    assert np.array_equal(ref.sample(t_hold + 60.0).p_W_m, stop)


def test_retarget_during_a_stream_brakes_then_moves() -> None:
    ref = new_reference()
    ref.stream_position(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.8, 0.0]), np.array([0.0, 0.0, 0.3]))
    before = ref.sample(2.0)
    ref.retarget_position(2.0, np.array([1.0, 1.0, 1.0]))
    assert_no_jump(before, ref, 2.0)
    assert_derivatives(ref.sample, [2.05, 3.0, 5.0], tol=1e-6)
    assert np.array_equal(ref.target_position, [1.0, 1.0, 1.0])
    t_end = 80.0
    assert ref.is_settled(t_end) and np.array_equal(ref.sample(t_end).p_W_m, [1.0, 1.0, 1.0])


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
        before = ref.sample(t)
        # jitter the stream a little so each sample starts a new transient
        target = r0 @ so3_exp(omega * (t - t0)) @ so3_exp(rng.normal(size=3) * 1e-3)
        ref.stream_orientation(t, target, omega)
        assert_no_jump(before, ref, t)
        assert ref.is_streaming_orientation
        if k in (0, 1, 30):
            assert_derivatives(ref.sample, [t + 0.01, t + 0.03], tol=1e-5)
        assert_orthonormal(ref.sample(t + 0.01).R_WD)
    # no more samples: the reference converges to the last one's extrapolation
    t_late = t + 8.0
    s = ref.sample(t_late)
    assert np.allclose(s.R_WD, target @ so3_exp(omega * (t_late - t)), atol=1e-9)
    assert np.allclose(s.omega_D_radps, omega, atol=1e-9)
    assert np.allclose(s.omega_dot_D_radps2, 0.0, atol=1e-9)


def test_stream_orientation_large_error_and_rate_only() -> None:
    ref = new_reference()
    before = ref.sample(0.0)
    ref.stream_orientation(0.0, rot_y(2.5) @ rot_x(0.5), np.array([0.0, 0.0, 0.2]))  # |pitch| > 1 rad
    assert_no_jump(before, ref, 0.0)
    assert_derivatives(ref.sample, [0.05, 0.3, 1.0], tol=1e-6)
    before = ref.sample(1.0)
    ref.stream_orientation(1.0, None, np.array([0.1, 0.0, 0.0]))        # rate only, from here
    assert_no_jump(before, ref, 1.0)
    assert_derivatives(ref.sample, [1.05, 1.5], tol=1e-6)
    assert np.allclose(ref.sample(12.0).omega_D_radps, [0.1, 0.0, 0.0], atol=1e-9)


def test_hold_and_retarget_orientation_after_a_stream() -> None:
    ref = new_reference()
    ref.stream_orientation(0.0, np.eye(3), np.array([0.0, 0.6, 0.0]))
    before = ref.sample(3.0)
    hold = ref.hold_orientation(3.0)
    assert_no_jump(before, ref, 3.0)
    assert_derivatives(ref.sample, [3.05, 4.0, 6.0], tol=1e-6)
    rates = [np.linalg.norm(ref.sample(t).omega_dot_D_radps2) for t in np.arange(3.0, 15.0, 5e-3)]
    assert max(rates) <= LIMITS.wdot_max_radps2 * (1.0 + 1e-3)
    assert np.allclose(ref.sample(60.0).R_WD, hold, atol=1e-12) and ref.is_settled(60.0)
    ref.stream_orientation(61.0, np.eye(3), np.array([0.4, 0.0, 0.0]))
    before = ref.sample(62.0)
    ref.retarget_orientation(62.0, rot_z(0.5))
    assert_no_jump(before, ref, 62.0)
    assert_derivatives(ref.sample, [62.05, 63.0], tol=1e-6)
    assert ref.is_settled(120.0) and np.allclose(ref.sample(120.0).R_WD, rot_z(0.5), atol=1e-12)


def test_start_from_a_moving_sample_brakes_from_it() -> None:
    traj = paper_simulation_2()
    t = traj.moves[1].start_s + 2.0
    moving = traj.sample(t)
    ref = Retargetable(moving, PAPER_SIM2_LIMITS, t)
    assert max_field_gap(moving, ref.sample(t)) < 1e-9
    assert_derivatives(ref.sample, [t + 0.05, t + 1.0], tol=1e-6)
    p_stop, r_stop = ref.target_position, ref.target_orientation
    assert ref.is_settled(t + 200.0)
    s = ref.sample(t + 200.0)
    assert np.array_equal(s.p_W_m, p_stop) and np.allclose(s.R_WD, r_stop, atol=1e-12)
    # it went on in the direction it was moving
    assert np.dot(p_stop - moving.p_W_m, moving.v_W_mps) > 0.0
    assert np.dot(so3_log(moving.R_WD.T @ r_stop), moving.omega_D_radps) > 0.0


def test_relative_rates_inverts_the_composition() -> None:
    """_relative_rates recovers B's rates from those of R_a and of R_a @ B (used to start streams)."""
    from controller.trajectory import _AxisFactor, _compose, _ProfileAt, _relative_rates

    rng = np.random.default_rng(7)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    factor = _AxisFactor(u, _ProfileAt(RestToRestProfile(0.0, 1.0, 1.0), 0.0))
    phi, d = 0.8, rng.normal(size=3)
    wa = rng.normal(size=(3, 3))
    r, *w = _compose(tuple(np.eye(3).ravel()), *wa.T, factor, phi, *d)
    got = _relative_rates(np.column_stack(w), wa, so3_exp(u * phi))
    assert np.allclose(got, np.outer(u, d), atol=1e-12)


def test_orthonormalize_is_the_polar_factor_on_both_of_its_paths() -> None:
    """Near a rotation one Newton step in plain floats, far from one the SVD: either way the
    nearest rotation, U V^T of the SVD; a reflection is refused on both."""
    from controller.trajectory import _orthonormalize

    rng = np.random.default_rng(3)
    for noise in (0.0, 1e-12, 1e-9, 1e-3, 0.2):          # the first three: the Newton step
        for _ in range(50):
            x = so3_exp(rng.normal(size=3) * 2.0) + rng.normal(size=(3, 3)) * noise
            u, _, vt = np.linalg.svd(x)
            got = _orthonormalize(x)
            assert np.allclose(got, u @ vt, rtol=0.0, atol=1e-14)
            assert_orthonormal(got)
    for reflection in (np.diag([1.0, 1.0, -1.0]), -2.0 * np.eye(3)):
        with pytest.raises(ValueError, match="det < 0"):
            _orthonormalize(reflection)


def test_an_axis_factor_keeps_the_square_of_its_axis_hat() -> None:
    from controller.rotations import hat
    from controller.trajectory import _AxisFactor, _ProfileAt

    rng = np.random.default_rng(5)
    for _ in range(100):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        factor = _AxisFactor(u, _ProfileAt(RestToRestProfile(0.0, 1.0, 1.0), 0.0))
        assert np.allclose(factor.k2, hat(u) @ hat(u), rtol=0.0, atol=1e-15)
