"""Actuator models: the four motor-ESC units and the four tilt servos.

Both take the physical values the (quantized) mixer outputs stand for and produce what the
plant reads after each step: rotor speeds and accelerations, per-rotor thrust scale, tilt
angles, rates and accelerations. Each is a first-order lag, discretised exactly
(x+ = target + (x - target) exp(-dt/tau)), so the response does not depend on the tick.

Rates and accelerations are averages over the last tick (change over dt), in ideal mode
(tau = 0) as with a lag: integrating them over the tick reproduces the change of the state
exactly, which keeps the plant's reaction and gyroscopic torques consistent with the motion.

The state arrays are read-only views that each step updates in place: copy them to keep
a history. Each bank keeps its whole state in one flat array (`state`, the layout of
firmware_sim.tick_fast), so that the compiled tick can step it in place.
"""

from __future__ import annotations

import math

import numpy as np

from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim.params import ParameterTable

NUM_ROTORS = 4


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


def _check_step(dt_s: float) -> None:
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")


def _check_index(index: int) -> None:
    if index not in range(NUM_ROTORS):
        raise IndexError(f"actuator index {index} outside 0..{NUM_ROTORS - 1}")


def _clip_in_place(x: np.ndarray, lo: float, hi: float) -> None:
    """np.clip(x, lo, hi, out=x), without np.clip's overhead on small arrays."""
    np.maximum(x, lo, out=x)
    np.minimum(x, hi, out=x)


def _lag_decay(dt_s: float, tau_s: float) -> float:
    """exp(-dt/tau): the part of the error a first-order lag keeps over one tick."""
    return math.exp(-dt_s / tau_s) if tau_s > 0.0 else 0.0


class EscBank:
    """Four motor-ESC units: rotor speed follows its target with a first-order lag.

    Speeds are signed: rotor i turns only in SPIN_DIRECTION[i], up to ESC_W_MAX_HW; a target
    of the wrong sign means zero speed.
    """

    def __init__(self, params: ParameterTable) -> None:
        self._params = params
        self._target_radps = np.zeros(NUM_ROTORS)
        state = np.zeros(4 * NUM_ROTORS)
        state[8:12] = 1.0
        self.use_storage(state)
        self.reload()

    def use_storage(self, state: np.ndarray) -> None:
        """Keep the state in `state` (16,) float64 from now on (a view into the compiled tick's
        buffer), starting from the present state: [speed (4), accel (4), thrust scale (4), stopped (4, 0/1)]."""
        if hasattr(self, "state"):
            state[:] = self.state
        self.state = state
        self._speed_radps = state[0:4]
        self._accel_radps2 = state[4:8]
        self._thrust_scale = state[8:12]
        self._stopped = state[12:16]
        self.rotor_speed_radps = _read_only(self._speed_radps)
        """(4,) signed rotor speeds [rad/s] (spin axis of propeller i)"""
        self.rotor_accel_radps2 = _read_only(self._accel_radps2)
        """(4,) signed rotor accelerations [rad/s^2], mean over the last tick"""
        self.thrust_scale = _read_only(self._thrust_scale)
        """(4,) factor on k_f per rotor (propeller damage); 1 = healthy"""

    def reload(self) -> None:
        """Re-read ESC_TAU and ESC_W_MAX_HW (call after a change)."""
        self._tau_s = self._params["ESC_TAU"]
        self._w_max_radps = self._params["ESC_W_MAX_HW"]

    def reset(self, rotor_speed_radps: np.ndarray | None = None) -> None:
        """Set the speeds (4,) [rad/s] (default: stopped) and zero the accelerations.

        Faults stay; clear_faults() removes them.
        """
        speed = np.zeros(NUM_ROTORS) if rotor_speed_radps is None else np.asarray(rotor_speed_radps, dtype=float)
        magnitude = speed * SPIN_DIRECTION if speed.shape == (NUM_ROTORS,) else np.full(NUM_ROTORS, np.nan)
        if not np.all((magnitude >= 0.0) & (magnitude <= self._w_max_radps)):
            raise ValueError(f"rotor speeds {speed} need shape (4,), the spin directions {SPIN_DIRECTION} "
                             f"and magnitudes up to ESC_W_MAX_HW = {self._w_max_radps} rad/s")
        self._speed_radps[:] = speed
        self._accel_radps2[:] = 0.0

    def step(self, target_speed_radps: np.ndarray, dt_s: float) -> None:
        """Advance by dt_s [s] towards the signed target speeds (4,) [rad/s]."""
        _check_step(dt_s)
        target = self._target_radps
        np.multiply(target_speed_radps, SPIN_DIRECTION, out=target)
        _clip_in_place(target, 0.0, self._w_max_radps)
        np.copyto(target, 0.0, where=self._stopped != 0.0)
        target *= SPIN_DIRECTION
        # accel holds the change over the tick: (target - w)(1 - exp(-dt/tau)).
        accel = self._accel_radps2
        np.subtract(target, self._speed_radps, out=accel)
        accel *= 1.0 - _lag_decay(dt_s, self._tau_s)
        self._speed_radps += accel
        accel /= dt_s

    def set_fault(self, index: int, stopped: bool = False, thrust_scale: float = 1.0) -> None:
        """Fault rotor `index` (0..3): stopped (spins down with its lag, ignores its command)
        and/or thrust_scale (>= 0) on its k_f. Replaces any earlier fault of that rotor."""
        _check_index(index)
        if not (math.isfinite(thrust_scale) and thrust_scale >= 0.0):
            raise ValueError(f"thrust_scale must be finite and >= 0, got {thrust_scale}")
        self._stopped[index] = stopped
        self._thrust_scale[index] = thrust_scale

    def clear_faults(self) -> None:
        self._stopped[:] = False
        self._thrust_scale[:] = 1.0

    @property
    def faults(self) -> tuple[str, ...]:
        """One line per faulty rotor, numbered 1..4 as the outputs, e.g. 'rotor 2: stopped'."""
        lines = []
        for i in range(NUM_ROTORS):
            what = []
            if self._stopped[i]:
                what.append("stopped")
            if self._thrust_scale[i] != 1.0:
                what.append(f"thrust x{self._thrust_scale[i]:.2f}")
            if what:
                lines.append(f"rotor {i + 1}: {', '.join(what)}")
        return tuple(lines)


