"""The sans-I/O MAVLink bridge: datagrams in -> vehicle calls; vehicle state -> datagrams out.

One BridgeCore serves one vehicle over any number of links (gcs_bridge.links; PX4 SITL has two:
the GCS link and the API/offboard link). Telemetry goes to each link's default remote and all
its peers, replies (ACKs, parameters, requested messages) to the sender only, and the vehicle's
events to everyone as STATUSTEXT. Nothing here touches a socket or a clock: the UDP adapter
feeds `receive()` and calls `tick()` from a vehicle task, and at the end of the loop's step
sends what `take_outgoing()` gives: batches of datagrams, each for a list of destinations (and
counts what it sent: tx_datagrams, tx_bytes, tx_errors). What each message does is in
gcs_bridge.handlers.

The telemetry a link sends on one tick is joined into one datagram (several, past
TX_DATAGRAM_BYTES), as ArduPilot's SITL sends it, and the adapter joins a step's batches
again (PX4 sends one message per datagram). Every MAVLink reader parses a datagram as a stream
of frames (pymavlink, MAVProxy, MAVSDK, QGroundControl), and a datagram costs the loop about
3 us to send whatever it holds.

Nothing a peer sends raises out of the core: bad frames are counted by kind, messages for
other systems are ignored and counted, malformed requests are refused with a COMMAND_ACK
and/or a STATUSTEXT, and counted.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import Callable, Sequence, TypeVar

from firmware_sim.api import Event, EventKind, Severity
from gcs_bridge import handlers, setpoints
from gcs_bridge.codec import MAV_COMP_ID_AUTOPILOT1, FrameError, datagrams_of, mavlink, signature_state
from gcs_bridge.commands import DENIED, LINK_COMMANDS, MAV_CMD_DO_SET_MODE, CommandDispatcher, Reply
from gcs_bridge.ftp import FtpServer
from gcs_bridge.links import GCS_HEARTBEAT_LOSS_US, Address, Link, LinkConfig
from gcs_bridge.mission_protocol import MissionProtocol, Output, UploadLock
from gcs_bridge.modes import custom_mode
from gcs_bridge.param_protocol import ParamProtocol
from gcs_bridge.statustext import StatusTexts
from gcs_bridge.telemetry import Telemetry, unix_time_us

log = logging.getLogger(__name__)
M = mavlink
Batch = tuple[int, list[Address], list[bytes]]       # link index, destinations, datagrams
T = TypeVar("T")

MAV_COMP_ID_ALL = 0
#: Parameter lists are paced: this many PARAM_VALUEs per second of simulated time.
PARAM_VALUES_PER_S = 2000
_LIVENESS_CHECK_US = 100_000
#: The mission protocols' retries, timeouts and MISSION_CURRENT are looked at this often [us,
#: simulated]: every 10 ms, as PX4's receiver thread runs its mission manager.
MISSION_POLL_US = 10_000

#: Messages that act on the vehicle: with signing on, only signed ones are obeyed.
SIGNED_ONLY = frozenset({
    M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_SET_MODE,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT, M.MAVLINK_MSG_ID_MANUAL_CONTROL,
    M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE, M.MAVLINK_MSG_ID_PARAM_SET, M.MAVLINK_MSG_ID_MISSION_COUNT,
    M.MAVLINK_MSG_ID_MISSION_ITEM, M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
    M.MAVLINK_MSG_ID_MISSION_SET_CURRENT, M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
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
    "commands", "setpoints", "internal_errors", "refused_mission",
)


class BridgeCore:
    """MAVLink for one vehicle over several links, without I/O."""

    def __init__(self, vehicle, links: Sequence[LinkConfig], *, link_clock_us: Callable[[], int] | None = None,
                 wall_clock_us: Callable[[], int] = unix_time_us, ftp_root: Path | None = None) -> None:
        """vehicle: a firmware_sim Vehicle. link_clock_us: the clock that peers' liveness (and an
        FTP session's) is judged by (default: simulated time); the UDP adapter passes the wall
        clock, since ground stations live in wall time. wall_clock_us: the clock SYSTEM_TIME's
        Unix time starts from [us since 1970]. ftp_root: the vehicle's files, served by MAVLink
        FTP on every link (None: no FTP, as a PX4 built without it)."""
        self.vehicle = vehicle
        self._link_clock_us = link_clock_us
        self.links = [Link(i, cfg, vehicle.system_id, vehicle.dt_us) for i, cfg in enumerate(links)]
        self._stats = dict.fromkeys(STAT_KEYS, 0)
        self.telemetry = Telemetry(vehicle, self._frame_errors, wall_clock_us, ftp=ftp_root is not None)
        self.ftp = None if ftp_root is None else [FtpServer(ftp_root) for _ in self.links]
        """Each link's FTP server (gcs_bridge.ftp), by link index; None without FTP."""
        setpoints.load_compiled()
        self.params = ParamProtocol(vehicle.params, vehicle.set_parameter)
        self.dispatcher = CommandDispatcher(vehicle, self.telemetry.streamable, self.telemetry.requestable)
        lock = UploadLock()
        self.missions = [MissionProtocol(vehicle.plans, lock, vehicle.system_id, lambda: custom_mode(vehicle.mode),
                                         self.count) for _ in self.links]
        """Each link's mission protocol (gcs_bridge.mission_protocol), by link index."""
        self._next_mission_poll_us = 0
        # The mission protocols look on the first link's grid: with its 100 Hz streams in real
        # time, and on the ticks a lockstep poll rate that divides 100 Hz reads the sockets.
        self._mission_phase_us = links[0].phase_us % MISSION_POLL_US if links else 0
        self._params_per_tick = max(1, PARAM_VALUES_PER_S // vehicle.tick_hz)
        self._outgoing: list[Batch] = []
        self._events: list[Event] = []
        self._deferred: list[tuple[int, object, Address]] = []
        self._statustexts = StatusTexts()
        self._next_liveness_us = 0
        self._signing = False
        self._ignored_seen: set[int] = set()
        self._unsigned_heartbeats_seen: set[int] = set()       # link indices
        vehicle.add_event_listener(self._on_event)

    # ----------------------------------------------------------------- the adapter's interface

    @property
    def stats(self) -> dict[str, int]:
        """Link statistics: datagrams and bytes, each kind of bad input, refusals, drops."""
        return dict(self._stats)

    def close(self) -> None:
        """Release what the links hold open (an FTP session's file)."""
        for server in self.ftp or ():
            server.close()

    def count(self, key: str, n: int = 1) -> None:
        """Add to a statistic (the adapter counts its own drops and send errors here)."""
        self._stats[key] += n

    def notice(self, text: str, severity: Severity = Severity.WARNING) -> bool:
        """A STATUSTEXT to every ground station (the same text at most once a second); whether
        it was said."""
        return self.statustext(text, int(severity))

    def flooded(self, link_index: int, dropped: int = 1) -> None:
        """Input a link dropped unread under a flood (datagrams, or the rest of one past the
        poll's frames: see gcs_bridge.udp): counted, and said once a second."""
        self._stats["flood_dropped"] += dropped
        name = self.links[link_index].name
        if self.notice(f"{name} link flooded: dropping datagrams"):
            log.warning("%s link flooded: dropping datagrams", name)

    def enable_signing(self, key: bytes, timestamp_10us: int) -> None:
        """MAVLink 2 signing on every link: sign what we send, obey only signed commands."""
        for link in self.links:
            link.codec.enable_signing(key, timestamp_10us, link_id=link.index)
        self._signing = True

    def receive(self, link_index: int, data: bytes, address: Address, asks_only: bool = False,
                max_frames: int | None = None) -> int:
        """One datagram from `address` on a link; returns how many frames of it were read (good
        or bad). asks_only: handle its messages only up to the first that acts on the vehicle
        (acts_on_vehicle); that one and every later one, of this datagram and the next ones, wait
        for handle_deferred, in the order they came. max_frames: read at most this many; the
        rest of the datagram is dropped as a flood (flooded)."""
        if self._deferred and not asks_only:
            self.handle_deferred()
        link = self.links[link_index]
        self._stats["rx_datagrams"] += 1
        self._stats["rx_bytes"] += len(data)
        decoded = link.codec.decode(data, max_frames)
        if decoded.cut:
            self.flooded(link_index)
        for error in decoded.errors:
            self._stats[error.value] += 1
        for msg in decoded.messages:
            if asks_only and (self._deferred or acts_on_vehicle(msg)):
                self._deferred.append((link_index, msg, address))
            else:
                self.handle_message(link_index, msg, address)
        return len(decoded.messages) + len(decoded.errors)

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
        msg_id = msg.get_msgId()
        if self._signing:
            carried, valid = signature_state(msg)
            if not valid:
                # Answered if it only asks, but no peer (no telemetry) and no GCS heartbeat:
                # a sender without the key must not keep NAV_DLL_ACT's failsafe away.
                if msg_id in SIGNED_ONLY:
                    self._refuse_unsigned(link, msg, address, carried)
                elif msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
                    self._ignore_unsigned_heartbeat(link, msg, address, carried)
                else:
                    self._dispatch(link, msg, address)
                return
        new, evicted = link.touch(address, msg.get_srcSystem(), msg.get_srcComponent(), self.link_clock_us())
        if new:
            log.info("%s link: new peer %s (system %d)", link.name, address, msg.get_srcSystem())
            self._stats["peers_evicted"] += evicted
        self._dispatch(link, msg, address)

    def tick(self, time_us: int) -> None:
        """After a vehicle tick: events, paced parameter values, link liveness, telemetry."""
        # Runs after every tick of the 1 kHz loop: the path where nothing is due stays short.
        if self._events:
            self._flush_events()
        links = self.links
        for link in links:
            if link.param_queues:
                self._drain_params(link)
        now_link = time_us if self._link_clock_us is None else self._link_clock_us()
        if now_link >= self._next_liveness_us:
            self._next_liveness_us = now_link + _LIVENESS_CHECK_US
            self._check_liveness(now_link)
        if time_us >= self._next_mission_poll_us:
            phase = self._mission_phase_us
            self._next_mission_poll_us = ((time_us - phase) // MISSION_POLL_US + 1) * MISSION_POLL_US + phase
            for link, mission in zip(links, self.missions):
                outputs = mission.poll(now_link, time_us)
                if outputs:
                    self.send_outputs(link, outputs)
        for link in links:
            if time_us >= link.scheduler.next_due_us:
                self.send_frames(link, self.telemetry.frames(link.codec, link.scheduler.pop_due(time_us)))

    def next_due_us(self) -> float:
        """When tick() next has something to do [us, simulated]: now (0) while events or
        parameter values wait, else the next stream's due time or the mission protocols' next
        look, whichever comes first. Peers' liveness is judged on whichever tick it runs."""
        if self._events:
            return 0
        due_us = self._next_mission_poll_us
        for link in self.links:
            if link.param_queues:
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

    # ----------------------------------------------------------------- the handlers' interface

    def link_clock_us(self) -> int:
        """Now on the clock peers' liveness is judged by [us]."""
        return self.vehicle.time_us if self._link_clock_us is None else self._link_clock_us()

    def for_us(self, target_system: int, target_component: int | None = None, broadcast: bool = True) -> bool:
        """Whether a message's target is this vehicle (counted when not). broadcast: whether
        target system 0 is (PX4's parameter protocol wants the vehicle's own id)."""
        ok = (target_system == self.vehicle.system_id or broadcast and target_system == 0) and (
            target_component is None or target_component in (MAV_COMP_ID_ALL, MAV_COMP_ID_AUTOPILOT1))
        if not ok:
            self._stats["wrong_target"] += 1
        return ok

    def send(self, link: Link, msg, to: Address | None = None) -> None:
        """Encode on the link; to one address, or to every destination of the link."""
        self.send_frames(link, [link.codec.encode(msg)], to)

    def send_frames(self, link: Link, frames: list[bytes], to: Address | None = None) -> None:
        """In order, as few datagrams as fit them (see datagrams_of); to one address, or to
        every destination of the link."""
        datagrams = datagrams_of(frames)
        self._outgoing.append((link.index, link.destinations() if to is None else [to], datagrams))

    def send_outputs(self, link: Link, outputs: list[Output]) -> None:
        """What a mission protocol produced: messages and STATUSTEXTs, to an address or the link."""
        for out in outputs:
            if out.message is not None:
                self.send(link, out.message, out.to)
            else:
                self.statustext(out.text, int(out.severity), link, out.to)

    def send_all_links(self, msg) -> None:
        for link in self.links:
            self.send(link, msg)

    def statustext(self, text: str, severity: int, link: Link | None = None, to: Address | None = None) -> bool:
        """STATUSTEXT to one address on one link, or everywhere; repeats within a second dropped.
        Whether it was said."""
        messages = self._statustexts.messages(text, severity, self.vehicle.time_us)
        if not messages:
            self._stats["statustext_suppressed"] += 1
        for msg in messages:
            if link is None:
                self.send_all_links(msg)
            else:
                self.send(link, msg, to)
        return bool(messages)

    def execute(self, run: Callable[[], T]) -> tuple[T, list[Event]]:
        """Run a command; also return the vehicle events it raised (its own refusal texts)."""
        before = len(self._events)
        reply = run()
        return reply, self._events[before:]

    def ack(self, link: Link, msg, address: Address, command: int, reply: Reply, new_events: list[Event]) -> None:
        """COMMAND_ACK to the sender; a STATUSTEXT with the reply's text unless the vehicle's
        own event said it, or the reply is quiet (then the log has it)."""
        ack = M.MAVLink_command_ack_message(command, reply.result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.send(link, ack, address)
        if reply.result != 0:
            self._stats["refused_commands"] += 1
        if reply.quiet:
            log.info("vehicle %d: %s (from %s)", self.vehicle.system_id, reply.text, address)
        elif reply.text and not any(e.text == reply.text for e in new_events):
            severity = Severity.INFO if reply.result == 0 else Severity.WARNING
            self.statustext(reply.text, int(severity), link, address)

    # ----------------------------------------------------------------- internals

    def _dispatch(self, link: Link, msg, address: Address) -> None:
        msg_id = msg.get_msgId()
        handler = handlers.HANDLERS.get(msg_id)
        if handler is None:
            self._stats["ignored"] += 1
            if msg_id not in self._ignored_seen:
                self._ignored_seen.add(msg_id)
                log.info("%s link: ignoring %s messages (from system %d)", link.name, msg.get_type(),
                         msg.get_srcSystem())
            return
        try:
            handler(self, link, msg, address)
        except (ValueError, TypeError, OverflowError, IndexError, struct.error) as exc:
            # A field the handlers did not foresee (the generated codec accepts anything
            # its struct format does): refuse it rather than let it stop the loop.
            log.warning("refused %s from %s: %s", msg.get_type(), address, exc)
            self._stats["malformed"] += 1
        self._flush_events()

    def _count_unsigned(self, carried: bool) -> None:
        self._stats["unsigned_refused"] += 1
        if carried:
            self._stats["bad_signature"] += 1

    def _refuse_unsigned(self, link: Link, msg, address: Address, carried: bool) -> None:
        self._count_unsigned(carried)
        msg_id = msg.get_msgId()
        if not carried:
            why = "unsigned {}: signing is on"
        elif link.codec.signed_with_key(msg):        # the key's, but older than the link's clock allows
            why = "{} signed with a stale timestamp (a clock behind the link's by over a minute, or a replay)"
        else:
            why = "bad signature {}: signing is on"
        if msg_id in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_SET_MODE):
            if not self.for_us(msg.target_system, getattr(msg, "target_component", None)):
                return
            command = MAV_CMD_DO_SET_MODE if msg_id == M.MAVLINK_MSG_ID_SET_MODE else msg.command
            self.ack(link, msg, address, command, Reply(DENIED, "Refused " + why.format("command")), [])
        else:
            self.statustext("Refused " + why.format(msg.get_type()), int(Severity.WARNING), link, address)

    def _ignore_unsigned_heartbeat(self, link: Link, msg, address: Address, carried: bool) -> None:
        self._count_unsigned(carried)
        if link.index not in self._unsigned_heartbeats_seen:      # once a link: they come every second
            self._unsigned_heartbeats_seen.add(link.index)
            log.warning("%s link: ignoring %s HEARTBEATs (system %d at %s): signing is on", link.name,
                        "badly signed" if carried else "unsigned", msg.get_srcSystem(), address)

    def _drain_params(self, link: Link) -> None:
        for address, index in link.take_params(self._params_per_tick):
            self.send(link, self.params.value_message(index), address)

    def _on_event(self, event: Event) -> None:
        self._events.append(event)      # sent from the loop, after the call that raised it

    def _flush_events(self) -> None:
        if not self._events:
            return
        events, self._events = self._events, []
        for event in events:
            self.statustext(event.text, int(event.severity))
            if event.kind in (EventKind.FAILSAFE, EventKind.FAULT):
                log.warning("vehicle %d: %s", self.vehicle.system_id, event.text)

    def _check_liveness(self, now_us: int) -> None:
        for link in self.links:
            lost, dropped = link.check_liveness(now_us)
            for peer in lost:
                self._stats["gcs_lost"] += 1
                text = f"GCS lost: no heartbeat from system {peer.system_id} for {GCS_HEARTBEAT_LOSS_US / 1e6:g} s"
                log.warning("%s link: %s (%s)", link.name, text, peer.address)
                self.statustext(text, int(Severity.WARNING))
            for peer in dropped:
                log.info("%s link: peer %s silent, dropped", link.name, peer.address)

    def _frame_errors(self) -> int:
        s = self._stats
        return s["bad_crc"] + s["bad_prefix"] + s["malformed"] + s["truncated"]
