"""The compiled fast path of reference sampling: a Trajectory or a Retargetable as a flat program.

controller.trajectory is the specification. A reference is packed, once per change of its
structure, into a flat float64 "program" that a numba function samples with the same
arithmetic: the rest-to-rest profiles, the exponential transients, the evaluation matrices
and the attitude chain of controller.trajectory, with no allocation per sample. The only
difference is the order of the sums in the small matrix products (numpy's BLAS against a
plain loop): a few ulp.

Output layout (N_REF = 30, as controller.law_fast's reference): p, v, a, j (W; 3 each),
R_WD row-major (9), omega_D, omega_dot_D, omega_ddot_D (3 each).

A Retargetable folds finished pieces into its bases when sampled; the fast path must not
sample at or beyond `next_fold_s` of the program it packed (call Retargetable.fold and repack).
"""

from __future__ import annotations

import math

import numpy as np

from controller.jit import JIT, njit
from controller.trajectory import Retargetable, RestToRestProfile, Trajectory, _ExpPoly, _ProfileAt

N_REF = 30

# A RestToRestProfile: distance, v_peak, t_accel, duration, s where the cruise starts, k_acc, k_jerk.
N_PROFILE = 7

# Trajectory program: [n_moves, then the rest pose p (3), R (9)], then per move
# [start, position profile (7), orientation profile (7), evaluation matrix (10 x 30)].
_T_HEAD = 13
_T_MOVE = 1 + 2 * N_PROFILE + 300

# Retargetable program, header: next fold time, position rows, has piece, segments, factors.
_H_FOLD, _H_ROWS, _H_PIECE, _H_SEGMENTS, _H_FACTORS = 0, 1, 2, 3, 4
_R_HEAD = 5
# Then the position channel: [rest p (3)] if no rows, else [piece t0, lam] if a piece, the
# segments [start, profile (7)] each, and the evaluation matrix (rows x 12). Then the attitude
# channel: [rest R (9)] if no factors; else, for one factor, its evaluation matrix (6 x 18), or
# for several, R_base, R_base K, R_base K^2 (9 each); then each factor:
# [axis, u (3), kind, function (_FN_SIZE)]; kind 0 = profile [start, profile (7)],
# kind 1 = exponential transient [t0, lam, p0, p1, p2, end_s, final, dc (16)].
_FN_SIZE = 23
_FACTOR = 5 + _FN_SIZE


def _profile_values(profile: RestToRestProfile) -> list[float]:
    return [profile.distance, profile.v_peak, profile.t_accel_s, profile.duration_s, profile._s_cruise0,
            profile._k_acc, profile._k_jerk]


def pack_trajectory(trajectory: Trajectory) -> np.ndarray:
    """A Trajectory as the flat program sample_trajectory reads."""
    first = trajectory.waypoints[0]
    parts = [[float(len(trajectory.moves))], first.p_W_m, first.R_WD.ravel()]
    for move in trajectory.moves:
        parts += [[move.start_s], _profile_values(move._pos_profile), _profile_values(move._rot_profile),
                  move._m.ravel()]
    return np.concatenate(parts, dtype=float)       # every part is flat


def _function_values(fn: _ExpPoly | _ProfileAt) -> tuple[float, list[float]]:
    if isinstance(fn, _ProfileAt):
        values = [fn.start_s, *_profile_values(fn.profile)]
        return 0.0, values + [0.0] * (_FN_SIZE - len(values))
    dc = [c for row in fn.dc for c in row]
    return 1.0, [fn.t0, fn.lam, fn.p0, fn.p1, fn.p2, fn.end_s, fn.final, *dc]


def pack_retargetable(ref: Retargetable) -> np.ndarray:
    """A Retargetable's present structure as the flat program sample_retargetable reads."""
    piece, segments, factors = ref._p_piece, ref._p_segments, ref._factors
    rows = 0 if ref._p_m is None else ref._p_m.shape[0]
    # Packed on every change of the structure: under a stream of moving setpoints that is twice
    # per setpoint, with a dozen segments and factors under way. The scalars of each run go
    # into one list, so that concatenate converts a few parts, not one per segment or factor.
    parts: list = [[ref.next_fold_s, rows, float(piece is not None), len(segments), len(factors)]]
    if rows == 0:
        parts.append(ref._p_base)
    else:
        scalars = [] if piece is None else [piece.t0, piece.lam]
        for start, profile, _, _ in segments:
            scalars.append(start)
            scalars += _profile_values(profile)
        parts += [scalars, ref._p_m.ravel()]
    if not factors:
        parts.append(ref._r_base.ravel())
    else:
        if len(factors) == 1:
            parts.append(ref._r_m.ravel())
        else:
            parts += [ref._r_base_t, ref._r_k_t, ref._r_k2_t]
        scalars = []
        for f in factors:
            kind, values = _function_values(f.fn)
            scalars.append(float(f.axis))
            scalars += f.u
            scalars.append(kind)
            scalars += values
        parts.append(scalars)
    return np.concatenate(parts, dtype=float)       # every part is flat


