"""The mission microservice against its sans-I/O core (gcs_bridge.mission_protocol) and the plans it
fills (firmware_sim.mission): PX4's transfers, retries, timeouts and refusals, message by message,
every message through the MAVLink 2 codec both ways."""

import math
import struct

import numpy as np
import pytest

from firmware_sim.mission import (AltitudeReference, BodyTilt, ChangeSpeed, Delay, FenceCircle, FenceVertex,
                                  GlobalPosition, Jump, LocalPosition, PlanError, PlanKind, PlanResult, Plans,
                                  RallyPoint, ReturnToLaunch, Takeoff, Waypoint)
from gcs_bridge.codec import Codec, mavlink, payload_of
from gcs_bridge.mission_protocol import (CURRENT_INTERVAL_US, REACHED_REPEATS, RETRY_US, TIMEOUT_US, MissionMode,
                                         MissionProtocol, MissionState, Sender, Transfer, UploadLock)
from gcs_bridge.modes import Px4AutoSubMode, Px4MainMode

M = mavlink
NAN = float("nan")
MISSION, FENCE, RALLY = PlanKind.MISSION, PlanKind.FENCE, PlanKind.RALLY
LAT0, LON0 = 47.397742, 8.545594
GCS = ("127.0.0.1", 14550)


class Station:
    """A ground station on one link: what it sends reaches the protocol through the codec, what the
    protocol answers comes back decoded, with the STATUSTEXTs apart."""

    def __init__(self, proto, system_id=255, component_id=190, address=GCS):
        self.proto, self.sender = proto, Sender(system_id, component_id, address)
        self.codec, self.vehicle_codec = Codec(system_id, component_id), Codec(1)
        self.now_us = 0
        self.inbox, self.texts = [], []

    def send(self, msg):
        (received,) = self.vehicle_codec.decode(self.codec.encode(msg)).messages
        self._take(self.proto.handle(received, self.sender, self.now_us))

    def poll(self, advance_us=0, time_us=None):
        self.now_us += advance_us
        self._take(self.proto.poll(self.now_us, self.now_us if time_us is None else time_us))

    def take(self, msg_type=None):
        out = [m for m in self.inbox if msg_type is None or m.get_type() == msg_type]
        self.inbox = [m for m in self.inbox if m not in out]
        return out

    def _take(self, outputs):
        for out in outputs:
            assert out.to in (None, self.sender.address)
            if out.message is None:
                self.texts.append(out.text)
            else:
                self.inbox += self.codec.decode(self.vehicle_codec.encode(out.message)).messages


class Link:
    """A MissionProtocol for vehicle system 1, with its plans, counters and a station."""

    def __init__(self, plans=None, lock=None, mode=(Px4MainMode.AUTO, Px4AutoSubMode.LOITER)):
        self.plans = plans or Plans()
        self.counts = {}
        self.mode = mode
        self.proto = MissionProtocol(self.plans, lock or UploadLock(), 1,
                                     lambda: self.mode[0] << 16 | self.mode[1] << 24,
                                     lambda key: self.counts.__setitem__(key, self.counts.get(key, 0) + 1))
        self.gcs = Station(self.proto)


@pytest.fixture
def link():
    return Link()


def opaque_id(msg, base_bytes):
    """An extension uint32 (opaque_id, mission_id) the installed pymavlink does not decode."""
    payload = payload_of(bytes(msg.get_msgbuf())).ljust(base_bytes + 4, b"\0")
    return struct.unpack_from("<I", payload, base_bytes)[0]


def item(seq, command=M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, params=(0.5, 1.0, 0.0, NAN),
         x=None, y=None, z=10.0, mission_type=0, current=None, autocontinue=1, target=(1, 1)):
    """A MISSION_ITEM_INT; x, y default to a 10 m grid around the origin, in degE7."""
    x = int(LAT0 * 1e7) + 900 * seq if x is None else x
    y = int(LON0 * 1e7) + 1300 * (seq % 2) if y is None else y
    current = int(seq == 0) if current is None else current
    return M.MAVLink_mission_item_int_message(*target, seq, frame, command, current, autocontinue, *params, x, y, z,
                                              mission_type)


def square(n=4):
    return [item(i) for i in range(n)]


