"""The compiled fast path of the control law (13), (15)-(17), (19): one numba kernel.

controller.law is the executable specification; this module computes the same quantities
from closed forms on flat float64 arrays, with no allocation inside the kernel, for the
firmware's 1 kHz loop. Model and gains are packed once into a parameter vector.

Eq (13) is taken, as in the specification, in the scaled inputs A_s = A S, S = diag(w_rest^2 I_4,
I_4): u = S (z_s + A_s^+ (r - A_s z_s)) with z_s = S^-1 z, i.e. u = z + S A_s^+ (r - A z). The
pseudo-inverse is not formed: A_s^+ d is the minimum-norm solution from a Householder QR of
A_s^T, whose error grows with cond(A_s) where the normal equations' grows with cond(A_s)^2
(cond(A_s) is 10-40 in flight but rises as a rotor nears a stop; unscaled, cond(A) ~ 1e6).
sigma_min(A_s) comes from one-sided Jacobi on the triangular factor: accurate like LAPACK's
SVD whatever the conditioning or the gaps between singular values, at ~2.5 us, a third of the
law's cost. It is a diagnostic, nothing the law uses: law_kernel leaves the factor in its work
array and sigma_min_kernel computes it from there for the ticks someone reads it on.

Flat layouts (index slices below), all float64, C-contiguous:
  controller state x (8,) = [w (4) rad^2/s^2, alpha (4) rad];
  measurement (26,) = [p_W (3) m, v_W (3) m/s, R_WB row-major (9), omega_B (3) rad/s, a_W (3) m/s^2,
                       omega_dot_B (3) rad/s^2, has a_W, has omega_dot_B (1.0 or 0.0)]: measured
                       accelerations, where present, replace the model's in (15), (17);
  reference (30,) = [p, v, a, j (W; 3 each), R_WD row-major (9), omega_D, omega_dot_D, omega_ddot_D (3 each)];
  disturbance (3,) = torque_B [N m; B] fed forward into omega_dot (zeros: the paper's law);
  output (22,) = [w_dot (4), tilt_rate (4), jerk_ref (3), omega_ddot_ref (3), e_p (3), e_R (3), H,
                  sigma_min_A (of A S, as controller.law; written by the caller, sigma_min_kernel)].
"""

from __future__ import annotations

import math

import numpy as np

from controller.jit import JIT, compile_for, njit
from controller.law import ControllerState, ControlOutput, Gains, Measurement
from controller.trajectory import ReferenceSample
from controller.vehicle_model import VehicleModel

# Parameter vector.
P_MASS, P_G, P_KF, P_KM, P_L = 0, 1, 2, 3, 4
P_IB_INV = 5                      # 9 entries: I_B^-1 row-major [1/(kg m^2)]
P_W_MIN, P_W_REST, P_W_MAX = 14, 15, 16
P_KP1, P_KP2, P_KP3, P_KW1, P_KW2, P_KW3 = 17, 18, 19, 20, 21, 22
P_KH, P_KH1, P_KH2 = 23, 24, 25
N_PARAMS = 26

X_W, X_ALPHA = slice(0, 4), slice(4, 8)
N_X = 8
M_P, M_V, M_R, M_OMEGA = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18)
M_A, M_OMEGA_DOT, M_HAS_A, M_HAS_OMEGA_DOT = slice(18, 21), slice(21, 24), 24, 25
N_MEAS = 26
R_P, R_V, R_A, R_J = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
R_R, R_OMEGA, R_OMEGA_DOT, R_OMEGA_DDOT = slice(12, 21), slice(21, 24), slice(24, 27), slice(27, 30)
N_REF = 30
N_DIST = 3
O_W_DOT, O_TILT_RATE, O_JERK, O_OMEGA_DDOT = slice(0, 4), slice(4, 8), slice(8, 11), slice(11, 14)
O_E_P, O_E_R, O_H, O_SIGMA_MIN = slice(14, 17), slice(17, 20), 20, 21
N_OUT = 22

# Workspace: A^T, then A_s^T (8x6; after the QR, R above the diagonal and the reflectors on
# and below it), the Jacobi copy of R (6x6), then beta (6), diag R (6), r - A z (6), y (8), z (4).
_W_AT, _W_G, _W_BETA, _W_RDIAG, _W_D, _W_Y, _W_Z = 0, 48, 84, 90, 96, 102, 110
N_WORK = 114

