"""Hypothesis strategies for the property tests: vectors, attitudes, rotor speeds and tilts.

Attitudes are drawn as unit quaternions [w, x, y, z] and turned into matrices with scipy, so that
the inputs do not depend on the code under test. Entries are drawn at a resolution of 1e-12 (of
their unit): physical inputs, not the 1e-200 that hypothesis likes to try (values that small are
tested on purpose where they matter, see test_law.test_sigma_min_scaled_at_vanishing_tilts).
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from controller.vehicle_model import SPIN_DIRECTION


def vectors(n: int, low: float, high: float) -> st.SearchStrategy[np.ndarray]:
    """(n,) float64 arrays with entries in [low, high], multiples of 1e-12."""
    return arrays(np.float64, (n,), elements=st.floats(low, high, allow_nan=False, allow_infinity=False)).map(
        lambda v: np.round(v, 12))


def unit_quaternions() -> st.SearchStrategy[np.ndarray]:
    """Unit quaternions [w, x, y, z] with w >= 0, drawn from a box and normalised."""
    def normalised(q: np.ndarray) -> np.ndarray:
        q = q / np.linalg.norm(q)
        return q if q[0] >= 0.0 else -q
    return vectors(4, -1.0, 1.0).filter(lambda q: np.linalg.norm(q) > 0.1).map(normalised)


def rotations() -> st.SearchStrategy[np.ndarray]:
    """Rotation matrices (3, 3), C-contiguous float64."""
    return unit_quaternions().map(lambda q: np.ascontiguousarray(Rotation.from_quat(q, scalar_first=True).as_matrix()))


def signed_squares(speed_radps: np.ndarray) -> np.ndarray:
    """w = wbar |wbar| of rotor speeds wbar spinning the SPIN_DIRECTION way."""
    signed = SPIN_DIRECTION * speed_radps
    return signed * np.abs(signed)


def flight_w(low_radps: float = 130.0, high_radps: float = 640.0) -> st.SearchStrategy[np.ndarray]:
    """(4,) signed squared rotor speeds [rad^2/s^2] of rotors spinning between low and high."""
    return vectors(4, low_radps, high_radps).map(signed_squares)


def tilts(limit_rad: float = np.pi) -> st.SearchStrategy[np.ndarray]:
    """(4,) tilt angles [rad] in [-limit, limit]."""
    return vectors(4, -limit_rad, limit_rad)
