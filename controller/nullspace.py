"""The null-space cost H(w) of eq (18) and the gradient step z of eq (19).

h is a function of rotor speed |wbar_i| in rad/s, the axis of the paper's Fig. 4
(w_min = 120, w_rest = 350, w_max = 650 rad/s). The law's state is w_i = wbar_i |wbar_i|
(signed squares), so the gradient with respect to w uses the chain rule
d|wbar|/dw = sign(w) / (2 |wbar|). Because that factor is about 1/700 at rest speed, a
k_H of order 1 would do nothing measurable; the default CTL_KH = 3e5 moves w by about
30 %/s at 400 rad/s, enough to lower H(w) and ||w|| over the paper's manoeuvre (measured
by `tiltquad paper`, asserted in tests/test_paper.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The barriers of h are infinite at w_min and w_max; evaluate just inside them.
BARRIER_MARGIN_RADPS = 1.0


@njit(cache=True)
def h_and_slope(speed_radps: float, model, gains) -> tuple:
    """h(x) of eq (18) and dh/dx at rotor speed x = |wbar| [rad/s]."""
    w_min, w_rest, w_max = model["rotor_speed_min_radps"], model["rotor_speed_rest_radps"], \
        model["rotor_speed_max_radps"]
    k_h1, k_h2 = gains["k_h1"], gains["k_h2"]
    x = min(max(speed_radps, w_min + BARRIER_MARGIN_RADPS), w_max - BARRIER_MARGIN_RADPS)
    if x <= w_rest:
        gamma_1 = math.pi / (2.0 * (w_rest - w_min))
        t = math.tan(gamma_1 * (x - w_rest))          # gamma_1 x + gamma_2, gamma_2 = -gamma_1 w_rest
        return k_h1 * t * t, 2.0 * k_h1 * t * (1.0 + t * t) * gamma_1
    d, e = x - w_rest, x - w_max
    return k_h2 * d * d - d * d / e, 2.0 * k_h2 * d - (2.0 * d * e - d * d) / (e * e)


@njit(cache=True)
def cost(w: np.ndarray, model, gains) -> float:
    """H(w) = sum_i h(|wbar_i|), eq (18)."""
    total = 0.0
    for i in range(4):
        total += h_and_slope(math.sqrt(abs(w[i])), model, gains)[0]
    return total


@njit(cache=True)
def gradient_component(w_i: float, model, gains) -> float:
    """d H / d w_i [1 / (rad^2/s^2)], the chain rule through wbar = sign(w) sqrt|w|."""
    speed = max(math.sqrt(abs(w_i)), model["rotor_speed_min_radps"] + BARRIER_MARGIN_RADPS)
    return h_and_slope(speed, model, gains)[1] * math.copysign(1.0, w_i) / (2.0 * speed)


@njit(cache=True)
def null_space_step(w: np.ndarray, model, gains) -> np.ndarray:
    """z = -k_H [grad_w H(w); 0] of eq (19): (8,)."""
    z = np.zeros(8)
    for i in range(4):
        z[i] = -gains["k_h"] * gradient_component(w[i], model, gains)
    return z