class ServoBank:
    """Four tilt servos: position servos with a first-order lag, a rate limit and optional
    angle limits (SRV_*). Ideal mode (SRV_TAU = 0) puts the angle on the target in one tick,
    with no rate limit."""

    def __init__(self, params: ParameterTable) -> None:
        self._params = params
        self._target_rad = np.zeros(NUM_ROTORS)
        self._delta_rad = np.zeros(NUM_ROTORS)
        self.use_storage(np.zeros(5 * NUM_ROTORS))
        self.reload()

    def use_storage(self, state: np.ndarray) -> None:
        """Keep the state in `state` (20,) float64 from now on (a view into the compiled tick's
        buffer), starting from the present state: [tilt (4), rate (4), accel (4), stuck (4, 0/1),
        stuck angle (4)]."""
        if hasattr(self, "state"):
            state[:] = self.state
        self.state = state
        self._tilt_rad = state[0:4]
        self._rate_radps = state[4:8]
        self._accel_radps2 = state[8:12]
        self._stuck = state[12:16]
        self._stuck_rad = state[16:20]              # the angle a stuck servo holds
        self.tilt_rad = _read_only(self._tilt_rad)
        """(4,) tilt angles alpha_i [rad] about the arms (X_Pi)"""
        self.tilt_rate_radps = _read_only(self._rate_radps)
        """(4,) tilt rates [rad/s], mean over the last tick"""
        self.tilt_accel_radps2 = _read_only(self._accel_radps2)
        """(4,) tilt accelerations [rad/s^2]: change of the tilt rate over the last tick / dt"""

    def reload(self) -> None:
        """Re-read SRV_TAU, SRV_RATE_MAX and the angle limits (call after a change)."""
        p = self._params
        self._tau_s = p["SRV_TAU"]
        self._rate_max_radps = p["SRV_RATE_MAX"]
        self._limits_rad = (p["SRV_ANG_MIN"], p["SRV_ANG_MAX"]) if p["SRV_ANG_LIM_EN"] else None

    def reset(self, tilt_rad: np.ndarray | None = None, tilt_rate_radps: np.ndarray | None = None) -> None:
        """Set the angles (4,) [rad] and rates (4,) [rad/s] (default zero); zero the
        accelerations. The rates given are what the next step's acceleration starts from.
        Stuck servos stay stuck."""
        for name, value, array in (("tilt_rad", tilt_rad, self._tilt_rad),
                                   ("tilt_rate_radps", tilt_rate_radps, self._rate_radps)):
            value = np.zeros(NUM_ROTORS) if value is None else np.asarray(value, dtype=float)
            if value.shape != (NUM_ROTORS,) or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be 4 finite numbers, got {value}")
            array[:] = value
        self._accel_radps2[:] = 0.0

    def step(self, target_tilt_rad: np.ndarray, dt_s: float) -> None:
        """Advance by dt_s [s] towards the target angles (4,) [rad]."""
        _check_step(dt_s)
        target, delta = self._target_rad, self._delta_rad
        target[:] = target_tilt_rad
        np.copyto(target, self._stuck_rad, where=self._stuck != 0.0)
        if self._limits_rad is not None:
            _clip_in_place(target, *self._limits_rad)
        np.subtract(target, self._tilt_rad, out=delta)
        if self._tau_s > 0.0:
            delta *= 1.0 - _lag_decay(dt_s, self._tau_s)
            step_max_rad = self._rate_max_radps * dt_s
            _clip_in_place(delta, -step_max_rad, step_max_rad)
        self._tilt_rad += delta
        # accel = (new rate - old rate) / dt, with new rate = delta / dt
        delta /= dt_s
        np.subtract(delta, self._rate_radps, out=self._accel_radps2)
        self._accel_radps2 /= dt_s
        self._rate_radps[:] = delta

    def set_stuck(self, index: int, angle_rad: float | None) -> None:
        """Servo `index` (0..3) ignores its command and holds angle_rad [rad]; None frees it.

        Pass its present angle (tilt_rad[index]) for a servo jammed where it is; another
        angle is reached with the servo's own lag and rate limit, then held."""
        _check_index(index)
        if angle_rad is not None and not math.isfinite(angle_rad):
            raise ValueError(f"stuck angle must be finite, got {angle_rad}")
        self._stuck[index] = angle_rad is not None
        self._stuck_rad[index] = 0.0 if angle_rad is None else angle_rad

    @property
    def faults(self) -> tuple[str, ...]:
        """One line per stuck servo, numbered 1..4 as the propellers."""
        return tuple(f"tilt servo {i + 1}: stuck at {self._stuck_rad[i]:.3f} rad"
                     for i in range(NUM_ROTORS) if self._stuck[i])
