"""The estimator the law flies on: its alignment on the ground, convergence from attitude errors,
the delayed GPS, its reactions to sensor faults, the truth path, and flights on the sensors (a
hover after take-off, the paper's square) held to measured bounds (docs/sensors.md)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.rotations import quat_to_rot, rot_to_quat, so3_exp, so3_log
from controller.trajectories import paper_simulation_2
from firmware_sim import sensors
from firmware_sim.api import FlightMode
from firmware_sim.estimator import PHASE_ALIGNING, PHASE_NAVIGATING
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from tools import paper

#: The 60 s hover after take-off holds within this of its setpoint (the issue's bound).
HOVER_BOUND_M = 0.3
#: The paper's square on the sensors, truth against reference: measured 0.22 m and 3.7 deg at the
#: default seed (docs/sensors.md); the bounds leave a margin for other seeds.
SIM2_BOUND_M, SIM2_BOUND_RAD = 0.35, math.radians(6.0)


def attitude_error_rad(q_a, q_b) -> float:
    return float(np.linalg.norm(so3_log(quat_to_rot(q_a).T @ quat_to_rot(q_b))))


def tilt_and_heading_errors_rad(q_estimate, q_true) -> tuple[float, float]:
    """The estimate's error as the angle between the body z axes and the heading error about W's z."""
    R_e, R_t = quat_to_rot(q_estimate), quat_to_rot(q_true)
    tilt = math.acos(min(1.0, R_e[:, 2] @ R_t[:, 2]))
    heading = math.atan2(R_e[1, 0], R_e[0, 0]) - math.atan2(R_t[1, 0], R_t[0, 0])
    return tilt, abs((heading + math.pi) % (2 * math.pi) - math.pi)


def test_it_aligns_at_rest_on_the_ground_before_the_law_needs_it():
    v = Vehicle(ParameterTable({"SIM_ACC_BIAS0": 0.0}))      # an accelerometer bias would show as a tilt
    s = v.state
    assert s["estimator"]["phase"] == PHASE_ALIGNING
    assert attitude_error_rad(s["estimate"]["q_WB"], s["truth"]["q_WB"]) < 0.1         # its first sample
    v.step(int(v.params["EST_ALIGN_T"] * v.tick_hz) + 1)
    assert s["estimator"]["phase"] == PHASE_NAVIGATING and s["estimator"]["status"]["aligned"]
    tilt, heading = tilt_and_heading_errors_rad(s["estimate"]["q_WB"], s["truth"]["q_WB"])
    assert tilt < math.radians(0.3) and heading < math.radians(3.0)      # a second of a 0.02 G magnetometer
    np.testing.assert_allclose(s["estimator"]["gyro_bias_B_radps"], s["sensors"]["imu"]["gyro_bias_imu_radps"],
                               atol=1e-3)
    np.testing.assert_allclose(s["estimate"]["p_W_m"], 0.0, atol=1e-6)      # the origin is where it started
    v.step(3000)
    status = s["estimator"]["status"]
    assert status["gps_fusing"] and status["baro_fusing"] and status["mag_fusing"] and status["horizontal_valid"]
    assert np.linalg.norm(s["estimate"]["p_W_m"] - s["truth"]["p_W_m"]) < 0.2


@settings(max_examples=12, deadline=None, derandomize=True, database=None)
@given(axis=st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
       angle_deg=st.floats(5.0, 60.0))
def test_the_attitude_converges_from_any_error_up_to_60_degrees(axis, angle_deg):
    # At rest a horizontal accelerometer bias and a tilt look alike: with no bias (nor its random
    # walk), and none learnt, the tilt the attitude filter settles on is the true one.
    v = Vehicle(ParameterTable({"SIM_ACC_BIAS0": 0.0, "SIM_ACC_RW": 0.0, "EST_W_ACC_BIAS": 0.0}))
    v.step(2000)
    est = v._board.state[0]["estimator"]           # the board's own record: the error is put in directly
    phi = np.array(axis) / np.linalg.norm(axis) * math.radians(angle_deg)
    est["q_WB"] = rot_to_quat(quat_to_rot(est["q_WB"].copy()) @ so3_exp(phi))
    assert attitude_error_rad(v.state["estimate"]["q_WB"], v.state["truth"]["q_WB"]) < math.radians(2)
    v.step(1)
    assert attitude_error_rad(v.state["estimate"]["q_WB"], v.state["truth"]["q_WB"]) > math.radians(angle_deg - 2)
    # Beyond EKF2_HDG_GATE the heading waits for its reset; then it rings with the gyro bias (0.1
    # rad/s, damping 0.5) for a minute or more.
    v.step(150_000)
    tilt, heading = tilt_and_heading_errors_rad(v.state["estimate"]["q_WB"], v.state["truth"]["q_WB"])
    assert tilt < math.radians(0.25) and heading < math.radians(1.5)


def airborne(altitude_m=2.0, **params):
    v = Vehicle(ParameterTable(params))
    v.step(1500)
    assert v.arm().accepted and v.takeoff(altitude_m).accepted
    for _ in range(200):
        v.step(100)
        if v.mode is FlightMode.HOLD and v.commander.reference.is_settled(v.time_us * 1e-6):
            return v                  # Hold from NAV_MC_ALT_RAD below, then at the altitude
    raise AssertionError("the take-off never completed")


def test_a_minute_of_hover_after_take_off_holds_within_30_cm_of_the_setpoint():
    v = airborne(2.5)
    setpoint = v.commander.reference.target_position.copy()
    errors, estimate_errors = [], []
    for _ in range(6000):
        v.step(10)
        errors.append(np.linalg.norm(v.state["truth"]["p_W_m"] - setpoint))
        estimate_errors.append(np.linalg.norm(v.state["estimate"]["p_W_m"] - v.state["truth"]["p_W_m"]))
    assert max(errors) < HOVER_BOUND_M, max(errors)
    assert 0.0 < np.mean(estimate_errors) < 0.1      # it flew on an estimate, not on the truth


def test_the_paper_square_on_the_sensors_tracks_within_its_measured_bound():
    runs = {state: paper.true_metrics(paper.fly(paper_simulation_2(hover_end_s=paper.HOVER_END_S), overrides))
            for state, overrides in (("truth", {}), ("sensors", {"SIM_EST_TRUTH": 0}))}
    assert runs["sensors"]["max_e_p_m"] < SIM2_BOUND_M and runs["sensors"]["max_e_R_rad"] < SIM2_BOUND_RAD
    assert runs["truth"]["max_e_p_m"] < 0.01 and runs["truth"]["max_est_p_m"] == 0.0
    assert runs["sensors"]["max_est_p_m"] > 10 * runs["truth"]["max_e_p_m"]


def square_estimate_error(**params) -> float:
    """The largest position error of the estimate over the paper's square."""
    log = paper.fly(paper_simulation_2(hover_end_s=1.0), {"SIM_EST_TRUTH": 0, **params})
    return float(np.linalg.norm(log.estimate["p_W_m"] - log.truth["p_W_m"], axis=1).max())


