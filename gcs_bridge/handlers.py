"""What the vehicle does with each MAVLink message it accepts: HANDLERS, by message id.

Each handler gets the core (its interface for the handlers: for_us, send, statustext, ack,
execute, count), the link and the sender's address. Messages for another system are ignored
(counted by for_us, or by the mission protocol); refusals are answered with a COMMAND_ACK, a
MISSION_ACK and/or a STATUSTEXT saying why. Messages without a handler are ignored and
counted by the core (FILE_TRANSFER_PROTOCOL too when the bridge serves no files, as on a PX4
built without FTP).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Callable

from firmware_sim.api import ManualControl, Severity
from firmware_sim.params import ParameterError
from gcs_bridge import setpoints
from gcs_bridge.codec import Timesync, mavlink, received_payload_bytes, thrust_body_of, timesync_target_of
from gcs_bridge.commands import ANY_COMPONENT_COMMANDS, MAV_CMD_DO_SET_MODE, Command
from gcs_bridge.links import Address, Link
from gcs_bridge.mission_protocol import MissionProtocol, Sender
from gcs_bridge.modes import split_custom_mode

if TYPE_CHECKING:
    from gcs_bridge.core import BridgeCore

log = logging.getLogger(__name__)
M = mavlink
MAV_TYPE_GCS = 6
#: MANUAL_CONTROL's stick range, and the throttle's (PX4: 0..1000, 500 the centre).
STICK_FULL = 1000
THROTTLE_CENTRE = 500
#: RC_CHANNELS_OVERRIDE pulses as PX4's default RC calibration reads them (RCn_MIN, _TRIM, _MAX) [us].
RC_TRIM_US, RC_SPAN_US = 1500, 500
#: A channel value meaning "release" (0) or "ignore" (UINT16_MAX): flown as the centre.
_RC_UNSET = (0, 0xFFFF)


def on_heartbeat(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """A ground station's heartbeat keeps it alive (links.GCS_HEARTBEAT_LOSS_US) and tells the vehicle
    a GCS is there (PX4's data link check, NAV_DLL_ACT)."""
    if msg.type != MAV_TYPE_GCS:
        return
    core.vehicle.gcs_heartbeat()
    peer = link.peers[address]
    if link.heard_gcs(peer, core.link_clock_us()):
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


def on_position_target_global(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """SET_POSITION_TARGET_GLOBAL_INT: as the local one, its position projected around the local origin."""
    if not core.for_us(msg.target_system, msg.target_component):
        return
    core.count("setpoints")
    params, vehicle = core.vehicle.params, core.vehicle
    try:
        sp = setpoints.global_position_setpoint(
            msg.coordinate_frame, msg.type_mask, (msg.lat_int, msg.lon_int, msg.alt), (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
            (params["SIM_HOME_LAT"], params["SIM_HOME_LON"], params["SIM_HOME_ALT"]), vehicle.navigator.home_W_m)
    except setpoints.SetpointError as exc:
        _refuse_setpoint(core, link, address, f"SET_POSITION_TARGET_GLOBAL_INT refused: {exc}")
        return
    if not vehicle.set_position_setpoint(sp).accepted:
        core.count("refused_setpoints")


def on_manual_control(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """PX4's reading: each axis in range or left centred; x pitch, y roll, r yaw in -1000..1000, z the
    throttle in 0..1000 (500: the centre, hold the altitude)."""
    if not core.for_us(msg.target):
        return
    core.count("setpoints")

    def axis(value: int) -> float:
        return value / STICK_FULL if -STICK_FULL <= value <= STICK_FULL else 0.0
    throttle = msg.z / THROTTLE_CENTRE - 1.0 if 0 <= msg.z <= STICK_FULL else 0.0
    sticks = ManualControl(pitch=axis(msg.x), roll=axis(msg.y), yaw=axis(msg.r), throttle=throttle)
    if not core.vehicle.manual_control(sticks, "mavlink").accepted:
        core.count("refused_setpoints")


def on_rc_channels_override(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """An RC input, as PX4 takes it (COM_RC_IN_MODE must allow RC): the channels RC_MAP_ROLL, _PITCH,
    _YAW and _THROTTLE, each 1000..2000 us to -1..1 about 1500 (released or ignored channels: 1500)."""
    if not core.for_us(msg.target_system, msg.target_component):
        return
    core.count("setpoints")
    params = core.vehicle.params
    channels = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
    values = {}
    for name in ("ROLL", "PITCH", "YAW", "THROTTLE"):
        channel = int(params[f"RC_MAP_{name}"])
        if channel == 0:
            _refuse_setpoint(core, link, address, f"RC_CHANNELS_OVERRIDE refused: RC_MAP_{name} is 0 (unassigned)")
            return
        pulse = channels[channel - 1]
        pulse = RC_TRIM_US if pulse in _RC_UNSET else pulse
        values[name] = min(max((pulse - RC_TRIM_US) / RC_SPAN_US, -1.0), 1.0)
    sticks = ManualControl(pitch=values["PITCH"], roll=values["ROLL"], yaw=values["YAW"], throttle=values["THROTTLE"])
    if not core.vehicle.manual_control(sticks, "rc").accepted:
        core.count("refused_setpoints")


def on_param_request_list(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """The whole table, paced by the core (PARAM_VALUES_PER_S); a repeated request restarts it.
    The parameter messages must name this system, as on PX4 (mavlink_parameters.cpp): MAVProxy
    asks again with the vehicle's id once it has its heartbeat."""
    if core.for_us(msg.target_system, msg.target_component, broadcast=False):
        link.queue_params(address, core.params.count)


def on_param_request_read(core: BridgeCore, link: Link, msg, address: Address) -> None:
    if not core.for_us(msg.target_system, msg.target_component, broadcast=False):
        return
    try:
        index = core.params.lookup(msg.param_id, msg.param_index)
    except ParameterError as exc:
        core.count("refused_params")
        core.statustext(f"Param read refused: {exc}", int(Severity.WARNING), link, address)
        return
    core.send(link, core.params.value_message(index), address)


def on_param_set(core: BridgeCore, link: Link, msg, address: Address) -> None:
    if not core.for_us(msg.target_system, msg.target_component, broadcast=False):
        return
    try:
        # param_value is the payload's first field: its bytes, as a float would quiet a signalling NaN's
        index = core.params.set(msg.param_id, received_payload_bytes(msg, 0, 4), msg.param_type)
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


def on_file_transfer_protocol(core: BridgeCore, link: Link, msg, address: Address) -> None:
    """MAVLink FTP, addressed to this system (or 0) and its autopilot (or 0), as PX4 takes it;
    the replies to the sender."""
    if core.ftp is None:
        core.count("ignored")
        return
    if not core.for_us(msg.target_system, msg.target_component):
        return
    for payload in core.ftp[link.index].handle(bytes(msg.payload), core.link_clock_us()):
        core.send(link, M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                 list(payload)), address)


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
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: on_position_target_global,
    M.MAVLINK_MSG_ID_MANUAL_CONTROL: on_manual_control,
    M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE: on_rc_channels_override,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: on_param_request_list,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: on_param_request_read,
    M.MAVLINK_MSG_ID_PARAM_SET: on_param_set,
    M.MAVLINK_MSG_ID_TIMESYNC: on_timesync,
    M.MAVLINK_MSG_ID_PING: on_ping,
    M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: on_file_transfer_protocol,
    **dict.fromkeys(MissionProtocol.MESSAGE_IDS, on_mission),
}
