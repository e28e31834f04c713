"""The streamed messages of the sensors and the estimator, compiled: their payloads from the state.

As PX4 fills them: HIGHRES_IMU and SCALED_IMU the IMU, magnetometer and barometer readings
(fields_updated: what sampled since the last HIGHRES_IMU), SCALED_PRESSURE the barometer,
GPS_RAW_INT the receiver's last delivered sample (no GPS for a second: fix NO_GPS and the
"unknown" values), ESTIMATOR_STATUS the estimator's flags, test ratios and accuracies, ODOMETRY
the estimate (pose and velocity in local NED, rates in FRD). SYS_STATUS's sensor bits:
sensor_bits. gcs_bridge.streams frames them with the others; the scalar helpers here serve both.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_sim.failure_detector import any_failed
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.sensors import ACCEL, BARO, GPS, GYRO, MAG, STANDARD_GRAVITY_MPS2
from gcs_bridge import frames
from gcs_bridge.codec import mavlink as M

# MAV_SYS_STATUS_SENSOR bits.
SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG, SENSOR_ABS_PRESSURE, SENSOR_GPS = 0x1, 0x2, 0x4, 0x8, 0x20
SENSOR_RATE_CONTROL, SENSOR_ATTITUDE, SENSOR_YAW, SENSOR_Z, SENSOR_XY = 0x400, 0x800, 0x1000, 0x2000, 0x4000
SENSOR_MOTOR_OUTPUTS, SENSOR_RC_RECEIVER, SENSOR_AHRS = 0x8000, 0x10000, 0x200000
SENSOR_BATTERY, SENSOR_PREARM_CHECK = 0x2000000, 0x10000000
#: The bit of each sensor (firmware_sim.sensors' codes).
SENSOR_BIT = (SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG, SENSOR_ABS_PRESSURE, SENSOR_GPS)
#: The controls the firmware always has; the estimate's say whether they are healthy.
CONTROLS = (SENSOR_RATE_CONTROL | SENSOR_ATTITUDE | SENSOR_YAW | SENSOR_Z | SENSOR_XY | SENSOR_AHRS
            | SENSOR_MOTOR_OUTPUTS)

#: HIGHRES_IMU fields_updated: accelerometer, gyro, magnetometer, barometer (pressure, altitude,
#: temperature).
UPDATED_ACCEL, UPDATED_GYRO, UPDATED_MAG, UPDATED_BARO = 0x7, 0x38, 0x1C0, 0x200 | 0x800 | 0x1000
NO_GPS_AFTER_US = 1_000_000            # PX4's GPS_RAW_INT: no sample for this long is no GPS
UINT16_UNKNOWN, UINT8_UNKNOWN = 0xFFFF, 0xFF
MAV_FRAME_LOCAL_NED = M.MAV_FRAME_LOCAL_NED
MAV_ESTIMATOR_TYPE_AUTOPILOT = M.MAV_ESTIMATOR_TYPE_AUTOPILOT
FLAG_ATTITUDE, FLAG_GPS_GLITCH = M.ESTIMATOR_ATTITUDE, M.ESTIMATOR_GPS_GLITCH
FLAGS_HORIZONTAL = M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_POS_HORIZ_REL | M.ESTIMATOR_PRED_POS_HORIZ_REL
FLAGS_ABSOLUTE = M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_PRED_POS_HORIZ_ABS
FLAGS_VERTICAL = M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_VERT_ABS
PA_PER_HPA = 100.0


@njit(cache=True)
def time_boot_ms(s) -> int:
    return (s["time_us"] // 1000) & 0xFFFFFFFF


@njit(cache=True)
def rounded(value: float, low: int, high: int) -> int:
    """value rounded to an integer field's range [low, high]."""
    return max(low, min(high, int(np.rint(value))))


@njit(cache=True)
def int16(value: float) -> int:
    """value rounded to an int16 field's range."""
    return rounded(value, -32768, 32767)


@njit(cache=True)
def _centi(value: float) -> int:
    """A temperature [degC] in cdegC (int16)."""
    return int16(value * 100.0)


