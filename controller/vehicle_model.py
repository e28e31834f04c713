"""Physical constants of the vehicle: one record type shared by the control model and the plant.

A model is a numpy record of dtype MODEL (SI units; inertias are diagonal, in the body frame B
and in each propeller group's frame P_i). The parameter table builds two of them: the
controller's model and the simulated vehicle's, which differ only where a SIM_*_SCALE
parameter says so.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Spin direction of propellers 1..4 (the signs of the columns of F(alpha) in eq (8)): 1 and 3
#: spin about +Z_P, 2 and 4 about -Z_P; with w_i the signed square of the speed, every
#: propeller pushes along +Z_P at hover.
SPIN_DIRECTION = np.array([1.0, -1.0, 1.0, -1.0])

MODEL = np.dtype([
    ("mass_kg", "f8"),                  # m, body and propeller groups
    ("gravity_mps2", "f8"),             # g
    ("k_f_Ns2", "f8"),                  # thrust coefficient, eq (4)
    ("k_m_Nms2", "f8"),                 # drag-torque coefficient, eq (2)
    ("arm_length_m", "f8"),             # L
    ("I_B_kgm2", "f8", (3,)),           # diag of the body inertia [kg m^2; B]
    ("I_P_kgm2", "f8", (3,)),           # diag of a propeller group's inertia [kg m^2; P_i]
    ("rotor_speed_min_radps", "f8"),    # w_min of h(w), eq (18)
    ("rotor_speed_rest_radps", "f8"),   # w_rest
    ("rotor_speed_max_radps", "f8"),    # w_max
])


#: DESIGN.md's default vehicle.
DEFAULT_VEHICLE = {
    "mass_kg": 0.97, "gravity_mps2": 9.81, "k_f_Ns2": 1.94e-5, "k_m_Nms2": 2.69e-7, "arm_length_m": 0.29,
    "I_B_kgm2": (0.027, 0.026, 0.047), "I_P_kgm2": (3.5e-5, 3.5e-5, 6e-5), "rotor_speed_min_radps": 120.0,
    "rotor_speed_rest_radps": 350.0, "rotor_speed_max_radps": 650.0,
}


def make_model(**values) -> np.void:
    """A MODEL record: DEFAULT_VEHICLE with `values` (field names of MODEL) in place of its own."""
    model = np.zeros(1, MODEL)[0]
    for name, value in {**DEFAULT_VEHICLE, **values}.items():
        model[name] = value
    return model


@njit(cache=True)
def hover_rotor_speed_radps(model) -> float:
    """Rotor speed at which four untilted propellers carry the weight [rad/s]."""
    return math.sqrt(model["mass_kg"] * model["gravity_mps2"] / (4.0 * model["k_f_Ns2"]))


def hover_w(model) -> np.ndarray:
    """(4,) signed squared rotor speeds [rad^2/s^2] of the untilted hover."""
    return SPIN_DIRECTION * hover_rotor_speed_radps(model) ** 2
