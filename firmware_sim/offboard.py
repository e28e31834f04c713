"""Offboard setpoints: what a client streams, whether it can be flown, and what it does to the
reference (PX4's offboard rules: any valid setpoint is proof of life in every mode, it is flown
only in OFFBOARD, and a stream older than COM_OF_LOSS_T is lost).

The fully actuated extension: a position setpoint and an attitude setpoint are tracked
independently while both are fresh. Validation loops on plain floats: a stream runs it at 20-50
Hz, and a repeated fixed target is not applied again while the reference is as it left it.

As PX4's position controller, any finite velocity, acceleration and yaw rate is flown, constrained
to the limits (horizontally on the norm, MPC_XY_VEL_MAX and MPC_ACC_HOR; climbing and descending
MPC_Z_VEL_MAX_UP/DN and MPC_ACC_UP_MAX/DOWN_MAX; the yaw rate to MPC_MAN_Y_MAX); a burst of
constrained setpoints is counted. The reference takes up a stream, and stops the motion of one
for a position, within PX4's tilt bound (tilt_acceleration_mps2). A position alone is a
rest-to-rest move within the same speed and acceleration limits along its line. In a body frame
the position is not used (PX4 ignores it there: streamed, an offset from where the vehicle is now
would never be reached).
"""

from __future__ import annotations

import math

import numpy as np

from controller.reference import Retargetable
from controller.rotations import quat_to_rot, rot_z
from firmware_sim.api import AttitudeSetpoint, PositionSetpoint, SetpointFrame, SetpointStatus

_UNIT_QUAT_TOLERANCE = 1e-3


def _used_entries(values, valid: tuple[bool, bool, bool]) -> list[float] | None:
    """The entries of a 3-vector where valid is True, as floats (None: not 3 values)."""
    values = np.asarray(values, dtype=float)
    if values.shape != (3,):
        return None
    return [v for v, ok in zip(values.tolist(), valid) if ok]


def _within(a: np.ndarray, b: np.ndarray, tolerance: float) -> bool:
    """max |a - b| <= tolerance, elementwise over arrays of one shape."""
    return all(abs(x - y) <= tolerance for x, y in zip(a.ravel().tolist(), b.ravel().tolist()))


def _position_used(sp: PositionSetpoint) -> tuple[bool, bool, bool]:
    """Where sp's position is used: nowhere in the body frame."""
    return (False, False, False) if sp.frame is SetpointFrame.BODY else sp.position_valid


def speed_bounds_mps(params) -> tuple[float, float, float]:
    """PX4's position-controller speed bounds (horizontal, up, down) [m/s]."""
    return params["MPC_XY_VEL_MAX"], params["MPC_Z_VEL_MAX_UP"], params["MPC_Z_VEL_MAX_DN"]


def acceleration_bounds_mps2(params) -> tuple[float, float, float]:
    """PX4's acceleration bounds (horizontal, up, down) [m/s^2] of automatic flight and offboard."""
    return params["MPC_ACC_HOR"], params["MPC_ACC_UP_MAX"], params["MPC_ACC_DOWN_MAX"]


def tilt_acceleration_mps2(params) -> float:
    """The largest acceleration [m/s^2] PX4's position controller flies offboard with: its thrust
    tilted at MPC_TILTMAX_AIR, g tan(tilt) (a stream's start and a stop from one are bounded so)."""
    return params["VEH_GRAVITY"] * math.tan(math.radians(params["MPC_TILTMAX_AIR"]))


def attitude_rate_max_radps(params) -> float:
    """The rate [rad/s] an offboard attitude or heading is turned at, at most: the smallest of
    PX4's rate limits, MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX (its attitude loop, a P
    on the error, turns as fast as they let it)."""
    return math.radians(min(params["MC_ROLLRATE_MAX"], params["MC_PITCHRATE_MAX"], params["MC_YAWRATE_MAX"]))


