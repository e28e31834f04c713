"""Rotation helpers: the one place that defines quaternion order and SO(3) maps.

Quaternions are [w, x, y, z] (scalar first), unit norm, and q_WB rotates body-frame
vectors into the world frame: v_W = R(q_WB) @ v_B.
"""

from __future__ import annotations

import math

import numpy as np


def rot_x(angle_rad: float) -> np.ndarray:
    """R_X(angle): (3, 3) rotation about x."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """R_Y(angle): (3, 3) rotation about y."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """R_Z(angle): (3, 3) rotation about z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def hat(v: np.ndarray) -> np.ndarray:
    """[v]^: (3,) -> (3, 3) skew-symmetric matrix with hat(a) @ b == cross(a, b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def hat_squared(v: np.ndarray) -> np.ndarray:
    """[v]^ [v]^ = v v^T - (v . v) I: (3,) -> (3, 3), in plain floats (no small numpy
    operations, which cost 10-20 us each from the cold caches a retarget meets)."""
    x, y, z = (float(c) for c in v)
    return np.array([[-(y * y + z * z), x * y, x * z], [x * y, -(x * x + z * z), y * z],
                     [x * z, y * z, -(x * x + y * y)]])


def vee(m: np.ndarray) -> np.ndarray:
    """[M]v: (3, 3) skew-symmetric -> (3,), the inverse of hat."""
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """exp([phi]^) for a rotation vector phi (3,) [rad] -> (3, 3) rotation (Rodrigues)."""
    # Plain floats, as so3_log: I + a [phi]^ + b [phi]^2, [phi]^2 = phi phi^T - |phi|^2 I.
    x, y, z = np.asarray(phi, dtype=float).tolist()
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    angle = math.sqrt(xx + yy + zz)
    if angle < 1e-9:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(angle) / angle, (1.0 - math.cos(angle)) / angle**2
    return np.array([[1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
                     [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
                     [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)]])


def so3_log(r: np.ndarray) -> np.ndarray:
    """log of a rotation (3, 3) -> rotation vector (3,) [rad], angle in [0, pi]."""
    # Plain floats: a retarget calls this once, and there, with the loop's work between two
    # retargets, numpy's small operations run from cold caches at 10-20 us each.
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(r, dtype=float).tolist()
    cos_angle = min(1.0, max(-1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    angle = math.acos(cos_angle)
    if math.pi - angle < 1e-6:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        b = 0.5 * (np.asarray(r, dtype=float) + np.eye(3))
        axis = b[int(np.argmax(np.diag(b)))]
        axis = axis / np.linalg.norm(axis)
        return axis * angle
    k = 0.5 if angle < 1e-9 else angle / (2.0 * math.sin(angle))
    return np.array([(r21 - r12) * k, (r02 - r20) * k, (r10 - r01) * k])


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (4,) -> rotation matrix (3, 3)."""
    w, x, y, z = np.asarray(q, dtype=float).tolist()      # plain floats: 4x faster arithmetic
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion [w, x, y, z] (4,) with w >= 0 (Shepperd)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(r, dtype=float).tolist()
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return np.array([w / n, x / n, y / n, z / n])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of [w, x, y, z] quaternions: R(a*b) = R(a) @ R(b)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def euler_rpy_to_rot(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Roll/pitch/yaw (the paper's eta, footnote 7) -> R = R_Z(yaw) R_Y(pitch) R_X(roll)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def rot_to_euler_rpy(r: np.ndarray) -> np.ndarray:
    """R = R_Z(yaw) R_Y(pitch) R_X(roll) -> [roll, pitch, yaw] (3,) [rad]."""
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return np.array([roll, pitch, yaw])
