"""The hover of a vehicle that has lost one rotor: three rotors and their tilts keep the 6 x 6 map of
eq (8) at full rank (the paper's appendix), but hold the weight only tilted.

With rotor k stopped, the remaining thrusts must cancel every torque and carry the weight: the
rotor opposite k, whose thrust would roll the body about k's arm, turns its thrust nearly
horizontal (tilt near 90 deg) so that, with its drag torque, it balances the yaw torque of the
other two; those carry the weight, tilted a little; and the horizontal force of the opposite one
is balanced by tilting the whole body about k's arm. For each speed of the opposite rotor there
is one such hover (the slower it spins, the less the body tilts); `three_rotor_hover` solves eq
(8) = [R^T m g e_z; 0] for it by Newton's method.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.model import propeller_columns

_SPIN = (1.0, -1.0, 1.0, -1.0)              # controller.vehicle_model.SPIN_DIRECTION
_NEWTON_STEPS = 40


@njit(cache=True)
def _residual(model, failed: int, opposite_w: float, x: np.ndarray, out: np.ndarray) -> None:
    """Eq (8) minus what the hover needs, for x = [w of the two neighbours of `failed` (signed
    squares), the three live tilts (neighbours, then opposite) [rad], the body's tilt about the
    failed arm [rad]]."""
    kf, km, arm = model["k_f_Ns2"], model["k_m_Nms2"], model["arm_length_m"]
    a, b, c = (failed + 1) % 4, (failed + 3) % 4, (failed + 2) % 4
    for r in range(6):
        out[r] = 0.0
    for i, w, alpha in ((a, x[0], x[2]), (b, x[1], x[3]), (c, opposite_w, x[4])):
        jb, _ = propeller_columns(i, math.sin(alpha), math.cos(alpha), kf, km, arm)
        for r in range(6):
            out[r] += jb[r] * w
    # the weight's reaction in B for a body turned by theta about the failed arm's axis u (unit, in
    # the plane): R^T e_z = cos(theta) e_z - sin(theta) (u x e_z), u x e_z = (u_y, -u_x, 0)
    u_x, u_y = _arm_axis(failed)
    theta = x[5]
    weight = model["mass_kg"] * model["gravity_mps2"]
    out[0] += weight * math.sin(theta) * u_y
    out[1] -= weight * math.sin(theta) * u_x
    out[2] -= weight * math.cos(theta)


@njit(cache=True)
def _arm_axis(i: int) -> tuple:
    return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[i]


@njit(cache=True)
def _newton(model, failed: int, opposite_w: float, x: np.ndarray) -> float:
    """Newton from x (6,) in place; returns the final |residual| [N, N m]."""
    f = np.empty(6)
    f_step = np.empty(6)
    jac = np.empty((6, 6))
    for _ in range(_NEWTON_STEPS):
        _residual(model, failed, opposite_w, x, f)
        for k in range(6):
            h = 1e-7 * max(abs(x[k]), 1.0)
            saved = x[k]
            x[k] = saved + h
            _residual(model, failed, opposite_w, x, f_step)
            x[k] = saved
            for r in range(6):
                jac[r, k] = (f_step[r] - f[r]) / h
        step = np.linalg.solve(jac, -f)
        for k in range(6):
            x[k] += step[k]
    _residual(model, failed, opposite_w, x, f)
    return math.sqrt(np.sum(f * f))


@njit(cache=True)
def three_rotor_hover(model, failed: int, opposite_speed_radps: float):
    """The hover without rotor `failed` (0-3) with the opposite rotor at opposite_speed_radps:
    (w (4,) signed squares [rad^2/s^2] (0 for the failed one), tilts (4,) [rad], R_tilt (3, 3):
    the body's attitude relative to its heading, residual of eq (8) [N, N m])."""
    a, b, c = (failed + 1) % 4, (failed + 3) % 4, (failed + 2) % 4
    half = math.sqrt(model["mass_kg"] * model["gravity_mps2"] / (2.0 * model["k_f_Ns2"]))
    opposite_w = _SPIN[c] * opposite_speed_radps ** 2
    best = np.zeros(6)
    best_residual = math.inf
    # The opposite rotor's thrust turned one way or the other: two hovers; the one whose opposite
    # tilt is nearer zero (where the arms are at the failure) is taken.
    for side in (1.0, -1.0):
        x = np.array([_SPIN[a] * half ** 2, _SPIN[b] * half ** 2, 0.0, 0.0, side * 0.5 * math.pi, 0.0])
        residual = _newton(model, failed, opposite_w, x)
        converged = residual < 1e-9 * model["mass_kg"] * model["gravity_mps2"] and abs(x[5]) < 0.5 * math.pi
        if converged and (best_residual == math.inf or abs(x[4]) < abs(best[4])):
            best, best_residual = x, residual
        elif best_residual == math.inf and residual < best_residual:
            best, best_residual = x, residual
    w = np.zeros(4)
    alpha = np.zeros(4)
    w[a], w[b], w[c] = best[0], best[1], opposite_w
    alpha[a], alpha[b], alpha[c] = best[2], best[3], best[4]
    u_x, u_y = _arm_axis(failed)
    s, co = math.sin(best[5]), math.cos(best[5])
    # Rodrigues about u = (u_x, u_y, 0)
    r_tilt = np.array([[co + u_x * u_x * (1.0 - co), u_x * u_y * (1.0 - co), u_y * s],
                       [u_x * u_y * (1.0 - co), co + u_y * u_y * (1.0 - co), -u_x * s],
                       [-u_y * s, u_x * s, co]])
    return w, alpha, r_tilt, best_residual