def along_line(d_W_m, horizontal: float, up: float, down: float) -> float:
    """The largest value along the line d (3,) whose horizontal part is at most `horizontal` and
    whose vertical part at most `up` (climbing) or `down` (descending)."""
    dx, dy, dz = (float(v) for v in d_W_m)
    h = math.hypot(dx, dy)
    length = math.hypot(h, dz)
    if length == 0.0:
        return horizontal
    limit = horizontal * length / h if h > 0.0 else math.inf
    if dz > 0.0:
        limit = min(limit, up * length / dz)
    elif dz < 0.0:
        limit = min(limit, down * length / -dz)
    return limit


def _constrained(vector_W: np.ndarray, horizontal: float, up: float, down: float) -> tuple[np.ndarray, bool]:
    """vector (3,) [W, z up] with its horizontal norm at most `horizontal` and z in -down..up, and
    whether that changed it."""
    x, y, z = vector_W.tolist()
    norm = math.hypot(x, y)
    if norm <= horizontal and -down <= z <= up:
        return vector_W, False
    scale = horizontal / norm if norm > horizontal else 1.0
    return np.array([x * scale, y * scale, min(max(z, -down), up)]), True


def check_position(sp: PositionSetpoint, params) -> str:
    """'' if the vehicle can fly sp, else why not (a velocity, acceleration or yaw rate beyond the
    limits it flies at them: apply_position)."""
    position_valid = _position_used(sp)
    position = _used_entries(sp.position_W_m, position_valid)
    fields = ((position, "position"), (_used_entries(sp.velocity_W_mps, sp.velocity_valid), "velocity"),
              (_used_entries(sp.acceleration_W_mps2, sp.acceleration_valid), "acceleration"))
    if True not in position_valid and True not in sp.velocity_valid and True not in sp.acceleration_valid:
        # PX4's "SET_POSITION_TARGET_LOCAL_NED invalid": a yaw alone is no setpoint (nor proof of life).
        return "invalid, missing position, velocity or acceleration"
    for used, what in fields:
        if used is None:
            return f"{what} needs 3 values"
        if not all(math.isfinite(v) for v in used):
            return f"{what} not finite"
    for value, what in ((sp.yaw_rad, "yaw"), (sp.yaw_rate_radps, "yaw rate")):
        if value is not None and not math.isfinite(value):
            return f"{what} not finite"
    limit = params["REF_POS_MAX"]
    if any(abs(v) > limit for v in position):
        return f"position beyond REF_POS_MAX = {limit:g} m"
    return ""


def incomplete_axes(sp: PositionSetpoint) -> str:
    """Why PX4's position controller would not fly sp, '' if it would (PositionControl::_inputValid):
    every axis needs a position, a velocity or an acceleration, and x and y have each of them
    together or not at all. PX4 then flies its failsafe setpoint instead: stop and wait."""
    kinds = (_position_used(sp), sp.velocity_valid, sp.acceleration_valid)
    bare = [axis for i, axis in enumerate("xyz") if not any(valid[i] for valid in kinds)]
    if bare:
        return f"nothing set on {' and '.join(bare)}"
    for valid, what in zip(kinds, ("position", "velocity", "acceleration")):
        if valid[0] != valid[1]:
            return f"a {what} on {'x' if valid[0] else 'y'} without {'y' if valid[0] else 'x'}"
    return ""


def check_attitude(sp: AttitudeSetpoint, params) -> str:
    """'' if the vehicle can fly sp, else why not."""
    if sp.q_WB is None and not (sp.omega_valid[0] and sp.omega_valid[1]):
        # PX4 takes body rates only with roll and pitch rates both: anything else without an
        # attitude is no setpoint, and no proof of life.
        return "no attitude and no roll and pitch rates: PX4 takes neither a thrust nor a yaw rate alone"
    if sp.q_WB is not None:
        q = np.asarray(sp.q_WB, dtype=float)
        if q.shape != (4,):
            return "quaternion needs 4 values"
        if not all(math.isfinite(v) for v in q.tolist()):
            return "quaternion not finite"
        norm = math.sqrt(sum(v * v for v in q.tolist()))
        if abs(norm - 1.0) > _UNIT_QUAT_TOLERANCE:
            return f"quaternion not unit (norm {norm:.4f})"
    omega = _used_entries(sp.omega_B_radps, sp.omega_valid)
    if omega is None:
        return "body rates need 3 values"
    rate_limit = 4.0 * params["REF_ANGVEL_MAX"]
    if not all(math.isfinite(v) for v in omega):
        return "body rates not finite"
    if any(abs(v) > rate_limit for v in omega):
        return f"body rate beyond {rate_limit:g} rad/s"
    if sp.thrust_B is not None:
        t = np.asarray(sp.thrust_B, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)) or np.any(np.abs(t) > 1.0):
            return "thrust_body must be 3 finite values in -1..1"
    return ""


