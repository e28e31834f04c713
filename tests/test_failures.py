"""Failures, lockstep: a rotor lost at a 5 m hover (three-rotor flight, then a landing), crashes
(a dive into the ground, two rotors out, a rotor out with reallocation off), the reboot that
clears them, failure injection over MAVLink as PX4 gates it, a state the tick cannot take, and
random fault sequences that never stop the emulator."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.rotations import quat_to_rot, tilt_angle
from firmware_sim import board, estimator
from firmware_sim.api import EventKind, FlightMode, LandedState, PositionSetpoint, Severity
from firmware_sim.board import Board
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import SENSOR_FAULT_KINDS, Vehicle
from test_bridge_core import Harness, M, texts

HOVER_M = 5.0
HOLD = PositionSetpoint(position_W_m=np.array([0.0, 0.0, HOVER_M]), position_valid=(True, True, True), yaw_rad=0.0)
DIVE = PositionSetpoint(velocity_W_mps=np.array([0.0, 0.0, -4.0]), velocity_valid=(True, True, True), yaw_rad=0.0)


def hovering(**params) -> Vehicle:
    """A vehicle in OFFBOARD at HOVER_M, the hold setpoint streamed at 50 Hz, 10 s after arming."""
    v = Vehicle(ParameterTable(params))
    v.set_position_setpoint(HOLD)
    assert v.set_mode(FlightMode.OFFBOARD).accepted and v.arm().accepted
    fly(v, 10.0)
    assert abs(v.state["truth"]["p_W_m"][2] - HOVER_M) < 0.3          # on the sensors: their noise and drift
    return v


def fly(v: Vehicle, seconds: float, setpoint: PositionSetpoint | None = HOLD, each=None) -> None:
    """Step, sending `setpoint` every 20 ms (None: nothing), calling each() after every 20 ms."""
    for _ in range(int(round(seconds / 0.02))):
        if setpoint is not None:
            v.set_position_setpoint(setpoint)
        v.step(20)
        if each is not None:
            each()


def attitude_error_deg(v: Vehicle, R_target: np.ndarray) -> float:
    R = quat_to_rot(v.state["truth"]["q_WB"].copy())
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R_target.T @ R) - 1.0) / 2.0))))


def texts_of(v: Vehicle, kind: EventKind) -> list[str]:
    return [e.text for e in v.events if e.kind is kind]


def test_a_lost_rotor_at_a_hover_flies_on_three_then_lands_upright():
    v = hovering()
    v.inject_fault("motor_stop", 3)
    position_error, attitude_error = [], []
    started_us = v.time_us

    def watch():
        position_error.append(float(np.linalg.norm(v.state["truth"]["p_W_m"] - HOLD.position_W_m)))
        # against what the vehicle can reach: its heading with the three-rotor tilt
        attitude_error.append(attitude_error_deg(v, v.commander.reference.target_orientation))

    fly(v, 8.0, each=watch)
    assert any("Rotor 4 failed" in t and "three rotors" in t for t in texts_of(v, EventKind.FAILSAFE))
    tilt = v.commander.reference.tilt_constraint
    assert tilt is not None and 2.0 < math.degrees(math.acos(tilt[2, 2])) < 5.0
    assert v.mode is FlightMode.OFFBOARD and v.armed and v.failsafe          # COM_ACT_FAIL_ACT 0: carries on
    assert max(position_error) < 0.5, max(position_error)
    settled = attitude_error[int(1.5 / 0.02):]                               # after the arm's swing
    assert max(settled) < 5.0 and max(attitude_error) < 20.0, (max(settled), max(attitude_error))
    assert v.state["control"]["rotor_locked"].tolist() == [0, 0, 0, 1]
    assert (v.time_us - started_us) == 8_000_000

    assert v.land().accepted
    touchdown = []

    def watch_touchdown():
        truth = v.state["truth"]
        if truth["on_ground"] and not touchdown:
            touchdown.append((-truth["v_W_mps"][2], math.degrees(tilt_angle(truth["q_WB"].copy()))))

    fly(v, 30.0, setpoint=None, each=watch_touchdown)
    speed_mps, tilt_deg = touchdown[0]
    assert speed_mps < 1.0 and tilt_deg < 10.0, touchdown
    assert not v.armed and not v.commander.crashed and v.landed_state is LandedState.ON_GROUND
    assert math.degrees(tilt_angle(v.state["truth"]["q_WB"].copy())) < 1.0     # on its four feet
    assert EventKind.LANDED in {e.kind for e in v.events}


def crash_checks(v: Vehicle) -> None:
    """Crashed, disarmed, said so at EMERGENCY, the heartbeat's status set, arming refused."""
    assert v.commander.crashed and not v.armed
    crash = [e for e in v.events if e.kind is EventKind.CRASH]
    assert crash and crash[0].severity is Severity.EMERGENCY and crash[0].text.startswith("Crash detected")
    assert v.state["status"]["crashed"] == 1
    refused = v.arm()
    assert not refused.accepted and "crashed" in refused.reason and "REBOOT" in refused.reason


