"""The simulated vehicle: the paper's full multi-body model, eqs (1)-(6), and a ground plane.

Five rigid bodies: the body B and four propeller groups P_i (tilt arm + spinning propeller,
inertia I_P). The actuator models supply the propeller groups' relative motion (tilt angle,
rate and acceleration; rotor speed and acceleration); the plant computes thrust (4), drag
torque (2), and the groups' inertial, gyroscopic and reaction torques (1), (3) that the
control model (7) neglects. Fixed-step RK4 on (p, v, q, omega), the quaternion renormalised
each step so the attitude stays on SO(3). This is the plain numpy specification.

Thrust sign: eq (4) is written for a propeller spinning about +Z_P; the columns of F(alpha)
in eq (8) show that propellers 2 and 4 spin the other way with mirrored blades, so here
T_i = s_i k_f wbar_i |wbar_i| with s = SPIN_DIRECTION: every propeller pushes along +Z_P.

Gyroscopic term: eq (1) as printed, omega_P x I_P omega_P, is Euler's equation in a frame
that spins with the propeller. F_Pi tilts with the arm but does not spin, so its rate is
omega_P - [0, 0, wbar]; with it (and an axisymmetric propeller, I_Px = I_Py, so that I_P is
constant in F_Pi) the total angular momentum is conserved in free flight, which the printed
form violates by about I_Px wbar |omega| (0.01 N m per propeller at 1 rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.rotations import quat_multiply, quat_to_rot, rot_x, rot_z
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel

E_X = np.array([1.0, 0.0, 0.0])


@dataclass
class PlantState:
    """Rigid-body state of B."""

    p_W_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_W_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q_WB: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    omega_B_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> "PlantState":
        return PlantState(self.p_W_m.copy(), self.v_W_mps.copy(), self.q_WB.copy(), self.omega_B_radps.copy())


@dataclass
class PropellerInputs:
    """Relative motion of the propeller groups, from the actuator models (held over a step)."""

    rotor_speed_radps: np.ndarray = field(default_factory=lambda: np.zeros(4))    # wbar_i, signed
    rotor_accel_radps2: np.ndarray = field(default_factory=lambda: np.zeros(4))
    tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(4))             # alpha_i
    tilt_rate_radps: np.ndarray = field(default_factory=lambda: np.zeros(4))
    tilt_accel_radps2: np.ndarray = field(default_factory=lambda: np.zeros(4))
    thrust_scale: np.ndarray = field(default_factory=lambda: np.ones(4))          # propeller damage


def arm_geometry(model: VehicleModel) -> tuple[np.ndarray, np.ndarray]:
    """(Rz((i-1) pi/2) stacked (4, 3, 3), O_Pi stacked (4, 3) [m; B])."""
    r_z = np.array([rot_z(i * math.pi / 2.0) for i in range(4)])
    origins = np.array([r @ np.array([model.arm_length_m, 0.0, 0.0]) for r in r_z])
    return r_z, origins


class Plant:
    """The multi-body model of eqs (1)-(6) with an optional ground plane at z = 0."""

    def __init__(self, model: VehicleModel, state: PlantState | None = None, ground: bool = True) -> None:
        self.model = model
        self.state = state or PlantState()
        self.ground = ground
        self._r_z, self._origins = arm_geometry(model)
        self.on_ground = ground and self.state.p_W_m[2] <= 0.0
        self.a_W_mps2 = np.zeros(3)
        self.specific_force_B_mps2 = quat_to_rot(self.state.q_WB).T @ np.array([0.0, 0.0, model.gravity_mps2])

    def propeller_rotations(self, tilt_rad: np.ndarray) -> np.ndarray:
        """B_R_Pi = Rz((i-1) pi/2) Rx(alpha_i): (4, 3, 3)."""
        return np.array([self._r_z[i] @ rot_x(tilt_rad[i]) for i in range(4)])

    def wrench(self, inputs: PropellerInputs) -> tuple[np.ndarray, np.ndarray]:
        """Thrust force [N; B] and the moment of the thrusts tau_B [N m; B], eqs (4)-(5)."""
        r_p = self.propeller_rotations(inputs.tilt_rad)
        wbar = inputs.rotor_speed_radps
        thrust_N = SPIN_DIRECTION * inputs.thrust_scale * self.model.k_f_Ns2 * wbar * np.abs(wbar)   # eq (4)
        forces_B = r_p[:, :, 2] * thrust_N[:, None]
        return forces_B.sum(axis=0), np.cross(self._origins, forces_B).sum(axis=0)                    # eq (5)

    def derivatives(self, state: PlantState, inputs: PropellerInputs) -> tuple[np.ndarray, ...]:
        """(p_dot, v_dot, q_dot, omega_dot) of eqs (1), (3), (6)."""
        m = self.model
        R_WB = quat_to_rot(state.q_WB)
        omega = state.omega_B_radps
        r_p = self.propeller_rotations(inputs.tilt_rad)
        force_B, tau_B = self.wrench(inputs)
        inertia_total = m.I_B_kgm2.copy()
        torque = tau_B - np.cross(omega, m.I_B_kgm2 @ omega)
        for i in range(4):
            omega_in_P = r_p[i].T @ omega
            omega_P = omega_in_P + np.array([inputs.tilt_rate_radps[i], 0.0, inputs.rotor_speed_radps[i]])
            # d/dt(B_R_Pi^T) omega_B = -[alpha_dot e_x]^ B_R_Pi^T omega_B, plus the relative accelerations.
            omega_dot_P_rest = (-inputs.tilt_rate_radps[i] * np.cross(E_X, omega_in_P)
                                + np.array([inputs.tilt_accel_radps2[i], 0.0, inputs.rotor_accel_radps2[i]]))
            tau_ext = np.array([0.0, 0.0, -m.k_m_Nms2 * omega_P[2] * abs(omega_P[2])])                 # eq (2)
            # Eq (1) in F_Pi, which tilts with the arm but does not spin with the propeller:
            # the gyroscopic term uses the frame's own rate (omega_P without the spin).
            frame_rate = omega_in_P + np.array([inputs.tilt_rate_radps[i], 0.0, 0.0])
            tau_P_rest = m.I_P_kgm2 @ omega_dot_P_rest + np.cross(frame_rate, m.I_P_kgm2 @ omega_P) - tau_ext
            torque -= r_p[i] @ tau_P_rest
            inertia_total += r_p[i] @ m.I_P_kgm2 @ r_p[i].T
        omega_dot = np.linalg.solve(inertia_total, torque)                                            # eq (3)
        v_dot = R_WB @ force_B / m.mass_kg - np.array([0.0, 0.0, m.gravity_mps2])                    # eq (6)
        q_dot = 0.5 * quat_multiply(state.q_WB, np.array([0.0, omega[0], omega[1], omega[2]]))
        return state.v_W_mps.copy(), v_dot, q_dot, omega_dot

    def step(self, inputs: PropellerInputs, dt_s: float) -> PlantState:
        """Advance by dt_s with the inputs held (classic RK4), then apply the ground."""
        s0 = self.state

        def shifted(k, h):
            return PlantState(s0.p_W_m + h * k[0], s0.v_W_mps + h * k[1], s0.q_WB + h * k[2],
                              s0.omega_B_radps + h * k[3])

        k1 = self.derivatives(s0, inputs)
        k2 = self.derivatives(shifted(k1, 0.5 * dt_s), inputs)
        k3 = self.derivatives(shifted(k2, 0.5 * dt_s), inputs)
        k4 = self.derivatives(shifted(k3, dt_s), inputs)
        incr = [(a + 2.0 * b + 2.0 * c + d) * (dt_s / 6.0) for a, b, c, d in zip(k1, k2, k3, k4)]
        new = PlantState(s0.p_W_m + incr[0], s0.v_W_mps + incr[1], s0.q_WB + incr[2], s0.omega_B_radps + incr[3])
        new.q_WB /= np.linalg.norm(new.q_WB)
        self.a_W_mps2 = k1[1]
        if self.ground:
            self._apply_ground(s0, new, inputs)
        R_WB = quat_to_rot(new.q_WB)
        self.specific_force_B_mps2 = R_WB.T @ (self.a_W_mps2 + np.array([0.0, 0.0, self.model.gravity_mps2]))
        self.state = new
        return new

    def _apply_ground(self, before: PlantState, state: PlantState, inputs: PropellerInputs) -> None:
        """A rigid, level ground at z = 0: the vehicle rests on it until thrust carries it."""
        if state.p_W_m[2] > 0.0:
            self.on_ground = False
            return
        force_B, _ = self.wrench(inputs)
        lift_N = (quat_to_rot(state.q_WB) @ force_B)[2]
        state.p_W_m[2] = 0.0
        state.v_W_mps[2] = max(state.v_W_mps[2], 0.0)
        if lift_N < self.model.mass_kg * self.model.gravity_mps2:
            # Resting: friction holds it, and the landing gear levels it (yaw kept).
            w, x, y, z = state.q_WB
            yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            state.q_WB[:] = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
            state.p_W_m[:2] = before.p_W_m[:2]
            state.v_W_mps[:] = 0.0
            state.omega_B_radps[:] = 0.0
            self.a_W_mps2 = np.zeros(3)
            self.on_ground = True
