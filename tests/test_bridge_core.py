"""gcs_bridge.core against a real Vehicle, without sockets: bytes in, bytes out, lockstep."""

import math
import random
import struct

import numpy as np
import pytest

from pymavlink import mavutil

from controller.trajectories import paper_simulation_1
from firmware_sim.api import FlightMode
from firmware_sim.params import PARAM_SPECS, ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge import ftp, handlers, modes, statustext
from gcs_bridge.codec import (TX_DATAGRAM_BYTES, Codec, SetAttitudeTarget, Timesync, datagrams_of, mavlink,
                              signature_state, signing_key_from_passphrase)
from gcs_bridge.core import PARAM_VALUES_PER_S, BridgeCore
from gcs_bridge.ftp import HEADER
from gcs_bridge.links import GCS_HEARTBEAT_LOSS_US, MAX_PEERS_PER_LINK, LinkConfig
from gcs_bridge.statustext import StatusTexts
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ

M = mavlink
GCS_REMOTE = ("127.0.0.1", 14550)
API_REMOTE = ("127.0.0.1", 14540)
NAN = float("nan")
INF = float("inf")


class Client:
    """A ground station on one link: its own codec, and an inbox of what the vehicle sent it."""

    def __init__(self, harness, link, address, system_id=255, component_id=190):
        self.harness, self.link, self.address = harness, link, address
        self.codec = Codec(system_id, component_id)
        self.inbox = []

    def send(self, msg):
        self.harness.core.receive(self.link, self.codec.encode(msg), self.address)
        self.harness.pump()

    def send_raw(self, data):
        self.harness.core.receive(self.link, data, self.address)
        self.harness.pump()

    def take(self, msg_type=None):
        out = [m for m in self.inbox if msg_type is None or m.get_type() == msg_type]
        self.inbox = [m for m in self.inbox if m not in out]
        return out

    def command(self, command, *params, target=(1, 1)):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(M.MAVLink_command_long_message(*target, command, 0, *p))
        acks = self.take("COMMAND_ACK")
        assert [a.command for a in acks] == [command]
        return acks[0]


