"""firmware_sim.calibration: PX4's gyro and level calibrations on the ground, in its "[cal]" texts."""

import math

import numpy as np
import pytest

from controller.rotations import quat_to_rot, rot_to_euler_rpy
from firmware_sim.api import Outcome
from firmware_sim.pacing import run_lockstep, run_until
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle

FLU_TO_FRD = np.array([1.0, -1.0, -1.0])


def cal_texts(v):
    return [e.text for e in v.events if e.text.startswith("[cal]")]


def mean_roll_pitch_deg(v, seconds=2.0):
    samples = []
    for _ in range(int(seconds * 50)):
        run_lockstep(v, 0.02)
        samples.append(rot_to_euler_rpy(quat_to_rot(v.state["estimate"]["q_WB"].copy()))[:2])
    return np.degrees(np.mean(samples, axis=0))


def test_the_gyro_calibration_finds_the_turn_on_bias_in_px4s_frame():
    v = Vehicle(ParameterTable(), system_id=5)
    run_lockstep(v, 3.0)
    bias_frd = v.state["sensors"]["imu"]["gyro_bias_imu_radps"] * FLU_TO_FRD
    assert v.calibrate("gyro").accepted
    assert run_until(v, lambda: not v.calibration.running, 5.0)
    offsets = np.array([v.params[f"CAL_GYRO0_{a}OFF"] for a in "XYZ"])
    np.testing.assert_allclose(offsets, bias_frd, atol=3e-3)              # 100 samples of 0.011 rad/s noise
    texts = cal_texts(v)
    assert texts[0] == "[cal] calibration started: 2 gyro" and texts[-1] == "[cal] calibration done: gyro"
    assert [t for t in texts if "progress" in t] == [f"[cal] progress <{p}>" for p in range(0, 101, 10)]
    # The IMU now reads the rates less the offsets: at rest, about 0.
    readings = []
    for _ in range(200):
        run_lockstep(v, 0.005)
        readings.append(v.state["sensors"]["imu"]["gyro_B_radps"].copy())
    assert np.abs(np.mean(readings, axis=0)).max() < 3e-3 < np.abs(bias_frd).max()


@pytest.mark.parametrize("system_id", [2, 3, 5])
def test_the_level_calibration_levels_the_estimate_the_accelerometers_bias_tilted(system_id):
    v = Vehicle(ParameterTable(), system_id=system_id)
    run_lockstep(v, 10.0)
    before = mean_roll_pitch_deg(v)
    assert np.abs(before).max() > 0.7                                   # these turn-on biases tilt it
    assert v.calibrate("level").accepted
    assert run_until(v, lambda: not v.calibration.running, 2.0)
    assert cal_texts(v)[-1] == "[cal] calibration done: level"
    assert abs(v.params["SENS_BOARD_X_OFF"]) > 0.1 or abs(v.params["SENS_BOARD_Y_OFF"]) > 0.1
    run_lockstep(v, 15.0)                                              # the attitude converges (ATT_W_ACC)
    after = mean_roll_pitch_deg(v)
    assert np.abs(after).max() < 0.45 and np.abs(after).max() < np.abs(before).max() / 2


def test_a_calibration_is_refused_armed_and_holds_off_arming():
    v = Vehicle()
    run_lockstep(v, 3.0)
    assert v.calibrate("level").accepted
    assert v.calibrate("gyro").outcome is Outcome.TEMPORARILY_REJECTED               # one at a time
    result = v.arm()
    assert not result.accepted and result.reason == "Arming denied: calibrating"        # PX4's
    assert v.commander.prearm_check() == "calibrating"          # the commander's check: every arming path
    assert run_until(v, lambda: not v.calibration.running, 2.0)
    assert v.arm().accepted
    result = v.calibrate("gyro")
    assert result.outcome is Outcome.TEMPORARILY_REJECTED and result.reason == "Calibration denied: armed"
    assert not math.isnan(v.params["SENS_BOARD_X_OFF"])


def test_a_calibration_cancelled_or_rebooted_writes_nothing_and_a_silent_gyro_fails():
    v = Vehicle()
    run_lockstep(v, 3.0)
    assert v.calibrate("gyro").accepted
    run_lockstep(v, 1.0)
    v.cancel_calibration()                                   # QGroundControl's Cancel: all-zero PREFLIGHT_CALIBRATION
    run_lockstep(v, 2.0)
    assert cal_texts(v)[-1] == "[cal] calibration cancelled" and v.params["CAL_GYRO0_XOFF"] == 0.0
    assert v.calibrate("gyro").accepted
    run_lockstep(v, 1.0)
    assert v.reboot().accepted
    run_lockstep(v, 2.0)
    assert not v.calibration.running and v.params["CAL_GYRO0_XOFF"] == 0.0 and not v.state["status"]["calibrating"]
    v.inject_fault("gyro_off", 0)
    assert v.calibrate("gyro").accepted
    run_lockstep(v, 2.5)
    assert cal_texts(v)[-1] == "[cal] calibration failed: reading sensor" and v.params["CAL_GYRO0_XOFF"] == 0.0


def test_the_gyro_calibration_holds_under_a_board_rotation():
    """The offsets are the sensor's (before the board's rotation): calibrating again leaves them."""
    v = Vehicle(ParameterTable({"SENS_BOARD_Z_OFF": 90.0}), system_id=5)
    run_lockstep(v, 3.0)
    for _ in range(3):
        assert v.calibrate("gyro").accepted
        assert run_until(v, lambda: not v.calibration.running, 5.0)
    readings = []
    for _ in range(200):
        run_lockstep(v, 0.005)
        readings.append(v.state["sensors"]["imu"]["gyro_B_radps"].copy())
    assert np.abs(np.mean(readings, axis=0)).max() < 3e-3