# The specification's barrier margin (controller.nullspace).
_BARRIER_MARGIN_RADPS = 1.0
# One-sided Jacobi: rotate a column pair while |g_p . g_q| > tol |g_p| |g_q|; the sweep cap is a guard.
_JACOBI_TOL = 1e-15
_JACOBI_MAX_SWEEPS = 30


def pack_params(model: VehicleModel, gains: Gains) -> np.ndarray:
    """Model and gains as the (N_PARAMS,) float64 vector the kernel reads."""
    p = np.zeros(N_PARAMS)
    p[P_MASS], p[P_G], p[P_KF], p[P_KM], p[P_L] = (model.mass_kg, model.gravity_mps2, model.k_f_Ns2,
                                                     model.k_m_Nms2, model.arm_length_m)
    p[P_IB_INV:P_IB_INV + 9] = np.linalg.inv(model.I_B_kgm2).ravel()
    p[P_W_MIN], p[P_W_REST], p[P_W_MAX] = (model.rotor_speed_min_radps, model.rotor_speed_rest_radps,
                                           model.rotor_speed_max_radps)
    p[P_KP1], p[P_KP2], p[P_KP3] = gains.k_p1, gains.k_p2, gains.k_p3
    p[P_KW1], p[P_KW2], p[P_KW3] = gains.k_w1, gains.k_w2, gains.k_w3
    p[P_KH], p[P_KH1], p[P_KH2] = gains.k_h, gains.k_h1, gains.k_h2
    return p


def pack_measurement(meas: Measurement, out: np.ndarray) -> None:
    """Write a Measurement into a flat (N_MEAS,) array."""
    out[M_P] = meas.p_W_m
    out[M_V] = meas.v_W_mps
    out[M_R] = meas.R_WB.ravel()
    out[M_OMEGA] = meas.omega_B_radps
    out[M_HAS_A] = meas.a_W_mps2 is not None
    out[M_A] = 0.0 if meas.a_W_mps2 is None else meas.a_W_mps2
    out[M_HAS_OMEGA_DOT] = meas.omega_dot_B_radps2 is not None
    out[M_OMEGA_DOT] = 0.0 if meas.omega_dot_B_radps2 is None else meas.omega_dot_B_radps2


def pack_reference(ref: ReferenceSample, out: np.ndarray) -> None:
    """Write a ReferenceSample into a flat (N_REF,) array."""
    out[R_P] = ref.p_W_m
    out[R_V] = ref.v_W_mps
    out[R_A] = ref.a_W_mps2
    out[R_J] = ref.j_W_mps3
    out[R_R] = ref.R_WD.ravel()
    out[R_OMEGA] = ref.omega_D_radps
    out[R_OMEGA_DOT] = ref.omega_dot_D_radps2
    out[R_OMEGA_DDOT] = ref.omega_ddot_D_radps3


def reference_view(ref: np.ndarray) -> ReferenceSample:
    """A ReferenceSample whose arrays are views into a flat (N_REF,) array (pack_reference's inverse)."""
    return ReferenceSample(ref[R_P], ref[R_V], ref[R_A], ref[R_J], ref[R_R].reshape(3, 3), ref[R_OMEGA],
                           ref[R_OMEGA_DOT], ref[R_OMEGA_DDOT])


@njit(**JIT)
def _h_and_slope(speed, p):
    """h(x) of eq (18) and dh/dx at rotor speed x [rad/s], as controller.nullspace."""
    w_min, w_rest, w_max = p[P_W_MIN], p[P_W_REST], p[P_W_MAX]
    k_h1, k_h2 = p[P_KH1], p[P_KH2]
    x = min(max(speed, w_min + _BARRIER_MARGIN_RADPS), w_max - _BARRIER_MARGIN_RADPS)
    if x <= w_rest:
        gamma_1 = math.pi / (2.0 * (w_rest - w_min))
        t = math.tan(gamma_1 * (x - w_rest))
        return k_h1 * t * t, 2.0 * k_h1 * t * (1.0 + t * t) * gamma_1
    d, e = x - w_rest, x - w_max
    return k_h2 * d * d - d * d / e, 2.0 * k_h2 * d - (2.0 * d * e - d * d) / (e * e)


@njit(**JIT)
def _propeller_columns(i, s, c, kf, km, arm):
    """Column i of Jbar = [F; tau] (eq (8)) and of d jbar_i / d alpha_i (eq (11))."""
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