def upload(station, items, mission_type=0):
    """COUNT, then each item when asked for; returns the final MISSION_ACK."""
    station.send(M.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    for it in items:
        (request,) = station.take("MISSION_REQUEST_INT")
        assert (request.seq, request.mission_type) == (it.seq, mission_type)
        assert (request.target_system, request.target_component) == (255, 190)
        station.send(it)
    (ack,) = station.take("MISSION_ACK")
    return ack


def download(station, mission_type=0):
    """REQUEST_LIST, then each item; ACKs at the end. Returns (MISSION_COUNT, items)."""
    station.send(M.MAVLink_mission_request_list_message(1, 1, mission_type))
    (count,) = station.take("MISSION_COUNT")
    items = []
    for seq in range(count.count):
        station.send(M.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
        items += station.take("MISSION_ITEM_INT")
    station.send(M.MAVLink_mission_ack_message(1, 1, 0, mission_type))
    return count, items


def fields(msg):
    """A mission item's content, NaN made comparable."""
    names = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4", "x", "y",
             "z", "mission_type")
    return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in (getattr(msg, n) for n in names))


# ----------------------------------------------------------------------------- upload and download

def test_upload_then_download_gives_back_the_same_items(link):
    sent = square()
    ack = upload(link.gcs, sent)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, 0)
    assert (ack.target_system, ack.target_component) == (255, 190)
    plan_id = link.plans.plan_id(MISSION)
    assert plan_id and opaque_id(ack, 4) == plan_id
    first = link.plans.items(MISSION)[0]
    assert isinstance(first, Waypoint) and first.hold_s == 0.5 and first.acceptance_radius_m == 1.0
    assert first.yaw_rad is None
    assert first.position == GlobalPosition(int(LAT0 * 1e7) / 1e7, int(LON0 * 1e7) / 1e7, 10.0, AltitudeReference.HOME)
    count, got = download(link.gcs)
    assert count.count == 4 and opaque_id(count, 5) == plan_id
    assert [fields(m) for m in got] == [fields(m) for m in sent]
    assert link.proto.state is Transfer.IDLE and not link.counts


def test_all_three_plan_types_and_their_ids(link):
    fence = [item(i, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_FRAME_GLOBAL_INT, (4.0, 0, 0, 0), z=0.0,
                  mission_type=1, current=0) for i in range(4)]
    fence.append(item(4, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_FRAME_GLOBAL_INT, (5.0, 0, 0, 0), z=0.0,
                      mission_type=1, current=0))
    rally = [item(i, M.MAV_CMD_NAV_RALLY_POINT, params=(0, 0, 0, 0), mission_type=2, current=0) for i in range(2)]
    for kind, items in ((FENCE, fence), (RALLY, rally), (MISSION, square())):
        assert upload(link.gcs, items, int(kind)).type == M.MAV_MISSION_ACCEPTED
        assert [fields(m) for m in download(link.gcs, int(kind))[1]] == [fields(m) for m in items]
    polygons, circles = link.plans.fence_zones()
    assert len(polygons) == 1 and len(polygons[0].vertices) == 4 and polygons[0].inclusion
    assert circles == (link.plans.items(FENCE)[4],) and not circles[0].inclusion and circles[0].radius_m == 5.0
    assert isinstance(link.plans.items(RALLY)[1], RallyPoint)
    link.gcs.poll(time_us=0)
    (current,) = link.gcs.take("MISSION_CURRENT")
    assert [opaque_id(current, 6 + 4 * i) for i in range(3)] == [link.plans.plan_id(k) for k in PlanKind]
    assert len({link.plans.plan_id(k) for k in PlanKind}) == 3 and 0 not in {link.plans.plan_id(k) for k in PlanKind}


