"""The sensors' and the estimator's MAVLink messages from `tiltquad sim` over real UDP, read by
pymavlink on the API link: what a vehicle at rest on the ground at home reads, the estimator's
flags once it has aligned, SYS_STATUS's sensor bits, and SCALED_IMU on request."""

import math
import os
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from firmware_sim.params import ParameterTable  # noqa: E402
from firmware_sim.sensors import altitude_from_pressure, pressure_from_altitude  # noqa: E402

M = mavutil.mavlink
HOME = ParameterTable()
SENSOR_BITS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
               | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS)
WANTED = ("HIGHRES_IMU", "SCALED_PRESSURE", "GPS_RAW_INT", "ESTIMATOR_STATUS", "ODOMETRY", "SYS_STATUS", "SCALED_IMU")


def collect(master, seconds):
    """Every message of the WANTED types received within `seconds` (wall), by type, in order."""
    got = {name: [] for name in WANTED}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = master.recv_match(type=list(WANTED), blocking=True, timeout=0.1)
        if msg is not None:
            got[msg.get_type()].append(msg)
    return got


def test_the_sensors_and_the_estimator_report_over_udp(tiltquad_sim):
    sim = tiltquad_sim("--speed", "2", "--status-interval", "0")
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.api_remote}", source_system=255,
                                        source_component=190)
    try:
        assert master.wait_heartbeat(timeout=30) is not None
        master.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_SCALED_IMU, 100_000,
                                     0, 0, 0, 0, 0)
        ack = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        collect(master, 1.0)                                    # past the alignment (EST_ALIGN_T, 1 s simulated)
        got = collect(master, 3.0)
    finally:
        master.close()
        code, out = sim.stop()
    assert code == 0, out
    assert all(got[name] for name in WANTED), {name: len(msgs) for name, msgs in got.items()}

    imu = got["HIGHRES_IMU"][-1]
    assert abs(imu.zacc + 9.81) < 0.7 and abs(imu.xacc) < 0.7 and abs(imu.yacc) < 0.7     # at rest: -g, FRD
    assert max(abs(imu.xgyro), abs(imu.ygyro), abs(imu.zgyro)) < 0.08
    assert abs(imu.xmag - 0.216) < 0.1 and abs(imu.zmag - 0.426) < 0.1                     # Zurich's field
    expected_hpa = pressure_from_altitude(HOME["SIM_HOME_ALT"]) / 100.0
    assert abs(imu.abs_pressure - expected_hpa) < 0.1 and abs(imu.pressure_alt - HOME["SIM_HOME_ALT"]) < 1.0
    assert all(m.fields_updated & 0x3F == 0x3F for m in got["HIGHRES_IMU"])              # IMU every message
    assert any(m.fields_updated & 0x200 for m in got["HIGHRES_IMU"])                      # the barometer at 20 Hz
    assert any(not m.fields_updated & 0x200 for m in got["HIGHRES_IMU"])                  # ... not at 50
    pressure = got["SCALED_PRESSURE"][-1]
    assert abs(altitude_from_pressure(pressure.press_abs * 100.0) - HOME["SIM_HOME_ALT"]) < 1.0

    gps = got["GPS_RAW_INT"][-1]
    assert gps.fix_type == M.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible == 10 and gps.eph == 70
    assert abs(gps.lat - round(HOME["SIM_HOME_LAT"] * 1e7)) < 100         # 1e-5 deg: about a metre
    assert abs(gps.lon - round(HOME["SIM_HOME_LON"] * 1e7)) < 150
    assert abs(gps.alt - HOME["SIM_HOME_ALT"] * 1000) < 3000 and gps.h_acc == 900

    status = got["ESTIMATOR_STATUS"][-1]
    needed = M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS
    assert status.flags & needed == needed and status.pos_horiz_ratio < 1.0 and status.pos_vert_ratio < 1.0

    odometry = got["ODOMETRY"][-1]
    assert odometry.frame_id == M.MAV_FRAME_LOCAL_NED
    assert math.dist((odometry.x, odometry.y, odometry.z), (0, 0, 0)) < 0.5
    assert abs(odometry.q[0]) > 0.99 and math.isnan(odometry.pose_covariance[0])

    sys_status = got["SYS_STATUS"][-1]
    assert sys_status.onboard_control_sensors_present & SENSOR_BITS == SENSOR_BITS
    assert sys_status.onboard_control_sensors_health & SENSOR_BITS == SENSOR_BITS

    scaled = got["SCALED_IMU"][-1]
    assert abs(scaled.zacc + 1000) < 70 and abs(scaled.xmag - 216) < 100                  # mG, mgauss
