"""gcs_bridge.frames and firmware_sim.geodesy: golden values, pymavlink's and scipy's own conventions, and
round trips between the internal frames and NED/FRD for all inputs (hypothesis)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from oracle import SETTINGS
from oracle.strategies import unit_quaternions, vectors
from pymavlink.quaternion import Quaternion
from scipy.spatial.transform import Rotation

from controller.rotations import euler_rpy_to_rot, quat_to_rot, rot_to_quat
from gcs_bridge import frames
from firmware_sim import geodesy
from firmware_sim.geodesy import EARTH_RADIUS_M

D = np.diag([1.0, -1.0, -1.0])          # the flip, written out independently of frames.py
HOME = (47.397742, 8.545594)


def local_from_geodetic(lat0_deg, lon0_deg, lat_deg, lon_deg):
    """The inverse azimuthal equidistant projection (PX4's map_projection_reproject): the oracle."""
    lat0, lat = math.radians(lat0_deg), math.radians(lat_deg)
    d_lon = math.radians(lon_deg - lon0_deg)
    arg = max(-1.0, min(1.0, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(d_lon)))
    c = math.acos(arg)
    k = c / math.sin(c) if c > 0.0 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(d_lon))
    east = k * math.cos(lat) * math.sin(d_lon)
    return north * EARTH_RADIUS_M, east * EARTH_RADIUS_M


def euler_ned(R_NED_FRD):
    """(roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll), by scipy."""
    yaw, pitch, roll = Rotation.from_matrix(R_NED_FRD).as_euler("ZYX")
    return roll, pitch, yaw


def test_vectors_flip_y_and_z():
    # 1 m north, 2 m west, 3 m up is 1 m north, -2 m east, -3 m down.
    np.testing.assert_array_equal(frames.ned_from_world(np.array([1.0, 2.0, 3.0])), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(frames.world_from_ned((1.0, -2.0, -3.0)), [1.0, 2.0, 3.0])
    # Body left is FRD -right; body up is FRD -down.
    np.testing.assert_array_equal(frames.frd_from_body(np.array([0.0, 1.0, 0.0])), [0.0, -1.0, 0.0])
    np.testing.assert_array_equal(frames.body_from_frd(np.array([0.0, 0.0, -9.81])), [0.0, 0.0, 9.81])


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
    np.testing.assert_allclose(frames.q_ned_frd_from_q_wb(np.array([c, s, 0, 0])), [c, s, 0, 0])
    np.testing.assert_allclose(frames.q_ned_frd_from_q_wb(np.array([c, 0, s, 0])), [c, 0, -s, 0])
    np.testing.assert_allclose(frames.q_ned_frd_from_q_wb(np.array([c, 0, 0, s])), [c, 0, 0, -s])


@SETTINGS
@given(vectors(3, -1e6, 1e6))
def test_vector_round_trips(v):
    np.testing.assert_array_equal(frames.ned_from_world(v), D @ v)
    np.testing.assert_array_equal(frames.world_from_ned(frames.ned_from_world(v)), v)
    np.testing.assert_array_equal(frames.body_from_frd(frames.frd_from_body(v)), v)


@SETTINGS
@given(unit_quaternions(), vectors(3, -10.0, 10.0))
def test_quaternion_and_rotation_round_trips(q_WB, v_B):
    R_WB = quat_to_rot(q_WB)
    q_NED_FRD = frames.q_ned_frd_from_q_wb(q_WB)
    R_NED_FRD = frames.r_ned_frd_from_r_wb(R_WB)
    np.testing.assert_array_equal(frames.q_wb_from_q_ned_frd(q_NED_FRD), q_WB)
    np.testing.assert_array_equal(frames.r_wb_from_r_ned_frd(R_NED_FRD), R_WB)
    np.testing.assert_allclose(R_NED_FRD, D @ R_WB @ D, atol=1e-15)
    # The converted quaternion is the converted rotation, and both rotate converted vectors.
    np.testing.assert_allclose(quat_to_rot(q_NED_FRD), R_NED_FRD, atol=1e-12)
    np.testing.assert_allclose(R_NED_FRD @ frames.frd_from_body(v_B), frames.ned_from_world(R_WB @ v_B), atol=1e-12)


@SETTINGS
@given(unit_quaternions())
def test_euler_angles_are_scipys_of_the_ned_rotation(q_WB):
    roll, pitch, yaw = frames.euler_ned_frd_from_q_wb(q_WB)
    R_NED_FRD = D @ quat_to_rot(q_WB) @ D
    locked = abs(abs(pitch) - math.pi / 2) < 1e-3           # PX4 sets roll 0 there: yaw -+ roll is what is defined
    if not locked:
        differences = np.subtract([roll, pitch, yaw], euler_ned(R_NED_FRD))
        assert np.all(np.abs((differences + math.pi) % (2 * math.pi) - math.pi) < 1e-6)     # modulo 2 pi
    # Everywhere, they compose to the attitude (within PX4's band around the lock, to its width).
    np.testing.assert_allclose(euler_rpy_to_rot(roll, pitch, yaw), R_NED_FRD, atol=2e-3 if locked else 1e-6)


@SETTINGS
@given(st.floats(-1e-3, 1e-3), st.floats(-math.pi, math.pi), st.sampled_from([-1.0, 1.0]))
def test_euler_angles_at_gimbal_lock_are_px4s(offset, yaw, side):
    """At pitch +-90 deg (the paper's V2 hovers there) roll is 0 and yaw takes the rest, as PX4 has it."""
    pitch = side * (math.pi / 2 - abs(offset))
    q_WB = rot_to_quat(D @ euler_rpy_to_rot(0.3, pitch, yaw) @ D)
    roll_ned, pitch_ned, yaw_ned = frames.euler_ned_frd_from_q_wb(q_WB)
    assert roll_ned == 0.0 and pitch_ned == pytest.approx(pitch, abs=1e-9)
    np.testing.assert_allclose(euler_rpy_to_rot(roll_ned, pitch_ned, yaw_ned), D @ quat_to_rot(q_WB) @ D,
                               atol=2e-3)


@SETTINGS
@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_internal_euler_angles_keep_roll_and_negate_pitch_and_yaw(roll, pitch, yaw):
    q_WB = rot_to_quat(euler_rpy_to_rot(roll, pitch, yaw))
    roll_ned, pitch_ned, yaw_ned = frames.euler_ned_frd_from_q_wb(q_WB)
    assert abs(frames.wrap_pi(roll_ned - roll)) < 1e-7          # angles compared modulo 2 pi
    assert pitch_ned == pytest.approx(-pitch, abs=1e-7)
    assert abs(frames.wrap_pi(yaw_ned + yaw)) < 1e-7


@SETTINGS
@given(st.floats(-1e3, 1e3))
def test_yaw_and_wrap(angle):
    assert frames.yaw_w_from_yaw_ned(frames.yaw_ned_from_yaw_w(angle)) == angle
    wrapped = frames.wrap_pi(angle)
    assert -math.pi <= wrapped < math.pi and wrapped == (angle + math.pi) % (2.0 * math.pi) - math.pi
    assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-9)


