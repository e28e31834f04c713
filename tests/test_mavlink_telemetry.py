"""Every telemetry frame the links send, decoded by pymavlink's own parser, checked field by field
against values computed here from the vehicle's typed state (numpy and scipy: none of gcs_bridge's
conversions), over a real flight flown through the bridge: arm, take off, a tilted hover in
offboard (position and attitude set independently), a yawing move, then signed; from homes in
both hemispheres."""

import math
from collections import Counter

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_bridge_frames import local_from_geodetic

from firmware_sim import geodesy
from firmware_sim.api import FlightMode
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.codec import Codec, mavlink, signature_state, signing_key_from_passphrase
from gcs_bridge.core import BridgeCore
from gcs_bridge.links import LinkConfig
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ

M = mavlink
D = np.diag([1.0, -1.0, -1.0])          # internal (z up) <-> NED/FRD
GCS, API = ("127.0.0.1", 14550), ("127.0.0.1", 14540)
HOMES = {"zurich": {}, "south-west": {"SIM_HOME_LAT": -33.45, "SIM_HOME_LON": -70.66, "SIM_HOME_ALT": 520.0}}
#: PX4's (main, sub) mode and HEARTBEAT.base_mode flags but SAFETY_ARMED, per vehicle mode.
PX4_MODES = {FlightMode.HOLD: (4, 3, 29), FlightMode.POSITION: (3, 0, 81), FlightMode.TAKEOFF: (4, 2, 29),
             FlightMode.LAND: (4, 6, 29), FlightMode.OFFBOARD: (6, 0, 17), FlightMode.TRAJECTORY: (4, 4, 29),
             FlightMode.MISSION: (4, 4, 29), FlightMode.RTL: (4, 5, 29), FlightMode.ALTITUDE: (2, 0, 81),
             FlightMode.ORBIT: (3, 1, 17)}
SENSORS = 0x1020FC2F        # gyro, accel, mag, baro, GPS, rate, attitude, yaw, z, xy, motors, AHRS, pre-arm
BATTERY = 0x2000000
RC_RECEIVER = 0x10000        # present while sticks are there, healthy always (PX4: nothing reports it not)
#: SYS_STATUS health bits and what says each is healthy: the sensor (gyro, accel, mag, baro;
#: GPS while fused), the controls the estimate's validity.
HEALTH_OF = {0x1: ("sensor", 0), 0x2: ("sensor", 1), 0x4: ("sensor", 2), 0x8: ("sensor", 3),
             0x20: ("gps", 4), 0x400: ("attitude_valid",), 0x800: ("attitude_valid",), 0x1000: ("attitude_valid",),
             0x200000: ("attitude_valid",), 0x2000: ("vertical_valid",), 0x4000: ("horizontal_valid",)}
F32 = {"rel": 2e-7, "abs": 2e-6}    # float32 on the wire
UNIX_AT_BOOT_US = 1_766_275_200_000_000     # the wall clock the bridge is given: 2025-12-21 00:00 UTC


def health_bits(state, armable):
    sensors, status = state["sensors"], state["estimator"]["status"]
    health = 0x8000 | RC_RECEIVER | (M.MAV_SYS_STATUS_PREARM_CHECK if armable else 0)      # motors always
    for bit, (what, *index) in HEALTH_OF.items():
        ok = (sensors["healthy"][index[0]] and (what != "gps" or status["gps_fusing"]) if index else status[what])
        health |= bit if ok else 0
    return health


def estimator_flags(status):
    flags = M.ESTIMATOR_ATTITUDE if status["attitude_valid"] else 0
    if status["horizontal_valid"]:
        flags |= M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_POS_HORIZ_REL | M.ESTIMATOR_PRED_POS_HORIZ_REL
    if status["gps_fusing"]:
        flags |= M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_PRED_POS_HORIZ_ABS
    if status["vertical_valid"]:
        flags |= M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_VERT_ABS
    return flags | (M.ESTIMATOR_GPS_GLITCH if status["gps_glitch"] else 0)


def euler_rpy(R):
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return roll, pitch, yaw


def quaternion(R):
    return Rotation.from_matrix(R).as_quat(scalar_first=True)


