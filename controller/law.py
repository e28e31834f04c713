"""The dynamic feedback-linearizing law, eqs (13), (15)-(17), with the null-space term (19).

Pure function of plain values: the dynamic extension w and the commanded tilt angles are
state handed in and out (ControllerState), so the law can be stepped, reset and tested alone.
The accelerations fed back in (15) and (17) come, as the paper suggests below eq (17), from
the control model (7) evaluated on the controller's own w and alpha, unless the measurement
carries measured ones. With model accelerations a constant unmodelled acceleration d turns
into a static error K_1 d / K_3 (the K_1 term cannot see it); measured accelerations put d
inside the loop, where it is rejected. The firmware feeds its IMU's (CTL_ACC_FB).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller import model as cm
from controller import nullspace
from controller.trajectory import ReferenceSample
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel


@dataclass(frozen=True)
class Gains:
    """Gains of eqs (15), (17), (18), (19); defaults are the paper's ((s + 2.5)^3)."""

    k_p1: float = 7.5
    k_p2: float = 18.75
    k_p3: float = 15.62
    k_w1: float = 7.5
    k_w2: float = 18.75
    k_w3: float = 15.62
    k_h: float = 3.0e5
    k_h1: float = 1.0
    k_h2: float = 10.0


@dataclass
class ControllerState:
    """The law's internal state: w (4,) [rad^2/s^2] and commanded tilts alpha (4,) [rad]."""

    w: np.ndarray
    alpha_rad: np.ndarray = field(default_factory=lambda: np.zeros(4))

    @staticmethod
    def hover(model: VehicleModel) -> "ControllerState":
        return ControllerState(w=model.hover_w(), alpha_rad=np.zeros(4))

    def copy(self) -> "ControllerState":
        return ControllerState(self.w.copy(), self.alpha_rad.copy())


@dataclass(frozen=True)
class Measurement:
    """What the law feeds back: the vehicle's position, velocity, attitude and body rates."""

    p_W_m: np.ndarray                           # (3,) [m; W]
    v_W_mps: np.ndarray                         # (3,) [m/s; W]
    R_WB: np.ndarray                            # (3, 3)
    omega_B_radps: np.ndarray                   # (3,) [rad/s; B]
    a_W_mps2: np.ndarray | None = None          # (3,) measured acceleration [m/s^2; W]
    omega_dot_B_radps2: np.ndarray | None = None  # (3,) measured angular acceleration [rad/s^2; B]


@dataclass(frozen=True)
class ControlOutput:
    w_dot: np.ndarray               # (4,) dynamic-extension input [rad^2/s^3]
    tilt_rate_radps: np.ndarray     # (4,) w_alpha, commanded tilt rates [rad/s]
    jerk_ref_W_mps3: np.ndarray     # (3,) pdddot_r of eq (15)
    omega_ddot_ref_radps3: np.ndarray  # (3,) omegaddot_r of eq (17)
    e_p_W_m: np.ndarray             # (3,) p_d - p
    e_R_rad: np.ndarray             # (3,) eq (16)
    H: float                        # eq (18)
    sigma_min_A: float              # smallest singular value of A S (A in the scaled inputs)


def _input_scale(model: VehicleModel) -> np.ndarray:
    """S = diag(w_rest^2 I_4, I_4): (8,), the scale of [w_dot; w_alpha] in the pseudo-inverse."""
    return np.concatenate([np.full(4, model.rotor_speed_rest_radps**2), np.ones(4)])


