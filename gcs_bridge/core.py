"""The sans-I/O MAVLink bridge: datagrams in -> vehicle calls; vehicle state -> datagrams out.

One BridgeCore serves one vehicle over any number of links (PX4 SITL has two: the GCS link
and the API/offboard link). A link is one MAVLink channel with its own sequence numbers,
stream rates and peers. Every address that sends a valid message becomes a peer of its
link: telemetry goes to the link's default remote and all its peers, replies (ACKs,
parameters, requested messages) go to the sender only, and the vehicle's events go to
everyone as STATUSTEXT. Nothing here touches a socket or a clock: the UDP adapter feeds
`receive()` and calls `tick()` from a vehicle task, then sends what `take_outgoing()` gives:
batches of datagrams, each for a list of destinations.

The telemetry a link sends on one tick goes out in one datagram (several, past
TX_DATAGRAM_BYTES), as ArduPilot's SITL sends it; PX4 sends one message per datagram.
Every MAVLink reader parses a datagram as a stream of frames (pymavlink, MAVProxy, MAVSDK,
QGroundControl), and a datagram costs the loop about 3 us to send whatever it holds.

Nothing a peer sends raises out of the core: bad frames are counted by kind, messages for
other systems are ignored and counted, malformed requests are refused with a COMMAND_ACK
and/or a STATUSTEXT, and counted.
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from dataclasses import dataclass
from importlib import metadata
from typing import Callable, Hashable, Mapping, Sequence

from firmware_sim.api import Event, EventKind, Severity
from firmware_sim.params import ParameterError
from gcs_bridge import ftp, setpoints
from gcs_bridge.codec import (Codec, FrameError, Timesync, mavlink, signature_state, thrust_body_of,
                              timesync_target_of)
from gcs_bridge.commands import DENIED, LINK_COMMANDS, MAV_CMD_DO_SET_MODE, Command, CommandDispatcher, Reply
from gcs_bridge.geo import GeoOrigin
from gcs_bridge.modes import split_custom_mode
from gcs_bridge.param_protocol import ParamProtocol
from gcs_bridge.telemetry import StreamScheduler, TelemetryBuilder
from gcs_bridge.telemetry_fast import FastTelemetry

log = logging.getLogger(__name__)
M = mavlink
Address = Hashable
Batch = tuple[int, list[Address], list[bytes]]       # link index, destinations, datagrams

MAV_TYPE_GCS = 6
MAV_COMP_ID_ALL = 0
MAV_COMP_ID_AUTOPILOT1 = 1

#: No GCS heartbeat from a peer that sent them for this long: the GCS is gone (logged).
GCS_HEARTBEAT_LOSS_US = 5_000_000
#: A peer silent this long gets no more telemetry (the default remote always does).
PEER_TIMEOUT_US = 60_000_000
#: At most this many peers per link; a new one evicts the longest silent.
MAX_PEERS_PER_LINK = 8
#: The same STATUSTEXT at most once per this interval of simulated time.
STATUSTEXT_REPEAT_US = 1_000_000
STATUSTEXT_CHUNK = 50
STATUSTEXT_MAX_CHUNKS = 4
#: Parameter lists are paced: this many PARAM_VALUEs per second of simulated time.
PARAM_VALUES_PER_S = 2000
_LIVENESS_CHECK_US = 100_000
#: The frames a link sends on one tick share datagrams up to this size: an Ethernet frame's
#: UDP payload (1500 - 20 - 8), so that no datagram is fragmented on the way.
TX_DATAGRAM_BYTES = 1472

# Capabilities announced in AUTOPILOT_VERSION.
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

#: Messages that act on the vehicle: with signing on, only signed ones are obeyed.
SIGNED_ONLY = frozenset({
    M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_SET_MODE,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
    M.MAVLINK_MSG_ID_PARAM_SET,
})

_COMMANDS = frozenset({M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT})


def acts_on_vehicle(msg) -> bool:
    """Whether a message may change what the vehicle does (SIGNED_ONLY, but for the commands
    that only ask something of the link, LINK_COMMANDS): the ones that can cost a tick's
    worth of time, a setpoint that moves the reference say."""
    msg_id = msg.get_msgId()
    if msg_id in _COMMANDS:
        return msg.command not in LINK_COMMANDS
    return msg_id in SIGNED_ONLY


STAT_KEYS = (
    "rx_datagrams", "rx_bytes", "rx_messages", "tx_datagrams", "tx_bytes", "tx_errors",
    *(e.value for e in FrameError), "wrong_target", "own_echo", "ignored",
    "unsigned_refused", "bad_signature", "refused_commands", "refused_setpoints", "refused_params",
    "flood_dropped", "statustext_suppressed", "gcs_lost", "peers_evicted",
    "commands", "setpoints", "internal_errors",
)


@dataclass(frozen=True)
class LinkConfig:
    """One MAVLink channel: its name, default stream rates [Hz], default remote, and the phase of
    its streams [us] (see StreamScheduler)."""

    name: str
    rates_hz: Mapping[int, float]
    default_remote: Address | None = None
    phase_us: int = 0


@dataclass
class Peer:
    address: Address
    last_rx_us: int
    system_id: int = 0
    component_id: int = 0
    heartbeat_us: int | None = None
    lost: bool = False


class Link:
    """State of one channel: codec, stream schedule, peers and pending parameter values."""

    def __init__(self, index: int, config: LinkConfig, system_id: int, tick_us: int) -> None:
        self.index = index
        self.name = config.name
        self.codec = Codec(system_id)
        self.scheduler = StreamScheduler(config.rates_hz, tick_us, config.phase_us)
        self.default_remote = config.default_remote
        self.peers: dict[Address, Peer] = {}
        self.param_queue: deque[tuple[Address, int]] = deque()

    def destinations(self) -> list[Address]:
        out = [] if self.default_remote is None else [self.default_remote]
        out += [a for a in self.peers if a != self.default_remote]
        return out


class BridgeCore:
    """MAVLink for one vehicle over several links, without I/O."""

    def __init__(self, vehicle, links: Sequence[LinkConfig], *, origin: GeoOrigin | None = None,
                 link_clock_us: Callable[[], int] | None = None, compiled_telemetry: bool = True) -> None:
        """vehicle: a firmware_sim Vehicle. origin: the geodetic origin (default: SIM_HOME_*, live).
        link_clock_us: the clock that peers' liveness is judged by (default: simulated time);
        the UDP adapter passes the wall clock, since ground stations live in wall time.
        compiled_telemetry: encode the high-rate streams in compiled code (gcs_bridge.
        telemetry_fast) when the vehicle runs its compiled tick; False: TelemetryBuilder only."""
        self.vehicle = vehicle
        p = vehicle.params
        self.origin = origin or _home_of(p)
        self._link_clock_us = link_clock_us or (lambda: vehicle.time_us)
        tick_us = 1_000_000 // vehicle.tick_hz
        self.links = [Link(i, cfg, vehicle.system_id, tick_us) for i, cfg in enumerate(links)]
        self._stats = dict.fromkeys(STAT_KEYS, 0)
        self.telemetry = TelemetryBuilder(p, self.origin, lambda: self._frame_errors())
        compiled_state = vehicle.compiled_state if compiled_telemetry else None
        self._fast = None if compiled_state is None else FastTelemetry(*compiled_state)
        self.params = ParamProtocol(p, vehicle.set_parameter)
        self.dispatcher = CommandDispatcher(vehicle, self.telemetry.message_ids,
                                            frozenset({M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}))
        self._params_per_tick = max(1, PARAM_VALUES_PER_S // vehicle.tick_hz)
        self._outgoing: list[Batch] = []
        self._events: list[Event] = []
        self._deferred: list[tuple[int, object, Address]] = []
        self._statustext_last_us: dict[str, int] = {}
        self._statustext_id = 0
        self._next_liveness_us = 0
        self._signing = False
        self._ignored_seen: set[int] = set()
        self._handlers: dict[int, Callable[[Link, object, Address], None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position_target,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_attitude_target,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_ftp,
            M.MAVLINK_MSG_ID_PING: self._on_ping,
        }
        vehicle.add_event_listener(self._on_event)
        if origin is None:
            p.subscribe(self._on_param_changed)

    # ----------------------------------------------------------------- public

    @property
    def stats(self) -> dict[str, int]:
        """Link statistics: datagrams and bytes, each kind of bad input, refusals, drops."""
        return dict(self._stats)

    def count(self, key: str, n: int = 1) -> None:
        """Add to a statistic (the adapter counts its own drops and send errors here)."""
        self._stats[key] += n

    def notice(self, text: str, severity: Severity = Severity.WARNING) -> None:
        """A STATUSTEXT to every ground station (the same text at most once a second)."""
        self._statustext(text, int(severity))

    def enable_signing(self, key: bytes, timestamp_10us: int) -> None:
        """MAVLink 2 signing on every link: sign what we send, obey only signed commands."""
        for link in self.links:
            link.codec.enable_signing(key, timestamp_10us, link_id=link.index)
        self._signing = True

    def receive(self, link_index: int, data: bytes, address: Address, asks_only: bool = False) -> None:
        """One datagram from `address` on a link. asks_only: handle its messages only up to the
        first that acts on the vehicle (acts_on_vehicle); that one and every later one, of this
        datagram and the next ones, wait for handle_deferred, in the order they came."""
        if self._deferred and not asks_only:
            self.handle_deferred()
        link = self.links[link_index]
        self._stats["rx_datagrams"] += 1
        self._stats["rx_bytes"] += len(data)
        decoded = link.codec.decode(data)
        for error in decoded.errors:
            self._stats[error.value] += 1
        for msg in decoded.messages:
            if asks_only and (self._deferred or acts_on_vehicle(msg)):
                self._deferred.append((link_index, msg, address))
            else:
                self.handle_message(link_index, msg, address)

    @property
    def deferring(self) -> bool:
        """Whether messages wait for handle_deferred (see receive's asks_only)."""
        return bool(self._deferred)

    def handle_deferred(self) -> None:
        """Handle the messages that receive(asks_only=True) kept back, in the order they came."""
        if not self._deferred:
            return
        deferred, self._deferred = self._deferred, []
        for link_index, msg, address in deferred:
            self.handle_message(link_index, msg, address)

    def handle_message(self, link_index: int, msg, address: Address) -> None:
        """One decoded message from `address` on a link."""
        link = self.links[link_index]
        self._stats["rx_messages"] += 1
        if msg.get_srcSystem() == self.vehicle.system_id and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1:
            self._stats["own_echo"] += 1       # our own frames looped back, or a duplicate system id
            return
        self._touch_peer(link, msg, address)
        msg_id = msg.get_msgId()
        if self._signing and msg_id in SIGNED_ONLY:
            carried, valid = signature_state(msg)
            if not valid:
                self._refuse_unsigned(link, msg, address, carried)
                return
        handler = self._handlers.get(msg_id)
        if handler is None:
            self._stats["ignored"] += 1
            if msg_id not in self._ignored_seen:
                self._ignored_seen.add(msg_id)
                log.info("%s link: ignoring %s messages (from system %d)", link.name, msg.get_type(),
                         msg.get_srcSystem())
            return
        try:
            handler(link, msg, address)
        except (ValueError, TypeError, OverflowError, IndexError, struct.error) as exc:
            # A field the handlers did not foresee (the generated codec accepts anything
            # its struct format does): refuse it rather than let it stop the loop.
            log.warning("refused %s from %s: %s", msg.get_type(), address, exc)
            self._stats["malformed"] += 1
        self._flush_events()

    def tick(self, time_us: int) -> None:
        """After a vehicle tick: events, paced parameter values, link liveness, telemetry."""
        # Runs after every tick of the 1 kHz loop: the path where nothing is due stays short.
        if self._events:
            self._flush_events()
        links = self.links
        for link in links:
            if link.param_queue:
                self._drain_params(link)
        now_link = self._link_clock_us()
        if now_link >= self._next_liveness_us:
            self._next_liveness_us = now_link + _LIVENESS_CHECK_US
            self._check_liveness(now_link)
        for link in links:
            if time_us >= link.scheduler.next_due_us:
                break
        else:
            return
        view = None
        built: dict[int, object] = {}
        telemetry = self.telemetry
        fast = None if self._signing else self._fast
        gravity_mps2 = self.vehicle.params["VEH_GRAVITY"]
        for link in links:
            if time_us < link.scheduler.next_due_us:
                continue
            due = link.scheduler.pop_due(time_us)
            mav = link.codec.mav
            seq0 = mav.seq
            joined = fast.joined(due, seq0, mav.srcSystem, mav.srcComponent, time_us, telemetry.origin,
                                 gravity_mps2) if fast is not None else None
            if joined and len(joined) <= TX_DATAGRAM_BYTES:     # the common tick: one datagram
                frames = [joined]
                mav.total_packets_sent += len(due)
                mav.total_bytes_sent += len(joined)
            else:
                compiled = fast.frames(due, seq0, mav.srcSystem, mav.srcComponent, time_us, telemetry.origin,
                                       gravity_mps2) if fast is not None else None
                frames = []
                for i, msg_id in enumerate(due):
                    frame = None if compiled is None else compiled[i]
                    if frame is not None:
                        mav.total_packets_sent += 1
                        mav.total_bytes_sent += len(frame)
                        frames.append(frame)
                        continue
                    mav.seq = (seq0 + i) % 256
                    item = built.get(msg_id)
                    if item is None:
                        if view is None:
                            view = telemetry.view(self.vehicle.snapshot())
                        # Unsigned, a streamed message is packed straight from its fields (pymavlink's
                        # bytes, a third of the cost); signed, pymavlink signs the message object.
                        item = None if self._signing else telemetry.payload(msg_id, view)
                        if item is None:
                            item = telemetry.build(msg_id, view)
                        built[msg_id] = item
                    frames.append(frame_unsigned(mav, *item) if type(item) is tuple else link.codec.encode(item))
            mav.seq = (seq0 + len(due)) % 256
            self._send_frames(link, frames)

    def next_due_us(self) -> float:
        """When tick() next has something to send [us, simulated]: now (0) while events or
        parameter values wait, else the next stream's due time (math.inf: no stream). Peers'
        liveness is judged on whichever tick it runs."""
        if self._events:
            return 0
        due_us = math.inf
        for link in self.links:
            if link.param_queue:
                return 0
            due_us = min(due_us, link.scheduler.next_due_us)
        return due_us

    def take_outgoing(self) -> list[Batch]:
        """What to send since the last call, in order: (link index, destinations, datagrams),
        each datagram to each destination."""
        out = self._outgoing
        if out:
            self._outgoing = []
        return out

    def autopilot_version(self) -> M.MAVLink_message:
        major, minor, patch = _version_triplet()
        sw = major << 24 | minor << 16 | patch << 8 | M.FIRMWARE_VERSION_TYPE_OFFICIAL
        return M.MAVLink_autopilot_version_message(CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                   0, 0, self.vehicle.system_id, [0] * 18)

    # ----------------------------------------------------------------- sending

    def _send(self, link: Link, msg, to: Address | None = None) -> None:
        """Encode on the link; to one address, or to every destination of the link."""
        self._send_frames(link, [link.codec.encode(msg)], to)

    def _send_frames(self, link: Link, frames: list[bytes], to: Address | None = None) -> None:
        """In order, as few datagrams as fit them (see datagrams_of); to one address, or to
        every destination of the link."""
        datagrams = datagrams_of(frames)
        self._stats["tx_datagrams"] += len(datagrams)
        self._stats["tx_bytes"] += sum(map(len, datagrams))
        self._outgoing.append((link.index, link.destinations() if to is None else [to], datagrams))

    def _send_all_links(self, msg) -> None:
        for link in self.links:
            self._send(link, msg)

    def _statustext(self, text: str, severity: int, link: Link | None = None, to: Address | None = None) -> None:
        """STATUSTEXT to one address on one link, or everywhere; repeats within a second dropped."""
        now = self.vehicle.time_us
        last = self._statustext_last_us.get(text)
        if last is not None and now - last < STATUSTEXT_REPEAT_US:
            self._stats["statustext_suppressed"] += 1
            return
        self._statustext_last_us[text] = now
        if len(self._statustext_last_us) > 256:
            self._statustext_last_us = {k: v for k, v in self._statustext_last_us.items()
                                        if now - v < STATUSTEXT_REPEAT_US}
        for msg in self._statustext_messages(text, severity):
            if link is None:
                self._send_all_links(msg)
            else:
                self._send(link, msg, to)

    def _statustext_messages(self, text: str, severity: int) -> list:
        data = text.encode("ascii", errors="replace")[: STATUSTEXT_CHUNK * STATUSTEXT_MAX_CHUNKS]
        if len(data) <= STATUSTEXT_CHUNK:
            return [M.MAVLink_statustext_message(severity, data, 0, 0)]
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")      # the reader sees the end at the first chunk shorter than 50
        return [M.MAVLink_statustext_message(severity, c, self._statustext_id, i) for i, c in enumerate(chunks)]

    def _ack(self, link: Link, msg, address: Address, command: int, reply: Reply, new_events: list[Event]) -> None:
        ack = M.MAVLink_command_ack_message(command, reply.result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._send(link, ack, address)
        if reply.result != 0:
            self._stats["refused_commands"] += 1
        if reply.text and not any(e.text == reply.text for e in new_events):
            severity = Severity.INFO if reply.result == 0 else Severity.WARNING
            self._statustext(reply.text, int(severity), link, address)

    # ----------------------------------------------------------------- input handlers

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.vehicle.system_id) and (
            target_component is None or target_component in (MAV_COMP_ID_ALL, MAV_COMP_ID_AUTOPILOT1))
        if not ok:
            self._stats["wrong_target"] += 1
        return ok

    def _touch_peer(self, link: Link, msg, address: Address) -> None:
        now = self._link_clock_us()
        peer = link.peers.get(address)
        if peer is None:
            if len(link.peers) >= MAX_PEERS_PER_LINK:
                oldest = min(link.peers.values(), key=lambda p: p.last_rx_us)
                del link.peers[oldest.address]
                self._stats["peers_evicted"] += 1
            peer = link.peers[address] = Peer(address, now)
            log.info("%s link: new peer %s (system %d)", link.name, address, msg.get_srcSystem())
        peer.last_rx_us = now
        peer.system_id, peer.component_id = msg.get_srcSystem(), msg.get_srcComponent()

    def _refuse_unsigned(self, link: Link, msg, address: Address, carried: bool) -> None:
        self._stats["unsigned_refused"] += 1
        if carried:
            self._stats["bad_signature"] += 1
        what = "bad signature" if carried else "unsigned"
        msg_id = msg.get_msgId()
        if msg_id in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_SET_MODE):
            if not self._for_us(msg.target_system, getattr(msg, "target_component", None)):
                return
            command = MAV_CMD_DO_SET_MODE if msg_id == M.MAVLINK_MSG_ID_SET_MODE else msg.command
            self._ack(link, msg, address, command, Reply(DENIED, f"Refused {what} command: signing is on"), [])
        else:
            self._statustext(f"Refused {what} {msg.get_type()}: signing is on", int(Severity.WARNING), link, address)

    def _on_heartbeat(self, link: Link, msg, address: Address) -> None:
        if msg.type != MAV_TYPE_GCS:
            return
        peer = link.peers[address]
        peer.heartbeat_us = self._link_clock_us()
        if peer.lost:
            peer.lost = False
            log.warning("%s link: ground station %s (system %d) is back", link.name, address, peer.system_id)

    def _execute(self, run: Callable[[], Reply]) -> tuple[Reply, list[Event]]:
        """Run a command; also return the vehicle events it raised (its own refusal texts)."""
        before = len(self._events)
        reply = run()
        return reply, self._events[before:]

    def _on_command_long(self, link: Link, msg, address: Address) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._command(link, msg, address, Command.from_long(msg))

    def _on_command_int(self, link: Link, msg, address: Address) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._command(link, msg, address, Command.from_int(msg))

    def _command(self, link: Link, msg, address: Address, cmd: Command) -> None:
        self._stats["commands"] += 1
        reply, events = self._execute(lambda: self.dispatcher.execute(cmd, link.scheduler))
        self._ack(link, msg, address, cmd.command, reply, events)
        if reply.interval is not None:
            self._send(link, M.MAVLink_message_interval_message(*reply.interval), address)
        for msg_id in reply.send:
            if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                out = self.autopilot_version()
            else:
                out = self.telemetry.build(msg_id, self.telemetry.view(self.vehicle.snapshot()))
            self._send(link, out, None if reply.broadcast else address)

    def _on_set_mode(self, link: Link, msg, address: Address) -> None:
        # PX4 turns SET_MODE into DO_SET_MODE and acknowledges it as such.
        if not self._for_us(msg.target_system):
            return
        self._stats["commands"] += 1
        main, sub = split_custom_mode(msg.custom_mode)
        reply, events = self._execute(lambda: self.dispatcher.set_mode(msg.base_mode, main, sub))
        self._ack(link, msg, address, MAV_CMD_DO_SET_MODE, reply, events)

    def _refuse_setpoint(self, link: Link, address: Address, text: str) -> None:
        self._stats["refused_setpoints"] += 1
        self._statustext(text, int(Severity.WARNING), link, address)

    def _on_position_target(self, link: Link, msg, address: Address) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self._stats["setpoints"] += 1
        try:
            sp = setpoints.position_setpoint(msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                                             (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
                                             msg.yaw, msg.yaw_rate)
        except setpoints.SetpointError as exc:
            self._refuse_setpoint(link, address, f"Position target refused: {exc}")
            return
        if not self.vehicle.set_position_setpoint(sp).accepted:
            self._stats["refused_setpoints"] += 1       # the vehicle's event says why

    def _on_attitude_target(self, link: Link, msg, address: Address) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self._stats["setpoints"] += 1
        try:
            sp = setpoints.attitude_setpoint(msg.type_mask, tuple(msg.q),
                                             (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                                             msg.thrust, thrust_body_of(msg))
        except setpoints.SetpointError as exc:
            self._refuse_setpoint(link, address, f"Attitude target refused: {exc}")
            return
        if not self.vehicle.set_attitude_setpoint(sp).accepted:
            self._stats["refused_setpoints"] += 1

    def _on_param_request_list(self, link: Link, msg, address: Address) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            link.param_queue = deque(item for item in link.param_queue if item[0] != address)
            link.param_queue.extend((address, i) for i in range(self.params.count))

    def _drain_params(self, link: Link) -> None:
        for _ in range(min(self._params_per_tick, len(link.param_queue))):
            address, index = link.param_queue.popleft()
            self._send(link, self.params.value_message(index), address)

    def _on_param_request_read(self, link: Link, msg, address: Address) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        try:
            index = self.params.lookup(msg.param_id, msg.param_index)
        except ParameterError as exc:
            self._stats["refused_params"] += 1
            self._statustext(f"Param read refused: {exc}", int(Severity.WARNING), link, address)
            return
        self._send(link, self.params.value_message(index), address)

    def _on_param_set(self, link: Link, msg, address: Address) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        before = len(self._events)
        try:
            index = self.params.set(msg.param_id, msg.param_value, msg.param_type)
        except ParameterError as exc:
            self._stats["refused_params"] += 1
            self._statustext(f"Param set refused: {exc}", int(Severity.WARNING), link, address)
            index = self.params.index_of(msg.param_id)
            if index is not None:
                # The current value tells the client its write did not take.
                self._send(link, self.params.value_message(index), address)
            return
        # A change is news for every ground station, as on PX4.
        self._send_all_links(self.params.value_message(index))
        if not self.params.is_live(index) and len(self._events) == before:
            self._statustext(f"{msg.param_id} takes effect after restart", int(Severity.NOTICE), link, address)

    def _on_timesync(self, link: Link, msg, address: Address) -> None:
        if msg.tc1 != 0:
            return      # an answer to our own request: nothing to adjust, our clock is the reference
        target = timesync_target_of(msg)
        if target != (0, 0) and not self._for_us(*target):
            return
        now_ns = self.vehicle.time_us * 1000
        self._send(link, Timesync(now_ns, msg.ts1, msg.get_srcSystem(), msg.get_srcComponent()), address)

    def _on_ping(self, link: Link, msg, address: Address) -> None:
        # A request has no target; the answer echoes time and sequence back to the sender.
        if (msg.target_system, msg.target_component) == (0, 0):
            self._send(link, M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                    msg.get_srcComponent()), address)

    def _on_mission_request_list(self, link: Link, msg, address: Address) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            mission_type = getattr(msg, "mission_type", 0)
            self._send(link, M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                             mission_type), address)

    def _on_ftp(self, link: Link, msg, address: Address) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        payload = ftp.reply_payload(msg.payload)
        if payload is None:
            self._stats["malformed"] += 1
            return
        self._send(link, M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                  payload), address)

    # ----------------------------------------------------------------- events and liveness

    def _on_param_changed(self, name: str, _value: float) -> None:
        if name.startswith("SIM_HOME_"):
            self.origin = self.telemetry.origin = _home_of(self.vehicle.params)

    def _on_event(self, event: Event) -> None:
        self._events.append(event)      # sent from the loop, after the call that raised it

    def _flush_events(self) -> None:
        if not self._events:
            return
        events, self._events = self._events, []
        for event in events:
            self._statustext(event.text, int(event.severity))
            if event.kind in (EventKind.FAILSAFE, EventKind.FAULT):
                log.warning("vehicle %d: %s", self.vehicle.system_id, event.text)

    def _check_liveness(self, now_us: int) -> None:
        for link in self.links:
            for peer in list(link.peers.values()):
                silent_us = None if peer.heartbeat_us is None else now_us - peer.heartbeat_us
                if silent_us is not None and not peer.lost and silent_us > GCS_HEARTBEAT_LOSS_US:
                    peer.lost = True
                    self._stats["gcs_lost"] += 1
                    text = f"GCS lost: no heartbeat from system {peer.system_id} for {GCS_HEARTBEAT_LOSS_US / 1e6:g} s"
                    log.warning("%s link: %s (%s)", link.name, text, peer.address)
                    self._statustext(text, int(Severity.WARNING))
                if now_us - peer.last_rx_us > PEER_TIMEOUT_US:
                    del link.peers[peer.address]
                    link.param_queue = deque(item for item in link.param_queue if item[0] != peer.address)
                    log.info("%s link: peer %s silent, dropped", link.name, peer.address)

    def _frame_errors(self) -> int:
        s = self._stats
        return s["bad_crc"] + s["bad_prefix"] + s["malformed"] + s["truncated"]