class OffboardInput:
    """The last accepted setpoints, when they arrived, and how they move the reference."""

    def __init__(self, params) -> None:
        self._params = params
        self.position: PositionSetpoint | None = None
        self.position_us: int | None = None
        self.attitude: AttitudeSetpoint | None = None
        self.attitude_us: int | None = None
        # (reference, its revision, the setpoint's values) after the last fixed target applied
        self._steady_position: tuple = (None, -1)
        self._steady_attitude: tuple = (None, -1)
        self._status: SetpointStatus | None = None
        self._status_of: tuple = (None, -1)
        #: Bursts of position setpoints flown constrained to the limits: constrained ones in a row,
        #: none older than COM_OF_LOSS_T when the next comes.
        self.constrained_bursts = 0
        self._constrained_us: int | None = None

    def fresh(self, stamp_us: int | None, now_us: int) -> bool:
        return stamp_us is not None and now_us - stamp_us <= self._params["COM_OF_LOSS_T"] * 1e6

    def streaming(self, now_us: int) -> bool:
        """Whether any setpoint is fresh: the proof of life OFFBOARD needs."""
        return self.fresh(self.position_us, now_us) or self.fresh(self.attitude_us, now_us)

    def position_unset(self, now_us: int) -> tuple[bool, bool, bool]:
        """The axes a fresh position setpoint leaves to a velocity or an acceleration (PX4's
        position setpoint is NaN there); none if it is stale or stops the vehicle (incomplete)."""
        sp = self.position
        if sp is None or not self.fresh(self.position_us, now_us) or incomplete_axes(sp):
            return (False, False, False)
        return tuple(not used for used in _position_used(sp))  # type: ignore[return-value]

    def newest_us(self) -> int | None:
        stamps = [t for t in (self.position_us, self.attitude_us) if t is not None]
        return max(stamps) if stamps else None

    def wants_air(self, now_us: int, board_state, model) -> bool:
        """Whether a fresh setpoint asks for the vehicle to climb off the ground: a position
        setpoint's height, climb or upward acceleration (PX4's want_takeoff in offboard,
        MulticopterPositionControl), or, with no position setpoint fresh, an attitude setpoint's
        thrust above the weight (PX4 passes that thrust to the motors, no take-off logic between)."""
        sp = self.position
        if sp is not None and self.fresh(self.position_us, now_us):
            return ((_position_used(sp)[2] and sp.position_W_m[2] > 0.2)
                    or (sp.velocity_valid[2] and sp.velocity_W_mps[2] > 0.05)
                    or (sp.acceleration_valid[2] and sp.acceleration_W_mps2[2] > 0.05))
        att = self.attitude
        if att is None or att.thrust_B is None or not self.fresh(self.attitude_us, now_us):
            return False
        return _force_acceleration_W(att.thrust_B, board_state["estimate"]["R_WB"], model)[2] > 0.05

    def status(self, ref: Retargetable) -> SetpointStatus:
        """The last accepted setpoints and the reference's targets: the same object (its arrays
        read-only) until one of them changes."""
        status = self._status
        of_ref, of_revision = self._status_of
        if (status is not None and of_ref is ref and of_revision == ref.revision
                and status.position is self.position and status.position_time_us == self.position_us
                and status.attitude is self.attitude and status.attitude_time_us == self.attitude_us):
            return status
        target_p, target_R = ref.target_position, ref.target_orientation
        target_p.flags.writeable = target_R.flags.writeable = False
        self._status = SetpointStatus(target_p, target_R, self.position, self.position_us, self.attitude,
                                      self.attitude_us)
        self._status_of = (ref, ref.revision)
        return self._status

    # ----------------------------------------------------------------- applying

    def apply_fresh(self, ref: Retargetable, now_us: int, board_state, model) -> None:
        """Fly the setpoints that are fresh (on entering OFFBOARD, or at the hand-over to the law)."""
        if self.fresh(self.position_us, now_us):
            self.apply_position(ref, now_us, board_state)
        if self.fresh(self.attitude_us, now_us):
            self.apply_attitude(ref, now_us, board_state, model)

    def apply_position(self, ref: Retargetable, now_us: int, board_state) -> None:
        sp = self.position
        if incomplete_axes(sp):
            # PX4's failsafe setpoint: stop (velocity 0) and wait, the heading held.
            if self._steady_position != (ref, ref.revision, "stopped"):
                self._stop(ref, now_us * 1e-6)
                if not self.fresh(self.attitude_us, now_us):
                    hold_heading(ref, now_us * 1e-6)
                self._steady_position = (ref, ref.revision, "stopped")
            return
        steady = None
        if (sp.frame is SetpointFrame.WORLD and True not in sp.velocity_valid and True not in sp.acceleration_valid
                and sp.yaw_rate_radps is None):
            # A fixed target, as a stream repeats it: while the reference is as the last such
            # setpoint left it, the same one again changes nothing.
            steady = (ref, ref.revision, _used_entries(sp.position_W_m, sp.position_valid), sp.position_valid,
                      sp.yaw_rad, self.fresh(self.attitude_us, now_us))
            if steady == self._steady_position:
                return
        t = now_us * 1e-6
        now = board_state["reference"]
        params = self._params
        position_valid = _position_used(sp)
        position = np.asarray(sp.position_W_m, dtype=float)
        velocity = np.where(sp.velocity_valid, sp.velocity_W_mps, 0.0)
        acceleration = np.where(sp.acceleration_valid, sp.acceleration_W_mps2, 0.0)
        if sp.frame is SetpointFrame.BODY:
            target_R = ref.target_orientation
            heading = rot_z(math.atan2(target_R[1, 0], target_R[0, 0]))
            velocity, acceleration = heading @ velocity, heading @ acceleration
        constrained = False
        if any(sp.velocity_valid) or any(sp.acceleration_valid):
            velocity, v_constrained = _constrained(velocity, *speed_bounds_mps(params))
            acceleration, a_constrained = _constrained(acceleration, *acceleration_bounds_mps2(params))
            constrained = v_constrained or a_constrained
            # Where only an acceleration is given the reference keeps its own velocity, so that the
            # acceleration integrates (PX4's feed-forward where position and velocity are NaN).
            coasting = [a and not (p or v) for p, v, a in zip(position_valid, sp.velocity_valid,
                                                               sp.acceleration_valid)]
            ref.stream_position(t, np.where(position_valid, position, now["p_W_m"]),
                                np.where(sp.velocity_valid, velocity, np.where(coasting, now["v_W_mps"], 0.0)),
                                acceleration, acc_max_mps2=tilt_acceleration_mps2(params))
        elif any(position_valid):
            if ref.is_streaming_position:
                self._stop(ref, t)
            # A move within PX4's offboard bounds (PX4's position error drives a velocity within them).
            target = np.where(position_valid, position, ref.target_position)
            d_W_m = target - ref.target_position
            ref.set_limits(v_max_mps=along_line(d_W_m, *speed_bounds_mps(params)),
                           a_max_mps2=along_line(d_W_m, *acceleration_bounds_mps2(params)))
            retarget_position(ref, t, target)
        if not self.fresh(self.attitude_us, now_us):
            if sp.yaw_rad is not None:
                stream_attitude(ref, t, rot_z(sp.yaw_rad), None, params)
            elif sp.yaw_rate_radps is not None:
                rate_max_radps = math.radians(params["MPC_MAN_Y_MAX"])
                yaw_rate_radps = min(max(sp.yaw_rate_radps, -rate_max_radps), rate_max_radps)
                constrained = constrained or yaw_rate_radps != sp.yaw_rate_radps
                ref.stream_orientation(t, now["R_WD"].copy(), np.array([0.0, 0.0, yaw_rate_radps]))
            elif ref.is_streaming_orientation or any(now["omega_D_radps"].tolist()):
                # Neither a yaw nor a yaw rate: PX4 holds the heading it has, turning at 0 (its
                # position controller), so a turn an earlier setpoint streamed or asked for stops.
                hold_heading(ref, t)
        if constrained and not self.fresh(self._constrained_us, now_us):
            self.constrained_bursts += 1
        self._constrained_us = now_us if constrained else None
        if steady is not None:
            self._steady_position = (ref, ref.revision, *steady[2:])

    def _stop(self, ref: Retargetable, t_s: float) -> None:
        """Stop the motion as PX4's position controller stops it, within its tilt bound, not
        MPC_ACC_HOR (from 12 m/s: some 12 m, not 40)."""
        ref.hold_position(t_s, a_max_mps2=tilt_acceleration_mps2(self._params))

    def apply_attitude(self, ref: Retargetable, now_us: int, board_state, model) -> None:
        sp = self.attitude
        t = now_us * 1e-6
        if sp.q_WB is not None:
            q = np.asarray(sp.q_WB, dtype=float)
            R = quat_to_rot(q / np.linalg.norm(q))
            if True in sp.omega_valid:
                stream_attitude(ref, t, R, np.where(sp.omega_valid, sp.omega_B_radps, 0.0), self._params)
            else:
                # As for a fixed position target (apply_position).
                steady = (ref, ref.revision, q.tolist())
                if steady != self._steady_attitude:
                    stream_attitude(ref, t, R, None, self._params)
                    self._steady_attitude = (ref, ref.revision, steady[2])
        elif any(sp.omega_valid):
            stream_attitude(ref, t, board_state["reference"]["R_WD"].copy(),
                            np.where(sp.omega_valid, sp.omega_B_radps, 0.0), self._params)
        if sp.thrust_B is not None and not self.fresh(self.position_us, now_us):
            # Force mode: the body-frame force drives the translational reference directly; the
            # law tracks the resulting motion.
            now = board_state["reference"]
            ref.stream_position(t, now["p_W_m"].copy(), now["v_W_mps"].copy(),
                                _force_acceleration_W(sp.thrust_B, board_state["estimate"]["R_WB"], model))


