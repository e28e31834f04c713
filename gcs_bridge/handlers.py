"""What the vehicle does with each MAVLink message it accepts: HANDLERS, by message id.

Each handler gets the core (its interface for the handlers: for_us, send, statustext, ack,
execute, count), the link and the sender's address. Messages for another system are ignored
(counted by for_us, or by the mission protocol); refusals are answered with a COMMAND_ACK, a
MISSION_ACK and/or a STATUSTEXT saying why. Messages without a handler (FILE_TRANSFER_PROTOCOL
among them: no files, as on a PX4 built without FTP) are ignored and counted by the core.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Callable

from firmware_sim.api import Severity
from firmware_sim.params import ParameterError
from gcs_bridge import setpoints
from gcs_bridge.codec import Timesync, mavlink, thrust_body_of, timesync_target_of
from gcs_bridge.commands import ANY_COMPONENT_COMMANDS, MAV_CMD_DO_SET_MODE, Command
from gcs_bridge.links import Address, Link
from gcs_bridge.mission_protocol import MissionProtocol, Sender
from gcs_bridge.modes import split_custom_mode

if TYPE_CHECKING:
    from gcs_bridge.core import BridgeCore

log = logging.getLogger(__name__)
M = mavlink
MAV_TYPE_GCS = 6


def on_heartbeat(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """A ground station's heartbeat keeps it alive (links.GCS_HEARTBEAT_LOSS_US)."""
    if msg.type != MAV_TYPE_GCS:
        return
    peer = link.peers[address]
    peer.heartbeat_us = core.link_clock_us()
    if peer.lost:
        peer.lost = False
        log.warning("%s link: ground station %s (system %d) is back", link.name, address, peer.system_id)


def on_command_long(core: BridgeCore, link: Link, msg, address: Address) -> None:
    _command(core, link, msg, address, Command.from_long(msg))


def on_command_int(core: BridgeCore, link: Link, msg, address: Address) -> None:
    _command(core, link, msg, address, Command.from_int(msg))


def _command(core: BridgeCore, link: Link, msg, address: Address, cmd: Command) -> None:
    """Run it; send what it asked for, then the acknowledgement, as PX4 does."""
    component = None if cmd.command in ANY_COMPONENT_COMMANDS else msg.target_component
    if not core.for_us(msg.target_system, component):
        return
    core.count("commands")
    reply, events = core.execute(lambda: core.dispatcher.execute(cmd, link.scheduler))
    if reply.interval is not None:
        core.send(link, M.MAVLink_message_interval_message(*reply.interval), address)
    if reply.send:
        core.send_frames(link, core.telemetry.frames(link.codec, reply.send), None if reply.broadcast else address)
    core.ack(link, msg, address, cmd.command, reply, events)


def on_set_mode(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """PX4 turns SET_MODE into DO_SET_MODE and acknowledges it as such."""
    if not core.for_us(msg.target_system):
        return
    core.count("commands")
    main, sub = split_custom_mode(msg.custom_mode)
    reply, events = core.execute(lambda: core.dispatcher.set_mode(msg.base_mode, main, sub))
    core.ack(link, msg, address, MAV_CMD_DO_SET_MODE, reply, events)


def _refuse_setpoint(core: BridgeCore, link: Link, address: Address, text: str) -> None:
    core.count("refused_setpoints")
    core.statustext(text, int(Severity.WARNING), link, address)


def on_position_target(core: BridgeCore, link: Link, msg, address: Address) -> None:
    if not core.for_us(msg.target_system, msg.target_component):
        return
    core.count("setpoints")
    try:
        sp = setpoints.position_setpoint(msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                                         (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
    except setpoints.SetpointError as exc:
        _refuse_setpoint(core, link, address, f"Position target refused: {exc}")
        return
    if not core.vehicle.set_position_setpoint(sp).accepted:
        core.count("refused_setpoints")         # the vehicle's event says why


def on_attitude_target(core: BridgeCore, link: Link, msg, address: Address) -> None:
    if not core.for_us(msg.target_system, msg.target_component):
        return
    core.count("setpoints")
    try:
        sp = setpoints.attitude_setpoint(msg.type_mask, tuple(msg.q),
                                         (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
                                         thrust_body_of(msg))
    except setpoints.SetpointError as exc:
        _refuse_setpoint(core, link, address, f"Attitude target refused: {exc}")
        return
    if not core.vehicle.set_attitude_setpoint(sp).accepted:
        core.count("refused_setpoints")


def on_param_request_list(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """The whole table, paced by the core (PARAM_VALUES_PER_S); a repeated request restarts it."""
    if core.for_us(msg.target_system, msg.target_component):
        link.forget_params_for(address)
        link.param_queue.extend((address, i) for i in range(core.params.count))


def on_param_request_read(core: BridgeCore, link: Link, msg, address: Address) -> None:
    if not core.for_us(msg.target_system, msg.target_component):
        return
    try:
        index = core.params.lookup(msg.param_id, msg.param_index)
    except ParameterError as exc:
        core.count("refused_params")
        core.statustext(f"Param read refused: {exc}", int(Severity.WARNING), link, address)
        return
    core.send(link, core.params.value_message(index), address)


def on_param_set(core: BridgeCore, link: Link, msg, address: Address) -> None:
    if not core.for_us(msg.target_system, msg.target_component):
        return
    try:
        index = core.params.set(msg.param_id, msg.param_value, msg.param_type)
    except ParameterError as exc:
        core.count("refused_params")
        core.statustext(f"Param set refused: {exc}", int(Severity.WARNING), link, address)
        index = core.params.index_of(msg.param_id)
        if index is not None:
            # The current value tells the client its write did not take.
            core.send(link, core.params.value_message(index), address)
        return
    # A change is news for every ground station, as on PX4 (the vehicle says if it waits for a restart).
    core.send_all_links(core.params.value_message(index))


def on_timesync(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """A request (tc1 = 0) is answered with our time; an answer to our own request needs
    nothing: our clock is the reference."""
    if msg.tc1 != 0:
        return
    target = timesync_target_of(msg)
    if target != (0, 0) and not core.for_us(*target):
        return
    now_ns = core.vehicle.time_us * 1000
    core.send(link, Timesync(now_ns, msg.ts1, msg.get_srcSystem(), msg.get_srcComponent()), address)


def on_ping(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """A request has no target; the answer echoes time and sequence back to the sender."""
    if (msg.target_system, msg.target_component) == (0, 0):
        core.send(link, M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()),
                  address)


def on_mission(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """The mission microservice: the link's MissionProtocol answers (gcs_bridge.mission_protocol)."""
    sender = Sender(msg.get_srcSystem(), msg.get_srcComponent(), address)
    core.send_outputs(link, core.missions[link.index].handle(msg, sender, core.link_clock_us()))


Handler = Callable[["BridgeCore", Link, object, Address], None]
HANDLERS: dict[int, Handler] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: on_heartbeat,
    M.MAVLINK_MSG_ID_COMMAND_LONG: on_command_long,
    M.MAVLINK_MSG_ID_COMMAND_INT: on_command_int,
    M.MAVLINK_MSG_ID_SET_MODE: on_set_mode,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: on_position_target,
    M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: on_attitude_target,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: on_param_request_list,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: on_param_request_read,
    M.MAVLINK_MSG_ID_PARAM_SET: on_param_set,
    M.MAVLINK_MSG_ID_TIMESYNC: on_timesync,
    M.MAVLINK_MSG_ID_PING: on_ping,
    **dict.fromkeys(MissionProtocol.MESSAGE_IDS, on_mission),
}
