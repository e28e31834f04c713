"""The one conversion between the internal frames and MAVLink's NED/FRD, compiled (numba) so that
the telemetry kernels and Python callers use the same functions.

Internal: world W = x north, y west, z up; body B = x forward, y left, z up.
MAVLink:  local NED = x north, y east, z down; body FRD = x forward, y right, z down.
Both are the same flip D = diag(1, -1, -1) of the internal frames (a rotation by pi about
x), so a vector maps as v_NED = D v_W, v_FRD = D v_B, a rotation as R_NED_FRD = D R_WB D,
and a quaternion [w, x, y, z] as [w, x, -y, -z]. Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)
in both conventions): roll is kept, pitch and yaw change sign. D is its own inverse, so each
conversion back is the same function under its own name.

Arguments are float64 arrays or tuples (numba refuses Python lists).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.rotations import quat_to_rot, wrap_pi  # noqa: F401  (wrap_pi: the frames' callers use it)

_GIMBAL_LOCK_RAD = 1e-3


@njit(cache=True)
def ned_from_world(v_W: np.ndarray) -> np.ndarray:
    """(3,) vector in W (x north, y west, z up) -> (3,) in local NED; also FRD from B, and back."""
    return np.array([v_W[0], -v_W[1], -v_W[2]], dtype=np.float64)


world_from_ned = frd_from_body = body_from_frd = ned_from_world


@njit(cache=True)
def q_ned_frd_from_q_wb(q_WB: np.ndarray) -> np.ndarray:
    """Attitude q_WB [w, x, y, z] (B to W) -> MAVLink's q [w, x, y, z] (FRD to NED), and back."""
    return np.array([q_WB[0], q_WB[1], -q_WB[2], -q_WB[3]], dtype=np.float64)


q_wb_from_q_ned_frd = q_ned_frd_from_q_wb


@njit(cache=True)
def r_ned_frd_from_r_wb(R_WB: np.ndarray) -> np.ndarray:
    """(3, 3) rotation B to W -> (3, 3) rotation FRD to NED: D R_WB D, and back."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = R_WB[i, j] if (i == 0) == (j == 0) else -R_WB[i, j]
    return out


r_wb_from_r_ned_frd = r_ned_frd_from_r_wb


@njit(cache=True)
def euler_ned_frd_from_q_wb(q_WB: np.ndarray) -> tuple[float, float, float]:
    """Attitude q_WB -> (roll, pitch, yaw) [rad] of FRD in NED (R = Rz(yaw) Ry(pitch) Rx(roll)), as
    PX4 reports them in ATTITUDE (matrix::Euler of the rotation): within 1e-3 rad of pitch +-90 deg,
    where only yaw -+ roll is defined, roll is 0."""
    R = r_ned_frd_from_r_wb(quat_to_rot(q_WB))
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(pitch - math.pi / 2) < _GIMBAL_LOCK_RAD:
        return 0.0, pitch, math.atan2(R[1, 2], R[0, 2])
    if abs(pitch + math.pi / 2) < _GIMBAL_LOCK_RAD:
        return 0.0, pitch, math.atan2(-R[1, 2], -R[0, 2])
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


@njit(cache=True)
def yaw_ned_from_yaw_w(yaw_W_rad: float) -> float:
    """Heading about W's z (up, 0 = north, positive towards west) -> NED yaw (positive east), and
    back. The same for yaw rates."""
    return -yaw_W_rad


yaw_w_from_yaw_ned = yaw_ned_from_yaw_w


@njit(cache=True)
def tilt_w_from_tilt_ned(roll_rad: float, pitch_rad: float) -> tuple[float, float]:
    """Roll and pitch of FRD relative to its heading in NED (nose up: pitch > 0) -> of B relative to
    its heading in W (R = Ry(pitch) Rx(roll); nose up: pitch < 0), and back."""
    return roll_rad, -pitch_rad


tilt_ned_from_tilt_w = tilt_w_from_tilt_ned

