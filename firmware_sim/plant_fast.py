"""The compiled fast path of the multi-body plant (eqs (1)-(6)) and its ground: numba kernels.

firmware_sim.plant is the executable specification; FastPlant has the same public interface
and results, with one RK4 step (derivatives, stages, renormalisation, ground) as one kernel
on a flat state array. The propeller rotations, the wrench and the total inertia depend only
on the inputs, which are held over a step, so the kernel evaluates them once per step.

Flat layouts (float64, C-contiguous):
  state (13,) = [p_W (3) m, v_W (3) m/s, q_WB [w, x, y, z] (4), omega_B (3) rad/s];
  inputs (24,) = [rotor speed wbar (4) rad/s, rotor accel (4) rad/s^2, tilt alpha (4) rad,
                  tilt rate (4) rad/s, tilt accel (4) rad/s^2, thrust scale (4)];
  aux (6,) = [a_W (3) m/s^2, specific force_B (3) m/s^2].
"""

from __future__ import annotations

import math

import numpy as np

from controller.jit import JIT, njit
from controller.rotations import quat_to_rot
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel
from firmware_sim.plant import PlantState, PropellerInputs, arm_geometry

# Parameter vector.
P_MASS, P_G, P_KF, P_KM = 0, 1, 2, 3
P_I_B, P_I_P = 4, 13              # 9 entries each, row-major [kg m^2]
P_SPIN = 22                       # 4 entries
P_R_Z = 26                        # 4 x 9: Rz((i-1) pi/2) row-major
P_ORIGIN = 62                     # 4 x 3: O_Pi [m; B]
N_PARAMS = 74

S_P, S_V, S_Q, S_OMEGA = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)
N_STATE = 13
U_ROTOR_SPEED, U_ROTOR_ACCEL, U_TILT = slice(0, 4), slice(4, 8), slice(8, 12)
U_TILT_RATE, U_TILT_ACCEL, U_THRUST_SCALE = slice(12, 16), slice(16, 20), slice(20, 24)
N_INPUTS = 24
A_ACCEL, A_SPECIFIC_FORCE = slice(0, 3), slice(3, 6)
N_AUX = 6

# Workspace: propeller rotations B_R_Pi (4 x 9), inverse total inertia (9), force_B and tau_B
# (6), the four RK4 slopes (4 x 13), one stage state (13).
_W_RP, _W_INERTIA_INV, _W_WRENCH, _W_K, _W_STAGE = 0, 36, 45, 51, 103
N_WORK = 116


def pack_params(model: VehicleModel) -> np.ndarray:
    """The model and the arm geometry as the (N_PARAMS,) vector the kernels read."""
    p = np.zeros(N_PARAMS)
    p[P_MASS], p[P_G], p[P_KF], p[P_KM] = model.mass_kg, model.gravity_mps2, model.k_f_Ns2, model.k_m_Nms2
    p[P_I_B:P_I_B + 9] = np.asarray(model.I_B_kgm2, dtype=float).ravel()
    p[P_I_P:P_I_P + 9] = np.asarray(model.I_P_kgm2, dtype=float).ravel()
    p[P_SPIN:P_SPIN + 4] = SPIN_DIRECTION
    r_z, origins = arm_geometry(model)
    p[P_R_Z:P_R_Z + 36] = r_z.ravel()
    p[P_ORIGIN:P_ORIGIN + 12] = origins.ravel()
    return p


def pack_inputs(inputs: PropellerInputs, out: np.ndarray) -> None:
    """Write PropellerInputs into a flat (N_INPUTS,) array."""
    out[U_ROTOR_SPEED] = inputs.rotor_speed_radps
    out[U_ROTOR_ACCEL] = inputs.rotor_accel_radps2
    out[U_TILT] = inputs.tilt_rad
    out[U_TILT_RATE] = inputs.tilt_rate_radps
    out[U_TILT_ACCEL] = inputs.tilt_accel_radps2
    out[U_THRUST_SCALE] = inputs.thrust_scale


