"""End to end over real UDP: plans and identity as clients written for PX4 SITL use them. MAVSDK 4.x
uploads and downloads a mission and a geofence and reads PX4's parameters; MAVProxy loads and lists
a waypoint file; QGroundControl's connect sequence (its InitialConnectStateMachine), emulated with
pymavlink, completes without taking a warning path."""

import asyncio
import math
import struct
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.geofence import GeofenceAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point, Polygon
from mavsdk.plugins.info import Version
from mavsdk.plugins.mission import MissionItem, MissionPlan
from pymavlink import mavutil

from firmware_sim.params import PARAM_SPECS
from test_e2e_mavproxy import mavproxy_on

M = mavutil.mavlink
LAT0, LON0 = 47.397742, 8.545594
#: A 20 m square around the home, 10 m up (degrees per metre near Zurich).
SQUARE = [(LAT0 + dn * 9e-6, LON0 + de * 13.3e-6) for dn, de in ((10, 10), (10, -10), (-10, -10), (-10, 10))]


def same(a, b):
    """Two MAVSDK values equal, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=0, abs_tol=1e-6)
    return a == b


def item_fields(item):
    return {name: value for name, value in vars(item).items() if not name.startswith("_")}


async def plans_and_parameters(port):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=30.0)
        assert system is not None
        mission, geofence, param, info = (MissionAsync(system), GeofenceAsync(system), ParamAsync(system),
                                          InfoAsync(system))
        version = await info.get_version()
        assert (version.flight_sw_major, version.flight_sw_minor, version.flight_sw_patch) == (1, 16, 0)
        assert version.flight_sw_version_type == Version.FlightSoftwareVersionType.RELEASE

        items = [MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=10.0, speed_m_s=2.0 if i == 0
                             else float("nan"), is_fly_through=i % 2 == 1, acceptance_radius_m=1.5,
                             yaw_deg=90.0 * i if i < 3 else float("nan"), loiter_time_s=3.0 if i == 2 else None)
                 for i, (lat, lon) in enumerate(SQUARE)]
        await mission.upload_mission(MissionPlan(items))
        downloaded = (await mission.download_mission()).mission_items
        assert len(downloaded) == len(items)
        for sent, got in zip(items, downloaded):
            sent_fields, got_fields = item_fields(sent), item_fields(got)
            differ = {k: (v, got_fields[k]) for k, v in sent_fields.items() if not same(v, got_fields[k])}
            assert not differ, differ
        # MISSION_SET_CURRENT is answered by MISSION_CURRENT (item 2 is MAVLink item 3: item 0 has its speed).
        await mission.set_current_mission_item(2)

        fence = GeofenceData(polygons=[Polygon([Point(lat, lon) for lat, lon in SQUARE], FenceType.INCLUSION)],
                             circles=[Circle(Point(LAT0, LON0), 3.0, FenceType.EXCLUSION)])
        await geofence.upload_geofence(fence)
        back = await geofence.download_geofence()
        assert [(p.latitude_deg, p.longitude_deg) for p in back.polygons[0].points] == [
            (round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7) for lat, lon in SQUARE]
        assert back.polygons[0].fence_type == FenceType.INCLUSION
        assert back.circles[0].radius == 3.0 and back.circles[0].fence_type == FenceType.EXCLUSION
        await mission.clear_mission()
        assert not (await mission.download_mission()).mission_items

        # The parameters QGroundControl and PX4 scripts read, with PX4 SITL's values, by PX4's names.
        assert await param.get_param_int("SYS_AUTOSTART") == 10040
        assert await param.get_param_int("COM_RC_IN_MODE") == 1
        assert await param.get_param_int("CAL_ACC0_ID") == 1310988
        assert await param.get_param_int("BAT1_N_CELLS") == 4
        assert abs(await param.get_param_float("MPC_XY_VEL_MAX") - 12.0) < 1e-6
        await param.set_param_float("MPC_XY_VEL_MAX", 8.5)
        assert abs(await param.get_param_float("MPC_XY_VEL_MAX") - 8.5) < 1e-6
        await param.set_param_int("RC_MAP_ROLL", 1)
        assert await param.get_param_int("RC_MAP_ROLL") == 1


def test_mavsdk_mission_geofence_and_px4_parameters(tiltquad_sim):
    sim = tiltquad_sim("--status-interval", "0")
    try:
        asyncio.run(plans_and_parameters(sim.api_remote))
    finally:
        code, out = sim.stop()
    assert code == 0, out
    assert "refused_mission" not in out, out


WAYPOINTS = "QGC WPL 110\n" + "".join(
    f"{seq}\t{int(seq == 0)}\t3\t16\t0.5\t1\t0\tnan\t{lat:.7f}\t{lon:.7f}\t10\t1\n" for seq, (lat, lon) in
    enumerate(SQUARE))


def test_mavproxy_loads_and_lists_a_waypoint_file(tiltquad_sim, tmp_path):
    (tmp_path / "square.txt").write_text(WAYPOINTS)
    sim = tiltquad_sim("--status-interval", "0")
    with mavproxy_on(sim, tmp_path) as console:
        console.expect("Detected vehicle 1:1")
        console.send("wp load square.txt")
        console.expect("Sent all 4 waypoints")
        console.send("wp list")
        console.expect("Requesting 4 waypoints")
        # NAV_WAYPOINT (16) in GLOBAL_RELATIVE_ALT_INT (6): uploaded in frame 3, it comes back as PX4 formats it.
        lines = [console.expect("16 6 47.") for _ in SQUARE]
        for line, (lat, lon) in zip(lines, SQUARE):
            fields = line.split()
            assert abs(float(fields[2]) - lat) < 2e-7 and abs(float(fields[3]) - lon) < 2e-7
            assert fields[4] == "10.000000"
            assert "p1=0.5" in line and "p2=1.0" in line and "p4=nan" in line


class Qgc:
    """QGroundControl's side of the connect sequence on the GCS link, in pymavlink: its GCS
    heartbeat at 1 Hz, and REQUEST_MESSAGE with its timeouts (3 s for the ACK, 3 tries, then 1 s
    for the message)."""

    def __init__(self, port):
        self.master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                                 source_component=190)
        self.next_heartbeat_s = 0.0
        self.statustexts = []
        self.retries = 0            # REQUEST_MESSAGEs sent again: QGroundControl's slow path

    def recv(self, types, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if time.monotonic() >= self.next_heartbeat_s:
                self.master.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
                self.next_heartbeat_s = time.monotonic() + 1.0
            msg = self.master.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.statustexts.append(msg.text)
            if msg.get_type() in types:
                return msg
        return None

    def request_message(self, msg_id, *params):
        """(ACK result, the message or None); None, None if never acknowledged."""
        name = M.mavlink_map[msg_id].msgname if msg_id in M.mavlink_map else None
        for attempt in range(3):
            self.retries += attempt > 0
            p = list(params) + [0.0] * (6 - len(params))
            self.master.mav.command_long_send(1, M.MAV_COMP_ID_AUTOPILOT1, M.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, *p)
            got, ack = None, None
            deadline = time.monotonic() + 3.0
            while ack is None and time.monotonic() < deadline:
                msg = self.recv({"COMMAND_ACK", name}, deadline - time.monotonic())
                if msg is None:
                    break
                if msg.get_type() == "COMMAND_ACK" and msg.command == M.MAV_CMD_REQUEST_MESSAGE:
                    ack = msg.result
                elif msg.get_type() == name:
                    got = msg
            if ack is not None:
                if ack == M.MAV_RESULT_ACCEPTED and got is None:
                    got = self.recv({name}, 1.0)
                return ack, got
        return None, None

    def download(self, mission_type):
        """PlanManager's download: REQUEST_LIST, each item by REQUEST_INT, then the ACK."""
        self.master.mav.mission_request_list_send(1, M.MAV_COMP_ID_AUTOPILOT1, mission_type)
        count = self.recv({"MISSION_COUNT"}, 1.5)
        assert count is not None and count.mission_type == mission_type
        for seq in range(count.count):
            self.master.mav.mission_request_int_send(1, M.MAV_COMP_ID_AUTOPILOT1, seq, mission_type)
            assert self.recv({"MISSION_ITEM_INT"}, 1.5).seq == seq
        self.master.mav.mission_ack_send(1, M.MAV_COMP_ID_AUTOPILOT1, M.MAV_MISSION_ACCEPTED, mission_type)
        return count.count


