"""Oracle of the simulated vehicle in the air: the multi-body model of eqs (1)-(6) (body B and four
propeller groups P_i, with thrust (4), drag torque (2) and the groups' inertial, gyroscopic and
reaction torques) and one classic RK4 step with the quaternion renormalised; and the landing
gear's contact with the ground as forces.

The old numpy specification (firmware_sim/plant.py's Plant before the compiled rewrite). The
state is x = [p (3) m; W, v (3) m/s; W, q_WB (4) [w, x, y, z], omega (3) rad/s; B]; the propeller
inputs `props` are a dict of (4,) arrays keyed by the field names of firmware_sim.plant.PROPELLERS.
"""

from __future__ import annotations

import numpy as np

from oracle.model import arm_rotation, inertia_B, inertia_P

SPIN_DIRECTION = np.array([1.0, -1.0, 1.0, -1.0])


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def propeller_rotations(props: dict) -> list[np.ndarray]:
    return [arm_rotation(i, props["tilt_rad"][i]) for i in range(4)]


def arm_origins(model) -> np.ndarray:
    """O_Pi (4, 3) [m; B]: Rz((i-1) pi/2) [L, 0, 0]."""
    angles = np.arange(4) * np.pi / 2.0
    return model["arm_length_m"] * np.column_stack([np.cos(angles), np.sin(angles), np.zeros(4)])


def total_inertia(model, props: dict) -> np.ndarray:
    """I_B + sum_i B_R_Pi I_P B_R_Pi^T (3, 3), the inertia of eq (3)."""
    return inertia_B(model) + sum(r @ inertia_P(model) @ r.T for r in propeller_rotations(props))


def wrench(model, props: dict) -> tuple[np.ndarray, np.ndarray]:
    """Thrust force [N; B] and its moment tau_B [N m; B], eqs (4)-(5)."""
    wbar = props["rotor_speed_radps"]
    thrust_N = SPIN_DIRECTION * props["thrust_scale"] * model["k_f_Ns2"] * wbar * np.abs(wbar)
    forces_B = np.array([r[:, 2] for r in propeller_rotations(props)]) * thrust_N[:, None]
    return forces_B.sum(axis=0), np.cross(arm_origins(model), forces_B).sum(axis=0)


def contact(feet_B_m: np.ndarray, z_ground_m: float, stiffness: float, damping: float, friction: float,
            slip_speed_mps: float, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gear's contact: (force (3) [N; W], torque about the centre (3) [N m; B]) of spring-damper
    feet (4, 3) [m; B] on a level plane, with regularised Coulomb friction."""
    p, v, R, omega = x[0:3], x[3:6], quat_to_rot(x[6:10]), x[10:13]
    force_W, torque_B = np.zeros(3), np.zeros(3)
    for foot_B in feet_B_m:
        depth = z_ground_m - (p + R @ foot_B)[2]
        if depth <= 0.0:
            continue
        v_foot = v + R @ np.cross(omega, foot_B)
        normal = max(stiffness * depth - damping * v_foot[2], 0.0)
        tangential = -friction * normal * v_foot[:2] / np.sqrt(v_foot[:2] @ v_foot[:2] + slip_speed_mps ** 2)
        f_W = np.array([*tangential, normal])
        force_W += f_W
        torque_B += np.cross(foot_B, R.T @ f_W)
    return force_W, torque_B


def derivatives(model, props: dict, x: np.ndarray, contact_wrench=(np.zeros(3), np.zeros(3))) -> np.ndarray:
    """dx/dt (13,) of eqs (1), (3), (6), the propellers' motion held, with a contact force [N; W]
    and torque [N m; B]."""
    i_b, i_p = inertia_B(model), inertia_P(model)
    e_x = np.array([1.0, 0.0, 0.0])
    v, q, omega = x[3:6], x[6:10], x[10:13]
    force_B, tau_B = wrench(model, props)
    torque = tau_B - np.cross(omega, i_b @ omega) + contact_wrench[1]
    for i, r_p in enumerate(propeller_rotations(props)):
        tilt_rate = props["tilt_rate_radps"][i]
        omega_in_P = r_p.T @ omega
        omega_P = omega_in_P + np.array([tilt_rate, 0.0, props["rotor_speed_radps"][i]])
        # omega_P dot without its omega_B dot part (which goes into the total inertia).
        omega_dot_P_rest = (-tilt_rate * np.cross(e_x, omega_in_P)
                            + np.array([props["tilt_accel_radps2"][i], 0.0, props["rotor_accel_radps2"][i]]))
        tau_ext = np.array([0.0, 0.0, -model["k_m_Nms2"] * omega_P[2] * abs(omega_P[2])])         # eq (2)
        frame_rate = omega_in_P + np.array([tilt_rate, 0.0, 0.0])
        torque -= r_p @ (i_p @ omega_dot_P_rest + np.cross(frame_rate, i_p @ omega_P) - tau_ext)
    omega_dot = np.linalg.solve(total_inertia(model, props), torque)                              # eq (3)
    v_dot = ((quat_to_rot(q) @ force_B + contact_wrench[0]) / model["mass_kg"]
             - np.array([0.0, 0.0, model["gravity_mps2"]]))                                        # eq (6)
    q_dot = 0.5 * quat_multiply(q, np.concatenate([[0.0], omega]))
    return np.concatenate([v, v_dot, q_dot, omega_dot])


def step(model, props: dict, x: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One RK4 step: (x after it, a_W at its start [m/s^2; W], the specific force after it [m/s^2; B])."""
    k1 = derivatives(model, props, x)
    k2 = derivatives(model, props, x + 0.5 * dt_s * k1)
    k3 = derivatives(model, props, x + 0.5 * dt_s * k2)
    k4 = derivatives(model, props, x + dt_s * k3)
    new = x + (k1 + 2.0 * k2 + 2.0 * k3 + k4) * (dt_s / 6.0)
    new[6:10] /= np.linalg.norm(new[6:10])
    a_W = k1[3:6]
    return new, a_W, quat_to_rot(new[6:10]).T @ (a_W + np.array([0.0, 0.0, model["gravity_mps2"]]))
