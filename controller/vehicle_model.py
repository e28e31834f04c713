"""Physical constants of the vehicle as the controller sees them (a plain value type).

Built from the one parameter table in firmware_sim.params; the controller never reads the
table itself so that it stays free of I/O and of the firmware.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Spin direction of propellers 1..4 (the signs of the columns of F(alpha) in eq (8)):
#: 1 and 3 spin about +Z_P, 2 and 4 about -Z_P; with w_i the signed square of the speed,
#: every propeller pushes along +Z_P at hover.
SPIN_DIRECTION = np.array([1.0, -1.0, 1.0, -1.0])


@dataclass(frozen=True)
class VehicleModel:
    """Rigid-body and propeller constants (SI units)."""

    mass_kg: float = 0.97
    gravity_mps2: float = 9.81
    k_f_Ns2: float = 1.94e-5          # thrust coefficient, eq (4)
    k_m_Nms2: float = 2.69e-7         # drag-torque coefficient, eq (2)
    arm_length_m: float = 0.29        # L
    I_B_kgm2: np.ndarray = field(default_factory=lambda: np.diag([0.027, 0.026, 0.047]))
    I_P_kgm2: np.ndarray = field(default_factory=lambda: np.diag([3.5e-5, 3.5e-5, 6e-5]))
    rotor_speed_min_radps: float = 120.0
    rotor_speed_rest_radps: float = 350.0
    rotor_speed_max_radps: float = 650.0

    @property
    def hover_rotor_speed_radps(self) -> float:
        """Rotor speed at which four untilted propellers carry the weight."""
        return float(np.sqrt(self.mass_kg * self.gravity_mps2 / (4.0 * self.k_f_Ns2)))

    def hover_w(self) -> np.ndarray:
        """(4,) signed squared rotor speeds [rad^2/s^2] of the untilted hover."""
        return SPIN_DIRECTION * self.hover_rotor_speed_radps**2
