"""Pre-flight calibration as PX4's commander runs it (gyro_calibration.cpp, level_calibration.cpp):
on the ground, between ticks at the commander's rate, saying how it goes in PX4's "[cal]" texts,
which QGroundControl's and MAVSDK's calibration follow.

- gyro: the rates averaged at rest over GYRO_S become CAL_GYRO0_XOFF/YOFF/ZOFF, which the IMU
  subtracts (firmware_sim.sensors); the estimator's bias then starts near 0;
- level: the estimated roll and pitch averaged at rest over LEVEL_S become SENS_BOARD_X_OFF /
  Y_OFF, the board's rotation the IMU readings are turned by, so that the estimate reads level
  where the vehicle stands level (an accelerometer's bias tilts it by up to a few degrees).
After either, the estimator's estimate of what it changed restarts from 0 (the gyro's bias, or
the accelerometer's), as EKF2 resets them when the IMU's calibration changes, and its attitude
converges to the readings' (ATT_W_ACC: seconds).
A run that sees motion (a rate range over GYRO_MOTION_RADPS, an angle range over
LEVEL_MOTION_RAD) starts again (PX4's retries: 20 for the gyro, 50 for the level), then fails;
so does one without fresh samples (a silent gyro, an estimator not navigating), or whose
result is outside the parameters' ranges. A PREFLIGHT_CALIBRATION of all zeros cancels one
("[cal] calibration cancelled"), a reboot ends it; neither writes anything. Parameters are
PX4's, in its frames (FRD): x forward, y right, z down.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from controller.rotations import rot_to_euler_rpy, quat_to_rot
from firmware_sim.api import ACCEPTED, CommandResult, EventKind, Outcome, Severity
from firmware_sim.sensors import FRD_FLIP, GYRO

#: How long each calibration averages [s, simulated].
GYRO_S, LEVEL_S = 2.0, 0.5
#: At rest: each rate axis within this range over a run [rad/s]; roll and pitch within this one [rad].
GYRO_MOTION_RADPS = 0.1
LEVEL_MOTION_RAD = math.radians(0.5)
#: PX4's level calibration refuses a mean roll or pitch beyond this [rad] ("excess roll angle").
LEVEL_MAX_RAD = 0.8
RETRIES = {"gyro": 20, "level": 50}


class Calibration:
    """The calibration running, if any: `start` one, `step` it at the commander's rate."""

    def __init__(self, state: np.void, set_parameter: Callable[[str, float], float], params,
                 sensor_config: Callable[[], np.void], emit: Callable[[EventKind, Severity, str], None]) -> None:
        """sensor_config: the board's sensors.SENSOR_CONFIG (the IMU's calibration in force)."""
        self._s, self._set, self._params, self._emit = state, set_parameter, params, emit
        self._sensor_config = sensor_config
        self._board_offsets_deg = (0.0, 0.0)      # SENS_BOARD_X/Y_OFF as the level run began
        self.kind: str | None = None          # "gyro" or "level" while one runs
        self._samples: list[np.ndarray] = []
        self._started_us = 0
        self._retries = 0
        self._reported = -1
        self._last_sample_us = -1

    @property
    def running(self) -> bool:
        return self.kind is not None

    def start(self, kind: str, time_us: int) -> CommandResult:
        """Begin `kind` ("gyro" or "level"); refused while armed or while another runs."""
        if self._s["status"]["armed"]:
            return CommandResult(Outcome.TEMPORARILY_REJECTED, "Calibration denied: armed")
        if self.running:
            return CommandResult(Outcome.TEMPORARILY_REJECTED, f"Calibration denied: {self.kind} calibration running")
        self.kind, self._retries = kind, 0
        self._board_offsets_deg = (self._params["SENS_BOARD_X_OFF"], self._params["SENS_BOARD_Y_OFF"])
        self._s["status"]["calibrating"] = 1
        self._restart(time_us)
        self._say(Severity.INFO, f"[cal] calibration started: 2 {kind}")
        return ACCEPTED

    def cancel(self, say: bool = True) -> None:
        """Stop the calibration running, writing nothing (say: "[cal] calibration cancelled")."""
        if self.running:
            self.kind = None
            self._s["status"]["calibrating"] = 0
            if say:
                self._say(Severity.INFO, "[cal] calibration cancelled")

    def step(self, time_us: int) -> None:
        if not self.running:
            return
        duration_s = GYRO_S if self.kind == "gyro" else LEVEL_S
        sample = self._sample()
        if sample is None:
            self._finish(False, "calibration failed: reading sensor")
            return
        self._samples.append(sample)
        progress = min(100, int(100 * (time_us - self._started_us) * 1e-6 / duration_s))
        step = 10 if self.kind == "gyro" else 20
        if progress >= self._reported + step:
            self._reported = progress - progress % step
            self._say(Severity.INFO, f"[cal] progress <{self._reported}>")
        if progress < 100:
            return
        samples = np.array(self._samples)
        limit = GYRO_MOTION_RADPS if self.kind == "gyro" else LEVEL_MOTION_RAD
        if np.any(samples.max(axis=0) - samples.min(axis=0) > limit):
            self._retries += 1
            if self._retries >= RETRIES[self.kind]:
                self._finish(False, "motion during calibration")
            else:
                if self.kind == "gyro":
                    self._say(Severity.CRITICAL, "[cal] motion, retrying..")
                self._restart(time_us)
            return
        self._finish(*self._apply(samples.mean(axis=0)))

    # ----------------------------------------------------------------- internals

    def _sample(self) -> np.ndarray | None:
        """The gyro's newest reading, or the estimate's roll and pitch; None if there is none
        fresh (the gyro silent since the last sample, the attitude not valid)."""
        sen = self._s["sensors"]
        if self.kind == "gyro":
            sample_us = int(sen["sample_us"][GYRO])
            if self._samples and sample_us == self._last_sample_us:
                return None
            self._last_sample_us = sample_us
            return sen["imu"]["gyro_B_radps"].copy()
        if not self._s["estimator"]["status"]["attitude_valid"]:
            return None
        roll, pitch, _ = rot_to_euler_rpy(quat_to_rot(self._s["estimate"]["q_WB"].copy()))
        return np.array([roll, pitch])

    def _apply(self, mean: np.ndarray) -> tuple[bool, str]:
        """Store what a run at rest measured (mean: the rates [rad/s], or roll and pitch [rad],
        in the body frame); (success, why not)."""
        p = self._params
        if self.kind == "gyro":
            # The readings are less the present offsets and turned by the board's rotation: what is
            # left of the bias, turned back into the sensor's frame, adds to the offsets.
            left_imu = self._sensor_config()["R_B_imu"].T @ mean
            values = {f"CAL_GYRO0_{axis}OFF": p[f"CAL_GYRO0_{axis}OFF"] + float(v)
                      for axis, v in zip("XYZ", left_imu * FRD_FLIP)}
        else:
            roll_frd, pitch_frd = mean[0], -mean[1]            # under D, roll is kept and pitch flips
            if abs(roll_frd) > LEVEL_MAX_RAD:
                return False, "excess roll angle"
            if abs(pitch_frd) > LEVEL_MAX_RAD:
                return False, "excess pitch angle"
            x_deg, y_deg = self._board_offsets_deg
            values = {"SENS_BOARD_X_OFF": x_deg + math.degrees(roll_frd),
                      "SENS_BOARD_Y_OFF": y_deg + math.degrees(pitch_frd)}
        if any(not p.spec(name).min <= value <= p.spec(name).max for name, value in values.items()):
            return False, "calibration failed: to set parameters"
        for name, value in values.items():
            self._set(name, value)
        return True, ""

    def _finish(self, success: bool, why: str) -> None:
        kind, self.kind = self.kind, None
        self._s["status"]["calibrating"] = 0
        if success:
            self._s["estimator"]["gyro_bias_B_radps" if kind == "gyro" else "accel_bias_B_mps2"][:] = 0.0
            self._say(Severity.INFO, f"[cal] calibration done: {kind}")
        else:
            self._say(Severity.CRITICAL, f"[cal] {why}")
            if not why.startswith("calibration failed"):
                self._say(Severity.CRITICAL, f"[cal] calibration failed: {kind}")

    def _restart(self, time_us: int) -> None:
        self._samples, self._started_us, self._reported = [], time_us, -1

    def _say(self, severity: Severity, text: str) -> None:
        self._emit(EventKind.INFO, severity, text)