def test_a_dive_into_the_ground_is_a_crash_not_a_landing():
    v = hovering(MPC_Z_VEL_MAX_DN=4.0)                            # DIVE's speed, not PX4's default 1.5 m/s
    fly(v, 5.0, setpoint=DIVE)
    crash_checks(v)
    assert "impact" in texts_of(v, EventKind.CRASH)[0]
    assert EventKind.LANDED not in {e.kind for e in v.events}
    fly(v, 3.0, setpoint=None)                                   # at rest, the estimate astray after the impact
    assert v.reboot().accepted and not v.commander.crashed and v.prearm_check() == ""
    assert v.state["estimator"]["phase"] == estimator.PHASE_ALIGNING       # the firmware's estimator restarts
    fly(v, 2.0, setpoint=None)
    assert v.state["estimator"]["phase"] == estimator.PHASE_NAVIGATING
    assert np.linalg.norm(v.state["estimate"]["p_W_m"] - v.state["truth"]["p_W_m"]) < 1.0


def test_the_crash_check_feels_an_impact_only_through_the_accelerometer():
    """The board has no other sense of the ride: with the accelerometer stuck at its last reading,
    the same dive into the ground is no impact to it."""
    v = hovering(MPC_Z_VEL_MAX_DN=4.0)
    assert v.inject_fault("accel_stuck", 0).accepted
    fly(v, 5.0, setpoint=DIVE)
    assert v.state["truth"]["on_ground"] and max(abs(v.state["truth"]["p_W_m"][:2])) < 5.0     # it did hit
    assert not any("impact" in t for t in texts_of(v, EventKind.CRASH))


def test_a_falling_vehicle_may_not_arm_and_the_commander_knows_it_from_the_estimate():
    """Disarmed by force in the air it falls; the commander (which reads the estimate, never the
    simulated vehicle) refuses to arm while the estimate moves, and reports it on the ground."""
    v = hovering()
    assert v.disarm(force=True).accepted and not v.in_air
    v.step(300)
    speed = float(np.linalg.norm(v.state["estimate"]["v_W_mps"]))
    assert speed > 1.0 and not v.state["truth"]["on_ground"]
    refused = v.arm()
    assert not refused.accepted and "not at rest: moving at" in refused.reason
    # Rebooted in the fall, the estimator aligns (its speed held at 0): the accelerometer says why.
    assert v.reboot().accepted
    v.step(20)
    assert np.linalg.norm(v.state["estimate"]["v_W_mps"]) == 0.0 and not v.state["truth"]["on_ground"]
    refused = v.arm()
    assert not refused.accepted and "Accel Range, hold still on arming" in refused.reason


