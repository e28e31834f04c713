"""gcs_bridge.setpoints: every type_mask combination, both frames, bad values; and how the vehicle
flies what they give (through BridgeCore, tests/test_bridge_core.py's Harness)."""

import itertools
import math

import numpy as np
import pytest

from firmware_sim.api import FlightMode, SetpointFrame
from firmware_sim.offboard import check_attitude
from firmware_sim.params import ParameterTable
from gcs_bridge import modes
from gcs_bridge import setpoints as sp
from test_bridge_core import Harness, M, position_target, texts

NAN = float("nan")
POS, VEL, ACC = (1.0, 2.0, -3.0), (0.1, -0.2, 0.3), (0.01, 0.02, -0.03)
FIELD_BITS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 1024, 2048)
PARAMS = ParameterTable()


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


def test_body_frame_as_px4_reads_it():
    # PX4's BODY_NED: no position; the velocity and the acceleration each all or none.
    out = position(0, frame=sp.MAV_FRAME_BODY_NED)
    assert out.frame is SetpointFrame.BODY and not any(out.position_valid)
    assert out.velocity_valid == out.acceleration_valid == (True, True, True)
    np.testing.assert_array_equal(out.velocity_W_mps, [0.1, 0.2, -0.3])
    np.testing.assert_array_equal(out.acceleration_W_mps2, [0.01, -0.02, 0.03])
    out = position(sp.POS_IGNORE_VZ | sp.POS_IGNORE_AX, frame=sp.MAV_FRAME_BODY_NED)
    assert not any(out.velocity_valid) and not any(out.acceleration_valid)
    out = position(0b110111111000, frame=sp.MAV_FRAME_BODY_NED)         # the position alone: nothing left
    assert not any(out.position_valid + out.velocity_valid + out.acceleration_valid)


@pytest.mark.parametrize("frame", [0, 7, 9, 12, 255])
def test_unsupported_frames(frame):
    with pytest.raises(sp.SetpointError, match="frame"):
        position(0, frame=frame)


def test_force_set_with_acceleration_refused_and_without_ignored():
    with pytest.raises(sp.SetpointError, match="FORCE_SET"):
        position(sp.POS_FORCE_SET)
    out = position(sp.POS_FORCE_SET | 64 | 128 | 256)
    assert not any(out.acceleration_valid)


@pytest.mark.parametrize("bad", [math.inf, -math.inf])
def test_infinite_used_fields_are_refused(bad):
    with pytest.raises(sp.SetpointError):
        position(0, pos=(0.0, bad, 0.0))
    with pytest.raises(sp.SetpointError):
        position(0, yaw=bad)
    with pytest.raises(sp.SetpointError):
        position(0, yaw_rate=bad)
    velocities_only = 1 | 2 | 4 | 64 | 128 | 256 | 1024 | 2048
    position(velocities_only, pos=(bad, bad, bad), acc=(bad, bad, bad), yaw=bad, yaw_rate=bad)


def test_nan_in_a_used_field_leaves_it_unset_as_px4_reads_it():
    # PX4 copies the fields into its trajectory setpoint, where NaN means "not set" (mask 0, NaN style).
    out = position(0, pos=(NAN, NAN, NAN), vel=(1.0, NAN, 0.5), acc=(NAN, NAN, NAN), yaw=NAN, yaw_rate=NAN)
    assert out.position_valid == (False, False, False) and out.velocity_valid == (True, False, True)
    assert not any(out.acceleration_valid) and out.yaw_rad is None and out.yaw_rate_radps is None
    np.testing.assert_array_equal(out.velocity_W_mps, [1.0, 0.0, -0.5])
    out = position(0, frame=sp.MAV_FRAME_BODY_NED, vel=(1.0, NAN, 0.0))        # rotated, one NaN spoils it
    assert not any(out.velocity_valid) and all(out.acceleration_valid)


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
    out = attitude(mask)
    # PX4: no attitude and not both roll and pitch rates is nothing, whatever the thrust or yaw rate.
    refusal = check_attitude(out, PARAMS)
    assert refusal.startswith("no attitude and no roll and pitch rates") == (not uses_q and not (rates[0] and rates[1]))
    assert refusal in ("", "no attitude and no roll and pitch rates: PX4 takes neither a thrust nor a yaw rate alone")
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


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (NAN, 0, 0, 1), (0.0, math.inf, 0.0, 0.0)])
def test_quaternions_without_a_direction_refused(q):
    with pytest.raises(sp.SetpointError, match="quaternion"):
        attitude(7, q=q)


