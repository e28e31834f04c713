"""The 8-output mixer: 4 rotor-speed and 4 tilt commands to PWM pulses, and back.

Outputs 1-4 drive the ESCs of propellers 1-4, outputs 5-8 their tilt servos (array
indices 0-3 and 4-7). Pulses are integer microseconds: real PWM timers have about 1 us
resolution, so the emulated board quantizes the same way (0.7 rad/s per us on an ESC and
pi/500 rad = 0.36 deg per us on a servo with the default calibration), and everything
downstream (actuator models, telemetry) sees only what the wire can carry.

ESC map (linear in speed): |w| = ESC_W_MAX_HW * (us - MIN) / (MAX - MIN). Only the magnitude
goes on the wire; the sign is the motor's own spin direction (SPIN_DIRECTION), so a command
of the wrong sign for its rotor is a saturation at zero speed. The reverse bit mirrors the
pulse within [MIN, MAX] (zero speed is then MAX).
Servo map: alpha = (us - TRIM) * SRV_RAD_PER_US, negated when the reverse bit is set;
pulses are clamped to [MIN, MAX] and, if SRV_ANG_LIM_EN, to SRV_ANG_MIN..SRV_ANG_MAX.

Each call also returns the saturation flags and the physical values the clamped, quantized
pulses stand for, so the controller can feed saturation back (anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim.params import ParameterTable

NUM_ROTORS = 4
NUM_OUTPUTS = 2 * NUM_ROTORS
ESC_OUTPUTS = slice(0, NUM_ROTORS)              # outputs 1-4
SERVO_OUTPUTS = slice(NUM_ROTORS, NUM_OUTPUTS)  # outputs 5-8

# A command is flagged saturated only when it is beyond the range by more than
# floating-point noise (pi / (pi/500) is not exactly 500).
_SATURATION_TOLERANCE_US = 1e-6


@dataclass
class MixerOutput:
    """One tick of mixer output. Indices 0-3 are the ESCs, 4-7 the tilt servos."""

    outputs_us: np.ndarray = field(default_factory=lambda: np.zeros(NUM_OUTPUTS, dtype=np.int64))
    """(8,) int pulse widths [us]"""
    saturated: np.ndarray = field(default_factory=lambda: np.zeros(NUM_OUTPUTS, dtype=bool))
    """(8,) True where the command was beyond the output's range and was clamped"""
    rotor_speed_radps: np.ndarray = field(default_factory=lambda: np.zeros(NUM_ROTORS))
    """(4,) signed rotor speeds [rad/s] that outputs 1-4 stand for"""
    tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(NUM_ROTORS))
    """(4,) tilt angles alpha [rad] that outputs 5-8 stand for"""


class _EscCalibration(NamedTuple):
    zero_us: float        # pulse at zero speed (MIN, or MAX if reversed)
    span_us: float        # pulse change from zero to full speed (negative if reversed)
    spin: float           # +1 / -1: the rotor's spin direction (SPIN_DIRECTION)


class _ServoCalibration(NamedTuple):
    trim_us: float        # pulse at zero angle
    rad_per_us: float     # SRV_RAD_PER_US, negated if reversed
    lo_us: float          # range of pulses a command may ask for unflagged (PWM and angle
    hi_us: float          # limits, widened by the tolerance)
    lo_int_us: int        # the whole pulses inside that range
    hi_int_us: int


