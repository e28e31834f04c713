"""Value types at the firmware's boundary: modes, commands, setpoints, results and events (the
state itself is the typed record of firmware_sim.state).

Everything here is in the internal frames (world W: x north, y west, z up; body B: x
forward, y left, z up) and SI units; MAVLink's NED/FRD conversion happens in gcs_bridge.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class FastEnum(enum.Enum):
    """An Enum hashed by identity, as its members are singletons: a dict or set lookup runs at C
    speed instead of through Enum's Python-level __hash__ (some 0.3 us; the commander looks up
    modes, phases and causes on every step)."""

    __hash__ = object.__hash__


class FlightMode(FastEnum):
    """PX4-style modes this vehicle flies (names as PX4 shows them)."""

    HOLD = "HOLD"            # AUTO.LOITER: hold position and attitude
    POSITION = "POSITION"    # POSCTL without sticks: the same as HOLD
    TAKEOFF = "TAKEOFF"      # AUTO.TAKEOFF: climb to the take-off altitude, then HOLD
    LAND = "LAND"            # AUTO.LAND: descend, touch down, disarm after COM_DISARM_LAND
    OFFBOARD = "OFFBOARD"    # follow streamed setpoints
    TRAJECTORY = "TRAJECTORY"    # fly a pose trajectory (the paper's simulations); AUTO.MISSION on MAVLink
    MISSION = "MISSION"      # AUTO.MISSION: fly the uploaded mission (firmware_sim.mission_flight)
    RTL = "RTL"              # AUTO.RTL: climb, return home (or to the closest rally point), land
    ALTITUDE = "ALTITUDE"    # ALTCTL: sticks tilt and climb, no horizontal position hold
    ORBIT = "ORBIT"          # POSCTL.ORBIT: circle a point (MAV_CMD_DO_ORBIT)


class FailsafeCause(FastEnum):
    """What triggered the active failsafe (PX4's failsafe causes)."""

    NONE = "none"
    OFFBOARD_LOSS = "offboard setpoints lost"
    GCS_LOSS = "GCS connection lost"
    MANUAL_CONTROL_LOSS = "manual control lost"
    GEOFENCE = "geofence breached"
    BATTERY_LOW = "low battery"
    BATTERY_CRITICAL = "critical battery"
    BATTERY_EMERGENCY = "emergency battery level"


class FailsafeAction(enum.IntEnum):
    """What a failsafe does, in PX4's order: the worst active one wins (failsafe/framework.h)."""

    NONE = 0
    WARN = 1
    POSITION = 2         # PX4's FallbackPosCtrl: POSCTL, flown by the sticks
    ALTITUDE = 3         # FallbackAltCtrl
    HOLD = 4
    RTL = 5
    LAND = 6
    DISARM = 7
    TERMINATE = 8


@dataclass(frozen=True)
class ManualControl:
    """Stick inputs as PX4's manual_control_setpoint: each in -1..1; pitch forward, roll right,
    yaw clockwise (seen from above) and throttle up positive; throttle 0 is the centre (hold the
    altitude in the altitude and position modes)."""

    pitch: float = 0.0
    roll: float = 0.0
    yaw: float = 0.0
    throttle: float = 0.0


class LandedState(FastEnum):
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Outcome(FastEnum):
    """Result of a command (mirrors MAV_RESULT so the bridge maps it one to one)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


@dataclass(frozen=True)
class CommandResult:
    outcome: Outcome
    reason: str = ""        # for a person: why it was refused (goes into STATUSTEXT)

    @property
    def accepted(self) -> bool:
        return self.outcome is Outcome.ACCEPTED


ACCEPTED = CommandResult(Outcome.ACCEPTED)


class Severity(enum.IntEnum):
    """Event severity (same numbers as MAV_SEVERITY)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class EventKind(FastEnum):
    ARMED = "armed"
    DISARMED = "disarmed"
    MODE_CHANGED = "mode_changed"
    REFUSED = "refused"          # a command or setpoint refused, with the reason
    FAILSAFE = "failsafe"
    FAULT = "fault"
    LANDED = "landed"
    TAKEOFF = "takeoff"
    CRASH = "crash"
    INFO = "info"


@dataclass(frozen=True)
class Event:
    time_us: int
    kind: EventKind
    severity: Severity
    text: str


class SetpointFrame(FastEnum):
    WORLD = "world"          # LOCAL_NED: absolute, in the local frame
    BODY = "body"            # BODY_NED: velocities and accelerations in the heading frame (no position)


@dataclass(frozen=True)
class PositionSetpoint:
    """A (partial) position target. A field is used only where its *_valid mask is True."""

    position_W_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    position_valid: tuple[bool, bool, bool] = (False, False, False)
    velocity_W_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_valid: tuple[bool, bool, bool] = (False, False, False)
    acceleration_W_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acceleration_valid: tuple[bool, bool, bool] = (False, False, False)
    yaw_rad: float | None = None         # about world z (up), 0 = north
    yaw_rate_radps: float | None = None
    frame: SetpointFrame = SetpointFrame.WORLD


@dataclass(frozen=True)
class AttitudeSetpoint:
    """An attitude target. q_WB given -> track it; omega_B_radps entries given -> feed forward.

    thrust_B: a body-frame force command, normalised to -1..1 of VEH_MASS*VEH_GRAVITY*2;
    used (force mode: no position hold) only when set and no position setpoint is fresh.
    """

    q_WB: np.ndarray | None = None                      # (4,) [w, x, y, z]
    omega_B_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    omega_valid: tuple[bool, bool, bool] = (False, False, False)
    thrust_B: np.ndarray | None = None                  # (3,) normalised body force


@dataclass(frozen=True)
class SetpointStatus:
    """What the vehicle was last asked to do, and where its reference generator is headed."""

    target_position_W_m: np.ndarray     # (3,) where the reference comes to rest (or streams to)
    target_R_WD: np.ndarray             # (3, 3) the attitude it comes to rest at
    position: PositionSetpoint | None   # the last accepted position setpoint
    position_time_us: int | None        # when it arrived
    attitude: AttitudeSetpoint | None   # the last accepted attitude setpoint
    attitude_time_us: int | None