def test_two_adjacent_rotors_out_the_vehicle_says_so_falls_and_crashes():
    v = hovering()
    v.inject_fault("motor_stop", 3)
    v.inject_fault("motor_stop", 0)
    fly(v, 6.0)
    assert any("2 rotors out" in t for t in texts_of(v, EventKind.FAILSAFE))
    crash_checks(v)
    assert v.reboot().accepted
    assert "rotor 1: stopped" in v.prearm_check()                  # the hardware is still broken


def test_a_lost_rotor_with_reallocation_off_falls_and_crashes():
    v = hovering(CA_FAILURE_MODE=0)
    v.inject_fault("motor_stop", 3)
    fly(v, 6.0)
    assert any("not compensated" in t for t in texts_of(v, EventKind.FAILSAFE))
    crash_checks(v)


def test_a_stuck_rotor_and_a_stuck_servo_are_flown_around():
    v = hovering()
    v.inject_fault("motor_stuck", 1)
    fly(v, 0.5)
    v.set_position_setpoint(PositionSetpoint(position_W_m=np.array([1.0, 0.0, HOVER_M]),
                                             position_valid=(True, True, True), yaw_rad=0.0))
    fly(v, 0.5, setpoint=None)
    v.inject_fault("servo_stuck", 2)
    target = PositionSetpoint(position_W_m=np.array([1.0, -1.0, HOVER_M]), position_valid=(True, True, True),
                              yaw_rad=0.0)
    fly(v, 12.0, setpoint=target)
    failed = texts_of(v, EventKind.FAILSAFE)
    assert any("Rotor 2 failed" in t and "without it" in t for t in failed), failed
    assert np.linalg.norm(v.state["truth"]["p_W_m"] - target.position_W_m) < 0.3    # on the sensors
    assert v.armed and not v.commander.crashed


def test_inject_failure_is_gated_by_sys_failure_en_and_takes_px4s_instances():
    assert Harness().vehicle.params["SYS_FAILURE_EN"] == 1        # PX4 SITL's: MAVSDK's Failure works at once
    h = Harness(SYS_FAILURE_EN=0)                                  # PX4's firmware default
    inject = (M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF)
    assert h.gcs.command(*inject, 4).result == M.MAV_RESULT_DENIED
    assert any("SYS_FAILURE_EN" in t for t in texts(h.gcs)) and h.vehicle.faults == ()
    h.vehicle.set_parameter("SYS_FAILURE_EN", 1)
    assert h.gcs.command(*inject, 4).result == M.MAV_RESULT_ACCEPTED         # 1-based: rotor 4
    assert h.vehicle.faults == ("rotor 4: stopped",)
    assert h.gcs.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OK,
                         0).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.faults == ()
    assert h.gcs.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_SERVO, M.FAILURE_TYPE_SLOW,
                         0).result == M.MAV_RESULT_ACCEPTED                     # 0: every instance
    assert len(h.vehicle.faults) == 4 and all("slow" in f for f in h.vehicle.faults)
    assert h.gcs.command(*inject, 9).result == M.MAV_RESULT_DENIED
    assert h.gcs.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_INTERMITTENT,
                         1).result == M.MAV_RESULT_UNSUPPORTED


