"""Actuator models: the four motor-ESC units and the four tilt servos.

Both take the physical values the (quantized) mixer outputs stand for and produce what the
plant reads after each step (plant.PROPELLERS): rotor speeds and accelerations, per-rotor
thrust scale, tilt angles, rates and accelerations. Each is a first-order lag, discretised
exactly (x+ = target + (x - target) exp(-dt/tau)), so the response does not depend on the tick;
the servo is also rate limited and optionally angle limited.

Rates and accelerations are averages over the last tick (change over dt), in ideal mode (tau =
0) as with a lag: integrating them over the tick reproduces the change of the state exactly,
which keeps the plant's reaction and gyroscopic torques consistent with the motion.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: The four motor-ESC units. Speeds are signed: rotor i turns only in SPIN_DIRECTION[i].
ESC = np.dtype([
    ("speed_radps", "f8", (4,)),            # signed rotor speeds
    ("accel_radps2", "f8", (4,)),           # mean over the last tick
    ("thrust_scale", "f8", (4,)),           # factor on k_f (propeller damage); 1 = healthy
    ("stopped", "u1", (4,)),                # 1: the motor is off (a fault) and spins down
    ("stuck", "u1", (4,)),                  # 1: the motor holds stuck_radps whatever it is commanded
    ("stuck_radps", "f8", (4,)),
])

#: The four tilt servos.
SERVO = np.dtype([
    ("tilt_rad", "f8", (4,)),               # alpha_i
    ("rate_radps", "f8", (4,)),             # mean over the last tick
    ("accel_radps2", "f8", (4,)),
    ("stuck", "u1", (4,)),                  # 1: holds stuck_rad whatever it is commanded
    ("stuck_rad", "f8", (4,)),
    ("rate_scale", "f8", (4,)),             # factor on its rate limit (a slow servo); 1 = healthy
])

#: The actuator parameters for one tick length.
ACTUATORS = np.dtype([
    ("dt_s", "f8"),
    ("esc_gain", "f8"),                     # 1 - exp(-dt / ESC_TAU)
    ("esc_w_max_radps", "f8"),              # ESC_W_MAX_HW
    ("servo_gain", "f8"),                   # 1 - exp(-dt / SRV_TAU)
    ("servo_step_max_rad", "f8"),           # SRV_RATE_MAX dt
    ("servo_limited", "u1"),                # SRV_ANG_LIM_EN
    ("servo_min_rad", "f8"),
    ("servo_max_rad", "f8"),
])

_SPIN = (1.0, -1.0, 1.0, -1.0)              # controller.vehicle_model.SPIN_DIRECTION


def lag_gain(dt_s: float, tau_s: float) -> float:
    """1 - exp(-dt/tau): the part of the error a first-order lag removes in one tick."""
    return 1.0 - math.exp(-dt_s / tau_s) if tau_s > 0.0 else 1.0


def configure(params, dt_s: float) -> np.void:
    """The ACTUATORS record of the parameter table for ticks of dt_s [s]."""
    cfg = np.zeros(1, ACTUATORS)[0]
    cfg["dt_s"] = dt_s
    cfg["esc_gain"] = lag_gain(dt_s, params["ESC_TAU"])
    cfg["esc_w_max_radps"] = params["ESC_W_MAX_HW"]
    cfg["servo_gain"] = lag_gain(dt_s, params["SRV_TAU"])
    cfg["servo_step_max_rad"] = params["SRV_RATE_MAX"] * dt_s
    cfg["servo_limited"] = bool(params["SRV_ANG_LIM_EN"])
    cfg["servo_min_rad"], cfg["servo_max_rad"] = params["SRV_ANG_MIN"], params["SRV_ANG_MAX"]
    return cfg


@njit(cache=True)
def esc_step(cfg, esc, target_speed_radps: np.ndarray) -> None:
    """The four lags one tick towards the signed target speeds (4,) [rad/s]; a target of the
    wrong sign for its rotor means zero speed, a stopped motor is driven to zero and a stuck one
    holds its speed."""
    for i in range(4):
        target = min(max(target_speed_radps[i] * _SPIN[i], 0.0), cfg["esc_w_max_radps"])
        if esc["stopped"][i]:
            target = 0.0
        if esc["stuck"][i]:
            change = esc["stuck_radps"][i] - esc["speed_radps"][i]
            esc["speed_radps"][i] = esc["stuck_radps"][i]
            esc["accel_radps2"][i] = change / cfg["dt_s"]
            continue
        change = (target * _SPIN[i] - esc["speed_radps"][i]) * cfg["esc_gain"]
        esc["speed_radps"][i] += change
        esc["accel_radps2"][i] = change / cfg["dt_s"]


@njit(cache=True)
def servo_step(cfg, servo, target_tilt_rad: np.ndarray) -> None:
    """The four servos one tick towards the target angles (4,) [rad]."""
    dt, step_max = cfg["dt_s"], cfg["servo_step_max_rad"]
    for i in range(4):
        target = servo["stuck_rad"][i] if servo["stuck"][i] else target_tilt_rad[i]
        if cfg["servo_limited"]:
            target = min(max(target, cfg["servo_min_rad"]), cfg["servo_max_rad"])
        change = target - servo["tilt_rad"][i]
        limit = step_max * servo["rate_scale"][i]
        change = min(max(change * cfg["servo_gain"], -limit), limit)
        servo["tilt_rad"][i] += change
        rate = change / dt
        servo["accel_radps2"][i] = (rate - servo["rate_radps"][i]) / dt
        servo["rate_radps"][i] = rate


@njit(cache=True)
def propeller_motion(esc, servo, props) -> None:
    """What the plant reads after the actuators stepped: plant.PROPELLERS."""
    for i in range(4):
        props["rotor_speed_radps"][i] = esc["speed_radps"][i]
        props["rotor_accel_radps2"][i] = esc["accel_radps2"][i]
        props["thrust_scale"][i] = esc["thrust_scale"][i]
        props["tilt_rad"][i] = servo["tilt_rad"][i]
        props["tilt_rate_radps"][i] = servo["rate_radps"][i]
        props["tilt_accel_radps2"][i] = servo["accel_radps2"][i]


def healthy(esc: np.void, servo: np.void) -> None:
    """Clear every fault of the ESCs and servos."""
    esc["stopped"], esc["stuck"], esc["thrust_scale"] = 0, 0, 1.0
    servo["stuck"], servo["rate_scale"] = 0, 1.0


def fault_lines(esc: np.void, servo: np.void) -> tuple[str, ...]:
    """One line per faulty actuator, numbered 1..4 as the propellers."""
    lines = []
    for i in range(4):
        what = []
        if esc["stopped"][i]:
            what.append("stopped")
        if esc["stuck"][i]:
            what.append(f"stuck at {abs(esc['stuck_radps'][i]):.0f} rad/s")
        if esc["thrust_scale"][i] != 1.0:
            what.append(f"thrust x{esc['thrust_scale'][i]:.2f}")
        if what:
            lines.append(f"rotor {i + 1}: {', '.join(what)}")
    for i in range(4):
        what = []
        if servo["stuck"][i]:
            what.append(f"stuck at {servo['stuck_rad'][i]:.3f} rad")
        if servo["rate_scale"][i] != 1.0:
            what.append(f"slow (rate x{servo['rate_scale'][i]:.2f})")
        if what:
            lines.append(f"tilt servo {i + 1}: {', '.join(what)}")
    return tuple(lines)
