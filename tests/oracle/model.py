"""Oracle of the control model: eqs (7)-(8), the decoupling matrix A and drift b of (11)-(12),
and the body torque the model neglects, written with numpy matrices as the paper prints them.

The old numpy specification (controller/model.py before the compiled rewrite), reading the
vehicle's constants from a MODEL record.
"""

from __future__ import annotations

import numpy as np


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def arm_rotation(i: int, tilt_rad: float) -> np.ndarray:
    """B_R_Pi = Rz((i-1) pi/2) Rx(alpha_i) (i counted from 0 here): (3, 3)."""
    return rot_z(i * np.pi / 2.0) @ rot_x(tilt_rad)


def inertia_B(model) -> np.ndarray:
    """I_B (3, 3) [kg m^2; B]."""
    return np.diag(np.asarray(model["I_B_kgm2"], dtype=float))


def inertia_P(model) -> np.ndarray:
    """I_P (3, 3) [kg m^2; P_i]."""
    return np.diag(np.asarray(model["I_P_kgm2"], dtype=float))


def force_matrix(model, alpha_rad: np.ndarray) -> np.ndarray:
    """F(alpha) of eq (8): (3, 4), body force [N; B] = F @ w."""
    kf = model["k_f_Ns2"]
    s, c = np.sin(alpha_rad), np.cos(alpha_rad)
    return np.array([
        [0.0, -kf * s[1], 0.0, kf * s[3]],
        [-kf * s[0], 0.0, kf * s[2], 0.0],
        [kf * c[0], -kf * c[1], kf * c[2], -kf * c[3]],
    ])


def torque_matrix(model, alpha_rad: np.ndarray) -> np.ndarray:
    """tau(alpha) of eq (8): (3, 4), body torque [N m; B] = tau @ w."""
    kf, km, L = model["k_f_Ns2"], model["k_m_Nms2"], model["arm_length_m"]
    s, c = np.sin(alpha_rad), np.cos(alpha_rad)
    return np.array([
        [0.0, -L * kf * c[1] - km * s[1], 0.0, L * kf * c[3] + km * s[3]],
        [-L * kf * c[0] + km * s[0], 0.0, L * kf * c[2] - km * s[2], 0.0],
        [-L * kf * s[0] - km * c[0], L * kf * s[1] - km * c[1], -L * kf * s[2] - km * c[2], L * kf * s[3] - km * c[3]],
    ])


def jbar(model, alpha_rad: np.ndarray) -> np.ndarray:
    """Jbar_alpha(alpha) = [F; tau] of eq (9): (6, 4)."""
    return np.vstack([force_matrix(model, alpha_rad), torque_matrix(model, alpha_rad)])


def jbar_column_derivatives(model, alpha_rad: np.ndarray) -> np.ndarray:
    """d jbar_i / d alpha_i as the columns of a (6, 4) matrix (column i depends on alpha_i only)."""
    kf, km, L = model["k_f_Ns2"], model["k_m_Nms2"], model["arm_length_m"]
    s, c = np.sin(alpha_rad), np.cos(alpha_rad)
    return np.array([
        [0.0, -kf * c[1], 0.0, kf * c[3]],
        [-kf * c[0], 0.0, kf * c[2], 0.0],
        [-kf * s[0], kf * s[1], -kf * s[2], kf * s[3]],
        [0.0, L * kf * s[1] - km * c[1], 0.0, -L * kf * s[3] + km * c[3]],
        [L * kf * s[0] + km * c[0], 0.0, -L * kf * s[2] - km * c[2], 0.0],
        [-L * kf * c[0] + km * s[0], L * kf * c[1] + km * s[1], -L * kf * c[2] + km * s[2], L * kf * c[3] + km * s[3]],
    ])


def output_jacobian_scale(model, R_WB: np.ndarray) -> np.ndarray:
    """J_R = blockdiag(R_WB / m, I_B^-1) of eq (9): (6, 6)."""
    j_r = np.zeros((6, 6))
    j_r[:3, :3] = R_WB / model["mass_kg"]
    j_r[3:, 3:] = np.linalg.inv(inertia_B(model))
    return j_r


def accelerations(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq (7): (pddot [m/s^2; W], omega_dot [rad/s^2; B])."""
    a_W = R_WB @ (force_matrix(model, alpha_rad) @ w) / model["mass_kg"]
    a_W[2] -= model["gravity_mps2"]
    return a_W, np.linalg.solve(inertia_B(model), torque_matrix(model, alpha_rad) @ w)


def decoupling_matrix(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A(alpha, w) = J_R [Jbar, sum_i d jbar_i/d alpha_i w_i] of eqs (11)-(12): (6, 8)."""
    return output_jacobian_scale(model, R_WB) @ np.hstack([jbar(model, alpha_rad),
                                                           jbar_column_derivatives(model, alpha_rad) * w])


def drift(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray, omega_B_radps: np.ndarray) -> np.ndarray:
    """b of eqs (11)-(12): (6,); d/dt R_WB = R_WB [omega_B]^ gives R_WB (omega_B x F w) / m."""
    b = np.zeros(6)
    b[:3] = R_WB @ np.cross(omega_B_radps, force_matrix(model, alpha_rad) @ w) / model["mass_kg"]
    return b


def neglected_torque(model, omega_B_radps: np.ndarray, omega_dot_B_radps2: np.ndarray, alpha_rad: np.ndarray,
                     tilt_rate_radps: np.ndarray, tilt_accel_radps2: np.ndarray, rotor_speed_radps: np.ndarray,
                     rotor_accel_radps2: np.ndarray) -> np.ndarray:
    """Body torque [N m; B] that eqs (1), (3) contain and eq (7) drops: (3,). The body's gyroscopic
    term and, per propeller group, eq (1) in F_Pi (tilting with the arm, not spinning)."""
    i_b, i_p = inertia_B(model), inertia_P(model)
    e_x = np.array([1.0, 0.0, 0.0])
    torque = -np.cross(omega_B_radps, i_b @ omega_B_radps)
    for i in range(4):
        r_p = arm_rotation(i, alpha_rad[i])
        omega_in_P = r_p.T @ omega_B_radps
        omega_P = omega_in_P + np.array([tilt_rate_radps[i], 0.0, rotor_speed_radps[i]])
        omega_dot_P = (r_p.T @ omega_dot_B_radps2 - tilt_rate_radps[i] * np.cross(e_x, omega_in_P)
                       + np.array([tilt_accel_radps2[i], 0.0, rotor_accel_radps2[i]]))
        frame_rate = omega_in_P + np.array([tilt_rate_radps[i], 0.0, 0.0])
        torque -= r_p @ (i_p @ omega_dot_P + np.cross(frame_rate, i_p @ omega_P))
    return torque
