"""The control model of the paper: eqs (7)-(8), the decoupling matrix and drift of eqs (11)-(12),
and the torques the model neglects (for the CTL_COMP feedforward).

w is the vector of signed squared rotor speeds, w_i = wbar_i |wbar_i| [rad^2/s^2]; alpha the
tilt angles [rad]; model a MODEL record (controller.vehicle_model). Column i of Jbar = [F; tau]
depends on alpha_i only, which is what the closed forms here use.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def propeller_columns(i: int, s: float, c: float, kf: float, km: float, arm: float):
    """Column i of Jbar = [F(alpha); tau(alpha)] (eq (8)) and of d jbar_i / d alpha_i (eq (11)),
    each as 6 floats [force (3) N; torque (3) N m] per unit w_i, at s = sin(alpha_i), c = cos(alpha_i)."""
    if i == 0:
        return ((0.0, -kf * s, kf * c, 0.0, -arm * kf * c + km * s, -arm * kf * s - km * c),
                (0.0, -kf * c, -kf * s, 0.0, arm * kf * s + km * c, -arm * kf * c + km * s))
    if i == 1:
        return ((-kf * s, 0.0, -kf * c, -arm * kf * c - km * s, 0.0, arm * kf * s - km * c),
                (-kf * c, 0.0, kf * s, arm * kf * s - km * c, 0.0, arm * kf * c + km * s))
    if i == 2:
        return ((0.0, kf * s, kf * c, 0.0, arm * kf * c - km * s, -arm * kf * s - km * c),
                (0.0, kf * c, -kf * s, 0.0, -arm * kf * s - km * c, -arm * kf * c + km * s))
    return ((kf * s, 0.0, -kf * c, arm * kf * c + km * s, 0.0, arm * kf * s - km * c),
            (kf * c, 0.0, kf * s, -arm * kf * s + km * c, 0.0, arm * kf * c + km * s))


@njit(cache=True)
def jbar(model, alpha_rad: np.ndarray) -> np.ndarray:
    """Jbar(alpha) = [F; tau] of eqs (8)-(9): (6, 4); body force [N; B] and torque [N m; B] per w."""
    out = np.empty((6, 4))
    for i in range(4):
        column, _ = propeller_columns(i, math.sin(alpha_rad[i]), math.cos(alpha_rad[i]), model["k_f_Ns2"],
                                      model["k_m_Nms2"], model["arm_length_m"])
        for r in range(6):
            out[r, i] = column[r]
    return out


@njit(cache=True)
def jbar_column_derivatives(model, alpha_rad: np.ndarray) -> np.ndarray:
    """d jbar_i / d alpha_i for i = 1..4 as the columns of a (6, 4) matrix (eq (11))."""
    out = np.empty((6, 4))
    for i in range(4):
        _, column = propeller_columns(i, math.sin(alpha_rad[i]), math.cos(alpha_rad[i]), model["k_f_Ns2"],
                                      model["k_m_Nms2"], model["arm_length_m"])
        for r in range(6):
            out[r, i] = column[r]
    return out


@njit(cache=True)
def body_wrench(model, alpha_rad: np.ndarray, w: np.ndarray) -> tuple:
    """Jbar(alpha) w: (force (3) [N; B], torque (3) [N m; B]) as 6 floats, eq (8)."""
    f0 = f1 = f2 = t0 = t1 = t2 = 0.0
    for i in range(4):
        jb, _ = propeller_columns(i, math.sin(alpha_rad[i]), math.cos(alpha_rad[i]), model["k_f_Ns2"],
                                  model["k_m_Nms2"], model["arm_length_m"])
        f0 += jb[0] * w[i]
        f1 += jb[1] * w[i]
        f2 += jb[2] * w[i]
        t0 += jb[3] * w[i]
        t1 += jb[4] * w[i]
        t2 += jb[5] * w[i]
    return f0, f1, f2, t0, t1, t2


@njit(cache=True)
def accelerations(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray) -> tuple:
    """Eq (7): (pddot (3) [m/s^2; W], omega_dot (3) [rad/s^2; B]) the control model predicts."""
    f0, f1, f2, t0, t1, t2 = body_wrench(model, alpha_rad, w)
    m, i_b = model["mass_kg"], model["I_B_kgm2"]
    a = ((R_WB[0, 0] * f0 + R_WB[0, 1] * f1 + R_WB[0, 2] * f2) / m,
         (R_WB[1, 0] * f0 + R_WB[1, 1] * f1 + R_WB[1, 2] * f2) / m,
         (R_WB[2, 0] * f0 + R_WB[2, 1] * f1 + R_WB[2, 2] * f2) / m - model["gravity_mps2"])
    return a, (t0 / i_b[0], t1 / i_b[1], t2 / i_b[2])


@njit(cache=True)
def decoupling_matrix(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A(alpha, w) = J_R [Jbar, sum_i d jbar_i/d alpha_i w_i] of eqs (11)-(12), J_R =
    blockdiag(R_WB / m, I_B^-1): (6, 8), jerk and angular jerk per [w_dot; tilt rate]."""
    a = np.zeros((6, 8))
    m, i_b = model["mass_kg"], model["I_B_kgm2"]
    for i in range(4):
        jb, dj = propeller_columns(i, math.sin(alpha_rad[i]), math.cos(alpha_rad[i]), model["k_f_Ns2"],
                                   model["k_m_Nms2"], model["arm_length_m"])
        for col, v, scale in ((i, jb, 1.0), (4 + i, dj, w[i])):
            for r in range(3):
                a[r, col] = (R_WB[r, 0] * v[0] + R_WB[r, 1] * v[1] + R_WB[r, 2] * v[2]) * scale / m
                a[3 + r, col] = v[3 + r] * scale / i_b[r]
    return a


