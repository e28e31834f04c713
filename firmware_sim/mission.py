"""The vehicle's plans: the mission, the geofence and the rally points, and the mission's progress.

Plans owns what a ground station uploads (gcs_bridge.mission_protocol writes it, item by item
checked, then the whole plan at once) and what the navigator reads and reports: the current
item, the last item reached, whether the mission is finished. Items are typed values in the
firmware's terms; MAVLink's numbers and NED live in gcs_bridge.mission_items.

- Positions are kept as the client sent them: GlobalPosition (latitude, longitude [deg],
  altitude [m] above mean sea level or above home), or LocalPosition (p_W_m: the local world
  frame, x north, y west, z up, from the origin). Fence and rally points are global only.
- Angles are radians in the internal frames: yaw about world z (up, 0 = north, positive towards
  west), as in firmware_sim.api. None: not given (the navigator's default applies).
- Values the client may leave "default" are kept as sent (a hold of -1 s, an acceptance radius
  of 0 m), so that a download gives back the upload; the properties say what they mean.

Attitude on a waypoint (this vehicle is fully actuated). PX4 stores no attitude with a waypoint
(NAV_WAYPOINT p3 is dropped), so a BodyTilt item (MAVLink DO_MOUNT_CONTROL, frame MISSION: p1
pitch, p2 roll [deg], the mount's own angles) sets the roll and pitch the body holds, relative to
its heading, on every position item after it, until the next BodyTilt (0, 0: level again). The
heading stays each waypoint's yaw. A PX4 vehicle would point a gimbal with it; here the body is
the gimbal.

Each plan has an id that changes with its content (0: empty), which MAVLink shows as the
opaque_id of MISSION_ACK/MISSION_COUNT and the ids of MISSION_CURRENT. A plan whose id equals
the stored one leaves everything as it is, progress included (PX4 activates an upload only when
its CRC differs).
"""

from __future__ import annotations

import enum
import math
import zlib
from dataclasses import dataclass
from typing import Mapping, Sequence, Union

import numpy as np

from controller.rotations import rot_x, rot_y


class PlanKind(enum.IntEnum):
    """The three plans (numbers as MAV_MISSION_TYPE, so the bridge maps them one to one)."""

    MISSION = 0
    FENCE = 1
    RALLY = 2


#: Items each plan holds at most: PX4 SITL's dataman (CONFIG_NUM_MISSION_ITMES_SUPPORTED, fence, safe points).
PX4_SITL_CAPACITY: Mapping[PlanKind, int] = {PlanKind.MISSION: 10000, PlanKind.FENCE: 64, PlanKind.RALLY: 32}


class PlanResult(enum.IntEnum):
    """Why a plan or an item was refused (numbers as MAV_MISSION_RESULT, mapped one to one)."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


class PlanError(Exception):
    """An item or a plan the vehicle will not take: the result code and, for a person, why."""

    def __init__(self, result: PlanResult, reason: str) -> None:
        super().__init__(reason)
        self.result = result
        self.reason = reason


class AltitudeReference(enum.Enum):
    AMSL = "amsl"            # above mean sea level
    HOME = "home"            # above the home position


@dataclass(frozen=True)
class GlobalPosition:
    lat_deg: float
    lon_deg: float
    alt_m: float
    altitude: AltitudeReference


@dataclass(frozen=True)
class LocalPosition:
    p_W_m: tuple[float, float, float]      # from the local origin; W: x north, y west, z up


Position = Union[GlobalPosition, LocalPosition]


class SpeedType(enum.IntEnum):
    """DO_CHANGE_SPEED's speed type (numbers as SPEED_TYPE)."""

    AIRSPEED = 0
    GROUND = 1
    CLIMB = 2
    DESCENT = 3


# ----------------------------------------------------------------------------- mission items

@dataclass(frozen=True, kw_only=True)
class Item:
    autocontinue: bool = True        # False: the mission stops at this item


@dataclass(frozen=True, kw_only=True)
class Waypoint(Item):
    position: Position
    hold_s: float = 0.0                  # wait this long once there (negative or NaN: 0)
    acceptance_radius_m: float = 0.0     # horizontal; <= 0 or NaN: NAV_ACC_RAD
    yaw_rad: float | None = None         # heading there; None: PX4's MPC_YAW_MODE (face the waypoint)

    @property
    def hold_time_s(self) -> float:
        return self.hold_s if self.hold_s > 0.0 else 0.0

    def acceptance_radius_or(self, default_m: float) -> float:
        """The acceptance radius [m], `default_m` (NAV_ACC_RAD) where the item leaves it to the vehicle."""
        return self.acceptance_radius_m if self.acceptance_radius_m > 0.0 else default_m