@pytest.mark.parametrize("q", [(2.0, 0.0, 0.0, 0.0), (0.9, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, -3.0)])
def test_other_quaternions_are_normalised_as_px4_does(q):
    unit = tuple(np.asarray(q) / np.linalg.norm(q))
    np.testing.assert_allclose(attitude(7, q=q).q_WB, attitude(7, q=unit).q_WB, atol=1e-15)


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


# ----------------------------------------------------------------- flown, over MAVLink

VELOCITY_AND_YAW_RATE = 0b010111000111          # MAVSDK's set_velocity_ned, with a yaw rate for the yaw
ACCELERATION_ONLY = 0b110000111111              # MAVSDK's set_acceleration_ned
POSITION_ONLY = 0b110111111000


def in_offboard(h, altitude_m=2.0):
    """Harness h's vehicle hovering altitude_m up in OFFBOARD, streaming a position over the API link."""
    hold = position_target(0.0, 0.0, -altitude_m)
    h.api.send(hold)
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    ack = h.api.command(M.MAV_CMD_DO_SET_MODE, modes.MODE_FLAG_CUSTOM, modes.Px4MainMode.OFFBOARD, 0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    estimate = h.vehicle.state["estimate"]
    assert h.fly_until(lambda: abs(estimate["p_W_m"][2] - altitude_m) < 0.05
                       and np.linalg.norm(estimate["v_W_mps"]) < 0.05, 15.0, stream=lambda: h.api.send(hold))
    h.api.take()


def velocity_ned(h):
    p = h.api.take("LOCAL_POSITION_NED")[-1]
    return np.array([p.vx, p.vy, p.vz])


def test_velocities_and_yaw_rates_beyond_the_limits_are_flown_at_them_and_counted():
    """PX4 takes any finite velocity and its position controller constrains it (MPC_XY_VEL_MAX,
    MPC_Z_VEL_MAX_UP); the yaw rate here at MPC_MAN_Y_MAX. One burst, counted once."""
    h = Harness(MPC_XY_VEL_MAX=3.0)
    in_offboard(h)
    fast = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, VELOCITY_AND_YAW_RATE, 0, 0, 0,
                                                           5.0, 0.0, -5.0, 0, 0, 0, 0, 5.0)
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(fast))
    assert h.vehicle.mode is FlightMode.OFFBOARD and not texts(h.api)
    np.testing.assert_allclose(velocity_ned(h), [3.0, 0.0, -3.0], atol=0.15)
    assert h.api.take("ATTITUDE")[-1].yawspeed == pytest.approx(math.radians(150.0), abs=0.1)
    assert h.vehicle.counters["offboard_constrained"] == 1 and h.core.stats["refused_setpoints"] == 0


def test_the_position_target_echo_leaves_the_position_a_velocity_flies_unset_as_px4s():
    """PX4 streams its position setpoint: NaN, and the ignore bit, where a velocity flies the axis."""
    h = Harness()
    in_offboard(h)
    h.api.take()
    climb = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111011100, 1.0, 2.0, 0, 0, 0, -0.5,
                                                            0, 0, 0, 0, 0)          # x, y positions; vz
    h.fly_until(lambda: False, 1.0, stream=lambda: h.api.send(climb))
    echo = h.api.take("POSITION_TARGET_LOCAL_NED")[-1]
    assert echo.type_mask == 4 and math.isnan(echo.z) and echo.vz == pytest.approx(-0.5, abs=0.05)
    assert math.isfinite(echo.x) and math.isfinite(echo.y)
    h.fly_until(lambda: False, 1.0, stream=lambda: h.api.send(position_target(1.0, 2.0, -3.0)))
    echo = h.api.take("POSITION_TARGET_LOCAL_NED")[-1]
    assert echo.type_mask == 0 and all(math.isfinite(v) for v in (echo.x, echo.y, echo.z))


def test_an_acceleration_alone_integrates():
    """set_acceleration_ned(1, 0, 0) for 3 s: about 3 m/s north, as PX4's feed-forward flies it."""
    h = Harness()
    in_offboard(h)
    push = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, ACCELERATION_ONLY, 0, 0, 0, 0, 0, 0,
                                                           1.0, 0.0, 0.0, 0, 0)
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(push))
    v = velocity_ned(h)
    assert h.vehicle.mode is FlightMode.OFFBOARD
    assert 2.5 < v[0] < 3.1 and abs(v[1]) < 0.2 and abs(v[2]) < 0.2, v          # on the sensors
    assert h.vehicle.counters["offboard_constrained"] == 0