class Harness:
    """A vehicle with a BridgeCore on PX4 SITL's two links; routes frames to client inboxes."""

    def __init__(self, ftp_root=None, **params):
        self.vehicle = Vehicle(ParameterTable(params))
        self.core = BridgeCore(self.vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, GCS_REMOTE),
                                              LinkConfig("api", ONBOARD_LINK_RATES_HZ, API_REMOTE)], ftp_root=ftp_root)
        self.vehicle.add_task(self.vehicle.tick_hz, self.core.tick)
        self.clients = {}
        self.gcs = self.client(0, GCS_REMOTE)
        self.api = self.client(1, API_REMOTE)

    def client(self, link, address, **kw):
        c = self.clients[(link, address)] = Client(self, link, address, **kw)
        return c

    def pump(self):
        for link, destinations, frames in self.core.take_outgoing():
            for address in destinations:
                client = self.clients.get((link, address))
                if client is not None:
                    for frame in frames:
                        client.inbox += client.codec.decode(frame).messages

    def step(self, seconds):
        ticks = int(round(seconds * self.vehicle.tick_hz))
        for _ in range(ticks // 10):
            self.vehicle.step(10)
            self.pump()
        self.vehicle.step(ticks % 10)
        self.pump()

    def fly_until(self, condition, timeout_s, stream=None, period_s=0.05):
        """Step (calling stream() every period_s, like a client streaming setpoints) until condition()."""
        for _ in range(int(timeout_s / period_s)):
            if stream is not None:
                stream()
            self.step(period_s)
            if condition():
                return True
        return False


@pytest.fixture
def h():
    return Harness()


def texts(client):
    """The STATUSTEXTs a client received, chunks joined as MAVLink 2 readers join them."""
    out, chunks = [], {}
    for m in client.take("STATUSTEXT"):
        if m.id == 0:
            out.append(m.text)
            continue
        chunks.setdefault(m.id, []).append(m.text)
        if len(m.text) < 50:
            out.append("".join(chunks.pop(m.id)))
    return out


def test_heartbeat_identifies_a_px4_quadrotor(h):
    h.step(0.01)
    (hb,) = h.gcs.take("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == modes.custom_mode(FlightMode.HOLD)
    assert hb.base_mode & modes.MODE_FLAG_CUSTOM and not hb.base_mode & modes.MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert len(h.api.take("HEARTBEAT")) == 1


def test_heartbeat_system_status_is_px4s():
    h = Harness()
    h.vehicle.inject_fault("motor_stop", 2)                # the pre-arm checks fail: UNINIT, not STANDBY
    h.step(1.0)
    assert h.vehicle.prearm_check() and h.gcs.take("HEARTBEAT")[-1].system_status == M.MAV_STATE_UNINIT
    h.vehicle.commander.terminate("test")
    h.step(1.0)
    heartbeat = h.gcs.take("HEARTBEAT")[-1]
    assert heartbeat.system_status == M.MAV_STATE_FLIGHT_TERMINATION                        # 8, not POWEROFF
    assert heartbeat.custom_mode == 10 << 16                   # PX4's TERMINATION mode, until a reboot


def test_default_rates_on_the_simulated_clock(h):
    h.step(1.0)
    counts = {}
    for client in (h.gcs, h.api):
        for m in client.take():
            counts[(client.link, m.get_type())] = counts.get((client.link, m.get_type()), 0) + 1
    # One second of ticks spans both ends of the interval grid: n or n + 1 of each.
    for key, rate in [((0, "ATTITUDE"), 50), ((1, "ATTITUDE"), 100), ((0, "HEARTBEAT"), 1),
                      ((1, "HIGHRES_IMU"), 50), ((1, "LOCAL_POSITION_NED"), 30), ((1, "TIMESYNC"), 10)]:
        assert counts[key] in (rate, rate + 1), key
    assert (0, "HIGHRES_IMU") not in counts


def test_telemetry_content_at_rest(h):
    h.step(0.1)
    (status,) = h.gcs.take("SYS_STATUS")
    assert status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    home = h.gcs.take("HOME_POSITION")[0]
    assert home.latitude == round(47.397742e7) and home.altitude == 488000
    gpi = h.gcs.take("GLOBAL_POSITION_INT")[-1]
    assert abs(gpi.lat - home.latitude) <= 1 and abs(gpi.relative_alt) < 50
    assert h.gcs.take("EXTENDED_SYS_STATE")[0].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    servo = h.gcs.take("SERVO_OUTPUT_RAW")[-1]
    outputs = [getattr(servo, f"servo{i}_raw") for i in range(1, 9)]
    assert all(800 <= v <= 2200 for v in outputs)
    imu = h.api.take("HIGHRES_IMU")[-1]
    # FRD: at rest the accelerometer reads -g on z, and its bias (SIM_ACC_BIAS0, 0.2 m/s^2) and noise.
    assert imu.zacc == pytest.approx(-9.81, abs=0.7)
    assert imu.zacc == pytest.approx(-h.vehicle.state["sensors"]["imu"]["accel_B_mps2"][2], rel=1e-6)


def test_preflight_calibration_as_px4s_commander_reads_it(h):
    cal = M.MAV_CMD_PREFLIGHT_CALIBRATION
    h.step(2.0)
    assert h.gcs.command(cal, 1).result == M.MAV_RESULT_ACCEPTED                   # the gyro
    assert h.gcs.command(cal, 0, 0, 0, 0, 2).result == M.MAV_RESULT_TEMPORARILY_REJECTED   # busy
    h.step(1.0)
    assert h.gcs.take("HEARTBEAT")[-1].system_status == M.MAV_STATE_CALIBRATING
    h.step(1.5)
    assert "[cal] calibration done: gyro" in texts(h.gcs)
    assert h.gcs.command(cal, 0, 0, 0, 0, 2).result == M.MAV_RESULT_ACCEPTED       # the level
    h.step(1.0)
    assert "[cal] calibration done: level" in texts(h.gcs)
    assert h.gcs.command(cal, 0, 0, 0, 0, 1).result == M.MAV_RESULT_UNSUPPORTED    # the accelerometer
    assert any("turned by hand" in t for t in texts(h.gcs))
    assert h.gcs.command(cal).result == M.MAV_RESULT_ACCEPTED                      # all 0: an RC calibration's end
    h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert h.gcs.command(cal, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED       # armed


def test_every_command_is_acknowledged(h):
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.armed
    ack = h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == M.MAV_RESULT_ACCEPTED and not h.vehicle.armed
    assert (ack.target_system, ack.target_component) == (255, 190)
    # PX4's answers: a param1 that rounds to neither 0 nor 1 is UNSUPPORTED; 0.6 rounds to "arm".
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 7).result == M.MAV_RESULT_UNSUPPORTED
    assert any("Unsupported ARM_DISARM param: 7.000" in t for t in texts(h.gcs))
    # An unknown command: the ACK says it, and no STATUSTEXT (PX4's commander says nothing either,
    # and clients that poll, as MAVSDK's camera plugin does, would flood the ground station).
    assert h.gcs.command(M.MAV_CMD_DO_PARACHUTE).result == M.MAV_RESULT_UNSUPPORTED
    assert texts(h.gcs) == []
    # PX4 DENIES a COMMAND_LONG whose p5 and p6 are INT32_MAX (COMMAND_INT's "not given" in the wrong message).
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 2**31 - 1, 2**31 - 1).result == \
        M.MAV_RESULT_DENIED and not h.vehicle.armed
    assert any("param5/param6 invalid" in t for t in texts(h.gcs))
    # COMMAND_INT too, and NaN in unused parameters (as MAVSDK sends) means "unset".
    h.gcs.send(M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, NAN, NAN, NAN,
                                             0, 0, NAN))
    assert h.gcs.take("COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED and h.vehicle.armed


def test_modes_and_refusals(h):
    base = modes.MODE_FLAG_CUSTOM
    # In the air, where PX4 refuses a mode that cannot run (disarmed, it accepts any).
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert h.gcs.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, 488.0 + 2.0).result == 0
    assert h.fly_until(lambda: h.vehicle.mode is FlightMode.HOLD, timeout_s=15.0)
    texts(h.gcs)
    ack = h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, modes.Px4MainMode.OFFBOARD, NAN)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    refusals = texts(h.gcs)
    assert len(refusals) == 1 and "Offboard denied" in refusals[0]     # said once, by the vehicle
    # AUTO.MISSION without a mission, and POSCTL without manual control: refused with PX4's text and why.
    # Every refused mode switch is TEMPORARILY_REJECTED, as PX4's commander answers it.
    ack = h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.MISSION)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Switching to Mission is currently not available: no valid mission" in texts(h.gcs)
    ack = h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.FOLLOW_TARGET)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("AUTO.FOLLOW_TARGET not available: this vehicle flies AUTO.LOITER, POSCTL" in t for t in texts(h.gcs))
    # What PX4's commander does not read as a mode changes nothing, ACCEPTED: no flag, an unknown main mode.
    assert h.gcs.command(M.MAV_CMD_DO_SET_MODE, 0, 3, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, 8, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.mode is FlightMode.HOLD
    ack = h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.RTGS)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED and "Unsupported auto mode" in texts(h.gcs)
    ack = h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, modes.Px4MainMode.POSCTL, 0)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED and h.vehicle.mode is FlightMode.HOLD
    assert any("Switching to Position is currently not available: no manual control" in t for t in texts(h.gcs))
    h.gcs.send(M.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))        # sticks centred
    ack = h.gcs.command(M.MAV_CMD_DO_SET_MODE, base, modes.Px4MainMode.POSCTL, 0)
    assert ack.result == M.MAV_RESULT_ACCEPTED and h.vehicle.mode is FlightMode.POSITION
    assert "Mode HOLD -> POSITION" in texts(h.gcs)
    # The SET_MODE message is acknowledged as DO_SET_MODE.
    h.gcs.send(M.MAVLink_set_mode_message(1, base, modes.custom_mode(FlightMode.HOLD)))
    (ack,) = h.gcs.take("COMMAND_ACK")
    assert (ack.command, ack.result) == (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)
    assert h.vehicle.mode is FlightMode.HOLD and "Mode POSITION -> HOLD" in texts(h.gcs)
    h.step(1.0)
    assert h.gcs.take("HEARTBEAT")[-1].custom_mode == modes.custom_mode(FlightMode.HOLD)