def test_every_item_kind_the_vehicle_flies_round_trips(link):
    mission = [
        item(0, M.MAV_CMD_NAV_TAKEOFF, params=(0, 0, 0, NAN)),
        item(1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, (1, 2.5, -1, 0), x=0, y=0, z=0.0),
        item(2, M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_FRAME_MISSION, (-20.0, 30.0, 0, 0), x=0, y=0, z=2.0),
        item(3, params=(2.0, 0.5, 0, -90.0)),
        item(4, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_FRAME_GLOBAL_INT, (3.0, 1.0, 0.0, 45.0), z=500.0),
        item(5, M.MAV_CMD_NAV_DELAY, M.MAV_FRAME_MISSION, (4.0, -1, -1, -1), x=0, y=0, z=0.0),
        item(6, M.MAV_CMD_DO_JUMP, M.MAV_FRAME_MISSION, (3, 2, 0, 0), x=0, y=0, z=0.0),
        item(7, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_LOCAL_NED, (0, 0, 0, NAN), x=12_500, y=-30_000, z=-2.5),
        item(8, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_FRAME_MISSION, (0, 0, 0, 0), x=0, y=0, z=0.0),
        item(9, M.MAV_CMD_NAV_LAND, params=(0, 0, 0, NAN), autocontinue=0),
    ]
    assert upload(link.gcs, mission).type == M.MAV_MISSION_ACCEPTED
    stored = link.plans.items(MISSION)
    assert [type(i) for i in stored][1:3] == [ChangeSpeed, BodyTilt] and isinstance(stored[0], Takeoff)
    tilt = stored[2]
    # MAVLink's pitch -20 deg (nose down) is +20 deg about the internal y (left) axis; roll 30 deg right down.
    assert tilt.pitch_rad == pytest.approx(math.radians(20.0)) and tilt.roll_rad == pytest.approx(math.radians(30.0))
    R = tilt.R_HB()
    assert R[2, 0] == pytest.approx(-math.sin(math.radians(20.0)))      # the nose (x) points down
    assert stored[3].yaw_rad == pytest.approx(math.radians(90.0))        # 90 deg west of north: W's yaw
    assert stored[4].position.altitude is AltitudeReference.AMSL and stored[4].heading_required
    assert isinstance(stored[5], Delay) and stored[5].delay_s == 4.0
    assert stored[6] == Jump(target_seq=3, repeat_count=2)
    assert stored[7].position == LocalPosition((1.25, 3.0, 2.5))         # NED (1.25, -3, -2.5) in W
    assert isinstance(stored[8], ReturnToLaunch) and not stored[9].autocontinue
    assert [fields(m) for m in download(link.gcs)[1]] == [fields(m) for m in mission]


def test_the_float_messages_and_the_switch_between_int_and_float(link):
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    assert gcs.take("MISSION_REQUEST_INT")[0].seq == 0
    # A client that does not speak MISSION_ITEM_INT says UNSUPPORTED: PX4 asks again in the float messages.
    gcs.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_UNSUPPORTED, 0))
    assert gcs.take("MISSION_REQUEST")[0].seq == 0
    for seq in range(2):
        gcs.send(M.MAVLink_mission_item_message(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT,
                                                int(seq == 0), 1, 0, 0, 0, NAN, LAT0, LON0 + seq * 1e-4, 5.0, 0))
        if seq == 0:
            assert gcs.take("MISSION_REQUEST")[0].seq == 1
    assert gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED
    stored = link.plans.items(MISSION)[0].position
    assert stored.lat_deg == pytest.approx(LAT0, abs=1e-5) and stored.altitude is AltitudeReference.HOME
    # A float download: MISSION_REQUEST gets MISSION_ITEM, frame without _INT.
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    gcs.take("MISSION_COUNT")
    gcs.send(M.MAVLink_mission_request_message(1, 1, 0, 0))
    (back,) = gcs.take("MISSION_ITEM")
    assert back.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT and back.x == pytest.approx(LAT0, abs=1e-5)
    # A *_INT frame in the float message is no global frame to PX4.
    gcs.send(M.MAVLink_mission_ack_message(1, 1, 0, 0))
    gcs.send(M.MAVLink_mission_count_message(1, 1, 1, 0))
    gcs.take()
    gcs.send(M.MAVLink_mission_item_message(1, 1, 0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, 1, 1,
                                            0, 0, 0, NAN, LAT0, LON0, 5.0, 0))
    assert gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_UNSUPPORTED_FRAME


# ----------------------------------------------------------------------------- retries and timeouts

