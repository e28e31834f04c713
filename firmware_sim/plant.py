"""The simulated vehicle: the paper's full multi-body model, eqs (1)-(6), on its landing gear.

Five rigid bodies: the body B and four propeller groups P_i (tilt arm + spinning propeller,
inertia I_P). The actuator models supply the propeller groups' relative motion (PROPELLERS:
tilt angle, rate and acceleration; rotor speed and acceleration); the plant computes thrust
(4), drag torque (2), and the groups' inertial, gyroscopic and reaction torques (1), (3) that
the control model (7) neglects. Fixed-step RK4 on (p, v, q, omega), the quaternion
renormalised each step so the attitude stays on SO(3).

Thrust sign: eq (4) is written for a propeller spinning about +Z_P; the columns of F(alpha)
in eq (8) show that propellers 2 and 4 spin the other way with mirrored blades, so here
T_i = s_i k_f wbar_i |wbar_i| with s = SPIN_DIRECTION: every propeller pushes along +Z_P.

Gyroscopic term: eq (1) as printed, omega_P x I_P omega_P, is Euler's equation in a frame
that spins with the propeller. F_Pi tilts with the arm but does not spin, so its rate is
omega_P - [0, 0, wbar]; with it (and an axisymmetric propeller, I_Px = I_Py, so that I_P is
constant in F_Pi) the total angular momentum is conserved in free flight, which the printed
form violates by about I_Px wbar |omega| (0.01 N m per propeller at 1 rad/s).

Ground contact (GROUND): four feet of the landing gear, each a spring-damper normal to a level
ground plane with Coulomb friction (regularised below slip_speed_mps, so that RK4 integrates it
as it does the rest), entering the derivatives like any other force: the vehicle rests on its
feet, a tilted touchdown tips it over, a hard one bounces and is felt by the accelerometer. The
plane lies where the untilted vehicle at rest on its gear has its centre at z = 0.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.model import arm_rotation
from controller.rotations import quat_to_rot_into, quat_to_rot_rows

#: The rigid-body state of B and what an accelerometer in it feels.
PLANT = np.dtype([
    ("p_W_m", "f8", (3,)),                      # position of the body centre [m; W]
    ("v_W_mps", "f8", (3,)),                    # velocity [m/s; W]
    ("q_WB", "f8", (4,)),                       # attitude [w, x, y, z], B -> W
    ("omega_B_radps", "f8", (3,)),              # body rates [rad/s; B]
    ("a_W_mps2", "f8", (3,)),                   # acceleration at the start of the last step [m/s^2; W]
    ("specific_force_B_mps2", "f8", (3,)),      # what an accelerometer reads [m/s^2; B]
    ("on_ground", "u1"),                        # 1 while a foot touches the ground
    ("feet_in_contact", "u1"),                  # how many
])

#: The landing gear and the ground (all zero: no ground, free space).
GROUND = np.dtype([
    ("enabled", "u1"),
    ("z_m", "f8"),                              # height of the ground plane [m; W]
    ("feet_B_m", "f8", (4, 3)),                 # the feet [m; B]
    ("stiffness_Npm", "f8"),                    # per foot
    ("damping_Nspm", "f8"),                     # per foot
    ("friction", "f8"),                         # Coulomb coefficient
    ("slip_speed_mps", "f8"),                   # below this the friction grows linearly with speed
    ("reach_m", "f8"),                          # the farthest a foot is from the centre
])

#: The propeller groups' motion relative to B, held over a step (the actuator models' output).
PROPELLERS = np.dtype([
    ("rotor_speed_radps", "f8", (4,)),          # wbar_i, signed (SPIN_DIRECTION)
    ("rotor_accel_radps2", "f8", (4,)),
    ("tilt_rad", "f8", (4,)),                   # alpha_i
    ("tilt_rate_radps", "f8", (4,)),
    ("tilt_accel_radps2", "f8", (4,)),
    ("thrust_scale", "f8", (4,)),               # factor on k_f (propeller damage); 1 = healthy
])

_SPIN = (1.0, -1.0, 1.0, -1.0)                  # controller.vehicle_model.SPIN_DIRECTION
_N_STATE = 13                                   # p (3), v (3), q (4), omega (3)

#: step's arrays, written before they are read on every step (the caller keeps one per plant, for
#: the reason controller.allocation gives).
WORK = np.dtype([
    ("B_R_P", "f8", (4, 9)),                    # B_R_Pi of the tilts, row-major
    ("wrench", "f8", (6,)),                     # eqs (4)-(5) [N, N m; B]
    ("J_inv", "f8", (9,)),                      # the total inertia's inverse, row-major
    ("R_WB", "f8", (3, 3)),
    ("x", "f8", (_N_STATE,)),                   # the state at the start of the step,
    ("stage", "f8", (_N_STATE,)),               # at an RK4 stage,
    ("k", "f8", (4, _N_STATE)),                 # and the stages' derivatives
    ("contact", "f8", (6,)),                    # the feet's wrench [N; W], [N m; B]
])


def make_work() -> np.void:
    """A WORK record for step."""
    return np.zeros(1, WORK)[0]


def make_plant_state(p_W_m=(0.0, 0.0, 0.0), q_WB=(1.0, 0.0, 0.0, 0.0), gravity_mps2: float = 9.81) -> np.void:
    """A PLANT record at rest at p_W_m with attitude q_WB, feeling gravity, on the ground if
    p_W_m[2] <= 0 (as it rests on its gear at z = 0, untilted)."""
    s = np.zeros(1, PLANT)[0]
    s["p_W_m"], s["q_WB"] = p_W_m, q_WB
    r = np.empty((3, 3))
    quat_to_rot_into(s["q_WB"], r)
    s["specific_force_B_mps2"] = r.T @ np.array([0.0, 0.0, gravity_mps2])
    s["feet_in_contact"] = 4 * (s["p_W_m"][2] <= 0.0)
    s["on_ground"] = s["p_W_m"][2] <= 0.0
    return s


def make_ground(model: np.void, gear_radius_m: float, gear_height_m: float, stiffness_Npm: float,
                damping_Nspm: float, friction: float, slip_speed_mps: float = 0.02) -> np.void:
    """A GROUND record: four feet gear_height_m below the centre, gear_radius_m out on the
    diagonals between the arms, the plane where the untilted vehicle rests with its centre at 0."""
    ground = np.zeros(1, GROUND)[0]
    ground["enabled"] = 1
    d = gear_radius_m / math.sqrt(2.0)
    ground["feet_B_m"] = [(d, d, -gear_height_m), (-d, d, -gear_height_m), (-d, -d, -gear_height_m),
                          (d, -d, -gear_height_m)]
    sag_m = model["mass_kg"] * model["gravity_mps2"] / (4.0 * stiffness_Npm)
    ground["z_m"] = -gear_height_m + sag_m              # the feet sink sag_m into it at rest
    ground["stiffness_Npm"], ground["damping_Nspm"] = stiffness_Npm, damping_Nspm
    ground["friction"], ground["slip_speed_mps"] = friction, slip_speed_mps
    ground["reach_m"] = math.hypot(gear_radius_m, gear_height_m)
    return ground


@njit(cache=True)
def _input_terms(model, props, rp: np.ndarray, wrench: np.ndarray, j_inv: np.ndarray) -> None:
    """B_R_Pi (4 x 9, row-major) of the tilts, the wrench (4)-(5) [force (3) N, tau_B (3) N m; B]
    and the inverse of the total inertia I_B + sum_i B_R_Pi I_P B_R_Pi^T (eq (3)), row-major."""
    i_b, i_p, kf, arm = model["I_B_kgm2"], model["I_P_kgm2"], model["k_f_Ns2"], model["arm_length_m"]
    j = j_inv                        # the total inertia builds up where its inverse goes (no allocation)
    for k in range(9):
        j[k] = 0.0
    j[0], j[4], j[8] = i_b[0], i_b[1], i_b[2]
    for k in range(6):
        wrench[k] = 0.0
    for i in range(4):
        r = arm_rotation(i, props["tilt_rad"][i])
        for k in range(9):
            rp[i, k] = r[k]
        speed = props["rotor_speed_radps"][i]
        thrust = _SPIN[i] * props["thrust_scale"][i] * kf * speed * abs(speed)          # eq (4)
        f0, f1, f2 = r[2] * thrust, r[5] * thrust, r[8] * thrust                        # along Z_Pi
        o0, o1 = (arm, 0.0) if i == 0 else (0.0, arm) if i == 1 else (-arm, 0.0) if i == 2 else (0.0, -arm)
        wrench[0] += f0
        wrench[1] += f1
        wrench[2] += f2
        wrench[3] += o1 * f2                                                            # eq (5): O_Pi x f
        wrench[4] -= o0 * f2
        wrench[5] += o0 * f1 - o1 * f0
        for a in range(3):
            for b in range(3):
                j[3 * a + b] += r[3 * a] * i_p[0] * r[3 * b] + r[3 * a + 1] * i_p[1] * r[3 * b + 1] \
                    + r[3 * a + 2] * i_p[2] * r[3 * b + 2]
    c00, c01, c02 = j[4] * j[8] - j[5] * j[7], j[5] * j[6] - j[3] * j[8], j[3] * j[7] - j[4] * j[6]
    c10, c11, c12 = j[2] * j[7] - j[1] * j[8], j[0] * j[8] - j[2] * j[6], j[1] * j[6] - j[0] * j[7]
    c20, c21, c22 = j[1] * j[5] - j[2] * j[4], j[2] * j[3] - j[0] * j[5], j[0] * j[4] - j[1] * j[3]
    inv_det = 1.0 / (j[0] * c00 + j[1] * c01 + j[2] * c02)
    j_inv[0], j_inv[1], j_inv[2] = c00 * inv_det, c10 * inv_det, c20 * inv_det
    j_inv[3], j_inv[4], j_inv[5] = c01 * inv_det, c11 * inv_det, c21 * inv_det
    j_inv[6], j_inv[7], j_inv[8] = c02 * inv_det, c12 * inv_det, c22 * inv_det


@njit(cache=True)
def _foot_depth(ground, x: np.ndarray, r, i: int) -> float:
    """How far foot i is below the ground plane [m] (negative: above it), r row-major R_WB."""
    f = ground["feet_B_m"][i]
    return ground["z_m"] - (x[2] + r[6] * f[0] + r[7] * f[1] + r[8] * f[2])


@njit(cache=True)
def _contact(ground, x: np.ndarray, r, contact: np.ndarray) -> int:
    """The feet's contact force [N; W] (3) and torque [N m; B] (3) into contact (6,) at the state
    x with attitude r (row-major R_WB); returns how many feet touch."""
    for k in range(6):
        contact[k] = 0.0
    feet = ground["feet_B_m"]
    touching = 0
    for i in range(4):
        depth = _foot_depth(ground, x, r, i)
        if depth <= 0.0:
            continue
        f0, f1, f2 = feet[i, 0], feet[i, 1], feet[i, 2]
        touching += 1
        w0, w1, w2 = x[10], x[11], x[12]
        c0, c1, c2 = w1 * f2 - w2 * f1, w2 * f0 - w0 * f2, w0 * f1 - w1 * f0       # omega x r [B]
        vx = x[3] + r[0] * c0 + r[1] * c1 + r[2] * c2
        vy = x[4] + r[3] * c0 + r[4] * c1 + r[5] * c2
        vz = x[5] + r[6] * c0 + r[7] * c1 + r[8] * c2
        normal = max(ground["stiffness_Npm"] * depth - ground["damping_Nspm"] * vz, 0.0)   # it cannot pull
        slip = math.sqrt(vx * vx + vy * vy + ground["slip_speed_mps"] ** 2)
        fx, fy = -ground["friction"] * normal * vx / slip, -ground["friction"] * normal * vy / slip
        contact[0] += fx
        contact[1] += fy
        contact[2] += normal
        b0 = r[0] * fx + r[3] * fy + r[6] * normal                                  # R^T f [B]
        b1 = r[1] * fx + r[4] * fy + r[7] * normal
        b2 = r[2] * fx + r[5] * fy + r[8] * normal
        contact[3] += f1 * b2 - f2 * b1
        contact[4] += f2 * b0 - f0 * b2
        contact[5] += f0 * b1 - f1 * b0
    return touching


@njit(cache=True)
def _derivatives(model, ground, props, rp, wrench, j_inv, contact, x: np.ndarray, x_dot: np.ndarray) -> int:
    """x_dot = f(x) of eqs (1), (3), (6) for x = [p, v, q, omega] (13,), inputs held, with the
    ground's contact (into contact (6,)); returns how many feet touch."""
    i_b, i_p, km = model["I_B_kgm2"], model["I_P_kgm2"], model["k_m_Nms2"]
    w0, w1, w2 = x[10], x[11], x[12]
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    r = quat_to_rot_rows(x[6:10])
    touching = 0
    if ground["enabled"] and x[2] - ground["z_m"] < ground["reach_m"]:
        touching = _contact(ground, x, r, contact)
    else:
        for k in range(6):
            contact[k] = 0.0
    t0 = wrench[3] - (w1 * i_b[2] * w2 - w2 * i_b[1] * w1) + contact[3]     # tau_B - omega x I_B omega
    t1 = wrench[4] - (w2 * i_b[0] * w0 - w0 * i_b[2] * w2) + contact[4]
    t2 = wrench[5] - (w0 * i_b[1] * w1 - w1 * i_b[0] * w0) + contact[5]
    for i in range(4):
        tilt_rate = props["tilt_rate_radps"][i]
        v0 = rp[i, 0] * w0 + rp[i, 3] * w1 + rp[i, 6] * w2         # B_R_Pi^T omega_B
        v1 = rp[i, 1] * w0 + rp[i, 4] * w1 + rp[i, 7] * w2
        v2 = rp[i, 2] * w0 + rp[i, 5] * w1 + rp[i, 8] * w2
        op0, op1, op2 = v0 + tilt_rate, v1, v2 + props["rotor_speed_radps"][i]      # omega_P
        # omega_P dot without the omega_dot_B term: -alpha_dot e_x x v + (alpha_ddot, 0, wbar_dot).
        od0, od1 = props["tilt_accel_radps2"][i], tilt_rate * v2
        od2 = -tilt_rate * v1 + props["rotor_accel_radps2"][i]
        tau_ext_z = -km * op2 * abs(op2)                                                # eq (2)
        h0, h1, h2 = i_p[0] * op0, i_p[1] * op1, i_p[2] * op2
        # Eq (1) in F_Pi, which tilts with the arm but does not spin: the gyroscopic term is the
        # frame's own rate (op0, op1, v2) x I_P omega_P.
        r0 = i_p[0] * od0 + (op1 * h2 - v2 * h1)
        r1 = i_p[1] * od1 + (v2 * h0 - op0 * h2)
        r2 = i_p[2] * od2 + (op0 * h1 - op1 * h0) - tau_ext_z
        t0 -= rp[i, 0] * r0 + rp[i, 1] * r1 + rp[i, 2] * r2
        t1 -= rp[i, 3] * r0 + rp[i, 4] * r1 + rp[i, 5] * r2
        t2 -= rp[i, 6] * r0 + rp[i, 7] * r1 + rp[i, 8] * r2
    m = model["mass_kg"]
    for k in range(3):
        x_dot[k] = x[3 + k]
        x_dot[3 + k] = (r[3 * k] * wrench[0] + r[3 * k + 1] * wrench[1] + r[3 * k + 2] * wrench[2]
                        + contact[k]) / m                                                           # eq (6)
        x_dot[10 + k] = j_inv[3 * k] * t0 + j_inv[3 * k + 1] * t1 + j_inv[3 * k + 2] * t2                  # eq (3)
    x_dot[5] -= model["gravity_mps2"]
    x_dot[6] = 0.5 * (-q1 * w0 - q2 * w1 - q3 * w2)
    x_dot[7] = 0.5 * (q0 * w0 + q2 * w2 - q3 * w1)
    x_dot[8] = 0.5 * (q0 * w1 - q1 * w2 + q3 * w0)
    x_dot[9] = 0.5 * (q0 * w2 + q1 * w1 - q2 * w0)
    return touching


