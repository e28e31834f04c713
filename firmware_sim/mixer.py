"""The 8-output mixer: 4 rotor-speed and 4 tilt commands to pulses, and what the pulses stand for.

Outputs 1-4 drive the ESCs of propellers 1-4, outputs 5-8 their tilt servos (array indices
0-3 and 4-7). Pulses are quantized to PWM_RES_US (1 us, a PWM timer's resolution: 0.7 rad/s
per step on an ESC and pi/500 rad = 0.36 deg on a servo with the default calibration; 0: the
paper's continuous actuators), and everything downstream (actuator models, telemetry) sees
only what the wire carries.

ESC map (linear in speed): |w| = ESC_W_MAX_HW * (us - MIN) / (MAX - MIN). Only the magnitude
goes on the wire; the sign is the motor's own spin direction (SPIN_DIRECTION), so a command
of the wrong sign for its rotor is a saturation at zero speed. The reverse bit mirrors the
pulse within [MIN, MAX] (zero speed is then MAX).
Servo map: alpha = (us - TRIM) * SRV_RAD_PER_US, negated when the reverse bit is set; pulses
are clamped to [MIN, MAX] and, if SRV_ANG_LIM_EN, to SRV_ANG_MIN..SRV_ANG_MAX.

Each call also flags the saturated outputs, so the controller can feed saturation back
(anti-windup) and the board can count it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.vehicle_model import SPIN_DIRECTION

#: The calibration: per ESC (zero pulse, span, spin), per servo (trim, rad per us, the range a
#: command may ask for unflagged, and the whole steps inside it) [us].
MIXER = np.dtype([
    ("w_max_radps", "f8"),                  # ESC_W_MAX_HW
    ("resolution_us", "f8"),                # PWM_RES_US (0: continuous)
    ("esc_zero_us", "f8", (4,)),            # pulse at zero speed (MIN, or MAX if reversed)
    ("esc_span_us", "f8", (4,)),            # pulse change from zero to full speed (negative if reversed)
    ("esc_spin", "f8", (4,)),               # SPIN_DIRECTION
    ("servo_trim_us", "f8", (4,)),          # pulse at zero angle
    ("servo_rad_per_us", "f8", (4,)),       # SRV_RAD_PER_US, negated if reversed
    ("servo_lo_us", "f8", (4,)),            # PWM and angle limits, widened by the tolerance
    ("servo_hi_us", "f8", (4,)),
    ("servo_lo_step_us", "f8", (4,)),       # the quantized pulses inside that range
    ("servo_hi_step_us", "f8", (4,)),
])

#: One tick of mixer output.
MIXER_OUTPUT = np.dtype([
    ("outputs_us", "f8", (8,)),             # pulse widths: 1-4 ESCs, 5-8 tilt servos
    ("saturated", "u1", (8,)),              # 1 where the command was beyond the output's range
    ("rotor_speed_radps", "f8", (4,)),      # signed rotor speeds outputs 1-4 stand for
    ("tilt_rad", "f8", (4,)),               # tilt angles outputs 5-8 stand for
])

# A command is flagged saturated only when beyond the range by more than floating-point noise
# (pi / (pi/500) is not exactly 500).
_SATURATION_TOLERANCE_US = 1e-6


def calibrate(params) -> np.void:
    """The MIXER record of the parameter table's PWM_MAIN_*, ESC_W_MAX_HW, SRV_* and PWM_RES_US."""
    cal = np.zeros(1, MIXER)[0]
    rev_mask = int(params["PWM_MAIN_REV"])
    res = params["PWM_RES_US"]
    cal["w_max_radps"], cal["resolution_us"] = params["ESC_W_MAX_HW"], res
    for i in range(4):
        lo_us, hi_us = params[f"PWM_MAIN_MIN{i + 1}"], params[f"PWM_MAIN_MAX{i + 1}"]
        reverse = rev_mask >> i & 1
        cal["esc_zero_us"][i] = hi_us if reverse else lo_us
        cal["esc_span_us"][i] = lo_us - hi_us if reverse else hi_us - lo_us
        cal["esc_spin"][i] = SPIN_DIRECTION[i]
    limit_angles = bool(params["SRV_ANG_LIM_EN"])
    for i in range(4):
        n = i + 5
        lo_us, hi_us, trim_us = params[f"PWM_MAIN_MIN{n}"], params[f"PWM_MAIN_MAX{n}"], params[f"PWM_MAIN_TRIM{n}"]
        rad_per_us = -params["SRV_RAD_PER_US"] if rev_mask >> (n - 1) & 1 else params["SRV_RAD_PER_US"]
        if limit_angles:
            ends_us = sorted(trim_us + angle / rad_per_us for angle in (params["SRV_ANG_MIN"], params["SRV_ANG_MAX"]))
            # The pulse range wins where the two disagree (a trim outside [MIN, MAX]).
            lo_us, hi_us = min(max(ends_us[0], lo_us), hi_us), min(max(ends_us[1], lo_us), hi_us)
        lo_us, hi_us = lo_us - _SATURATION_TOLERANCE_US, hi_us + _SATURATION_TOLERANCE_US
        # Whole steps only inside the range, so that rounding never steps over an angle limit.
        lo_step = math.ceil(lo_us / res) * res if res > 0 else lo_us
        hi_step = max(math.floor(hi_us / res) * res, lo_step) if res > 0 else hi_us
        cal["servo_trim_us"][i], cal["servo_rad_per_us"][i] = trim_us, rad_per_us
        cal["servo_lo_us"][i], cal["servo_hi_us"][i] = lo_us, hi_us
        cal["servo_lo_step_us"][i], cal["servo_hi_step_us"][i] = lo_step, hi_step
    return cal


