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
from gcs_bridge.streams import EARTH_FIELD_NED_GAUSS
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ

M = mavlink
D = np.diag([1.0, -1.0, -1.0])          # internal (z up) <-> NED/FRD
GCS, API = ("127.0.0.1", 14550), ("127.0.0.1", 14540)
HOMES = {"zurich": {}, "south-west": {"SIM_HOME_LAT": -33.45, "SIM_HOME_LON": -70.66, "SIM_HOME_ALT": 520.0}}
#: PX4's (main, sub) mode and HEARTBEAT.base_mode flags but SAFETY_ARMED, per vehicle mode.
PX4_MODES = {FlightMode.HOLD: (4, 3, 29), FlightMode.POSITION: (3, 0, 89), FlightMode.TAKEOFF: (4, 2, 29),
             FlightMode.LAND: (4, 6, 29), FlightMode.OFFBOARD: (6, 0, 29), FlightMode.TRAJECTORY: (4, 4, 29),
             FlightMode.MISSION: (4, 4, 29), FlightMode.RTL: (4, 5, 29), FlightMode.ALTITUDE: (2, 0, 81),
             FlightMode.ORBIT: (3, 1, 17)}
SENSORS = 0x1020FC2F        # gyro, accel, mag, baro, GPS, rate, attitude, yaw, z, xy, motors, AHRS, pre-arm
BATTERY = 0x2000000
F32 = {"rel": 2e-7, "abs": 2e-6}    # float32 on the wire


def euler_rpy(R):
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return roll, pitch, yaw


def quaternion(R):
    return Rotation.from_matrix(R).as_quat(scalar_first=True)


def expected_fields(msg_type, vehicle, state, params):
    """Every field of a telemetry message, from the state record (and the vehicle's status)."""
    t_us = int(state["time_us"])
    est, ref, truth = state["estimate"], state["reference"], state["truth"]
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
        return {"time_boot_ms": t_us // 1000, "coordinate_frame": M.MAV_FRAME_LOCAL_NED, "type_mask": 0,
                **dict(zip("xyz", D @ ref["p_W_m"])), **dict(zip(("vx", "vy", "vz"), D @ ref["v_W_mps"])),
                **dict(zip(("afx", "afy", "afz"), D @ ref["a_W_mps2"])), "yaw": euler_rpy(D @ R_WD @ D)[2],
                "yaw_rate": -(R_WD @ omega_D)[2]}
    if msg_type == "SERVO_OUTPUT_RAW":
        outputs = [round(x) for x in state["outputs"]["outputs_us"]]
        return {"time_usec": t_us & 0xFFFFFFFF, "port": 0, **{f"servo{i + 1}_raw": x for i, x in enumerate(outputs)},
                **{f"servo{i}_raw": 0 for i in range(9, 17)}}
    if msg_type == "HIGHRES_IMU":
        R_true = D @ Rotation.from_quat(truth["q_WB"], scalar_first=True).as_matrix() @ D
        alt = home_alt + truth["p_W_m"][2]
        return {"time_usec": t_us, **dict(zip(("xacc", "yacc", "zacc"), D @ truth["specific_force_B_mps2"])),
                **dict(zip(("xgyro", "ygyro", "zgyro"), D @ truth["omega_B_radps"])),
                **dict(zip(("xmag", "ymag", "zmag"), R_true.T @ EARTH_FIELD_NED_GAUSS)),
                "abs_pressure": 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588, "diff_pressure": 0.0,
                "pressure_alt": alt, "temperature": 25.0, "fields_updated": 0x1FFF, "id": 0}
    if msg_type == "TIMESYNC":
        return {"tc1": 0, "ts1": t_us * 1000}
    if msg_type == "HEARTBEAT":
        main, sub, flags = PX4_MODES[vehicle.mode]
        status = (M.MAV_STATE_CRITICAL if vehicle.failsafe
                  else M.MAV_STATE_ACTIVE if vehicle.armed else M.MAV_STATE_STANDBY)
        return {"type": M.MAV_TYPE_QUADROTOR, "autopilot": M.MAV_AUTOPILOT_PX4,
                "base_mode": flags | (128 if vehicle.armed else 0), "custom_mode": main << 16 | sub << 24,
                "system_status": status, "mavlink_version": 3}
    if msg_type == "SYS_STATUS":
        armable = vehicle.armed or not vehicle.prearm_check()         # armed: the checks passed
        sensors = SENSORS | BATTERY
        health = sensors if armable else sensors & ~M.MAV_SYS_STATUS_PREARM_CHECK
        health &= ~BATTERY if bat["warning"] else ~0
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
    if msg_type == "MISSION_CURRENT":              # no mission in this flight; AUTO.TAKEOFF counts as mission mode
        main, sub, _flags = PX4_MODES[vehicle.mode]
        in_mission = (main, sub) in ((4, 2), (4, 4), (4, 6))
        return {"seq": 0, "total": 0xFFFF, "mission_state": 1, "mission_mode": 1 if in_mission else 2}
    raise AssertionError(f"{msg_type} is not a telemetry message")