def orientation_error(R_WB: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """e_R = 1/2 [R_WB^T R_d - R_d^T R_WB]v, eq (16): (3,) [rad]."""
    m = R_WB.T @ R_WD - R_WD.T @ R_WB
    return 0.5 * np.array([m[2, 1], m[0, 2], m[1, 0]])


def compute(model: VehicleModel, gains: Gains, state: ControllerState, meas: Measurement,
            ref: ReferenceSample, torque_disturbance_B_Nm: np.ndarray | None = None) -> ControlOutput:
    """One evaluation of the law (13).

    torque_disturbance_B_Nm: optional feedforward (3,) [N m; B] of the body torques the
    control model (7) neglects, added to its angular acceleration; None is the paper's law.
    """
    a_W, omega_dot_B = cm.accelerations(model, meas.R_WB, state.alpha_rad, state.w)
    i_b_inv = np.linalg.inv(model.I_B_kgm2)
    if torque_disturbance_B_Nm is not None:
        omega_dot_B = omega_dot_B + i_b_inv @ torque_disturbance_B_Nm
    if meas.a_W_mps2 is not None:
        a_W = meas.a_W_mps2
    if meas.omega_dot_B_radps2 is not None:
        omega_dot_B = meas.omega_dot_B_radps2
    e_p = ref.p_W_m - meas.p_W_m
    e_R = orientation_error(meas.R_WB, ref.R_WD)
    jerk_r = (ref.j_W_mps3 + gains.k_p1 * (ref.a_W_mps2 - a_W)             # eq (15)
              + gains.k_p2 * (ref.v_W_mps - meas.v_W_mps) + gains.k_p3 * e_p)
    omega_ddot_r = (ref.omega_ddot_D_radps3 + gains.k_w1 * (ref.omega_dot_D_radps2 - omega_dot_B)   # eq (17)
                    + gains.k_w2 * (ref.omega_D_radps - meas.omega_B_radps) + gains.k_w3 * e_R)
    A = cm.decoupling_matrix(model, meas.R_WB, state.alpha_rad, state.w)
    b = cm.drift(model, meas.R_WB, state.alpha_rad, state.w, meas.omega_B_radps)
    # Eq (13) with the pseudo-inverse taken in scaled inputs (w_dot / w_rest^2, w_alpha): the
    # plain one depends on the units of w and, in rad^2/s^2, buys vertical jerk by tilting the
    # arms 1e10 times more readily than by changing speed, driving the tilts far from zero
    # in hover. A S (S A_s^+) = I and the projector stays a null-space projector of A.
    scale = _input_scale(model)
    A_s = A * scale
    A_s_pinv = A_s.T @ np.linalg.inv(A_s @ A_s.T)       # A has full row rank while every w_i != 0
    z = nullspace.null_space_step(state.w, model, gains.k_h, gains.k_h1, gains.k_h2)
    u = scale * (A_s_pinv @ (np.concatenate([jerk_r, omega_ddot_r]) - b)
                 + (np.eye(8) - A_s_pinv @ A_s) @ (z / scale))                                   # eq (13)
    return ControlOutput(
        w_dot=u[:4], tilt_rate_radps=u[4:], jerk_ref_W_mps3=jerk_r, omega_ddot_ref_radps3=omega_ddot_r,
        e_p_W_m=e_p, e_R_rad=e_R, H=nullspace.cost(state.w, model, gains.k_h1, gains.k_h2),
        sigma_min_A=float(np.linalg.svd(A_s, compute_uv=False)[-1]),
    )


def integrate(state: ControllerState, out: ControlOutput, dt_s: float,
              model: VehicleModel) -> tuple[ControllerState, int]:
    """Advance the dynamic extension and the commanded tilts by one step (explicit Euler).

    Keeps every rotor at or above w_min (Proposition 1: A loses rank when a rotor stops):
    a w_i that would fall below it is held there. Returns the new state and how many were held.
    """
    w = state.w + out.w_dot * dt_s
    w_floor = model.rotor_speed_min_radps**2
    low = np.abs(w) < w_floor
    held = int(low.sum())
    if held:
        w[low] = SPIN_DIRECTION[low] * w_floor
    return ControllerState(w=w, alpha_rad=state.alpha_rad + out.tilt_rate_radps * dt_s), held