def test_a_trajectory_flight_shows_as_px4_auto_mission(h):
    h.vehicle.fly_trajectory(paper_simulation_1().lifted(2.0))
    h.step(1.0)
    hb = h.gcs.take("HEARTBEAT")[-1]
    assert modes.split_custom_mode(hb.custom_mode) == (modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.MISSION)
    assert mavutil.mode_string_v10(hb) == "MISSION"        # as pymavlink (and MAVProxy) name it


def hovering(vehicle) -> bool:
    """In HOLD at rest where the reference holds (a take-off holds from NAV_MC_ALT_RAD below its altitude on)."""
    reference = vehicle.commander.reference
    arrived = np.linalg.norm(vehicle.state["estimate"]["p_W_m"] - reference.target_position) < 0.05
    return vehicle.mode is FlightMode.HOLD and reference.is_settled(vehicle.time_us * 1e-6) and arrived


def test_takeoff_altitude_is_amsl_as_on_px4(h):
    # QGroundControl's order: NAV_TAKEOFF while disarmed selects the mode (ACCEPTED), arming takes off.
    assert h.gcs.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, 488.0 + 3.0).result == 0
    assert h.vehicle.mode is FlightMode.TAKEOFF and not h.vehicle.armed
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    assert h.fly_until(lambda: hovering(h.vehicle), timeout_s=15.0)
    assert h.gcs.take("LOCAL_POSITION_NED")[-1].z == pytest.approx(-3.0, abs=0.06)
    # COMMAND_INT says which altitude it means by its frame.
    def takeoff_int(frame, z):
        h.gcs.send(M.MAVLink_command_int_message(1, 1, frame, M.MAV_CMD_NAV_TAKEOFF, 0, 0, NAN, 0, 0, NAN, 0, 0, z))
        return h.gcs.take("COMMAND_ACK")[0].result
    assert takeoff_int(M.MAV_FRAME_LOCAL_NED, 3.0) == 9          # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME
    assert takeoff_int(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 3.5) == M.MAV_RESULT_ACCEPTED
    assert h.fly_until(lambda: hovering(h.vehicle), timeout_s=15.0)
    assert not any("takeoff altitude" in t for t in texts(h.gcs))
    # An altitude below the vehicle's: it does not descend, and says so (PX4's Takeoff).
    assert h.gcs.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, 10.0).result == 0
    assert "Already higher than takeoff altitude" in texts(h.gcs)
    assert h.fly_until(lambda: hovering(h.vehicle), timeout_s=15.0)
    assert h.gcs.take("LOCAL_POSITION_NED")[-1].z == pytest.approx(-3.5, abs=0.06)
    # None given: MIS_TAKEOFF_ALT above the vehicle.
    z_before = h.vehicle.state["estimate"]["p_W_m"][2]
    assert h.gcs.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN).result == 0
    assert "Using default takeoff altitude: 2.5 m" in texts(h.gcs)
    assert h.fly_until(lambda: hovering(h.vehicle), timeout_s=15.0)
    assert h.gcs.take("LOCAL_POSITION_NED")[-1].z == pytest.approx(-(z_before + 2.5), abs=0.06)


def test_message_intervals(h):
    imu = M.MAVLINK_MSG_ID_HIGHRES_IMU
    assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, imu, 1).result == 0      # 1 us -> one per tick
    assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    h.gcs.take()
    h.step(0.5)
    assert len(h.gcs.take("HIGHRES_IMU")) == 500 and not h.gcs.take("ATTITUDE")
    h.gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, imu)
    (interval,) = h.gcs.take("MESSAGE_INTERVAL")
    assert (interval.message_id, interval.interval_us) == (imu, 1000)
    h.gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, 12345)
    assert h.gcs.take("MESSAGE_INTERVAL")[0].interval_us == 0                   # "not available", as PX4 answers
    # What PX4 cannot do FAILED, said by the ACK alone: an unknown message, the heartbeat, a response target.
    assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1000).result == M.MAV_RESULT_FAILED
    assert texts(h.gcs) == []
    assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 1000).result == M.MAV_RESULT_FAILED
    assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, imu, 1000, 0, 0, 0, 0, 1).result == M.MAV_RESULT_FAILED
    # An interval of NaN (or 0) is the default, as on PX4; REQUEST_MESSAGE(MESSAGE_INTERVAL) asks for it.
    assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, imu, NAN).result == M.MAV_RESULT_ACCEPTED
    h.gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_MESSAGE_INTERVAL, imu)
    assert h.gcs.take("MESSAGE_INTERVAL")[0].interval_us == 0                    # not streamed on the GCS link


def test_ftp_is_served_on_every_link_when_the_vehicle_has_files(tmp_path):
    (tmp_path / "notes.txt").write_bytes(b"hello")
    list_root = bytes(HEADER.pack(0, 0, ftp.LIST_DIRECTORY, 2, 0, 0, 0, 0)) + b"/\0"
    request = M.MAVLink_file_transfer_protocol_message(0, 1, 1, list(list_root.ljust(251, b"\0")))
    without = Harness()
    without.api.send(request)
    assert not without.api.take("FILE_TRANSFER_PROTOCOL") and without.core.stats["ignored"] == 1
    h = Harness(ftp_root=tmp_path)
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    assert h.api.take("AUTOPILOT_VERSION")[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_FTP
    for client in (h.gcs, h.api):
        client.send(request)
        (reply,) = client.take("FILE_TRANSFER_PROTOCOL")
        assert (reply.target_system, reply.target_component) == (255, 190)
        assert bytes(reply.payload[HEADER.size:HEADER.size + 14]) == b"S\0S\0Fnotes.txt\t5"[:14]
    # It writes files: with signing on, only a signed request is served.
    h.core.enable_signing(signing_key_from_passphrase("secret"), timestamp_10us=10)
    h.api.send(request)
    assert not h.api.take("FILE_TRANSFER_PROTOCOL") and h.core.stats["unsigned_refused"] == 1


def test_streams_px4_has_and_the_vehicle_has_no_data_for(h):
    """SET_MESSAGE_INTERVAL of RC_CHANNELS, DISTANCE_SENSOR, ADSB_VEHICLE: PX4 configures the
    stream and sends when data comes (MAVSDK's set_rate_rc_status raised on a FAILED)."""
    for msg_id in (M.MAVLINK_MSG_ID_RC_CHANNELS, M.MAVLINK_MSG_ID_DISTANCE_SENSOR, M.MAVLINK_MSG_ID_ADSB_VEHICLE):
        assert h.api.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 200_000).result == M.MAV_RESULT_ACCEPTED
        h.api.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id)
        assert [(m.message_id, m.interval_us) for m in h.api.take("MESSAGE_INTERVAL")] == [(msg_id, 200_000)]
        # Nothing to send on request either: DENIED, PX4's answer for a stream that could not send.
        assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, msg_id).result == M.MAV_RESULT_DENIED
    h.step(1.0)
    assert not h.api.take("RC_CHANNELS") and not h.api.take("DISTANCE_SENSOR") and not h.api.take("ADSB_VEHICLE")
    assert texts(h.api) == []
    assert h.api.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_RC_CHANNELS, -1).result == 0
    h.api.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_RC_CHANNELS)
    assert h.api.take("MESSAGE_INTERVAL")[0].interval_us == 0
    # A message PX4 has no stream for (RAW_IMU) still FAILS, and so does AUTOPILOT_VERSION, which the
    # vehicle has but sends on request only (not a silent stream).
    assert h.api.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_RAW_IMU, 1000).result == M.MAV_RESULT_FAILED
    assert h.api.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                         1e6).result == M.MAV_RESULT_FAILED


