"""Evaluation of the reference: the one implementation of sampling p_d, R_d and their derivatives.

controller.reference plans (rest-to-rest profiles, exponential transients, attitude chains)
and packs its structure into a flat float64 "program", once per change; `sample` evaluates a
program at a time into a REFERENCE record. The loop calls it every tick, the planner when it
needs the reference's present state.

Program layout. Header: [next fold time, position rows, has piece, segments, factors]. Then
the position channel: [rest p (3)] if no rows, else [piece t0, lam] if a piece, the segments
[start, profile (N_PROFILE)] each, and the evaluation matrix (rows x 12): [p, v, a, j] =
[1, piece basis (7), segment s..s''' (4 each)] @ M. Then the attitude channel: [rest R (9)] if
no factors; else, for one factor, its evaluation matrix (6 x 18), or for several, R_base,
R_base K, R_base K^2 (9 each); then each factor: [axis, u (3), kind, function (FN_SIZE)], kind
0 = a profile [start, profile], kind 1 = an exponential transient [t0, lam, p0, p1, p2, end,
final, dc (16)]. The attitude is R_base B_1(t) ... B_n(t), B_i = exp([u_i]^ phi_i(t)) about an
axis fixed in B_i's own frame.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: The desired pose and its derivatives at one instant, as eqs (15)-(17) consume them.
REFERENCE = np.dtype([
    ("p_W_m", "f8", (3,)),                  # desired position [m; W]
    ("v_W_mps", "f8", (3,)),                # its velocity [m/s; W]
    ("a_W_mps2", "f8", (3,)),               # acceleration [m/s^2; W]
    ("j_W_mps3", "f8", (3,)),               # jerk [m/s^3; W]
    ("R_WD", "f8", (3, 3)),                 # desired attitude, desired frame D -> W
    ("omega_D_radps", "f8", (3,)),          # vee(R_WD^T dR_WD/dt) [rad/s; D]
    ("omega_dot_D_radps2", "f8", (3,)),     # its time derivative [rad/s^2; D]
    ("omega_ddot_D_radps3", "f8", (3,)),    # second time derivative [rad/s^3; D]
])

#: A RestToRestProfile: distance, v_peak, t_accel, duration, s where the cruise starts, k_acc, k_jerk.
N_PROFILE = 7
H_FOLD, H_ROWS, H_PIECE, H_SEGMENTS, H_FACTORS = 0, 1, 2, 3, 4
N_HEAD = 5
FN_SIZE = 23
N_FACTOR = 5 + FN_SIZE
KIND_PROFILE, KIND_TRANSIENT = 0.0, 1.0


@njit(cache=True, inline="always")
def _ramp_up(q, k, t):
    """The profile at q[k:] in its first phase: v_peak*S(t/T_a), S(x) = 10x^3 - 15x^4 + 6x^5,
    and its integral and two derivatives."""
    v_peak, t_accel, k_acc, k_jerk = q[k + 1], q[k + 2], q[k + 5], q[k + 6]
    x = t / t_accel
    x2 = x * x
    y = 1.0 - x
    return (v_peak * t_accel * x2 * x2 * (2.5 + x * (x - 3.0)),
            v_peak * x2 * x * (10.0 + x * (6.0 * x - 15.0)),
            k_acc * 30.0 * x2 * y * y,
            k_jerk * 60.0 * x * y * (1.0 - 2.0 * x))


@njit(cache=True, inline="always")
def profile_sample(q: np.ndarray, k: int, t: float):
    """(s, s', s'', s''') at t after the start of the profile at q[k:]; at rest before and after."""
    distance, v_peak, t_accel, duration, s_cruise0 = q[k], q[k + 1], q[k + 2], q[k + 3], q[k + 4]
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if t >= duration:
        return distance, 0.0, 0.0, 0.0
    if t < t_accel:
        return _ramp_up(q, k, t)
    t_down = duration - t
    if t_down < t_accel:
        s, v, a, j = _ramp_up(q, k, t_down)          # symmetry: s(T - t) = distance - s(t)
        return distance - s, v, -a, j
    return s_cruise0 + v_peak * (t - t_accel), v_peak, 0.0, 0.0


@njit(cache=True, inline="always")
def function_sample(q: np.ndarray, k: int, kind: float, t: float):
    """The scalar function at q[k:] and its first three derivatives at t: a profile started at
    q[k] (kind 0), or x = P(tau) - exp(-lam tau) f(tau), tau = t - t0 (kind 1, see reference)."""
    if kind == KIND_PROFILE:
        return profile_sample(q, k + 1, t - q[k])
    t0, lam, p0, p1, p2, end_s, final = q[k], q[k + 1], q[k + 2], q[k + 3], q[k + 4], q[k + 5], q[k + 6]
    if t >= end_s:
        return final, 0.0, 0.0, 0.0
    tau = max(t - t0, 0.0)
    eps = math.exp(-lam * tau)
    d = k + 7
    a0, a1, a2, a3 = q[d], q[d + 1], q[d + 2], q[d + 3]
    b0, b1, b2, b3 = q[d + 4], q[d + 5], q[d + 6], q[d + 7]
    c0, c1, c2, c3 = q[d + 8], q[d + 9], q[d + 10], q[d + 11]
    e0, e1, e2, e3 = q[d + 12], q[d + 13], q[d + 14], q[d + 15]
    return (p0 + tau * (p1 + tau * p2) - eps * (a0 + tau * (a1 + tau * (a2 + tau * a3))),
            p1 + 2.0 * p2 * tau - eps * (b0 + tau * (b1 + tau * (b2 + tau * b3))),
            2.0 * p2 - eps * (c0 + tau * (c1 + tau * (c2 + tau * c3))),
            -eps * (e0 + tau * (e1 + tau * (e2 + tau * e3))))


@njit(cache=True)
def compose(r: np.ndarray, o0: np.ndarray, o1: np.ndarray, o2: np.ndarray, ux: float, uy: float, uz: float,
            phi: float, d1: float, d2: float, d3: float) -> None:
    """Append B = exp([u]^ phi) to a chain with attitude r (9, row-major) and rates o0, o1, o2
    (omega, omega', omega'', (3,) each), in place. With x, y, z = B^T o0, B^T o1, B^T o2 and
    d/dt B^T = -[u phi']^ B^T:
        omega   = x + u phi'
        omega'  = y - phi' u x x + u phi''
        omega'' = z - phi'' u x x + phi'^2 u x (u x x) - 2 phi' u x y + u phi'''."""
    s, c = math.sin(phi), math.cos(phi)
    v = 1.0 - c
    vx, vy, vz = v * ux, v * uy, v * uz
    sx, sy, sz = s * ux, s * uy, s * uz
    b00, b11, b22 = c + vx * ux, c + vy * uy, c + vz * uz          # B = c I + (1 - c) u u^T + s [u]^
    b01, b10 = vx * uy - sz, vx * uy + sz
    b02, b20 = vx * uz + sy, vx * uz - sy
    b12, b21 = vy * uz - sx, vy * uz + sx
    a0, a1, a2 = o0[0], o0[1], o0[2]
    x0, x1, x2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    a0, a1, a2 = o1[0], o1[1], o1[2]
    y0, y1, y2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    a0, a1, a2 = o2[0], o2[1], o2[2]
    z0, z1, z2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    cx0, cx1, cx2 = uy * x2 - uz * x1, uz * x0 - ux * x2, ux * x1 - uy * x0          # u x x
    cy0, cy1, cy2 = uy * y2 - uz * y1, uz * y0 - ux * y2, ux * y1 - uy * y0          # u x y
    cc0, cc1, cc2 = uy * cx2 - uz * cx1, uz * cx0 - ux * cx2, ux * cx1 - uy * cx0    # u x (u x x)
    e1, e2 = 2.0 * d1, d1 * d1
    o0[0], o0[1], o0[2] = x0 + ux * d1, x1 + uy * d1, x2 + uz * d1
    o1[0], o1[1], o1[2] = y0 - d1 * cx0 + ux * d2, y1 - d1 * cx1 + uy * d2, y2 - d1 * cx2 + uz * d2
    o2[0] = z0 - d2 * cx0 + e2 * cc0 - e1 * cy0 + ux * d3
    o2[1] = z1 - d2 * cx1 + e2 * cc1 - e1 * cy1 + uy * d3
    o2[2] = z2 - d2 * cx2 + e2 * cc2 - e1 * cy2 + uz * d3
    for row in range(0, 9, 3):
        r0, r1, r2 = r[row], r[row + 1], r[row + 2]
        r[row] = r0 * b00 + r1 * b10 + r2 * b20
        r[row + 1] = r0 * b01 + r1 * b11 + r2 * b21
        r[row + 2] = r0 * b02 + r1 * b12 + r2 * b22


@njit(cache=True)
def compose_basis(r: np.ndarray, o0: np.ndarray, o1: np.ndarray, o2: np.ndarray, i: int, phi: float, d1: float,
                  d2: float, d3: float) -> None:
    """compose for u = e_i: with (i, j, k) cyclic, B^T x = (x_i, c x_j + s x_k, c x_k - s x_j),
    e_i x x = (0, -x_k, x_j) and e_i x (e_i x x) = (0, -x_j, -x_k) in (i, j, k) order."""
    j, k = (i + 1) % 3, (i + 2) % 3
    s, c = math.sin(phi), math.cos(phi)
    xi, xj, xk = o0[i], c * o0[j] + s * o0[k], c * o0[k] - s * o0[j]
    yi, yj, yk = o1[i], c * o1[j] + s * o1[k], c * o1[k] - s * o1[j]
    zi, zj, zk = o2[i], c * o2[j] + s * o2[k], c * o2[k] - s * o2[j]
    e2 = d1 * d1
    o2[i] = zi + d3
    o2[j] = zj + (d2 * xk - e2 * xj + 2.0 * d1 * yk)
    o2[k] = zk + (-d2 * xj - e2 * xk - 2.0 * d1 * yj)
    o1[i] = yi + d2
    o1[j] = yj + d1 * xk
    o1[k] = yk - d1 * xj
    o0[i] = xi + d1
    o0[j] = xj
    o0[k] = xk
    for row in range(0, 9, 3):
        a, b = r[row + j], r[row + k]
        r[row + j], r[row + k] = c * a + s * b, c * b - s * a


@njit(cache=True, inline="always")
def _add_row(ref, q, m, r, value):
    """[p, v, a, j] of the REFERENCE record ref += value * row r of the (rows x 12) matrix at q[m:]."""
    base = m + 12 * r
    p, v, a, j = ref["p_W_m"], ref["v_W_mps"], ref["a_W_mps2"], ref["j_W_mps3"]
    for n in range(3):
        p[n] += value * q[base + n]
        v[n] += value * q[base + 3 + n]
        a[n] += value * q[base + 6 + n]
        j[n] += value * q[base + 9 + n]


@njit(cache=True)
def sample(q: np.ndarray, t_s: float, ref) -> None:
    """The reference of program q at t_s (before q's next fold) into the REFERENCE record ref.
    It is built up in ref's own fields, not in arrays of its own (controller.allocation says why)."""
    rows, has_piece, n_seg, n_fac = int(q[H_ROWS]), q[H_PIECE] != 0.0, int(q[H_SEGMENTS]), int(q[H_FACTORS])
    rot = ref["R_WD"].reshape(9)                       # row-major
    o0, o1, o2 = ref["omega_D_radps"], ref["omega_dot_D_radps2"], ref["omega_ddot_D_radps3"]
    p, v, a, j = ref["p_W_m"], ref["v_W_mps"], ref["a_W_mps2"], ref["j_W_mps3"]
    k = N_HEAD
    if rows == 0:
        for n in range(3):
            p[n] = q[k + n]
            v[n] = a[n] = j[n] = 0.0
        k += 3
    else:
        m = k + (2 if has_piece else 0) + (1 + N_PROFILE) * n_seg
        for n in range(3):
            p[n], v[n], a[n], j[n] = q[m + n], q[m + 3 + n], q[m + 6 + n], q[m + 9 + n]
        r = 1
        if has_piece:
            tau = max(t_s - q[k], 0.0)
            eps = math.exp(-q[k + 1] * tau)
            et = eps * tau
            for n, value in enumerate((1.0, tau, tau * tau, eps, et, et * tau, et * tau * tau)):
                _add_row(ref, q, m, r + n, value)
            r += 7
            k += 2
        for _ in range(n_seg):
            s0, s1, s2, s3 = profile_sample(q, k + 1, t_s - q[k])
            _add_row(ref, q, m, r, s0)
            _add_row(ref, q, m, r + 1, s1)
            _add_row(ref, q, m, r + 2, s2)
            _add_row(ref, q, m, r + 3, s3)
            r += 4
            k += 1 + N_PROFILE
        k = m + 12 * rows
    if n_fac == 0:
        for n in range(9):
            rot[n] = q[k + n]
        for n in range(3):
            o0[n] = o1[n] = o2[n] = 0.0
    elif n_fac == 1:
        f = k + 6 * 18
        phi, d1, d2, d3 = function_sample(q, f + 5, q[f + 4], t_s)
        basis = (1.0, math.sin(phi), 1.0 - math.cos(phi), d1, d2, d3)
        for n in range(18):
            acc = 0.0
            for r in range(6):
                acc += basis[r] * q[k + 18 * r + n]
            if n < 9:
                rot[n] = acc
            elif n < 12:
                o0[n - 9] = acc
            elif n < 15:
                o1[n - 12] = acc
            else:
                o2[n - 15] = acc
    else:
        f = k + 27
        phi, d1, d2, d3 = function_sample(q, f + 5, q[f + 4], t_s)
        s, v = math.sin(phi), 1.0 - math.cos(phi)
        for n in range(9):
            rot[n] = q[k + n] + s * q[k + 9 + n] + v * q[k + 18 + n]
        ux, uy, uz = q[f + 1], q[f + 2], q[f + 3]
        o0[0], o0[1], o0[2] = ux * d1, uy * d1, uz * d1
        o1[0], o1[1], o1[2] = ux * d2, uy * d2, uz * d2
        o2[0], o2[1], o2[2] = ux * d3, uy * d3, uz * d3
        for _ in range(1, n_fac):
            f += N_FACTOR
            phi, d1, d2, d3 = function_sample(q, f + 5, q[f + 4], t_s)
            axis = int(q[f])
            if axis >= 0:
                compose_basis(rot, o0, o1, o2, axis, phi, d1, d2, d3)
            else:
                compose(rot, o0, o1, o2, q[f + 1], q[f + 2], q[f + 3], phi, d1, d2, d3)
