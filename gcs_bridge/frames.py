"""The one conversion between the internal frames and MAVLink's NED/FRD.

Internal: world W = x north, y west, z up; body B = x forward, y left, z up.
MAVLink:  local NED = x north, y east, z down; body FRD = x forward, y right, z down.
Both are the same flip D = diag(1, -1, -1) of the internal frames (a rotation by pi about
x), so a vector maps as v_NED = D v_W, v_FRD = D v_B, a rotation as R_NED_FRD = D R_WB D,
and a quaternion [w, x, y, z] as [w, x, -y, -z]. Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)
in both conventions): roll is kept, pitch and yaw change sign.
"""

from __future__ import annotations

import math

import numpy as np


#: The flip between the internal frames and NED/FRD; its own inverse.
FLIP = np.array([1.0, -1.0, -1.0])


def ned_from_world(v_W: np.ndarray) -> np.ndarray:
    """(3,) vector in W (x north, y west, z up) -> (3,) in local NED."""
    return FLIP * np.asarray(v_W, dtype=float)


def world_from_ned(v_NED: np.ndarray) -> np.ndarray:
    """(3,) vector in local NED -> (3,) in W."""
    return FLIP * np.asarray(v_NED, dtype=float)


def frd_from_body(v_B: np.ndarray) -> np.ndarray:
    """(3,) vector in B (x forward, y left, z up) -> (3,) in body FRD."""
    return FLIP * np.asarray(v_B, dtype=float)


def body_from_frd(v_FRD: np.ndarray) -> np.ndarray:
    """(3,) vector in body FRD -> (3,) in B."""
    return FLIP * np.asarray(v_FRD, dtype=float)


def q_ned_frd_from_q_wb(q_WB: np.ndarray) -> np.ndarray:
    """Attitude q_WB [w, x, y, z] (B to W) -> MAVLink's q [w, x, y, z] (FRD to NED)."""
    w, x, y, z = q_WB
    return np.array([w, x, -y, -z], dtype=float)


def q_wb_from_q_ned_frd(q_NED_FRD: np.ndarray) -> np.ndarray:
    """MAVLink's q [w, x, y, z] (FRD to NED) -> q_WB [w, x, y, z] (B to W)."""
    w, x, y, z = q_NED_FRD
    return np.array([w, x, -y, -z], dtype=float)


def r_ned_frd_from_r_wb(R_WB: np.ndarray) -> np.ndarray:
    """(3, 3) rotation B to W -> (3, 3) rotation FRD to NED: D R_WB D."""
    return FLIP[:, None] * np.asarray(R_WB, dtype=float) * FLIP[None, :]


def yaw_ned_from_yaw_w(yaw_W_rad: float) -> float:
    """Heading about W's z (up, 0 = north, positive towards west) -> NED yaw (positive east).
    The same for yaw rates."""
    return -float(yaw_W_rad)


def yaw_w_from_yaw_ned(yaw_NED_rad: float) -> float:
    """NED yaw (about down, 0 = north, positive east) -> heading about W's z (up).
    The same for yaw rates."""
    return -float(yaw_NED_rad)


def flipped(v: np.ndarray) -> tuple[float, float, float]:
    """The same flip as ned_from_world / frd_from_body, to plain floats (telemetry's hot path)."""
    x, y, z = v.tolist()
    return x, -y, -z


def euler_ned_frd_from_q_wb(q_WB: np.ndarray) -> tuple[float, float, float]:
    """Attitude q_WB -> (roll, pitch, yaw) [rad] of FRD in NED, as ATTITUDE reports it."""
    return euler_from_quaternion(q_ned_frd_from_q_wb(q_WB).tolist())


def euler_from_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Unit [w, x, y, z] -> (roll, pitch, yaw) [rad] with R = Rz(yaw) Ry(pitch) Rx(roll), in plain
    floats (the telemetry hot path). Applied to MAVLink's q it gives ATTITUDE's NED angles."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def wrap_pi(angle_rad: float) -> float:
    """Angle -> the same angle in [-pi, pi)."""
    return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi
