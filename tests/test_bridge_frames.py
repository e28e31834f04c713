"""gcs_bridge.frames and gcs_bridge.geo against golden values and pymavlink's own quaternion."""

import math

import numpy as np
import pytest
from pymavlink.quaternion import Quaternion

from controller.rotations import euler_rpy_to_rot, quat_to_rot, rot_to_quat
from gcs_bridge import frames
from gcs_bridge.geo import EARTH_RADIUS_M, GeoOrigin


def test_vectors_flip_y_and_z():
    # 1 m north, 2 m west, 3 m up is 1 m north, -2 m east, -3 m down.
    np.testing.assert_array_equal(frames.ned_from_world([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(frames.world_from_ned([1.0, -2.0, -3.0]), [1.0, 2.0, 3.0])
    # Body left is FRD -right; body up is FRD -down.
    np.testing.assert_array_equal(frames.frd_from_body([0.0, 1.0, 0.0]), [0.0, -1.0, 0.0])
    np.testing.assert_array_equal(frames.body_from_frd([0.0, 0.0, -9.81]), [0.0, 0.0, 9.81])


@pytest.mark.parametrize("euler_W, euler_NED", [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((math.radians(30), 0.0, 0.0), (math.radians(30), 0.0, 0.0)),     # right side down in both
    ((0.0, math.radians(30), 0.0), (0.0, -math.radians(30), 0.0)),    # about y left = nose down
    ((0.0, 0.0, math.pi / 2), (0.0, 0.0, -math.pi / 2)),              # nose west
    # The paper's V3 and V4 orientations (square path, simulation 2).
    ((-math.pi / 4, 0.0, -math.pi / 4), (-math.pi / 4, 0.0, math.pi / 4)),
    ((-1.41, -1.08, 0.25), (-1.41, 1.08, -0.25)),
])
def test_euler_golden_values(euler_W, euler_NED):
    q_WB = rot_to_quat(euler_rpy_to_rot(*euler_W))
    np.testing.assert_allclose(frames.euler_ned_frd_from_q_wb(q_WB), euler_NED, atol=1e-12)
    # pymavlink reads the converted quaternion as the same NED Euler angles.
    np.testing.assert_allclose(Quaternion(list(frames.q_ned_frd_from_q_wb(q_WB))).euler, euler_NED, atol=1e-9)


def test_quaternion_golden_values():
    c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
    np.testing.assert_allclose(frames.q_ned_frd_from_q_wb([c, s, 0, 0]), [c, s, 0, 0])
    np.testing.assert_allclose(frames.q_ned_frd_from_q_wb([c, 0, s, 0]), [c, 0, -s, 0])
    np.testing.assert_allclose(frames.q_ned_frd_from_q_wb([c, 0, 0, s]), [c, 0, 0, -s])


def test_rotation_agrees_with_vector_conversion():
    rng = np.random.default_rng(7)
    for _ in range(20):
        q_WB = rng.normal(size=4)
        q_WB /= np.linalg.norm(q_WB)
        R_WB = quat_to_rot(q_WB)
        v_B = rng.normal(size=3)
        R_NED_FRD = frames.r_ned_frd_from_r_wb(R_WB)
        np.testing.assert_allclose(R_NED_FRD @ frames.frd_from_body(v_B), frames.ned_from_world(R_WB @ v_B), atol=1e-12)
        np.testing.assert_allclose(quat_to_rot(frames.q_ned_frd_from_q_wb(q_WB)), R_NED_FRD, atol=1e-12)
        np.testing.assert_allclose(frames.q_wb_from_q_ned_frd(frames.q_ned_frd_from_q_wb(q_WB)), q_WB)


def test_flipped_is_the_same_flip():
    v = np.array([1.5, -2.5, 3.5])
    assert frames.flipped(v) == tuple(frames.ned_from_world(v)) == tuple(frames.frd_from_body(v))


def test_yaw():
    assert frames.yaw_ned_from_yaw_w(0.3) == -0.3
    assert frames.yaw_w_from_yaw_ned(-0.3) == 0.3
    assert frames.wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_geodetic_round_trip_and_scale():
    origin = GeoOrigin(47.397742, 8.545594, 488.0)
    lat, lon = origin.to_geodetic(100.0, -50.0)
    north, east = origin.to_local(lat, lon)
    assert (north, east) == (pytest.approx(100.0, abs=1e-6), pytest.approx(-50.0, abs=1e-6))
    # 1 km north is 1000 / R radians of latitude.
    lat, lon = origin.to_geodetic(1000.0, 0.0)
    assert lat - origin.lat_deg == pytest.approx(math.degrees(1000.0 / EARTH_RADIUS_M), rel=1e-6)
    assert lon == pytest.approx(origin.lon_deg, abs=1e-12)
    # East offsets stretch by 1/cos(lat).
    lat, lon = origin.to_geodetic(0.0, 1000.0)
    expected = math.degrees(1000.0 / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    assert lon - origin.lon_deg == pytest.approx(expected, rel=1e-4)
    assert origin.to_geodetic(0.0, 0.0) == (origin.lat_deg, origin.lon_deg)