@njit(**JIT)
def _ramp_up(q, k, t):
    """RestToRestProfile._ramp_up for the profile at q[k:k + N_PROFILE]."""
    v_peak, t_accel, k_acc, k_jerk = q[k + 1], q[k + 2], q[k + 5], q[k + 6]
    x = t / t_accel
    x2 = x * x
    y = 1.0 - x
    return (v_peak * t_accel * x2 * x2 * (2.5 + x * (x - 3.0)),
            v_peak * x2 * x * (10.0 + x * (6.0 * x - 15.0)),
            k_acc * 30.0 * x2 * y * y,
            k_jerk * 60.0 * x * y * (1.0 - 2.0 * x))


@njit(**JIT)
def profile_sample(q, k, t):
    """RestToRestProfile.sample: (s, s', s'', s''') at t after the start of the profile at q[k:]."""
    distance, v_peak, t_accel, duration, s_cruise0 = q[k], q[k + 1], q[k + 2], q[k + 3], q[k + 4]
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if t >= duration:
        return distance, 0.0, 0.0, 0.0
    if t < t_accel:
        return _ramp_up(q, k, t)
    t_down = duration - t
    if t_down < t_accel:
        s, v, a, j = _ramp_up(q, k, t_down)
        return distance - s, v, -a, j
    return s_cruise0 + v_peak * (t - t_accel), v_peak, 0.0, 0.0


@njit(**JIT)
def sample_trajectory(q, t_s, out):
    """Trajectory.sample(t_s) into out (N_REF,)."""
    n_moves = int(q[0])
    if n_moves == 0:
        for n in range(N_REF):
            out[n] = 0.0
        for n in range(3):
            out[n] = q[1 + n]
        for n in range(9):
            out[12 + n] = q[4 + n]
        return
    i = 0                                   # bisect_right(starts, t) - 1, at least 0
    for m in range(1, n_moves):
        if q[_T_HEAD + m * _T_MOVE] <= t_s:
            i = m
    k = _T_HEAD + i * _T_MOVE
    tau = t_s - q[k]
    s0, s1, s2, s3 = profile_sample(q, k + 1, tau)
    phi, d1, d2, d3 = profile_sample(q, k + 1 + N_PROFILE, tau)
    basis = (s0, s1, s2, s3, math.sin(phi), 1.0 - math.cos(phi), d1, d2, d3, 1.0)
    m0 = k + 1 + 2 * N_PROFILE
    for n in range(N_REF):
        acc = 0.0
        for r in range(10):
            acc += basis[r] * q[m0 + 30 * r + n]
        out[n] = acc


@njit(**JIT)
def _function_sample(q, k, kind, t):
    """_ProfileAt.sample (kind 0) or _ExpPoly.sample (kind 1) of the function at q[k:]."""
    if kind == 0.0:
        return profile_sample(q, k + 1, t - q[k])
    t0, lam, p0, p1, p2, end_s, final = q[k], q[k + 1], q[k + 2], q[k + 3], q[k + 4], q[k + 5], q[k + 6]
    if t >= end_s:
        return final, 0.0, 0.0, 0.0
    tau = t - t0
    if tau < 0.0:
        tau = 0.0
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


@njit(**JIT)
def _compose(r, o0, o1, o2, ux, uy, uz, phi, d1, d2, d3):
    """controller.trajectory._compose (general axis) on r (9,) and the rates o0, o1, o2 (3,), in place."""
    s = math.sin(phi)
    c = math.cos(phi)
    v = 1.0 - c
    vx, vy, vz = v * ux, v * uy, v * uz
    sx, sy, sz = s * ux, s * uy, s * uz
    b00, b11, b22 = c + vx * ux, c + vy * uy, c + vz * uz
    b01, b10 = vx * uy - sz, vx * uy + sz
    b02, b20 = vx * uz + sy, vx * uz - sy
    b12, b21 = vy * uz - sx, vy * uz + sx
    a0, a1, a2 = o0[0], o0[1], o0[2]
    x0, x1, x2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    a0, a1, a2 = o1[0], o1[1], o1[2]
    y0, y1, y2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    a0, a1, a2 = o2[0], o2[1], o2[2]
    z0, z1, z2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    cx0, cx1, cx2 = uy * x2 - uz * x1, uz * x0 - ux * x2, ux * x1 - uy * x0
    cy0, cy1, cy2 = uy * y2 - uz * y1, uz * y0 - ux * y2, ux * y1 - uy * y0
    cc0, cc1, cc2 = uy * cx2 - uz * cx1, uz * cx0 - ux * cx2, ux * cx1 - uy * cx0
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