@njit(cache=True)
def highres_imu(s, cfg, out) -> None:
    sen = s["sensors"]
    acc, gyro = frames.frd_from_body(sen["imu"]["accel_B_mps2"]), frames.frd_from_body(sen["imu"]["gyro_B_radps"])
    mag, baro = frames.frd_from_body(sen["mag_B_gauss"]), sen["baro"]
    out["time_usec"] = s["time_us"]
    out["xacc"], out["yacc"], out["zacc"] = acc[0], acc[1], acc[2]
    out["xgyro"], out["ygyro"], out["zgyro"] = gyro[0], gyro[1], gyro[2]
    out["xmag"], out["ymag"], out["zmag"] = mag[0], mag[1], mag[2]
    out["abs_pressure"] = baro["pressure_Pa"] / PA_PER_HPA
    out["diff_pressure"] = 0.0
    out["pressure_alt"] = baro["pressure_alt_m"]
    out["temperature"] = baro["temperature_degC"]
    since, taken = cfg["highres_since_us"], sen["sample_us"]
    bits = 0
    for code, bit in ((ACCEL, UPDATED_ACCEL), (GYRO, UPDATED_GYRO), (MAG, UPDATED_MAG), (BARO, UPDATED_BARO)):
        if taken[code] > since:
            bits |= bit
    out["fields_updated"] = bits
    cfg["highres_since_us"] = s["time_us"]
    out["id"] = 0


@njit(cache=True)
def scaled_imu(s, cfg, out) -> None:
    sen = s["sensors"]
    acc, gyro = frames.frd_from_body(sen["imu"]["accel_B_mps2"]), frames.frd_from_body(sen["imu"]["gyro_B_radps"])
    mag = frames.frd_from_body(sen["mag_B_gauss"])
    g_milli = 1000.0 / STANDARD_GRAVITY_MPS2
    out["time_boot_ms"] = time_boot_ms(s)
    out["xacc"], out["yacc"], out["zacc"] = int16(acc[0] * g_milli), int16(acc[1] * g_milli), int16(acc[2] * g_milli)
    out["xgyro"], out["ygyro"], out["zgyro"] = int16(gyro[0] * 1000.0), int16(gyro[1] * 1000.0), int16(gyro[2] * 1000.0)
    out["xmag"], out["ymag"], out["zmag"] = int16(mag[0] * 1000.0), int16(mag[1] * 1000.0), int16(mag[2] * 1000.0)
    out["temperature"] = _centi(sen["baro"]["temperature_degC"])


@njit(cache=True)
def scaled_pressure(s, cfg, out) -> None:
    baro = s["sensors"]["baro"]
    out["time_boot_ms"] = time_boot_ms(s)
    out["press_abs"] = baro["pressure_Pa"] / PA_PER_HPA
    out["press_diff"] = 0.0
    out["temperature"] = _centi(baro["temperature_degC"])
    out["temperature_press_diff"] = 0


