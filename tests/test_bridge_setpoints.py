"""gcs_bridge.setpoints: every type_mask combination, both frames, bad values."""

import itertools
import math

import numpy as np
import pytest

from firmware_sim.api import SetpointFrame
from gcs_bridge import setpoints as sp

NAN = float("nan")
POS, VEL, ACC = (1.0, 2.0, -3.0), (0.1, -0.2, 0.3), (0.01, 0.02, -0.03)
FIELD_BITS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 1024, 2048)


def position(mask, frame=sp.MAV_FRAME_LOCAL_NED, pos=POS, vel=VEL, acc=ACC, yaw=0.5, yaw_rate=-0.25):
    return sp.position_setpoint(frame, mask, pos, vel, acc, yaw, yaw_rate)


def test_every_position_type_mask():
    for bits in itertools.product((0, 1), repeat=len(FIELD_BITS)):
        check_position_type_mask(bits)


def check_position_type_mask(bits):
    mask = sum(b * bit for b, bit in zip(bits, FIELD_BITS))
    if mask == sp.POS_IGNORE_ALL:
        with pytest.raises(sp.SetpointError, match="ignores every field"):
            position(mask)
        return
    out = position(mask)
    expect = [not b for b in bits]
    assert out.position_valid == tuple(expect[0:3])
    assert out.velocity_valid == tuple(expect[3:6])
    assert out.acceleration_valid == tuple(expect[6:9])
    # NED -> W: y and z flip, ignored components are zero.
    np.testing.assert_array_equal(out.position_W_m, np.where(expect[0:3], [1.0, -2.0, 3.0], 0.0))
    np.testing.assert_array_equal(out.velocity_W_mps, np.where(expect[3:6], [0.1, 0.2, -0.3], 0.0))
    np.testing.assert_array_equal(out.acceleration_W_mps2, np.where(expect[6:9], [0.01, -0.02, 0.03], 0.0))
    assert out.yaw_rad == (-0.5 if expect[9] else None)
    assert out.yaw_rate_radps == (0.25 if expect[10] else None)
    assert out.frame is SetpointFrame.WORLD


def test_mavsdk_position_mask_and_nan_in_ignored_fields():
    # MAVSDK's set_position_ned: mask 2552 (position + yaw), NaN or zeros elsewhere.
    out = position(2552, vel=(NAN, NAN, NAN), acc=(NAN, NAN, NAN), yaw=math.pi / 2, yaw_rate=NAN)
    assert out.position_valid == (True, True, True) and not any(out.velocity_valid)
    assert out.yaw_rad == pytest.approx(-math.pi / 2)
    assert np.all(np.isfinite(out.velocity_W_mps))


def test_body_frame():
    out = position(0b110111111000, frame=sp.MAV_FRAME_BODY_NED)
    assert out.frame is SetpointFrame.BODY
    np.testing.assert_array_equal(out.position_W_m, [1.0, -2.0, 3.0])


@pytest.mark.parametrize("frame", [0, 7, 9, 12, 255])
def test_unsupported_frames(frame):
    with pytest.raises(sp.SetpointError, match="frame"):
        position(0, frame=frame)


def test_force_set_with_acceleration_refused_and_without_ignored():
    with pytest.raises(sp.SetpointError, match="FORCE_SET"):
        position(sp.POS_FORCE_SET)
    out = position(sp.POS_FORCE_SET | 64 | 128 | 256)
    assert not any(out.acceleration_valid)


@pytest.mark.parametrize("bad", [NAN, math.inf, -math.inf])
def test_non_finite_used_fields(bad):
    with pytest.raises(sp.SetpointError):
        position(0, pos=(0.0, bad, 0.0))
    with pytest.raises(sp.SetpointError):
        position(0, yaw=bad)
    with pytest.raises(sp.SetpointError):
        position(0, yaw_rate=bad)
    velocities_only = 1 | 2 | 4 | 64 | 128 | 256 | 1024 | 2048
    position(velocities_only, pos=(bad, bad, bad), acc=(bad, bad, bad), yaw=bad, yaw_rate=bad)


def attitude(mask, q=(1.0, 0.0, 0.0, 0.0), rates=(0.1, 0.2, 0.3), thrust=0.5, thrust_body=(0.0, 0.0, -0.5)):
    return sp.attitude_setpoint(mask, q, rates, thrust, np.asarray(thrust_body))


def test_every_attitude_type_mask():
    for mask in range(256):
        check_attitude_type_mask(mask)


def check_attitude_type_mask(mask):
    uses_q = not mask & 128
    rates = tuple(not mask & bit for bit in (1, 2, 4))
    thrust_body = bool(mask & 32)
    thrust = not mask & 64
    if not uses_q and not any(rates) and not thrust_body and not thrust:
        with pytest.raises(sp.SetpointError, match="ignores every field"):
            attitude(mask)
        return
    out = attitude(mask)
    assert (out.q_WB is not None) == uses_q
    assert out.omega_valid == rates
    np.testing.assert_array_equal(out.omega_B_radps, np.where(rates, [0.1, -0.2, -0.3], 0.0))
    if thrust_body:
        np.testing.assert_array_equal(out.thrust_B, [0.0, 0.0, 0.5])     # FRD up (-z) is B +z
    elif thrust:
        np.testing.assert_array_equal(out.thrust_B, [0.0, 0.0, 0.5])
    else:
        assert out.thrust_B is None


def test_attitude_quaternion_converted():
    c, s = math.cos(0.2), math.sin(0.2)
    out = attitude(7, q=(c, 0.0, s, 0.0))       # NED pitch +0.4 (nose up)
    np.testing.assert_allclose(out.q_WB, [c, 0.0, -s, 0.0])


def test_thrust_body_is_a_full_force():
    out = attitude(7 | 32, thrust_body=(0.1, 0.2, -0.3))
    np.testing.assert_allclose(out.thrust_B, [0.1, -0.2, 0.3])


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (2.0, 0.0, 0.0, 0.0), (0.9, 0.0, 0.0, 0.0), (NAN, 0, 0, 1)])
def test_non_unit_quaternions_refused(q):
    with pytest.raises(sp.SetpointError, match="quaternion"):
        attitude(7, q=q)


def test_nearly_unit_quaternion_normalised():
    out = attitude(7, q=(1.0 + 1e-5, 0.0, 0.0, 0.0))
    assert np.linalg.norm(out.q_WB) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("kwargs", [dict(thrust=1.5), dict(thrust=NAN), dict(rates=(0.0, math.inf, 0.0))])
def test_bad_thrust_and_rates(kwargs):
    with pytest.raises(sp.SetpointError):
        attitude(0, **kwargs)


@pytest.mark.parametrize("tb", [(0.0, 0.0, -1.5), (NAN, 0.0, 0.0)])
def test_bad_thrust_body(tb):
    with pytest.raises(sp.SetpointError, match="thrust_body"):
        attitude(7 | 32, thrust_body=tb)