@njit(**JIT)
def _compose_basis(r, o0, o1, o2, i, phi, d1, d2, d3):
    """controller.trajectory._compose_basis (u = e_i), in place."""
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sin(phi)
    c = math.cos(phi)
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


@njit(**JIT)
def _add_row(out, q, m, r, value):
    """out[:12] += value * row r of the (rows x 12) matrix at q[m:]."""
    base = m + 12 * r
    for n in range(12):
        out[n] += value * q[base + n]


@njit(**JIT)
def sample_retargetable(q, t_s, out):
    """Retargetable.sample(t_s) into out (N_REF,), for t_s < q[0] (the next fold)."""
    rows, has_piece, n_seg, n_fac = int(q[_H_ROWS]), q[_H_PIECE] != 0.0, int(q[_H_SEGMENTS]), int(q[_H_FACTORS])
    k = _R_HEAD
    if rows == 0:
        for n in range(12):
            out[n] = 0.0
        for n in range(3):
            out[n] = q[k + n]
        k += 3
    else:
        # [p, v, a, j] = basis @ M (rows x 12), accumulated row by row as the basis is formed.
        m = k + (2 if has_piece else 0) + (1 + N_PROFILE) * n_seg
        for n in range(12):
            out[n] = q[m + n]
        r = 1
        if has_piece:
            tau = t_s - q[k]
            if tau < 0.0:
                tau = 0.0
            eps = math.exp(-q[k + 1] * tau)
            et = eps * tau
            _add_row(out, q, m, r, 1.0)
            _add_row(out, q, m, r + 1, tau)
            _add_row(out, q, m, r + 2, tau * tau)
            _add_row(out, q, m, r + 3, eps)
            _add_row(out, q, m, r + 4, et)
            _add_row(out, q, m, r + 5, et * tau)
            _add_row(out, q, m, r + 6, et * tau * tau)
            r += 7
            k += 2
        for _ in range(n_seg):
            s0, s1, s2, s3 = profile_sample(q, k + 1, t_s - q[k])
            _add_row(out, q, m, r, s0)
            _add_row(out, q, m, r + 1, s1)
            _add_row(out, q, m, r + 2, s2)
            _add_row(out, q, m, r + 3, s3)
            r += 4
            k += 1 + N_PROFILE
        k = m + 12 * rows
    r_out = out[12:21]
    o0, o1, o2 = out[21:24], out[24:27], out[27:30]
    if n_fac == 0:
        for n in range(9):
            r_out[n] = q[k + n]
        for n in range(3):
            o0[n] = 0.0
            o1[n] = 0.0
            o2[n] = 0.0
        return
    if n_fac == 1:
        f = k + 6 * 18
        phi, d1, d2, d3 = _function_sample(q, f + 5, q[f + 4], t_s)
        basis6 = (1.0, math.sin(phi), 1.0 - math.cos(phi), d1, d2, d3)
        for n in range(18):
            acc = 0.0
            for r in range(6):
                acc += basis6[r] * q[k + 18 * r + n]
            out[12 + n] = acc
        return
    f = k + 27
    phi, d1, d2, d3 = _function_sample(q, f + 5, q[f + 4], t_s)
    s, v = math.sin(phi), 1.0 - math.cos(phi)
    for n in range(9):
        r_out[n] = q[k + n] + s * q[k + 9 + n] + v * q[k + 18 + n]
    ux, uy, uz = q[f + 1], q[f + 2], q[f + 3]
    o0[0], o0[1], o0[2] = ux * d1, uy * d1, uz * d1
    o1[0], o1[1], o1[2] = ux * d2, uy * d2, uz * d2
    o2[0], o2[1], o2[2] = ux * d3, uy * d3, uz * d3
    for _ in range(1, n_fac):
        f += _FACTOR
        phi, d1, d2, d3 = _function_sample(q, f + 5, q[f + 4], t_s)
        axis = int(q[f])
        if axis >= 0:
            _compose_basis(r_out, o0, o1, o2, axis, phi, d1, d2, d3)
        else:
            _compose(r_out, o0, o1, o2, q[f + 1], q[f + 2], q[f + 3], phi, d1, d2, d3)