def test_lost_messages_are_requested_again_and_silence_ends_the_transfer(link):
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    gcs.take()
    gcs.send(M.MAVLink_mission_count_message(1, 1, 3, 0))       # our request "lost": the count again
    assert [r.seq for r in gcs.take("MISSION_REQUEST_INT")] == [0]
    gcs.send(item(0))
    gcs.take()
    gcs.send(item(0))                                          # a duplicate: ignored
    gcs.send(item(2))                                          # one ahead: ignored
    assert not gcs.take() and not gcs.texts
    gcs.poll(RETRY_US)                                         # not yet: "after" 250 ms
    assert not gcs.take("MISSION_REQUEST_INT")
    gcs.poll(1)
    assert [r.seq for r in gcs.take("MISSION_REQUEST_INT")] == [1]
    for _ in range(19):                                        # every 250 ms ...
        gcs.poll(RETRY_US + 1)
    assert len(gcs.take("MISSION_REQUEST_INT")) == 19 and link.proto.state is Transfer.RECEIVING
    gcs.poll(TIMEOUT_US - 20 * (RETRY_US + 1) + 1 + RETRY_US)   # ... until 5 s after the last word
    gcs.poll(1)
    assert gcs.texts == ["Operation timeout"] and link.proto.state is Transfer.IDLE
    assert link.plans.count(MISSION) == 0 and link.counts == {"refused_mission": 1}
    assert upload(gcs, square()).type == M.MAV_MISSION_ACCEPTED     # the lock was released


def test_duplicate_and_unexpected_requests_in_a_download(link):
    upload(link.gcs, square())
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    gcs.take()
    for seq in (0, 1, 1, 2):                                   # 1 twice: the same item again
        gcs.send(M.MAVLink_mission_request_int_message(1, 1, seq, 0))
    assert [m.seq for m in gcs.take("MISSION_ITEM_INT")] == [0, 1, 1, 2]
    gcs.send(M.MAVLink_mission_request_int_message(1, 1, 0, 0))        # back to the start: refused
    (ack,) = gcs.take("MISSION_ACK")
    assert ack.type == M.MAV_MISSION_ERROR and "Req. WP was unexpected" in gcs.texts[-1]
    assert link.proto.state is Transfer.IDLE
    gcs.send(M.MAVLink_mission_request_int_message(1, 1, 0, 0))        # idle: quietly ignored, as by PX4
    assert not gcs.take()


def test_a_download_nobody_acknowledges_times_out_or_restarts(link):
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert gcs.take("MISSION_COUNT")[0].count == 0
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))          # all sent, ACK lost: a new list
    assert gcs.take("MISSION_COUNT")[0].count == 0 and not gcs.texts
    gcs.poll(TIMEOUT_US + 1)
    assert gcs.texts == ["Operation timeout"] and link.proto.state is Transfer.IDLE


def test_the_final_ack_lost(link):
    ack = upload(link.gcs, square())
    link.gcs.send(item(3))                                    # the client sends the last item again
    (again,) = link.gcs.take("MISSION_ACK")
    assert again.type == M.MAV_MISSION_ACCEPTED and opaque_id(again, 4) == opaque_id(ack, 4)
    link.gcs.send(item(1))
    assert link.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ERROR
    assert "IGN MISSION_ITEM: No transfer" in link.gcs.texts


# ----------------------------------------------------------------------------- counts and refusals

@pytest.mark.parametrize("mission_type, capacity", [(0, 10000), (1, 64), (2, 32), (7, 0), (255, 0)])
def test_counts_beyond_capacity_have_no_space(link, mission_type, capacity):
    link.gcs.send(M.MAVLink_mission_count_message(1, 1, capacity + 1, mission_type))
    (ack,) = link.gcs.take("MISSION_ACK")
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_NO_SPACE, mission_type)
    assert link.proto.state is Transfer.IDLE and link.counts["refused_mission"] == 1


def test_a_count_of_zero_clears(link):
    upload(link.gcs, square())
    link.gcs.send(M.MAVLink_mission_count_message(1, 1, 0, 0))
    assert link.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED and link.plans.count(MISSION) == 0
    link.gcs.send(M.MAVLink_mission_count_message(1, 1, 0, 9))           # an unknown type: accepted, as by PX4
    assert link.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED


def test_a_second_count_during_an_upload_is_busy(link):
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    gcs.send(item(0))
    gcs.take()
    gcs.send(M.MAVLink_mission_count_message(1, 1, 5, 0))
    assert gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ERROR and gcs.texts == ["WPM: REJ. CMD: Busy"]
    for it in square(3)[1:]:                                 # the transfer goes on
        gcs.send(it)
    assert gcs.take("MISSION_ACK")[-1].type == M.MAV_MISSION_ACCEPTED and link.plans.count(MISSION) == 3


