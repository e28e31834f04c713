"""The high-rate MAVLink streams, written once and compiled: the board's typed state -> MAVLink 2 frames.

Each streamed message has one writer, which fills the message's payload from the state record
(firmware_sim.state) by field name. A payload is a record laid out as MAVLink 2 puts it on the
wire (wire_dtype: pymavlink's definition of the message, largest type first, extensions last),
so the writers read like the message definitions. The framer then writes the unsigned frame:
header, payload with its trailing zeros trimmed, CRC with the message's CRC_EXTRA. One call of
encode_frames encodes every streamed message due on a link on one tick; a signed link hands the
same payloads to pymavlink's signing packer (Codec.encode_payload).

What the messages report, as PX4 reports it: the state messages the estimate (PX4's EKF output),
the targets the reference, SERVO_OUTPUT_RAW the mixer's outputs, the sensors' and the
estimator's own messages their readings and status (gcs_bridge.sensor_streams). NED/FRD
through gcs_bridge.frames, geodetic coordinates through firmware_sim.geodesy.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.rotations import rot_to_quat, rot_z
from firmware_sim.api import FlightMode
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.sensors import BARO
from gcs_bridge import frames, modes
from gcs_bridge.codec import CRC_BYTES, V2_HEADER_BYTES
from gcs_bridge.codec import mavlink as M
from gcs_bridge.sensor_streams import (SENSOR_PREARM_CHECK, estimator_status, gps_raw_int, highres_imu,
                                       hil_state_quaternion, int16, odometry, rounded, scaled_imu,
                                       scaled_pressure, sensor_bits, time_boot_ms, vibration)

ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ATTITUDE_TARGET = M.MAVLINK_MSG_ID_ATTITUDE_TARGET
POSITION_TARGET_LOCAL_NED = M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
SERVO_OUTPUT_RAW = M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
HIGHRES_IMU = M.MAVLINK_MSG_ID_HIGHRES_IMU
TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC
HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = M.MAVLINK_MSG_ID_SYS_STATUS
EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
HOME_POSITION = M.MAVLINK_MSG_ID_HOME_POSITION
BATTERY_STATUS = M.MAVLINK_MSG_ID_BATTERY_STATUS
SCALED_IMU = M.MAVLINK_MSG_ID_SCALED_IMU
SCALED_PRESSURE = M.MAVLINK_MSG_ID_SCALED_PRESSURE
GPS_RAW_INT = M.MAVLINK_MSG_ID_GPS_RAW_INT
ESTIMATOR_STATUS = M.MAVLINK_MSG_ID_ESTIMATOR_STATUS
ODOMETRY = M.MAVLINK_MSG_ID_ODOMETRY
VFR_HUD = M.MAVLINK_MSG_ID_VFR_HUD
ALTITUDE = M.MAVLINK_MSG_ID_ALTITUDE
SYSTEM_TIME = M.MAVLINK_MSG_ID_SYSTEM_TIME
VIBRATION = M.MAVLINK_MSG_ID_VIBRATION
HIL_STATE_QUATERNION = M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION

#: The messages encoded here: every stream of PX4 SITL's two links, and on request SCALED_IMU (PX4
#: streams it on USB links only) and HIL_STATE_QUATERNION (the ground truth).
STREAMED = (HEARTBEAT, SYS_STATUS, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
            ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED, SERVO_OUTPUT_RAW, HIGHRES_IMU, TIMESYNC, HOME_POSITION,
            EXTENDED_SYS_STATE, SCALED_IMU, SCALED_PRESSURE, GPS_RAW_INT, ESTIMATOR_STATUS, ODOMETRY, BATTERY_STATUS,
            VFR_HUD, ALTITUDE, SYSTEM_TIME, VIBRATION, HIL_STATE_QUATERNION)
N_MODES = 16

_NUMPY_TYPE = {"float": "<f4", "double": "<f8", "char": "S1", "int8_t": "i1", "uint8_t": "u1", "int16_t": "<i2",
               "uint16_t": "<u2", "int32_t": "<i4", "uint32_t": "<u4", "int64_t": "<i8", "uint64_t": "<u8"}


def wire_dtype(cls: type) -> np.dtype:
    """A pymavlink message class's payload as MAVLink 2 lays it out: packed, little endian, fields
    in wire order (largest type first), extensions last."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    return np.dtype([(name, _NUMPY_TYPE[types[name]], (n,) if n else ())
                     for name, n in zip(cls.ordered_fieldnames, cls.array_lengths)])