_V2_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_MCRF4XX = M.mcrf4xx        # fastcrc's CRC-16/MCRF4XX, which pymavlink uses when it is installed


def _x25crc(data: bytes) -> int:
    return _MCRF4XX(data, 0xFFFF) if _MCRF4XX is not None else M.x25crc(data).crc


def datagrams_of(frames: list[bytes]) -> list[bytes]:
    """The frames, in order, joined into datagrams of at most TX_DATAGRAM_BYTES each."""
    if len(frames) <= 1:
        return frames
    if sum(map(len, frames)) <= TX_DATAGRAM_BYTES:
        return [b"".join(frames)]
    datagrams, part, size = [], [], 0
    for frame in frames:
        if part and size + len(frame) > TX_DATAGRAM_BYTES:
            datagrams.append(b"".join(part))
            part, size = [], 0
        part.append(frame)
        size += len(frame)
    datagrams.append(b"".join(part))
    return datagrams


def frame_unsigned(mav: M.MAVLink, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
    """What mav.send() writes for an unsigned MAVLink 2 message with this payload (trailing
    zeros trimmed, the channel's sequence number, CRC with CRC_EXTRA), and its counters."""
    body = payload.rstrip(b"\0") or payload[:1]
    header = _V2_HEADER.pack(M.PROTOCOL_MARKER_V2, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                             msg_id & 0xFFFF, msg_id >> 16)
    frame = header + body
    frame += _CRC.pack(_x25crc(frame[1:] + bytes((crc_extra,))))
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(frame)
    return frame


def _home_of(params) -> GeoOrigin:
    return GeoOrigin(params["SIM_HOME_LAT"], params["SIM_HOME_LON"], params["SIM_HOME_ALT"])


def _version_triplet() -> tuple[int, int, int]:
    try:
        parts = metadata.version("tiltquad").split(".")
        return tuple((int(p) if p.isdigit() else 0) for p in (parts + ["0", "0"])[:3])  # type: ignore[return-value]
    except metadata.PackageNotFoundError:
        return 0, 0, 0