def test_nan_in_the_fields_a_mask_keeps_is_flown_as_not_set():
    """mask 0 with NaN position, a velocity and NaN yaw (a PX4/ROS habit): PX4 flies the velocity
    and holds the heading; before, the message was refused and offboard lost."""
    h = Harness()
    in_offboard(h)
    north = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, NAN, NAN, NAN, 1.0, 0.0, 0.0,
                                                            NAN, NAN, NAN, NAN, NAN)
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(north))
    assert h.vehicle.mode is FlightMode.OFFBOARD and h.core.stats["refused_setpoints"] == 0
    np.testing.assert_allclose(velocity_ned(h), [1.0, 0.0, 0.0], atol=0.1)


def test_a_turn_a_yaw_rate_streamed_stops_when_setpoints_set_neither_yaw_nor_rate():
    """PX4 reads a setpoint with yaw and yaw rate ignored as "hold the heading, turning at 0"."""
    h = Harness()
    in_offboard(h)
    turn = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, POSITION_ONLY & ~2048 | 1024,
                                                           0, 0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0.5)
    h.fly_until(lambda: False, 2.0, stream=lambda: h.api.send(turn))
    assert h.api.take("ATTITUDE")[-1].yawspeed == pytest.approx(0.5, abs=0.05)
    hold = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, POSITION_ONLY, 0, 0, -2.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)     # yaw, yaw rate ignored
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(hold))
    attitudes = h.api.take("ATTITUDE")
    assert abs(attitudes[-1].yawspeed) < 0.02
    assert abs(attitudes[-1].yaw - attitudes[-10].yaw) < 0.01          # held, not turning on


@pytest.mark.parametrize("stop", ["position", "incomplete"])
def test_a_fast_stream_and_its_stop_stay_within_the_tilt_limit_s_acceleration(stop):
    """vx = 50 streamed for 2 s, then a position where the vehicle is (or a setpoint PX4 answers
    with stop and wait): PX4 flies 12 m/s (MPC_XY_VEL_MAX) and stops within its tilt (g tan 45 deg:
    some 10 m from 12 m/s). Before, the reference leapt to 12 m/s at ~75 m/s^2, the vehicle
    overshot to 15 m/s, and the stop, at MPC_ACC_HOR, ran on 25 m (the stop and wait: 41 m)."""
    h = Harness()
    in_offboard(h)
    fast = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111000111, 0, 0, 0, 50.0, 0.0, 0.0,
                                                           0, 0, 0, 0, 0)
    truth = h.vehicle.state["truth"]
    speeds = []
    h.fly_until(lambda: speeds.append(np.linalg.norm(truth["v_W_mps"][:2])) and False, 2.0,
                stream=lambda: h.api.send(fast))
    north_m = float(h.vehicle.state["estimate"]["p_W_m"][0])
    here = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, POSITION_ONLY, north_m, 0, -2.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
    no_z = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111100111, 0, 0, 0, 0.0, 0.0, 0,
                                                           0, 0, 0, 0, 0)
    farthest = []
    h.fly_until(lambda: farthest.append(float(truth["p_W_m"][0])) and False, 10.0,
                stream=lambda: h.api.send(here if stop == "position" else no_z))
    assert max(speeds) < 12.0 * 1.05
    assert max(farthest) - north_m < 0.81 * max(speeds) ** 2 / 9.81 + 1.0        # braked at the tilt's bound
    assert h.vehicle.mode is FlightMode.OFFBOARD and np.linalg.norm(truth["v_W_mps"]) < 0.1
    if stop == "position":
        assert abs(farthest[-1] - north_m) < 0.1


@pytest.mark.parametrize("mask, fields, why", [
    (0b110111100111, (0, 0, 0, 1.0, 0, 0), "nothing set on z"),          # vx, vy: no z at all
    (0b110111111110, (5.0, 0, -2.0, 0, 0, 0), "nothing set on y and z"),  # x alone
    (0b110111101010, (5.0, 0, -2.0, 0, 0.0, 0), "a position on x without y"),    # x, z positions, vy
])
def test_a_setpoint_px4_s_position_controller_cannot_fly_stops_the_vehicle_and_waits(mask, fields, why):
    """PX4 (PositionControl::_inputValid) flies its failsafe setpoint instead: stop and wait, in
    OFFBOARD, the stream still the proof of life."""
    h = Harness()
    in_offboard(h)
    start = h.vehicle.state["reference"]["p_W_m"].copy()
    partial = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, mask, *fields[:3], *fields[3:],
                                                              0, 0, 0, 0, 0)
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(partial))
    assert h.vehicle.mode is FlightMode.OFFBOARD and h.core.stats["refused_setpoints"] == 0
    assert np.linalg.norm(h.vehicle.state["reference"]["p_W_m"] - start) < 0.01        # held where it was
    assert np.linalg.norm(h.vehicle.state["truth"]["v_W_mps"]) < 0.1
    said = [t for t in texts(h.api) if t.startswith("Offboard setpoint:")]
    assert said == [f"Offboard setpoint: {why}: stop and wait"]