def test_inject_failure_empties_the_battery_as_px4_sitls_simulator():
    h = Harness()
    battery = (M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_BATTERY)
    assert h.gcs.command(*battery, M.FAILURE_TYPE_OFF, 1).result == M.MAV_RESULT_UNSUPPORTED    # instance 0 only
    assert h.gcs.command(*battery, M.FAILURE_TYPE_STUCK, 0).result == M.MAV_RESULT_UNSUPPORTED
    assert h.gcs.command(*battery, M.FAILURE_TYPE_OFF, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.faults == ("battery: read empty",)
    h.step(1.5)
    status = h.gcs.take("SYS_STATUS")[-1]
    empty_mV = round(4 * h.vehicle.params["BAT1_V_EMPTY"] * 1000)
    assert status.battery_remaining == 0 and status.voltage_battery == empty_mV
    assert h.gcs.command(*battery, M.FAILURE_TYPE_OK, 0).result == M.MAV_RESULT_ACCEPTED
    h.step(1.5)
    assert h.vehicle.faults == () and h.gcs.take("SYS_STATUS")[-1].battery_remaining == 100


def test_a_failed_rotor_clears_the_motor_outputs_health_bit():
    h = Harness(SYS_FAILURE_EN=1)
    v = h.vehicle
    hold = lambda: v.set_position_setpoint(HOLD)                      # noqa: E731
    hold()
    v.set_mode(FlightMode.OFFBOARD)
    v.arm()
    assert h.fly_until(lambda: v.state["truth"]["p_W_m"][2] > 4.0, 20.0, stream=hold)
    h.step(1.5)
    bit = M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert h.gcs.take("SYS_STATUS")[-1].onboard_control_sensors_health & bit
    assert h.gcs.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF,
                         4).result == M.MAV_RESULT_ACCEPTED
    assert h.fly_until(lambda: v.state["fd"]["rotor_failed"][3], 2.0, stream=hold)
    h.fly_until(lambda: False, 1.5, stream=hold)
    status = h.gcs.take("SYS_STATUS")[-1]
    assert status.onboard_control_sensors_present & bit and not status.onboard_control_sensors_health & bit


def test_a_crash_shows_in_the_heartbeat_and_a_reboot_over_mavlink_clears_it():
    h = Harness()
    v = h.vehicle
    v.set_position_setpoint(HOLD)
    v.set_mode(FlightMode.OFFBOARD)
    v.arm()
    h.fly_until(lambda: v.state["truth"]["p_W_m"][2] > 3.0, 15.0, stream=lambda: v.set_position_setpoint(HOLD))
    assert h.fly_until(lambda: v.commander.crashed, 5.0, stream=lambda: v.set_position_setpoint(DIVE))
    h.step(1.5)
    status = {m.system_status for m in h.gcs.take("HEARTBEAT")[-2:]}
    assert status == {M.MAV_STATE_EMERGENCY}
    assert any(t.startswith("Crash detected") for t in texts(h.gcs))
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert h.gcs.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 2).result == M.MAV_RESULT_DENIED     # no shut-down
    assert h.gcs.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0).result == M.MAV_RESULT_ACCEPTED   # PX4: nothing
    assert v.commander.crashed
    assert h.gcs.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_ACCEPTED
    h.step(1.5)
    assert h.gcs.take("HEARTBEAT")[-1].system_status == M.MAV_STATE_STANDBY
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED


def test_a_plant_state_out_of_range_is_held_counted_and_terminates_the_flight():
    v = hovering()
    # A numerical blow-up, as a broken model would give: the plant's state stops being finite.
    v._board.state[0]["truth"]["omega_B_radps"][0] = math.nan
    v.step(1)
    truth = v.state["truth"]
    assert v.state["counters"]["plant_invalid"] == 1
    assert np.all(np.isfinite(truth["p_W_m"])) and np.all(truth["omega_B_radps"] == 0.0)
    fly(v, 0.1)
    assert v.commander.terminated and not v.armed and v.state["status"]["terminated"] == 1
    assert any("Flight termination" in t for t in texts_of(v, EventKind.FAILSAFE))
    fly(v, 3.0)                                            # it falls, and the emulator goes on
    assert v.time_us > 13_000_000 and np.all(np.isfinite(v.state["truth"]["p_W_m"]))


def test_a_law_output_that_is_not_finite_is_held_by_the_tick():
    b = Board(ParameterTable())
    s = b.state[0]
    s["drive"]["mode"] = board.DRIVE_LAW
    s["control"]["w"] = [122500.0, -122500.0, 122500.0, -122500.0]
    w_before = s["control"]["w"].copy()
    s["estimate"]["p_W_m"][0] = math.nan                  # the next tick's estimate is the plant's again
    program = Vehicle().commander.reference.program
    assert b.run(program, 1) == 1
    assert s["counters"]["control_invalid"] == 1
    np.testing.assert_array_equal(s["control"]["w"], w_before)      # held
    assert b.run(program, 5) == 5 and s["counters"]["control_invalid"] == 1
    assert np.all(np.isfinite(s["control"]["w"]))


