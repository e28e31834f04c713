"""The firmware's live reference for the jerk-level law of eqs (15)-(17): planned here, evaluated
by controller.reference_eval.

The law needs p_d with three derivatives and R_d with omega_d and two derivatives, all
continuous (p_d, R_d in C^3). `Retargetable` keeps them so through every change: retargets while
moving, queued poses (a trajectory), streamed setpoints passed through, and braking to a hold.
Time is an argument (seconds); nothing here reads a clock.

Position = base + an optional exponential transient (a stream, or a braking) + a sum of
rest-to-rest displacement segments. A retarget adds the segment (new target - old target)
starting then; each segment starts at rest, so the sum stays C^3 (a speed change replaces a
move's segments by others whose sum is C^3 too, see change_speed). Attitude = R_base @ B_1(t) @
... @ B_n(t), each B_i = exp([u_i]^ phi_i(t)) about a fixed axis; a retarget appends the
geodesic from I to R_old_target^T R_new_target. Finished segments, decayed transients and
finished leading factors fold into the bases (`fold`), at `next_fold_s` at the earliest.

omega_D is the desired body rate in the desired frame, omega_D = vee(R_WD^T dR_WD/dt) (the
paper's omega_d, before eq (16)).
"""

from __future__ import annotations

import math

import numpy as np

from controller import reference_eval
from controller.reference_eval import REFERENCE
from controller.reference_parts import (E_AXES, EULER_MIDDLE_MAX_RAD, AxisFactor, ExpPoly, MotionLimits,
                                        ProfileAt, RestToRestProfile, VecExpPoly, brake_limit, brake_rate,
                                        changed_speed, euler_chain, euler_derivatives, euler_xyz, orthonormalize,
                                        rates_of, relative_rates, stream_rate)
from controller.rotations import rot_z, so3_exp, so3_log

# A change smaller than this (m or rad) is no change: no segment is started for it.
_NOOP_TOL = 1e-12
_DEFAULT_STREAM_BANDWIDTH_RADPS = 10.0