def test_message_intervals_past_an_int32_as_px4(h):
    attitude = M.MAVLINK_MSG_ID_ATTITUDE
    # PX4 keeps an interval in an int (held at INT32_MAX), and stops a stream of 1e-6 Hz or less.
    for interval_us, kept_us in ((2.0**31, 2**31 - 1), (1e11, 2**31 - 1), (1e13, 0), (math.inf, 0), (-math.inf, 0),
                                 (0.5, 1000)):                   # under 1 us: the fastest (a tick), not the default
        assert h.gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, interval_us).result == M.MAV_RESULT_ACCEPTED
        h.gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, attitude)
        h.gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_MESSAGE_INTERVAL, attitude)
        assert [m.interval_us for m in h.gcs.take("MESSAGE_INTERVAL")] == [kept_us, kept_us], interval_us


def test_requested_messages(h):
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    (version,) = h.api.take("AUTOPILOT_VERSION")
    for bit in (M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
                M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET, M.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
        assert version.capabilities & bit
    assert not version.capabilities & M.MAV_PROTOCOL_CAPABILITY_FTP       # no files, as PX4 without FTP
    assert h.api.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == 0
    assert len(h.api.take("AUTOPILOT_VERSION")) == 1
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    assert len(h.api.take("HOME_POSITION")) == 1
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN).result == 0    # MAVSDK asks
    (origin,) = h.api.take("GPS_GLOBAL_ORIGIN")
    params = h.vehicle.params
    assert (origin.latitude, origin.longitude, origin.altitude) == (
        round(params["SIM_HOME_LAT"] * 1e7), round(params["SIM_HOME_LON"] * 1e7), round(params["SIM_HOME_ALT"] * 1e3))
    # What the vehicle has not is DENIED, PX4's answer for a message without a stream: QGroundControl
    # then goes on without component metadata (397, 395) and with its own PX4 mode table (435).
    for msg_id in (397, 395, 435):
        assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, msg_id, 1).result == M.MAV_RESULT_DENIED
    # A streamed message on request: to the requester only, or to the whole link (p7 = 2).
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HIGHRES_IMU).result == 0
    (imu,) = h.api.take("HIGHRES_IMU")
    assert imu.time_usec == h.vehicle.time_us and not h.gcs.take("HIGHRES_IMU")
    h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 2)
    assert len(h.api.take("ATTITUDE")) == 1
    # The origin follows SIM_HOME_*.
    h.api.send(M.MAVLink_param_set_message(1, 1, b"SIM_HOME_ALT", 500.0, M.MAV_PARAM_TYPE_REAL32))
    h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert h.api.take("HOME_POSITION")[0].altitude == 500_000
    h.gcs.take()
    h.step(0.5)                         # and so does the compiled GLOBAL_POSITION_INT
    positions = h.gcs.take("GLOBAL_POSITION_INT")
    assert positions and all(abs(m.alt - 500_000) < 100 for m in positions)