def _force_acceleration_W(thrust_B, R_WB: np.ndarray, model) -> np.ndarray:
    """The acceleration (3,) [m/s^2, W] of an attitude setpoint's body force thrust_B (3,)
    (normalised to twice the weight: 2 g per unit, whatever the mass) in the attitude R_WB (3, 3),
    gravity included."""
    g = model["gravity_mps2"]
    return R_WB @ (np.asarray(thrust_B, dtype=float) * 2.0 * g) - np.array([0.0, 0.0, g])


# A streamed setpoint repeats its target: these compare on plain floats before retargeting.

def retarget_position(ref: Retargetable, t_s: float, target_W_m: np.ndarray) -> None:
    if not _within(target_W_m, ref.target_position, 1e-6):
        ref.retarget_position(t_s, target_W_m)



def hold_heading(ref: Retargetable, t_s: float) -> None:
    """Stop a turn as PX4's attitude loop stops it (its setpoint the attitude it has): at the
    stream filter's pace, not a planned turn's REF_ANGACC_MAX (from 3 rad/s: 0.9 rad, not 14)."""
    ref.hold_orientation(t_s, wdot_max_radps2=math.inf)


def stream_attitude(ref: Retargetable, t_s: float, R_target: np.ndarray, omega_D_radps: np.ndarray | None,
                    params) -> None:
    """An offboard attitude (3, 3) with its rate feed-forward (3,) [rad/s; D] (None: 0), taken up
    as PX4's attitude loop takes it: at once, at most at the rate limits (a planned turn at
    REF_ANGVEL_MAX would take 1 s for 10 deg, PX4 some 0.3 s)."""
    ref.stream_orientation(t_s, R_target, omega_D_radps, rate_max_radps=attitude_rate_max_radps(params))


def retarget_orientation(ref: Retargetable, t_s: float, R_target: np.ndarray) -> None:
    if not _within(R_target, ref.target_orientation, 1e-9):
        ref.retarget_orientation(t_s, R_target)
