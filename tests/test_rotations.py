"""Quaternion and SO(3) helpers against golden values."""

import math

import numpy as np

from controller import rotations as r


def test_golden_rotations():
    np.testing.assert_allclose(r.rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(r.rot_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(r.rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    # 90 deg about z as a quaternion [w, x, y, z]
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(r.quat_to_rot(q), r.rot_z(math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(r.rot_to_quat(r.rot_z(math.pi / 2)), q, atol=1e-15)


def test_round_trips_and_products():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = r.quat_to_rot(q)
        np.testing.assert_allclose(r.rot_to_quat(R), q, atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = rng.normal(size=4)
        q2 /= np.linalg.norm(q2)
        np.testing.assert_allclose(r.quat_to_rot(r.quat_multiply(q, q2)), R @ r.quat_to_rot(q2), atol=1e-12)
        phi = rng.uniform(-1, 1, 3) * 3.0
        if np.linalg.norm(phi) < math.pi:
            np.testing.assert_allclose(r.so3_log(r.so3_exp(phi)), phi, atol=1e-9)
        eta = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        np.testing.assert_allclose(r.rot_to_euler_rpy(r.euler_rpy_to_rot(*eta)), eta, atol=1e-9)
    v, w = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(r.hat(v) @ w, np.cross(v, w))
    np.testing.assert_allclose(r.vee(r.hat(v)), v)


def test_log_near_pi():
    phi = np.array([0.0, 0.0, math.pi - 1e-8])
    np.testing.assert_allclose(np.abs(r.so3_log(r.so3_exp(phi))), np.abs(phi), atol=1e-6)


def test_log_of_tiny_rotations_is_their_rotation_vector():
    for phi in (np.zeros(3), np.array([1e-12, -2e-12, 3e-13]), np.array([0.0, 4e-10, 0.0])):
        np.testing.assert_allclose(r.so3_log(r.so3_exp(phi)), phi, rtol=0.0, atol=1e-20)


def test_exp_and_log_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(11)
    for scale in (1e-11, 1e-3, 1.0, 3.0):
        for phi in rng.normal(size=(50, 3)) * scale:
            R = Rotation.from_rotvec(phi).as_matrix()
            np.testing.assert_allclose(r.so3_exp(phi), R, rtol=0.0, atol=1e-14)
            np.testing.assert_allclose(r.so3_log(R), Rotation.from_matrix(R).as_rotvec(), rtol=0.0, atol=1e-8)


def test_hat_squared_is_hat_times_hat():
    rng = np.random.default_rng(3)
    for v in (*rng.normal(size=(20, 3)), np.zeros(3), np.array([0.0, 0.0, 1e-12])):
        assert np.allclose(r.hat_squared(v), r.hat(v) @ r.hat(v), rtol=0.0, atol=1e-14 * (1.0 + v @ v))