def test_parameter_protocol(h):
    table = h.vehicle.params
    h.gcs.send(M.MAVLink_param_request_list_message(1, 1))
    h.step(0.2)
    values = h.gcs.take("PARAM_VALUE")
    assert len(values) == len(table) and {v.param_index for v in values} == set(range(len(table)))
    assert all(v.param_count == len(table) for v in values)
    by_name = {v.param_id: v for v in values}
    assert by_name["CTL_KP1"].param_value == pytest.approx(7.5)
    assert by_name["PWM_MAIN_MIN1"].param_type == M.MAV_PARAM_TYPE_INT32
    # Live edit within range: the vehicle's table changes and everyone hears of it.
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", 8.0, M.MAV_PARAM_TYPE_REAL32))
    assert h.gcs.take("PARAM_VALUE")[0].param_value == pytest.approx(8.0) and table["CTL_KP1"] == 8.0
    assert h.api.take("PARAM_VALUE")[0].param_id == "CTL_KP1"
    # Out of range: refused, the old value is repeated, a STATUSTEXT says why.
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", 1e6, M.MAV_PARAM_TYPE_REAL32))
    assert h.gcs.take("PARAM_VALUE")[0].param_value == pytest.approx(8.0)
    assert any("outside" in t for t in texts(h.gcs))
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
    assert any("unknown parameter" in t for t in texts(h.gcs)) and not h.gcs.take("PARAM_VALUE")
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", NAN, M.MAV_PARAM_TYPE_REAL32))
    assert table["CTL_KP1"] == 8.0 and h.gcs.take("PARAM_VALUE")[0].param_value == pytest.approx(8.0)
    # Reads by name and by index.
    h.gcs.send(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert h.gcs.take("PARAM_VALUE")[0].param_value == pytest.approx(2.5)
    h.gcs.send(M.MAVLink_param_request_read_message(1, 1, b"", 0))
    assert h.gcs.take("PARAM_VALUE")[0].param_index == 0
    h.gcs.send(M.MAVLink_param_request_read_message(1, 1, b"", 10_000))
    assert not h.gcs.take("PARAM_VALUE") and h.core.stats["refused_params"] == 4


def test_parameter_messages_must_name_this_system_as_on_px4(h):
    h.gcs.send(M.MAVLink_param_request_list_message(0, 1))
    h.gcs.send(M.MAVLink_param_request_read_message(0, 1, b"MIS_TAKEOFF_ALT", -1))
    h.gcs.send(M.MAVLink_param_set_message(0, 1, b"CTL_KP1", 8.0, M.MAV_PARAM_TYPE_REAL32))
    h.step(0.2)
    assert not h.gcs.take("PARAM_VALUE") and h.vehicle.params["CTL_KP1"] == 7.5
    assert h.core.stats["wrong_target"] == 3


def test_parameter_writes_are_read_by_their_type_as_px4_reads_them(h):
    def bytewise(n):
        return struct.unpack("<f", struct.pack("<i", n))[0]
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"SIM_SEED", bytewise(10_000_000), M.MAV_PARAM_TYPE_INT32))
    (value,) = h.gcs.take("PARAM_VALUE")
    assert h.vehicle.params["SIM_SEED"] == 10_000_000 and value.param_value == bytewise(10_000_000)
    # Bytes that are a signalling NaN's, both ways exactly (a float64 on the way would quiet them).
    snan_int = 0x7F800001 + 1_000_000
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"SIM_SEED", 0.0, M.MAV_PARAM_TYPE_INT32))
    h.gcs.take()
    frame = bytearray(h.gcs.codec.encode(M.MAVLink_param_set_message(1, 1, b"SIM_SEED", 1.0, M.MAV_PARAM_TYPE_INT32)))
    frame[10:14] = struct.pack("<i", snan_int)                  # param_value, the payload's first field
    frame[-2:] = struct.pack("<H", M.x25crc(frame[1:-2] + bytes([M.MAVLink_param_set_message.crc_extra])).crc)
    h.gcs.send_raw(bytes(frame))
    (value,) = h.gcs.take("PARAM_VALUE")
    assert h.vehicle.params["SIM_SEED"] == snan_int
    assert value.get_msgbuf()[10:14] == struct.pack("<i", snan_int)
    # pymavlink's C cast of an integer, sent as INT32 or REAL32, is still understood.
    for param_type in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_REAL32):
        h.gcs.send(M.MAVLink_param_set_message(1, 1, b"PWM_MAIN_MIN1", 1100.0, param_type))
        assert h.vehicle.params["PWM_MAIN_MIN1"] == 1100
    # A float parameter sent as INT32: refused, unchanged, its value repeated, counted.
    h.gcs.take()
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", bytewise(8), M.MAV_PARAM_TYPE_INT32))
    (value,) = h.gcs.take("PARAM_VALUE")
    assert h.vehicle.params["CTL_KP1"] == 7.5 and value.param_value == pytest.approx(7.5)
    assert any("type mismatch" in t for t in texts(h.gcs)) and h.core.stats["refused_params"] == 1


def test_the_repeat_filter_of_statustexts_stays_bounded():
    said = StatusTexts()
    for i in range(20_000):
        assert said.messages(f"text {i}", 6, 0)
    assert len(said._last_us) <= statustext._REMEMBERED
    assert not said.messages("text 19999", 6, 500_000)          # the latest are still remembered


def test_timesync_ping_mission_and_no_ftp(h):
    h.step(0.5)
    h.api.take()
    h.api.send(Timesync(0, 123456789, 1, 1))
    (reply,) = h.api.take("TIMESYNC")
    assert (reply.tc1, reply.ts1) == (h.vehicle.time_us * 1000, 123456789)
    h.api.send(M.MAVLink_ping_message(42, 7, 0, 0))
    (pong,) = h.api.take("PING")
    assert (pong.time_usec, pong.seq, pong.target_system, pong.target_component) == (42, 7, 255, 190)
    h.gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert h.gcs.take("MISSION_COUNT")[0].count == 0
    # FTP (MAVProxy asks for "@PARAM/param.pck" on connect): ignored, as by a PX4 built without it.
    payload = list(bytes([0, 0, 0, 4, 16, 0, 0, 0, 0, 0, 0, 0]) + b"@PARAM/param.pck".ljust(239, b"\0"))
    ignored = h.core.stats["ignored"]
    h.gcs.send(M.MAVLink_file_transfer_protocol_message(0, 1, 1, payload))
    assert not h.gcs.take("FILE_TRANSFER_PROTOCOL") and h.core.stats["ignored"] == ignored + 1


def test_bad_input_is_counted_and_refused(h):
    good = h.gcs.codec.encode(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    h.gcs.send_raw(good[:-1] + bytes([good[-1] ^ 0xFF]))
    h.gcs.send_raw(good[:9])
    h.gcs.send_raw(b"\x00garbage")
    frame = bytearray(h.gcs.codec.encode(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
    frame[7:10] = (60000).to_bytes(3, "little")
    h.gcs.send_raw(bytes(frame))
    # Commands and setpoints for another system: ignored, counted, not acknowledged.
    h.gcs.send(M.MAVLink_command_long_message(2, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    h.gcs.send(M.MAVLink_set_position_target_local_ned_message(0, 7, 1, 1, 0, 0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0))
    assert not h.gcs.take("COMMAND_ACK") and not h.vehicle.armed
    # Setpoints with infinities, a quaternion of no direction, bad frames: refused with a reason.
    h.gcs.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, INF, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0))
    h.gcs.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [0.0, 0, 0, 0], 0, 0, 0, 0.5))
    h.gcs.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 5, 0, 0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0))
    h.gcs.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, 0, 0, -1e6, 0, 0, 0, 0, 0, 0, 0, 0))
    reasons = " | ".join(texts(h.gcs))
    for words in ("position[0] is inf", "has no direction", "coordinate frame 5", "REF_POS_MAX"):
        assert words in reasons
    s = h.core.stats
    assert (s["bad_crc"], s["truncated"], s["bad_prefix"], s["unknown_message"]) == (1, 1, 1, 1)
    assert s["wrong_target"] == 2 and s["refused_setpoints"] == 4
    h.step(0.1)
    assert h.gcs.take("HEARTBEAT")          # still running


def test_repeated_refusals_are_rate_limited(h):
    for _ in range(50):
        h.gcs.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [0.0, 0, 0, 0], 0, 0, 0, 0.5))
    assert len(texts(h.gcs)) == 1
    assert h.core.stats["refused_setpoints"] == 50 and h.core.stats["statustext_suppressed"] == 49


