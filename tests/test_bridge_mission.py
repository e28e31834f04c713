"""The mission protocol and the vehicle's identity through the bridge's core, on PX4 SITL's two links:
the plans are the vehicle's (one store, both links), MISSION_CURRENT streams on each link, signing
guards uploads, and AUTOPILOT_VERSION / PROTOCOL_VERSION say what PX4 SITL says."""

import math
import random
import struct

from test_bridge_core import Harness, texts

from firmware_sim.mission import PlanKind, Waypoint
from gcs_bridge.codec import MAVLINK_MSG_ID_PROTOCOL_VERSION, ProtocolVersion, signing_key_from_passphrase
from gcs_bridge.codec import mavlink as M
from gcs_bridge.commands import MAV_CMD_REQUEST_PROTOCOL_VERSION
from gcs_bridge.telemetry import _version_triplet

LAT0_E7, LON0_E7 = 473977420, 85455940
NAN = float("nan")


def waypoint(seq, mission_type=0):
    return M.MAVLink_mission_item_int_message(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                              int(seq == 0), 1, 0.0, 1.0, 0.0, float("nan"), LAT0_E7 + 900 * seq,
                                              LON0_E7, 5.0, mission_type)


def raw_frames(harness, link_index):
    """(msg id, payload) of every frame the core sent on a link since the last call, undecoded."""
    out = []
    for link, _destinations, datagrams in harness.core.take_outgoing():
        for data in datagrams:
            o = 0
            while link == link_index and o < len(data):
                length, incompat = data[o + 1], data[o + 2]
                msg_id = int.from_bytes(data[o + 7:o + 10], "little")
                out.append((msg_id, data[o + 10:o + 10 + length]))
                o += 10 + length + 2 + (13 if incompat & 1 else 0)
    return out


def test_one_plan_store_for_both_links():
    h = Harness()
    h.gcs.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    for seq in range(3):
        assert h.gcs.take("MISSION_REQUEST_INT")[0].seq == seq
        h.gcs.send(waypoint(seq))
    assert h.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED
    plans = h.vehicle.plans
    assert plans.count(PlanKind.MISSION) == 3 and isinstance(plans.current_item, Waypoint)
    h.api.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert h.api.take("MISSION_COUNT")[0].count == 3
    h.api.send(M.MAVLink_mission_request_int_message(1, 1, 0, 0))
    item = h.api.take("MISSION_ITEM_INT")[0]
    assert (item.x, item.current, item.frame) == (LAT0_E7, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    # MISSION_CURRENT on each link, 1 Hz of simulated time (at 0, 1 and 2 s); at once when the current item changes.
    h.gcs.take()
    h.api.take()
    h.step(2.5)
    for client in (h.gcs, h.api):
        currents = client.take("MISSION_CURRENT")
        assert len(currents) == 3 and currents[0].total == 3 and currents[0].mission_state == 2     # NOT_STARTED
    h.gcs.send(M.MAVLink_mission_set_current_message(1, 1, 2))
    h.step(0.02)
    assert [c.seq for c in h.api.take("MISSION_CURRENT")] == [2]
    h.vehicle.plans.mark_reached(1)
    h.step(0.02)
    assert [r.seq for r in h.gcs.take("MISSION_ITEM_REACHED")] == [1]


def test_refusals_are_counted_and_said():
    h = Harness()
    h.gcs.send(M.MAVLink_mission_count_message(1, 1, 65, 1))
    assert h.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_NO_SPACE
    assert any("65 items, at most 64" in t for t in texts(h.gcs))
    h.gcs.send(M.MAVLink_mission_request_list_message(0, 0, 0))          # not addressed to system 1
    assert not h.gcs.take("MISSION_COUNT")
    assert h.core.stats["refused_mission"] == 1 and h.core.stats["wrong_target"] == 1


def test_signing_guards_uploads_clears_and_the_current_item():
    h = Harness()
    h.core.enable_signing(signing_key_from_passphrase("secret"), timestamp_10us=10)
    for msg in (M.MAVLink_mission_count_message(1, 1, 1, 0), M.MAVLink_mission_clear_all_message(1, 1, 255),
                M.MAVLink_mission_set_current_message(1, 1, 0), waypoint(0)):
        h.gcs.send(msg)
    assert not h.gcs.take("MISSION_REQUEST_INT") and not h.gcs.take("MISSION_ACK")
    assert h.core.stats["unsigned_refused"] == 4 and any("Refused unsigned MISSION_COUNT" in t for t in texts(h.gcs))
    h.gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))          # asking is not acting
    assert h.gcs.take("MISSION_COUNT")[0].count == 0


