"""Sensor faults, lockstep: what the firmware sees of each (a silent sensor, an estimate it no
longer trusts) and what it does (refuses to arm, descends), injected as the CLI and the harness
do and over MAVLink as PX4 gates it; and the faults it cannot see, flown on."""

import math

import numpy as np
import pytest

from firmware_sim import sensors
from firmware_sim.api import EventKind, FlightMode, LandedState
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import SENSOR_FAULT_KINDS, Vehicle
from test_bridge_core import Harness, M
from test_failures import HOVER_M, fly, hovering, texts_of

SENSOR_BITS = {"gyro": M.MAV_SYS_STATUS_SENSOR_3D_GYRO, "accel": M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
               "mag": M.MAV_SYS_STATUS_SENSOR_3D_MAG, "baro": M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
               "gps": M.MAV_SYS_STATUS_SENSOR_GPS}


def test_every_sensor_and_kind_is_a_fault_kind_and_ok_clears_it():
    v = Vehicle()
    assert len(SENSOR_FAULT_KINDS) == len(sensors.SENSOR_NAMES) * len(sensors.FAULT_KINDS)
    for name in sensors.SENSOR_NAMES:
        for kind in ("off", "stuck", "garbage", "drift"):
            assert v.inject_fault(f"{name}_{kind}", 0).accepted
            assert v.faults == (f"{name}: {kind}",)
            assert v.inject_fault(f"{name}_ok", 0).accepted and v.faults == ()
    assert v.inject_fault("baro_drift", 0, 2.5).accepted and v.faults == ("baro: drift 2.5",)
    assert not v.inject_fault("gps_off", 1).accepted                   # one of each
    assert not v.inject_fault("gps_drift", 0, math.nan).accepted
    assert not v.inject_fault("lidar_off", 0).accepted


@pytest.mark.parametrize("name", sensors.SENSOR_NAMES)
def test_a_silent_sensor_refuses_arming_and_clears_its_health_bit(name):
    h = Harness(SYS_FAILURE_EN=1)
    h.step(1.5)
    assert h.vehicle.prearm_check() == ""
    unit = getattr(M, f"FAILURE_UNIT_SENSOR_{name.upper()}")
    assert h.gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, M.FAILURE_TYPE_OFF, 1).result == M.MAV_RESULT_ACCEPTED
    h.step(1.5)
    assert h.vehicle.prearm_check() == f"no data from the {name}"
    status = h.gcs.take("SYS_STATUS")[-1]
    bit = SENSOR_BITS[name]
    assert status.onboard_control_sensors_present & bit and not status.onboard_control_sensors_health & bit
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert h.gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, M.FAILURE_TYPE_OK, 0).result == M.MAV_RESULT_ACCEPTED
    h.step(1.5)
    assert h.vehicle.prearm_check() == "" and h.gcs.take("SYS_STATUS")[-1].onboard_control_sensors_health & bit


def test_sensor_failure_injection_takes_px4s_types_and_instances():
    h = Harness(SYS_FAILURE_EN=1)
    inject = (M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_BARO)
    assert h.gcs.command(*inject, M.FAILURE_TYPE_WRONG, 0).result == M.MAV_RESULT_ACCEPTED     # 0: all (one)
    assert h.vehicle.faults == ("baro: drift",)
    assert h.gcs.command(*inject, M.FAILURE_TYPE_GARBAGE, 1).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.faults == ("baro: garbage",)
    assert h.gcs.command(*inject, M.FAILURE_TYPE_STUCK, 2).result == M.MAV_RESULT_DENIED       # there is no second
    assert h.gcs.command(*inject, M.FAILURE_TYPE_SLOW, 1).result == M.MAV_RESULT_UNSUPPORTED
    assert any("fault injected: baro: garbage" in e.text for e in h.vehicle.events)


def test_gps_lost_in_a_hover_is_a_position_failsafe_and_a_landing():
    v = hovering()
    assert v.inject_fault("gps_off", 0).accepted
    fly(v, 30.0)
    lost = [t for t in texts_of(v, EventKind.FAILSAFE) if "Position estimate lost" in t]
    assert lost == ["Position estimate lost: descending"]
    # Down softly, wherever dead reckoning took it (it holds the drifting estimate's position).
    assert not v.armed and v.landed_state is LandedState.ON_GROUND and not v.commander.crashed


@pytest.mark.parametrize("kind", ["baro_drift", "mag_drift", "gyro_drift"])
def test_a_drifting_sensor_the_firmware_cannot_see_is_flown_on(kind):
    # A slow drift stays inside the estimator's gates: the vehicle flies on, honestly astray.
    v = hovering()
    assert v.inject_fault(kind, 0).accepted
    fly(v, 10.0)
    assert v.armed and v.mode is FlightMode.OFFBOARD and not v.commander.crashed
    assert texts_of(v, EventKind.FAILSAFE) == []
    assert abs(v.state["truth"]["p_W_m"][2] - HOVER_M) < 10.0


def test_sensor_faults_are_not_seen_through_the_true_state():
    # The paper's assumption (SIM_EST_TRUTH): the law flies on the plant's state, whatever the sensors say.
    v = Vehicle(ParameterTable({"SIM_EST_TRUTH": 1}))
    v.step(1000)
    v.inject_fault("gyro_garbage", 0)
    v.step(100)
    np.testing.assert_array_equal(v.state["estimate"]["omega_B_radps"], v.state["truth"]["omega_B_radps"])