def test_the_gps_delay_is_compensated_against_the_past_estimate():
    right = square_estimate_error(SIM_GPS_DELAY=200.0, EKF2_GPS_DELAY=200.0)
    ignored = square_estimate_error(SIM_GPS_DELAY=200.0, EKF2_GPS_DELAY=0.0)
    assert right < 0.7 * ignored, (right, ignored)


def test_the_truth_path_flies_on_the_true_state_tick_by_tick():
    v = Vehicle(ParameterTable({"SIM_EST_TRUTH": 1}))
    v.arm()
    v.takeoff(1.0)
    for _ in range(300):
        v.step(10)
        est, truth = v.state["estimate"], v.state["truth"]
        assert np.array_equal(est["p_W_m"], truth["p_W_m"]) and np.array_equal(est["q_WB"], truth["q_WB"])
    assert v.state["estimator"]["status"]["horizontal_valid"] and v.state["sensors"]["updated"][sensors.GYRO]


def test_switching_to_the_filter_in_flight_starts_it_from_the_true_state():
    v = airborne(1.5, SIM_EST_TRUTH=1)
    v.params.set("SIM_EST_TRUTH", 0)            # the table directly: SIM_* refuses Vehicle.set_parameter in flight
    s = v.state
    assert s["estimator"]["phase"] == PHASE_NAVIGATING
    assert np.linalg.norm(s["estimate"]["p_W_m"] - s["truth"]["p_W_m"]) < 1e-9
    v.step(5000)
    assert np.linalg.norm(s["truth"]["p_W_m"] - v.commander.reference.target_position) < HOVER_BOUND_M


def inject(v, sensor, kind, value=None):
    sensors.set_sensor_fault(v._board.state[0], sensor, 0, kind, value)


def test_gps_lost_in_flight_is_flagged_and_dead_reckoning_ends_after_the_timeout():
    v = airborne()
    status = v.state["estimator"]["status"]
    assert status["gps_fusing"] and status["horizontal_valid"]
    inject(v, "gps", "off")
    v.step(1500)
    assert not status["gps_fusing"] and status["horizontal_valid"] and not v.state["sensors"]["healthy"][sensors.GPS]
    v.step(4000)
    assert not status["horizontal_valid"] and status["vertical_valid"] and status["attitude_valid"]
    inject(v, "gps", "ok")
    v.step(1500)
    assert status["gps_fusing"] and status["horizontal_valid"]


