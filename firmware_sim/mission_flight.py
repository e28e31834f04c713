"""AUTO.MISSION: the uploaded mission flown item by item (PX4's navigator Mission and MissionBlock,
for a multicopter), its progress kept in the plans (firmware_sim.mission: set_current,
mark_reached, mark_finished), which MAVLink reports as MISSION_CURRENT and MISSION_ITEM_REACHED.

- Waypoint: fly there at the cruise speed, facing it unless the item gives a yaw, the body tilted
  as the last BodyTilt says; reached within its acceptance radius (NAV_ACC_RAD if none) and
  NAV_MC_ALT_RAD, its yaw (if any) within MIS_YAW_ERR, then after its hold time. Without a hold the
  next move starts at once and blends into this one (PX4 flies through).
- Takeoff: climb where the vehicle is to the item's altitude at MPC_TKO_SPEED; reached within
  NAV_MC_ALT_RAD below it (half its height above home if that is less; Navigator.takeoff_reached).
- Land: fly there at the present altitude if farther than NAV_ACC_RAD, then land (the navigator's
  descent); reached on touchdown, then disarmed after COM_DISARM_LAND ("Mission finished, landed").
- LoiterTime: a waypoint held for its time; Delay: hold where it is for its time.
- ReturnToLaunch (AUTO.RTL), ChangeSpeed (the cruise speed), BodyTilt (the attitude of the position
  items after it): instant.
- Jump: back to target_seq while its counter is below repeat_count (the section flies
  repeat_count + 1 times); counters reset when the mission restarts or ends; at most 10 in a row.
At most one item is reached per step, so that MAVLink reports each. An item with autocontinue
False stops the mission there. After the last one, in the air: "Mission finished, loitering",
AUTO.LOITER. Flown from the ground, or resumed below its item, the mission first climbs where the
vehicle is ("Climb to 10.0 meters above home"; no item reached for it). A touchdown short of an
item (one below the ground) leaves the vehicle landed and armed there, as PX4's (no take-off until
the item changes or the mode is entered again, and no auto-disarm while the mission is in
progress). Leaving the mode keeps the current item; coming back flies to it again, with the cruise
speed and tilt of the items before.
The checks PX4 runs on a mission (MissionFeasibility) that apply here refuse it with PX4's texts.
"""

from __future__ import annotations

import enum
import math
from typing import TYPE_CHECKING

import numpy as np

from controller.rotations import rot_z
from firmware_sim.api import EventKind, FlightMode, Severity
from firmware_sim.commander import Phase
from firmware_sim.geodesy import horizontal_distance_m
from firmware_sim.geofence import Breach
from firmware_sim.mission import (BodyTilt, ChangeSpeed, Delay, Jump, Land, LoiterTime, MissionItem, PlanKind,
                                  ReturnToLaunch, SpeedType, Takeoff, Waypoint)

if TYPE_CHECKING:
    from firmware_sim.navigator import Navigator

#: PX4's MAX_JUMP_ITERATION: jumps followed in a row before the mission is given up.
MAX_JUMPS_IN_A_ROW = 10
_POSITION_ITEMS = (Waypoint, Takeoff, Land, LoiterTime)