@njit(cache=True)
def gps_raw_int(s, cfg, out) -> None:
    """The receiver's last sample: position projected around home, DOPs x 100, accuracies [mm]."""
    sen = s["sensors"]
    gps = sen["gps"]
    if s["time_us"] - sen["sample_us"][GPS] > NO_GPS_AFTER_US:
        out["time_usec"] = 0
        out["fix_type"] = 0                                # GPS_FIX_TYPE_NO_GPS
        out["lat"] = out["lon"] = out["alt"] = out["alt_ellipsoid"] = 0
        out["eph"] = out["epv"] = out["vel"] = out["cog"] = UINT16_UNKNOWN
        out["satellites_visible"] = UINT8_UNKNOWN
        out["h_acc"] = out["v_acc"] = out["vel_acc"] = out["hdg_acc"] = 0
        out["yaw"] = 0
        return
    out["time_usec"] = sen["sample_us"][GPS]
    p, v = frames.ned_from_world(gps["p_W_m"]), frames.ned_from_world(gps["v_W_mps"])
    lat_deg, lon_deg = geodetic_from_local(cfg["home_lat_deg"], cfg["home_lon_deg"], gps["p_W_m"][0], gps["p_W_m"][1])
    out["fix_type"] = gps["fix_type"]
    out["lat"], out["lon"] = int(np.rint(lat_deg * 1e7)), int(np.rint(lon_deg * 1e7))
    out["alt"] = out["alt_ellipsoid"] = int(np.rint((cfg["home_alt_m"] - p[2]) * 1000.0))
    out["eph"], out["epv"] = rounded(gps["hdop"] * 100.0, 0, 0xFFFF), rounded(gps["vdop"] * 100.0, 0, 0xFFFF)
    out["vel"] = rounded(math.hypot(v[0], v[1]) * 100.0, 0, 0xFFFF)
    out["cog"] = rounded(math.degrees(math.atan2(v[1], v[0]) % (2.0 * math.pi)) * 100.0, 0, 35999)
    out["satellites_visible"] = gps["satellites_used"]
    out["h_acc"] = rounded(gps["eph_m"] * 1000.0, 0, 0xFFFFFFFF)
    out["v_acc"] = rounded(gps["epv_m"] * 1000.0, 0, 0xFFFFFFFF)
    out["vel_acc"] = rounded(gps["speed_accuracy_mps"] * 1000.0, 0, 0xFFFFFFFF)
    out["hdg_acc"] = 0
    out["yaw"] = 0                                         # no dual-antenna heading


@njit(cache=True)
def estimator_flags(st) -> int:
    """ESTIMATOR_STATUS_FLAGS of the estimator's status (as EKF2's solution status)."""
    flags = 0
    if st["attitude_valid"]:
        flags |= FLAG_ATTITUDE
    if st["horizontal_valid"]:
        flags |= FLAGS_HORIZONTAL
    if st["gps_fusing"]:
        flags |= FLAGS_ABSOLUTE
    if st["vertical_valid"]:
        flags |= FLAGS_VERTICAL
    if st["gps_glitch"]:
        flags |= FLAG_GPS_GLITCH
    return flags


@njit(cache=True)
def estimator_status(s, cfg, out) -> None:
    st = s["estimator"]["status"]
    out["time_usec"] = s["time_us"]
    out["vel_ratio"], out["pos_horiz_ratio"] = st["vel_test_ratio"], st["pos_test_ratio"]
    out["pos_vert_ratio"], out["mag_ratio"] = st["hgt_test_ratio"], st["mag_test_ratio"]
    out["hagl_ratio"] = out["tas_ratio"] = 0.0
    out["pos_horiz_accuracy"], out["pos_vert_accuracy"] = st["pos_horiz_accuracy_m"], st["pos_vert_accuracy_m"]
    out["flags"] = estimator_flags(st)


@njit(cache=True)
def odometry(s, cfg, out) -> None:
    """The estimate: pose and velocity in local NED, rates in FRD; covariances unknown (NaN)."""
    est = s["estimate"]
    p, v = frames.ned_from_world(est["p_W_m"]), frames.ned_from_world(est["v_W_mps"])
    q, omega = frames.q_ned_frd_from_q_wb(est["q_WB"]), frames.frd_from_body(est["omega_B_radps"])
    out["time_usec"] = s["time_us"]
    out["x"], out["y"], out["z"] = p[0], p[1], p[2]
    out["q"][:] = q
    out["vx"], out["vy"], out["vz"] = v[0], v[1], v[2]
    out["rollspeed"], out["pitchspeed"], out["yawspeed"] = omega[0], omega[1], omega[2]
    out["pose_covariance"][0] = out["velocity_covariance"][0] = math.nan
    out["frame_id"] = out["child_frame_id"] = MAV_FRAME_LOCAL_NED
    out["reset_counter"] = s["estimator"]["status"]["reset_count"] & 0xFF
    out["estimator_type"] = MAV_ESTIMATOR_TYPE_AUTOPILOT
    out["quality"] = 0                                     # unknown, as EKF2 reports it


