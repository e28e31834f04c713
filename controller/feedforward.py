"""Feedforward of the torques the control model (7) neglects (the `_comp` option, CTL_COMP).

Beyond the paper: the propeller groups' gyroscopic, inertial and reaction torques are known
to the controller from its own w, alpha and their rates, so the law can account for them in
the angular acceleration it feeds back (eq (17)) instead of meeting them as a disturbance,
which with model accelerations leaves an error of K_1 / K_3 times it. Only the torque is fed
forward, not its rate: the rate depends on the tilt acceleration the law itself commands
next, and differencing it over one tick closes a loop that diverged in the paper's runs.
"""

from __future__ import annotations

import numpy as np

from controller import model as cm
from controller.law import ControllerState, ControlOutput, Measurement
from controller.vehicle_model import VehicleModel


class NeglectedTorqueFeedforward:
    """Estimates the neglected torque [N m; B] once per control period."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        self._prev_tilt_rate = np.zeros(4)

    def update(self, model: VehicleModel, state: ControllerState, last: ControlOutput | None,
               meas: Measurement) -> np.ndarray:
        tilt_rate = last.tilt_rate_radps if last is not None else np.zeros(4)
        w_dot = last.w_dot if last is not None else np.zeros(4)
        speed = np.sign(state.w) * np.sqrt(np.abs(state.w))
        rotor_accel = w_dot / (2.0 * np.maximum(np.abs(speed), 1.0))     # d(sqrt|w|)/dt
        _, omega_dot = cm.accelerations(model, meas.R_WB, state.alpha_rad, state.w)
        torque = cm.neglected_torque(model, meas.omega_B_radps, omega_dot, state.alpha_rad, tilt_rate,
                                     (tilt_rate - self._prev_tilt_rate) / self.dt_s, speed, rotor_accel)
        self._prev_tilt_rate = tilt_rate.copy()
        return torque