@pytest.mark.parametrize("bad, result, words", [
    (item(1, 115, params=(90, 0, 1, 0)), M.MAV_MISSION_UNSUPPORTED, "CONDITION_YAW is not a mission item"),
    (item(1, M.MAV_CMD_DO_SET_SERVO, M.MAV_FRAME_MISSION, (5, 1500, 0, 0)), M.MAV_MISSION_UNSUPPORTED, "DO_SET_SERVO"),
    (item(1, frame=M.MAV_FRAME_MISSION), M.MAV_MISSION_UNSUPPORTED, "NAV_WAYPOINT in frame MISSION"),
    (item(1, M.MAV_CMD_DO_JUMP, params=(0, 1, 0, 0)), M.MAV_MISSION_UNSUPPORTED, "takes frame MISSION"),
    (item(1, frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT), M.MAV_MISSION_UNSUPPORTED_FRAME, "GLOBAL_TERRAIN_ALT_INT"),
    (item(1, frame=M.MAV_FRAME_BODY_FRD), M.MAV_MISSION_UNSUPPORTED_FRAME, "BODY_FRD"),
    (item(1, x=910_000_000), M.MAV_MISSION_INVALID_PARAM5_X, "latitude 91"),
    (item(1, y=-1_810_000_000), M.MAV_MISSION_INVALID_PARAM6_Y, "longitude -181"),
    (item(1, z=NAN), M.MAV_MISSION_INVALID_PARAM7, "altitude nan"),
    (item(1, M.MAV_CMD_NAV_RALLY_POINT), M.MAV_MISSION_ERROR, "a rally item in a mission plan"),
    (item(1, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, params=(10, 0, 0, 0)), M.MAV_MISSION_ERROR, "a fence item"),
    (item(1, M.MAV_CMD_DO_JUMP, M.MAV_FRAME_MISSION, (0, -1, 0, 0)), M.MAV_MISSION_INVALID_PARAM2, "endless"),
    (item(1, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, (7, 3, -1, 0)), M.MAV_MISSION_INVALID_PARAM1, "speed"),
    (item(1, M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_FRAME_MISSION, (0, 10, 45, 0)), M.MAV_MISSION_INVALID_PARAM3, "yaw"),
])
def test_an_item_the_vehicle_cannot_take_ends_the_upload(link, bad, result, words):
    upload(link.gcs, square(2))
    before = link.plans.plan_id(MISSION)
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
    gcs.send(item(0))
    gcs.take()
    gcs.send(bad)
    (ack,) = gcs.take("MISSION_ACK")
    assert ack.type == result and link.proto.state is Transfer.IDLE
    assert gcs.texts[-1].startswith("IGN MISSION_ITEM: Invalid item: item 1") or words in gcs.texts[-1]
    assert words in gcs.texts[-1]
    assert link.plans.plan_id(MISSION) == before and link.counts["refused_mission"] == 1      # the old plan stays


def test_what_only_the_whole_plan_shows_is_refused_at_the_end(link):
    jump = item(2, M.MAV_CMD_DO_JUMP, M.MAV_FRAME_MISSION, (7, 1, 0, 0), x=0, y=0, z=0.0)
    assert upload(link.gcs, square(2) + [jump]).type == M.MAV_MISSION_INVALID_PARAM1
    assert "DO_JUMP to item 7 of a mission of 3" in link.gcs.texts[-1] and link.plans.count(MISSION) == 0
    short = [item(i, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, M.MAV_FRAME_GLOBAL_INT, (4, 0, 0, 0), z=0.0,
                  mission_type=1, current=0) for i in range(3)]
    assert upload(link.gcs, short, 1).type == M.MAV_MISSION_ERROR
    assert "not followed by its other vertices" in link.gcs.texts[-1]
    few = [item(i, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_FRAME_GLOBAL_INT, (2, 0, 0, 0), z=0.0,
                mission_type=1, current=0) for i in range(2)]
    link.gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 1))
    link.gcs.send(few[0])
    assert link.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ERROR and "at least 3" in link.gcs.texts[-1]
    link.gcs.take()
    local_fence = item(0, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_FRAME_LOCAL_NED, (5, 0, 0, 0), x=0, y=0, z=0.0,
                       mission_type=1)
    assert upload(link.gcs, [local_fence], 1).type == M.MAV_MISSION_UNSUPPORTED_FRAME


