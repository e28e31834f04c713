"""The dynamic feedback-linearizing law, eqs (13), (15)-(17), with the null-space term (19).

A function of records (numpy structured scalars), compiled by numba as written: the model
(controller.vehicle_model.MODEL), the gains (GAINS), the state estimate the law feeds back
(ESTIMATE), the reference sample (controller.reference_eval.REFERENCE) and the law's own state
and outputs (CONTROL: the dynamic extension w and the commanded tilts are state handed in and
out, so the law can be stepped, reset and tested alone).

With the control model's accelerations in (15) and (17) (as the paper suggests below eq (17)),
a constant unmodelled acceleration d turns into a static error K_1 d / K_3; measured
accelerations (CTL_ACC_FB) put d inside the loop, where it is rejected.

Eq (13) is taken in scaled inputs, A_s = A S with S = diag(w_rest^2 I_4, I_4): unscaled, the
pseudo-inverse depends on the units of w and, in rad^2/s^2, buys vertical jerk by tilting the
arms 1e10 times more readily than by changing speed. u = z + S A_s^+ (r - b - A z). A = J_R M
with J_R = blockdiag(R_WB / m, I_B^-1) invertible, so A_s^+ = (M S)^+ J_R^-1: the minimum-norm
solution is found in the body frame, from the 6x6 normal matrix N N^T (N = M S) by Cholesky.

The inputs are bounded (ACTUATOR_LIMITS and the locks in CONTROL): the rotor speeds stay in
[w_min, w_max] over the next tick, the tilts in the servos' travel and under their rate limit, a
locked actuator (a failed rotor, a stuck servo) does not move, and a scheduled one moves as its
schedule says (the swing of an arm into the three-rotor hover, firmware_sim.failure_detector).
controller.allocation solves the bounded problem; its result, which limits are active and the part
of the demand it could not meet are in CONTROL.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller import allocation
from controller.model import accelerations, neglected_torque, propeller_columns
from controller.nullspace import gradient_component, h_and_slope

GAINS = np.dtype([
    ("k_p1", "f8"), ("k_p2", "f8"), ("k_p3", "f8"),     # eq (15): acceleration, velocity, position error
    ("k_w1", "f8"), ("k_w2", "f8"), ("k_w3", "f8"),     # eq (17): angular acceleration, rate, attitude error
    ("k_h", "f8"), ("k_h1", "f8"), ("k_h2", "f8"),      # eqs (18)-(19)
])
#: The paper's gains, (s + 2.5)^3, and the null-space scale of controller.nullspace.
DEFAULT_GAINS = {"k_p1": 7.5, "k_p2": 18.75, "k_p3": 15.62, "k_w1": 7.5, "k_w2": 18.75, "k_w3": 15.62,
                 "k_h": 3.0e5, "k_h1": 1.0, "k_h2": 10.0}

#: What the law feeds back: the estimator's output.
ESTIMATE = np.dtype([
    ("p_W_m", "f8", (3,)),                  # position [m; W]
    ("v_W_mps", "f8", (3,)),                # velocity [m/s; W]
    ("q_WB", "f8", (4,)),                   # attitude [w, x, y, z]
    ("R_WB", "f8", (3, 3)),                 # the same attitude as a rotation B -> W
    ("omega_B_radps", "f8", (3,)),          # body rates [rad/s; B]
    ("a_W_mps2", "f8", (3,)),               # measured acceleration [m/s^2; W]
    ("omega_dot_B_radps2", "f8", (3,)),     # measured angular acceleration [rad/s^2; B]
])

#: The tilt servos' limits the allocation respects (the rotor speeds' are the model's w_min, w_max).
ACTUATOR_LIMITS = np.dtype([
    ("tilt_min_rad", "f8", (4,)),           # the servo's travel (its pulse range, SRV_ANG_* if enabled)
    ("tilt_max_rad", "f8", (4,)),
    ("tilt_rate_max_radps", "f8"),          # SRV_RATE_MAX
])

#: The law's state (w, alpha_rad), its actuators' locks, and what it computed on its last evaluation.
CONTROL = np.dtype([
    ("w", "f8", (4,)),                      # dynamic extension: signed squared rotor speeds [rad^2/s^2]
    ("alpha_rad", "f8", (4,)),              # commanded tilt angles [rad]
    ("w_dot", "f8", (4,)),                  # eq (13): its derivative [rad^2/s^3]
    ("tilt_rate_radps", "f8", (4,)),        # eq (13): commanded tilt rates w_alpha [rad/s]
    ("jerk_ref_W_mps3", "f8", (3,)),        # pdddot_r of eq (15)
    ("omega_ddot_ref_radps3", "f8", (3,)),  # omegaddot_r of eq (17) [rad/s^3; B]
    ("e_p_W_m", "f8", (3,)),                # p_d - p
    ("e_R_rad", "f8", (3,)),                # eq (16)
    ("H", "f8"),                            # eq (18)
    ("sigma_min_A", "f8"),                  # smallest singular value of A S (a diagnostic)
    ("torque_ff_B_Nm", "f8", (3,)),         # the neglected torque fed forward (CTL_COMP)
    ("prev_tilt_rate_radps", "f8", (4,)),   # the feedforward's memory of the last tilt rates
    ("has_output", "u1"),                   # 1 once the law has run since its last start
    ("rotor_locked", "u1", (4,)),           # 1: the rotor cannot change speed (failed: w_i held)
    ("tilt_locked", "u1", (4,)),            # 1: the servo cannot move (stuck: alpha_i held)
    ("scheduled", "u1", (8,)),              # 1: the input (w_i, alpha_i) moves to scheduled_target at
    ("scheduled_rate", "f8", (8,)),         # |scheduled_rate| [rad^2/s^3, rad/s], then is free again
    ("scheduled_target", "f8", (8,)),
    ("tilt_windowed", "u1", (4,)),          # 1: alpha_i also stays in tilt_window_rad (lo, hi), inside
    ("tilt_window_rad", "f8", (4, 2)),      # the travel (the three-rotor hover's opposite arm)
    ("allocation", "u1"),                   # controller.allocation: EXACT, BOUNDED, UNREACHABLE
    ("at_limit", "u1", (8,)),               # inputs (w_dot, tilt rates) at a limit
    ("unmet_jerk_W_mps3", "f8", (3,)),      # the part of jerk_ref the actuators could not deliver
    ("unmet_omega_ddot_B_radps3", "f8", (3,)),  # and of omega_ddot_ref
])

#: compute's arrays, written before they are read on every evaluation (the caller keeps one per
#: law, for the reason controller.allocation gives).
WORK = np.dtype([
    ("z", "f8", (4,)),                      # eq (19)'s null-space input [rad^2/s^3]
    ("fw", "f8", (3,)),                     # F w [N; B]
    ("jz", "f8", (6,)),                     # Jbar z
    ("d", "f8", (6,)),                      # the demand on the scaled inputs, M v = d
    ("row_weight", "f8", (6,)),             # W of the allocation's priority problem
    ("lo", "f8", (8,)), ("hi", "f8", (8,)),     # the box of v
    ("v", "f8", (8,)),                      # the scaled inputs
    ("unmet", "f8", (6,)),                  # d - M v
    ("cols", "f8", (6, 8)),                 # M = N S
    ("speed_radps", "f8", (4,)),            # the feedforward's rotor speeds,
    ("rotor_accel_radps2", "f8", (4,)),     # their rates,
    ("tilt_rate_radps", "f8", (4,)),        # the tilt rates
    ("tilt_accel_radps2", "f8", (4,)),      # and their rates
    ("A_S", "f8", (6, 8)),                  # sigma_min_scaled's A S
    ("gram", "f8", (6, 6)),                 # and (A S) (A S)^T, diagonalised in place
    ("allocation", allocation.WORK),
])

_JACOBI_SWEEPS = 30
_SPIN = (1.0, -1.0, 1.0, -1.0)              # controller.vehicle_model.SPIN_DIRECTION


def make_limits(tilt_min_rad=-math.inf, tilt_max_rad=math.inf, tilt_rate_max_radps=math.inf) -> np.void:
    """An ACTUATOR_LIMITS record (tilt bounds: a float for all four, or (4,)); unlimited by default."""
    limits = np.zeros(1, ACTUATOR_LIMITS)[0]
    limits["tilt_min_rad"], limits["tilt_max_rad"] = tilt_min_rad, tilt_max_rad
    limits["tilt_rate_max_radps"] = tilt_rate_max_radps
    return limits


def make_work() -> np.void:
    """A WORK record for compute."""
    return np.zeros(1, WORK)[0]


def make_gains(**values) -> np.void:
    """A GAINS record: DEFAULT_GAINS with `values` in place of its own."""
    gains = np.zeros(1, GAINS)[0]
    for name, value in {**DEFAULT_GAINS, **values}.items():
        gains[name] = value
    return gains


@njit(cache=True)
def start(ctl, w: np.ndarray, alpha_rad: np.ndarray) -> None:
    """(Re)start the law from w (4,) [rad^2/s^2] and tilts alpha (4,) [rad], with no memory (the
    locks stay: a failed actuator stays failed)."""
    for i in range(4):
        ctl["w"][i] = w[i]
        ctl["alpha_rad"][i] = alpha_rad[i]
        ctl["w_dot"][i] = 0.0
        ctl["tilt_rate_radps"][i] = 0.0
        ctl["prev_tilt_rate_radps"][i] = 0.0
    ctl["has_output"] = 0


@njit(cache=True)
def compute(model, gains, limits, est, ref, ctl, work, measured_accelerations: bool, compensate: bool,
            dt_s: float) -> int:
    """One evaluation of the law (13) into ctl's outputs, the inputs bounded for a step of dt_s
    (work: a WORK record); returns the allocation's status (controller.allocation: EXACT,
    BOUNDED, UNREACHABLE)."""
    w, alpha = ctl["w"], ctl["alpha_rad"]
    R, omega = est["R_WB"], est["omega_B_radps"]
    m, i_b = model["mass_kg"], model["I_B_kgm2"]
    kf, km, arm = model["k_f_Ns2"], model["k_m_Nms2"], model["arm_length_m"]
    w_scale = model["rotor_speed_rest_radps"] ** 2              # S = diag(w_rest^2 I_4, I_4)
    sin_a = (math.sin(alpha[0]), math.sin(alpha[1]), math.sin(alpha[2]), math.sin(alpha[3]))
    cos_a = (math.cos(alpha[0]), math.cos(alpha[1]), math.cos(alpha[2]), math.cos(alpha[3]))

    if measured_accelerations:
        a_W = (est["a_W_mps2"][0], est["a_W_mps2"][1], est["a_W_mps2"][2])
        omega_dot = (est["omega_dot_B_radps2"][0], est["omega_dot_B_radps2"][1], est["omega_dot_B_radps2"][2])
    else:
        a_W, omega_dot = accelerations(model, R, alpha, w)                                  # eq (7)
    ff = ctl["torque_ff_B_Nm"]
    if compensate:
        _feed_forward(model, ctl, work, omega, R, dt_s)
        if not measured_accelerations:
            omega_dot = (omega_dot[0] + ff[0] / i_b[0], omega_dot[1] + ff[1] / i_b[1], omega_dot[2] + ff[2] / i_b[2])
    else:
        ff[0] = ff[1] = ff[2] = 0.0

    # e_R = 1/2 [R^T R_d - R_d^T R]v (eq (16)).
    R_d = ref["R_WD"]
    e_R = ctl["e_R_rad"]
    for a, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
        mkj = R[0, k] * R_d[0, j] + R[1, k] * R_d[1, j] + R[2, k] * R_d[2, j]    # (R^T R_d)[k, j]
        mjk = R[0, j] * R_d[0, k] + R[1, j] * R_d[1, k] + R[2, j] * R_d[2, k]
        e_R[a] = 0.5 * (mkj - mjk)
    jerk, omega_ddot, e_p = ctl["jerk_ref_W_mps3"], ctl["omega_ddot_ref_radps3"], ctl["e_p_W_m"]
    for r in range(3):
        e_p[r] = ref["p_W_m"][r] - est["p_W_m"][r]
        jerk[r] = (ref["j_W_mps3"][r] + gains["k_p1"] * (ref["a_W_mps2"][r] - a_W[r])                # eq (15)
                   + gains["k_p2"] * (ref["v_W_mps"][r] - est["v_W_mps"][r]) + gains["k_p3"] * e_p[r])
        omega_ddot[r] = (ref["omega_ddot_D_radps3"][r] + gains["k_w1"] * (ref["omega_dot_D_radps2"][r] - omega_dot[r])
                         + gains["k_w2"] * (ref["omega_D_radps"][r] - omega[r]) + gains["k_w3"] * e_R[r])  # eq (17)

    # z = -k_H [grad H; 0] (eq (19)), not for a locked rotor; F w, F z, tau z (eq (8)); M = N S.
    locked = ctl["rotor_locked"]
    z, fw, jz, d, row_weight = work["z"], work["fw"], work["jz"], work["d"], work["row_weight"]
    lo, hi, v, unmet, cols = work["lo"], work["hi"], work["v"], work["unmet"], work["cols"]
    z[:], fw[:], jz[:] = 0.0, 0.0, 0.0
    H = 0.0
    for i in range(4):
        if not locked[i] and not ctl["scheduled"][i]:
            z[i] = -gains["k_h"] * gradient_component(w[i], model, gains)
            H += h_and_slope(math.sqrt(abs(w[i])), model, gains)[0]
    ctl["H"] = H
    for i in range(4):
        jb, dj = propeller_columns(i, sin_a[i], cos_a[i], kf, km, arm)
        for r in range(3):
            fw[r] += jb[r] * w[i]
        for r in range(6):
            jz[r] += jb[r] * z[i]
            cols[r, i] = jb[r] * w_scale
            cols[r, 4 + i] = dj[r] * w[i]

    # J_R^-1 (r - b) - Jbar z = [m R^T jerk_r - omega x (F w) - F z; I_B omega_ddot_r - tau z].
    cross = (omega[1] * fw[2] - omega[2] * fw[1], omega[2] * fw[0] - omega[0] * fw[2],
             omega[0] * fw[1] - omega[1] * fw[0])
    for r in range(3):
        d[r] = m * (R[0, r] * jerk[0] + R[1, r] * jerk[1] + R[2, r] * jerk[2]) - cross[r] - jz[r]
        d[3 + r] = i_b[r] * omega_ddot[r] - jz[3 + r]
        row_weight[r] = allocation.POSITION_WEIGHT / m
        row_weight[3 + r] = 1.0 / i_b[r]
    _input_bounds(model, limits, ctl, z, w_scale, dt_s, lo, hi)
    status = allocation.solve(cols, d, lo, hi, row_weight, v, ctl["at_limit"], unmet, work["allocation"])

    # u = z + S v (eq (13)); what was not met, back in the reference's frames.
    for i in range(4):
        ctl["w_dot"][i] = z[i] + w_scale * v[i]
        ctl["tilt_rate_radps"][i] = v[4 + i]
    for r in range(3):
        ctl["unmet_jerk_W_mps3"][r] = (R[r, 0] * unmet[0] + R[r, 1] * unmet[1] + R[r, 2] * unmet[2]) / m
        ctl["unmet_omega_ddot_B_radps3"][r] = unmet[3 + r] / i_b[r]
    ctl["allocation"] = status
    ctl["has_output"] = 1
    return status


@njit(cache=True)
def _input_bounds(model, limits, ctl, z, w_scale: float, dt_s: float, lo: np.ndarray, hi: np.ndarray) -> None:
    """The box of the scaled inputs v (u = z + S v) for a step of dt_s: each w_i stays in
    [w_min^2, w_max^2] in its own spin direction, each alpha_i in its travel and under the rate
    limit; a locked input stays where it is, a scheduled one moves as scheduled. A tilt outside
    its travel is driven back at the rate limit."""
    w_lo, w_hi = model["rotor_speed_min_radps"] ** 2, model["rotor_speed_max_radps"] ** 2
    rate = limits["tilt_rate_max_radps"]
    for i in range(4):
        if ctl["rotor_locked"][i]:
            lo[i] = hi[i] = 0.0
        elif ctl["scheduled"][i]:
            lo[i] = hi[i] = (_scheduled_rate(ctl, i, ctl["w"][i], dt_s) - z[i]) / w_scale
        else:
            size = abs(ctl["w"][i])
            down, up = (w_lo - size) / dt_s, (w_hi - size) / dt_s      # the rate of |w_i|
            if _SPIN[i] > 0.0:
                lo[i], hi[i] = (down - z[i]) / w_scale, (up - z[i]) / w_scale
            else:
                lo[i], hi[i] = (-up - z[i]) / w_scale, (-down - z[i]) / w_scale
        k = 4 + i
        if ctl["tilt_locked"][i]:
            lo[k] = hi[k] = 0.0
            continue
        if ctl["scheduled"][k]:
            lo[k] = hi[k] = _scheduled_rate(ctl, k, ctl["alpha_rad"][i], dt_s)
            continue
        alpha = ctl["alpha_rad"][i]
        least, most = limits["tilt_min_rad"][i], limits["tilt_max_rad"][i]
        if ctl["tilt_windowed"][i]:
            least, most = max(least, ctl["tilt_window_rad"][i, 0]), min(most, ctl["tilt_window_rad"][i, 1])
        lo[k] = max(-rate, (least - alpha) / dt_s)
        hi[k] = min(rate, (most - alpha) / dt_s)
        if lo[k] > hi[k]:
            lo[k] = hi[k] = min(rate, lo[k]) if alpha < least else max(-rate, hi[k])


@njit(cache=True)
def _feed_forward(model, ctl, work, omega: np.ndarray, R: np.ndarray, dt_s: float) -> None:
    """The neglected torque (controller.model.neglected_torque) into ctl's torque_ff_B_Nm, from the
    law's last outputs. Only the torque is fed forward, not its rate: the rate depends on the tilt
    acceleration the law itself commands next, and differencing it closes a loop that diverged."""
    w, alpha = ctl["w"], ctl["alpha_rad"]
    has = ctl["has_output"] != 0
    speed, rotor_accel = work["speed_radps"], work["rotor_accel_radps2"]
    tilt_rate, tilt_accel = work["tilt_rate_radps"], work["tilt_accel_radps2"]
    for i in range(4):
        speed[i] = math.copysign(math.sqrt(abs(w[i])), w[i])
        rotor_accel[i] = (ctl["w_dot"][i] if has else 0.0) / (2.0 * max(abs(speed[i]), 1.0))  # d sqrt|w| / dt
        tilt_rate[i] = ctl["tilt_rate_radps"][i] if has else 0.0
        tilt_accel[i] = (tilt_rate[i] - ctl["prev_tilt_rate_radps"][i]) / dt_s
        ctl["prev_tilt_rate_radps"][i] = tilt_rate[i]
    _, omega_dot = accelerations(model, R, alpha, w)
    ff = neglected_torque(model, omega, omega_dot, alpha, tilt_rate, tilt_accel, speed, rotor_accel)
    for r in range(3):
        ctl["torque_ff_B_Nm"][r] = ff[r]


@njit(cache=True)
def _scheduled_rate(ctl, k: int, now: float, dt_s: float) -> float:
    """The rate of scheduled input k this tick: towards its target at its rate, landing on it."""
    step = ctl["scheduled_target"][k] - now
    limit = abs(ctl["scheduled_rate"][k]) * dt_s
    return min(max(step, -limit), limit) / dt_s


@njit(cache=True)
def integrate(ctl, dt_s: float) -> None:
    """Advance w and the commanded tilts by one step (explicit Euler); the bounds of compute
    keep them inside the actuators' limits. A scheduled input that reached its target is free."""
    for i in range(4):
        ctl["w"][i] += ctl["w_dot"][i] * dt_s
        ctl["alpha_rad"][i] += ctl["tilt_rate_radps"][i] * dt_s
    for k in range(8):
        if ctl["scheduled"][k]:
            now = ctl["w"][k] if k < 4 else ctl["alpha_rad"][k - 4]
            if abs(now - ctl["scheduled_target"][k]) <= 1e-9 * max(abs(now), 1.0):
                ctl["scheduled"][k] = 0