@njit(**JIT)
def _set_a_column(at, col, v, r_wb, ib, m):
    """Row col of A^T = J_R v, J_R = blockdiag(R_WB / m, I_B^-1) (eq (9))."""
    for r in range(3):
        at[col, r] = (r_wb[3 * r] * v[0] + r_wb[3 * r + 1] * v[1] + r_wb[3 * r + 2] * v[2]) / m
        at[col, 3 + r] = ib[3 * r] * v[3] + ib[3 * r + 1] * v[4] + ib[3 * r + 2] * v[5]


@njit(**JIT)
def _smallest_singular_value(g):
    """sigma_min of the (6, 6) matrix g by one-sided (Hestenes) Jacobi; g is overwritten."""
    n = g.shape[1]
    for _sweep in range(_JACOBI_MAX_SWEEPS):
        rotated = False
        for ip in range(n - 1):
            for iq in range(ip + 1, n):
                a = 0.0
                b = 0.0
                c = 0.0
                for k in range(n):
                    a += g[k, ip] * g[k, ip]
                    b += g[k, iq] * g[k, iq]
                    c += g[k, ip] * g[k, iq]
                if abs(c) <= _JACOBI_TOL * math.sqrt(a * b):
                    continue
                rotated = True
                zeta = (b - a) / (2.0 * c)
                t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                cs = 1.0 / math.sqrt(1.0 + t * t)
                sn = cs * t
                for k in range(n):
                    gp, gq = g[k, ip], g[k, iq]
                    g[k, ip] = cs * gp - sn * gq
                    g[k, iq] = sn * gp + cs * gq
        if not rotated:
            break
    smallest = math.inf
    for j in range(n):
        s = 0.0
        for k in range(n):
            s += g[k, j] * g[k, j]
        smallest = min(smallest, math.sqrt(s))
    return smallest


LAW_KERNEL_SIGNATURE = "b1(f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1])"


