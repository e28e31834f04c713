"""Feedforward of the torques the control model (7) neglects (the `_comp` option, CTL_COMP).

Beyond the paper: the propeller groups' gyroscopic, inertial and reaction torques are known
to the controller from its own w, alpha and their rates, so the law can cancel them instead
of rejecting them as disturbances. The law runs at the jerk level, so it needs the torque
and its rate; the rate is the change over one control period.
"""

from __future__ import annotations

import numpy as np

from controller import model as cm
from controller.law import ControllerState, ControlOutput, Measurement
from controller.vehicle_model import VehicleModel


class NeglectedTorqueFeedforward:
    """Estimates (torque [N m; B], its rate [N m/s; B]) once per control period."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        self._prev_tilt_rate = np.zeros(4)
        self._prev_torque: np.ndarray | None = None

    def update(self, model: VehicleModel, state: ControllerState, last: ControlOutput | None,
               meas: Measurement) -> tuple[np.ndarray, np.ndarray]:
        tilt_rate = last.tilt_rate_radps if last is not None else np.zeros(4)
        w_dot = last.w_dot if last is not None else np.zeros(4)
        speed = np.sign(state.w) * np.sqrt(np.abs(state.w))
        rotor_accel = w_dot / (2.0 * np.maximum(np.abs(speed), 1.0))     # d(sqrt|w|)/dt
        _, omega_dot = cm.accelerations(model, meas.R_WB, state.alpha_rad, state.w)
        torque = cm.neglected_torque(model, meas.omega_B_radps, omega_dot, state.alpha_rad, tilt_rate,
                                     (tilt_rate - self._prev_tilt_rate) / self.dt_s, speed, rotor_accel)
        rate = np.zeros(3) if self._prev_torque is None else (torque - self._prev_torque) / self.dt_s
        self._prev_tilt_rate = tilt_rate.copy()
        self._prev_torque = torque
        return torque, rate