@njit(cache=True)
def sigma_min_scaled(model, R_WB: np.ndarray, alpha_rad: np.ndarray, w: np.ndarray, work) -> float:
    """The smallest singular value of A_s = A(alpha, w) S (a diagnostic the law does not use):
    sqrt of the smallest eigenvalue of A_s A_s^T = J_R N N^T J_R^T, by cyclic Jacobi (work: a WORK
    record)."""
    kf, km, arm = model["k_f_Ns2"], model["k_m_Nms2"], model["arm_length_m"]
    w_scale = model["rotor_speed_rest_radps"] ** 2
    a, s = work["A_S"], work["gram"]
    for i in range(4):
        jb, dj = propeller_columns(i, math.sin(alpha_rad[i]), math.cos(alpha_rad[i]), kf, km, arm)
        for col, v, scale in ((i, jb, w_scale), (4 + i, dj, w[i])):
            for r in range(3):
                a[r, col] = (R_WB[r, 0] * v[0] + R_WB[r, 1] * v[1] + R_WB[r, 2] * v[2]) * scale / model["mass_kg"]
                a[3 + r, col] = v[3 + r] * scale / model["I_B_kgm2"][r]
    _gram(a, s)
    for _ in range(_JACOBI_SWEEPS):
        off = 0.0
        for p in range(5):
            for q in range(p + 1, 6):
                off += s[p, q] * s[p, q]
        if off <= 1e-30 * (s[0, 0] ** 2 + s[1, 1] ** 2 + s[2, 2] ** 2 + s[3, 3] ** 2 + s[4, 4] ** 2 + s[5, 5] ** 2):
            break
        for p in range(5):
            for q in range(p + 1, 6):
                if s[p, q] == 0.0:
                    continue
                diff = s[q, q] - s[p, p]
                if abs(s[p, q]) < 1e-150 * abs(diff):
                    t = s[p, q] / diff              # theta = diff / (2 s_pq) huge: t = 1 / (2 theta)
                else:
                    theta = diff / (2.0 * s[p, q])
                    t = math.copysign(1.0, theta) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(6):
                    skp, skq = s[k, p], s[k, q]
                    s[k, p], s[k, q] = c * skp - sn * skq, sn * skp + c * skq
                for k in range(6):
                    spk, sqk = s[p, k], s[q, k]
                    s[p, k], s[q, k] = c * spk - sn * sqk, sn * spk + c * sqk
    smallest = s[0, 0]
    for k in range(1, 6):
        smallest = min(smallest, s[k, k])
    return math.sqrt(max(smallest, 0.0))


@njit(cache=True)
def _gram(a: np.ndarray, out: np.ndarray) -> None:
    """out = a a^T for a (6, 8)."""
    for r in range(6):
        for c in range(6):
            acc = 0.0
            for k in range(8):
                acc += a[r, k] * a[c, k]
            out[r, c] = acc