def test_long_statustext_is_chunked(h):
    h.core.statustext("x" * 120, 6)
    h.pump()
    chunks = h.gcs.take("STATUSTEXT")
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and len({c.id for c in chunks}) == 1 and chunks[0].id
    assert "".join(c.text for c in chunks) == "x" * 120


def test_several_ground_stations(h):
    other = h.client(0, ("127.0.0.1", 40001), system_id=254)
    other.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    h.step(1.0)
    assert h.gcs.take("HEARTBEAT") and other.take("HEARTBEAT")
    other.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert not h.gcs.take("COMMAND_ACK")            # the reply went to the sender only
    assert "Armed" in texts(h.gcs)                  # the event went to everyone


def test_ground_station_heartbeat_loss_is_noticed(h):
    h.gcs.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    h.step(GCS_HEARTBEAT_LOSS_US / 1e6 + 0.5)
    assert h.core.stats["gcs_lost"] == 1
    assert any("GCS lost" in t for t in texts(h.api))


def test_a_ground_station_that_moves_to_another_port_is_not_lost(h):
    heartbeat = M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    h.gcs.send(heartbeat)
    moved = h.client(0, ("127.0.0.1", 40004))                # the same system 255, a new source port
    for _ in range(7):
        h.step(1.0)
        moved.send(heartbeat)
    assert h.core.stats["gcs_lost"] == 0 and not any("GCS lost" in t for t in texts(h.api))
    h.step(GCS_HEARTBEAT_LOSS_US / 1e6 + 0.5)                   # then gone from both: lost once
    assert h.core.stats["gcs_lost"] == 1 and sum("GCS lost" in t for t in texts(h.api)) == 1


def test_parameter_lists_are_sent_one_requester_after_another(h):
    """Requesters from many source ports cannot hold a ground station's list back: a list each
    for at most MAX_PEERS_PER_LINK peers (an evicted peer's goes with it), taken in turn."""
    for port in range(41000, 41030):
        h.client(0, ("127.0.0.1", port)).send(M.MAVLink_param_request_list_message(1, 1))
    assert sum(len(q) for q in h.core.links[0].param_queues.values()) <= MAX_PEERS_PER_LINK * len(PARAM_SPECS)
    h.gcs.send(M.MAVLink_param_request_list_message(1, 1))
    h.gcs.take()
    # Its list among at most 8: the whole table within 8 lists' time, not behind 30.
    h.step(MAX_PEERS_PER_LINK * len(PARAM_SPECS) / PARAM_VALUES_PER_S + 0.05)
    assert {v.param_index for v in h.gcs.take("PARAM_VALUE")} == set(range(len(PARAM_SPECS)))


def test_with_signing_unsigned_parameter_lists_cannot_crowd_out_a_signed_ground_station(h):
    """Unsigned PARAM_REQUEST_LISTs are answered (they only ask), from addresses that are no
    peers: at most MAX_PEERS_PER_LINK lists wait, theirs dropped before a peer's."""
    key = signing_key_from_passphrase("secret")
    h.core.enable_signing(key, timestamp_10us=10)
    h.gcs.codec.enable_signing(key, timestamp_10us=100)
    h.gcs.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))           # a peer
    h.gcs.send(M.MAVLink_param_request_list_message(1, 1))
    for port in range(42000, 42300):
        h.client(0, ("127.0.0.1", port)).send(M.MAVLink_param_request_list_message(1, 1))
    assert len(h.core.links[0].param_queues) <= MAX_PEERS_PER_LINK
    assert GCS_REMOTE in h.core.links[0].param_queues
    h.gcs.take()
    h.step(MAX_PEERS_PER_LINK * len(PARAM_SPECS) / PARAM_VALUES_PER_S + 0.05)
    assert {v.param_index for v in h.gcs.take("PARAM_VALUE")} == set(range(len(PARAM_SPECS)))


def test_signing_refuses_unsigned_commands(h):
    key = signing_key_from_passphrase("secret")
    h.core.enable_signing(key, timestamp_10us=10)
    ack = h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_DENIED and not h.vehicle.armed
    h.gcs.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, 0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0))
    h.gcs.send(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", 8.0, M.MAV_PARAM_TYPE_REAL32))
    assert h.vehicle.params["CTL_KP1"] == 7.5 and h.core.stats["unsigned_refused"] == 3
    # Telemetry still flows (and is signed); a client with the key is obeyed.
    h.gcs.codec.enable_signing(key, timestamp_10us=100)
    h.gcs.take()
    h.step(0.1)
    assert all(m.get_signed() for m in h.gcs.take())
    assert h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED and h.vehicle.armed
    wrong = h.client(0, ("127.0.0.1", 40002), system_id=250)
    wrong.codec.enable_signing(signing_key_from_passphrase("guess"), timestamp_10us=100)
    assert wrong.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_DENIED
    assert h.core.stats["bad_signature"] == 1 and h.vehicle.armed


def test_a_signature_refused_for_its_timestamp_says_so(h):
    """MAVLink's signing rule: the link's clock is the newest timestamp it has seen, and a new
    sender more than a minute behind it is refused. A sender with the key and a clock a year
    ahead moves it on; a sender with the key and the right clock is then told why it is refused
    (a stale timestamp), not that its signature is bad."""
    key = signing_key_from_passphrase("secret")
    h.core.enable_signing(key, timestamp_10us=1000)
    ahead = h.client(0, ("127.0.0.1", 40005), system_id=202)
    ahead.codec.enable_signing(key, timestamp_10us=1000 + 365 * 86400 * 100_000)
    assert ahead.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    on_time = h.client(0, ("127.0.0.1", 40006), system_id=203)
    on_time.codec.enable_signing(key, timestamp_10us=2000)
    assert on_time.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_DENIED and h.vehicle.armed
    assert any("signed with a stale timestamp" in t for t in texts(on_time))
    wrong = h.client(0, ("127.0.0.1", 40007), system_id=204)
    wrong.codec.enable_signing(signing_key_from_passphrase("guess"), timestamp_10us=2000)
    assert wrong.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_DENIED
    assert any("bad signature" in t for t in texts(wrong))


def test_with_signing_an_unsigned_ground_station_is_no_peer_and_its_heartbeat_not_the_gcs(h):
    key = signing_key_from_passphrase("secret")
    h.core.enable_signing(key, timestamp_10us=10)
    address = ("127.0.0.1", 40003)
    stranger = h.client(0, address, system_id=250)
    heartbeat = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, 8, 0, 0, 0, 3)
    for _ in range(3):
        stranger.send(heartbeat)
        h.step(1.0)
    assert h.vehicle.navigator.failsafes.gcs_lost and h.core.stats["unsigned_refused"] == 3
    assert address not in h.core.links[0].peers and not stranger.take("ATTITUDE")
    # What only asks is answered, to the sender, who stays no peer.
    stranger.send(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert stranger.take("PARAM_VALUE") and address not in h.core.links[0].peers
    # Signed, the same heartbeat is a ground station's.
    stranger.codec.enable_signing(key, timestamp_10us=100)
    stranger.send(heartbeat)
    assert address in h.core.links[0].peers and not h.vehicle.navigator.failsafes.gcs_lost


def position_target(n, e, d, yaw=0.0):
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 2552, n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0)