#: The payloads of the streamed messages, one after the other: the record the writers fill.
PAYLOADS = np.dtype([(M.mavlink_map[msg_id].msgname, wire_dtype(M.mavlink_map[msg_id])) for msg_id in STREAMED])

#: What the messages need besides the state.
STREAM_CONFIG = np.dtype([
    ("home_lat_deg", "f8"), ("home_lon_deg", "f8"),     # the geodetic origin (SIM_HOME_LAT, SIM_HOME_LON)
    ("home_alt_m", "f8"),                               # its altitude AMSL (SIM_HOME_ALT) [m]
    ("gravity_mps2", "f8"),                             # VEH_GRAVITY [m/s^2]
    ("rotor_max_radps", "f8"),                          # MOT_W_MAX: VFR_HUD's full throttle [rad/s]
    ("base_mode", "u1", (N_MODES,)),                    # HEARTBEAT's of each mode code (disarmed)
    ("custom_mode", "u4", (N_MODES,)),                  # and its PX4 custom mode (gcs_bridge.modes)
    ("errors_comm", "u2"),                              # SYS_STATUS: bad frames received so far
    ("highres_since_us", "i8"),                         # HIGHRES_IMU: when the last was written
    ("unix_boot_us", "i8"),                             # SYSTEM_TIME: the Unix time at time_us 0 [us]
])

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_UNINIT, MAV_STATE_CALIBRATING, MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 0, 2, 3, 4, 5
MAV_STATE_EMERGENCY, MAV_STATE_FLIGHT_TERMINATION = 6, 8
TERMINATION_CUSTOM_MODE = modes.TERMINATION_CUSTOM_MODE
MAVLINK_VERSION = 3
MODE_FLAG_SAFETY_ARMED = 128
MAV_FRAME_LOCAL_NED = 1
MAV_BATTERY_FUNCTION_ALL, MAV_BATTERY_TYPE_LIPO = 1, 1
UINT16_MAX, INT16_MAX = 0xFFFF, 0x7FFF

MAX_FRAME_BYTES = V2_HEADER_BYTES + 255 + CRC_BYTES
_MAGIC_V2 = 0xFD
_MAX_MESSAGES = 64
#: Columns of the layout table, one row per message id: its CRC_EXTRA, where its payload sits in
#: the ENCODER record and how long it is (0: not encoded here).
_CRC_EXTRA, _OFFSET, _SIZE = range(3)

#: The encoder's own record, so that one call takes few arguments (each costs the call about
#: 0.1 us, a structured one 0.2 us): what the messages need besides the state, where each
#: payload sits, the payloads, and the frames of the last call.
ENCODER = np.dtype([
    ("config", STREAM_CONFIG),
    ("layout", "i8", (max(STREAMED) + 1, 3)),
    ("ends", "i8", (_MAX_MESSAGES,)),               # where each frame ends in out
    ("payloads", PAYLOADS),
    ("out", "u1", (_MAX_MESSAGES * MAX_FRAME_BYTES,)),
])


def _layout() -> np.ndarray:
    table = np.zeros(ENCODER["layout"].shape, dtype=np.int64)
    payloads_offset = ENCODER.fields["payloads"][1]
    for msg_id in STREAMED:
        cls = M.mavlink_map[msg_id]
        sub, offset = PAYLOADS.fields[cls.msgname]
        table[msg_id] = cls.crc_extra, payloads_offset + offset, sub.itemsize
    return table


