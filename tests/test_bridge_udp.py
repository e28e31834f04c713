"""gcs_bridge.udp: real loopback sockets, replies to the sender, bounded work under a flood."""

import socket

import pytest

from firmware_sim.api import FlightMode
from firmware_sim.pacing import run_until
from firmware_sim.vehicle import Vehicle
from gcs_bridge.codec import TX_DATAGRAM_BYTES, Codec, mavlink
from gcs_bridge.core import BridgeCore
from gcs_bridge.links import LinkConfig
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ
from gcs_bridge.udp import EARLY_ANSWER_MIN_S, MAX_FRAMES_PER_POLL, UdpBridge

M = mavlink
LOOPBACK = "127.0.0.1"


def client_socket():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    sock.settimeout(2.0)
    return sock


def receive_all(sock, codec):
    """Everything that has arrived on sock, decoded."""
    sock.setblocking(False)
    out = []
    try:
        while True:
            out += codec.decode(sock.recv(65535)).messages
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(2.0)
    return out


@pytest.fixture
def rig():
    listener = client_socket()                      # the ground station at the default remote
    vehicle = Vehicle()
    core = BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, listener.getsockname())])
    bridge = UdpBridge(core, [(LOOPBACK, 0)], max_datagrams_per_poll=16, max_backlog=256)
    bridge.attach(vehicle)
    yield vehicle, bridge, listener
    bridge.close()
    listener.close()


def test_telemetry_reaches_the_default_remote_and_commands_are_answered(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    vehicle.step(1)
    assert any(m.get_type() == "HEARTBEAT" for m in receive_all(listener, codec))
    listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                    bridge.local_addresses[0])
    vehicle.step(1)
    acks = [m for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(400, 0)] and vehicle.armed


def test_replies_go_to_the_sender(rig):
    vehicle, bridge, listener = rig
    other = client_socket()
    codec = Codec(254, 190)
    try:
        other.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                     bridge.local_addresses[0])
        vehicle.step(2)
        theirs = receive_all(other, codec)
        assert any(m.get_type() == "COMMAND_ACK" for m in theirs)
        assert any(m.get_type() == "HEARTBEAT" for m in theirs) or any(m.get_type() == "ATTITUDE" for m in theirs)
        assert not any(m.get_type() == "COMMAND_ACK" for m in receive_all(listener, Codec(255, 190)))
    finally:
        other.close()


