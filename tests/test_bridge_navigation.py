"""The navigator's MAVLink, through gcs_bridge.core without sockets: the commands (COMMAND_LONG and
COMMAND_INT with global frames), MANUAL_CONTROL, RC_CHANNELS_OVERRIDE, SET_POSITION_TARGET_GLOBAL_INT,
the GCS heartbeat, HOME_POSITION and BATTERY_STATUS, and PX4's answers to what is wrong."""

import math

import numpy as np
import pytest
from test_bridge_core import NAN, Harness, texts

from firmware_sim.api import FlightMode
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.mission import LocalPosition, PlanKind, Waypoint
from gcs_bridge import modes
from gcs_bridge.codec import mavlink

M = mavlink
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0
INT32_MAX = 2**31 - 1


def e7(north_m, east_m):
    lat, lon = geodetic_from_local(LAT0, LON0, north_m, -east_m)
    return round(lat * 1e7), round(lon * 1e7)


def command_int(client, command, frame, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
    client.send(M.MAVLink_command_int_message(1, 1, frame, command, 0, 0, p1, p2, p3, p4, x, y, z))
    (ack,) = client.take("COMMAND_ACK")
    return ack.result


@pytest.fixture
def flying():
    h = Harness()
    h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.api.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, ALT0 + 3.0)
    assert h.fly_until(lambda: h.vehicle.mode is FlightMode.HOLD, 20.0)
    return h


def test_do_reposition_in_command_int_global_frames_as_px4(flying):
    h = flying
    x, y = e7(10.0, 4.0)
    assert command_int(h.api, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_INT, -1, 1, 0, NAN, x, y,
                       ALT0 + 5.0) == M.MAV_RESULT_ACCEPTED
    np.testing.assert_allclose(h.vehicle.commander.reference.target_position, (10.0, -4.0, 5.0), atol=0.01)
    # INT32_MAX: no position; the altitude alone changes (QGroundControl's and MAVSDK's frames 0 and 3 too).
    assert command_int(h.api, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, -1, 1, 0, NAN, INT32_MAX,
                       INT32_MAX, ALT0 + 7.0) == M.MAV_RESULT_ACCEPTED
    np.testing.assert_allclose(h.vehicle.commander.reference.target_position, (10.0, -4.0, 7.0), atol=0.01)
    assert command_int(h.api, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_LOCAL_NED, -1, 1) == 9    # UNSUPPORTED_MAV_FRAME
    assert command_int(h.api, M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL_INT, -1, 1, 0, NAN, 0x7FF80000,
                       0x7FF80000, NAN) == M.MAV_RESULT_DENIED                            # a NaN's bits, as PX4
    assert h.api.command(M.MAV_CMD_DO_REPOSITION, -1, 0).result == M.MAV_RESULT_UNSUPPORTED   # no change-mode flag
    assert any("DO_REPOSITION: flags 0 unsupported" in t for t in texts(h.api))


def test_return_to_launch_change_speed_home_and_orbit_commands(flying):
    h = flying
    assert h.api.command(M.MAV_CMD_DO_CHANGE_SPEED, 1, 2.5, -1, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.navigator.cruise_mps == 2.5
    x, y = e7(6.0, 0.0)
    # MAVSDK's do_orbit: COMMAND_INT frame 3 with an AMSL altitude; PX4's orbit is POSCTL sub mode 1.
    assert command_int(h.api, M.MAV_CMD_DO_ORBIT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 3.0, 1.0, 0, NAN, x, y,
                       ALT0 + 3.0) == M.MAV_RESULT_ACCEPTED
    h.step(1.0)
    assert h.api.take("HEARTBEAT")[-1].custom_mode == 0x01030000
    assert h.api.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == M.MAV_RESULT_ACCEPTED
    assert "Returning to launch" in texts(h.api) and h.vehicle.mode is FlightMode.RTL
    h.step(1.0)
    assert h.api.take("HEARTBEAT")[-1].custom_mode == modes.custom_mode(FlightMode.RTL)
    # DO_SET_HOME: here (p1 = 1), or at a global position; HOME_POSITION on GET_HOME_POSITION, before the ACK.
    lat, lon = geodetic_from_local(LAT0, LON0, 2.0, 1.0)
    assert h.api.command(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, NAN, lat, lon, ALT0).result == M.MAV_RESULT_ACCEPTED
    h.api.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0))
    home, ack = h.api.take()[-2:]
    assert home.get_type() == "HOME_POSITION" and ack.get_type() == "COMMAND_ACK"
    sent_lat = float(np.float32(lat))                                               # COMMAND_LONG's float32
    assert abs(home.latitude - round(sent_lat * 1e7)) <= 1 and abs(home.altitude - round(ALT0 * 1000)) <= 1
    assert h.api.command(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, NAN, NAN, lon, ALT0).result == M.MAV_RESULT_DENIED