class Stage(enum.Enum):
    IDLE = "idle"                # nothing under way (begin the current item next step)
    CLIMB = "climb"              # PX4's inserted climb before the first position item
    GO = "go"                    # to a waypoint or loiter point
    TAKEOFF = "takeoff"
    APPROACH = "approach"        # to a landing point, at the present altitude
    LANDING = "landing"
    WAIT = "wait"                # NAV_DELAY
    STOPPED = "stopped"          # at an item without autocontinue
    DONE = "done"


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class MissionFlight:
    """The mission as the navigator flies it (see the module docstring)."""

    def __init__(self, navigator: Navigator) -> None:
        self._nav = navigator
        self._stage = Stage.IDLE
        self._seq = -1                               # the item under way
        self._flown_id: tuple = ()                   # (mission id) of the items under way
        self._checked: tuple = ()                    # (mission id, fence id) last checked
        self._target = np.zeros(3)
        self._yaw_rad: float | None = None           # the item's own yaw, if it gives one
        self._reached_us: int | None = None
        self._tilt = np.eye(3)                       # R_HB of the last BodyTilt
        self._jumps: dict[int, int] = {}             # DO_JUMP seq -> jumps taken, of the mission ...
        self._jumps_of = 0                           # ... with this id (PX4: new items count from 0)
        self._landed_short: tuple | None = None      # (mission id, item) the vehicle touched down short of

    # ----------------------------------------------------------------- queries

    def available(self) -> bool:
        """Whether there is a mission that passed the checks."""
        self._check()
        plans = self._nav.plans
        return plans.count(PlanKind.MISSION) > 0 and plans.valid

    @property
    def taking_off(self) -> bool:
        """Whether the mission's setpoint is a take-off: its take-off item climbs, or begins on the next step."""
        if self._stage is Stage.TAKEOFF:
            return True
        items, seq = self._nav.plans.items(PlanKind.MISSION), self._nav.plans.current_seq
        return self._stage is Stage.IDLE and seq < len(items) and isinstance(items[seq], Takeoff)

    def in_progress(self) -> bool:
        """Whether there is a mission to fly, not finished (PX4's _mission_in_progress in AUTO.MISSION)."""
        return self.available() and not self._nav.plans.finished

    def wants_air(self) -> bool:
        plans = self._nav.plans
        return self.in_progress() and self._landed_short != (plans.plan_id(PlanKind.MISSION), plans.current_seq)

    def left(self) -> None:
        """The mode was left: entered again on the ground, the mission takes off again."""
        self._landed_short = None

    # ----------------------------------------------------------------- the navigator's calls

    def on_arming(self) -> None:
        """PX4's checkMissionRestart: a finished mission starts again from its first item."""
        plans = self._nav.plans
        if plans.finished and plans.count(PlanKind.MISSION):
            plans.set_current(0)
            self._jumps.clear()
        self._stage = Stage.IDLE
        self._landed_short = None

    def activate(self, now_us: int) -> None:
        """AUTO.MISSION in the air: fly (or climb) to the current item from here."""
        nav = self._nav
        plans = nav.plans
        self._stage = Stage.IDLE
        self._flown_id = (plans.plan_id(PlanKind.MISSION),)
        self._seq = plans.current_seq
        if not self.available():
            return
        if plans.finished:
            self._stage = Stage.DONE
            return
        nav.emit(EventKind.INFO, Severity.INFO, "Executing Mission")
        items = plans.items(PlanKind.MISSION)
        seq = plans.current_seq
        for item in items[:seq]:                     # PX4 replays the cached speed (and here the tilt)
            if isinstance(item, ChangeSpeed):
                nav.change_speed(item.speed_mps, False)
            elif isinstance(item, BodyTilt):
                self._tilt = item.R_HB()
        item = self._next_position_item(seq)
        if item is not None and not isinstance(item, (Takeoff, Land)):
            z = float(nav.local(item.position)[2])
            if z - float(nav.position_W_m[2]) > nav.params["NAV_MC_ALT_RAD"]:
                nav.emit(EventKind.INFO, Severity.INFO,
                         f"Climb to {z - float(nav.home_W_m[2]):.1f} meters above home")
                self._climb(now_us * 1e-6, z, Stage.CLIMB)

    def step(self, now_us: int) -> None:
        nav = self._nav
        plans = nav.plans
        self._check()
        if self._stage is Stage.LANDING and nav.commander.phase in (Phase.IDLE, Phase.DISARMED):
            self._complete(now_us, landed=True)          # touched down and spun down ("Landed")
            return
        if self._stage not in (Stage.IDLE, Stage.DONE) and nav.commander.phase is Phase.IDLE:
            self._landed_short = (self._flown_id[0], self._seq)          # the land detector ended the item
            self._stage = Stage.IDLE
        if not nav.flying:
            return
        if self._stage is Stage.DONE:
            self._finish_in_air()
            return
        if self._flown_id != (plans.plan_id(PlanKind.MISSION),) or (
                self._stage not in (Stage.IDLE, Stage.CLIMB) and plans.current_seq != self._seq):
            self._stage = Stage.IDLE            # a new upload or MISSION_SET_CURRENT: fly to the current item
        if self._stage is Stage.IDLE:
            self._begin(now_us)
        elif self._stage is Stage.CLIMB:
            if float(nav.position_W_m[2]) > self._target[2] - nav.params["NAV_MC_ALT_RAD"]:
                self._stage = Stage.IDLE
        elif self._stage is Stage.GO:
            self._fly_to_item(now_us)
        elif self._stage is Stage.TAKEOFF:
            if nav.takeoff_reached(float(self._target[2])):
                self._complete(now_us)
        elif self._stage is Stage.APPROACH:
            if horizontal_distance_m(self._nav.position_W_m, self._target) <= nav.params["NAV_ACC_RAD"]:
                nav.start_descent(float(self._target[0]), float(self._target[1]))
                self._stage = Stage.LANDING
        elif self._stage is Stage.WAIT:
            if now_us - self._reached_us >= self._hold_s(self._item()) * 1e6:
                self._complete(now_us)

    # ----------------------------------------------------------------- items

    def _item(self) -> MissionItem:
        return self._nav.plans.items(PlanKind.MISSION)[self._seq]

    def _begin(self, now_us: int) -> None:
        """Start the current item (jumps resolved): its move, or at once what an instant item does."""
        nav = self._nav
        plans = nav.plans
        items = plans.items(PlanKind.MISSION)
        seq = plans.current_seq
        if self._jumps_of != plans.plan_id(PlanKind.MISSION):
            self._jumps.clear()
            self._jumps_of = plans.plan_id(PlanKind.MISSION)
        for _ in range(MAX_JUMPS_IN_A_ROW + 1):
            item = items[seq] if seq < len(items) else None
            if not isinstance(item, Jump):
                break
            count = self._jumps.get(seq, 0)
            if count < item.repeat_count:
                self._jumps[seq] = count + 1
                seq = item.target_seq
            else:
                seq += 1
        else:
            nav.emit(EventKind.INFO, Severity.CRITICAL, f"Mission: more than {MAX_JUMPS_IN_A_ROW} jumps in a row")
            self._finish()
            return
        if seq >= len(items):
            self._finish()
            return
        if seq != plans.current_seq:
            plans.set_current(seq)
        self._seq, self._flown_id = seq, (plans.plan_id(PlanKind.MISSION),)
        self._reached_us = None
        t = now_us * 1e-6
        if isinstance(item, (Waypoint, LoiterTime)):
            self._target = nav.local(item.position)
            self._yaw_rad = item.yaw_rad
            heading = nav.facing(self._target, nav.heading_rad) if item.yaw_rad is None else item.yaw_rad
            nav.turn_to(t, rot_z(heading) @ self._tilt)
            nav.move_to(t, self._target)
            self._stage = Stage.GO
        elif isinstance(item, Takeoff):
            self._climb(t, float(nav.local(item.position)[2]), Stage.TAKEOFF)
        elif isinstance(item, Land):
            self._target = nav.local(item.position)
            self._target[2] = float(nav.commander.reference.target_position[2])
            if horizontal_distance_m(self._nav.position_W_m, self._target) > nav.params["NAV_ACC_RAD"]:
                nav.move_to(t, self._target)
                self._stage = Stage.APPROACH
            else:
                nav.start_descent(float(self._target[0]), float(self._target[1]))
                self._stage = Stage.LANDING
        elif isinstance(item, Delay):
            self._reached_us = now_us
            self._stage = Stage.WAIT
        else:
            if isinstance(item, ChangeSpeed):
                nav.change_speed(item.speed_mps, item.speed_type is SpeedType.GROUND)
            elif isinstance(item, BodyTilt):
                self._tilt = item.R_HB()
            self._complete(now_us)
            if isinstance(item, ReturnToLaunch):
                nav.commander.set_mode(FlightMode.RTL)

    def _fly_to_item(self, now_us: int) -> None:
        nav, item = self._nav, self._item()
        if self._reached_us is None:
            radius = (item.acceptance_radius_or(nav.params["NAV_ACC_RAD"]) if isinstance(item, Waypoint)
                      else nav.params["NAV_ACC_RAD"])
            if (horizontal_distance_m(self._nav.position_W_m, self._target) > radius
                    or abs(float(nav.position_W_m[2]) - self._target[2]) > nav.params["NAV_MC_ALT_RAD"]):
                return
            if self._yaw_rad is not None and abs(_wrap_pi(nav.heading_rad - self._yaw_rad)) > math.radians(
                    nav.params["MIS_YAW_ERR"]):
                return
            self._reached_us = now_us
        if now_us - self._reached_us >= self._hold_s(item) * 1e6:
            self._complete(now_us)

    @staticmethod
    def _hold_s(item: MissionItem) -> float:
        if isinstance(item, Waypoint):
            return item.hold_time_s
        if isinstance(item, LoiterTime):
            return item.loiter_time_s
        if isinstance(item, Delay):
            return item.delay_s if item.delay_s > 0.0 else 0.0
        return 0.0

    def _complete(self, now_us: int, landed: bool = False) -> None:
        """The item is reached: report it, and go on (next step) unless it stops the mission."""
        nav = self._nav
        plans = nav.plans
        item = self._item()
        plans.mark_reached(self._seq)
        self._stage = Stage.IDLE
        if self._seq + 1 >= plans.count(PlanKind.MISSION):
            self._finish(landed)
        elif not item.autocontinue:
            self._stage = Stage.STOPPED
        else:
            plans.set_current(self._seq + 1)

    def _finish(self, landed: bool = False) -> None:
        nav = self._nav
        nav.plans.mark_finished()
        self._jumps.clear()
        if landed or not nav.flying:
            nav.emit(EventKind.INFO, Severity.INFO, "Mission finished, landed")
            self._stage = Stage.IDLE
        else:
            self._stage = Stage.DONE

    def _finish_in_air(self) -> None:
        """PX4's commander switches to Hold once the mission finished in the air."""
        self._stage = Stage.IDLE
        self._nav.emit(EventKind.INFO, Severity.INFO, "Mission finished, loitering")
        if self._nav.commander.mode is FlightMode.MISSION:
            self._nav.commander.set_mode(FlightMode.HOLD)

    def _climb(self, t_s: float, z_W_m: float, stage: Stage) -> None:
        nav = self._nav
        here = nav.commander.reference.target_position
        self._target = np.array([here[0], here[1], max(z_W_m, float(here[2]))])
        nav.move_to(t_s, self._target, up_mps=nav.params["MPC_TKO_SPEED"])
        self._stage = stage

    def _next_position_item(self, seq: int):
        items = self._nav.plans.items(PlanKind.MISSION)
        return next((item for item in items[seq:] if isinstance(item, _POSITION_ITEMS)), None)

    def _check(self) -> None:
        """PX4's feasibility checks that apply here, once per mission and fence (MissionFeasibility)."""
        nav = self._nav
        plans = nav.plans
        key = (plans.plan_id(PlanKind.MISSION), plans.plan_id(PlanKind.FENCE))
        if key == self._checked:
            return
        self._checked = key
        reason = self._infeasible(plans.items(PlanKind.MISSION))
        plans.set_valid(not reason)
        if reason:
            nav.emit(EventKind.REFUSED, Severity.CRITICAL, reason)

    def _infeasible(self, items) -> str:
        nav = self._nav
        positions = [(seq, item) for seq, item in enumerate(items) if isinstance(item, _POSITION_ITEMS)]
        if positions and isinstance(positions[0][1], Land):
            return "Mission rejected: starts with landing"
        if any(isinstance(item, Takeoff) for _, item in positions[1:]):
            return "Mission rejected: takeoff not first waypoint item"
        for seq, item in positions:
            p = nav.local(item.position)
            if isinstance(item, Takeoff) and p[2] <= float(nav.home_W_m[2]):
                return "Mission rejected: Takeoff altitude below home altitude!"
            if not isinstance(item, Land) and nav.breach(p) is not Breach.NONE:
                return f"Geofence violation for waypoint {seq}"
        return ""
