"""The null-space cost H(w) of eq (18) and the step z of eq (19) (controller.nullspace): its shape
(minimum at w_rest, barriers at w_min and w_max), its gradient against finite differences, the
step's direction, and the compiled functions against the oracle from the paper's formulas."""

import numpy as np
from hypothesis import given
from oracle import SETTINGS, assert_close
from oracle import nullspace as oracle
from oracle.strategies import signed_squares, vectors

from controller import nullspace
from controller.law import make_gains
from controller.vehicle_model import SPIN_DIRECTION, make_model

MODEL = make_model()
GAINS = make_gains(k_h1=1.0, k_h2=10.0)


def h_of_speed(speed_radps: float) -> float:
    return nullspace.cost(signed_squares(np.full(4, speed_radps)), MODEL, GAINS) / 4.0


def test_h_has_its_minimum_at_rest_and_barriers_at_the_limits():
    speeds = np.linspace(121.0, 649.0, 500)
    h = np.array([h_of_speed(x) for x in speeds])
    rest = np.argmin(np.abs(speeds - 350.0))
    assert h_of_speed(350.0) == 0.0
    assert np.all(np.diff(h[:rest]) < 0) and np.all(np.diff(h[rest + 1:]) > 0)
    # The barriers: h grows without bound at w_min and faster than its quadratic at w_max.
    assert h_of_speed(121.0) > 1e3 * h_of_speed(200.0)
    slope = lambda x: (h_of_speed(x + 0.01) - h_of_speed(x - 0.01)) / 0.02  # noqa: E731
    assert slope(649.0) > 10.0 * slope(500.0)
    # Beyond the limits h is held at its value 1 rad/s inside them.
    assert h_of_speed(50.0) == h_of_speed(121.0) and h_of_speed(900.0) == h_of_speed(649.0)


def test_h_is_continuous_with_a_continuous_slope_at_rest():
    left, right = h_of_speed(350.0 - 1e-6), h_of_speed(350.0 + 1e-6)
    assert left < 1e-9 and right < 1e-9
    w = signed_squares(np.full(4, 350.0))
    assert np.all(np.abs([nullspace.gradient_component(wi, MODEL, GAINS) for wi in w]) < 1e-15)


def test_gradient_matches_finite_differences_in_w():
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = signed_squares(rng.uniform(150, 620, 4))
        for i in range(4):
            d = np.zeros(4)
            d[i] = 1.0
            fd = (nullspace.cost(w + d, MODEL, GAINS) - nullspace.cost(w - d, MODEL, GAINS)) / 2.0
            g = nullspace.gradient_component(w[i], MODEL, GAINS)
            assert abs(g - fd) <= 1e-6 * max(1.0, abs(fd))


def test_step_points_downhill_towards_rest():
    w = signed_squares(np.array([300.0, 420.0, 200.0, 600.0]))
    z = nullspace.null_space_step(w, MODEL, make_gains(k_h=3e4))
    np.testing.assert_array_equal(z[4:], 0.0)
    # Speeding up the slow rotors and slowing the fast ones: |w| moves towards w_rest^2.
    assert np.all(np.sign(z[:4] * SPIN_DIRECTION) == [1, -1, 1, -1])
    # z scales with k_H
    np.testing.assert_allclose(nullspace.null_space_step(w, MODEL, make_gains(k_h=6e4)), 2.0 * z, rtol=1e-15)


# Speeds beyond the limits too: the clamping is part of what the oracle restates.
@SETTINGS
@given(vectors(4, 0.0, 800.0), vectors(4, -1.0, 1.0))
def test_cost_gradient_and_step_match_the_oracle(speed_radps, signs):
    w = np.where(signs < 0.0, -1.0, 1.0) * speed_radps ** 2
    gains = make_gains(k_h=2e5, k_h1=1.5, k_h2=7.0)
    assert_close(nullspace.cost(w, MODEL, gains), oracle.cost(MODEL, gains, w), 1e-12, what="H")
    assert_close(nullspace.null_space_step(w, MODEL, gains), oracle.null_space_step(MODEL, gains, w), 1e-12,
                 floor=1e-300, what="z")