def test_items_of_another_type_or_partner(link):
    gcs = link.gcs
    gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    gcs.take()
    gcs.send(item(0, mission_type=1))                  # a fence item in a mission transfer: ERROR, not aborted
    assert gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ERROR and link.proto.state is Transfer.RECEIVING
    other = Station(link.proto, system_id=254, address=("127.0.0.1", 40000))
    other.send(item(0))
    assert not other.take() and other.texts == ["REJ. MIS ITEM: partner id mismatch"]
    # The partner's ids from another source port (a second program): refused as well, so that an
    # item of its cannot take the place of the partner's (PX4 compares the ids alone).
    twin = Station(link.proto, address=("127.0.0.1", 40001))
    twin.send(item(0, x=1))
    assert not twin.take() and twin.texts == ["REJ. MIS ITEM: partner id mismatch"]
    other.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert other.texts[-1] == "WPM: REJ. CMD: Busy" or "already active" in other.texts[-1]
    for it in square(2):
        gcs.send(it)
    assert gcs.take("MISSION_ACK")[-1].type == M.MAV_MISSION_ACCEPTED


def test_one_upload_at_a_time_over_all_links():
    lock, plans = UploadLock(), Plans()
    gcs_link, api_link = Link(plans, lock), Link(plans, lock)
    gcs_link.gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    api_link.gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    assert api_link.gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ERROR
    assert "another upload" in api_link.gcs.texts[-1]
    assert download(api_link.gcs)[0].count == 0            # a download on the other link is fine meanwhile


def test_targets_as_px4_checks_them(link):
    link.gcs.send(M.MAVLink_mission_request_list_message(0, 1, 0))        # every system: not for PX4's mission manager
    link.gcs.send(M.MAVLink_mission_request_list_message(1, 154, 0))      # another component
    assert not link.gcs.take() and link.counts == {"wrong_target": 2}
    for component in (0, 1, 190):
        link.gcs.send(M.MAVLink_mission_request_list_message(1, component, 0))
        assert link.gcs.take("MISSION_COUNT")


# ----------------------------------------------------------------------------- clear and current

def test_clear_all(link):
    gcs = link.gcs
    upload(gcs, square())
    gcs.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED and link.plans.count(MISSION) == 0
    upload(gcs, square())
    upload(gcs, [item(0, M.MAV_CMD_NAV_RALLY_POINT, mission_type=2)], 2)
    gcs.send(M.MAVLink_mission_clear_all_message(1, 1, 255))
    assert gcs.take("MISSION_ACK")[0].mission_type == 255
    assert all(link.plans.count(k) == 0 and link.plans.plan_id(k) == 0 for k in PlanKind)
    gcs.send(M.MAVLink_mission_clear_all_message(1, 1, 17))               # nothing to clear: ACCEPTED, as by PX4
    assert gcs.take("MISSION_ACK")[0].type == M.MAV_MISSION_ACCEPTED
    gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    gcs.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert not gcs.take("MISSION_ACK") and gcs.texts[-1] == "WPM: IGN CLEAR CMD: Busy"


def test_set_current_and_mission_current(link):
    gcs = link.gcs
    gcs.poll(time_us=0)
    (current,) = gcs.take("MISSION_CURRENT")
    assert (current.seq, current.total, current.mission_state, current.mission_mode) == (
        0, 0xFFFF, MissionState.NO_MISSION, MissionMode.SUSPENDED)
    upload(gcs, square())
    gcs.send(M.MAVLink_mission_set_current_message(1, 1, 2))
    assert not gcs.take()                                             # no ACK, as on PX4 ...
    gcs.poll(time_us=1)
    (current,) = gcs.take("MISSION_CURRENT")                           # ... MISSION_CURRENT says it, at once
    assert (current.seq, current.total) == (2, 4) and link.plans.current_seq == 2
    gcs.send(M.MAVLink_mission_set_current_message(1, 1, 4))
    assert "Not in list" in gcs.texts[-1] and link.plans.current_seq == 2
    with pytest.raises(PlanError) as refused:
        link.plans.set_current(-1)
    assert refused.value.result is PlanResult.INVALID_SEQUENCE
    gcs.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
    gcs.send(M.MAVLink_mission_set_current_message(1, 1, 0))
    assert gcs.texts[-1] == "WPM: IGN WP CURR CMD: Busy"