FAULTS = st.sampled_from(("motor_stop", "motor_stuck", "thrust_scale", "servo_stuck", "servo_slow", "clear",
                          "gyro_garbage", "accel_stuck", "mag_drift", "baro_off", "gps_garbage"))


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(st.lists(st.tuples(st.floats(0.0, 4.0), FAULTS, st.integers(0, 3), st.floats(0.0, 1.0)), max_size=6),
       st.sampled_from((HOLD, DIVE)))
def test_random_fault_sequences_never_stop_the_emulator(faults, setpoint):
    """Whatever breaks and whenever: the ticks run, the state stays finite, the vehicle answers."""
    v = hovering()
    pending = sorted(faults)
    t0 = v.time_us * 1e-6
    for _ in range(300):
        while pending and v.time_us * 1e-6 - t0 >= pending[0][0]:
            _, kind, index, value = pending.pop(0)
            v.inject_fault(kind, 0 if kind in SENSOR_FAULT_KINDS else index,
                           value if kind in ("thrust_scale", "servo_slow") else None)
        v.set_position_setpoint(setpoint)
        v.step(20)
    s = v.state
    for field in ("p_W_m", "v_W_mps", "q_WB", "omega_B_radps"):
        assert np.all(np.isfinite(s["truth"][field])), field
    assert s["time_us"] == 16_000_000
    assert v.set_mode(FlightMode.HOLD).accepted
    assert v.disarm(force=True).accepted and not v.armed


def test_an_imu_that_keeps_clipping_is_said_as_px4_says_it():
    """VehicleIMU's notice: more than 1000 clipped axis samples since the last, at most every 3 s
    and not in the first 3 s after the boot (a reboot too); for the gyro and the accelerometer
    apart; none with SENS_IMU_CLPNOTI = 0."""
    from firmware_sim.failures import FailureMonitor
    from firmware_sim.state import BOARD_STATE
    params = ParameterTable()
    state = np.zeros(1, BOARD_STATE)[0]
    monitor = FailureMonitor(params, state, lambda: None)
    accel, gyro = state["sensors"]["imu"]["accel_clips"], state["sensors"]["imu"]["gyro_clips"]
    accel[2] = 5000
    assert monitor.clipping(3_000_000) == []                                       # the boot's 3 s
    accel[2] = 1000
    monitor.reset(10_000_000)                                                      # a reboot at 10 s
    accel[2] = 2000
    assert monitor.clipping(13_000_000) == []                                      # exactly 1000 more
    accel[2], gyro[0] = 2001, 700
    assert monitor.clipping(13_000_000) == []                                      # the reboot's 3 s
    assert monitor.clipping(13_000_001) == ["Accel 0 clipping, not safe to fly!"]
    accel[0], gyro[1] = 3000, 400
    assert monitor.clipping(16_000_000) == ["Gyro 0 clipping, not safe to fly!"]   # the accel's: not yet 3 s
    assert monitor.clipping(16_000_002) == ["Accel 0 clipping, not safe to fly!"]
    params.set("SENS_IMU_CLPNOTI", 0)
    accel[1] = 10_000
    assert monitor.clipping(30_000_000) == []


def test_an_accelerometer_clipping_on_the_ground_is_said_critically():
    """A range just above gravity and noise that crosses it: the vehicle says so, as a critical event."""
    v = Vehicle(ParameterTable({"SIM_ACC_RANGE": 10.0, "SIM_ACC_NOISE": 0.03}))
    v.step(8 * v.tick_hz)
    said = [e for e in v.events if e.text == "Accel 0 clipping, not safe to fly!"]
    assert said and all(e.severity is Severity.CRITICAL and e.kind is EventKind.FAULT for e in said)
    assert v.state["sensors"]["imu"]["accel_clips"][2] > 1000