def pack_state(state: PlantState, out: np.ndarray) -> None:
    """Write a PlantState into a flat (N_STATE,) array."""
    out[S_P] = state.p_W_m
    out[S_V] = state.v_W_mps
    out[S_Q] = state.q_WB
    out[S_OMEGA] = state.omega_B_radps


def state_view(x: np.ndarray) -> PlantState:
    """A PlantState whose arrays are views of the flat state x."""
    return PlantState(x[S_P], x[S_V], x[S_Q], x[S_OMEGA])


@njit(**JIT)
def _rot(q0, q1, q2, q3):
    """R(q) row-major, the formula of controller.rotations.quat_to_rot (no normalisation)."""
    return (1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2),
            2 * (q1 * q2 + q0 * q3), 1 - 2 * (q1 * q1 + q3 * q3), 2 * (q2 * q3 - q0 * q1),
            2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2))


@njit(**JIT)
def _input_terms(p, u, work):
    """B_R_Pi = Rz((i-1) pi/2) Rx(alpha_i), the wrench (4)-(5) and the inverse total inertia (3)."""
    rp = work[_W_RP:_W_RP + 36].reshape((4, 3, 3))
    wrench = work[_W_WRENCH:_W_WRENCH + 6]
    i_b = p[P_I_B:P_I_B + 9].reshape((3, 3))
    i_p = p[P_I_P:P_I_P + 9].reshape((3, 3))
    for k in range(6):
        wrench[k] = 0.0
    j = work[_W_INERTIA_INV:_W_INERTIA_INV + 9].reshape((3, 3))   # total inertia, then its inverse
    for r in range(3):
        for c in range(3):
            j[r, c] = i_b[r, c]
    speed, tilt, thrust_scale = u[U_ROTOR_SPEED], u[U_TILT], u[U_THRUST_SCALE]
    for i in range(4):
        s, c = math.sin(tilt[i]), math.cos(tilt[i])
        rz = p[P_R_Z + 9 * i:P_R_Z + 9 * i + 9].reshape((3, 3))
        for r in range(3):
            rp[i, r, 0] = rz[r, 0]
            rp[i, r, 1] = rz[r, 1] * c + rz[r, 2] * s
            rp[i, r, 2] = -rz[r, 1] * s + rz[r, 2] * c
        thrust = p[P_SPIN + i] * thrust_scale[i] * p[P_KF] * speed[i] * abs(speed[i])   # eq (4)
        f0, f1, f2 = rp[i, 0, 2] * thrust, rp[i, 1, 2] * thrust, rp[i, 2, 2] * thrust
        o0, o1, o2 = p[P_ORIGIN + 3 * i], p[P_ORIGIN + 3 * i + 1], p[P_ORIGIN + 3 * i + 2]
        wrench[0] += f0
        wrench[1] += f1
        wrench[2] += f2
        wrench[3] += o1 * f2 - o2 * f1                                              # eq (5)
        wrench[4] += o2 * f0 - o0 * f2
        wrench[5] += o0 * f1 - o1 * f0
        for r in range(3):                                                          # + B_R_Pi I_P B_R_Pi^T
            for c2 in range(3):
                acc = 0.0
                for a in range(3):
                    for b in range(3):
                        acc += rp[i, r, a] * i_p[a, b] * rp[i, c2, b]
                j[r, c2] += acc
    # Inverse of the (symmetric, well-conditioned) total inertia by cofactors, in place.
    c00 = j[1, 1] * j[2, 2] - j[1, 2] * j[2, 1]
    c01 = j[1, 2] * j[2, 0] - j[1, 0] * j[2, 2]
    c02 = j[1, 0] * j[2, 1] - j[1, 1] * j[2, 0]
    c10 = j[0, 2] * j[2, 1] - j[0, 1] * j[2, 2]
    c11 = j[0, 0] * j[2, 2] - j[0, 2] * j[2, 0]
    c12 = j[0, 1] * j[2, 0] - j[0, 0] * j[2, 1]
    c20 = j[0, 1] * j[1, 2] - j[0, 2] * j[1, 1]
    c21 = j[0, 2] * j[1, 0] - j[0, 0] * j[1, 2]
    c22 = j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]
    inv_det = 1.0 / (j[0, 0] * c00 + j[0, 1] * c01 + j[0, 2] * c02)
    j[0, 0], j[0, 1], j[0, 2] = c00 * inv_det, c10 * inv_det, c20 * inv_det
    j[1, 0], j[1, 1], j[1, 2] = c01 * inv_det, c11 * inv_det, c21 * inv_det
    j[2, 0], j[2, 1], j[2, 2] = c02 * inv_det, c12 * inv_det, c22 * inv_det