def expected_fields(msg_type, vehicle, state, params, highres_since_us=0):
    """Every field of a telemetry message, from the state record (and the vehicle's status);
    HIGHRES_IMU's fields_updated: what sampled after highres_since_us."""
    t_us = int(state["time_us"])
    est, ref = state["estimate"], state["reference"]
    g = params["VEH_GRAVITY"]
    home_alt = params["SIM_HOME_ALT"]
    p, v = D @ est["p_W_m"], D @ est["v_W_mps"]
    home, bat = state["navigator"]["home_p_W_m"], state["battery"]
    R, omega = D @ est["R_WB"] @ D, D @ est["omega_B_radps"]
    rates = dict(zip(("rollspeed", "pitchspeed", "yawspeed"), omega))
    if msg_type == "ATTITUDE":
        return {"time_boot_ms": t_us // 1000, **dict(zip(("roll", "pitch", "yaw"), euler_rpy(R))), **rates}
    if msg_type == "ATTITUDE_QUATERNION":
        return {"time_boot_ms": t_us // 1000, **dict(zip(("q1", "q2", "q3", "q4"), quaternion(R))), **rates,
                "repr_offset_q": [0.0] * 4}
    if msg_type == "LOCAL_POSITION_NED":
        return {"time_boot_ms": t_us // 1000, **dict(zip("xyz", p)), **dict(zip(("vx", "vy", "vz"), v))}
    if msg_type == "GLOBAL_POSITION_INT":
        return {"time_boot_ms": t_us // 1000, "lat": ("north_m", p[0]), "lon": ("east_m", p[1]),
                "alt": round((home_alt - p[2]) * 1000), "relative_alt": round((-p[2] - home[2]) * 1000),
                **{k: round(x * 100) for k, x in zip(("vx", "vy", "vz"), v)},
                "hdg": round(math.degrees(euler_rpy(R)[2]) * 100) % 36000}
    R_WD, omega_D = ref["R_WD"], ref["omega_D_radps"]
    if msg_type == "ATTITUDE_TARGET":
        thrust_D = R_WD.T @ (ref["a_W_mps2"] + [0.0, 0.0, g]) / (2.0 * g)
        return {"time_boot_ms": t_us // 1000, "type_mask": 0, "q": list(quaternion(D @ R_WD @ D)),
                **dict(zip(("body_roll_rate", "body_pitch_rate", "body_yaw_rate"), D @ omega_D)),
                "thrust": thrust_D[2]}
    if msg_type == "POSITION_TARGET_LOCAL_NED":
        unset = state["status"]["position_unset"]
        position = np.where(unset, np.nan, D @ ref["p_W_m"])          # PX4: NaN where a velocity flies it
        return {"time_boot_ms": t_us // 1000, "coordinate_frame": M.MAV_FRAME_LOCAL_NED,
                "type_mask": int(unset[0]) | int(unset[1]) << 1 | int(unset[2]) << 2,
                **dict(zip("xyz", position)), **dict(zip(("vx", "vy", "vz"), D @ ref["v_W_mps"])),
                **dict(zip(("afx", "afy", "afz"), D @ ref["a_W_mps2"])), "yaw": euler_rpy(D @ R_WD @ D)[2],
                "yaw_rate": -(R_WD @ omega_D)[2]}
    if msg_type == "SERVO_OUTPUT_RAW":
        outputs = [round(x) for x in state["outputs"]["outputs_us"]]
        return {"time_usec": t_us & 0xFFFFFFFF, "port": 0, **{f"servo{i + 1}_raw": x for i, x in enumerate(outputs)},
                **{f"servo{i}_raw": 0 for i in range(9, 17)}}
    sensors = state["sensors"]
    imu, baro, gps = sensors["imu"], sensors["baro"], sensors["gps"]
    if msg_type == "HIGHRES_IMU":
        updated = [sensors["sample_us"][k] > highres_since_us for k in range(4)]      # gyro, accel, mag, baro
        bits = 0x38 * updated[0] | 0x7 * updated[1] | 0x1C0 * updated[2] | 0x1A00 * updated[3]
        return {"time_usec": t_us, **dict(zip(("xacc", "yacc", "zacc"), D @ imu["accel_B_mps2"])),
                **dict(zip(("xgyro", "ygyro", "zgyro"), D @ imu["gyro_B_radps"])),
                **dict(zip(("xmag", "ymag", "zmag"), D @ sensors["mag_B_gauss"])),
                "abs_pressure": baro["pressure_Pa"] / 100.0, "diff_pressure": 0.0,
                "pressure_alt": baro["pressure_alt_m"], "temperature": baro["temperature_degC"],
                "fields_updated": int(bits), "id": 0}
    if msg_type == "SCALED_PRESSURE":
        return {"time_boot_ms": t_us // 1000, "press_abs": baro["pressure_Pa"] / 100.0, "press_diff": 0.0,
                "temperature": round(baro["temperature_degC"] * 100), "temperature_press_diff": 0}
    if msg_type == "GPS_RAW_INT":
        taken = int(sensors["sample_us"][4])
        if t_us - taken > 1_000_000:                    # none for a second: no GPS
            return {"time_usec": 0, "fix_type": 0, "lat": 0, "lon": 0, "alt": 0, "alt_ellipsoid": 0,
                    "eph": 0xFFFF, "epv": 0xFFFF, "vel": 0xFFFF, "cog": 0xFFFF, "satellites_visible": 0xFF,
                    "h_acc": 0, "v_acc": 0, "vel_acc": 0, "hdg_acc": 0, "yaw": 0}
        p_gps, v_gps = D @ gps["p_W_m"], D @ gps["v_W_mps"]
        return {"time_usec": taken, "fix_type": int(gps["fix_type"]), "lat": ("north_m", p_gps[0]),
                "lon": ("east_m", p_gps[1]), "alt": round((home_alt - p_gps[2]) * 1000),
                "alt_ellipsoid": round((home_alt - p_gps[2]) * 1000), "eph": round(gps["hdop"] * 100),
                "epv": round(gps["vdop"] * 100), "vel": round(math.hypot(v_gps[0], v_gps[1]) * 100),
                "cog": min(round(math.degrees(math.atan2(v_gps[1], v_gps[0]) % (2 * math.pi)) * 100), 35999),
                "satellites_visible": int(gps["satellites_used"]), "h_acc": round(gps["eph_m"] * 1000),
                "v_acc": round(gps["epv_m"] * 1000), "vel_acc": round(gps["speed_accuracy_mps"] * 1000), "hdg_acc": 0,
                "yaw": 0}
    status = state["estimator"]["status"]
    if msg_type == "ESTIMATOR_STATUS":
        return {"time_usec": t_us, "vel_ratio": status["vel_test_ratio"], "pos_horiz_ratio": status["pos_test_ratio"],
                "pos_vert_ratio": status["hgt_test_ratio"], "mag_ratio": status["mag_test_ratio"], "hagl_ratio": 0.0,
                "tas_ratio": 0.0, "pos_horiz_accuracy": status["pos_horiz_accuracy_m"],
                "pos_vert_accuracy": status["pos_vert_accuracy_m"], "flags": estimator_flags(status)}
    if msg_type == "ODOMETRY":
        return {"time_usec": t_us, "frame_id": M.MAV_FRAME_LOCAL_NED, "child_frame_id": M.MAV_FRAME_LOCAL_NED,
                **dict(zip("xyz", p)), "q": list(quaternion(R)), **dict(zip(("vx", "vy", "vz"), v)), **rates,
                "pose_covariance": [math.nan] + [0.0] * 20, "velocity_covariance": [math.nan] + [0.0] * 20,
                "reset_counter": int(status["reset_count"]) & 0xFF, "estimator_type": M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
                "quality": 0}
    if msg_type == "TIMESYNC":
        return {"tc1": 0, "ts1": t_us * 1000}
    if msg_type == "VFR_HUD":
        w = state["commands"]["rotor_speed_radps"]
        throttle = int(100 * np.mean(w**2) / params["MOT_W_MAX"] ** 2) if vehicle.armed else 0
        return {"airspeed": math.nan, "groundspeed": math.hypot(v[0], v[1]),
                "heading": int(math.degrees(euler_rpy(R)[2] % (2 * math.pi))), "throttle": throttle,
                "alt": home_alt - p[2], "climb": -v[2]}
    if msg_type == "ALTITUDE":
        return {"time_usec": t_us, "altitude_monotonic": baro["pressure_alt_m"], "altitude_amsl": home_alt - p[2],
                "altitude_local": -p[2], "altitude_relative": -p[2] - home[2], "altitude_terrain": math.nan,
                "bottom_clearance": math.nan}
    if msg_type == "HEARTBEAT":
        main, sub, flags = PX4_MODES[vehicle.mode]
        if vehicle.commander.terminated:
            status = M.MAV_STATE_FLIGHT_TERMINATION
        elif vehicle.commander.crashed:
            status = M.MAV_STATE_EMERGENCY
        elif vehicle.armed:
            status = M.MAV_STATE_CRITICAL if vehicle.failsafe else M.MAV_STATE_ACTIVE
        elif vehicle.calibration.running:
            status = M.MAV_STATE_CALIBRATING
        else:
            status = M.MAV_STATE_UNINIT if vehicle.prearm_check() else M.MAV_STATE_STANDBY
        if vehicle.commander.terminated:
            main, sub = 10, 0                                         # PX4_CUSTOM_MAIN_MODE_TERMINATION
        return {"type": M.MAV_TYPE_QUADROTOR, "autopilot": M.MAV_AUTOPILOT_PX4,
                "base_mode": flags | (128 if vehicle.armed else 0), "custom_mode": main << 16 | sub << 24,
                "system_status": status, "mavlink_version": 3}
    if msg_type == "SYS_STATUS":
        armable = vehicle.armed or not vehicle.prearm_check()         # armed: the checks passed
        sensors = SENSORS | BATTERY | (RC_RECEIVER if vehicle.navigator.manual.sticks(t_us) else 0)
        health = health_bits(state, armable) | (0 if bat["warning"] else BATTERY)
        return {"onboard_control_sensors_present": sensors, "onboard_control_sensors_enabled": sensors,
                "onboard_control_sensors_health": health, "load": 0,
                "voltage_battery": round(bat["voltage_V"] * 1000), "current_battery": round(bat["current_A"] * 100),
                "battery_remaining": math.ceil(bat["remaining"] * 100),
                "drop_rate_comm": 0, "errors_comm": 0,
                **{f"errors_count{i}": 0 for i in range(1, 5)},
                **{f"onboard_control_sensors_{k}_extended": 0 for k in ("present", "enabled", "health")}}
    if msg_type == "EXTENDED_SYS_STATE":
        return {"vtol_state": 0, "landed_state": vehicle.landed_state.value}
    if msg_type == "HOME_POSITION":
        yaw = state["navigator"]["home_yaw_rad"]
        return {"latitude": ("north_m", home[0]), "longitude": ("east_m", -home[1]),
                "altitude": round((home_alt + home[2]) * 1000), **dict(zip("xyz", D @ home)),
                "q": list(quaternion(D @ Rotation.from_euler("z", yaw).as_matrix() @ D)),
                "approach_x": 0.0, "approach_y": 0.0, "approach_z": 0.0,
                "time_usec": state["navigator"]["home_time_us"]}
    if msg_type == "BATTERY_STATUS":
        return {"id": 0, "battery_function": 1, "type": 1, "temperature": 0x7FFF,
                "voltages": [round(bat["voltage_V"] * 1000)] + [0xFFFF] * 9,
                "current_battery": round(bat["current_A"] * 100),
                "current_consumed": round(bat["discharged_mAh"]), "energy_consumed": -1,
                "battery_remaining": round(bat["remaining"] * 100), "time_remaining": int(bat["time_remaining_s"]),
                "charge_state": bat["warning"] + 1, "voltages_ext": [0] * 4, "mode": 0, "fault_bitmask": 0}
    if msg_type == "VIBRATION":
        return {"time_usec": t_us, "vibration_x": 0.0, "vibration_y": imu["gyro_vibration_radps"],
                "vibration_z": imu["accel_vibration_mps2"], "clipping_0": int(imu["accel_clips"].sum()),
                "clipping_1": 0, "clipping_2": 0}
    if msg_type == "HIL_STATE_QUATERNION":          # the truth (MAVSDK's ground_truth), on request
        truth = state["truth"]
        p_true, v_true, a_true = D @ truth["p_W_m"], D @ truth["v_W_mps"], D @ truth["a_W_mps2"]
        R_true = D @ Rotation.from_quat(truth["q_WB"], scalar_first=True).as_matrix() @ D
        return {"time_usec": t_us, "attitude_quaternion": list(quaternion(R_true)),
                **dict(zip(("rollspeed", "pitchspeed", "yawspeed"), D @ truth["omega_B_radps"])),
                "lat": ("north_m", p_true[0]), "lon": ("east_m", p_true[1]),
                "alt": round((home_alt - p_true[2]) * 1000),
                **{k: round(x * 100) for k, x in zip(("vx", "vy", "vz"), v_true)},
                **{k: round(x * 1000 / 9.80665) for k, x in zip(("xacc", "yacc", "zacc"), a_true)},
                "ind_airspeed": 0, "true_airspeed": 0}
    if msg_type == "SYSTEM_TIME":                  # the Unix time on the simulated clock from the wall clock's
        return {"time_unix_usec": UNIX_AT_BOOT_US + t_us, "time_boot_ms": t_us // 1000}
    if msg_type == "MISSION_CURRENT":              # no mission in this flight; AUTO.TAKEOFF counts as mission mode
        main, sub, _flags = PX4_MODES[vehicle.mode]
        in_mission = (main, sub) in ((4, 2), (4, 4), (4, 6))
        return {"seq": 0, "total": 0xFFFF, "mission_state": 1, "mission_mode": 1 if in_mission else 2}
    raise AssertionError(f"{msg_type} is not a telemetry message")


def check(msg, vehicle, params, highres_since_us=0):
    """Every field of msg equals what the state says, to the wire's precision."""
    state = vehicle.state
    expected = expected_fields(msg.get_type(), vehicle, state, params, highres_since_us)
    assert set(expected) == set(msg.get_fieldnames()), msg.get_type()
    for name, want in expected.items():
        got = getattr(msg, name)
        what = f"{msg.get_type()}.{name}"
        if name in ("lat", "lon", "latitude", "longitude") and isinstance(want, tuple):   # geodetic: local north/east
            lat, lon = (msg.lat, msg.lon) if name in ("lat", "lon") else (msg.latitude, msg.longitude)
            north, east = local_from_geodetic(params["SIM_HOME_LAT"], params["SIM_HOME_LON"], lat * 1e-7, lon * 1e-7)
            assert (north if name in ("lat", "latitude") else east) == pytest.approx(want[1], abs=0.012), what
        elif name in ("q", "attitude_quaternion", "q1", "q2", "q3", "q4"):
            names = ("q1", "q2", "q3", "q4")
            q_got = np.array(got if name in ("q", "attitude_quaternion") else [getattr(msg, n) for n in names])
            q_want = np.array(want if name in ("q", "attitude_quaternion") else [expected[n] for n in names])
            q_want *= np.sign(q_want @ q_got) or 1.0           # q and -q are the same attitude
            np.testing.assert_allclose(q_got, q_want, rtol=0, atol=2e-6, err_msg=what)
        elif name in ("hdg", "heading"):
            full = 36000 if name == "hdg" else 360
            assert min((got - want) % full, (want - got) % full) <= 1, what
        elif isinstance(want, float) and math.isnan(want):
            assert math.isnan(got), what
        elif isinstance(want, float) or isinstance(want, np.floating):
            assert got == pytest.approx(want, **F32), what
        elif isinstance(want, list):
            np.testing.assert_allclose(got, want, rtol=2e-7, atol=2e-6, err_msg=what, equal_nan=True)
        elif name in ("alt", "relative_alt", "vx", "vy", "vz", "altitude", "throttle", "xacc", "yacc", "zacc"):
            assert abs(got - want) <= 1, what                  # rounded from float32-free values
        else:
            assert got == want, what


class Flight:
    """A vehicle on both PX4 SITL links; every datagram the links send is decoded and checked."""

    def __init__(self, home):
        self.params = ParameterTable(home)
        self.vehicle = Vehicle(self.params)
        self.core = BridgeCore(self.vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, GCS),
                                              LinkConfig("api", ONBOARD_LINK_RATES_HZ, API, phase_us=6000)],
                               wall_clock_us=lambda: UNIX_AT_BOOT_US)
        self.vehicle.add_task(self.vehicle.tick_hz, self.core.tick)
        self.client = Codec(255, 190)
        self.readers = [Codec(250, 190), Codec(250, 190)]
        self.checked = Counter()
        self.seq = [None, None]
        self.signed = False
        self.highres_since_us = 0           # the bridge's first (warming) encoding, at its start

    def send(self, msg):
        self.core.receive(1, self.client.encode(msg), API)
        self.drain()

    def command(self, command, *params):
        self.send(M.MAVLink_command_long_message(1, 1, command, 0, *params, *[math.nan] * (7 - len(params))))

    def drain(self):
        for link, _destinations, datagrams in self.core.take_outgoing():
            for datagram in datagrams:
                decoded = self.readers[link].decode(datagram)
                assert not decoded.errors
                for msg in decoded.messages:
                    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
                    assert self.seq[link] is None or msg.get_seq() == (self.seq[link] + 1) % 256
                    self.seq[link] = msg.get_seq()
                    assert signature_state(msg) == ((True, True) if self.signed else (False, False))
                    if msg.get_type() not in ("COMMAND_ACK", "STATUSTEXT"):
                        check(msg, self.vehicle, self.params, self.highres_since_us)
                        self.checked[msg.get_type()] += 1
                        if msg.get_type() == "HIGHRES_IMU":
                            self.highres_since_us = self.vehicle.time_us

    def fly(self, seconds, stream=None, stream_every_ticks=50):
        for tick in range(int(seconds * self.vehicle.tick_hz)):
            if stream is not None and tick % stream_every_ticks == 0:
                stream()
            self.vehicle.step(1)
            self.drain()


@pytest.mark.parametrize("home", HOMES.values(), ids=HOMES.keys())
def test_every_streamed_field_is_the_states(home):
    f = Flight(home)
    f.fly(0.5)
    f.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    f.command(M.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, f.params["SIM_HOME_ALT"] + 2.0)
    f.fly(6.0)
    assert f.vehicle.mode is FlightMode.HOLD

    def tilted_hover(ned=(1.0, -0.5, -2.5), roll=math.radians(30.0), yaw=math.radians(40.0)):
        f.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, *ned,
                                                               0, 0, 0, 0, 0, 0, 0, 0))
        q = Rotation.from_euler("ZYX", [yaw, 0.0, roll]).as_quat(scalar_first=True)
        f.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 0b01000111, list(q), 0, 0, 0, 0))

    tilted_hover()
    f.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20_000)   # the truth, 50 Hz
    f.send(M.MAVLink_set_mode_message(1, 1, 6 << 16))
    f.fly(8.0, tilted_hover)
    assert f.vehicle.mode is FlightMode.OFFBOARD
    R_NED_FRD = D @ f.vehicle.state["estimate"]["R_WB"] @ D
    np.testing.assert_allclose(euler_rpy(R_NED_FRD), (math.radians(30.0), 0.0, math.radians(40.0)), atol=0.02)
    # Across the north: heading through 180 deg, velocities of both signs.
    f.fly(6.0, lambda: tilted_hover((-1.0, 1.0, -3.5), math.radians(-20.0), math.radians(-170.0)))
    # Home moved (DO_SET_HOME at a position 30 m north, 20 m west, 4 m up, heading 120 deg): HOME_POSITION and
    # GLOBAL_POSITION_INT's relative altitude follow it.
    lat, lon = geodesy.geodetic_from_local(f.params["SIM_HOME_LAT"], f.params["SIM_HOME_LON"], 30.0, 20.0)
    f.send(M.MAVLink_command_int_message(1, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 120.0,
                                         round(lat * 1e7), round(lon * 1e7), f.params["SIM_HOME_ALT"] + 4.0))
    np.testing.assert_allclose(f.vehicle.state["navigator"]["home_p_W_m"], (30.0, 20.0, 4.0), atol=0.01)   # 1e-7 deg
    assert f.vehicle.state["navigator"]["home_yaw_rad"] == pytest.approx(math.radians(-120.0))     # W: z up
    f.fly(2.5, lambda: tilted_hover((-1.0, 1.0, -3.5), math.radians(-20.0), math.radians(-170.0)))
    key = signing_key_from_passphrase("tiltquad")
    f.core.enable_signing(key, 10)
    f.client.enable_signing(key, 20)
    for reader in f.readers:
        reader.enable_signing(key, 30)
    f.signed = True
    f.fly(2.0, tilted_hover)
    # Every message both links stream, at their rates, over the 25 s.
    streamed = {M.mavlink_map[msg_id].msgname for msg_id in set(GCS_LINK_RATES_HZ) | set(ONBOARD_LINK_RATES_HZ)}
    # MISSION_CURRENT from the mission protocol; the truth as asked for.
    assert set(f.checked) == streamed | {"MISSION_CURRENT", "HIL_STATE_QUATERNION"}
    assert f.checked["HIL_STATE_QUATERNION"] >= 18 * 50
    assert 2 * 24 <= f.checked["MISSION_CURRENT"] <= 2 * 25
    assert f.checked["ATTITUDE"] >= 22 * 150 and f.checked["HIGHRES_IMU"] >= 22 * 50
    assert f.checked["GPS_RAW_INT"] >= 22 * (8 + 5) and f.checked["ODOMETRY"] >= 22 * 30
    assert 24 <= f.checked["SYSTEM_TIME"] <= 26                     # onboard only, 1 Hz
    assert 2 + 12 <= f.checked["VIBRATION"] <= 3 + 13                # 0.1 Hz and 0.5 Hz
