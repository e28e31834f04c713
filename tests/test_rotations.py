"""The quaternion and SO(3) helpers of controller.rotations: golden values, agreement with scipy,
and the laws they obey for all inputs (round trips, orthonormality, products), checked with
hypothesis."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from oracle import SETTINGS
from oracle.strategies import rotations, unit_quaternions, vectors
from scipy.spatial.transform import Rotation

from controller import rotations as r


def assert_rotation(R: np.ndarray) -> None:
    """R is orthonormal with det 1."""
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0.0, atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12


def test_golden_rotations():
    np.testing.assert_allclose(r.rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(r.rot_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(r.rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    # 90 deg about z as a quaternion [w, x, y, z]
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(r.quat_to_rot(q), r.rot_z(math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(r.rot_to_quat(r.rot_z(math.pi / 2)), q, atol=1e-15)
    # the paper's eta convention (footnote 7): R = R_Z(yaw) R_Y(pitch) R_X(roll)
    np.testing.assert_allclose(r.euler_rpy_to_rot(0.3, -0.2, 1.1), r.rot_z(1.1) @ r.rot_y(-0.2) @ r.rot_x(0.3),
                               atol=1e-15)
    # yawing does not tilt; rolling by 0.7 rad tilts by 0.7 rad
    assert abs(r.tilt_angle(r.rot_to_quat(r.rot_z(2.0) @ r.rot_x(0.7))) - 0.7) < 1e-12


@SETTINGS
@given(unit_quaternions())
def test_quaternion_to_rotation_and_back(q_WB):
    R_WB = r.quat_to_rot(q_WB)
    assert_rotation(R_WB)
    np.testing.assert_allclose(R_WB, Rotation.from_quat(q_WB, scalar_first=True).as_matrix(), rtol=0.0, atol=1e-14)
    back = r.rot_to_quat(R_WB)
    assert back[0] >= 0.0 and abs(np.linalg.norm(back) - 1.0) < 1e-15
    # q and -q are the same rotation: with w = 0 either may come back
    assert min(np.max(np.abs(back - q_WB)), np.max(np.abs(back + q_WB))) < 1e-12
    into_R, into_q = np.empty((3, 3)), np.empty(4)
    r.quat_to_rot_into(q_WB, into_R)
    r.rot_to_quat_into(R_WB, into_q)
    np.testing.assert_array_equal(into_R, R_WB)
    np.testing.assert_array_equal(into_q, back)


@SETTINGS
@given(rotations())
def test_rotation_to_quaternion_and_back(R_WB):
    np.testing.assert_allclose(r.quat_to_rot(r.rot_to_quat(R_WB)), R_WB, rtol=0.0, atol=1e-14)


@SETTINGS
@given(unit_quaternions(), unit_quaternions())
def test_quaternion_product_is_the_rotation_product(q_a, q_b):
    np.testing.assert_allclose(r.quat_to_rot(r.quat_multiply(q_a, q_b)), r.quat_to_rot(q_a) @ r.quat_to_rot(q_b),
                               rtol=0.0, atol=1e-14)


@SETTINGS
@given(vectors(3, -1.0, 1.0).filter(lambda u: np.linalg.norm(u) > 1e-3), st.floats(0.0, math.pi - 1e-3))
def test_exp_log_exp_round_trip(u, angle_rad):
    phi = u / np.linalg.norm(u) * angle_rad
    R = r.so3_exp(phi)
    assert_rotation(R)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), rtol=0.0, atol=1e-14)
    log = r.so3_log(R)
    np.testing.assert_allclose(log, phi, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(r.so3_exp(log), R, rtol=0.0, atol=1e-12)


# Angles up to pi - 0.01 (|w| >= sin(0.005)); closer to pi see test_log_is_accurate_near_pi.
@SETTINGS
@given(unit_quaternions().filter(lambda q: q[0] >= math.sin(0.005)))
def test_log_of_any_rotation_is_a_rotation_vector_within_pi(q_WB):
    R_WB = r.quat_to_rot(q_WB)
    log = r.so3_log(R_WB)
    assert np.linalg.norm(log) <= math.pi
    np.testing.assert_allclose(log, Rotation.from_quat(q_WB, scalar_first=True).as_rotvec(), rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(r.so3_exp(log), R_WB, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("short_of_pi_rad", [1e-2, 1e-4, 2e-6])
def test_log_is_accurate_near_pi(short_of_pi_rad):
    """A rotation by pi - d: exp(log(R)) = R to round-off, as scipy's log does it. Taking the angle
    from acos of the trace and dividing the antisymmetric part by sin(angle) loses accuracy as
    eps / d^2 (4e-5 rad at d = 2e-6, just outside the branch for angles within 1e-6 of pi)."""
    phi = np.array([0.3, -0.5, 0.8]) / math.sqrt(0.98) * (math.pi - short_of_pi_rad)
    R = Rotation.from_rotvec(phi).as_matrix()
    np.testing.assert_allclose(Rotation.from_matrix(R).as_rotvec(), phi, rtol=0.0, atol=1e-13)     # it can be done
    np.testing.assert_allclose(r.so3_log(R), phi, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(r.so3_exp(r.so3_log(R)), R, rtol=0.0, atol=1e-12)


@SETTINGS
@given(st.floats(-3.1, 3.1), st.floats(-1.55, 1.55), st.floats(-3.1, 3.1))
def test_euler_round_trip_away_from_gimbal_lock(roll_rad, pitch_rad, yaw_rad):
    R = r.euler_rpy_to_rot(roll_rad, pitch_rad, yaw_rad)
    assert_rotation(R)
    np.testing.assert_allclose(r.rot_to_euler_rpy(R), [roll_rad, pitch_rad, yaw_rad], rtol=0.0, atol=1e-9)


@SETTINGS
@given(st.floats(-10.0, 10.0), st.sampled_from((r.rot_x, r.rot_y, r.rot_z)))
def test_basis_rotations_are_exponentials_of_their_axes(angle_rad, rot):
    axis = {r.rot_x: 0, r.rot_y: 1, r.rot_z: 2}[rot]
    R = rot(angle_rad)
    assert_rotation(R)
    np.testing.assert_allclose(R, r.so3_exp(np.eye(3)[axis] * angle_rad), rtol=0.0, atol=1e-14)


@SETTINGS
@given(vectors(3, -5.0, 5.0), vectors(3, -5.0, 5.0))
def test_hat_is_the_cross_product_and_vee_its_inverse(a, b):
    m = r.hat(a)
    np.testing.assert_array_equal(m, -m.T)
    np.testing.assert_allclose(m @ b, np.cross(a, b), rtol=0.0, atol=1e-13)
    np.testing.assert_array_equal(r.vee(m), a)


@SETTINGS
@given(unit_quaternions())
def test_tilt_angle_is_the_angle_between_the_body_and_world_z_axes(q_WB):
    z_B_in_W = r.quat_to_rot(q_WB)[:, 2]
    expected = math.atan2(math.hypot(z_B_in_W[0], z_B_in_W[1]), z_B_in_W[2])
    assert abs(r.tilt_angle(q_WB) - expected) < 1e-7


def test_log_near_pi():
    for phi in (np.array([0.0, 0.0, math.pi - 1e-8]), np.array([math.pi, 0.0, 0.0]),
                np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25) * (math.pi - 1e-7)):
        log = r.so3_log(r.so3_exp(phi))
        # at pi, phi and -phi are the same rotation
        assert min(np.max(np.abs(log - phi)), np.max(np.abs(log + phi))) < 1e-6


def test_log_of_tiny_rotations_is_their_rotation_vector():
    for phi in (np.zeros(3), np.array([1e-12, -2e-12, 3e-13]), np.array([0.0, 4e-10, 0.0])):
        np.testing.assert_allclose(r.so3_log(r.so3_exp(phi)), phi, rtol=0.0, atol=1e-20)


def test_exp_and_log_agree_with_scipy_across_scales():
    rng = np.random.default_rng(11)
    for scale in (1e-11, 1e-3, 1.0, 3.0):
        for phi in rng.normal(size=(50, 3)) * scale:
            R = Rotation.from_rotvec(phi).as_matrix()
            np.testing.assert_allclose(r.so3_exp(phi), R, rtol=0.0, atol=1e-14)
            np.testing.assert_allclose(r.so3_log(R), Rotation.from_matrix(R).as_rotvec(), rtol=0.0, atol=1e-8)