@njit(**JIT)
def _derivatives(p, x, u, work, x_dot):
    """x_dot = f(x, u), eqs (1), (3), (6); _input_terms must have filled work."""
    rp = work[_W_RP:_W_RP + 36].reshape((4, 3, 3))
    j_inv = work[_W_INERTIA_INV:_W_INERTIA_INV + 9]
    wrench = work[_W_WRENCH:_W_WRENCH + 6]
    i_b = p[P_I_B:P_I_B + 9]
    i_p = p[P_I_P:P_I_P + 9]
    km = p[P_KM]
    speed, rotor_accel = u[U_ROTOR_SPEED], u[U_ROTOR_ACCEL]
    tilt_rates, tilt_accel = u[U_TILT_RATE], u[U_TILT_ACCEL]
    omega = x[S_OMEGA]
    w0, w1, w2 = omega[0], omega[1], omega[2]
    ib_w = (i_b[0] * w0 + i_b[1] * w1 + i_b[2] * w2,
            i_b[3] * w0 + i_b[4] * w1 + i_b[5] * w2,
            i_b[6] * w0 + i_b[7] * w1 + i_b[8] * w2)
    t0 = wrench[3] - (w1 * ib_w[2] - w2 * ib_w[1])
    t1 = wrench[4] - (w2 * ib_w[0] - w0 * ib_w[2])
    t2 = wrench[5] - (w0 * ib_w[1] - w1 * ib_w[0])
    for i in range(4):
        tilt_rate = tilt_rates[i]
        # Angular velocity of P_i in its own frame, and its rate without the omega_dot_B term.
        v0 = rp[i, 0, 0] * w0 + rp[i, 1, 0] * w1 + rp[i, 2, 0] * w2
        v1 = rp[i, 0, 1] * w0 + rp[i, 1, 1] * w1 + rp[i, 2, 1] * w2
        v2 = rp[i, 0, 2] * w0 + rp[i, 1, 2] * w1 + rp[i, 2, 2] * w2
        op0, op1, op2 = v0 + tilt_rate, v1, v2 + speed[i]
        od0 = tilt_accel[i]                          # -alpha_dot e_x x v + (alpha_ddot, 0, wbar_dot)
        od1 = tilt_rate * v2
        od2 = -tilt_rate * v1 + rotor_accel[i]
        tau_ext_z = -km * op2 * abs(op2)                                            # eq (2)
        ipo = (i_p[0] * op0 + i_p[1] * op1 + i_p[2] * op2,
               i_p[3] * op0 + i_p[4] * op1 + i_p[5] * op2,
               i_p[6] * op0 + i_p[7] * op1 + i_p[8] * op2)
        # Eq (1) in F_Pi, which tilts with the arm but does not spin: the gyroscopic term is
        # the frame's own rate (op0, op1, v2) x I_P omega_P.
        r0 = i_p[0] * od0 + i_p[1] * od1 + i_p[2] * od2 + (op1 * ipo[2] - v2 * ipo[1])
        r1 = i_p[3] * od0 + i_p[4] * od1 + i_p[5] * od2 + (v2 * ipo[0] - op0 * ipo[2])
        r2 = i_p[6] * od0 + i_p[7] * od1 + i_p[8] * od2 + (op0 * ipo[1] - op1 * ipo[0]) - tau_ext_z
        t0 -= rp[i, 0, 0] * r0 + rp[i, 0, 1] * r1 + rp[i, 0, 2] * r2
        t1 -= rp[i, 1, 0] * r0 + rp[i, 1, 1] * r1 + rp[i, 1, 2] * r2
        t2 -= rp[i, 2, 0] * r0 + rp[i, 2, 1] * r1 + rp[i, 2, 2] * r2
    q = x[S_Q]
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    r = _rot(q0, q1, q2, q3)
    m = p[P_MASS]
    v, p_dot, v_dot, q_dot, omega_dot = x[S_V], x_dot[S_P], x_dot[S_V], x_dot[S_Q], x_dot[S_OMEGA]
    for k in range(3):
        p_dot[k] = v[k]
        v_dot[k] = (r[3 * k] * wrench[0] + r[3 * k + 1] * wrench[1] + r[3 * k + 2] * wrench[2]) / m   # eq (6)
        omega_dot[k] = j_inv[3 * k] * t0 + j_inv[3 * k + 1] * t1 + j_inv[3 * k + 2] * t2              # eq (3)
    v_dot[2] -= p[P_G]
    q_dot[0] = 0.5 * (-q1 * w0 - q2 * w1 - q3 * w2)
    q_dot[1] = 0.5 * (q0 * w0 + q2 * w2 - q3 * w1)
    q_dot[2] = 0.5 * (q0 * w1 - q1 * w2 + q3 * w0)
    q_dot[3] = 0.5 * (q0 * w2 + q1 * w1 - q2 * w0)