# ----------------------------------------------------------------------------- the writers

@njit(cache=True)
def _pulse_us(value: float) -> int:
    return rounded(value, 0, 0xFFFF)


@njit(cache=True)
def attitude(s, cfg, out) -> None:
    est = s["estimate"]
    out["time_boot_ms"] = time_boot_ms(s)
    out["roll"], out["pitch"], out["yaw"] = frames.euler_ned_frd_from_q_wb(est["q_WB"])
    omega = frames.frd_from_body(est["omega_B_radps"])
    out["rollspeed"], out["pitchspeed"], out["yawspeed"] = omega[0], omega[1], omega[2]


@njit(cache=True)
def attitude_quaternion(s, cfg, out) -> None:
    est = s["estimate"]
    out["time_boot_ms"] = time_boot_ms(s)
    q = frames.q_ned_frd_from_q_wb(est["q_WB"])
    out["q1"], out["q2"], out["q3"], out["q4"] = q[0], q[1], q[2], q[3]
    omega = frames.frd_from_body(est["omega_B_radps"])
    out["rollspeed"], out["pitchspeed"], out["yawspeed"] = omega[0], omega[1], omega[2]
    # repr_offset_q stays zero: the body frame is the one the attitude is of.


@njit(cache=True)
def local_position_ned(s, cfg, out) -> None:
    est = s["estimate"]
    out["time_boot_ms"] = time_boot_ms(s)
    p, v = frames.ned_from_world(est["p_W_m"]), frames.ned_from_world(est["v_W_mps"])
    out["x"], out["y"], out["z"] = p[0], p[1], p[2]
    out["vx"], out["vy"], out["vz"] = v[0], v[1], v[2]


@njit(cache=True)
def global_position_int(s, cfg, out) -> None:
    est = s["estimate"]
    p, v = frames.ned_from_world(est["p_W_m"]), frames.ned_from_world(est["v_W_mps"])
    lat_deg, lon_deg = geodetic_from_local(cfg["home_lat_deg"], cfg["home_lon_deg"], est["p_W_m"][0], est["p_W_m"][1])
    yaw = frames.euler_ned_frd_from_q_wb(est["q_WB"])[2]
    out["time_boot_ms"] = time_boot_ms(s)
    out["lat"], out["lon"] = int(np.rint(lat_deg * 1e7)), int(np.rint(lon_deg * 1e7))
    out["alt"] = int(np.rint((cfg["home_alt_m"] - p[2]) * 1000.0))       # AMSL [mm]
    out["relative_alt"] = int(np.rint((est["p_W_m"][2] - s["navigator"]["home_p_W_m"][2]) * 1000.0))   # above home
    out["vx"], out["vy"], out["vz"] = int16(v[0] * 100.0), int16(v[1] * 100.0), int16(v[2] * 100.0)
    out["hdg"] = int(np.rint(math.degrees(yaw) * 100.0)) % 36000      # [cdeg], 0..35999


@njit(cache=True)
def attitude_target(s, cfg, out) -> None:
    """The reference's attitude and body rates, and the thrust it asks for: m (a_d + g) in D,
    normalised to 2 m g (SET_ATTITUDE_TARGET's scale)."""
    ref = s["reference"]
    R, a, g = ref["R_WD"], ref["a_W_mps2"], cfg["gravity_mps2"]
    omega = frames.frd_from_body(ref["omega_D_radps"])
    out["time_boot_ms"] = time_boot_ms(s)
    out["q"][:] = frames.q_ned_frd_from_q_wb(rot_to_quat(R))
    out["body_roll_rate"], out["body_pitch_rate"], out["body_yaw_rate"] = omega[0], omega[1], omega[2]
    out["thrust"] = (R[0, 2] * a[0] + R[1, 2] * a[1] + R[2, 2] * (a[2] + g)) / (2.0 * g)    # (R_WD^T (a + g))_z
    out["type_mask"] = 0