@njit(cache=True)
def drift(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray, omega_B_radps: np.ndarray) -> np.ndarray:
    """b(alpha, w, omega_B) of eqs (11)-(12): (6,). The time derivative of R_WB in eq (9) is
    R_WB [omega_B]^, so the translational jerk drifts by R_WB [omega_B]^ F(alpha) w / m."""
    f0, f1, f2, _, _, _ = body_wrench(model, alpha_rad, w)
    o = omega_B_radps
    c0, c1, c2 = o[1] * f2 - o[2] * f1, o[2] * f0 - o[0] * f2, o[0] * f1 - o[1] * f0
    b = np.zeros(6)
    for r in range(3):
        b[r] = (R_WB[r, 0] * c0 + R_WB[r, 1] * c1 + R_WB[r, 2] * c2) / model["mass_kg"]
    return b


@njit(cache=True)
def arm_rotation(i: int, tilt_rad: float) -> tuple:
    """B_R_Pi = Rz((i-1) pi/2) Rx(alpha_i) (propeller i sits at Rz((i-1) pi/2) [L, 0, 0]), row-major."""
    cz, sz = (1.0, 0.0) if i == 0 else (0.0, 1.0) if i == 1 else (-1.0, 0.0) if i == 2 else (0.0, -1.0)
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    return (cz, -sz * c, sz * s, sz, cz * c, -cz * s, 0.0, s, c)


@njit(cache=True)
def neglected_torque(model, omega_B: np.ndarray, omega_dot_B: tuple, alpha_rad: np.ndarray,
                     tilt_rate_radps: np.ndarray, tilt_accel_radps2: np.ndarray, rotor_speed_radps: np.ndarray,
                     rotor_accel_radps2: np.ndarray) -> tuple:
    """Body torque [N m; B] that eqs (1), (3) contain and the control model (7) drops, 3 floats:
    the body's gyroscopic term and the propeller groups' inertial, gyroscopic and reaction
    torques, all known to the firmware from w, alpha and their rates (CTL_COMP feeds it forward).
    Eq (1) is taken in F_Pi, which tilts with the arm but does not spin (firmware_sim.plant)."""
    i_b, i_p = model["I_B_kgm2"], model["I_P_kgm2"]
    w0, w1, w2 = omega_B[0], omega_B[1], omega_B[2]
    wd0, wd1, wd2 = omega_dot_B
    tq0 = -(w1 * i_b[2] * w2 - w2 * i_b[1] * w1)
    tq1 = -(w2 * i_b[0] * w0 - w0 * i_b[2] * w2)
    tq2 = -(w0 * i_b[1] * w1 - w1 * i_b[0] * w0)
    for i in range(4):
        rp = arm_rotation(i, alpha_rad[i])
        tilt_rate = tilt_rate_radps[i]
        v0 = rp[0] * w0 + rp[3] * w1 + rp[6] * w2                  # B_R_Pi^T omega_B
        v1 = rp[1] * w0 + rp[4] * w1 + rp[7] * w2
        v2 = rp[2] * w0 + rp[5] * w1 + rp[8] * w2
        op0, op1, op2 = v0 + tilt_rate, v1, v2 + rotor_speed_radps[i]       # omega_P
        od0 = rp[0] * wd0 + rp[3] * wd1 + rp[6] * wd2 + tilt_accel_radps2[i]   # omega_P dot
        od1 = rp[1] * wd0 + rp[4] * wd1 + rp[7] * wd2 + tilt_rate * v2
        od2 = rp[2] * wd0 + rp[5] * wd1 + rp[8] * wd2 - tilt_rate * v1 + rotor_accel_radps2[i]
        h0, h1, h2 = i_p[0] * op0, i_p[1] * op1, i_p[2] * op2
        r0 = i_p[0] * od0 + (op1 * h2 - v2 * h1)                    # the frame's rate (op0, op1, v2) x I_P omega_P
        r1 = i_p[1] * od1 + (v2 * h0 - op0 * h2)
        r2 = i_p[2] * od2 + (op0 * h1 - op1 * h0)
        tq0 -= rp[0] * r0 + rp[1] * r1 + rp[2] * r2
        tq1 -= rp[3] * r0 + rp[4] * r1 + rp[5] * r2
        tq2 -= rp[6] * r0 + rp[7] * r1 + rp[8] * r2
    return tq0, tq1, tq2