def test_offboard_position_and_attitude_tracked_independently():
    """The fully actuated extension: hold a position while rolled 30 degrees; then fail safe."""
    h = Harness()
    target = (0.5, -0.5, -2.0)
    roll = math.radians(30.0)
    q = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]      # NED/FRD: roll right 30 deg

    def stream():
        h.api.send(position_target(*target))
        h.api.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 7 | 64, q, 0, 0, 0, 0))

    stream()
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    ack = h.api.command(M.MAV_CMD_DO_SET_MODE, modes.MODE_FLAG_CUSTOM, modes.Px4MainMode.OFFBOARD, 1)  # sub: unread
    assert ack.result == M.MAV_RESULT_ACCEPTED

    def settled():
        pos = h.api.take("LOCAL_POSITION_NED")
        att = h.api.take("ATTITUDE")
        if not pos or not att:
            return False
        p, a = pos[-1], att[-1]
        return (math.dist((p.x, p.y, p.z), target) < 0.05 and abs(a.roll - roll) < math.radians(1.0)
                and abs(a.pitch) < 0.02)

    assert h.fly_until(settled, timeout_s=15.0, stream=stream)
    hb = h.api.take("HEARTBEAT")[-1]
    assert hb.custom_mode == modes.custom_mode(FlightMode.OFFBOARD) and hb.base_mode & modes.MODE_FLAG_SAFETY_ARMED
    # The ground station vanishes: after COM_OF_LOSS_T the vehicle holds where it is.
    h.api.take()
    h.step(1.5)
    assert h.vehicle.mode is FlightMode.HOLD
    assert any("Offboard setpoints lost" in t for t in texts(h.api))
    h.step(1.0)                                                 # a heartbeat (1 Hz) since the switch
    assert h.api.take("HEARTBEAT")[-1].custom_mode == modes.custom_mode(FlightMode.HOLD)
    p = h.api.take("LOCAL_POSITION_NED")[-1]
    assert math.dist((p.x, p.y, p.z), target) < 0.2
    # In the air a disarm is refused unless forced.
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("in flight" in t for t in texts(h.api)) and h.vehicle.armed
    assert h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == M.MAV_RESULT_ACCEPTED
    assert not h.vehicle.armed


def test_thrust_body_is_a_body_force():
    """thrust_body with no position target: a force command (here: hover, then drift up)."""
    h = Harness()
    h.api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.api.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)
    assert h.fly_until(lambda: h.vehicle.mode is FlightMode.HOLD, timeout_s=15.0)
    up = SetAttitudeTarget(0, 1, 1, 7 | 32, [1.0, 0, 0, 0], 0, 0, 0, 0, thrust_body=[0.0, 0.0, -0.55])
    h.api.send(up)
    h.api.command(M.MAV_CMD_DO_SET_MODE, modes.MODE_FLAG_CUSTOM, modes.Px4MainMode.OFFBOARD, 0)
    z0 = float(h.vehicle.state["estimate"]["p_W_m"][2])
    h.fly_until(lambda: False, timeout_s=1.0, stream=lambda: h.api.send(up))
    estimate = h.vehicle.state["estimate"]
    assert h.vehicle.mode is FlightMode.OFFBOARD and estimate["v_W_mps"][2] > 0.3 and estimate["p_W_m"][2] > z0
    np.testing.assert_allclose(estimate["q_WB"], [1, 0, 0, 0], atol=0.05)


def random_value(rng, field_type, length):
    """A value for a field of the given MAVLink type: edge cases and random ones."""
    def one():
        if field_type in ("float", "double"):
            return rng.choice([NAN, math.inf, -math.inf, 0.0, -1.0, 1e30, -1e30, 1.0, 21196.0, rng.gauss(0, 1e3)])
        bits = int(field_type.rstrip("_t").lstrip("u").replace("int", ""))
        lo, hi = (0, 2 ** bits - 1) if field_type.startswith("u") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
        return rng.choice([lo, hi, 0, 1, rng.randint(lo, hi)])
    if field_type == "char":
        return bytes(rng.randrange(256) for _ in range(length or 1))
    return [one() for _ in range(length)] if length else one()


def test_fuzzed_messages_never_raise():
    """Every message type the core handles, with extreme and random field values, to the vehicle."""
    h = Harness()
    rng = random.Random(3)
    handled = [cls for msg_id, cls in M.mavlink_map.items() if msg_id in handlers.HANDLERS]
    for _ in range(40):
        for cls in handled:
            lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
            fields = {name: random_value(rng, kind, lengths[name])
                      for name, kind in zip(cls.fieldnames, cls.fieldtypes)}
            for name in ("target_system", "target_component"):
                if name in fields and rng.random() < 0.8:
                    fields[name] = 1                    # mostly for us, so the handlers run
            try:
                msg = cls(**fields)
                frame = h.gcs.codec.encode(msg)
            except Exception:
                continue                                # the client-side codec could not pack it
            h.gcs.send_raw(frame)
        h.step(0.01)
    assert h.core.stats["internal_errors"] == 0
    h.step(0.1)
    assert h.gcs.take("HEARTBEAT")