def test_a_flood_is_bounded_per_tick_and_counted(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    hb = codec.encode(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    for i in range(1000):
        listener.sendto(hb if i % 2 else b"\xfd\x09junk" * 3, bridge.local_addresses[0])
    vehicle.step(1)
    stats = bridge.core.stats
    # A poll reads 16 + 256: 256 onto the backlog, 16 dropped; then handles 16 of the backlog.
    assert stats["rx_datagrams"] == 16 and stats["flood_dropped"] == 16
    vehicle.step(30)
    stats = bridge.core.stats
    assert stats["rx_datagrams"] + stats["flood_dropped"] == 1000 and stats["rx_datagrams"] == 16 * 19
    assert stats["malformed"] + stats["truncated"] + stats["bad_prefix"] > 0
    assert vehicle.time_us == 31 * vehicle.dt_us       # the loop went on
    texts = [m.text for m in receive_all(listener, codec) if m.get_type() == "STATUSTEXT"]
    assert texts.count("gcs link flooded: dropping datagrams") == 1     # said once, not per drop


def test_a_datagram_of_a_thousand_messages_is_read_only_up_to_the_polls_frames(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    read = codec.encode(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    listener.sendto(read * 1000, bridge.local_addresses[0])
    vehicle.step(1)
    stats = bridge.core.stats
    assert stats["rx_messages"] == MAX_FRAMES_PER_POLL and stats["flood_dropped"] == 1   # the rest of it, once
    replies = receive_all(listener, codec)
    assert sum(m.get_type() == "PARAM_VALUE" for m in replies) == MAX_FRAMES_PER_POLL
    assert [m.text for m in replies if m.get_type() == "STATUSTEXT"] == ["gcs link flooded: dropping datagrams"]
    # The vehicle flies on, and answers the next message in full.
    listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                    bridge.local_addresses[0])
    vehicle.step(1)
    acks = [m for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(400, 0)] and vehicle.armed


def test_waiting_for_the_next_tick_answers_a_command_at_once_then_sleeps(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    vehicle.step(1)
    receive_all(listener, codec)
    listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                    bridge.local_addresses[0])
    bridge.wait(5.0)                                  # returns on arrival, not after 5 s
    acks = [m for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(400, 0)] and vehicle.armed
    assert vehicle.tick_index == 1                    # answered between ticks
    listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)),
                    bridge.local_addresses[0])
    bridge.wait(0.05)                                 # once per tick: this one waits for the tick
    assert vehicle.armed and not receive_all(listener, codec)
    vehicle.step(1)
    assert not vehicle.armed
    assert [m.command for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"] == [400]


def test_a_command_too_close_to_the_next_tick_waits_for_its_poll(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                    bridge.local_addresses[0])
    bridge.wait(EARLY_ANSWER_MIN_S / 2)              # it is there, but the tick is due before the answer
    assert not vehicle.armed and not receive_all(listener, codec)
    vehicle.step(1)
    assert vehicle.armed
    assert [m.command for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"] == [400]


def test_close_to_the_next_tick_what_asks_of_the_links_is_answered_and_the_rest_waits_in_order(rig):
    """A message interval's ACK costs tens of microseconds and is answered at once; the arming
    behind it in the same datagram acts on the vehicle, so it and everything after it wait for
    the poll after the tick, in the order they came."""
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    vehicle.step(1)
    receive_all(listener, codec)
    frames = [M.MAVLink_command_long_message(1, 1, 510, 0, 30, 0, 0, 0, 0, 0, 0),      # GET_MESSAGE_INTERVAL
              M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),       # arm
              M.MAVLink_command_long_message(1, 1, 510, 0, 31, 0, 0, 0, 0, 0, 0)]
    listener.sendto(b"".join(codec.encode(f) for f in frames), bridge.local_addresses[0])
    bridge.wait(EARLY_ANSWER_MIN_S / 2)
    answered = receive_all(listener, codec)
    assert [(m.get_type(), getattr(m, "message_id", None)) for m in answered
            if m.get_type() in ("COMMAND_ACK", "MESSAGE_INTERVAL")] == [("MESSAGE_INTERVAL", 30), ("COMMAND_ACK", None)]
    assert not vehicle.armed and vehicle.tick_index == 1
    vehicle.step(1)
    assert vehicle.armed
    later = [m for m in receive_all(listener, codec) if m.get_type() in ("COMMAND_ACK", "MESSAGE_INTERVAL")]
    assert [(m.get_type(), getattr(m, "command", None), getattr(m, "message_id", None)) for m in later] == [
        ("COMMAND_ACK", 400, None), ("MESSAGE_INTERVAL", None, 31), ("COMMAND_ACK", 510, None)]   # as PX4 orders them


def test_nothing_is_answered_in_the_final_busy_wait(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 510, 0, 30, 0, 0, 0, 0, 0, 0)),
                    bridge.local_addresses[0])
    bridge.wait(0.0)                  # what the pacer calls in the last 0.2 ms before a slot
    assert not any(m.get_type() == "COMMAND_ACK" for m in receive_all(listener, codec))
    vehicle.step(1)
    assert [m.command for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"] == [510]


def test_a_flood_close_to_the_next_tick_is_left_to_the_poll(rig):
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    hb = codec.encode(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    for _ in range(1000):
        listener.sendto(hb, bridge.local_addresses[0])
    bridge.wait(EARLY_ANSWER_MIN_S / 2)
    stats = bridge.core.stats
    assert 1 <= stats["rx_datagrams"] <= 16 and stats["flood_dropped"] == 0
    vehicle.step(1)
    assert bridge.core.stats["flood_dropped"] == 16


def test_a_flood_while_waiting_is_bounded_too(rig):
    vehicle, bridge, listener = rig
    junk = b"\xfd\x09junk" * 3
    for _ in range(1000):
        listener.sendto(junk, bridge.local_addresses[0])
    bridge.wait(1.0)
    bridge.wait(1e-3)
    stats = bridge.core.stats
    # Between ticks a poll's share is read and answered, no more: the rest waits for the poll.
    assert stats["rx_datagrams"] == 16 and stats["flood_dropped"] == 0
    vehicle.step(1)
    assert bridge.core.stats["rx_datagrams"] == 32 and bridge.core.stats["flood_dropped"] == 16


def test_backlogged_links_are_served_in_the_order_they_were_added():
    """Lockstep is deterministic for a given arrival order: with both links backlogged, the GCS
    link's commands reach the vehicle before the API link's, whatever the objects' addresses."""
    vehicle = Vehicle()
    listeners = [client_socket(), client_socket()]
    core = BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, listeners[0].getsockname()),
                                LinkConfig("api", GCS_LINK_RATES_HZ, listeners[1].getsockname())])
    bridge = UdpBridge(core, [(LOOPBACK, 0), (LOOPBACK, 0)], max_datagrams_per_poll=16, max_backlog=256)
    bridge.attach(vehicle)
    order = []
    dispatch = core._dispatch
    core._dispatch = lambda link, msg, address: (order.append(link.index), dispatch(link, msg, address))
    try:
        codec = Codec(255, 190)
        ping = codec.encode(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30,
                                                           0, 0, 0, 0, 0, 0))
        for link in (1, 0):                                      # the API link's arrive first
            for _ in range(40):
                listeners[link].sendto(ping, bridge.local_addresses[link])
        for _ in range(4):
            vehicle.step(1)
        assert order == [0] * 16 + [1] * 16 + [0] * 16 + [1] * 16 + [0] * 8 + [1] * 8
    finally:
        bridge.close()
        for listener in listeners:
            listener.close()