@njit(**JIT)
def law_kernel(p, x, meas, ref, dist, out, work):
    """Evaluate the law (13) into out (N_OUT,); work is a (N_WORK,) scratch array.

    Returns False (out then partly written) if a row of A depends exactly on the others,
    where the specification's inverse of A_s A_s^T raises LinAlgError.
    """
    m, kf, km, arm = p[P_MASS], p[P_KF], p[P_KM], p[P_L]
    ib = p[P_IB_INV:P_IB_INV + 9]
    w, alpha = x[X_W], x[X_ALPHA]
    p_m, v_m, r_wb, omega = meas[M_P], meas[M_V], meas[M_R], meas[M_OMEGA]
    p_d, v_d, a_d, j_d = ref[R_P], ref[R_V], ref[R_A], ref[R_J]
    r_wd, omega_d, omega_dot_d, omega_ddot_d = ref[R_R], ref[R_OMEGA], ref[R_OMEGA_DOT], ref[R_OMEGA_DDOT]
    out_jerk, out_omega_ddot, out_e_p, out_e_r = out[O_JERK], out[O_OMEGA_DDOT], out[O_E_P], out[O_E_R]
    w_scale = p[P_W_REST] ** 2                     # S = diag(w_rest^2 I_4, I_4)
    at = work[_W_AT:_W_AT + 48].reshape((8, 6))
    beta = work[_W_BETA:_W_BETA + 6]
    rdiag = work[_W_RDIAG:_W_RDIAG + 6]
    d = work[_W_D:_W_D + 6]
    y = work[_W_Y:_W_Y + 8]
    z = work[_W_Z:_W_Z + 4]

    # F w and tau w (eq (8)); A = J_R [Jbar, sum_i d jbar_i/d alpha_i w_i] (eqs (11)-(12)),
    # stored as A^T, unscaled until r - A z is formed, then scaled to A_s^T.
    fw0 = fw1 = fw2 = tw0 = tw1 = tw2 = 0.0
    for i in range(4):
        jb, dj = _propeller_columns(i, math.sin(alpha[i]), math.cos(alpha[i]), kf, km, arm)
        wi = w[i]
        fw0 += jb[0] * wi
        fw1 += jb[1] * wi
        fw2 += jb[2] * wi
        tw0 += jb[3] * wi
        tw1 += jb[4] * wi
        tw2 += jb[5] * wi
        _set_a_column(at, i, jb, r_wb, ib, m)
        _set_a_column(at, 4 + i, (dj[0] * wi, dj[1] * wi, dj[2] * wi, dj[3] * wi, dj[4] * wi, dj[5] * wi),
                      r_wb, ib, m)

    # Eq (7) on the controller's own w and alpha, plus the optional torque feedforward;
    # measured accelerations replace them where given.
    if meas[M_HAS_A] != 0.0:
        a_meas = meas[M_A]
        a_w = (a_meas[0], a_meas[1], a_meas[2])
    else:
        a_w = ((r_wb[0] * fw0 + r_wb[1] * fw1 + r_wb[2] * fw2) / m,
               (r_wb[3] * fw0 + r_wb[4] * fw1 + r_wb[5] * fw2) / m,
               (r_wb[6] * fw0 + r_wb[7] * fw1 + r_wb[8] * fw2) / m - p[P_G])
    if meas[M_HAS_OMEGA_DOT] != 0.0:
        omega_dot_meas = meas[M_OMEGA_DOT]
        omega_dot = (omega_dot_meas[0], omega_dot_meas[1], omega_dot_meas[2])
    else:
        t0, t1, t2 = tw0 + dist[0], tw1 + dist[1], tw2 + dist[2]
        omega_dot = (ib[0] * t0 + ib[1] * t1 + ib[2] * t2,
                     ib[3] * t0 + ib[4] * t1 + ib[5] * t2,
                     ib[6] * t0 + ib[7] * t1 + ib[8] * t2)

    # e_R (eq (16)): with M = R_WB^T R_WD, [M - M^T]v / 2.
    m01 = r_wb[0] * r_wd[1] + r_wb[3] * r_wd[4] + r_wb[6] * r_wd[7]
    m10 = r_wb[1] * r_wd[0] + r_wb[4] * r_wd[3] + r_wb[7] * r_wd[6]
    m02 = r_wb[0] * r_wd[2] + r_wb[3] * r_wd[5] + r_wb[6] * r_wd[8]
    m20 = r_wb[2] * r_wd[0] + r_wb[5] * r_wd[3] + r_wb[8] * r_wd[6]
    m12 = r_wb[1] * r_wd[2] + r_wb[4] * r_wd[5] + r_wb[7] * r_wd[8]
    m21 = r_wb[2] * r_wd[1] + r_wb[5] * r_wd[4] + r_wb[8] * r_wd[7]
    e_r = (0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01))

    # Eqs (15), (17); the drift b is R_WB [omega]^ F w / m on the force rows, zero on the torque rows.
    fwx = (omega[1] * fw2 - omega[2] * fw1, omega[2] * fw0 - omega[0] * fw2, omega[0] * fw1 - omega[1] * fw0)
    for r in range(3):
        e_p = p_d[r] - p_m[r]
        jerk = j_d[r] + p[P_KP1] * (a_d[r] - a_w[r]) + p[P_KP2] * (v_d[r] - v_m[r]) + p[P_KP3] * e_p
        omega_ddot = (omega_ddot_d[r] + p[P_KW1] * (omega_dot_d[r] - omega_dot[r])
                      + p[P_KW2] * (omega_d[r] - omega[r]) + p[P_KW3] * e_r[r])
        out_e_p[r] = e_p
        out_e_r[r] = e_r[r]
        out_jerk[r] = jerk
        out_omega_ddot[r] = omega_ddot
        d[r] = jerk - (r_wb[3 * r] * fwx[0] + r_wb[3 * r + 1] * fwx[1] + r_wb[3 * r + 2] * fwx[2]) / m
        d[3 + r] = omega_ddot

    # H (eq (18)) and z = -k_H [grad_w H; 0] (eq (19)), as controller.nullspace.
    cost = 0.0
    for i in range(4):
        speed = math.sqrt(abs(w[i]))
        cost += _h_and_slope(speed, p)[0]
        speed = max(speed, p[P_W_MIN] + _BARRIER_MARGIN_RADPS)
        z[i] = -p[P_KH] * (_h_and_slope(speed, p)[1] * math.copysign(1.0, w[i]) / (2.0 * speed))
    out[O_H] = cost
    for r in range(6):
        acc = d[r]
        for i in range(4):
            acc -= at[i, r] * z[i]
        d[r] = acc
    for i in range(4):
        for r in range(6):
            at[i, r] *= w_scale

    # Householder QR A_s^T = Q R: reflector k is H_k = I - beta_k v v^T with v = at[k:, k].
    for k in range(6):
        norm_sq = 0.0
        for i in range(k, 8):
            norm_sq += at[i, k] * at[i, k]
        norm = math.sqrt(norm_sq)
        if norm == 0.0:
            return False
        x0 = at[k, k]
        rdiag[k] = -math.copysign(norm, x0)
        at[k, k] = x0 - rdiag[k]
        beta[k] = 1.0 / (norm * (norm + abs(x0)))
        for j in range(k + 1, 6):
            s = 0.0
            for i in range(k, 8):
                s += at[i, k] * at[i, j]
            s *= beta[k]
            for i in range(k, 8):
                at[i, j] -= s * at[i, k]

    # Minimum-norm solution of A_s y = d: R^T y' = d (forward substitution), y = Q [y'; 0].
    for k in range(6):
        acc = d[k]
        for i in range(k):
            acc -= at[i, k] * y[i]
        y[k] = acc / rdiag[k]
    y[6] = 0.0
    y[7] = 0.0
    for k in range(5, -1, -1):
        s = 0.0
        for i in range(k, 8):
            s += at[i, k] * y[i]
        s *= beta[k]
        for i in range(k, 8):
            y[i] -= s * at[i, k]
    out_w_dot, out_tilt_rate = out[O_W_DOT], out[O_TILT_RATE]
    for i in range(4):
        out_w_dot[i] = z[i] + w_scale * y[i]                   # eq (13): u = z + S A_s^+ (r - A z)
        out_tilt_rate[i] = y[4 + i]

    return True