@dataclass(frozen=True, kw_only=True)
class Takeoff(Item):
    position: Position                   # PX4 multicopters climb at the current position to its altitude
    yaw_rad: float | None = None


@dataclass(frozen=True, kw_only=True)
class Land(Item):
    position: Position
    yaw_rad: float | None = None         # stored; PX4 ignores a landing's yaw in flight


@dataclass(frozen=True, kw_only=True)
class LoiterTime(Item):
    position: Position
    time_s: float                        # negative or NaN: 0
    heading_required: bool = False       # MAVLink p2 > 0
    radius_m: float = 0.0                # for fixed wings; a multicopter holds the point
    yaw_rad: float | None = None         # PX4 reads p4 as a yaw in degrees for multicopters

    @property
    def loiter_time_s(self) -> float:
        return self.time_s if self.time_s > 0.0 else 0.0


@dataclass(frozen=True, kw_only=True)
class ReturnToLaunch(Item):
    """The navigator hands over to RTL (an instant item)."""


@dataclass(frozen=True, kw_only=True)
class Delay(Item):
    """Hold the position for delay_s (MAVLink NAV_DELAY; MAVSDK's loiter_time_s)."""

    delay_s: float                       # negative or NaN: 0


@dataclass(frozen=True, kw_only=True)
class ChangeSpeed(Item):
    speed_type: SpeedType
    speed_mps: float                     # <= 0 or NaN: back to the default (MPC_XY_CRUISE), as on PX4
    throttle_pct: float = -1.0           # fixed wings; -1: no change


@dataclass(frozen=True, kw_only=True)
class Jump(Item):
    target_seq: int                      # the item to continue at
    repeat_count: int                    # the jump is taken this many times (the section flies repeat + 1 times)


@dataclass(frozen=True, kw_only=True)
class BodyTilt(Item):
    """Roll and pitch of the body relative to its heading frame H, held on the position items that
    follow (see the module docstring). Internal frames: R_HB = Ry(pitch) Rx(roll) about the body's
    x (forward) and y (left): roll > 0 lowers the right side, pitch > 0 lowers the nose."""

    roll_rad: float
    pitch_rad: float

    def R_HB(self) -> np.ndarray:
        """(3, 3) rotation of the body in its heading frame."""
        return rot_y(self.pitch_rad) @ rot_x(self.roll_rad)


# ----------------------------------------------------------------------------- fence and rally items

@dataclass(frozen=True, kw_only=True)
class FenceVertex(Item):
    position: GlobalPosition
    inclusion: bool                      # True: stay inside the polygon; False: stay outside
    vertex_count: int                    # vertices of its polygon (each vertex says it)


@dataclass(frozen=True, kw_only=True)
class FenceCircle(Item):
    position: GlobalPosition
    inclusion: bool
    radius_m: float


@dataclass(frozen=True, kw_only=True)
class FenceReturnPoint(Item):
    position: GlobalPosition


@dataclass(frozen=True, kw_only=True)
class RallyPoint(Item):
    position: GlobalPosition


@dataclass(frozen=True)
class FencePolygon:
    """One polygon of the fence, its vertices in order."""

    vertices: tuple[GlobalPosition, ...]
    inclusion: bool


MissionItem = Union[Waypoint, Takeoff, Land, LoiterTime, ReturnToLaunch, Delay, ChangeSpeed, Jump, BodyTilt]
FenceItem = Union[FenceVertex, FenceCircle, FenceReturnPoint]
PlanItem = Union[MissionItem, FenceItem, RallyPoint]

_KIND_OF_TYPE: dict[type, PlanKind] = {
    **dict.fromkeys((Waypoint, Takeoff, Land, LoiterTime, ReturnToLaunch, Delay, ChangeSpeed, Jump, BodyTilt),
                    PlanKind.MISSION),
    **dict.fromkeys((FenceVertex, FenceCircle, FenceReturnPoint), PlanKind.FENCE),
    RallyPoint: PlanKind.RALLY,
}
MIN_POLYGON_VERTICES = 3
#: Local positions farther from the origin are refused: a flat local frame means nothing that far
#: out (and MAVLink's MISSION_ITEM_INT carries local metres x 1e4 in an int32: +-214 km).
LOCAL_RANGE_M = 100_000.0


# ----------------------------------------------------------------------------- checks