@njit(cache=True)
def wrench(model, props) -> np.ndarray:
    """Thrust force [N; B] and the moment of the thrusts tau_B [N m; B], eqs (4)-(5): (6,)."""
    rp, out, j_inv = np.empty((4, 9)), np.empty(6), np.empty(9)
    _input_terms(model, props, rp, out, j_inv)
    return out


@njit(cache=True)
def derivatives(model, ground, props, x: np.ndarray) -> np.ndarray:
    """(13,) time derivative of x = [p (3), v (3), q (4), omega (3)] (eqs (1), (3), (6), contact)."""
    rp, w, j_inv, contact, x_dot = np.empty((4, 9)), np.empty(6), np.empty(9), np.empty(6), np.empty(_N_STATE)
    _input_terms(model, props, rp, w, j_inv)
    _derivatives(model, ground, props, rp, w, j_inv, contact, x, x_dot)
    return x_dot


@njit(cache=True)
def step(model, ground, props, s, work, dt_s: float) -> None:
    """Advance the PLANT record s by dt_s with the propellers held (classic RK4); work: a WORK record."""
    rp, w, j_inv, r = work["B_R_P"], work["wrench"], work["J_inv"], work["R_WB"]
    x, stage, k, contact = work["x"], work["stage"], work["k"], work["contact"]
    _input_terms(model, props, rp, w, j_inv)
    x[0:3], x[3:6], x[6:10], x[10:13] = s["p_W_m"], s["v_W_mps"], s["q_WB"], s["omega_B_radps"]
    _derivatives(model, ground, props, rp, w, j_inv, contact, x, k[0])
    for n in range(1, 4):
        h = dt_s if n == 3 else 0.5 * dt_s
        for i in range(_N_STATE):
            stage[i] = x[i] + h * k[n - 1, i]
        _derivatives(model, ground, props, rp, w, j_inv, contact, stage, k[n])
    for i in range(_N_STATE):
        stage[i] = x[i] + (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i]) * (dt_s / 6.0)
    norm = math.sqrt(stage[6] ** 2 + stage[7] ** 2 + stage[8] ** 2 + stage[9] ** 2)
    for i in range(6, 10):
        stage[i] /= norm
    a_W = s["a_W_mps2"]
    for i in range(3):
        a_W[i] = k[0, 3 + i]                                # v_dot at the start of the step
    s["p_W_m"][:] = stage[0:3]
    s["v_W_mps"][:] = stage[3:6]
    s["q_WB"][:] = stage[6:10]
    s["omega_B_radps"][:] = stage[10:13]
    quat_to_rot_into(s["q_WB"], r)
    touching = 0
    if ground["enabled"] and stage[2] - ground["z_m"] < ground["reach_m"]:
        flat = (r[0, 0], r[0, 1], r[0, 2], r[1, 0], r[1, 1], r[1, 2], r[2, 0], r[2, 1], r[2, 2])
        for i in range(4):
            touching += _foot_depth(ground, stage, flat, i) > 0.0
    s["feet_in_contact"] = touching
    s["on_ground"] = touching > 0
    g = model["gravity_mps2"]
    for i in range(3):                                      # R_WB^T (a_W + g e_z)
        s["specific_force_B_mps2"][i] = r[0, i] * a_W[0] + r[1, i] * a_W[1] + r[2, i] * (a_W[2] + g)