def test_orbit_while_disarmed_is_only_a_mode_change_as_px4():
    h = Harness()
    assert h.api.command(M.MAV_CMD_DO_ORBIT, 5.0, 2.0, 0, NAN, NAN, NAN, NAN).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.mode is FlightMode.ORBIT and not h.vehicle.armed
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Arming denied: Mode not suitable for arming" in texts(h.api)


def test_takeoff_altitude_in_a_relative_frame_is_above_home_after_home_moved():
    h = Harness()
    lat, lon = geodetic_from_local(LAT0, LON0, 0.0, 0.0)
    assert h.api.command(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, NAN, lat, lon, ALT0 + 1.5).result == M.MAV_RESULT_ACCEPTED
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert command_int(h.api, M.MAV_CMD_NAV_TAKEOFF, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, p1=NAN, p4=NAN,
                       z=2.0) == M.MAV_RESULT_ACCEPTED
    assert h.fly_until(lambda: h.vehicle.mode is FlightMode.HOLD, 20.0)
    # 2 m above a home 1.5 m above the local origin (the AMSL frame's 488 m stays the origin)
    assert h.vehicle.commander.reference.target_position[2] == pytest.approx(3.5, abs=1e-6)


def test_orbit_yaw_behaviour_not_finite_is_not_given_as_px4_reads_it(flying):
    h = flying
    orbit = h.vehicle.navigator.orbit
    assert h.api.command(M.MAV_CMD_DO_ORBIT, 3.0, 1.0, 3, NAN, NAN, NAN, NAN).result == M.MAV_RESULT_ACCEPTED
    for yaw_behaviour in (math.inf, -math.inf):
        assert h.api.command(M.MAV_CMD_DO_ORBIT, 4.0, 2.0, yaw_behaviour, NAN, NAN, NAN, NAN).result == \
            M.MAV_RESULT_ACCEPTED
        assert (orbit.radius_m, orbit.speed_mps, orbit.yaw_behaviour) == (4.0, 2.0, 3)     # along the tangent still
    assert h.vehicle.mode is FlightMode.ORBIT and h.core.stats["malformed"] == 0