def check_item(kind: PlanKind, seq: int, item: PlanItem) -> None:
    """Whether the vehicle can take `item` as item `seq` of plan `kind`; PlanError if not."""
    item_kind = _KIND_OF_TYPE.get(type(item))
    if item_kind is None:
        raise PlanError(PlanResult.UNSUPPORTED, f"item {seq}: {type(item).__name__} is no plan item")
    if item_kind is not kind:
        # PX4 refuses fence and rally items in a mission this way (and here the other way round too).
        raise PlanError(PlanResult.ERROR, f"item {seq}: a {item_kind.name.lower()} item in a {kind.name.lower()} plan")
    position = getattr(item, "position", None)
    if position is not None:
        _check_position(seq, position, global_only=kind is not PlanKind.MISSION)
    yaw_rad = getattr(item, "yaw_rad", None)
    if yaw_rad is not None and not math.isfinite(yaw_rad):
        raise PlanError(PlanResult.INVALID_PARAM4, f"item {seq}: yaw {yaw_rad:g} rad")
    if isinstance(item, FenceVertex) and item.vertex_count < MIN_POLYGON_VERTICES:
        raise PlanError(PlanResult.ERROR, f"item {seq}: a fence polygon needs at least {MIN_POLYGON_VERTICES} "
                                          f"vertices, not {item.vertex_count}")
    if isinstance(item, FenceCircle) and not (math.isfinite(item.radius_m) and item.radius_m > 0.0):
        raise PlanError(PlanResult.INVALID_PARAM1, f"item {seq}: fence circle radius {item.radius_m:g} m")
    if isinstance(item, Jump):
        if item.target_seq < 0:
            raise PlanError(PlanResult.INVALID_PARAM1, f"item {seq}: DO_JUMP to item {item.target_seq}")
        if item.repeat_count < 0:
            raise PlanError(PlanResult.INVALID_PARAM2,
                            f"item {seq}: DO_JUMP repeat count {item.repeat_count} (PX4 has no endless repeat)")
    if isinstance(item, BodyTilt):
        for result, name, angle in ((PlanResult.INVALID_PARAM1, "pitch", item.pitch_rad),
                                    (PlanResult.INVALID_PARAM2, "roll", item.roll_rad)):
            if not (math.isfinite(angle) and abs(angle) <= math.pi):
                raise PlanError(result, f"item {seq}: body {name} {angle:g} rad outside [-pi, pi]")


def check_plan(kind: PlanKind, items: Sequence[PlanItem], capacity: int) -> None:
    """Every item, and what only the whole plan shows (jump targets, polygon runs); PlanError if not."""
    if len(items) > capacity:
        raise PlanError(PlanResult.NO_SPACE, f"{len(items)} {kind.name.lower()} items, at most {capacity}")
    for seq, item in enumerate(items):
        check_item(kind, seq, item)
        if isinstance(item, Jump) and (item.target_seq >= len(items) or item.target_seq == seq):
            raise PlanError(PlanResult.INVALID_PARAM1,
                            f"item {seq}: DO_JUMP to item {item.target_seq} of a mission of {len(items)}")
    if kind is PlanKind.FENCE:
        _polygons(items)


def _check_position(seq: int, position: Position, global_only: bool) -> None:
    if isinstance(position, LocalPosition):
        if global_only:
            raise PlanError(PlanResult.UNSUPPORTED_FRAME, f"item {seq}: fence and rally points need a global frame")
        for result, value in zip((PlanResult.INVALID_PARAM5_X, PlanResult.INVALID_PARAM6_Y, PlanResult.INVALID_PARAM7),
                                 position.p_W_m):
            if not (math.isfinite(value) and abs(value) <= LOCAL_RANGE_M):
                raise PlanError(result, f"item {seq}: local position {position.p_W_m} m (at most {LOCAL_RANGE_M:g} m)")
        return
    if not (math.isfinite(position.lat_deg) and abs(position.lat_deg) <= 90.0):
        raise PlanError(PlanResult.INVALID_PARAM5_X, f"item {seq}: latitude {position.lat_deg:g} deg")
    if not (math.isfinite(position.lon_deg) and abs(position.lon_deg) <= 180.0):
        raise PlanError(PlanResult.INVALID_PARAM6_Y, f"item {seq}: longitude {position.lon_deg:g} deg")
    if not math.isfinite(position.alt_m):
        raise PlanError(PlanResult.INVALID_PARAM7, f"item {seq}: altitude {position.alt_m:g} m")


def _polygons(items: Sequence[PlanItem]) -> list[FencePolygon]:
    """The fence's polygons: runs of vertex_count vertices of one kind; PlanError where a run is short."""
    polygons, seq = [], 0
    while seq < len(items):
        first = items[seq]
        if not isinstance(first, FenceVertex):
            seq += 1
            continue
        run = items[seq:seq + first.vertex_count]
        if len(run) < first.vertex_count or any(
                not isinstance(v, FenceVertex) or (v.inclusion, v.vertex_count) != (first.inclusion, first.vertex_count)
                for v in run):
            raise PlanError(PlanResult.ERROR, f"item {seq}: a fence polygon of {first.vertex_count} vertices "
                                              "is not followed by its other vertices")
        polygons.append(FencePolygon(tuple(v.position for v in run), first.inclusion))
        seq += first.vertex_count
    return polygons