@njit(cache=True)
def position_target_local_ned(s, cfg, out) -> None:
    """The reference's position, velocity and acceleration, its heading and heading rate. As
    PX4's stream of its position setpoint: where an offboard setpoint leaves the position to a
    velocity or an acceleration, that position is NaN and its ignore bit set."""
    ref = s["reference"]
    p, v, a = (frames.ned_from_world(ref["p_W_m"]), frames.ned_from_world(ref["v_W_mps"]),
               frames.ned_from_world(ref["a_W_mps2"]))
    R, omega_D = ref["R_WD"], ref["omega_D_radps"]
    yaw_rate_W = R[2, 0] * omega_D[0] + R[2, 1] * omega_D[1] + R[2, 2] * omega_D[2]      # (R_WD omega_D)[2]
    out["time_boot_ms"] = time_boot_ms(s)
    out["x"], out["y"], out["z"] = p[0], p[1], p[2]
    out["vx"], out["vy"], out["vz"] = v[0], v[1], v[2]
    out["afx"], out["afy"], out["afz"] = a[0], a[1], a[2]
    out["yaw"] = frames.euler_ned_frd_from_q_wb(rot_to_quat(R))[2]
    out["yaw_rate"] = frames.yaw_ned_from_yaw_w(yaw_rate_W)
    unset = s["status"]["position_unset"]
    if unset[0]:
        out["x"] = np.nan
    if unset[1]:
        out["y"] = np.nan
    if unset[2]:
        out["z"] = np.nan
    out["type_mask"] = unset[0] | unset[1] << 1 | unset[2] << 2     # POSITION_TARGET_TYPEMASK_X/Y/Z_IGNORE
    out["coordinate_frame"] = MAV_FRAME_LOCAL_NED


@njit(cache=True)
def servo_output_raw(s, cfg, out) -> None:
    """Outputs 1-4 (ESCs) and 5-8 (tilt servos) [us]; port 0, servo9..16 stay zero."""
    us = s["outputs"]["outputs_us"]
    out["time_usec"] = s["time_us"] & 0xFFFFFFFF
    out["servo1_raw"], out["servo2_raw"] = _pulse_us(us[0]), _pulse_us(us[1])
    out["servo3_raw"], out["servo4_raw"] = _pulse_us(us[2]), _pulse_us(us[3])
    out["servo5_raw"], out["servo6_raw"] = _pulse_us(us[4]), _pulse_us(us[5])
    out["servo7_raw"], out["servo8_raw"] = _pulse_us(us[6]), _pulse_us(us[7])


@njit(cache=True)
def timesync(s, cfg, out) -> None:
    """A request: tc1 = 0, ts1 = now [ns]. Its target extension (0, 0: everyone) is trimmed
    with the trailing zeros, so pymavlink's layout without it makes the same frame."""
    out["tc1"] = 0
    out["ts1"] = s["time_us"] * 1000


@njit(cache=True)
def heartbeat(s, cfg, out) -> None:
    """A PX4 quadrotor in its mode; system status as PX4's (streams/HEARTBEAT.hpp): armed, CRITICAL
    in a failsafe, else ACTIVE; disarmed, STANDBY if the pre-arm checks pass, else UNINIT;
    CALIBRATING during a pre-flight calibration; FLIGHT_TERMINATION, and PX4's TERMINATION mode,
    after a termination; and, which PX4 has no state for, EMERGENCY after a crash (both until a
    reboot)."""
    status = s["status"]
    out["type"], out["autopilot"], out["mavlink_version"] = MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, MAVLINK_VERSION
    out["base_mode"] = cfg["base_mode"][status["mode"]] | (MODE_FLAG_SAFETY_ARMED if status["armed"] else 0)
    out["custom_mode"] = TERMINATION_CUSTOM_MODE if status["terminated"] else cfg["custom_mode"][status["mode"]]
    if status["terminated"]:
        out["system_status"] = MAV_STATE_FLIGHT_TERMINATION
    elif status["crashed"]:
        out["system_status"] = MAV_STATE_EMERGENCY
    elif status["armed"]:
        out["system_status"] = MAV_STATE_CRITICAL if status["failsafe"] else MAV_STATE_ACTIVE
    elif status["calibrating"]:
        out["system_status"] = MAV_STATE_CALIBRATING
    else:
        out["system_status"] = MAV_STATE_STANDBY if status["prearm_ok"] else MAV_STATE_UNINIT


