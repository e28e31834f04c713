"""The null-space cost (18) and its gradient (19)."""

import numpy as np

from controller import nullspace
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel

MODEL = VehicleModel()


def h_of_speed(speed):
    return nullspace.cost(SPIN_DIRECTION * speed**2, MODEL, 1.0, 10.0) / 4.0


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


def test_gradient_matches_finite_differences_in_w():
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = SPIN_DIRECTION * rng.uniform(150, 620, 4) ** 2
        g = nullspace.cost_gradient(w, MODEL, 1.0, 10.0)
        for i in range(4):
            d = np.zeros(4)
            d[i] = 1.0
            fd = (nullspace.cost(w + d, MODEL, 1.0, 10.0) - nullspace.cost(w - d, MODEL, 1.0, 10.0)) / 2.0
            assert abs(g[i] - fd) <= 1e-6 * max(1.0, abs(fd))


def test_step_points_downhill_towards_rest():
    w = SPIN_DIRECTION * np.array([300.0, 420.0, 200.0, 600.0]) ** 2
    z = nullspace.null_space_step(w, MODEL, 3e4, 1.0, 10.0)
    np.testing.assert_array_equal(z[4:], 0.0)
    # Speeding up the slow rotors and slowing the fast ones: |w| moves towards w_rest^2.
    assert np.all(np.sign(z[:4] * SPIN_DIRECTION) == [1, -1, 1, -1])
