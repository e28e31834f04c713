"""What the commander learns about failures, at its rate: actuators the failure detector found
failed, a crash, and a state the tick could not take (firmware_sim.board); and what the vehicle
can still do without a rotor (controller.equilibrium).

The commander decides what to do (firmware_sim.commander); this module finds and words it:
- a failed actuator (the tick has locked it in the law where CA_FAILURE_MODE = 1);
- a crash: an impact the accelerometer felt above FD_CRASH_ACC (at any time), or the vehicle
  tilted beyond FD_CRASH_TILT while armed on the ground (it tipped over; on the ground as the
  commander knows it: the law not flying, or the estimate within half a metre of the ground);
- whether the vehicle is at rest, to arm (the estimate's speed, the accelerometer's range check);
- the law's output or the plant's state not valid (counted by the tick): unrecoverable;
- a sensor fitted that has gone silent (pre-arm), and the estimate no longer valid (in flight);
- an IMU that keeps clipping (SENS_IMU_CLPNOTI), as PX4's VehicleIMU says it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.equilibrium import three_rotor_hover
from controller.rotations import tilt_angle
from firmware_sim.estimator import PHASE_ALIGNING
from firmware_sim.failure_detector import OPPOSITE_SPEED_MARGIN
from firmware_sim.records import field_view
from firmware_sim.sensors import ACCEL, STANDARD_GRAVITY_MPS2, silent_sensors

#: At rest (to arm): the estimate's speed below this [m/s] (well above its noise at rest) ...
AT_REST_MPS = 0.5
#: ... and the accelerometer's specific force within these [m/s^2] (PX4's accelerometer check).
AT_REST_ACCEL_MPS2 = (4.0, 15.0)
#: PX4's clipping notice (VehicleIMU): more than this many clipped axis samples since the last ...
CLIP_NOTICE_SAMPLES = 1000
#: ... and not within this of it, or of the boot [us].
CLIP_NOTICE_US = 3_000_000


@dataclass(frozen=True)
class ActuatorFailure:
    what: str               # "rotor" or "tilt servo"
    index: int              # 0-3
    text: str


class FailureMonitor:
    """Reads the board's state record `state` (failure detector, counters, estimate, estimator
    and sensor status) for the commander; `model()` is the controller's model."""

    def __init__(self, params, state: np.void, model) -> None:
        self.params = params
        self._s = state
        self._model = model
        self._peak_mps2 = field_view(state, "fd.peak_specific_force_mps2")
        self._q_WB, self._v_W_mps = field_view(state, "estimate.q_WB"), field_view(state, "estimate.v_W_mps")
        self._accel_B_mps2 = field_view(state, "sensors.imu.accel_B_mps2")
        self._sample_us = field_view(state, "sensors.sample_us")
        self._failures = field_view(state, "counters.actuator_failures")
        self._invalid = field_view(state, "counters.control_invalid"), field_view(state, "counters.plant_invalid")
        self._estimator_phase = field_view(state, "estimator.phase")
        self._clips = (("Gyro", field_view(state, "sensors.imu.gyro_clips")),
                       ("Accel", field_view(state, "sensors.imu.accel_clips")))
        self._valid = tuple((field_view(state, f"estimator.status.{flag}"), what) for flag, what in (
            ("attitude_valid", "Attitude"), ("vertical_valid", "Height"), ("horizontal_valid", "Position")))
        self.reset(int(state["time_us"]))

    def reset(self, boot_us: int) -> None:
        """Nothing known (at a reboot, at boot_us [us])."""
        self._known_rotors = [False] * 4
        self._known_servos = [False] * 4
        self._failures_seen = self._failures.item()
        self._invalid_seen = (self._invalid[0].item(), self._invalid[1].item())
        # (count, when): PX4's last notice time starts at its boot, 0 on its clock.
        self._clip_notices = [(sum(clips.tolist()), boot_us) for _, clips in self._clips]

    def clipping(self, now_us: int) -> list[str]:
        """PX4's words for a gyro or accelerometer that keeps clipping (SENS_IMU_CLPNOTI): more
        than CLIP_NOTICE_SAMPLES clipped axis samples since its last notice, and not within
        CLIP_NOTICE_US of it or of the boot."""
        if not self.params["SENS_IMU_CLPNOTI"]:
            return []
        texts = []
        for k, (name, clips) in enumerate(self._clips):
            total = sum(clips.tolist())        # of 3 axes: numpy's sum costs ten times as much
            seen, said_us = self._clip_notices[k]
            if total > seen + CLIP_NOTICE_SAMPLES and now_us - said_us > CLIP_NOTICE_US:
                self._clip_notices[k] = (total, now_us)
                texts.append(f"{name} 0 clipping, not safe to fly!")
        return texts

    def new_actuator_failures(self) -> list[ActuatorFailure]:
        """Actuators the failure detector found failed since the last call."""
        found = []
        if self._failures.item() == self._failures_seen:
            return found
        self._failures_seen = self._failures.item()
        fd, esc, servo = self._s["fd"], self._s["esc"], self._s["servo"]
        for i in range(4):
            if fd["rotor_failed"][i] and not self._known_rotors[i]:
                self._known_rotors[i] = True
                speed, expected = abs(esc["speed_radps"][i]), abs(fd["esc_model"]["speed_radps"][i])
                found.append(ActuatorFailure("rotor", i, f"Rotor {i + 1} failed: ESC reports {speed:.0f} rad/s, "
                                                        f"{expected:.0f} commanded"))
            if fd["servo_failed"][i] and not self._known_servos[i]:
                self._known_servos[i] = True
                angle, expected = math.degrees(servo["tilt_rad"][i]), math.degrees(fd["servo_model"]["tilt_rad"][i])
                found.append(ActuatorFailure("tilt servo", i, f"Tilt servo {i + 1} failed: at {angle:.1f} deg, "
                                                              f"{expected:.1f} commanded"))
        return found

    def stopped_rotors(self) -> list[int]:
        """The rotors the law holds at zero (failed and stopped)."""
        ctl = self._s["control"]
        return [i for i in range(4) if ctl["rotor_locked"][i] and ctl["w"][i] == 0.0]

    def three_rotor_tilt(self, failed: int) -> tuple[np.ndarray, float] | None:
        """The body's tilt relative to its heading (3, 3) in which the vehicle hovers without rotor
        `failed`, and that tilt [rad]; None if there is no such hover within the rotor speeds."""
        model = self._model()
        w_min, w_rest = model["rotor_speed_min_radps"], model["rotor_speed_rest_radps"]
        w, _, r_tilt, residual = three_rotor_hover(model, failed, w_min + OPPOSITE_SPEED_MARGIN * (w_rest - w_min))
        speeds = np.sqrt(np.abs(np.delete(w, failed)))
        feasible = np.all(speeds >= w_min) and np.all(speeds <= model["rotor_speed_max_radps"])
        if not (feasible and residual < 1e-6 * model["mass_kg"] * model["gravity_mps2"]):
            return None
        return r_tilt, float(math.acos(min(1.0, r_tilt[2, 2])))

    def crash(self, armed_on_ground: bool) -> str:
        """'' or why the vehicle has crashed; resets the detector's impact memory."""
        peak = self._peak_mps2.item()
        self._peak_mps2[0] = 0.0
        if peak > self.params["FD_CRASH_ACC"]:
            return f"impact of {peak / STANDARD_GRAVITY_MPS2:.0f} g"
        if not armed_on_ground:
            return ""
        tilt = tilt_angle(self._q_WB)
        if tilt > math.radians(self.params["FD_CRASH_TILT"]):
            return f"tipped over, {math.degrees(tilt):.0f} deg on the ground"
        return ""

    def not_at_rest(self) -> str:
        """'' or why the vehicle is not at rest to arm: the estimate's speed above AT_REST_MPS, or
        PX4's accelerometer range check (in free fall it reads about 0; the estimator holds its
        speed at 0 while it aligns)."""
        speed = float(np.linalg.norm(self._v_W_mps))
        if speed > AT_REST_MPS:
            return f"not at rest: moving at {speed:.1f} m/s"
        if self._sample_us[ACCEL] < 0:          # not sampled yet (powered on this tick)
            return ""
        low, high = AT_REST_ACCEL_MPS2
        force = float(np.linalg.norm(self._accel_B_mps2))
        if not low <= force <= high:
            return f"Accel Range, hold still on arming ({force:.1f} m/s^2)"
        return ""

    def silent_sensors(self) -> list[str]:
        """The sensors fitted whose samples have stopped arriving."""
        return silent_sensors(self._s["sensors"])

    def estimate_lost(self) -> str:
        """'' or what of the estimate the estimator no longer holds valid (after its alignment)."""
        if self._estimator_phase.item() == PHASE_ALIGNING:
            return ""
        for valid, what in self._valid:
            if not valid.item():
                return f"{what} estimate lost"
        return ""

    def invalid(self) -> str:
        """'' or what the tick could not take since the last call."""
        now = (self._invalid[0].item(), self._invalid[1].item())
        seen, self._invalid_seen = self._invalid_seen, now
        if now[0] > seen[0]:
            return "the control law's output is not finite (the estimate or the reference is not)"
        if now[1] > seen[1]:
            return "the simulated vehicle left its valid range (it is held where it last was valid)"
        return ""