def test_garbage_gps_fails_its_gate_and_does_not_pull_the_estimate():
    v = airborne()
    inject(v, "gps", "garbage", 50.0)
    worst = 0.0
    for _ in range(40):
        v.step(100)
        worst = max(worst, np.linalg.norm(v.state["estimate"]["p_W_m"] - v.state["truth"]["p_W_m"]))
    status = v.state["estimator"]["status"]
    assert status["gps_glitch"] and status["pos_test_ratio"] > 1.0 and not status["gps_fusing"]
    assert worst < 0.5


def test_a_drifting_gps_is_followed_as_a_real_one_would_be():
    v = airborne()
    inject(v, "gps", "drift", 0.2)                  # slow enough to pass the gate: the estimate goes with it
    v.step(5000)
    offset = v.state["estimate"]["p_W_m"] - v.state["truth"]["p_W_m"]
    assert np.all(offset[:2] > 0.5) and v.state["estimator"]["status"]["gps_fusing"]     # the height: barometric


@pytest.mark.parametrize("sensor, flag", [("mag", "mag_fusing"), ("baro", "baro_fusing")])
def test_a_lost_magnetometer_or_barometer_stops_its_fusion(sensor, flag):
    v = airborne()
    status = v.state["estimator"]["status"]
    assert status[flag]
    inject(v, sensor, "off")
    v.step(2000)
    assert not status[flag] and status["attitude_valid"] and status["vertical_valid"]


def test_a_drifting_gyro_tilts_the_vehicle_that_holds_its_estimate_level():
    v = airborne()
    level = attitude_error_rad(v.state["truth"]["q_WB"], np.array([1.0, 0.0, 0.0, 0.0]))
    inject(v, "gyro", "drift", 0.05)
    v.step(3000)
    assert v.state["sensors"]["healthy"][sensors.GYRO]         # it still samples: nothing to see there
    tilted = attitude_error_rad(v.state["truth"]["q_WB"], np.array([1.0, 0.0, 0.0, 0.0]))
    believed = attitude_error_rad(v.state["estimate"]["q_WB"], np.array([1.0, 0.0, 0.0, 0.0]))
    assert level < math.radians(2.0) and tilted > math.radians(5.0) and tilted > 3.0 * believed


def test_restarting_in_the_air_resets_the_filter_to_the_true_state():
    v = Vehicle()
    trajectory = paper_simulation_2().lifted(7.0)
    v.fly_trajectory(trajectory)
    s = v.state
    assert np.linalg.norm(s["estimate"]["p_W_m"] - s["truth"]["p_W_m"]) < 1e-12
    assert attitude_error_rad(s["estimate"]["q_WB"], s["truth"]["q_WB"]) < 1e-9
    np.testing.assert_array_equal(s["estimator"]["accel_bias_B_mps2"], s["sensors"]["imu"]["accel_bias_imu_mps2"])
    v.step(2000)
    assert np.linalg.norm(s["estimate"]["p_W_m"] - s["truth"]["p_W_m"]) < 0.2
    assert s["truth"]["p_W_m"][2] > 6.5            # the barometer's reference is of where it is now


def test_restarting_after_a_calibration_seeds_the_biases_the_readings_have():
    """Calibrated (CAL_GYRO0_*OFF, a board rotation), the readings' biases are no longer the
    sensors': the restarted filter takes those of the readings, in the body frame (seeded with
    the sensors' own, it would take rates that are right for biased ones)."""
    v = Vehicle(ParameterTable({"SENS_BOARD_Z_OFF": 90.0}), system_id=5)
    gb = v.state["sensors"]["imu"]["gyro_bias_imu_radps"].copy()
    for axis, value in zip("XYZ", gb * np.array([1.0, -1.0, -1.0])):       # PX4's frame: FRD
        v.set_parameter(f"CAL_GYRO0_{axis}OFF", float(value) * 0.5)
    v.fly_trajectory(paper_simulation_2().lifted(7.0))
    s = v.state
    off = gb * 0.5
    R_B_imu = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])      # 90 deg about down: -90 about up
    np.testing.assert_allclose(s["estimator"]["gyro_bias_B_radps"], R_B_imu @ (gb - off), atol=1e-12)
    np.testing.assert_allclose(s["estimator"]["accel_bias_B_mps2"],
                               R_B_imu @ s["sensors"]["imu"]["accel_bias_imu_mps2"], atol=1e-12)
