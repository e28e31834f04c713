"""Oracle of the null-space cost H(w) of eq (18) and the step z of eq (19), from the paper's
formulas: h(x) = k_h1 tan^2(gamma_1 x + gamma_2) up to w_rest, k_h2 d^2 - d^2 / (x - w_max) above
(d = x - w_rest), of the rotor speed x = |wbar| = sqrt|w| [rad/s].

Conventions the firmware adds (and states in controller.nullspace): h is evaluated at x clamped
to [w_min + 1, w_max - 1] rad/s (its barriers are infinite at the limits), and the gradient with
respect to the signed square w uses d|wbar|/dw = sign(w) / (2 |wbar|), |wbar| at least w_min + 1.
"""

from __future__ import annotations

import math

import numpy as np

MARGIN_RADPS = 1.0


def _clamped(model, speed_radps: float) -> float:
    return min(max(speed_radps, model["rotor_speed_min_radps"] + MARGIN_RADPS),
               model["rotor_speed_max_radps"] - MARGIN_RADPS)


def _gammas(model) -> tuple[float, float]:
    gamma_1 = math.pi / (2.0 * (model["rotor_speed_rest_radps"] - model["rotor_speed_min_radps"]))
    return gamma_1, -gamma_1 * model["rotor_speed_rest_radps"]


def h(model, gains, speed_radps: float) -> float:
    """h(|wbar_i|) of eq (18)."""
    x = _clamped(model, speed_radps)
    w_rest, w_max = model["rotor_speed_rest_radps"], model["rotor_speed_max_radps"]
    if x <= w_rest:
        gamma_1, gamma_2 = _gammas(model)
        return gains["k_h1"] * math.tan(gamma_1 * x + gamma_2) ** 2
    return gains["k_h2"] * (x - w_rest) ** 2 - (x - w_rest) ** 2 / (x - w_max)


def h_slope(model, gains, speed_radps: float) -> float:
    """dh/dx at the clamped speed: 2 k_h1 gamma_1 tan(u) / cos^2(u) with u = gamma_1 x + gamma_2, or
    2 k_h2 d - (2 d (x - w_max) - d^2) / (x - w_max)^2."""
    x = _clamped(model, speed_radps)
    w_rest, w_max = model["rotor_speed_rest_radps"], model["rotor_speed_max_radps"]
    if x <= w_rest:
        gamma_1, gamma_2 = _gammas(model)
        u = gamma_1 * x + gamma_2
        return 2.0 * gains["k_h1"] * math.tan(u) * gamma_1 / math.cos(u) ** 2
    d, e = x - w_rest, x - w_max
    return 2.0 * gains["k_h2"] * d - 2.0 * d / e + d * d / (e * e)


def cost(model, gains, w: np.ndarray) -> float:
    """H(w) = sum_i h(sqrt|w_i|)."""
    return sum(h(model, gains, math.sqrt(abs(wi))) for wi in w)


def cost_gradient(model, gains, w: np.ndarray) -> np.ndarray:
    """grad_w H (4,) [1 / (rad^2/s^2)]."""
    grad = np.zeros(4)
    for i, wi in enumerate(w):
        speed = max(math.sqrt(abs(wi)), model["rotor_speed_min_radps"] + MARGIN_RADPS)
        grad[i] = h_slope(model, gains, speed) * math.copysign(1.0, wi) / (2.0 * speed)
    return grad


def null_space_step(model, gains, w: np.ndarray) -> np.ndarray:
    """z = -k_H [grad_w H(w); 0] of eq (19): (8,)."""
    return np.concatenate([-gains["k_h"] * cost_gradient(model, gains, w), np.zeros(4)])