def check(msg, vehicle, params):
    """Every field of msg equals what the state says, to the wire's precision."""
    state = vehicle.state
    expected = expected_fields(msg.get_type(), vehicle, state, params)
    assert set(expected) == set(msg.get_fieldnames()), msg.get_type()
    for name, want in expected.items():
        got = getattr(msg, name)
        what = f"{msg.get_type()}.{name}"
        if name in ("lat", "lon", "latitude", "longitude"):    # geodetic: back to local north/east [m], inversely
            lat, lon = (msg.lat, msg.lon) if name in ("lat", "lon") else (msg.latitude, msg.longitude)
            north, east = local_from_geodetic(params["SIM_HOME_LAT"], params["SIM_HOME_LON"], lat * 1e-7, lon * 1e-7)
            assert (north if name in ("lat", "latitude") else east) == pytest.approx(want[1], abs=0.012), what
        elif name in ("q", "q1", "q2", "q3", "q4"):
            names = ("q1", "q2", "q3", "q4")
            q_got = np.array(got if name == "q" else [getattr(msg, n) for n in names])
            q_want = np.array(want if name == "q" else [expected[n] for n in names])
            q_want *= np.sign(q_want @ q_got) or 1.0           # q and -q are the same attitude
            np.testing.assert_allclose(q_got, q_want, rtol=0, atol=2e-6, err_msg=what)
        elif name == "hdg":
            assert min((got - want) % 36000, (want - got) % 36000) <= 1, what
        elif isinstance(want, float) or isinstance(want, np.floating):
            assert got == pytest.approx(want, **F32), what
        elif isinstance(want, list):
            np.testing.assert_allclose(got, want, rtol=2e-7, atol=2e-6, err_msg=what)
        elif name in ("alt", "relative_alt", "vx", "vy", "vz", "altitude"):
            assert abs(got - want) <= 1, what                  # rounded from float32-free values
        else:
            assert got == want, what


class Flight:
    """A vehicle on both PX4 SITL links; every datagram the links send is decoded and checked."""

    def __init__(self, home):
        self.params = ParameterTable(home)
        self.vehicle = Vehicle(self.params)
        self.core = BridgeCore(self.vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, GCS),
                                              LinkConfig("api", ONBOARD_LINK_RATES_HZ, API, phase_us=6000)])
        self.vehicle.add_task(self.vehicle.tick_hz, self.core.tick)
        self.client = Codec(255, 190)
        self.readers = [Codec(250, 190), Codec(250, 190)]
        self.checked = Counter()
        self.seq = [None, None]
        self.signed = False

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
                        check(msg, self.vehicle, self.params)
                        self.checked[msg.get_type()] += 1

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
    assert set(f.checked) == streamed | {"MISSION_CURRENT"}         # that one from the mission protocol, 1 Hz
    assert 2 * 24 <= f.checked["MISSION_CURRENT"] <= 2 * 25
    assert f.checked["ATTITUDE"] >= 22 * 150 and f.checked["HIGHRES_IMU"] >= 22 * 50
