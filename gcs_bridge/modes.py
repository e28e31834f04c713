"""PX4's flight-mode encoding in HEARTBEAT.custom_mode and DO_SET_MODE, for this vehicle's modes.

custom_mode = main << 16 | sub << 24 (PX4's px4_custom_mode.h). The vehicle has nine of
PX4's modes (TRAJECTORY, the paper's pose trajectories, shows as AUTO.MISSION too, but a request
for AUTO.MISSION is one for MISSION); requests for the others are refused with the list of what
it does have.
"""

from __future__ import annotations

import enum

from firmware_sim.api import FlightMode


class Px4MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8
    TERMINATION = 10    # shown after a flight termination, until a reboot; not a mode to switch to


class Px4PosctlSubMode(enum.IntEnum):
    POSCTL = 0
    ORBIT = 1           # shown while orbiting; a DO_SET_MODE to it is one to POSCTL (PX4)
    SLOW = 2


class Px4AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3          # shown as "Hold"
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


# MAV_MODE_FLAG bits of HEARTBEAT.base_mode
MODE_FLAG_CUSTOM = 1
MODE_FLAG_AUTO = 4
MODE_FLAG_GUIDED = 8
MODE_FLAG_STABILIZE = 16
MODE_FLAG_MANUAL_INPUT = 64
MODE_FLAG_SAFETY_ARMED = 128

_PX4_OF_MODE: dict[FlightMode, tuple[int, int]] = {
    FlightMode.HOLD: (Px4MainMode.AUTO, Px4AutoSubMode.LOITER),
    FlightMode.POSITION: (Px4MainMode.POSCTL, 0),
    FlightMode.TAKEOFF: (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF),
    FlightMode.LAND: (Px4MainMode.AUTO, Px4AutoSubMode.LAND),
    FlightMode.OFFBOARD: (Px4MainMode.OFFBOARD, 0),
    FlightMode.TRAJECTORY: (Px4MainMode.AUTO, Px4AutoSubMode.MISSION),
    FlightMode.MISSION: (Px4MainMode.AUTO, Px4AutoSubMode.MISSION),
    FlightMode.RTL: (Px4MainMode.AUTO, Px4AutoSubMode.RTL),
    FlightMode.ALTITUDE: (Px4MainMode.ALTCTL, 0),
    FlightMode.ORBIT: (Px4MainMode.POSCTL, Px4PosctlSubMode.ORBIT),
}
_MODE_OF_PX4 = {v: k for k, v in _PX4_OF_MODE.items() if k is not FlightMode.TRAJECTORY}

# As PX4's HEARTBEAT stream sets them from the control mode (ModeUtil/control_mode.cpp): AUTO,
# GUIDED and STABILIZE in the auto modes; MANUAL_INPUT and STABILIZE in the stick modes; only
# STABILIZE in OFFBOARD (its attitude is controlled) and an orbit.
_AUTO_FLAGS = MODE_FLAG_CUSTOM | MODE_FLAG_AUTO | MODE_FLAG_GUIDED | MODE_FLAG_STABILIZE
_STICK_FLAGS = MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE | MODE_FLAG_MANUAL_INPUT
_BASE_FLAGS: dict[FlightMode, int] = {
    FlightMode.HOLD: _AUTO_FLAGS,
    FlightMode.TAKEOFF: _AUTO_FLAGS,
    FlightMode.LAND: _AUTO_FLAGS,
    FlightMode.OFFBOARD: MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE,
    FlightMode.TRAJECTORY: _AUTO_FLAGS,
    FlightMode.MISSION: _AUTO_FLAGS,
    FlightMode.RTL: _AUTO_FLAGS,
    FlightMode.POSITION: _STICK_FLAGS,
    FlightMode.ALTITUDE: _STICK_FLAGS,
    FlightMode.ORBIT: MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE,
}

def custom_mode(mode: FlightMode) -> int:
    """The vehicle's mode -> HEARTBEAT.custom_mode."""
    main, sub = _PX4_OF_MODE[mode]
    return int(main) << 16 | int(sub) << 24


#: HEARTBEAT.custom_mode after a flight termination (PX4's nav state TERMINATION).
TERMINATION_CUSTOM_MODE = int(Px4MainMode.TERMINATION) << 16


def base_mode(mode: FlightMode, armed: bool) -> int:
    """The vehicle's mode and arming state -> HEARTBEAT.base_mode."""
    return _BASE_FLAGS[mode] | (MODE_FLAG_SAFETY_ARMED if armed else 0)


def split_custom_mode(custom: int) -> tuple[int, int]:
    """HEARTBEAT/SET_MODE custom_mode -> (main, sub)."""
    return (custom >> 16) & 0xFF, (custom >> 24) & 0xFF


def mode_from_px4(main: int, sub: int) -> FlightMode | None:
    """PX4 (main, sub) -> the vehicle's mode, or None if it has no such mode."""
    return _MODE_OF_PX4.get((main, sub))


def px4_mode_name(main: int, sub: int) -> str:
    """A readable name of a PX4 mode, for refusal texts."""
    try:
        name = Px4MainMode(main).name
    except ValueError:
        return f"mode {main}/{sub}"
    if main == Px4MainMode.AUTO:
        try:
            return f"AUTO.{Px4AutoSubMode(sub).name}"
        except ValueError:
            return f"AUTO.{sub}"
    return name if sub == 0 else f"{name}.{sub}"


#: The PX4 modes the vehicle has, for refusal texts.
AVAILABLE = ", ".join(px4_mode_name(main, sub) for main, sub in _MODE_OF_PX4)