def plan_id_of(items: Sequence[PlanItem]) -> int:
    """A 32-bit id that changes with the plan's content; 0 for an empty plan. (repr of the frozen
    items is exact for floats and stable between runs.)"""
    return zlib.crc32(repr(tuple(items)).encode()) if items else 0


# ----------------------------------------------------------------------------- the store

class Plans:
    """The vehicle's mission, fence and rally points, and the mission's progress."""

    def __init__(self, capacity: Mapping[PlanKind, int] = PX4_SITL_CAPACITY) -> None:
        self._capacity = {kind: int(capacity[kind]) for kind in PlanKind}
        self._items: dict[PlanKind, tuple[PlanItem, ...]] = dict.fromkeys(PlanKind, ())
        self._ids: dict[PlanKind, int] = dict.fromkeys(PlanKind, 0)
        self._current_seq = 0
        self._last_reached = -1
        self._finished = False
        self._valid = True

    # ------------------------------------------------------------------ the plans

    def capacity(self, kind: PlanKind) -> int:
        return self._capacity[kind]

    def items(self, kind: PlanKind) -> tuple[PlanItem, ...]:
        return self._items[kind]

    def count(self, kind: PlanKind) -> int:
        return len(self._items[kind])

    def plan_id(self, kind: PlanKind) -> int:
        """The plan's id (changes with its content; 0: empty)."""
        return self._ids[kind]

    def replace(self, kind: PlanKind, items: Sequence[PlanItem], current_seq: int | None = None) -> None:
        """Take a whole new plan (PlanError, and the old one stays, if any item or the whole is
        refused). For the mission, current_seq is the item flagged current; None keeps the
        current index, clamped to the new mission, as PX4's navigator does."""
        items = tuple(items)
        check_plan(kind, items, self._capacity[kind])
        plan_id = plan_id_of(items)
        if plan_id == self._ids[kind]:
            return
        self._items[kind], self._ids[kind] = items, plan_id
        if kind is PlanKind.MISSION:
            seq = self._current_seq if current_seq is None else current_seq
            self._current_seq = min(max(seq, 0), max(len(items) - 1, 0))
            self._restart()

    def clear(self, kind: PlanKind) -> None:
        self._items[kind], self._ids[kind] = (), 0
        if kind is PlanKind.MISSION:
            self._current_seq = 0
            self._restart()

    def fence_zones(self) -> tuple[tuple[FencePolygon, ...], tuple[FenceCircle, ...]]:
        """The fence as zones: its polygons (vertices grouped) and its circles."""
        items = self._items[PlanKind.FENCE]
        return tuple(_polygons(items)), tuple(i for i in items if isinstance(i, FenceCircle))

    # ------------------------------------------------------------------ the mission's progress

    @property
    def current_seq(self) -> int:
        """The mission item the vehicle flies to, or will fly to when the mission (re)starts (0: none)."""
        return self._current_seq

    @property
    def current_item(self) -> MissionItem | None:
        items = self._items[PlanKind.MISSION]
        return items[self._current_seq] if self._current_seq < len(items) else None  # type: ignore[return-value]

    def set_current(self, seq: int) -> None:
        """Make item seq current (MISSION_SET_CURRENT, or the navigator advancing); PlanError if
        there is no such item. A finished mission is no longer finished."""
        count = len(self._items[PlanKind.MISSION])
        if not 0 <= seq < count:
            raise PlanError(PlanResult.INVALID_SEQUENCE, f"no mission item {seq} (the mission has {count})")
        self._current_seq = seq
        self._finished = False

    @property
    def last_reached(self) -> int:
        """The last mission item reached (-1: none since the mission was loaded)."""
        return self._last_reached

    def mark_reached(self, seq: int) -> None:
        """The navigator reached item seq (after its hold time): MAVLink says MISSION_ITEM_REACHED."""
        self._last_reached = seq

    @property
    def finished(self) -> bool:
        return self._finished

    def mark_finished(self) -> None:
        """The navigator completed the mission (MISSION_CURRENT then says COMPLETE)."""
        self._finished = True

    @property
    def valid(self) -> bool:
        """Whether the mission passed the navigator's feasibility checks (MISSION_CURRENT says
        NO_MISSION for an infeasible one)."""
        return self._valid

    def set_valid(self, valid: bool) -> None:
        self._valid = valid

    def _restart(self) -> None:
        self._last_reached = -1
        self._finished = False
        self._valid = True