@njit(cache=True)
def sys_status(s, cfg, out) -> None:
    """The sensors present, enabled and healthy (sensor_bits; pre-arm as the checks say); the
    battery [mV, cA, %, rounded up as PX4 does], or none (0xFFFF, -1, -1); the bad frames received."""
    present, enabled, health = sensor_bits(s)
    prearm = SENSOR_PREARM_CHECK if s["status"]["prearm_ok"] else 0
    out["onboard_control_sensors_present"] = present | SENSOR_PREARM_CHECK
    out["onboard_control_sensors_enabled"] = enabled | SENSOR_PREARM_CHECK
    out["onboard_control_sensors_health"] = health | prearm
    bat = s["battery"]
    if bat["connected"]:
        out["voltage_battery"] = min(int(np.rint(bat["voltage_V"] * 1000.0)), UINT16_MAX - 1)
        out["current_battery"] = int16(bat["current_A"] * 100.0)
        out["battery_remaining"] = int(math.ceil(bat["remaining"] * 100.0))
    else:
        out["voltage_battery"], out["current_battery"], out["battery_remaining"] = UINT16_MAX, -1, -1
    out["errors_comm"] = cfg["errors_comm"]


@njit(cache=True)
def battery_status(s, cfg, out) -> None:
    """As PX4 SITL sends it (streams/BATTERY_STATUS.hpp): the whole pack's voltage in voltages[0],
    the others unknown; remaining rounded; charge state from the warning; no temperature."""
    bat = s["battery"]
    out["id"], out["battery_function"], out["type"] = 0, MAV_BATTERY_FUNCTION_ALL, MAV_BATTERY_TYPE_LIPO
    out["temperature"] = INT16_MAX
    out["voltages"][:] = UINT16_MAX
    out["energy_consumed"] = -1
    if bat["connected"]:
        out["voltages"][0] = min(int(np.rint(bat["voltage_V"] * 1000.0)), UINT16_MAX - 1)
        out["current_battery"] = int16(bat["current_A"] * 100.0)
        out["current_consumed"] = int(np.rint(bat["discharged_mAh"]))
        out["battery_remaining"] = int(np.rint(bat["remaining"] * 100.0))
        remaining_s = bat["time_remaining_s"]
        out["time_remaining"] = int(remaining_s) if remaining_s == remaining_s else 0     # NaN: unknown
        out["charge_state"] = bat["warning"] + 1        # MAV_BATTERY_CHARGE_STATE_OK 1, LOW 2, CRITICAL 3, ...
    else:
        out["current_battery"], out["current_consumed"], out["battery_remaining"] = -1, -1, -1
        out["time_remaining"], out["charge_state"] = 0, 0


@njit(cache=True)
def extended_sys_state(s, cfg, out) -> None:
    out["vtol_state"] = 0                                   # MAV_VTOL_STATE_UNDEFINED
    out["landed_state"] = s["status"]["landed_state"]