def test_a_turn_to_an_earlier_yaw_stops_when_setpoints_set_neither_yaw_nor_rate():
    """PX4 holds the yaw the vehicle has (not the one an earlier setpoint asked for)."""
    h = Harness()
    in_offboard(h)
    h.fly_until(lambda: False, 0.3, stream=lambda: h.api.send(position_target(0.0, 0.0, -2.0, yaw=3.0)))
    turning = h.api.take("ATTITUDE")[-1].yaw
    assert 0.02 < turning < 1.5                                                   # on its way to 3 rad
    no_yaw = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, POSITION_ONLY, 0, 0, -2.0,
                                                             0, 0, 0, 0, 0, 0, 0, 0)
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(no_yaw))
    stopped = h.api.take("ATTITUDE")[-1].yaw
    assert turning < stopped < 2.5                                                # braked, not gone on
    h.fly_until(lambda: False, 2.0, stream=lambda: h.api.send(no_yaw))
    assert h.api.take("ATTITUDE")[-1].yaw == pytest.approx(stopped, abs=0.02)     # and held there


def test_an_attitude_target_is_taken_up_at_once_within_px4_s_rate_limits():
    """PX4's attitude loop takes a 10 deg roll in about 0.3 s and turns no faster than
    MC_*RATE_MAX; a planned turn at REF_ANGVEL_MAX took 1.15 s for the roll."""
    h = Harness()
    in_offboard(h)
    hold = position_target(0.0, 0.0, -2.0)

    def roll_to(deg):
        half = math.radians(deg) / 2
        return M.MAVLink_set_attitude_target_message(0, 1, 1, 0b01000111, [math.cos(half), math.sin(half), 0, 0],
                                                     0, 0, 0, 0)
    ref = h.vehicle.state["reference"]
    rates = []

    def both():
        h.api.send(hold)
        h.api.send(roll_to(10.0))
        rates.append(float(np.linalg.norm(ref["omega_D_radps"])))
    roll_deg = [0.0]

    def rolled() -> bool:
        attitudes = h.api.take("ATTITUDE")
        if attitudes:
            roll_deg[0] = math.degrees(attitudes[-1].roll)
        return abs(roll_deg[0] - 10.0) < 1.0
    start = h.vehicle.time_us
    assert h.fly_until(rolled, 3.0, stream=both)
    assert (h.vehicle.time_us - start) * 1e-6 < 0.8                              # simulated seconds
    flip = M.MAVLink_set_attitude_target_message(0, 1, 1, 0b01000111, [0, 0, 0, 1], 0, 0, 0, 0)   # yaw 180 deg
    h.fly_until(lambda: False, 3.0, stream=lambda: (h.api.send(hold), h.api.send(flip),
                                                    rates.append(float(np.linalg.norm(ref["omega_D_radps"])))))
    assert max(rates) < math.radians(200.0) * 1.05                             # MC_YAWRATE_MAX, a few % over
    assert abs(abs(h.api.take("ATTITUDE")[-1].yaw) - math.pi) < 0.05


def test_a_body_frame_position_is_no_setpoint():
    """PX4 drops the position of BODY_NED: "1 m forward" streamed is refused, and nothing runs away."""
    h = Harness()
    in_offboard(h)
    start = h.vehicle.state["estimate"]["p_W_m"].copy()
    forward = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, sp.MAV_FRAME_BODY_NED, POSITION_ONLY,
                                                              1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    h.fly_until(lambda: False, 3.0, stream=lambda: h.api.send(forward))
    assert "Setpoint refused: invalid, missing position, velocity or acceleration" in texts(h.api)
    assert h.core.stats["refused_setpoints"] == 60
    assert h.vehicle.mode is FlightMode.HOLD                    # no proof of life: offboard lost
    assert np.linalg.norm(h.vehicle.state["estimate"]["p_W_m"] - start) < 0.2
