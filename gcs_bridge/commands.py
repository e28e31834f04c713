"""COMMAND_LONG / COMMAND_INT / SET_MODE -> vehicle calls and the COMMAND_ACK result.

A Command carries the seven parameters with NaN for "unset" (the MAVLink rule, and what
MAVSDK sends in unused fields). execute() returns a Reply: the MAV_RESULT, the reason
when refused, and any messages the requester asked for (REQUEST_MESSAGE and friends),
which the handlers send after the ACK.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_sim.api import CommandResult
from gcs_bridge import modes
from gcs_bridge.codec import mavlink
from gcs_bridge.telemetry import StreamScheduler

M = mavlink
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_MAGIC = 21196
#: Commands that only ask something of the link they came on (its streams, a message): cheap,
#: and nothing the vehicle does changes with them.
LINK_COMMANDS = frozenset({MAV_CMD_GET_MESSAGE_INTERVAL, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE,
                           MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

# COMMAND_INT frames for NAV_TAKEOFF's altitude (z)
_FRAMES_AMSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_FRAMES_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

#: REQUEST_MESSAGE p7 (response target): 2 = broadcast on the link, else the requester.
RESPONSE_BROADCAST = 2


@dataclass(frozen=True)
class Command:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None = None           # COMMAND_INT's frame; None for COMMAND_LONG

    def param(self, n: int) -> float:
        """Parameter n (1..7); NaN when unset."""
        return float(self.params[n - 1])

    @staticmethod
    def from_long(msg: M.MAVLink_command_long_message) -> "Command":
        return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                     msg.param5, msg.param6, msg.param7))

    @staticmethod
    def from_int(msg: M.MAVLink_command_int_message) -> "Command":
        return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                     float(msg.x), float(msg.y), msg.z), frame=msg.frame)


@dataclass
class Reply:
    result: int
    text: str = ""                      # for a person (STATUSTEXT): why refused, or a note
    send: list[int] = field(default_factory=list)    # message ids to send once, after the ACK
    broadcast: bool = False             # send them to the whole link, not just the requester
    interval: tuple[int, int] | None = None          # a MESSAGE_INTERVAL (id, us) to send

    @staticmethod
    def of(result: CommandResult) -> "Reply":
        return Reply(result.outcome.value, "" if result.accepted else result.reason)


def _unset(value: float) -> bool:
    return not math.isfinite(value)


class CommandDispatcher:
    """Executes commands against one vehicle; `streamable` and `requestable`: the messages a link
    can stream and send on request."""

    def __init__(self, vehicle, streamable: frozenset[int], requestable: frozenset[int]) -> None:
        self._vehicle = vehicle
        self._streamable = streamable
        self._requestable = requestable
        self._handlers = {
            MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            MAV_CMD_DO_SET_MODE: self._do_set_mode,
            MAV_CMD_NAV_TAKEOFF: self._takeoff,
            MAV_CMD_NAV_LAND: self._land,
            MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            MAV_CMD_GET_MESSAGE_INTERVAL: self._get_interval,
            MAV_CMD_REQUEST_MESSAGE: self._request_message,
            MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._request_capabilities,
        }

    def execute(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        """Run one command; `scheduler` is the stream schedule of the link it came on."""
        handler = self._handlers.get(cmd.command)
        if handler is None:
            return Reply(UNSUPPORTED, f"Command {_command_name(cmd.command)} unsupported")
        return handler(cmd, scheduler)

    def set_mode(self, base_mode: float, main: float, sub: float) -> Reply:
        """DO_SET_MODE's (or SET_MODE's) base mode and PX4 main/sub mode."""
        if _unset(base_mode) or not int(base_mode) & modes.MODE_FLAG_CUSTOM:
            return Reply(DENIED, "Set mode: set base mode flag CUSTOM (1) and a PX4 main/sub mode")
        if _unset(main):
            return Reply(DENIED, "Set mode: main mode not set")
        main_i, sub_i = int(main), 0 if _unset(sub) else int(sub)
        mode = modes.mode_from_px4(main_i, sub_i)
        if mode is None:
            return Reply(DENIED, f"Mode {modes.px4_mode_name(main_i, sub_i)} not available: "
                                 f"this vehicle flies {modes.AVAILABLE}")
        return Reply.of(self._vehicle.set_mode(mode))

    def _arm_disarm(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        arm, force = cmd.param(1), cmd.param(2) == FORCE_MAGIC
        if arm == 1.0:
            return Reply.of(self._vehicle.arm(force=force))
        if arm == 0.0:
            return Reply.of(self._vehicle.disarm(force=force))
        return Reply(DENIED, f"Arm/disarm: param1 must be 1 (arm) or 0 (disarm), not {arm:g}")

    def _do_set_mode(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        return self.set_mode(cmd.param(1), cmd.param(2), cmd.param(3))

    def _takeoff(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """PX4's NAV_TAKEOFF: p7 is an AMSL altitude (COMMAND_INT: z in the given frame);
        unset -> MIS_TAKEOFF_ALT; below home + MIS_TAKEOFF_ALT -> raised to it, as PX4 does."""
        params = self._vehicle.params
        z = cmd.param(7)
        if _unset(z):
            return Reply.of(self._vehicle.takeoff(None))
        if cmd.frame is None or cmd.frame in _FRAMES_AMSL:
            relative = z - params["SIM_HOME_ALT"]
        elif cmd.frame in _FRAMES_RELATIVE:
            relative = z
        else:
            return Reply(DENIED, f"Takeoff: frame {cmd.frame} unsupported (use a global frame)")
        minimum = params["MIS_TAKEOFF_ALT"]
        if relative < minimum:
            reply = Reply.of(self._vehicle.takeoff(minimum))
            if reply.result == ACCEPTED:
                reply.text = f"Using minimum takeoff altitude: {minimum:.2f} m"
            return reply
        return Reply.of(self._vehicle.takeoff(relative))

    def _land(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        return Reply.of(self._vehicle.land())

    def _message_id(self, value: float, allowed: frozenset[int]) -> tuple[int | None, str]:
        if _unset(value) or value < 0 or value != int(value):
            return None, f"message id {value:g} invalid"
        msg_id = int(value)
        if msg_id not in allowed:
            return None, f"message {_message_name(msg_id)} not available"
        return msg_id, ""

    def _set_interval(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        msg_id, reason = self._message_id(cmd.param(1), self._streamable)
        if msg_id is None:
            return Reply(DENIED, f"Set interval: {reason}")
        interval = cmd.param(2)
        if _unset(interval) or interval < -1:
            return Reply(DENIED, f"Set interval: interval {interval:g} us invalid (-1 stop, 0 default)")
        scheduler.set_interval(msg_id, int(interval), self._vehicle.time_us)
        return Reply(ACCEPTED)

    def _get_interval(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        msg_id, reason = self._message_id(cmd.param(1), self._streamable)
        if msg_id is None:
            value = cmd.param(1)
            # MESSAGE_INTERVAL with interval 0 means "not available", and says so to any client.
            known = math.isfinite(value) and 0 <= value <= 0xFFFF
            return Reply(ACCEPTED, interval=(int(value) if known else 0, 0))
        return Reply(ACCEPTED, interval=(msg_id, scheduler.interval(msg_id)))

    def _request_message(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        msg_id, reason = self._message_id(cmd.param(1), self._requestable)
        if msg_id is None:
            return Reply(UNSUPPORTED, f"Request message: {reason}")
        return Reply(ACCEPTED, send=[msg_id], broadcast=cmd.param(7) == RESPONSE_BROADCAST)

    def _request_capabilities(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        if cmd.param(1) != 1.0:
            return Reply(DENIED, "Request capabilities: param1 must be 1")
        return Reply(ACCEPTED, send=[M.MAVLINK_MSG_ID_AUTOPILOT_VERSION])


def _command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else str(command)


def _message_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)