@njit(cache=True)
def home_position(s, cfg, out) -> None:
    """Home (the navigator's): geodetic around the local origin (SIM_HOME_*), local NED, its heading."""
    nav = s["navigator"]
    home = nav["home_p_W_m"]
    lat_deg, lon_deg = geodetic_from_local(cfg["home_lat_deg"], cfg["home_lon_deg"], home[0], home[1])
    out["latitude"], out["longitude"] = int(np.rint(lat_deg * 1e7)), int(np.rint(lon_deg * 1e7))
    out["altitude"] = int(np.rint((cfg["home_alt_m"] + home[2]) * 1000.0))        # AMSL [mm]
    p = frames.ned_from_world(home)
    out["x"], out["y"], out["z"] = p[0], p[1], p[2]
    out["q"][:] = frames.q_ned_frd_from_q_wb(rot_to_quat(rot_z(nav["home_yaw_rad"])))
    out["time_usec"] = nav["home_time_us"]


@njit(cache=True)
def vfr_hud(s, cfg, out) -> None:
    """As PX4's (streams/VFR_HUD.hpp): no airspeed (NaN, no sensor); ground speed, heading [deg,
    0..359], altitude AMSL and climb rate of the estimate; throttle [%] the rotors' commanded thrust
    of their full thrust (w^2 / MOT_W_MAX^2, the mean of the four), 0 disarmed."""
    est = s["estimate"]
    v = frames.ned_from_world(est["v_W_mps"])
    yaw = frames.euler_ned_frd_from_q_wb(est["q_WB"])[2]
    out["airspeed"] = math.nan
    out["groundspeed"] = math.hypot(v[0], v[1])
    out["heading"] = int(math.degrees(yaw % (2.0 * math.pi))) % 360          # PX4 truncates the float
    w, w_max = s["commands"]["rotor_speed_radps"], cfg["rotor_max_radps"]
    thrust = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2] + w[3] * w[3]) / (4.0 * w_max * w_max)
    out["throttle"] = int(100.0 * thrust) if s["status"]["armed"] else 0
    out["alt"] = cfg["home_alt_m"] + est["p_W_m"][2]
    out["climb"] = est["v_W_mps"][2]


@njit(cache=True)
def altitude(s, cfg, out) -> None:
    """As PX4's (streams/ALTITUDE.hpp): the barometer's standard-atmosphere altitude (monotonic),
    the estimate's altitude AMSL, local and above home; no terrain (no range sensor: NaN)."""
    z = s["estimate"]["p_W_m"][2]
    out["time_usec"] = s["time_us"]
    out["altitude_monotonic"] = s["sensors"]["baro"]["pressure_alt_m"] if s["sensors"]["present"][BARO] else math.nan
    out["altitude_amsl"] = cfg["home_alt_m"] + z
    out["altitude_local"] = z
    out["altitude_relative"] = z - s["navigator"]["home_p_W_m"][2]
    out["altitude_terrain"] = out["bottom_clearance"] = math.nan


@njit(cache=True)
def system_time(s, cfg, out) -> None:
    """As PX4's (streams/SYSTEM_TIME.hpp): the time since boot, and the Unix time, which here runs
    on the simulated clock from the wall clock's reading at its start (so in lockstep it keeps
    the simulation's pace, as every other stamp does)."""
    out["time_unix_usec"] = cfg["unix_boot_us"] + s["time_us"]
    out["time_boot_ms"] = time_boot_ms(s)