#: What QGroundControl's PX4 plugin reads once the parameters are in (AirframeComponent,
#: SensorsComponent, PX4RadioComponent, PowerComponent, PX4AutoPilotPlugin, PX4FirmwarePlugin):
#: a missing one is "Parameters are missing from firmware".
QGC_READS = ("SYS_AUTOSTART", "CAL_GYRO0_ID", "CAL_ACC0_ID", "SYS_HAS_MAG", "CAL_MAG0_ID", "COM_RC_IN_MODE",
             "BAT1_SOURCE", "BAT1_V_CHARGED", "BAT1_V_EMPTY", "BAT1_N_CELLS", "SYS_HITL", "MPC_XY_VEL_MAX",
             "COM_DISARM_LAND")


def test_qgroundcontrol_connect_sequence_takes_no_warning_path(tiltquad_sim):
    sim = tiltquad_sim("--status-interval", "0")
    qgc = Qgc(sim.gcs_remote)
    try:
        heartbeat = qgc.recv({"HEARTBEAT"}, 30.0)
        assert heartbeat is not None and heartbeat.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1
        assert heartbeat.autopilot == M.MAV_AUTOPILOT_PX4
        # 1. AUTOPILOT_VERSION: a PX4 release QGroundControl supports (>= 1.4.1), and its capabilities.
        result, version = qgc.request_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert result == M.MAV_RESULT_ACCEPTED and version is not None
        sw = version.flight_sw_version
        assert (sw >> 24, sw >> 16 & 0xFF, sw >> 8 & 0xFF, sw & 0xFF) == (1, 16, 0, M.FIRMWARE_VERSION_TYPE_OFFICIAL)
        for bit in (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
                    M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY, M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE):
            assert version.capabilities & bit
        # FTP, as PX4 SITL's links have it (`mavlink start -x`); QGroundControl reads a PX4's
        # parameters by PARAM_REQUEST_LIST all the same.
        assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_FTP
        # 2. AVAILABLE_MODES (435), 3. COMPONENT_METADATA (397), then COMPONENT_INFORMATION (395): refused at
        # once, so QGroundControl uses its own PX4 tables without waiting 3 x 3 s for each.
        for msg_id, p2 in ((435, 1), (397, 0), (395, 0)):
            result, _ = qgc.request_message(msg_id, p2)
            assert result == M.MAV_RESULT_DENIED and qgc.retries == 0
        # 4. The whole parameter list, every index once.
        qgc.master.mav.param_request_list_send(1, M.MAV_COMP_ID_AUTOPILOT1)
        values = {}
        while len(values) < len(PARAM_SPECS):
            value = qgc.recv({"PARAM_VALUE"}, 5.0)
            assert value is not None, f"{len(values)} of {len(PARAM_SPECS)} parameters"
            assert value.param_count == len(PARAM_SPECS)
            values[value.param_index] = value
        names = {v.param_id: v for v in values.values()}
        missing = [name for name in QGC_READS if name not in names]
        assert not missing, missing
        as_int = {name: struct.unpack("<i", struct.pack("<f", names[name].param_value))[0]      # PX4's bytewise ints
                  for name in ("SYS_AUTOSTART", "SYS_HITL", "COM_RC_IN_MODE", "CAL_GYRO0_ID", "CAL_ACC0_ID",
                               "CAL_MAG0_ID")}
        assert as_int["SYS_AUTOSTART"] != 0 and as_int["SYS_HITL"] == 0 and as_int["COM_RC_IN_MODE"] == 1
        assert all(as_int[name] != 0 for name in ("CAL_GYRO0_ID", "CAL_ACC0_ID", "CAL_MAG0_ID"))
        # 5. Mission, fence and rally (the capabilities say the vehicle has all three): empty, acknowledged.
        assert [qgc.download(t) for t in (0, 1, 2)] == [0, 0, 0]
        assert qgc.retries == 0                 # every request answered the first time
        time.sleep(0.3)
        assert qgc.recv({"MISSION_CURRENT"}, 2.0).total == 0xFFFF
        assert not [t for t in qgc.statustexts if "timeout" in t or "REJ" in t or "IGN" in t], qgc.statustexts
    finally:
        qgc.master.close()
        code, out = sim.stop()
    assert code == 0, out