class Retargetable:
    """The live reference: retargetable at any time, with streamed pass-through and queued poses.

    Limits (`limits`) hold for each planned segment; overlapping segments (a retarget while a move
    is under way) add up and may exceed them while they overlap. Streams are not limited. Call
    with non-decreasing t_s (the firmware clock); call stream_* once per received setpoint, with
    the time it was received, not once per tick.
    """

    def __init__(self, p_W_m: np.ndarray, R_WD: np.ndarray, limits: MotionLimits, *,
                 stream_bandwidth_radps: float = _DEFAULT_STREAM_BANDWIDTH_RADPS) -> None:
        """At rest at p_W_m (3,) [m; W] with attitude R_WD (3, 3)."""
        if not stream_bandwidth_radps > 0.0:
            raise ValueError("stream_bandwidth_radps must be > 0")
        self.limits = limits
        self.stream_bandwidth_radps = float(stream_bandwidth_radps)
        self._p_base = np.array(p_W_m, dtype=float).reshape(3)
        self._p_piece: VecExpPoly | None = None
        # (start, profile, displacement (3,) [m; W], its direction (3,) unit)
        self._p_segments: list[tuple[float, RestToRestProfile, np.ndarray, np.ndarray]] = []
        self._p_target = self._p_base.copy()
        self._p_streaming = False
        self._r_base = orthonormalize(R_WD)
        self._factors: list[AxisFactor] = []
        self._r_target = self._r_base.copy()
        self._r_streaming = False
        self._tilt: np.ndarray | None = None
        self._revision = 0
        self._program: np.ndarray | None = None
        self._fold_p_s = self._fold_r_s = math.inf
        self._rebuild_position()
        self._rebuild_orientation()

    # ------------------------------------------------------------------ queries

    @property
    def target_position(self) -> np.ndarray:
        """(3,) [m; W]: where the reference comes to rest (planned), or the last streamed position."""
        return self._p_target.copy()

    @property
    def target_orientation(self) -> np.ndarray:
        """(3, 3) R_WD: the attitude the reference comes to rest at, or the last streamed one."""
        return self._r_target.copy()

    @property
    def is_streaming_position(self) -> bool:
        return self._p_streaming

    @property
    def is_streaming_orientation(self) -> bool:
        return self._r_streaming

    @property
    def next_fold_s(self) -> float:
        """The earliest time at which a finished piece folds (inf: none pending): until then the
        structure, and so `program`, is fixed."""
        return self._next_fold_s

    @property
    def revision(self) -> int:
        """Increases with every change of the structure (a command, or a fold)."""
        return self._revision

    @property
    def program(self) -> np.ndarray:
        """The present structure as reference_eval's program (the same array until it changes)."""
        if self._program is None:
            self._program = self._pack()
        return self._program

    def fold(self, t_s: float) -> None:
        """Fold what has finished by t_s into the bases."""
        self._fold(t_s)

    def sample(self, t_s: float) -> np.void:
        """The reference at t_s [s] as a REFERENCE record (folds what has finished by then)."""
        self._fold(t_s)
        ref = np.zeros(1, REFERENCE)[0]
        reference_eval.sample(self.program, t_s, ref)
        return ref

    def is_settled(self, t_s: float) -> bool:
        """True when nothing streams and, from t_s on, the reference is within 1e-6 (m, rad, and per
        second up to the third derivative) of resting on its targets."""
        self._fold(t_s)
        if self._p_streaming or self._r_streaming:
            return False
        if self._p_piece is not None and self._p_piece.settle_s > t_s:
            return False
        if any(start + profile.duration_s > t_s for start, profile, _, _ in self._p_segments):
            return False
        return all(f.fn.settle_s <= t_s for f in self._factors)

    def is_slowing_to_rest(self, t_s: float) -> bool:
        """True when no position streams or brakes and, by t_s, every position move under way has
        ended its ramp up and one has begun its final slowing down (or none is under way), their
        directions at most 90 deg apart (a speed change's share a line): from t_s on, the speed
        only falls."""
        self._fold(t_s)
        if self._p_streaming or self._p_piece is not None:
            return False
        segments = self._p_segments
        if not segments:
            return True
        units = np.array([u for _, _, _, u in segments])
        return (all(t_s >= start + profile.t_accel_s for start, profile, _, _ in segments)
                and any(t_s >= start + profile.t_accel_s + profile.t_cruise_s for start, profile, _, _ in segments)
                and bool(np.all(units @ units.T >= 0.0)))

    def has_position_move(self, t_s: float) -> bool:
        """True when a planned position move (not a stream, not a braking alone) is under way at t_s."""
        self._fold(t_s)
        return bool(self._p_segments)

    def set_limits(self, *, v_max_mps: float | None = None, a_max_mps2: float | None = None,
                   w_max_radps: float | None = None, wdot_max_radps2: float | None = None) -> None:
        """Change some limits; they apply to retargets from now on (moves under way keep theirs)."""
        old = self.limits
        self.limits = MotionLimits(
            v_max_mps=old.v_max_mps if v_max_mps is None else v_max_mps,
            a_max_mps2=old.a_max_mps2 if a_max_mps2 is None else a_max_mps2,
            w_max_radps=old.w_max_radps if w_max_radps is None else w_max_radps,
            wdot_max_radps2=old.wdot_max_radps2 if wdot_max_radps2 is None else wdot_max_radps2)

    # ------------------------------------------------------------------ commands

    def change_speed(self, t_s: float, v_max_mps: float, a_max_mps2: float) -> bool:
        """Let the move under way go at v_max_mps from t_s on without stopping first, as PX4's
        flight tasks change speed: smoothly from its speed to v1 = v_max_mps within a_max_mps2, and
        it still comes to rest on its target (reference_parts.changed_speed). Only for a move along
        one line (nothing streams or brakes; its segments, one or the two a speed change makes,
        share a direction) that changed_speed can plan; returns whether the move now goes to v1
        (if not, nothing changed)."""
        self._fold(t_s)
        segments = self._p_segments
        if self._p_streaming or self._p_piece is not None or not segments:
            return False
        unit = segments[0][3]
        if any(not np.array_equal(u, unit) for _, _, _, u in segments):
            return False
        moves = [(start, profile) for start, profile, _, _ in segments]
        planned = changed_speed(t_s, moves, v_max_mps, a_max_mps2)
        if planned is None:
            return False
        shift_m, new_moves = planned
        if new_moves is not moves:
            self._p_base = self._p_base + unit * shift_m
            self._p_segments = [(start, profile, unit * profile.distance, unit) for start, profile in new_moves]
            self._rebuild_position()
        return True

    def retarget_position(self, t_s: float, p_W_m: np.ndarray) -> None:
        """Move to p_W_m (3,) [m; W] from time t_s on, rest to rest under the limits.

        While a position stream is active it ends first: the reference brakes (hold_position) and
        the move, from where the braking ends, is superposed on the braking.
        """
        self._fold(t_s)
        if self._p_streaming:
            self.hold_position(t_s)
        p = np.array(p_W_m, dtype=float).reshape(3)
        segment = self._position_segment(t_s, p)
        if segment is not None:
            self._add_position_segment(segment, p)

    @property
    def tilt_constraint(self) -> np.ndarray | None:
        """(3, 3) the body's attitude relative to its heading when only the heading is free (None:
        any attitude): see constrain_tilt."""
        return None if self._tilt is None else self._tilt.copy()

    def constrain_tilt(self, t_s: float, R_tilt: np.ndarray | None) -> None:
        """From t_s on only the heading is free: every attitude target becomes R_Z(its heading)
        R_tilt (a vehicle that lost a rotor hovers only so tilted), and the reference turns to the
        present target's at once, under the limits. None: any attitude again (the present target
        stays)."""
        self._tilt = None if R_tilt is None else orthonormalize(R_tilt)
        if self._tilt is not None:
            self.retarget_orientation(t_s, self._r_target)

    def _reachable(self, R_WD: np.ndarray) -> np.ndarray:
        if self._tilt is None:
            return R_WD
        R = np.asarray(R_WD, dtype=float)
        return rot_z(math.atan2(R[1, 0], R[0, 0])) @ self._tilt

    def retarget_orientation(self, t_s: float, R_WD: np.ndarray) -> None:
        """Turn to R_WD (3, 3) from time t_s on along a geodesic, rest to rest under the limits.

        While an attitude stream is active it ends first (hold_orientation), as for position.
        """
        self._fold(t_s)
        if self._r_streaming:
            self.hold_orientation(t_s)
        R_WD = self._reachable(R_WD)
        factor = self._orientation_factor(t_s, R_WD)
        if factor is not None:
            self._add_orientation_factor(factor, R_WD)

    def retarget_pose(self, t_s: float, p_W_m: np.ndarray, R_WD: np.ndarray) -> float:
        """retarget_position and retarget_orientation with a common duration (the slower one's);
        returns when the move arrives [s]."""
        self._fold(t_s)
        if self._p_streaming:
            self.hold_position(t_s)
        if self._r_streaming:
            self.hold_orientation(t_s)
        return self.queue_pose(t_s, p_W_m, R_WD)

    def queue_pose(self, start_s: float, p_W_m: np.ndarray, R_WD: np.ndarray) -> float:
        """A synchronised rest-to-rest move from the present targets to the pose (p_W_m, R_WD),
        starting at start_s (now or later, not before a move queued earlier starts); returns when
        it arrives [s]. A trajectory is a sequence of these."""
        p = np.array(p_W_m, dtype=float).reshape(3)
        R_WD = self._reachable(R_WD)
        segment = self._position_segment(start_s, p)
        factor = self._orientation_factor(start_s, R_WD)
        duration = max(segment[1].duration_s if segment else 0.0, factor.fn.profile.duration_s if factor else 0.0)
        if segment is not None:
            self._add_position_segment((start_s, segment[1].stretched(duration), *segment[2:]), p)
        if factor is not None:
            factor.fn = ProfileAt(factor.fn.profile.stretched(duration), start_s)
            self._add_orientation_factor(factor, R_WD)
        return start_s + duration

    def hold_position(self, t_s: float, a_max_mps2: float | None = None) -> np.ndarray:
        """Stop smoothly from the current motion and hold where the reference stops; returns that.

        Ends a stream and drops the moves under way. The braking is the (d/dt + lam)^3 decay of the
        velocity (brake_limit) with lam = min(stream bandwidth, a_max / (0.27 |v|)): within a_max
        (limits.a_max_mps2 unless given; inf: at the bandwidth) when braking from a steady velocity.
        """
        self._fold(t_s)
        now = self._state_at(t_s)
        p, v, a, j = (now[name].copy() for name in ("p_W_m", "v_W_mps", "a_W_mps2", "j_W_mps3"))
        self._p_streaming = False
        self._p_segments = []
        self._p_piece = None
        self._p_base = p
        self._p_target = p.copy()
        if np.any(v) or np.any(a) or np.any(j):
            self._brake_position(t_s, p, v, a, j, a_max_mps2)
        else:
            self._rebuild_position()
        return self._p_target.copy()

    def stop_point(self, t_s: float) -> np.ndarray:
        """Where hold_position(t_s) would bring the reference to rest (3,) [m; W]; nothing changes."""
        now = self._state_at(t_s)
        p, v, a, j = (now[name].copy() for name in ("p_W_m", "v_W_mps", "a_W_mps2", "j_W_mps3"))
        if not (np.any(v) or np.any(a) or np.any(j)):
            return p
        return brake_limit(p, v, a, j, self._brake_rate(v))

    def hold_orientation(self, t_s: float, wdot_max_radps2: float | None = None) -> np.ndarray:
        """Stop turning smoothly and hold the attitude where the reference stops; returns that.

        As hold_position, with lam = min(stream bandwidth, wdot_max / (0.27 |omega|)) (wdot_max
        limits.wdot_max_radps2 unless given).
        """
        self._fold(t_s)
        now = self._state_at(t_s)
        self._r_streaming = False
        self._brake_orientation(t_s, now["R_WD"].copy(), rates_of(now),
                                self.limits.wdot_max_radps2 if wdot_max_radps2 is None else wdot_max_radps2)
        return self._r_target.copy()

    def stream_position(self, t_s: float, p_W_m: np.ndarray, v_W_mps: np.ndarray | None = None,
                        a_W_mps2: np.ndarray | None = None, acc_max_mps2: float | None = None) -> None:
        """Pass a streamed setpoint through: at t_s the desired position is p (3,) [m; W], moving at
        v [m/s; W] with acceleration a [m/s^2; W] (None or NaN entries: 0; NaN position entries:
        keep the reference's own value on that axis, i.e. follow v there).

        The target is extrapolated, p + v tau + a tau^2/2 (tau = t - t_s), and tracked by a
        critically damped order-4 filter, (d/dt + lam)^4 error = 0, started from the reference's
        current p, v, a, j: the reference stays C^3 at every new sample, and follows a consistent
        stream (each sample on the previous one's extrapolation) exactly once the start-up error
        has decayed (about 3.5/lam). lam = stream_bandwidth_radps, or with acc_max_mps2 slower
        where the sample is far from the reference (stream_rate), so that the start-up stays
        within about acc_max. Not limited otherwise: use retarget_position for a limited move.
        Ends planned moves.
        """
        self._fold(t_s)
        now = self._state_at(t_s)
        x = [now[name].copy() for name in ("p_W_m", "v_W_mps", "a_W_mps2", "j_W_mps3")]
        p = np.array(p_W_m, dtype=float).reshape(3)
        p = np.where(np.isnan(p), x[0], p)
        v = np.zeros(3) if v_W_mps is None else np.nan_to_num(np.array(v_W_mps, dtype=float).reshape(3), nan=0.0)
        a = np.zeros(3) if a_W_mps2 is None else np.nan_to_num(np.array(a_W_mps2, dtype=float).reshape(3), nan=0.0)
        lam = self.stream_bandwidth_radps
        if acc_max_mps2 is not None:
            lam = stream_rate(float(np.linalg.norm(x[1] - v)), float(np.linalg.norm(x[0] - p)), acc_max_mps2, lam)
        self._p_streaming = True
        self._p_segments = []
        self._p_base = np.zeros(3)
        self._p_piece = VecExpPoly(t_s, lam, x, (p, v, 0.5 * a))
        self._p_target = p.copy()
        self._rebuild_position()

    def stream_orientation(self, t_s: float, R_WD: np.ndarray | None = None,
                           omega_D_radps: np.ndarray | None = None, rate_max_radps: float | None = None,
                           acc_max_radps2: float = math.inf) -> None:
        """Pass a streamed attitude through: at t_s the desired attitude is R_WD (3, 3) (None: the
        reference's own), turning at the body rate omega_D (3,) [rad/s; D] (None/NaN entries: 0).

        The target R_s(t) = R_WD exp([omega_D]^ tau) is tracked as R_d = R_s(t) @ F(t), with
        F = R_X(z1) R_Y(z2) R_Z(z3) starting at R_s^T R_d (so R_d is continuous) with the angle
        derivatives that keep omega, omega', omega'' continuous, each angle then decaying to 0
        under the same order-4 filter as stream_position (lam = stream_bandwidth_radps). If the
        attitude error is too large for those angles (|z2| > 1 rad), a geodesic factor decaying to
        I takes it and F starts at I. With rate_max_radps lam is slower where the sample is far
        from the reference, so that the turn keeps within about that rate and acc_max_radps2
        (stream_rate on the angle and rate errors); otherwise not limited: use
        retarget_orientation for a limited turn. Ends planned turns.
        """
        self._fold(t_s)
        now = self._state_at(t_s)
        r, w = now["R_WD"].copy(), rates_of(now)
        target = self._reachable(r if R_WD is None else orthonormalize(R_WD))
        omega = np.zeros(3) if omega_D_radps is None else np.nan_to_num(
            np.array(omega_D_radps, dtype=float).reshape(3), nan=0.0)
        if self._tilt is not None:          # only a turn about the vertical
            up_D = target[2]
            omega = (omega @ up_D) * up_D
        lam = self.stream_bandwidth_radps
        if rate_max_radps is not None:
            angle = float(np.linalg.norm(so3_log(target.T @ r)))
            lam = stream_rate(float(np.linalg.norm(w[:, 0] - omega)), angle, acc_max_radps2, lam, rate_max_radps)
        factors: list[AxisFactor] = []
        rate = float(np.linalg.norm(omega))
        if rate > 0.0:
            factors.append(AxisFactor(omega / rate, ExpPoly(t_s, lam, (0.0, rate, 0.0, 0.0), (0.0, rate, 0.0))))
        error = target.T @ r
        angles = euler_xyz(error)
        if abs(angles[1]) > EULER_MIDDLE_MAX_RAD:
            rotvec = so3_log(error)
            theta = float(np.linalg.norm(rotvec))
            factors.append(AxisFactor(rotvec / theta, ExpPoly(t_s, lam, (theta, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))))
            angles = (0.0, 0.0, 0.0)
        self._r_base, self._factors = target.copy(), factors
        self._rebuild_orientation()
        wa = rates_of(self._state_at(t_s))
        f_now = euler_chain(angles, np.zeros(3), np.zeros(3), np.zeros(3))[0].reshape(3, 3)
        rates = relative_rates(w, wa, f_now)
        for i, d in enumerate(zip(*euler_derivatives(angles, rates))):
            if angles[i] != 0.0 or any(d):
                self._factors.append(AxisFactor(E_AXES[i], ExpPoly(t_s, lam, (angles[i], *d), (0.0, 0.0, 0.0)),
                                                axis=i))
        self._r_streaming = True
        self._r_target = target.copy()
        self._rebuild_orientation()

    # ------------------------------------------------------------------ internals

    def _state_at(self, t_s: float) -> np.void:
        """The present structure sampled at t_s (no fold)."""
        ref = np.zeros(1, REFERENCE)[0]
        reference_eval.sample(self.program, t_s, ref)
        return ref

    def _position_segment(self, t_s: float, p: np.ndarray):
        disp = p - self._p_target
        distance = math.hypot(*disp.tolist())
        if distance < _NOOP_TOL:
            return None
        return t_s, RestToRestProfile(distance, self.limits.v_max_mps, self.limits.a_max_mps2), disp, disp / distance

    def _add_position_segment(self, segment, p: np.ndarray) -> None:
        self._p_segments.append(segment)
        self._p_target = p.copy()
        self._rebuild_position()

    def _orientation_factor(self, t_s: float, R_WD: np.ndarray) -> AxisFactor | None:
        rotvec = so3_log(np.ascontiguousarray(self._r_target.T @ np.asarray(R_WD, dtype=float)))
        angle = math.hypot(*rotvec.tolist())
        if angle < _NOOP_TOL:
            return None
        profile = RestToRestProfile(angle, self.limits.w_max_radps, self.limits.wdot_max_radps2)
        return AxisFactor(rotvec / angle, ProfileAt(profile, t_s))

    def _add_orientation_factor(self, factor: AxisFactor, R_WD: np.ndarray) -> None:
        self._factors.append(factor)
        self._r_target = orthonormalize(R_WD)
        self._rebuild_orientation()

    def _brake_rate(self, v: np.ndarray, a_max_mps2: float | None = None) -> float:
        a_max = self.limits.a_max_mps2 if a_max_mps2 is None else a_max_mps2
        return brake_rate(float(np.linalg.norm(v)), a_max, self.stream_bandwidth_radps)

    def _brake_position(self, t_s: float, p: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray,
                        a_max_mps2: float | None) -> None:
        lam = self._brake_rate(v, a_max_mps2)
        stop = brake_limit(p, v, a, j, lam)
        self._p_base = np.zeros(3)
        self._p_piece = VecExpPoly(t_s, lam, (p, v, a, j), (stop, np.zeros(3), np.zeros(3)))
        self._p_target = stop.copy()
        self._rebuild_position()

    def _brake_orientation(self, t_s: float, r: np.ndarray, w: np.ndarray, wdot_max_radps2: float) -> None:
        """Replace the attitude chain by r @ R_X(z1) R_Y(z2) R_Z(z3), the angles braking from 0."""
        self._r_base = r
        self._factors = []
        self._r_target = r.copy()
        if np.any(w):
            lam = brake_rate(float(np.linalg.norm(w[:, 0])), wdot_max_radps2, self.stream_bandwidth_radps)
            hold = r
            for i, d in enumerate(zip(*euler_derivatives((0.0, 0.0, 0.0), w))):
                if any(d):
                    stop = brake_limit(0.0, *d, lam)
                    self._factors.append(AxisFactor(E_AXES[i], ExpPoly(t_s, lam, (0.0, *d), (stop, 0.0, 0.0)),
                                                    axis=i))
                    hold = hold @ so3_exp(E_AXES[i] * stop)
            self._r_target = orthonormalize(hold)
        self._rebuild_orientation()

    def _fold(self, t_s: float) -> None:
        """Fold finished segments and decayed transients into the bases (exact at their end)."""
        if t_s < self.next_fold_s:
            return
        changed = False
        piece = self._p_piece
        if piece is not None and piece.end_s <= t_s:
            self._p_base = self._p_base + piece.final
            self._p_piece = None
            changed = True
        if any(start + prof.duration_s <= t_s for start, prof, _, _ in self._p_segments):
            keep = []
            for segment in self._p_segments:
                start, prof, disp, _ = segment
                if start + prof.duration_s <= t_s:
                    self._p_base = self._p_base + disp
                else:
                    keep.append(segment)
            self._p_segments = keep
            changed = True
        if changed:
            if self._p_piece is None and not self._p_segments and not self._p_streaming:
                self._p_base = self._p_target.copy()   # exactly on the target, no accumulated round-off
            self._rebuild_position()
        if self._factors and self._factors[0].fn.end_s <= t_s:
            while self._factors and self._factors[0].fn.end_s <= t_s:
                f = self._factors.pop(0)
                self._r_base = orthonormalize(self._r_base @ so3_exp(np.array(f.u) * f.fn.final))
            if not self._factors and not self._r_streaming:
                self._r_base = self._r_target.copy()
            self._rebuild_orientation()

    def _rebuild_position(self) -> None:
        """The evaluation matrix: [p, v, a, j] = [1, piece basis, segment s..s'''] @ M."""
        piece, segments = self._p_piece, self._p_segments
        if piece is None and not segments:
            self._p_m = None
        else:
            piece_rows = 0 if piece is None else len(piece.rows)
            m = np.zeros((1 + piece_rows + 4 * len(segments), 12))
            m[0, 0:3] = self._p_base
            if piece is not None:
                m[1:1 + piece_rows] = piece.rows
            if segments:
                # Segment k's rows: its direction in the p, v, a, j columns of s, s', s'', s'''.
                block = m[1 + piece_rows:].reshape(len(segments), 4, 12)
                units = np.array([e for _, _, _, e in segments])
                for n in range(4):
                    block[:, n, 3 * n:3 * n + 3] = units
            self._p_m = m
        ends = [start + prof.duration_s for start, prof, _, _ in segments]
        if piece is not None:
            ends.append(piece.end_s)
        self._fold_p_s = min(ends, default=math.inf)
        self._changed()

    def _rebuild_orientation(self) -> None:
        self._fold_r_s = self._factors[0].fn.end_s if self._factors else math.inf
        self._changed()

    def _changed(self) -> None:
        self._revision += 1
        self._program = None
        self._next_fold_s = min(self._fold_p_s, self._fold_r_s)

    def _pack(self) -> np.ndarray:
        """The structure as reference_eval's program (layout in its docstring)."""
        piece, segments, factors = self._p_piece, self._p_segments, self._factors
        rows = 0 if self._p_m is None else self._p_m.shape[0]
        parts: list = [[self.next_fold_s, rows, float(piece is not None), len(segments), len(factors)]]
        if rows == 0:
            parts.append(self._p_base)
        else:
            words = [] if piece is None else [piece.t0, piece.lam]
            for start, profile, _, _ in segments:
                words.append(start)
                words += profile.values
            parts += [words, self._p_m.ravel()]
        if not factors:
            parts.append(self._r_base.ravel())
        else:
            first = factors[0]
            rk, rk2 = self._r_base @ first.k, self._r_base @ first.k2
            if len(factors) == 1:
                # R_base exp([u]^ phi) = R_base + sin(phi) R_base K + (1 - cos(phi)) R_base K^2: linear
                # in (1, sin, 1 - cos, phi', phi'', phi''').
                m = np.zeros((6, 18))
                m[0, 0:9], m[1, 0:9], m[2, 0:9] = self._r_base.ravel(), rk.ravel(), rk2.ravel()
                m[3, 9:12], m[4, 12:15], m[5, 15:18] = first.u, first.u, first.u
                parts.append(m.ravel())
            else:
                parts += [self._r_base.ravel(), rk.ravel(), rk2.ravel()]
            words = []
            for f in factors:
                kind, values = f.fn.words()
                words += [float(f.axis), *f.u, kind, *values]
            parts.append(words)
        return np.concatenate(parts, dtype=float)