@njit(cache=True)
def write_payload(msg_id: int, s, cfg, payloads) -> None:
    """Fill msg_id's payload in the PAYLOADS record from the state record s."""
    if msg_id == HEARTBEAT:
        heartbeat(s, cfg, payloads["HEARTBEAT"])
    elif msg_id == SYS_STATUS:
        sys_status(s, cfg, payloads["SYS_STATUS"])
    elif msg_id == EXTENDED_SYS_STATE:
        extended_sys_state(s, cfg, payloads["EXTENDED_SYS_STATE"])
    elif msg_id == HOME_POSITION:
        home_position(s, cfg, payloads["HOME_POSITION"])
    elif msg_id == BATTERY_STATUS:
        battery_status(s, cfg, payloads["BATTERY_STATUS"])
    elif msg_id == ATTITUDE:
        attitude(s, cfg, payloads["ATTITUDE"])
    elif msg_id == ATTITUDE_QUATERNION:
        attitude_quaternion(s, cfg, payloads["ATTITUDE_QUATERNION"])
    elif msg_id == LOCAL_POSITION_NED:
        local_position_ned(s, cfg, payloads["LOCAL_POSITION_NED"])
    elif msg_id == GLOBAL_POSITION_INT:
        global_position_int(s, cfg, payloads["GLOBAL_POSITION_INT"])
    elif msg_id == ATTITUDE_TARGET:
        attitude_target(s, cfg, payloads["ATTITUDE_TARGET"])
    elif msg_id == POSITION_TARGET_LOCAL_NED:
        position_target_local_ned(s, cfg, payloads["POSITION_TARGET_LOCAL_NED"])
    elif msg_id == SERVO_OUTPUT_RAW:
        servo_output_raw(s, cfg, payloads["SERVO_OUTPUT_RAW"])
    elif msg_id == HIGHRES_IMU:
        highres_imu(s, cfg, payloads["HIGHRES_IMU"])
    elif msg_id == TIMESYNC:
        timesync(s, cfg, payloads["TIMESYNC"])
    elif msg_id == SCALED_IMU:
        scaled_imu(s, cfg, payloads["SCALED_IMU"])
    elif msg_id == SCALED_PRESSURE:
        scaled_pressure(s, cfg, payloads["SCALED_PRESSURE"])
    elif msg_id == GPS_RAW_INT:
        gps_raw_int(s, cfg, payloads["GPS_RAW_INT"])
    elif msg_id == ESTIMATOR_STATUS:
        estimator_status(s, cfg, payloads["ESTIMATOR_STATUS"])
    elif msg_id == ODOMETRY:
        odometry(s, cfg, payloads["ODOMETRY"])
    elif msg_id == VFR_HUD:
        vfr_hud(s, cfg, payloads["VFR_HUD"])
    elif msg_id == ALTITUDE:
        altitude(s, cfg, payloads["ALTITUDE"])
    elif msg_id == SYSTEM_TIME:
        system_time(s, cfg, payloads["SYSTEM_TIME"])
    elif msg_id == VIBRATION:
        vibration(s, cfg, payloads["VIBRATION"])
    elif msg_id == HIL_STATE_QUATERNION:
        hil_state_quaternion(s, cfg, payloads["HIL_STATE_QUATERNION"])


# ----------------------------------------------------------------------------- the framer

