"""Plan items between MAVLink (MISSION_ITEM_INT, MISSION_ITEM) and the firmware (firmware_sim.mission).

What PX4's parse_mavlink_mission_item and format_mavlink_mission_item do (mavlink_mission.cpp),
for the commands this vehicle flies; MAVLink's frames, units and NED are handled here.

Accepted, by frame (any other command: MAV_MISSION_UNSUPPORTED; any other frame:
MAV_MISSION_UNSUPPORTED_FRAME, as PX4 answers):
- GLOBAL (0), GLOBAL_RELATIVE_ALT (3), and in MISSION_ITEM_INT also GLOBAL_INT (5),
  GLOBAL_RELATIVE_ALT_INT (6): NAV_WAYPOINT (p1 hold [s], p2 acceptance radius [m], p4 yaw [deg]),
  NAV_LOITER_TIME (p1 time [s], p2 heading required, p3 radius [m], p4 yaw [deg], as PX4 reads it
  for multicopters), NAV_LAND (p4 yaw), NAV_TAKEOFF (p4 yaw), the fence items (polygon vertices:
  p1 vertex count; circles: p1 radius [m]; return point) and rally points.
- LOCAL_NED (1), an extension (PX4 refuses it): the same position items but fence and rally
  points, x north, y east, z down [m] from the local origin (MISSION_ITEM_INT: x, y in m x 1e4,
  as the MAVLink spec scales local positions).
- MISSION (2): NAV_RETURN_TO_LAUNCH, NAV_DELAY (p1 [s]), DO_JUMP (p1 target item, p2 repeat
  count), DO_CHANGE_SPEED (p1 speed type, p2 speed [m/s], p3 throttle [%]), DO_MOUNT_CONTROL as
  the body's tilt (p1 pitch, p2 roll [deg]; p3 yaw must be 0: the heading is the waypoints').

On download an item comes back as PX4 formats it: global positions in GLOBAL(_RELATIVE_ALT)_INT
(MISSION_ITEM: without _INT), only the parameters the vehicle keeps (NAV_WAYPOINT's p3 is 0), and
for frame-MISSION items params 5-7 zero; the values kept, as uploaded (PX4 also wraps yaws into
[0, 360) deg).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.mission import (AltitudeReference, BodyTilt, ChangeSpeed, Delay, FenceCircle, FenceReturnPoint,
                                  FenceVertex, GlobalPosition, Jump, Land, LocalPosition, LoiterTime, PlanError,
                                  PlanItem, PlanKind, PlanResult, Position, RallyPoint, ReturnToLaunch, SpeedType,
                                  Takeoff, Waypoint)
from gcs_bridge import frames
from gcs_bridge.codec import mavlink

M = mavlink
_ALTITUDE_OF_FRAME = {M.MAV_FRAME_GLOBAL: AltitudeReference.AMSL,
                      M.MAV_FRAME_GLOBAL_RELATIVE_ALT: AltitudeReference.HOME}
_ALTITUDE_OF_FRAME_INT = {**_ALTITUDE_OF_FRAME, M.MAV_FRAME_GLOBAL_INT: AltitudeReference.AMSL,
                          M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: AltitudeReference.HOME}
_FRAME_OF_ALTITUDE = {(AltitudeReference.AMSL, False): M.MAV_FRAME_GLOBAL,
                      (AltitudeReference.HOME, False): M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                      (AltitudeReference.AMSL, True): M.MAV_FRAME_GLOBAL_INT,
                      (AltitudeReference.HOME, True): M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
#: MISSION_ITEM_INT carries global x, y in deg x 1e7 and local x, y in m x 1e4.
DEG_E7 = 1e7
LOCAL_M_E4 = 1e4
MAV_MOUNT_MODE_MAVLINK_TARGETING = 2
#: NAV_DELAY's time-of-day fields (hour, minute, second) when unused.
UNUSED_TIME_OF_DAY = -1.0

_POSITION_COMMANDS = frozenset({M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND,
                                M.MAV_CMD_NAV_TAKEOFF})
_GLOBAL_ONLY_COMMANDS = frozenset({
    M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
    M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_CMD_NAV_FENCE_RETURN_POINT,
    M.MAV_CMD_NAV_RALLY_POINT})
_MISSION_FRAME_COMMANDS = frozenset({M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_DELAY, M.MAV_CMD_DO_JUMP,
                                     M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_MOUNT_CONTROL})


def is_item_int(msg) -> bool:
    """Whether a MISSION_ITEM(_INT) or MISSION_REQUEST(_INT) is the INT one."""
    return msg.get_msgId() in (M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT)


# ----------------------------------------------------------------------------- MAVLink -> firmware

def item_from_mavlink(msg) -> PlanItem:
    """A received MISSION_ITEM_INT or MISSION_ITEM -> the plan item; PlanError with PX4's result
    code if the vehicle has no such item. (Whether it fits its plan: firmware_sim.mission.check_item.)"""
    as_int = is_item_int(msg)
    frame, command = int(msg.frame), int(msg.command)
    p = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    altitude = (_ALTITUDE_OF_FRAME_INT if as_int else _ALTITUDE_OF_FRAME).get(frame)
    if altitude is not None or frame == M.MAV_FRAME_LOCAL_NED:
        if command in _MISSION_FRAME_COMMANDS:
            raise PlanError(PlanResult.UNSUPPORTED, f"{_command_name(command)} takes frame MISSION (2), not {frame}")
        if command not in _POSITION_COMMANDS | _GLOBAL_ONLY_COMMANDS:
            raise PlanError(PlanResult.UNSUPPORTED,
                            f"{_command_name(command)} is not a mission item this vehicle flies")
        if altitude is None:
            if command in _GLOBAL_ONLY_COMMANDS:
                raise PlanError(PlanResult.UNSUPPORTED_FRAME, "fence and rally points need a global frame")
            ned_m = (msg.x / LOCAL_M_E4, msg.y / LOCAL_M_E4) if as_int else (msg.x, msg.y)
            p_W = frames.world_from_ned(np.array([ned_m[0], ned_m[1], msg.z], dtype=np.float64))
            position: Position = LocalPosition((float(p_W[0]), float(p_W[1]), float(p_W[2])))
        else:
            lat, lon = (msg.x / DEG_E7, msg.y / DEG_E7) if as_int else (float(msg.x), float(msg.y))
            position = GlobalPosition(lat, lon, float(msg.z), altitude)
        return _positioned(command, position, p, bool(msg.autocontinue))
    if frame == M.MAV_FRAME_MISSION:
        if command not in _MISSION_FRAME_COMMANDS:
            raise PlanError(PlanResult.UNSUPPORTED,
                            f"{_command_name(command)} in frame MISSION is not a mission item this vehicle flies")
        return _without_position(command, p, bool(msg.autocontinue))
    raise PlanError(PlanResult.UNSUPPORTED_FRAME,
                    f"frame {_frame_name(frame)} unsupported (GLOBAL*, LOCAL_NED, MISSION; *_INT in MISSION_ITEM_INT)")


def _positioned(command: int, position: Position, p: tuple[float, ...], auto: bool) -> PlanItem:
    if command == M.MAV_CMD_NAV_WAYPOINT:
        return Waypoint(position=position, hold_s=p[0], acceptance_radius_m=p[1], yaw_rad=_yaw_rad(p[3]),
                        autocontinue=auto)
    if command == M.MAV_CMD_NAV_LOITER_TIME:
        return LoiterTime(position=position, time_s=p[0], heading_required=p[1] > 0.0, radius_m=p[2],
                          yaw_rad=_yaw_rad(p[3]), autocontinue=auto)
    if command == M.MAV_CMD_NAV_LAND:
        return Land(position=position, yaw_rad=_yaw_rad(p[3]), autocontinue=auto)
    if command == M.MAV_CMD_NAV_TAKEOFF:
        return Takeoff(position=position, yaw_rad=_yaw_rad(p[3]), autocontinue=auto)
    assert isinstance(position, GlobalPosition)
    if command in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
        # PX4 rounds the vertex count: (uint16_t)(p1 + 0.5).
        count = int(p[0] + 0.5) if math.isfinite(p[0]) and p[0] >= 0.0 else -1
        return FenceVertex(position=position, inclusion=command == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                           vertex_count=count, autocontinue=auto)
    if command in (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
        return FenceCircle(position=position, inclusion=command == M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                           radius_m=p[0], autocontinue=auto)
    if command == M.MAV_CMD_NAV_FENCE_RETURN_POINT:
        return FenceReturnPoint(position=position, autocontinue=auto)
    return RallyPoint(position=position, autocontinue=auto)


def _without_position(command: int, p: tuple[float, ...], auto: bool) -> PlanItem:
    if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return ReturnToLaunch(autocontinue=auto)
    if command == M.MAV_CMD_NAV_DELAY:
        return Delay(delay_s=p[0], autocontinue=auto)       # p2-p4: a time of day, ignored as by PX4
    if command == M.MAV_CMD_DO_JUMP:
        return Jump(target_seq=_whole(p[0], PlanResult.INVALID_PARAM1, "DO_JUMP target"),
                    repeat_count=_whole(p[1], PlanResult.INVALID_PARAM2, "DO_JUMP repeat count"), autocontinue=auto)
    if command == M.MAV_CMD_DO_CHANGE_SPEED:
        try:
            speed_type = SpeedType(_whole(p[0], PlanResult.INVALID_PARAM1, "DO_CHANGE_SPEED speed type"))
        except ValueError:
            raise PlanError(PlanResult.INVALID_PARAM1, f"DO_CHANGE_SPEED speed type {p[0]:g} (0-3)") from None
        return ChangeSpeed(speed_type=speed_type, speed_mps=p[1], throttle_pct=p[2], autocontinue=auto)
    if not (p[2] == 0.0 or math.isnan(p[2])):
        raise PlanError(PlanResult.INVALID_PARAM3,
                        f"DO_MOUNT_CONTROL tilts the body: yaw (p3) {p[2]:g} must be 0, the heading is the waypoint's")
    roll_rad, pitch_rad = frames.tilt_w_from_tilt_ned(math.radians(p[1]), math.radians(p[0]))
    return BodyTilt(roll_rad=roll_rad, pitch_rad=pitch_rad, autocontinue=auto)


def _yaw_rad(yaw_ned_deg: float) -> float | None:
    return None if math.isnan(yaw_ned_deg) else frames.yaw_w_from_yaw_ned(math.radians(yaw_ned_deg))


def _whole(value: float, result: PlanResult, what: str) -> int:
    if not math.isfinite(value):
        raise PlanError(result, f"{what} {value:g}")
    return int(value)          # truncated, as PX4 casts to an integer


# ----------------------------------------------------------------------------- firmware -> MAVLink

def mavlink_item(item: PlanItem, seq: int, kind: PlanKind, as_int: bool, current: bool, target_system: int,
                 target_component: int):
    """A stored item -> the MISSION_ITEM_INT (as_int) or MISSION_ITEM that gives it back."""
    command, params, z = _command_and_params(item)
    position = getattr(item, "position", None)
    x: float = 0          # an int for MISSION_ITEM_INT's int32 fields
    y: float = 0
    if isinstance(position, GlobalPosition):
        frame = _FRAME_OF_ALTITUDE[(position.altitude, as_int)]
        x, y, z = position.lat_deg, position.lon_deg, position.alt_m
        if as_int:
            x, y = round(x * DEG_E7), round(y * DEG_E7)
    elif isinstance(position, LocalPosition):
        frame = M.MAV_FRAME_LOCAL_NED
        north, east, down = frames.ned_from_world(np.array(position.p_W_m, dtype=np.float64))
        x, y, z = float(north), float(east), float(down)
        if as_int:
            x, y = round(x * LOCAL_M_E4), round(y * LOCAL_M_E4)
    else:
        frame = M.MAV_FRAME_MISSION
    cls = M.MAVLink_mission_item_int_message if as_int else M.MAVLink_mission_item_message
    return cls(target_system, target_component, seq, frame, command, int(current), int(item.autocontinue), *params,
               x, y, z, int(kind))


def _command_and_params(item: PlanItem) -> tuple[int, tuple[float, float, float, float], float]:
    """(command, params 1-4, param 7 of a frame-MISSION item)."""
    if isinstance(item, Waypoint):
        return M.MAV_CMD_NAV_WAYPOINT, (item.hold_s, item.acceptance_radius_m, 0.0, _yaw_deg(item.yaw_rad)), 0.0
    if isinstance(item, LoiterTime):
        return M.MAV_CMD_NAV_LOITER_TIME, (item.time_s, float(item.heading_required), item.radius_m,
                                           _yaw_deg(item.yaw_rad)), 0.0
    if isinstance(item, Land):
        return M.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, _yaw_deg(item.yaw_rad)), 0.0
    if isinstance(item, Takeoff):
        return M.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, _yaw_deg(item.yaw_rad)), 0.0
    if isinstance(item, FenceVertex):
        command = (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION if item.inclusion
                   else M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
        return command, (float(item.vertex_count), 0.0, 0.0, 0.0), 0.0
    if isinstance(item, FenceCircle):
        command = M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if item.inclusion else M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
        return command, (item.radius_m, 0.0, 0.0, 0.0), 0.0
    if isinstance(item, FenceReturnPoint):
        return M.MAV_CMD_NAV_FENCE_RETURN_POINT, (0.0, 0.0, 0.0, 0.0), 0.0
    if isinstance(item, RallyPoint):
        return M.MAV_CMD_NAV_RALLY_POINT, (0.0, 0.0, 0.0, 0.0), 0.0
    if isinstance(item, ReturnToLaunch):
        return M.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0.0, 0.0, 0.0, 0.0), 0.0
    if isinstance(item, Delay):
        return M.MAV_CMD_NAV_DELAY, (item.delay_s, UNUSED_TIME_OF_DAY, UNUSED_TIME_OF_DAY, UNUSED_TIME_OF_DAY), 0.0
    if isinstance(item, Jump):
        return M.MAV_CMD_DO_JUMP, (float(item.target_seq), float(item.repeat_count), 0.0, 0.0), 0.0
    if isinstance(item, ChangeSpeed):
        return M.MAV_CMD_DO_CHANGE_SPEED, (float(item.speed_type), item.speed_mps, item.throttle_pct, 0.0), 0.0
    assert isinstance(item, BodyTilt)
    roll_rad, pitch_rad = frames.tilt_ned_from_tilt_w(item.roll_rad, item.pitch_rad)
    return (M.MAV_CMD_DO_MOUNT_CONTROL, (math.degrees(pitch_rad), math.degrees(roll_rad), 0.0, 0.0),
            float(MAV_MOUNT_MODE_MAVLINK_TARGETING))


def _yaw_deg(yaw_W_rad: float | None) -> float:
    return math.nan if yaw_W_rad is None else math.degrees(frames.yaw_ned_from_yaw_w(yaw_W_rad))


def _command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"command {command}"


def _frame_name(frame: int) -> str:
    entry = M.enums["MAV_FRAME"].get(frame)
    return f"{entry.name.removeprefix('MAV_FRAME_')} ({frame})" if entry is not None else str(frame)