@njit(**JIT)
def wrench_kernel(p, u, out, work):
    """Thrust force [N; B] and moment tau_B [N m; B] (eqs (4)-(5)) into out (6,)."""
    _input_terms(p, u, work)
    for k in range(6):
        out[k] = work[_W_WRENCH + k]


@njit(**JIT)
def derivatives_kernel(p, x, u, x_dot, work):
    """x_dot (13,) = f(x, u) as Plant.derivatives."""
    _input_terms(p, u, work)
    _derivatives(p, x, u, work, x_dot)


@njit(**JIT)
def step_kernel(p, x, u, dt_s, ground, on_ground, x_out, aux, work):
    """One RK4 step x -> x_out with u held, then the ground, as Plant.step; returns on_ground."""
    _input_terms(p, u, work)
    k = work[_W_K:_W_K + 4 * N_STATE].reshape((4, N_STATE))
    stage = work[_W_STAGE:_W_STAGE + N_STATE]
    _derivatives(p, x, u, work, k[0])
    for s in range(1, 4):
        h = dt_s if s == 3 else 0.5 * dt_s
        for n in range(N_STATE):
            stage[n] = x[n] + h * k[s - 1, n]
        _derivatives(p, stage, u, work, k[s])
    sixth = dt_s / 6.0
    for n in range(N_STATE):
        x_out[n] = x[n] + (k[0, n] + 2.0 * k[1, n] + 2.0 * k[2, n] + k[3, n]) * sixth
    p_new, v_new, q_new, omega_new = x_out[S_P], x_out[S_V], x_out[S_Q], x_out[S_OMEGA]
    norm = math.sqrt(q_new[0] * q_new[0] + q_new[1] * q_new[1] + q_new[2] * q_new[2] + q_new[3] * q_new[3])
    for n in range(4):
        q_new[n] /= norm
    a_w, specific_force = aux[A_ACCEL], aux[A_SPECIFIC_FORCE]
    for n in range(3):
        a_w[n] = k[0, 3 + n]                       # v_dot at the start of the step
    if ground:
        if p_new[2] > 0.0:
            on_ground = False
        else:
            # A rigid, level ground at z = 0: it rests until the thrust carries the weight.
            r = _rot(q_new[0], q_new[1], q_new[2], q_new[3])
            wrench = work[_W_WRENCH:_W_WRENCH + 3]
            lift = r[6] * wrench[0] + r[7] * wrench[1] + r[8] * wrench[2]
            p_new[2] = 0.0
            v_new[2] = max(v_new[2], 0.0)
            if lift < p[P_MASS] * p[P_G]:
                # Friction holds it in place and the landing gear levels it (yaw kept).
                qw, qx, qy, qz = q_new[0], q_new[1], q_new[2], q_new[3]
                yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                q_new[0], q_new[1], q_new[2], q_new[3] = math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)
                p_new[0], p_new[1] = x[0], x[1]
                for n in range(3):
                    v_new[n] = 0.0
                    omega_new[n] = 0.0
                    a_w[n] = 0.0
                on_ground = True
    r = _rot(q_new[0], q_new[1], q_new[2], q_new[3])
    for n in range(3):                             # R_WB^T (a_W + g e_z)
        specific_force[n] = r[n] * a_w[0] + r[3 + n] * a_w[1] + r[6 + n] * (a_w[2] + p[P_G])
    return on_ground