@njit(cache=True)
def hil_state_quaternion(s, cfg, out) -> None:
    """The simulation's truth, as PX4's ground-truth stream gives SIH's (MAVSDK's ground_truth):
    attitude NED/FRD, body rates FRD, position geodetic with its altitude AMSL, velocity NED
    [cm/s], the acceleration NED [mG, the message's unit; PX4 puts m/s^2 there]; no airspeed."""
    truth = s["truth"]
    p, v = frames.ned_from_world(truth["p_W_m"]), frames.ned_from_world(truth["v_W_mps"])
    a, omega = frames.ned_from_world(truth["a_W_mps2"]), frames.frd_from_body(truth["omega_B_radps"])
    lat_deg, lon_deg = geodetic_from_local(cfg["home_lat_deg"], cfg["home_lon_deg"], truth["p_W_m"][0],
                                           truth["p_W_m"][1])
    out["time_usec"] = s["time_us"]
    out["attitude_quaternion"][:] = frames.q_ned_frd_from_q_wb(truth["q_WB"])
    out["rollspeed"], out["pitchspeed"], out["yawspeed"] = omega[0], omega[1], omega[2]
    out["lat"], out["lon"] = int(np.rint(lat_deg * 1e7)), int(np.rint(lon_deg * 1e7))
    out["alt"] = int(np.rint((cfg["home_alt_m"] - p[2]) * 1000.0))       # AMSL [mm]
    out["vx"], out["vy"], out["vz"] = int16(v[0] * 100.0), int16(v[1] * 100.0), int16(v[2] * 100.0)     # [cm/s]
    mg = 1000.0 / STANDARD_GRAVITY_MPS2
    out["xacc"], out["yacc"], out["zacc"] = int16(a[0] * mg), int16(a[1] * mg), int16(a[2] * mg)           # [mG]
    out["ind_airspeed"] = out["true_airspeed"] = 0


@njit(cache=True)
def vibration(s, cfg, out) -> None:
    """As PX4 fills it (streams/VIBRATION.hpp, its own use of the fields): vibration_x the gyro's
    coning metric, 0 here (the IMU delivers one sample a tick: no coning correction to integrate);
    vibration_y the gyro's and vibration_z the accelerometer's vibration metric; clipping_0 the
    accelerometer's clipped axis samples since boot (one IMU: clipping_1 and _2 stay 0)."""
    imu = s["sensors"]["imu"]
    out["time_usec"] = s["time_us"]
    out["vibration_x"] = 0.0
    out["vibration_y"], out["vibration_z"] = imu["gyro_vibration_radps"], imu["accel_vibration_mps2"]
    clips = imu["accel_clips"]
    out["clipping_0"] = min(clips[0] + clips[1] + clips[2], 0xFFFFFFFF)


@njit(cache=True)
def sensor_bits(s) -> tuple[int, int, int]:
    """SYS_STATUS's present, enabled and health bits (but PREARM_CHECK's): the sensors fitted and
    sampling, the GPS healthy while the estimator fuses it, the controls while the estimate their
    loops need is valid, the motor outputs until the failure detector finds an actuator failed,
    the battery's monitor connected and unhealthy from its low warning on, the RC receiver present
    while manual control is there and, as nothing reports it unhealthy, always healthy (as
    PX4's: MAVSDK's rc_status.is_available reads that health bit)."""
    sen, st, fd = s["sensors"], s["estimator"]["status"], s["fd"]
    present, health = CONTROLS, SENSOR_RC_RECEIVER
    if s["status"]["manual_control"]:
        present |= SENSOR_RC_RECEIVER
    if not any_failed(fd):
        health |= SENSOR_MOTOR_OUTPUTS
    for code in range(len(SENSOR_BIT)):
        if sen["present"][code]:
            present |= SENSOR_BIT[code]
            if sen["healthy"][code] and (code != GPS or st["gps_fusing"]):
                health |= SENSOR_BIT[code]
    if st["attitude_valid"]:
        health |= SENSOR_RATE_CONTROL | SENSOR_ATTITUDE | SENSOR_YAW | SENSOR_AHRS
    if st["vertical_valid"]:
        health |= SENSOR_Z
    if st["horizontal_valid"]:
        health |= SENSOR_XY
    if s["battery"]["connected"]:
        present |= SENSOR_BATTERY
        if not s["battery"]["warning"]:
            health |= SENSOR_BATTERY
    return present, present, health