def test_mission_start_arms_and_flies_the_mission_or_says_why_not():
    h = Harness()
    assert h.gcs.command(M.MAV_CMD_MISSION_START, 0, 0).result == M.MAV_RESULT_DENIED
    assert "Mission start denied! No valid mission" in texts(h.gcs) and not h.vehicle.armed
    h.vehicle.plans.replace(PlanKind.MISSION, [Waypoint(position=LocalPosition((3.0, 0.0, 2.0)))])
    assert h.gcs.command(M.MAV_CMD_MISSION_START, 1, 0).result == M.MAV_RESULT_DENIED      # no item 1
    assert h.gcs.command(M.MAV_CMD_MISSION_START, 0, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.armed and h.vehicle.mode is FlightMode.MISSION
    assert h.fly_until(lambda: h.vehicle.plans.finished, 30.0)
    assert [m.seq for m in h.gcs.take("MISSION_ITEM_REACHED")][:1] == [0]


def test_manual_control_as_px4_reads_it():
    h = Harness()
    manual = h.vehicle.navigator.manual
    h.api.send(M.MAVLink_manual_control_message(1, 500, -250, 1000, 2000, 0))     # r out of range: centred
    sticks = manual.sticks(h.vehicle.time_us)
    assert (sticks.pitch, sticks.roll, sticks.throttle, sticks.yaw) == (0.5, -0.25, 1.0, 0.0)
    h.api.send(M.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
    assert manual.sticks(h.vehicle.time_us).throttle == 0.0                          # z 500: the centre
    h.api.send(M.MAVLink_manual_control_message(2, 900, 0, 500, 0, 0))               # another system's
    assert manual.sticks(h.vehicle.time_us).pitch == 0.0
    h.vehicle.set_parameter("COM_RC_IN_MODE", 0)                                     # RC only
    h.api.send(M.MAVLink_manual_control_message(1, 900, 0, 500, 0, 0))
    assert any("Manual control refused: COM_RC_IN_MODE is 0: RC only" in t for t in texts(h.api))
    assert h.core.stats["refused_setpoints"] == 1


def test_arming_in_position_mode_with_the_throttle_up_is_refused_as_px4():
    h = Harness()
    h.api.send(M.MAVLink_manual_control_message(1, 0, 0, 900, 0, 0))               # throttle 0.8
    assert h.api.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                         modes.Px4MainMode.POSCTL).result == M.MAV_RESULT_ACCEPTED
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Arming denied: throttle above center" in texts(h.api) and not h.vehicle.armed
    h.api.send(M.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))               # centred
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED


def test_flight_information_has_px4s_times_and_flight_number(flying):
    h = flying
    info = M.MAVLINK_MSG_ID_FLIGHT_INFORMATION
    assert h.api.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, info, 1e6).result == M.MAV_RESULT_ACCEPTED   # MAVSDK's Info
    h.step(1.0)
    (flight,) = h.api.take("FLIGHT_INFORMATION")[-1:]
    # PX4 fills the *_utc fields with its boot clock [us]: MAVSDK subtracts them from time_boot_ms.
    armed_us, takeoff_us = h.vehicle.armed_time_us, h.vehicle.takeoff_time_us
    assert (flight.arming_time_utc, flight.takeoff_time_utc, flight.flight_uuid) == (armed_us, takeoff_us, 0)
    assert 0 <= armed_us < takeoff_us < flight.time_boot_ms * 1000 <= h.vehicle.time_us
    h.api.command(M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, NAN, NAN, NAN)
    assert h.fly_until(lambda: not h.vehicle.armed, 30.0)
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, info).result == M.MAV_RESULT_ACCEPTED
    (flight,) = h.api.take("FLIGHT_INFORMATION")[-1:]
    assert (flight.arming_time_utc, flight.takeoff_time_utc, flight.flight_uuid) == (0, 0, 1)   # the next flight


def test_flight_termination_as_px4_takes_it():
    h = Harness()
    assert h.api.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1).result == M.MAV_RESULT_DENIED        # not armed
    h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.api.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, ALT0 + 3.0)
    assert h.fly_until(lambda: h.vehicle.mode is FlightMode.HOLD, 20.0)
    assert h.api.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 0.4).result == M.MAV_RESULT_DENIED      # p1 <= 0.5
    assert h.api.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_DENIED   # armed
    assert h.vehicle.armed
    assert h.api.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1).result == M.MAV_RESULT_ACCEPTED
    assert not h.vehicle.armed and h.vehicle.commander.terminated
    assert "Flight termination: commanded" in texts(h.api)
    assert h.fly_until(lambda: h.vehicle.state["truth"]["p_W_m"][2] < 0.3, 5.0)               # it falls
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    h.step(1.0)
    assert h.api.take("HEARTBEAT")[-1].system_status == M.MAV_STATE_FLIGHT_TERMINATION