class FastPlant:
    """firmware_sim.plant.Plant on the compiled kernels: same attributes, methods and results.

    state is a PlantState whose arrays view the flat state; every step makes a new one (as
    Plant does), so a state held from before a step keeps its values. Replacing state or one
    of its arrays is picked up at the next step.
    """

    def __init__(self, model: VehicleModel, state: PlantState | None = None, ground: bool = True) -> None:
        self.model = model
        self.state = state or PlantState()
        self.ground = ground
        self._x = np.zeros(N_STATE)
        self._views = (None, None, None, None)
        self._u = np.zeros(N_INPUTS)
        self._work = np.zeros(N_WORK)
        self._scratch = np.zeros(N_STATE)
        self.on_ground = ground and self.state.p_W_m[2] <= 0.0
        self.a_W_mps2 = np.zeros(3)
        self.specific_force_B_mps2 = quat_to_rot(self.state.q_WB).T @ np.array([0.0, 0.0, model.gravity_mps2])

    @property
    def model(self) -> VehicleModel:
        return self._model

    @model.setter
    def model(self, model: VehicleModel) -> None:
        self._model = model
        self.params = pack_params(model)

    def _flat_state(self) -> np.ndarray:
        """The flat array behind self.state, repacked if state or its arrays were replaced."""
        s = self.state
        v = self._views
        if s.p_W_m is v[0] and s.v_W_mps is v[1] and s.q_WB is v[2] and s.omega_B_radps is v[3]:
            return self._x
        x = np.empty(N_STATE)         # a fresh array: states handed out before keep their values
        pack_state(s, x)
        return x

    def wrench(self, inputs: PropellerInputs) -> tuple[np.ndarray, np.ndarray]:
        """Thrust force [N; B] and the moment of the thrusts tau_B [N m; B], eqs (4)-(5)."""
        pack_inputs(inputs, self._u)
        out = np.empty(6)
        wrench_kernel(self.params, self._u, out, self._work)
        return out[:3], out[3:]

    def derivatives(self, state: PlantState, inputs: PropellerInputs) -> tuple[np.ndarray, ...]:
        """(p_dot, v_dot, q_dot, omega_dot) of eqs (1), (3), (6)."""
        pack_state(state, self._scratch)
        pack_inputs(inputs, self._u)
        x_dot = np.empty(N_STATE)
        derivatives_kernel(self.params, self._scratch, self._u, x_dot, self._work)
        return x_dot[S_P], x_dot[S_V], x_dot[S_Q], x_dot[S_OMEGA]

    def step(self, inputs: PropellerInputs, dt_s: float) -> PlantState:
        """Advance by dt_s with the inputs held (classic RK4), then apply the ground."""
        x = self._flat_state()
        pack_inputs(inputs, self._u)
        x_new = np.empty(N_STATE)
        aux = np.empty(N_AUX)
        self.on_ground = bool(step_kernel(self.params, x, self._u, float(dt_s), bool(self.ground),
                                          bool(self.on_ground), x_new, aux, self._work))
        self._x = x_new
        self.state = state_view(x_new)
        s = self.state
        self._views = (s.p_W_m, s.v_W_mps, s.q_WB, s.omega_B_radps)
        self.a_W_mps2 = aux[A_ACCEL]
        self.specific_force_B_mps2 = aux[A_SPECIFIC_FORCE]
        return s