SIGMA_MIN_KERNEL_SIGNATURE = "f8(f8[::1])"


@njit(**JIT)
def sigma_min_kernel(work):
    """sigma_min(A_s) of the last law_kernel call that returned True on this work array
    (sigma_min(A_s) = sigma_min(R), R of its QR)."""
    at = work[_W_AT:_W_AT + 48].reshape((8, 6))
    rdiag = work[_W_RDIAG:_W_RDIAG + 6]
    g = work[_W_G:_W_G + 36].reshape((6, 6))
    for i in range(6):
        for j in range(6):
            g[i, j] = rdiag[i] if i == j else (at[i, j] if j > i else 0.0)
    return _smallest_singular_value(g)


class FastLaw:
    """controller.law.compute for one model and gain set, on the compiled kernel."""

    def __init__(self, model: VehicleModel, gains: Gains) -> None:
        compile_for(law_kernel, LAW_KERNEL_SIGNATURE)        # compute_arrays takes the caller's arrays
        compile_for(sigma_min_kernel, SIGMA_MIN_KERNEL_SIGNATURE)
        self.update(model, gains)
        self._x = np.zeros(N_X)
        self._meas = np.zeros(N_MEAS)
        self._ref = np.zeros(N_REF)
        self._dist = np.zeros(N_DIST)
        self._out = np.zeros(N_OUT)
        self._work = np.zeros(N_WORK)

    def update(self, model: VehicleModel, gains: Gains) -> None:
        """Repack the parameter vector after a model or gain change."""
        self.model = model
        self.gains = gains
        self.params = pack_params(model, gains)

    def compute_arrays(self, x: np.ndarray, meas: np.ndarray, ref: np.ndarray, dist: np.ndarray,
                       out: np.ndarray) -> None:
        """The law on flat arrays (module docstring layouts), writing into out (N_OUT,).

        Raises np.linalg.LinAlgError where A loses row rank exactly, as the specification does.
        """
        if not law_kernel(self.params, x, meas, ref, dist, out, self._work):
            raise np.linalg.LinAlgError("Singular matrix: A(alpha, w) has lost row rank")
        out[O_SIGMA_MIN] = sigma_min_kernel(self._work)

    def compute(self, state: ControllerState, meas: Measurement, ref: ReferenceSample,
                torque_disturbance_B_Nm: np.ndarray | None = None) -> ControlOutput:
        """Same arguments, semantics and result as controller.law.compute."""
        self._x[X_W] = state.w
        self._x[X_ALPHA] = state.alpha_rad
        pack_measurement(meas, self._meas)
        pack_reference(ref, self._ref)
        self._dist[:] = 0.0 if torque_disturbance_B_Nm is None else torque_disturbance_B_Nm
        out = self._out
        self.compute_arrays(self._x, self._meas, self._ref, self._dist, out)
        return ControlOutput(
            w_dot=out[O_W_DOT].copy(), tilt_rate_radps=out[O_TILT_RATE].copy(),
            jerk_ref_W_mps3=out[O_JERK].copy(), omega_ddot_ref_radps3=out[O_OMEGA_DDOT].copy(),
            e_p_W_m=out[O_E_P].copy(), e_R_rad=out[O_E_R].copy(), H=float(out[O_H]),
            sigma_min_A=float(out[O_SIGMA_MIN]),
        )