def test_autopilot_version_as_px4_sitl_sends_it():
    h = Harness()
    assert h.api.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    (version,) = h.api.take("AUTOPILOT_VERSION")
    release = 1 << 24 | 16 << 16 | 0 << 8 | M.FIRMWARE_VERSION_TYPE_OFFICIAL
    assert version.flight_sw_version == version.middleware_sw_version == release == 0x011000FF
    capabilities = {M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT, M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                    M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                    M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                    M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED, M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                    M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE, M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
                    M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION}
    assert version.capabilities == sum(capabilities) == 0xE8FF & ~32                # PX4's, less FTP
    assert version.uid == 0x4954414C44494E4F                                        # PX4 SITL's, system 1
    major, minor, patch = _version_triplet()
    assert list(version.flight_custom_version[:3]) == [patch, minor, major]         # tiltquad's own, as vendor version
    # The legacy request, addressed to any component, with any param1: the same message, as PX4 answers it.
    h.api.send(M.MAVLink_command_long_message(1, 0, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 0, 0, 0, 0, 0, 0, 0))
    assert h.api.take("COMMAND_ACK")[0].result == 0 and len(h.api.take("AUTOPILOT_VERSION")) == 1
    h.api.send(M.MAVLink_command_long_message(1, 42, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0))
    assert h.api.take("COMMAND_ACK")[0].result == 0
    h.api.send(M.MAVLink_command_long_message(1, 42, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert not h.api.take("COMMAND_ACK")                                            # that one is for component 42


def test_protocol_version_on_request():
    h = Harness()
    h.step(0.01)
    raw_frames(h, 1)
    codec = h.api.codec
    for msg in (M.MAVLink_command_long_message(1, 0, MAV_CMD_REQUEST_PROTOCOL_VERSION, 0, 1, 0, 0, 0, 0, 0, 0),
                M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, MAVLINK_MSG_ID_PROTOCOL_VERSION,
                                               0, 0, 0, 0, 0, 0)):
        h.core.receive(1, codec.encode(msg), h.api.address)
        frames = raw_frames(h, 1)
        ids = [msg_id for msg_id, _ in frames]
        assert ids == [MAVLINK_MSG_ID_PROTOCOL_VERSION, M.MAVLINK_MSG_ID_COMMAND_ACK]      # the message, then the ACK
        version = ProtocolVersion.unpack(frames[0][1])
        assert (version.version, version.min_version, version.max_version) == (200, 100, 203)
        command, result = struct.unpack_from("<HB", frames[1][1].ljust(3, b"\0"))
        assert command == msg.command and result == M.MAV_RESULT_ACCEPTED


def test_hostile_mission_traffic_never_raises():
    """Transfers begun and broken off, items of every frame, command and extreme value, requests out
    of order, from two ground stations: refused, counted, never an exception."""
    h = Harness()
    other = h.client(0, ("127.0.0.1", 40001), system_id=254)
    rng = random.Random(20)
    floats = [NAN, math.inf, -math.inf, 0.0, -1.0, 0.5, 3.0, 45.0, 1e30, -1e30, 21196.0]
    ints = [0, 1, -1, 2 ** 31 - 1, -2 ** 31, LAT0_E7, 910_000_000]
    commands = [16, 19, 20, 21, 22, 93, 115, 177, 178, 183, 205, 5000, 5001, 5002, 5003, 5004, 5100, 0, 65535]
    for _ in range(1500):
        client = h.gcs if rng.random() < 0.8 else other
        mission_type = rng.choice([0, 0, 1, 2, 3, 255])
        seq = rng.randrange(6)
        kind = rng.randrange(6)
        if kind == 0:
            msg = M.MAVLink_mission_count_message(1, 1, rng.choice([0, 1, 3, 5, 65, 65535]), mission_type)
        elif kind in (1, 2):
            cls = M.MAVLink_mission_item_int_message if kind == 1 else M.MAVLink_mission_item_message
            xy = [rng.choice(ints) for _ in range(2)] if kind == 1 else [rng.choice(floats) for _ in range(2)]
            msg = cls(1, rng.choice([1, 1, 0, 190, 7]), seq, rng.choice([0, 1, 2, 3, 5, 6, 10, 12, 255]),
                      rng.choice(commands), rng.randrange(2), rng.randrange(2), *[rng.choice(floats) for _ in range(4)],
                      *xy, rng.choice(floats), mission_type)
        elif kind == 3:
            msg = rng.choice([M.MAVLink_mission_request_int_message, M.MAVLink_mission_request_message])(
                1, 1, seq, mission_type)
        elif kind == 4:
            msg = rng.choice([M.MAVLink_mission_request_list_message(1, 1, mission_type),
                              M.MAVLink_mission_clear_all_message(1, 1, mission_type),
                              M.MAVLink_mission_set_current_message(1, 1, seq)])
        else:
            msg = M.MAVLink_mission_ack_message(1, 1, rng.choice([0, 1, 3, 15, 200]), mission_type)
        try:
            frame = client.codec.encode(msg)
        except struct.error:
            continue                                   # the client's codec cannot pack it
        client.send_raw(frame)
        if rng.random() < 0.02:
            h.step(rng.choice([0.01, 0.3, 6.0]))
    assert h.core.stats["malformed"] == 0 and h.core.stats["refused_mission"] > 0
    h.step(1.0)
    assert h.gcs.take("HEARTBEAT") and h.gcs.take("MISSION_CURRENT")
