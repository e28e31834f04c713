"""Oracle of the law: eqs (15)-(17) with the SO(3) error (16), the inversion (13) with the
null-space term (19) through an explicit pseudo-inverse A_s^T (A_s A_s^T)^-1 of the scaled
decoupling matrix A_s = A S, S = diag(w_rest^2 I_4, I_4), the CTL_COMP feedforward of the
neglected torque, and the Euler step of the dynamic extension.

The old numpy specification (controller/law.py and controller/feedforward.py before the compiled
rewrite). The state estimate `est` and the reference `ref` are dicts of arrays keyed by the
field names of controller.law.ESTIMATE and controller.reference_eval.REFERENCE.
"""

from __future__ import annotations

import numpy as np

from oracle import model as om
from oracle import nullspace as on

SPIN_DIRECTION = np.array([1.0, -1.0, 1.0, -1.0])


def input_scale(model) -> np.ndarray:
    """S = diag(w_rest^2 I_4, I_4) as (8,)."""
    return np.concatenate([np.full(4, model["rotor_speed_rest_radps"] ** 2), np.ones(4)])


def orientation_error(R_WB: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """e_R = 1/2 [R_WB^T R_d - R_d^T R_WB]v, eq (16)."""
    m = R_WB.T @ R_WD - R_WD.T @ R_WB
    return 0.5 * np.array([m[2, 1], m[0, 2], m[1, 0]])


def compute(model, gains, w: np.ndarray, alpha_rad: np.ndarray, est: dict, ref: dict, *, measured: bool = False,
            torque_ff_B_Nm: np.ndarray | None = None) -> dict:
    """One evaluation of (13): a dict with the fields of controller.law.CONTROL it computes, and
    sigma_min_A (the smallest singular value of A_s)."""
    R = est["R_WB"]
    a_W, omega_dot = om.accelerations(model, R, alpha_rad, w)
    if torque_ff_B_Nm is not None:
        omega_dot = omega_dot + np.linalg.solve(om.inertia_B(model), torque_ff_B_Nm)
    if measured:
        a_W, omega_dot = est["a_W_mps2"], est["omega_dot_B_radps2"]
    e_p = ref["p_W_m"] - est["p_W_m"]
    e_R = orientation_error(R, ref["R_WD"])
    jerk_r = (ref["j_W_mps3"] + gains["k_p1"] * (ref["a_W_mps2"] - a_W)
              + gains["k_p2"] * (ref["v_W_mps"] - est["v_W_mps"]) + gains["k_p3"] * e_p)
    omega_ddot_r = (ref["omega_ddot_D_radps3"] + gains["k_w1"] * (ref["omega_dot_D_radps2"] - omega_dot)
                    + gains["k_w2"] * (ref["omega_D_radps"] - est["omega_B_radps"]) + gains["k_w3"] * e_R)
    A = om.decoupling_matrix(model, R, alpha_rad, w)
    b = om.drift(model, R, alpha_rad, w, est["omega_B_radps"])
    scale = input_scale(model)
    A_s = A * scale
    A_s_pinv = A_s.T @ np.linalg.inv(A_s @ A_s.T)
    z = on.null_space_step(model, gains, w)
    u = scale * (A_s_pinv @ (np.concatenate([jerk_r, omega_ddot_r]) - b) + (np.eye(8) - A_s_pinv @ A_s) @ (z / scale))
    return {"w_dot": u[:4], "tilt_rate_radps": u[4:], "jerk_ref_W_mps3": jerk_r, "omega_ddot_ref_radps3": omega_ddot_r,
            "e_p_W_m": e_p, "e_R_rad": e_R, "H": on.cost(model, gains, w),
            "sigma_min_A": float(np.linalg.svd(A_s, compute_uv=False)[-1])}


def feed_forward_torque(model, w: np.ndarray, alpha_rad: np.ndarray, R_WB: np.ndarray, omega_B_radps: np.ndarray,
                        last_w_dot: np.ndarray, last_tilt_rate_radps: np.ndarray,
                        prev_tilt_rate_radps: np.ndarray, dt_s: float) -> np.ndarray:
    """The neglected torque [N m; B] the law feeds forward: the rotor speeds and tilts of its state,
    the rates of its last output, the tilt acceleration differenced over dt_s from the output before."""
    speed = np.sign(w) * np.sqrt(np.abs(w))
    rotor_accel = last_w_dot / (2.0 * np.maximum(np.abs(speed), 1.0))     # d sqrt|w| / dt
    _, omega_dot = om.accelerations(model, R_WB, alpha_rad, w)
    return om.neglected_torque(model, omega_B_radps, omega_dot, alpha_rad, last_tilt_rate_radps,
                               (last_tilt_rate_radps - prev_tilt_rate_radps) / dt_s, speed, rotor_accel)


def integrate(w: np.ndarray, alpha_rad: np.ndarray, w_dot: np.ndarray, tilt_rate_radps: np.ndarray,
              dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Explicit Euler: (w, alpha) after dt_s."""
    return w + w_dot * dt_s, alpha_rad + tilt_rate_radps * dt_s


def input_box(model, w: np.ndarray, alpha_rad: np.ndarray, tilt_min_rad: np.ndarray, tilt_max_rad: np.ndarray,
              tilt_rate_max_radps: float, rotor_locked: np.ndarray, tilt_locked: np.ndarray,
              dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The limits (8,), (8,) of u = [w_dot; tilt rates] over a step of dt_s: |w_i + w_dot_i dt| in
    [w_min^2, w_max^2] with w_i's sign, alpha_i + rate_i dt in the travel and |rate_i| under the
    limit; zero for a locked input."""
    w_lo, w_hi = model["rotor_speed_min_radps"] ** 2, model["rotor_speed_max_radps"] ** 2
    size = np.abs(w)
    rate_lo, rate_hi = (w_lo - size) / dt_s, (w_hi - size) / dt_s          # of |w_i|
    lo_w = np.where(SPIN_DIRECTION > 0, rate_lo, -rate_hi)
    hi_w = np.where(SPIN_DIRECTION > 0, rate_hi, -rate_lo)
    lo_t = np.maximum(-tilt_rate_max_radps, (tilt_min_rad - alpha_rad) / dt_s)
    hi_t = np.minimum(tilt_rate_max_radps, (tilt_max_rad - alpha_rad) / dt_s)
    locked = np.concatenate([rotor_locked, tilt_locked]).astype(bool)
    lo, hi = np.concatenate([lo_w, lo_t]), np.concatenate([hi_w, hi_t])
    lo[locked] = hi[locked] = 0.0
    return lo, hi
