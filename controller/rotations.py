"""Rotation helpers: the one place that defines quaternion order and the SO(3) maps.

Quaternions are [w, x, y, z] (scalar first), unit norm, and q_WB rotates body-frame vectors
into the world frame: v_W = R(q_WB) @ v_B. Every function is compiled by numba as written
(plain Python under NUMBA_DISABLE_JIT=1) and takes float64 arrays; the *_into forms write into
an array the caller owns, so that the loop allocates nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def hat(v: np.ndarray) -> np.ndarray:
    """[v]^: (3,) -> (3, 3) skew-symmetric matrix with hat(a) @ b == cross(a, b)."""
    m = np.zeros((3, 3))
    m[0, 1], m[0, 2], m[1, 2] = -v[2], v[1], -v[0]
    m[1, 0], m[2, 0], m[2, 1] = v[2], -v[1], v[0]
    return m


@njit(cache=True)
def vee(m: np.ndarray) -> np.ndarray:
    """[M]v: (3, 3) skew-symmetric -> (3,), the inverse of hat."""
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


@njit(cache=True)
def rot_x(angle_rad: float) -> np.ndarray:
    """R_X(angle): (3, 3) rotation about x."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@njit(cache=True)
def rot_y(angle_rad: float) -> np.ndarray:
    """R_Y(angle): (3, 3) rotation about y."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@njit(cache=True)
def rot_z(angle_rad: float) -> np.ndarray:
    """R_Z(angle): (3, 3) rotation about z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True)
def so3_exp(phi: np.ndarray) -> np.ndarray:
    """exp([phi]^) for a rotation vector phi (3,) [rad] -> (3, 3) rotation (Rodrigues):
    I + a [phi]^ + b [phi]^2 with [phi]^2 = phi phi^T - |phi|^2 I."""
    x, y, z = phi[0], phi[1], phi[2]
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    angle = math.sqrt(xx + yy + zz)
    if angle < 1e-9:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(angle) / angle, (1.0 - math.cos(angle)) / (angle * angle)
    return np.array([[1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
                     [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
                     [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)]])


@njit(cache=True)
def so3_log(r: np.ndarray) -> np.ndarray:
    """log of a rotation (3, 3) -> rotation vector (3,) [rad], angle in [0, pi].

    The angle is atan2(|v|, (tr R - 1) / 2) with v = vee(R - R^T) / 2 = sin(angle) u, accurate at
    every angle (acos of the trace loses half the digits near 0 and pi). Beyond pi/2 the axis
    comes from the symmetric part, (R + R^T) / 2 - cos(angle) I = (1 - cos(angle)) u u^T, whose
    error does not grow near pi as v's does; v gives its sign."""
    vx, vy, vz = 0.5 * (r[2, 1] - r[1, 2]), 0.5 * (r[0, 2] - r[2, 0]), 0.5 * (r[1, 0] - r[0, 1])
    sin_angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    cos_angle = 0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0)
    angle = math.atan2(sin_angle, cos_angle)
    if cos_angle >= 0.0:
        k = 1.0 + angle * angle / 6.0 if sin_angle < 1e-8 else angle / sin_angle
        return np.array([vx * k, vy * k, vz * k])
    m = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            m[i, j] = (0.5 * (r[i, j] + r[j, i]) - (cos_angle if i == j else 0.0)) / (1.0 - cos_angle)
    k = 0
    for i in range(1, 3):
        if m[i, i] > m[k, k]:
            k = i
    u_k = math.sqrt(max(m[k, k], 0.0))
    axis = np.array([m[k, 0] / u_k, m[k, 1] / u_k, m[k, 2] / u_k])
    axis[k] = u_k
    if axis[0] * vx + axis[1] * vy + axis[2] * vz < 0.0:
        axis = -axis
    return axis * (angle / math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2))


@njit(cache=True)
def quat_to_rot_rows(q: np.ndarray) -> tuple:
    """Unit quaternion [w, x, y, z] (4,) -> its rotation matrix as 9 floats, row-major (no array:
    what the tick uses, where an array would be allocated)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
            2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
            2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


@njit(cache=True)
def quat_to_rot_into(q: np.ndarray, r: np.ndarray) -> None:
    """Unit quaternion [w, x, y, z] (4,) -> its rotation matrix, written into r (3, 3)."""
    m = quat_to_rot_rows(q)
    r[0, 0], r[0, 1], r[0, 2] = m[0], m[1], m[2]
    r[1, 0], r[1, 1], r[1, 2] = m[3], m[4], m[5]
    r[2, 0], r[2, 1], r[2, 2] = m[6], m[7], m[8]


@njit(cache=True)
def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (4,) -> rotation matrix (3, 3)."""
    r = np.empty((3, 3))
    quat_to_rot_into(q, r)
    return r


@njit(cache=True)
def rot_to_quat_into(r: np.ndarray, q: np.ndarray) -> None:
    """Rotation matrix (3, 3) -> unit quaternion [w, x, y, z] with w >= 0 (Shepperd), into q (4,)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


@njit(cache=True)
def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion [w, x, y, z] (4,) with w >= 0."""
    q = np.empty(4)
    rot_to_quat_into(r, q)
    return q


@njit(cache=True)
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of [w, x, y, z] quaternions: R(a*b) = R(a) @ R(b)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


@njit(cache=True)
def euler_rpy_to_rot(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Roll/pitch/yaw (the paper's eta, footnote 7) -> R = R_Z(yaw) R_Y(pitch) R_X(roll)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


@njit(cache=True)
def rot_to_euler_rpy(r: np.ndarray) -> np.ndarray:
    """R = R_Z(yaw) R_Y(pitch) R_X(roll) -> [roll, pitch, yaw] (3,) [rad]."""
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    return np.array([math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])])


@njit(cache=True)
def tilt_angle(q: np.ndarray) -> float:
    """Angle between the body's z axis and the world's (up) [rad] of attitude q [w, x, y, z]."""
    return math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]))))


@njit(cache=True)
def wrap_pi(angle_rad: float) -> float:
    """Angle -> the same angle in [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