@njit(cache=True)
def _x25(buf, start: int, stop: int, crc: int) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) of buf[start:stop], continuing from crc."""
    for k in range(start, stop):
        tmp = int(buf[k]) ^ (crc & 0xFF)        # int: a uint8 would lose the shifted bits as plain Python
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def frame_into(out, o: int, msg_id: int, seq: int, system_id: int, component_id: int, payload,
               crc_extra: int) -> int:
    """The unsigned MAVLink 2 frame of `payload` (uint8, untrimmed) at out[o:]; returns its end."""
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:        # MAVLink 2 trims trailing zeros
        n -= 1
    out[o], out[o + 1], out[o + 2], out[o + 3] = _MAGIC_V2, n, 0, 0      # no incompat/compat flags
    out[o + 4], out[o + 5], out[o + 6] = seq & 0xFF, system_id, component_id
    out[o + 7], out[o + 8], out[o + 9] = msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16
    body = o + V2_HEADER_BYTES
    out[body:body + n] = payload[:n]
    end = body + n
    out[end] = crc_extra
    crc = _x25(out, o + 1, end + 1, 0xFFFF)
    out[end], out[end + 1] = crc & 0xFF, crc >> 8
    return end + CRC_BYTES


@njit(cache=True)
def encode_frames(state, encoder, encoder_bytes, msg_ids, seq0: int, system_id: int, component_id: int) -> int:
    """The frames of msg_ids (each in the layout), the i-th with sequence number seq0 + i, one
    after the other into the encoder's out; its ends[i] is where the i-th ends. state, encoder:
    1-record arrays (BOARD_STATE, ENCODER); encoder_bytes: the encoder's bytes. Returns the
    bytes written."""
    s, enc = state[0], encoder[0]
    cfg, pl, layout, out, ends = enc["config"], enc["payloads"], enc["layout"], enc["out"], enc["ends"]
    o = 0
    for i in range(len(msg_ids)):
        msg_id = msg_ids[i]
        write_payload(msg_id, s, cfg, pl)
        start = layout[msg_id, _OFFSET]
        o = frame_into(out, o, msg_id, seq0 + i, system_id, component_id,
                       encoder_bytes[start:start + layout[msg_id, _SIZE]], layout[msg_id, _CRC_EXTRA])
        ends[i] = o
    return o


class StreamEncoder:
    """One vehicle's streamed messages: the frames of those due on a link, from its live state."""

    def __init__(self, state: np.void, params) -> None:
        """state: Vehicle.state, the live record of a 1-record array, which the kernel takes (numba
        takes an array argument in under a microsecond, a record in about twenty). params: the
        parameter table."""
        if not (isinstance(state.base, np.ndarray) and state.base.shape == (1,)):
            raise ValueError("StreamEncoder reads a live record of a 1-record array (Vehicle.state)")
        self._state = state.base
        self._encoder = np.zeros(1, ENCODER)
        self._encoder_bytes = self._encoder.view(np.uint8)
        self._encoder["layout"] = _layout()
        self._out, self._ends = self._encoder["out"][0], self._encoder["ends"][0]
        self.configure(params)
        # Compile, or load from numba's cache, now: not on the loop's first telemetry tick.
        self.encode(np.array(STREAMED, dtype=np.int64), 0, 0, 0)

    def configure(self, params) -> None:
        """Read the home and gravity from the parameter table (after any change), and the modes'
        HEARTBEAT fields from gcs_bridge.modes."""
        cfg = self._encoder[0]["config"]
        cfg["home_lat_deg"], cfg["home_lon_deg"] = params["SIM_HOME_LAT"], params["SIM_HOME_LON"]
        cfg["home_alt_m"], cfg["gravity_mps2"] = params["SIM_HOME_ALT"], params["VEH_GRAVITY"]
        cfg["rotor_max_radps"] = params["MOT_W_MAX"]
        for code, mode in enumerate(FlightMode):
            cfg["base_mode"][code], cfg["custom_mode"][code] = modes.base_mode(mode, False), modes.custom_mode(mode)

    def start_unix_clock(self, unix_boot_us: int) -> None:
        """SYSTEM_TIME's Unix time at the simulated clock's zero [us]."""
        self._encoder[0]["config"]["unix_boot_us"] = unix_boot_us

    def count_errors(self, errors: int) -> None:
        """SYS_STATUS's errors_comm: the bad frames received so far."""
        self._encoder[0]["config"]["errors_comm"] = min(errors, 0xFFFF)

    def encode(self, msg_ids: np.ndarray, seq0: int, system_id: int, component_id: int) -> tuple[bytes, np.ndarray]:
        """The frames of msg_ids (int64, each in STREAMED, at most 64), with sequence numbers
        seq0, seq0 + 1, ..., one after the other; and where each ends (valid until the next call)."""
        n = encode_frames(self._state, self._encoder, self._encoder_bytes, msg_ids, seq0, system_id, component_id)
        return self._out[:n].tobytes(), self._ends[:len(msg_ids)]


def split_frames(data: bytes, ends: np.ndarray) -> list[bytes]:
    """Frames one after the other (StreamEncoder.encode) -> each frame."""
    ends_list = ends.tolist()
    return [data[start:end] for start, end in zip([0, *ends_list], ends_list)]