def test_mission_current_rate_states_and_item_reached(link):
    gcs = link.gcs
    upload(gcs, square())
    gcs.poll(time_us=0)
    assert gcs.take("MISSION_CURRENT")[0].mission_state == MissionState.NOT_STARTED
    gcs.poll(time_us=CURRENT_INTERVAL_US // 2)
    assert not gcs.take()                                             # 1 Hz
    link.mode = (Px4MainMode.AUTO, Px4AutoSubMode.MISSION)
    gcs.poll(time_us=CURRENT_INTERVAL_US)
    (current,) = gcs.take("MISSION_CURRENT")
    assert (current.mission_state, current.mission_mode) == (MissionState.ACTIVE, MissionMode.IN_MISSION_MODE)
    link.plans.mark_reached(0)
    link.plans.set_current(1)
    gcs.poll(time_us=CURRENT_INTERVAL_US + 10_000)                    # on change, at once
    assert [m.get_type() for m in gcs.take()] == ["MISSION_CURRENT", "MISSION_ITEM_REACHED"]
    reached = []
    for k in range(2, 2 + REACHED_REPEATS + 3):
        gcs.poll(time_us=k * CURRENT_INTERVAL_US)
        reached += [m for m in gcs.take() if m.get_type() == "MISSION_ITEM_REACHED"]
    assert len(reached) == REACHED_REPEATS and {m.seq for m in reached} == {0}
    link.mode = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    gcs.poll(time_us=20 * CURRENT_INTERVAL_US)
    assert gcs.take("MISSION_CURRENT")[0].mission_state == MissionState.PAUSED
    link.plans.mark_reached(3)
    link.plans.mark_finished()
    gcs.poll(time_us=21 * CURRENT_INTERVAL_US)
    gcs.poll(time_us=22 * CURRENT_INTERVAL_US)
    assert gcs.take("MISSION_CURRENT")[-1].mission_state == MissionState.COMPLETE
    link.plans.set_valid(False)
    gcs.poll(time_us=23 * CURRENT_INTERVAL_US)
    assert gcs.take("MISSION_CURRENT")[0].mission_state == MissionState.NO_MISSION


def test_an_unchanged_plan_keeps_the_progress(link):
    upload(link.gcs, square())
    link.plans.set_current(3)
    link.plans.mark_reached(2)
    upload(link.gcs, square())                   # the same content (only "current" on item 0): nothing changes
    assert (link.plans.current_seq, link.plans.last_reached) == (3, 2)
    changed = square()
    changed[1] = item(1, z=20.0)
    upload(link.gcs, changed)
    assert (link.plans.current_seq, link.plans.last_reached) == (0, -1)
    no_current = [item(i, current=0, z=30.0) for i in range(2)]
    link.plans.set_current(3)
    upload(link.gcs, no_current)                 # none flagged current: the index stays, clamped
    assert link.plans.current_seq == 1


# ----------------------------------------------------------------------------- the store on its own

def test_the_store_checks_what_it_is_given():
    plans = Plans()
    home = GlobalPosition(LAT0, LON0, 10.0, AltitudeReference.HOME)
    with pytest.raises(PlanError) as refused:
        plans.replace(FENCE, [FenceVertex(position=home, inclusion=True, vertex_count=3)] * 2)
    assert refused.value.result is PlanResult.ERROR
    plans.replace(FENCE, [FenceVertex(position=home, inclusion=True, vertex_count=3)] * 3
                  + [FenceCircle(position=home, inclusion=False, radius_m=20.0)])
    polygons, circles = plans.fence_zones()
    assert len(polygons) == 1 and len(circles) == 1
    with pytest.raises(PlanError):
        plans.replace(RALLY, [RallyPoint(position=LocalPosition((1.0, 2.0, 3.0)))])   # type: ignore[arg-type]
    with pytest.raises(PlanError) as refused:
        plans.replace(MISSION, [Waypoint(position=home)] * 10001)
    assert refused.value.result is PlanResult.NO_SPACE
    wp = Waypoint(position=home, hold_s=-1.0, acceptance_radius_m=NAN)
    assert wp.hold_time_s == 0.0 and wp.acceptance_radius_or(2.0) == 2.0
    np.testing.assert_allclose(BodyTilt(roll_rad=0.0, pitch_rad=0.0).R_HB(), np.eye(3))