def test_fuzzed_commands_in_flight_are_each_answered_once():
    """Every command the vehicle knows, and unknown ones, as COMMAND_LONG and COMMAND_INT with
    extreme and plausible parameters, at a vehicle flying (each in the mode the last one left):
    one COMMAND_ACK each, no handler raises, the plant stays finite (a termination may crash it)."""
    h = Harness()
    h.gcs.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, 488.0 + 3.0)
    h.gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert h.fly_until(lambda: hovering(h.vehicle), timeout_s=15.0)
    rng = random.Random(7)
    known = sorted(h.core.dispatcher.commands)
    floats = [NAN, INF, -INF, 0.0, -1.0, 1.0, 2.0, 3.0, 4.0, 6.0, 0.5, 1e30, -1e30, 47.397742, 8.545594, 488.0, 500.0]
    ints = [0, 1, -1, 2 ** 31 - 1, -2 ** 31, 473977420, 85455940]
    frames = [0, 1, 3, 5, 6, 11, 2, 4, 7, 8, 12, 13, 21, 255]
    truth = h.vehicle.state["truth"]
    for _ in range(300):
        command = rng.choice(known) if rng.random() < 0.95 else rng.randrange(65536)
        if command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and rng.random() < 0.8:
            continue
        p = [rng.choice(floats) if rng.random() < 0.7 else rng.uniform(-100, 100) for _ in range(7)]
        if rng.random() < 0.5:
            h.gcs.send(M.MAVLink_command_long_message(1, rng.choice([1, 1, 0]), command, rng.choice([0, 1]), *p))
        else:
            h.gcs.send(M.MAVLink_command_int_message(1, 1, rng.choice(frames), command, 0, 0, *p[:4],
                                                     rng.choice(ints), rng.choice(ints), p[6]))
        assert [a.command for a in h.gcs.take("COMMAND_ACK")] == [command]
        h.step(rng.choice([0.001, 0.01, 0.05, 0.3]))
        assert h.core.stats["internal_errors"] == 0
        assert all(np.isfinite(truth[name]).all() for name in truth.dtype.names if truth[name].dtype.kind == "f")


def test_frames_share_datagrams_up_to_an_ethernet_payload():
    frames = [bytes([i]) * (30 + 10 * i) for i in range(20)]          # 2500 bytes in all
    datagrams = datagrams_of(frames)
    assert TX_DATAGRAM_BYTES == 1472 and [len(d) for d in datagrams] == [1330, 1170]   # 1330 + 170 > 1472
    assert datagrams == [b"".join(frames[:14]), b"".join(frames[14:])]
    assert datagrams_of(frames[:1]) == frames[:1] and datagrams_of([]) == []


def test_a_ticks_telemetry_leaves_in_one_datagram_and_signed_too(h):
    h.step(1.0)
    mav = h.core.links[0].codec.mav
    for signed in (False, True):
        if signed:
            h.core.enable_signing(signing_key_from_passphrase("tiltquad"), 0)
        for _ in range(1000):           # to a tick on which several of the GCS link's streams are due
            sent_before = mav.total_packets_sent
            h.vehicle.step(1)
            batches = [datagrams for link, _, datagrams in h.core.take_outgoing() if link == 0]
            if mav.total_packets_sent - sent_before > 1:
                break
        assert len(batches) == 1 and len(batches[0]) == 1
        messages = Codec(255).decode(batches[0][0]).messages
        assert len(messages) == mav.total_packets_sent - sent_before > 1
        assert [m.get_seq() for m in messages] == [(mav.seq - len(messages) + k) % 256 for k in range(len(messages))]
        assert all(signature_state(m)[0] == signed for m in messages)


def test_asks_only_answers_the_links_questions_and_keeps_back_what_acts_on_the_vehicle_in_order(h):
    """Close to a tick the UDP adapter hands datagrams over with asks_only: a parameter read is
    answered at once; a parameter write acts on the vehicle, and the read of the same
    parameter behind it must see the new value, so both wait for handle_deferred."""
    codec = h.gcs.codec
    h.core.receive(0, codec.encode(M.MAVLink_param_request_read_message(1, 1, b"CTL_KP1", -1)), GCS_REMOTE,
                   asks_only=True)
    h.core.receive(0, codec.encode(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", 8.0, M.MAV_PARAM_TYPE_REAL32))
                   + codec.encode(M.MAVLink_param_request_read_message(1, 1, b"CTL_KP1", -1)), GCS_REMOTE,
                   asks_only=True)
    h.core.receive(0, codec.encode(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)), GCS_REMOTE, asks_only=True)
    h.pump()
    old = h.vehicle.params["CTL_KP1"]
    assert old != 8.0 and h.core.deferring
    assert [m.param_value for m in h.gcs.take("PARAM_VALUE")] == [pytest.approx(old)]
    h.core.handle_deferred()
    h.pump()
    assert h.vehicle.params["CTL_KP1"] == 8.0 and not h.core.deferring
    assert [m.param_value for m in h.gcs.take("PARAM_VALUE")] == [8.0, 8.0]     # the write's echo, then the read


def test_what_acts_on_the_vehicle_is_what_signing_guards_but_the_links_commands():
    from gcs_bridge.commands import LINK_COMMANDS
    from gcs_bridge.core import acts_on_vehicle

    codec = Codec(255, 190)

    def decoded(msg):
        return codec.decode(codec.encode(msg)).messages[0]

    assert acts_on_vehicle(decoded(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    assert acts_on_vehicle(decoded(M.MAVLink_command_int_message(1, 1, 6, 22, 0, 0, 0, 0, 0, 0, 0, 0, 5.0)))
    assert acts_on_vehicle(decoded(M.MAVLink_command_long_message(1, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0)))
    for command in LINK_COMMANDS:
        assert not acts_on_vehicle(decoded(M.MAVLink_command_long_message(1, 1, command, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert acts_on_vehicle(decoded(M.MAVLink_set_mode_message(1, 1, 0)))
    assert acts_on_vehicle(decoded(M.MAVLink_param_set_message(1, 1, b"CTL_KP1", 8.0, M.MAV_PARAM_TYPE_REAL32)))
    assert acts_on_vehicle(decoded(M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0xFF8, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert acts_on_vehicle(decoded(M.MAVLink_set_attitude_target_message(0, 1, 1, 0x07, [1, 0, 0, 0], 0, 0, 0, 0.5)))
    for msg in (M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), M.MAVLink_timesync_message(0, 5),
                M.MAVLink_param_request_list_message(1, 1), M.MAVLink_ping_message(1, 2, 0, 0)):
        assert not acts_on_vehicle(decoded(msg))