def geodetic_from_local(lat0_deg, lon0_deg, north_m, east_m):
    """firmware_sim.geodesy takes the world frame W (x north, y west)."""
    return geodesy.geodetic_from_local(lat0_deg, lon0_deg, north_m, -east_m)


def test_geodetic_scale_and_origin():
    # 1 km north is 1000 / R radians of latitude.
    lat, lon = geodetic_from_local(*HOME, 1000.0, 0.0)
    assert lat - HOME[0] == pytest.approx(math.degrees(1000.0 / EARTH_RADIUS_M), rel=1e-6)
    assert lon == pytest.approx(HOME[1], abs=1e-12)
    # East offsets stretch by 1/cos(lat).
    lat, lon = geodetic_from_local(*HOME, 0.0, 1000.0)
    expected = math.degrees(1000.0 / (EARTH_RADIUS_M * math.cos(math.radians(HOME[0]))))
    assert lon - HOME[1] == pytest.approx(expected, rel=1e-4)
    assert geodetic_from_local(*HOME, 0.0, 0.0) == HOME


@SETTINGS
@given(st.floats(-80.0, 80.0), st.floats(-180.0, 180.0), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_geodetic_round_trip(lat0, lon0, north, east):
    lat, lon = geodetic_from_local(lat0, lon0, north, east)
    assert -180.0 <= lon < 180.0
    assert local_from_geodetic(lat0, lon0, lat, lon) == (pytest.approx(north, abs=1e-6), pytest.approx(east, abs=1e-6))
    # The firmware's own inverse (W: y west), to the oracle's within a micrometre, and exact near the origin.
    x_W, y_W = geodesy.local_from_geodetic(lat0, lon0, lat, lon)
    assert (x_W, -y_W) == (pytest.approx(north, abs=1e-6), pytest.approx(east, abs=1e-6))


def test_the_inverse_keeps_its_digits_next_to_the_origin():
    """acos, as PX4 writes the inverse, is off by millimetres a metre from the origin; atan2 is not."""
    lat, lon = geodetic_from_local(*HOME, 0.6, -0.8)
    x_W, y_W = geodesy.local_from_geodetic(*HOME, lat, lon)
    assert abs(x_W - 0.6) < 1e-9 and abs(-y_W + 0.8) < 1e-9
    assert geodesy.local_from_geodetic(*HOME, *HOME) == (0.0, 0.0)
