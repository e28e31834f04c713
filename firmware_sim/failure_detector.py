"""The failure detector: what the board can tell about its actuators and its ride from its own
measurements, every tick (compiled as written).

- Rotors: the ESC telemetry's speed (DShot-style RPM feedback) against what the firmware's model
  of the ESC (actuators.esc_step with the configured lag, no faults) says the commanded pulses
  should give. Off by more than FD_ROTOR_DEV of the expected speed (at least of MOT_W_MIN) for
  FD_ROTOR_TIME: the rotor has failed: stopped if it spins down as a motor without power does
  (or is below MOT_W_MIN), else stuck where it is.
- Tilt servos: the servo's position feedback against the model of the servo the same way
  (FD_SERVO_DEV [rad], FD_SERVO_TIME): stuck where it is.
  With CA_FAILURE_MODE = 1 a failed actuator is locked in the law (controller.law CONTROL
  rotor_locked / tilt_locked) at what it does, and the allocation goes on without it. A stopped
  rotor also starts the swing into the three-rotor hover (controller.equilibrium): the opposite
  arm turns to the hover's tilt at the servo's full rate and its rotor to the hover's speed,
  scheduled in the law, which then flies the pose on three rotors. (While the arm turns the body's
  roll is not held: only that rotor rolls the body, at its least thrust.)
- The ride: the largest specific force the accelerometer felt since the commander last looked
  (an impact), for its crash check.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.equilibrium import three_rotor_hover
from firmware_sim import actuators

#: The rotor opposite a failed one spins this far from MOT_W_MIN towards MOT_W_REST in the
#: three-rotor hover: the slower, the less the body tilts, but at MOT_W_MIN it has no margin.
OPPOSITE_SPEED_MARGIN = 0.2
#: The opposite rotor is brought to the hover's speed in about this long [s].
SPEED_SWING_S = 0.005
#: The opposite arm's tilt stays this close to the hover's [rad].
WINDOW_RAD = math.radians(60.0)

FD = np.dtype([
    ("esc_model", actuators.ESC),               # what the ESCs should be doing
    ("servo_model", actuators.SERVO),           # and the servos
    ("rotor_off_ticks", "i8", (4,)),            # ticks the rotor has been off its model
    ("servo_off_ticks", "i8", (4,)),
    ("rotor_failed", "u1", (4,)),               # 1: detected (it stays until a reboot)
    ("servo_failed", "u1", (4,)),
    ("peak_specific_force_mps2", "f8"),         # since the commander last reset it
])

FD_CONFIG = np.dtype([
    ("enabled", "u1"),                          # FD_ACT_EN
    ("reallocate", "u1"),                       # CA_FAILURE_MODE
    ("rotor_deviation", "f8"),                  # FD_ROTOR_DEV
    ("rotor_ticks", "i8"),                      # FD_ROTOR_TIME in ticks
    ("servo_deviation_rad", "f8"),              # FD_SERVO_DEV
    ("servo_ticks", "i8"),                      # FD_SERVO_TIME in ticks
    ("w_min_radps", "f8"),                      # MOT_W_MIN
    ("opposite_speed_radps", "f8"),             # the opposite rotor's speed in the three-rotor hover
    ("tilt_rate_max_radps", "f8"),              # SRV_RATE_MAX
])


def configure(params, dt_s: float) -> np.void:
    """The FD_CONFIG record of the parameter table for ticks of dt_s."""
    cfg = np.zeros(1, FD_CONFIG)[0]
    cfg["enabled"] = bool(params["FD_ACT_EN"])
    cfg["reallocate"] = params["CA_FAILURE_MODE"] == 1
    cfg["rotor_deviation"] = params["FD_ROTOR_DEV"]
    cfg["rotor_ticks"] = max(1, int(round(params["FD_ROTOR_TIME"] / dt_s)))
    cfg["servo_deviation_rad"] = params["FD_SERVO_DEV"]
    cfg["servo_ticks"] = max(1, int(round(params["FD_SERVO_TIME"] / dt_s)))
    cfg["w_min_radps"] = params["MOT_W_MIN"]
    cfg["opposite_speed_radps"] = params["MOT_W_MIN"] + OPPOSITE_SPEED_MARGIN * (params["MOT_W_REST"]
                                                                                 - params["MOT_W_MIN"])
    cfg["tilt_rate_max_radps"] = params["SRV_RATE_MAX"]
    return cfg


@njit(cache=True)
def any_failed(fd) -> bool:
    """Whether the detector has found an actuator failed (a reboot clears it)."""
    for i in range(len(fd["rotor_failed"])):
        if fd["rotor_failed"][i] or fd["servo_failed"][i]:
            return True
    return False


@njit(cache=True)
def follow(fd, esc, servo) -> None:
    """The models start from what the actuators do now (at arming, at a hand-over to the law)."""
    for i in range(4):
        fd["esc_model"]["speed_radps"][i] = esc["speed_radps"][i]
        fd["servo_model"]["tilt_rad"][i] = servo["tilt_rad"][i]
        fd["rotor_off_ticks"][i] = 0
        fd["servo_off_ticks"][i] = 0
    fd["esc_model"]["thrust_scale"][:] = 1.0
    fd["servo_model"]["rate_scale"][:] = 1.0


@njit(cache=True)
def _end_swing(ctl) -> None:
    """No input scheduled, no tilt windowed (another failure: the hover planned is void)."""
    for k in range(8):
        ctl["scheduled"][k] = 0
    for i in range(4):
        ctl["tilt_windowed"][i] = 0


@njit(cache=True)
def _swing_into_three_rotor_hover(cfg, model, ctl, failed: int) -> None:
    """Schedule the opposite rotor's speed and tilt to their three-rotor hover values, if that
    hover exists and no other rotor is out."""
    for k in range(4):
        if k != failed and ctl["rotor_locked"][k]:
            return
    w, alpha, _, residual = three_rotor_hover(model, failed, cfg["opposite_speed_radps"])
    if not residual < 1e-6 * model["mass_kg"] * model["gravity_mps2"]:
        return
    c = (failed + 2) % 4
    ctl["scheduled"][c] = ctl["scheduled"][4 + c] = 1
    ctl["scheduled_target"][c], ctl["scheduled_target"][4 + c] = w[c], alpha[c]
    ctl["scheduled_rate"][c] = abs(w[c] - ctl["w"][c]) / SPEED_SWING_S
    ctl["scheduled_rate"][4 + c] = cfg["tilt_rate_max_radps"]
    # Its roll authority is the tilt's: keep it away from the ends (+-90 deg from the hover's
    # tilt), where the thrust's roll moment no longer changes with the tilt.
    ctl["tilt_windowed"][c] = 1
    ctl["tilt_window_rad"][c, 0], ctl["tilt_window_rad"][c, 1] = alpha[c] - WINDOW_RAD, alpha[c] + WINDOW_RAD


@njit(cache=True)
def step(cfg, actuator_cfg, model, fd, esc, servo, outputs, ctl, specific_force_B_mps2: np.ndarray,
         watching: bool) -> int:
    """One tick after the actuators stepped on `outputs` (mixer.MIXER_OUTPUT): the models step on
    the same pulses, and while `watching` (the law flies) the actuators are checked against them;
    specific_force_B_mps2 (3,) [m/s^2; B] is the accelerometer's last reading (its noise, range
    and faults included: the board feels an impact only through it). Returns how many actuators
    failed this tick."""
    f = specific_force_B_mps2
    fd["peak_specific_force_mps2"] = max(fd["peak_specific_force_mps2"], math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2))
    actuators.esc_step(actuator_cfg, fd["esc_model"], outputs["rotor_speed_radps"])
    actuators.servo_step(actuator_cfg, fd["servo_model"], outputs["tilt_rad"])
    if not (watching and cfg["enabled"]):
        return 0
    failed = 0
    for i in range(4):
        if not fd["rotor_failed"][i]:
            expected = fd["esc_model"]["speed_radps"][i]
            tolerance = cfg["rotor_deviation"] * max(abs(expected), cfg["w_min_radps"])
            off = abs(esc["speed_radps"][i] - expected) > tolerance
            fd["rotor_off_ticks"][i] = fd["rotor_off_ticks"][i] + 1 if off else 0
            if fd["rotor_off_ticks"][i] >= cfg["rotor_ticks"]:
                fd["rotor_failed"][i] = 1
                failed += 1
                if cfg["reallocate"]:
                    speed = esc["speed_radps"][i]
                    change = esc["accel_radps2"][i] * actuator_cfg["dt_s"]
                    # Spinning down at the motor's own lag (or slower than any flight): stopped;
                    # holding a speed: stuck there.
                    stopping = change * speed < 0.0 and abs(change) > 0.5 * actuator_cfg["esc_gain"] * abs(speed)
                    ctl["rotor_locked"][i] = 1
                    ctl["w"][i] = 0.0 if stopping or abs(speed) < cfg["w_min_radps"] else speed * abs(speed)
                    _end_swing(ctl)
                    if ctl["w"][i] == 0.0:
                        _swing_into_three_rotor_hover(cfg, model, ctl, i)
        if not fd["servo_failed"][i]:
            off = abs(servo["tilt_rad"][i] - fd["servo_model"]["tilt_rad"][i]) > cfg["servo_deviation_rad"]
            fd["servo_off_ticks"][i] = fd["servo_off_ticks"][i] + 1 if off else 0
            if fd["servo_off_ticks"][i] >= cfg["servo_ticks"]:
                fd["servo_failed"][i] = 1
                failed += 1
                if cfg["reallocate"]:
                    ctl["tilt_locked"][i] = 1
                    ctl["alpha_rad"][i] = servo["tilt_rad"][i]
    return failed