class Mixer:
    """Maps controller commands to calibrated, quantized PWM outputs and back.

    Eight outputs are few enough that a plain loop over them is several times faster than
    numpy calls on (4,) arrays; the results go into preallocated arrays when `out` is given.
    """

    def __init__(self, params: ParameterTable) -> None:
        self._params = params
        self.reload()

    def reload(self) -> None:
        """Re-read the calibration from the parameter table (call after a change)."""
        p = self._params
        rev_mask = int(p["PWM_MAIN_REV"])
        self._w_max_radps = p["ESC_W_MAX_HW"]
        self._esc: list[_EscCalibration] = []
        for i in range(NUM_ROTORS):
            lo_us, hi_us = p[f"PWM_MAIN_MIN{i + 1}"], p[f"PWM_MAIN_MAX{i + 1}"]
            if rev_mask >> i & 1:
                self._esc.append(_EscCalibration(hi_us, lo_us - hi_us, float(SPIN_DIRECTION[i])))
            else:
                self._esc.append(_EscCalibration(lo_us, hi_us - lo_us, float(SPIN_DIRECTION[i])))

        limit_angles = bool(p["SRV_ANG_LIM_EN"])
        self._servo: list[_ServoCalibration] = []
        for i in range(NUM_ROTORS, NUM_OUTPUTS):
            lo_us, hi_us = p[f"PWM_MAIN_MIN{i + 1}"], p[f"PWM_MAIN_MAX{i + 1}"]
            trim_us = p[f"PWM_MAIN_TRIM{i + 1}"]
            rad_per_us = -p["SRV_RAD_PER_US"] if rev_mask >> i & 1 else p["SRV_RAD_PER_US"]
            if limit_angles:
                ends_us = sorted(trim_us + angle / rad_per_us for angle in (p["SRV_ANG_MIN"], p["SRV_ANG_MAX"]))
                # The pulse range wins where the two disagree (a trim outside [MIN, MAX]).
                lo_us, hi_us = min(max(ends_us[0], lo_us), hi_us), min(max(ends_us[1], lo_us), hi_us)
            lo_us, hi_us = lo_us - _SATURATION_TOLERANCE_US, hi_us + _SATURATION_TOLERANCE_US
            # Whole pulses only inside the range, so that rounding never steps over an angle limit.
            lo_int_us = math.ceil(lo_us)
            hi_int_us = max(math.floor(hi_us), lo_int_us)
            self._servo.append(_ServoCalibration(trim_us, rad_per_us, lo_us, hi_us, lo_int_us, hi_int_us))

    def to_outputs(self, rotor_speed_cmd_radps: np.ndarray, tilt_cmd_rad: np.ndarray,
                   out: MixerOutput | None = None) -> MixerOutput:
        """Commands to pulses.

        rotor_speed_cmd_radps: (4,) signed rotor speeds [rad/s] (signs as SPIN_DIRECTION).
        tilt_cmd_rad: (4,) tilt angles alpha [rad].
        out: written in place and returned if given (no new arrays); else a new MixerOutput.
        A NaN command puts its output at the disarmed value and flags it saturated.
        """
        if out is None:
            out = MixerOutput()
        w_max_radps = self._w_max_radps
        pulses_us, saturated, speeds_radps, tilts_rad = [], [], [], []
        for (zero_us, span_us, spin), speed_radps in zip(
                self._esc, np.asarray(rotor_speed_cmd_radps, dtype=float).tolist()):
            # The speed along the rotor's own spin direction, as a fraction of full scale.
            fraction = speed_radps * spin / w_max_radps
            in_range = 0.0 <= fraction <= 1.0                     # False for NaN
            if not in_range:
                fraction = 1.0 if fraction > 1.0 else 0.0           # NaN: stopped, the disarmed value
            pulse_us = round(zero_us + fraction * span_us)
            pulses_us.append(pulse_us)
            saturated.append(not in_range)
            speeds_radps.append(self._esc_speed_radps(zero_us, span_us, spin, pulse_us))
        for (trim_us, rad_per_us, lo_us, hi_us, lo_int_us, hi_int_us), tilt_rad in zip(
                self._servo, np.asarray(tilt_cmd_rad, dtype=float).tolist()):
            pulse_us = trim_us + tilt_rad / rad_per_us
            in_range = lo_us <= pulse_us <= hi_us                  # False for NaN
            if math.isnan(pulse_us):
                pulse_us = trim_us                                  # the disarmed value
            pulse_int_us = round(min(max(pulse_us, lo_int_us), hi_int_us))
            pulses_us.append(pulse_int_us)
            saturated.append(not in_range)
            tilts_rad.append((pulse_int_us - trim_us) * rad_per_us)
        out.outputs_us[:] = pulses_us
        out.saturated[:] = saturated
        out.rotor_speed_radps[:] = speeds_radps
        out.tilt_rad[:] = tilts_rad
        return out

    def to_physical(self, outputs_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pulses (8,) [us] to ((4,) signed rotor speeds [rad/s], (4,) tilt angles [rad]).

        ESC pulses outside [MIN, MAX] read as stopped or full speed, as an ESC takes them.
        """
        pulses_us = np.asarray(outputs_us).tolist()
        rotor_speed_radps = np.array([self._esc_speed_radps(*cal, pulse_us)
                                      for cal, pulse_us in zip(self._esc, pulses_us[ESC_OUTPUTS])])
        tilt_rad = np.array([(pulse_us - cal.trim_us) * cal.rad_per_us
                             for cal, pulse_us in zip(self._servo, pulses_us[SERVO_OUTPUTS])])
        return rotor_speed_radps, tilt_rad

    def disarmed_outputs(self) -> np.ndarray:
        """(8,) int [us]: ESCs at zero speed (MIN, or MAX if reversed), servos at trim
        (moved into their range if the trim lies outside it)."""
        return self.to_outputs(np.zeros(NUM_ROTORS), np.zeros(NUM_ROTORS)).outputs_us

    def _esc_speed_radps(self, zero_us: float, span_us: float, spin: float, pulse_us: float) -> float:
        fraction = min(max((pulse_us - zero_us) / span_us, 0.0), 1.0)
        return spin * self._w_max_radps * fraction