@njit(cache=True)
def _quantize(pulse_us: float, resolution_us: float) -> float:
    return round(pulse_us / resolution_us) * resolution_us if resolution_us > 0.0 else pulse_us


@njit(cache=True)
def esc_speed_radps(cal, i: int, pulse_us: float) -> float:
    """The signed rotor speed [rad/s] an ESC reads from a pulse [us] (beyond its range: stopped or full)."""
    fraction = min(max((pulse_us - cal["esc_zero_us"][i]) / cal["esc_span_us"][i], 0.0), 1.0)
    return cal["esc_spin"][i] * cal["w_max_radps"] * fraction


@njit(cache=True)
def mix(cal, rotor_speed_cmd_radps: np.ndarray, tilt_cmd_rad: np.ndarray, out) -> int:
    """Commands (signed rotor speeds (4,) [rad/s], tilts (4,) [rad]) to the MIXER_OUTPUT record
    out; returns the number of saturated outputs. A NaN command puts its output at the disarmed
    value and flags it saturated."""
    res = cal["resolution_us"]
    n_saturated = 0
    for i in range(4):
        fraction = rotor_speed_cmd_radps[i] * cal["esc_spin"][i] / cal["w_max_radps"]
        in_range = 0.0 <= fraction <= 1.0                   # False for NaN
        if not in_range:
            fraction = 1.0 if fraction > 1.0 else 0.0       # NaN: stopped, the disarmed value
        pulse = _quantize(cal["esc_zero_us"][i] + fraction * cal["esc_span_us"][i], res)
        out["outputs_us"][i] = pulse
        out["saturated"][i] = not in_range
        n_saturated += not in_range
        out["rotor_speed_radps"][i] = esc_speed_radps(cal, i, pulse)
    for i in range(4):
        trim, rad_per_us = cal["servo_trim_us"][i], cal["servo_rad_per_us"][i]
        pulse = trim + tilt_cmd_rad[i] / rad_per_us
        in_range = cal["servo_lo_us"][i] <= pulse <= cal["servo_hi_us"][i]   # False for NaN
        if math.isnan(pulse):
            pulse = trim                                    # the disarmed value
        pulse = _quantize(min(max(pulse, cal["servo_lo_step_us"][i]), cal["servo_hi_step_us"][i]), res)
        out["outputs_us"][4 + i] = pulse
        out["saturated"][4 + i] = not in_range
        n_saturated += not in_range
        out["tilt_rad"][i] = (pulse - trim) * rad_per_us
    return n_saturated


@njit(cache=True)
def disarmed(cal, out) -> None:
    """The disarmed outputs into out: ESCs at zero speed, servos at trim (moved into their range
    if the trim lies outside it); nothing flagged."""
    zero = (0.0, 0.0, 0.0, 0.0)
    mix(cal, zero, zero, out)
    for i in range(8):
        out["saturated"][i] = 0


def tilt_travel_rad(cal: np.void) -> tuple[np.ndarray, np.ndarray]:
    """The tilt angles (4,), (4,) [rad] at the ends of the pulses a servo can be sent unflagged
    (its whole steps): the travel the allocation keeps the commands in."""
    ends = [(cal["servo_lo_step_us"] - cal["servo_trim_us"]) * cal["servo_rad_per_us"],
            (cal["servo_hi_step_us"] - cal["servo_trim_us"]) * cal["servo_rad_per_us"]]
    return np.minimum(*ends), np.maximum(*ends)


def to_physical(cal: np.void, outputs_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pulses (8,) [us] to ((4,) signed rotor speeds [rad/s], (4,) tilt angles [rad])."""
    speeds = np.array([esc_speed_radps(cal, i, float(outputs_us[i])) for i in range(4)])
    tilts = (np.asarray(outputs_us[4:8], dtype=float) - cal["servo_trim_us"]) * cal["servo_rad_per_us"]
    return speeds, tilts