def test_sys_status_has_the_rc_receiver_while_sticks_are_there_and_healthy_always_as_px4():
    h = Harness()
    rc = M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    h.step(1.1)
    status = h.api.take("SYS_STATUS")[-1]
    assert not status.onboard_control_sensors_present & rc and status.onboard_control_sensors_health & rc
    for _ in range(30):                                      # a virtual joystick at 20 Hz
        h.api.send(M.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
        h.step(0.05)
    status = h.api.take("SYS_STATUS")[-1]
    assert status.onboard_control_sensors_present & status.onboard_control_sensors_enabled & rc
    assert status.onboard_control_sensors_health & rc        # MAVSDK's rc_status.is_available
    h.step(h.vehicle.params["COM_RC_LOSS_T"] + 1.0)            # the sticks stop
    assert not h.api.take("SYS_STATUS")[-1].onboard_control_sensors_present & rc


def test_rc_channels_override_is_an_rc_input_mapped_by_rc_map():
    h = Harness(COM_RC_IN_MODE=0)
    channels = [1500] * 18
    h.api.send(M.MAVLink_rc_channels_override_message(1, 1, *channels[:8], *[0] * 10))
    assert any("RC_MAP_ROLL is 0" in t for t in texts(h.api))
    for name, channel in (("ROLL", 1), ("PITCH", 2), ("THROTTLE", 3), ("YAW", 4)):
        h.vehicle.set_parameter(f"RC_MAP_{name}", channel)
    channels[:4] = (1750, 1000, 2000, 0)                                            # yaw released: centred
    h.api.send(M.MAVLink_rc_channels_override_message(1, 1, *channels[:8], *[0] * 10))
    sticks = h.vehicle.navigator.manual.sticks(h.vehicle.time_us)
    assert (sticks.roll, sticks.pitch, sticks.throttle, sticks.yaw) == (0.5, -1.0, 1.0, 0.0)
    h.vehicle.set_parameter("COM_RC_IN_MODE", 1)                                     # MAVLink only (PX4 SITL)
    h.api.send(M.MAVLink_rc_channels_override_message(1, 1, *channels[:8], *[0] * 10))
    assert any("COM_RC_IN_MODE is 1: MAVLink only" in t for t in texts(h.api))


def test_set_position_target_global_int_flies_in_offboard(flying):
    h = flying
    x, y = e7(3.0, -2.0)

    def stream(frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, alt=4.0):
        h.api.send(M.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, 0b110111111000, x, y, alt,
                                                                    0, 0, 0, 0, 0, 0, 0, 0))
    stream()
    assert h.api.command(M.MAV_CMD_DO_SET_MODE, 1, modes.Px4MainMode.OFFBOARD, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.fly_until(lambda: np.linalg.norm(h.vehicle.state["truth"]["p_W_m"] - (3.0, 2.0, 4.0)) < 0.02, 20.0,
                       stream=stream)
    stream(M.MAV_FRAME_GLOBAL_INT, ALT0 + 5.0)                                      # AMSL
    h.step(0.05)
    np.testing.assert_allclose(h.vehicle.commander.reference.target_position, (3.0, 2.0, 5.0), atol=0.01)
    stream(M.MAV_FRAME_LOCAL_NED)
    assert any("SET_POSITION_TARGET_GLOBAL_INT refused: invalid coordinate frame 1" in t for t in texts(h.api))


def test_a_gcs_heartbeat_is_the_vehicles_gcs_link():
    h = Harness()
    assert h.vehicle.navigator.failsafes.gcs_lost                                   # none yet (PX4: lost, silently)
    h.gcs.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    assert not h.vehicle.navigator.failsafes.gcs_lost
    h.api.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    h.step(2.0)                                                                     # BATTERY_STATUS: 0.5 Hz
    status = h.gcs.take("BATTERY_STATUS")[-1]
    assert status.voltages[0] == round(h.vehicle.state["battery"]["voltage_V"] * 1000) and status.charge_state == 1
    sys_status = h.gcs.take("SYS_STATUS")[-1]
    assert sys_status.onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_BATTERY
    assert sys_status.battery_remaining == math.ceil(h.vehicle.state["battery"]["remaining"] * 100)