def test_a_burst_waits_in_the_backlog_and_loses_nothing(rig):
    """200 commands sent back to back (a script's salvo): 16 a poll, in order, every one answered."""
    vehicle, bridge, listener = rig
    codec = Codec(255, 190)
    for n in range(200):
        listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, n,
                                                                    0, 0, 0, 0, 0, 0)), bridge.local_addresses[0])
    vehicle.step(1)
    assert bridge.core.stats["rx_datagrams"] == 16
    answers = []
    for _ in range(13):             # read as they come: 400 replies would overflow this socket's buffer
        answers += [m.message_id for m in receive_all(listener, codec) if m.get_type() == "MESSAGE_INTERVAL"]
        vehicle.step(1)
    assert answers == list(range(200)) and bridge.core.stats["flood_dropped"] == 0


def test_stepped_in_runs_it_sends_the_same_frames_in_fewer_datagrams(kernel_calls):
    """A lockstep poll rate (attach's poll_hz) and runs of ticks change when datagrams are read
    and how the frames share datagrams, not which frames go out, made on which ticks: a second of
    hovering's telemetry, byte for byte (time stamps included), while the ticks between polls
    and streams run in far fewer calls of the board's kernel, and the frames of a run in fewer
    datagrams."""
    sent, calls = {}, {}
    for poll_hz, steps in ((None, (1,) * 100), (100, (100,))):
        listener = client_socket()
        listener.setblocking(False)
        vehicle = Vehicle()
        assert vehicle.arm().accepted and vehicle.takeoff(1.0).accepted
        assert run_until(vehicle, lambda: vehicle.mode is FlightMode.HOLD, 10.0)
        core = BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, listener.getsockname(), 3000)])
        datagrams = []
        with UdpBridge(core, [(LOOPBACK, 0)]) as bridge:
            bridge.attach(vehicle, poll_hz)
            kernel_calls[0] = 0
            for _ in range(10):         # read every 0.1 s: the socket's buffer holds about 250
                for ticks in steps:
                    vehicle.step(ticks)
                try:
                    while True:
                        datagrams.append(listener.recv(65535))
                except BlockingIOError:
                    pass
            calls[poll_hz] = kernel_calls[0]
        listener.close()
        sent[poll_hz] = datagrams
        assert core.stats["tx_datagrams"] == len(datagrams)         # counted as they went on the wire
        assert core.stats["tx_bytes"] == sum(map(len, datagrams))
    assert sum(len(Codec(255).decode(d).messages) for d in sent[None]) > 300
    assert b"".join(sent[100]) == b"".join(sent[None]) and len(sent[100]) < len(sent[None]) / 2
    assert all(len(d) <= TX_DATAGRAM_BYTES for d in sent[100])
    assert calls[None] == 1000 and calls[100] < 300


def test_polled_at_100_hz_a_command_is_read_at_the_next_poll():
    listener = client_socket()
    vehicle = Vehicle()
    core = BridgeCore(vehicle, [LinkConfig("gcs", {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}, listener.getsockname())])
    with UdpBridge(core, [(LOOPBACK, 0)]) as bridge:
        bridge.attach(vehicle, 100)
        codec = Codec(255, 190)
        vehicle.step(1)                                       # the first HEARTBEAT is due at 0
        receive_all(listener, codec)
        listener.sendto(codec.encode(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                        bridge.local_addresses[0])
        vehicle.step(8)
        assert not vehicle.armed and not receive_all(listener, codec)
        vehicle.step(1)                                       # tick 10: the poll
        assert vehicle.armed
        assert [m.command for m in receive_all(listener, codec) if m.get_type() == "COMMAND_ACK"] == [400]
    listener.close()


def test_ports_in_use_are_reported(rig):
    vehicle, bridge, _ = rig
    with pytest.raises(OSError):
        UdpBridge(bridge.core, [bridge.local_addresses[0]])
