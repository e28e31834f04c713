"""The control model of the paper: eqs (7)-(8) and the decoupling matrix of eqs (11)-(12).

w is the vector of signed squared rotor speeds, w_i = wbar_i |wbar_i| [rad^2/s^2];
alpha the tilt angles [rad]. This is the plain numpy executable specification.
"""

from __future__ import annotations

import numpy as np

from controller.rotations import hat
from controller.vehicle_model import VehicleModel


def force_matrix(model: VehicleModel, alpha_rad: np.ndarray) -> np.ndarray:
    """F(alpha) of eq (8): (3, 4), body force [N; B] = F @ w."""
    kf = model.k_f_Ns2
    s, c = np.sin(alpha_rad), np.cos(alpha_rad)
    return np.array([
        [0.0, -kf * s[1], 0.0, kf * s[3]],
        [-kf * s[0], 0.0, kf * s[2], 0.0],
        [kf * c[0], -kf * c[1], kf * c[2], -kf * c[3]],
    ])


def torque_matrix(model: VehicleModel, alpha_rad: np.ndarray) -> np.ndarray:
    """tau(alpha) of eq (8): (3, 4), body torque [N m; B] = tau @ w."""
    kf, km, L = model.k_f_Ns2, model.k_m_Nms2, model.arm_length_m
    s, c = np.sin(alpha_rad), np.cos(alpha_rad)
    return np.array([
        [0.0, -L * kf * c[1] - km * s[1], 0.0, L * kf * c[3] + km * s[3]],
        [-L * kf * c[0] + km * s[0], 0.0, L * kf * c[2] - km * s[2], 0.0],
        [-L * kf * s[0] - km * c[0], L * kf * s[1] - km * c[1], -L * kf * s[2] - km * c[2], L * kf * s[3] - km * c[3]],
    ])


def jbar(model: VehicleModel, alpha_rad: np.ndarray) -> np.ndarray:
    """Jbar_alpha(alpha) = [F; tau] of eq (9): (6, 4)."""
    return np.vstack([force_matrix(model, alpha_rad), torque_matrix(model, alpha_rad)])


def jbar_column_derivatives(model: VehicleModel, alpha_rad: np.ndarray) -> np.ndarray:
    """d jbar_i / d alpha_i for i = 1..4 as the columns of a (6, 4) matrix (eq (11)).

    Column i of Jbar depends on alpha_i only, so the sum in eq (11) reduces to these.
    """
    kf, km, L = model.k_f_Ns2, model.k_m_Nms2, model.arm_length_m
    s, c = np.sin(alpha_rad), np.cos(alpha_rad)
    return np.array([
        [0.0, -kf * c[1], 0.0, kf * c[3]],
        [-kf * c[0], 0.0, kf * c[2], 0.0],
        [-kf * s[0], kf * s[1], -kf * s[2], kf * s[3]],
        [0.0, L * kf * s[1] - km * c[1], 0.0, -L * kf * s[3] + km * c[3]],
        [L * kf * s[0] + km * c[0], 0.0, -L * kf * s[2] - km * c[2], 0.0],
        [-L * kf * c[0] + km * s[0], L * kf * c[1] + km * s[1], -L * kf * c[2] + km * s[2], L * kf * c[3] + km * s[3]],
    ])


def output_jacobian_scale(model: VehicleModel, R_WB: np.ndarray) -> np.ndarray:
    """J_R = blockdiag(R_WB / m, I_B^-1) of eq (9): (6, 6)."""
    j_r = np.zeros((6, 6))
    j_r[:3, :3] = R_WB / model.mass_kg
    j_r[3:, 3:] = np.linalg.inv(model.I_B_kgm2)
    return j_r


def accelerations(model: VehicleModel, R_WB: np.ndarray, alpha_rad: np.ndarray,
                  w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq (7): (pddot [m/s^2; W], omega_dot [rad/s^2; B]) predicted by the control model."""
    a_W = R_WB @ (force_matrix(model, alpha_rad) @ w) / model.mass_kg
    a_W[2] -= model.gravity_mps2
    omega_dot_B = np.linalg.solve(model.I_B_kgm2, torque_matrix(model, alpha_rad) @ w)
    return a_W, omega_dot_B


def decoupling_matrix(model: VehicleModel, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A(alpha, w) = J_R [Jbar, sum_i d jbar_i/d alpha w_i] of eqs (11)-(12): (6, 8)."""
    j_alpha_prime = np.hstack([jbar(model, alpha_rad), jbar_column_derivatives(model, alpha_rad) * w])
    return output_jacobian_scale(model, R_WB) @ j_alpha_prime


def drift(model: VehicleModel, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray,
          omega_B_radps: np.ndarray) -> np.ndarray:
    """b(alpha, w, omega_B) of eqs (11)-(12): (6,).

    The time derivative of R_WB in eq (9) is R_WB [omega_B]^, so the drift of the
    translational jerk is R_WB [omega_B]^ F(alpha) w / m; the rotational part has none.
    """
    b = np.zeros(6)
    b[:3] = R_WB @ hat(omega_B_radps) @ force_matrix(model, alpha_rad) @ w / model.mass_kg
    return b


_E_X = np.array([1.0, 0.0, 0.0])
_R_Z_ARMS = [np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
             for a in (0.0, np.pi / 2.0, np.pi, 3.0 * np.pi / 2.0)]


def neglected_torque(model: VehicleModel, omega_B_radps: np.ndarray, omega_dot_B_radps2: np.ndarray,
                     alpha_rad: np.ndarray, tilt_rate_radps: np.ndarray, tilt_accel_radps2: np.ndarray,
                     rotor_speed_radps: np.ndarray, rotor_accel_radps2: np.ndarray) -> np.ndarray:
    """Body torque [N m; B] that eqs (1), (3) contain and the control model (7) drops: (3,).

    The body's own gyroscopic term, the propeller groups' inertial, gyroscopic and reaction
    torques, and their added inertia acting on omega_dot. Everything is known to the
    firmware from w, alpha and their rates, so it can be fed forward (CTL_COMP).
    """
    torque = -np.cross(omega_B_radps, model.I_B_kgm2 @ omega_B_radps)
    for i in range(4):
        r_p = _R_Z_ARMS[i] @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(alpha_rad[i]), -np.sin(alpha_rad[i])],
                                       [0.0, np.sin(alpha_rad[i]), np.cos(alpha_rad[i])]])
        omega_in_P = r_p.T @ omega_B_radps
        omega_P = omega_in_P + np.array([tilt_rate_radps[i], 0.0, rotor_speed_radps[i]])
        omega_dot_P = (r_p.T @ omega_dot_B_radps2 - tilt_rate_radps[i] * np.cross(_E_X, omega_in_P)
                       + np.array([tilt_accel_radps2[i], 0.0, rotor_accel_radps2[i]]))
        frame_rate = omega_in_P + np.array([tilt_rate_radps[i], 0.0, 0.0])
        torque -= r_p @ (model.I_P_kgm2 @ omega_dot_P + np.cross(frame_rate, model.I_P_kgm2 @ omega_P))
    return torque
