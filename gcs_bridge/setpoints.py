"""SET_POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_GLOBAL_INT and SET_ATTITUDE_TARGET -> the
firmware's setpoints.

Pure functions: a message's fields in, a PositionSetpoint/AttitudeSetpoint in the internal
frames out, or SetpointError with a reason a person can act on. The bridge checks form
(frames, masks, numbers, quaternions, normalised ranges) as PX4 reads it: a NaN in a field the
mask uses is "not set" there, an infinity is refused; the vehicle checks
what it can fly (distances, speeds) and refuses the rest itself.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.api import AttitudeSetpoint, PositionSetpoint, SetpointFrame
from firmware_sim.geodesy import local_from_geodetic
from gcs_bridge import frames

# MAV_FRAME values PX4 accepts in SET_POSITION_TARGET_LOCAL_NED, and in _GLOBAL_INT.
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_FRAME_GLOBAL_TERRAIN_ALT_INT = 11
DEG_E7 = 1e7

# POSITION_TARGET_TYPEMASK: a set bit means "ignore this field".
POS_IGNORE_X, POS_IGNORE_Y, POS_IGNORE_Z = 1, 2, 4
POS_IGNORE_VX, POS_IGNORE_VY, POS_IGNORE_VZ = 8, 16, 32
POS_IGNORE_AX, POS_IGNORE_AY, POS_IGNORE_AZ = 64, 128, 256
POS_FORCE_SET = 512
POS_IGNORE_YAW = 1024
POS_IGNORE_YAW_RATE = 2048
POS_IGNORE_ALL = 0b110111111111          # every field ignored (FORCE_SET aside)

# ATTITUDE_TARGET_TYPEMASK
ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE = 1, 2, 4
ATT_THRUST_BODY_SET = 32
ATT_IGNORE_THROTTLE = 64
ATT_IGNORE_ATTITUDE = 128

#: A quaternion shorter than this has no attitude to normalise to (PX4 normalises any other).
QUATERNION_NORM_MIN = 1e-6


class SetpointError(ValueError):
    """A setpoint message the bridge refuses; str(error) says why."""


def _axes(type_mask: int, bits: tuple[int, int, int], values: tuple[float, float, float] | None = None
          ) -> tuple[bool, bool, bool]:
    """Which components a message sets: its ignore bit clear and, as PX4 reads it, not NaN
    (PX4 copies the fields into its setpoint, where NaN means "not set")."""
    if values is None:
        return tuple(not (type_mask & bit) for bit in bits)  # type: ignore[return-value]
    return tuple(not (type_mask & bit) and not math.isnan(v) for bit, v in zip(bits, values))  # type: ignore


def _vector(values: tuple[float, float, float], used: tuple[bool, bool, bool], what: str) -> np.ndarray:
    """The used components of a NED/FRD vector; unused ones are 0. An infinite one is refused."""
    out = np.zeros(3)
    for i, (value, on) in enumerate(zip(values, used)):
        if on:
            if not math.isfinite(value):
                raise SetpointError(f"{what}[{i}] is {value}")
            out[i] = value
    return out


def _angle(type_mask: int, bit: int, value: float, what: str) -> float | None:
    """A yaw or yaw rate: None where ignored or NaN (PX4: not set, so held), refused if infinite."""
    if type_mask & bit or math.isnan(value):
        return None
    if not math.isfinite(value):
        raise SetpointError(f"{what} is {value}")
    return value


def position_setpoint(coordinate_frame: int, type_mask: int, position_ned: tuple[float, float, float],
                      velocity_ned: tuple[float, float, float], acceleration_ned: tuple[float, float, float],
                      yaw_ned_rad: float, yaw_rate_ned_radps: float) -> PositionSetpoint:
    """SET_POSITION_TARGET_LOCAL_NED fields -> PositionSetpoint (W, or heading frame for BODY_NED).
    A position-only BODY_NED message gives a setpoint with nothing used, which the vehicle refuses
    as PX4 does ("invalid, missing position, velocity or acceleration")."""
    if coordinate_frame == MAV_FRAME_LOCAL_NED:
        frame = SetpointFrame.WORLD
    elif coordinate_frame == MAV_FRAME_BODY_NED:
        frame = SetpointFrame.BODY
    else:
        raise SetpointError(f"coordinate frame {coordinate_frame} unsupported: use LOCAL_NED (1) or BODY_NED (8)")
    if (type_mask & POS_IGNORE_ALL) == POS_IGNORE_ALL:
        raise SetpointError("type_mask ignores every field")
    pos_used = _axes(type_mask, (POS_IGNORE_X, POS_IGNORE_Y, POS_IGNORE_Z), position_ned)
    vel_used = _axes(type_mask, (POS_IGNORE_VX, POS_IGNORE_VY, POS_IGNORE_VZ), velocity_ned)
    acc_used = _axes(type_mask, (POS_IGNORE_AX, POS_IGNORE_AY, POS_IGNORE_AZ), acceleration_ned)
    if frame is SetpointFrame.BODY:
        # PX4's reading (mavlink_receiver.cpp): no position in a body frame, the velocity and the
        # acceleration each used only if none of its three ignore bits is set (and none is NaN:
        # rotated into the heading frame, one NaN spoils two axes).
        pos_used = (False, False, False)
        vel_used, acc_used = ((all(used),) * 3 for used in (vel_used, acc_used))
    if type_mask & POS_FORCE_SET and any(acc_used):
        raise SetpointError("FORCE_SET (type_mask 512) unsupported: send accelerations")
    yaw = _angle(type_mask, POS_IGNORE_YAW, yaw_ned_rad, "yaw")
    if yaw is not None:
        yaw = frames.wrap_pi(frames.yaw_w_from_yaw_ned(yaw))
    yaw_rate = _angle(type_mask, POS_IGNORE_YAW_RATE, yaw_rate_ned_radps, "yaw_rate")
    if yaw_rate is not None:
        yaw_rate = frames.yaw_w_from_yaw_ned(yaw_rate)
    return PositionSetpoint(
        position_W_m=frames.world_from_ned(_vector(position_ned, pos_used, "position")), position_valid=pos_used,
        velocity_W_mps=frames.world_from_ned(_vector(velocity_ned, vel_used, "velocity")), velocity_valid=vel_used,
        acceleration_W_mps2=frames.world_from_ned(_vector(acceleration_ned, acc_used, "acceleration")),
        acceleration_valid=acc_used,
        yaw_rad=yaw, yaw_rate_radps=yaw_rate, frame=frame,
    )


def global_position_setpoint(coordinate_frame: int, type_mask: int, position: tuple[int, int, float],
                             velocity_ned: tuple[float, float, float], acceleration_ned: tuple[float, float, float],
                             yaw_ned_rad: float, yaw_rate_ned_radps: float, origin: tuple[float, float, float],
                             home_W_m: np.ndarray) -> PositionSetpoint:
    """SET_POSITION_TARGET_GLOBAL_INT fields -> PositionSetpoint (W), as PX4 reads them: lat, lon
    [deg x 1e7] projected around the local origin (lat0, lon0 [deg], alt0 [m AMSL]); the altitude
    above sea level (GLOBAL_INT) or above home (GLOBAL_RELATIVE_ALT_INT, home_W_m (3,) [m; W]); the
    position used only if none of its three ignore bits is set (the frame checked only then; a NaN
    altitude leaves the height unset); the rest as the local message."""
    position_ned = (0.0, 0.0, 0.0)
    if type_mask & (POS_IGNORE_X | POS_IGNORE_Y | POS_IGNORE_Z):
        type_mask |= POS_IGNORE_X | POS_IGNORE_Y | POS_IGNORE_Z
    else:               # the frame matters only to a position, as in PX4's reading
        if coordinate_frame == MAV_FRAME_GLOBAL_TERRAIN_ALT_INT:
            raise SetpointError("GLOBAL_TERRAIN_ALT_INT (11) needs a terrain estimate, which this vehicle has not")
        if coordinate_frame not in (MAV_FRAME_GLOBAL_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            raise SetpointError(f"invalid coordinate frame {coordinate_frame}: use GLOBAL_INT (5) or "
                                "GLOBAL_RELATIVE_ALT_INT (6)")
        lat, lon, alt = position[0] / DEG_E7, position[1] / DEG_E7, float(position[2])
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0 and not math.isinf(alt)):
            raise SetpointError(f"position {lat:g} deg, {lon:g} deg, {alt:g} m invalid")
        x, y = local_from_geodetic(origin[0], origin[1], lat, lon)
        z = alt - origin[2] if coordinate_frame == MAV_FRAME_GLOBAL_INT else float(home_W_m[2]) + alt
        position_ned = tuple(frames.ned_from_world(np.array([x, y, z])).tolist())
    return position_setpoint(MAV_FRAME_LOCAL_NED, type_mask, position_ned, velocity_ned, acceleration_ned,
                             yaw_ned_rad, yaw_rate_ned_radps)


def attitude_setpoint(type_mask: int, q_ned_frd: tuple[float, float, float, float],
                      body_rates_frd_radps: tuple[float, float, float], thrust: float,
                      thrust_body_frd: np.ndarray) -> AttitudeSetpoint:
    """SET_ATTITUDE_TARGET fields -> AttitudeSetpoint (q_WB, omega in B, thrust_B in B).

    A scalar thrust is collective thrust along the body's up axis; thrust_body (type_mask
    bit 32, which wins over the scalar) is a full body-frame force. Both are normalised to
    VEH_MASS * VEH_GRAVITY * 2, so 0.5 carries the weight.
    """
    q_WB = None
    if not type_mask & ATT_IGNORE_ATTITUDE:
        q = np.asarray(q_ned_frd, dtype=float)
        if not np.all(np.isfinite(q)):
            raise SetpointError(f"quaternion has non-finite entries {q.tolist()}")
        norm = float(np.linalg.norm(q))
        if norm < QUATERNION_NORM_MIN:
            raise SetpointError(f"quaternion {q.tolist()} has no direction")
        q_WB = frames.q_wb_from_q_ned_frd(q / norm)          # PX4's attitude control normalises it
    rates_used = _axes(type_mask, (ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE))
    omega_B = frames.body_from_frd(_vector(body_rates_frd_radps, rates_used, "body rate"))
    thrust_B = None
    if type_mask & ATT_THRUST_BODY_SET:
        tb = np.asarray(thrust_body_frd, dtype=float)
        if not np.all(np.isfinite(tb)) or np.any(np.abs(tb) > 1.0):
            raise SetpointError(f"thrust_body {tb.tolist()} outside -1..1")
        thrust_B = frames.body_from_frd(tb)
    elif not type_mask & ATT_IGNORE_THROTTLE:
        if not (math.isfinite(thrust) and -1.0 <= thrust <= 1.0):
            raise SetpointError(f"thrust {thrust} outside -1..1")
        thrust_B = np.array([0.0, 0.0, float(thrust)])
    return AttitudeSetpoint(q_WB=q_WB, omega_B_radps=omega_B, omega_valid=rates_used, thrust_B=thrust_B)


def load_compiled() -> None:
    """Load (or compile) the frame conversions the setpoints use, for the argument types they
    pass: before the loop runs, not on its first setpoint (a load costs it milliseconds)."""
    position_setpoint(MAV_FRAME_LOCAL_NED, 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0)
    attitude_setpoint(ATT_THRUST_BODY_SET, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, np.zeros(3))
