"""Reference generation: smooth desired poses for the jerk-level controller of eqs (15)-(17).

The law needs p_d with three derivatives and R_d with omega_d and two derivatives, all
continuous (p_d, R_d in C^3). This module makes them, as pure functions of time (seconds, an
argument; nothing here reads a clock):

- `RestToRestProfile`: a scalar C^3 rest-to-rest motion under speed and acceleration limits;
- `PositionSegment`, `OrientationSegment`, `Move`: a straight line and an SO(3) geodesic,
  synchronised to a common duration;
- `Trajectory`: waypoints traversed with rest-to-rest moves (the paper's simulations 1 and 2);
- `Retargetable`: the firmware's live reference; it can be retargeted while moving and can pass
  streamed setpoints through, with no jump in any derivative the law uses.

omega_D is the desired body rate expressed in the desired frame, omega_D = vee(R_WD^T dR_WD/dt)
(the paper's omega_d, before eq (16)); omega_dot_D and omega_ddot_D are its time derivatives.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from controller.rotations import euler_rpy_to_rot, hat, hat_squared, rot_x, so3_exp, so3_log

# max of S'(x) = 30 x^2 (1 - x)^2 (at x = 1/2): the peak acceleration of a ramp v_peak*S(t/T_a)
# is this times v_peak / T_a.
_S_ACC_PEAK = 1.875
# Peak of |d/ds e^-s (1 + s + s^2/2)| = e^-s s^2/2 (at s = 2): the largest deceleration of a
# (s + lam)^3 velocity decay from v0 is this times lam * v0 (used to pick the braking rate).
_BRAKE_ACC_PEAK = 2.0 * math.exp(-2.0)
# A change smaller than this (m or rad) is no change: no segment is started for it.
_NOOP_TOL = 1e-12
# An exponential transient is folded away (replaced by its limit) once it and its first three
# derivatives are all below this (m, m/s, ... or rad, rad/s, ...): far below any physical effect.
_DECAY_TOL = 1e-12
# is_settled(): the reference is within this (m, rad, and per second up to the third derivative)
# of resting on its target.
_SETTLE_TOL = 1e-6
_DEFAULT_STREAM_BANDWIDTH_RADPS = 10.0

_E_AXES = tuple(np.eye(3)[i].copy() for i in range(3))


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


_ZERO3 = _read_only(np.zeros(3))
# _orthonormalize takes one Newton step below this deviation of X^T X from I (the step's error,
# its square, is then below round-off), the SVD above.
_NEWTON_POLAR_TOL = 1e-8


def _orthonormalize(r: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition): removes accumulated round-off."""
    m = np.asarray(r, dtype=float)
    if m.shape == (3, 3):
        # Nearly orthonormal, as the callers' matrices are: one Newton step towards the polar
        # factor, X (3 I - X^T X) / 2, leaves an error of the square of X^T X - I, below
        # round-off. In plain floats: the SVD's small numpy operations cost 10-20 us each from the
        # cold caches a retarget meets.
        (a, b, c), (d, e, f), (g, h, i) = m.tolist()
        g00, g11, g22 = a * a + d * d + g * g, b * b + e * e + h * h, c * c + f * f + i * i   # X^T X
        g01, g02, g12 = a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i
        if max(abs(g00 - 1.0), abs(g11 - 1.0), abs(g22 - 1.0), abs(g01), abs(g02), abs(g12)) < _NEWTON_POLAR_TOL:
            s00, s11, s22 = (3.0 - g00) * 0.5, (3.0 - g11) * 0.5, (3.0 - g22) * 0.5
            s01, s02, s12 = -0.5 * g01, -0.5 * g02, -0.5 * g12
            out = [[x * s00 + y * s01 + z * s02, x * s01 + y * s11 + z * s12, x * s02 + y * s12 + z * s22]
                   for x, y, z in ((a, b, c), (d, e, f), (g, h, i))]
            (a, b, c), (d, e, f), (g, h, i) = out
            if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0.0:
                raise ValueError("not a rotation matrix (det < 0)")
            return np.array(out)
    u, _, vt = np.linalg.svd(m)
    m = u @ vt
    if np.linalg.det(m) < 0.0:
        raise ValueError("not a rotation matrix (det < 0)")
    return m


@dataclass(frozen=True)
class MotionLimits:
    """Limits of planned (rest-to-rest) motions; streamed setpoints are not limited."""

    v_max_mps: float          # largest speed along a straight line [m/s]
    a_max_mps2: float         # largest acceleration along it [m/s^2]
    w_max_radps: float        # largest angular speed about a geodesic's axis [rad/s]
    wdot_max_radps2: float    # largest angular acceleration about it [rad/s^2]

    def __post_init__(self) -> None:
        for name in ("v_max_mps", "a_max_mps2", "w_max_radps", "wdot_max_radps2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"MotionLimits.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class ReferenceSample:
    """The desired pose and its derivatives at one instant, as eqs (15)-(17) consume them.

    Arrays may be shared with the generator (those are flagged read-only): copy before mutating.
    """

    p_W_m: np.ndarray                 # (3,) desired position [m; W]
    v_W_mps: np.ndarray               # (3,) its velocity [m/s; W]
    a_W_mps2: np.ndarray              # (3,) acceleration [m/s^2; W]
    j_W_mps3: np.ndarray              # (3,) jerk [m/s^3; W]
    R_WD: np.ndarray                  # (3, 3) desired attitude, desired frame D -> W
    omega_D_radps: np.ndarray         # (3,) vee(R_WD^T dR_WD/dt) [rad/s; D]
    omega_dot_D_radps2: np.ndarray    # (3,) its time derivative [rad/s^2; D]
    omega_ddot_D_radps3: np.ndarray   # (3,) second time derivative [rad/s^3; D]

    @classmethod
    def at_rest(cls, p_W_m: np.ndarray, R_WD: np.ndarray) -> ReferenceSample:
        """At p_W_m (3,) [m; W] with attitude R_WD (3, 3), every derivative zero."""
        return cls(np.array(p_W_m, dtype=float).reshape(3), np.zeros(3), np.zeros(3), np.zeros(3),
                   np.array(R_WD, dtype=float).reshape(3, 3), np.zeros(3), np.zeros(3), np.zeros(3))


_new_object = object.__new__


def _make_sample(p, v, a, j, r, w0, w1, w2) -> ReferenceSample:
    """ReferenceSample(...) without the frozen dataclass's per-field __setattr__ (twice as fast)."""
    s = _new_object(ReferenceSample)
    s.__dict__.update(p_W_m=p, v_W_mps=v, a_W_mps2=a, j_W_mps3=j, R_WD=r, omega_D_radps=w0,
                      omega_dot_D_radps2=w1, omega_ddot_D_radps3=w2)
    return s


def _rest_sample(p_W_m: np.ndarray, R_WD: np.ndarray) -> ReferenceSample:
    return ReferenceSample(_read_only(p_W_m), _ZERO3, _ZERO3, _ZERO3, _read_only(R_WD), _ZERO3, _ZERO3, _ZERO3)


# ------------------------------------------------------------------------------------ profile


class RestToRestProfile:
    """Scalar motion s(t) from 0 to `distance` >= 0, at rest (s', s'', s''' = 0) at both ends, C^3.

    The speed ramps up as v_peak*S(t/T_a), S(x) = 10x^3 - 15x^4 + 6x^5, cruises at v_peak and ramps
    down symmetrically. max|s''| = 1.875 v_peak/T_a, so T_a = 1.875 v_peak/a_max; a distance too
    short to reach v_max gets v_peak = sqrt(distance*a_max/1.875) and no cruise. Then |s'| <= v_max
    and |s''| <= a_max. Units are the caller's (m or rad, per second).
    """

    __slots__ = ("distance", "v_max", "a_max", "v_peak", "t_accel_s", "t_cruise_s", "duration_s",
                 "_s_cruise0", "_k_acc", "_k_jerk")

    def __init__(self, distance: float, v_max: float, a_max: float) -> None:
        if not (math.isfinite(distance) and distance >= 0.0):
            raise ValueError(f"distance must be finite and >= 0, got {distance!r}")
        if not (v_max > 0.0 and a_max > 0.0):
            raise ValueError(f"limits must be > 0, got v_max={v_max!r}, a_max={a_max!r}")
        v_peak = v_max
        if distance < _S_ACC_PEAK * v_max * v_max / a_max:
            v_peak = math.sqrt(distance * a_max / _S_ACC_PEAK)
        t_accel = _S_ACC_PEAK * v_peak / a_max
        t_cruise = max(0.0, distance / v_peak - t_accel) if v_peak > 0.0 else 0.0
        self._set(distance, v_max, a_max, v_peak, t_accel, t_cruise)

    def _set(self, distance: float, v_max: float, a_max: float, v_peak: float, t_accel: float,
             t_cruise: float) -> None:
        self.distance, self.v_max, self.a_max = distance, v_max, a_max
        self.v_peak, self.t_accel_s, self.t_cruise_s = v_peak, t_accel, t_cruise
        self.duration_s = 2.0 * t_accel + t_cruise
        self._s_cruise0 = 0.5 * v_peak * t_accel            # s where the cruise starts
        self._k_acc = v_peak / t_accel if t_accel > 0.0 else 0.0
        self._k_jerk = self._k_acc / t_accel if t_accel > 0.0 else 0.0

    def stretched(self, duration_s: float) -> RestToRestProfile:
        """The same shape slowed down to last duration_s >= self.duration_s (limits still hold)."""
        if duration_s < self.duration_s * (1.0 - 1e-12) - 1e-12:
            raise ValueError(f"cannot stretch a {self.duration_s:g} s profile to a shorter {duration_s:g} s")
        new = object.__new__(RestToRestProfile)
        if self.duration_s <= 0.0:
            new._set(self.distance, self.v_max, self.a_max, 0.0, 0.0, max(duration_s, 0.0))
        else:
            k = max(duration_s, self.duration_s) / self.duration_s
            new._set(self.distance, self.v_max, self.a_max, self.v_peak / k, self.t_accel_s * k,
                     self.t_cruise_s * k)
        return new

    def _ramp_up(self, t: float) -> tuple[float, float, float, float]:
        x = t / self.t_accel_s
        x2 = x * x
        y = 1.0 - x
        return (self.v_peak * self.t_accel_s * x2 * x2 * (2.5 + x * (x - 3.0)),   # v_peak*T_a*int S
                self.v_peak * x2 * x * (10.0 + x * (6.0 * x - 15.0)),            # v_peak*S
                self._k_acc * 30.0 * x2 * y * y,                                 # v_peak/T_a*S'
                self._k_jerk * 60.0 * x * y * (1.0 - 2.0 * x))                   # v_peak/T_a^2*S''

    def sample(self, t_s: float) -> tuple[float, float, float, float]:
        """(s, s', s'', s''') at t_s after the start; clamped to rest before 0 and after the end."""
        if t_s <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if t_s >= self.duration_s:
            return self.distance, 0.0, 0.0, 0.0
        if t_s < self.t_accel_s:
            return self._ramp_up(t_s)
        t_down = self.duration_s - t_s
        if t_down < self.t_accel_s:
            # Symmetry: s(T - t) = distance - s(t).
            s, v, a, j = self._ramp_up(t_down)
            return self.distance - s, v, -a, j
        return self._s_cruise0 + self.v_peak * (t_s - self.t_accel_s), self.v_peak, 0.0, 0.0


# ----------------------------------------------------------------------------------- segments


class _ProfiledSegment:
    """A segment driven by one RestToRestProfile (`profile`) from `start_s`."""

    profile: RestToRestProfile
    start_s: float

    @property
    def duration_s(self) -> float:
        return self.profile.duration_s

    @property
    def end_s(self) -> float:
        return self.start_s + self.profile.duration_s

    def stretched(self, duration_s: float):
        """The same path with its profile slowed to duration_s (a copy; self if unchanged)."""
        if duration_s == self.duration_s:
            return self
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.profile = self.profile.stretched(duration_s)
        return new


class PositionSegment(_ProfiledSegment):
    """Straight line from p0_W_m to p1_W_m ((3,) [m; W]), starting at start_s, rest to rest."""

    def __init__(self, p0_W_m: np.ndarray, p1_W_m: np.ndarray, start_s: float, v_max_mps: float,
                 a_max_mps2: float) -> None:
        self.p0_W_m = _read_only(np.reshape(p0_W_m, 3))
        self.p1_W_m = _read_only(np.reshape(p1_W_m, 3))
        delta = self.p1_W_m - self.p0_W_m
        distance = float(np.linalg.norm(delta))
        self.direction_W = _read_only(delta / distance if distance > 0.0 else np.zeros(3))  # (3,) unit
        self.start_s = float(start_s)
        self.profile = RestToRestProfile(distance, v_max_mps, a_max_mps2)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(p [m], v [m/s], a [m/s^2], j [m/s^3]), each (3,) in W, at time t_s."""
        s, sd, sdd, sddd = self.profile.sample(t_s - self.start_s)
        e = self.direction_W
        return self.p0_W_m + s * e, sd * e, sdd * e, sddd * e


class OrientationSegment(_ProfiledSegment):
    """Geodesic R(t) = R0 @ so3_exp(u*phi(t)) from R0_WD to R1_WD, phi a rest-to-rest profile.

    (u, angle) = so3_log(R0^T R1): u is constant in the desired frame, so omega_D = u*phi',
    omega_dot_D = u*phi'', omega_ddot_D = u*phi''' and |omega_D| <= w_max, |omega_dot_D| <= wdot_max.
    """

    def __init__(self, R0_WD: np.ndarray, R1_WD: np.ndarray, start_s: float, w_max_radps: float,
                 wdot_max_radps2: float) -> None:
        self.R0_WD = _read_only(np.reshape(R0_WD, (3, 3)))
        self.R1_WD = _read_only(np.reshape(R1_WD, (3, 3)))
        rotvec = so3_log(self.R0_WD.T @ self.R1_WD)
        angle = float(np.linalg.norm(rotvec))
        self.axis_D = _read_only(rotvec / angle if angle > 0.0 else np.array([1.0, 0.0, 0.0]))  # (3,) unit
        self.start_s = float(start_s)
        self.profile = RestToRestProfile(angle, w_max_radps, wdot_max_radps2)
        k = hat(self.axis_D)
        self._R0K = _read_only(self.R0_WD @ k)
        self._R0K2 = _read_only(self.R0_WD @ k @ k)

    @property
    def angle_rad(self) -> float:
        return self.profile.distance

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R_WD (3, 3), omega_D, omega_dot_D, omega_ddot_D (3,) [rad/s^k; D]) at time t_s."""
        phi, d1, d2, d3 = self.profile.sample(t_s - self.start_s)
        u = self.axis_D
        # Rodrigues with R0 folded in: R0 exp(u phi) = R0 + sin(phi) R0 K + (1 - cos(phi)) R0 K^2.
        r = self.R0_WD + math.sin(phi) * self._R0K + (1.0 - math.cos(phi)) * self._R0K2
        return r, d1 * u, d2 * u, d3 * u


# Layout of the flat output vector a move or the retargetable reference evaluates into:
# p, v, a, j (3 each), R (9, row major), omega, omega_dot, omega_ddot (3 each).
_P, _V, _A, _J = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
_R, _W0, _W1, _W2 = slice(12, 21), slice(21, 24), slice(24, 27), slice(27, 30)


def _sample_from_flat(out: np.ndarray) -> ReferenceSample:
    return _make_sample(out[_P], out[_V], out[_A], out[_J], out[_R].reshape(3, 3), out[_W0], out[_W1], out[_W2])


class Move:
    """One position and one orientation segment with the same start and a common duration.

    The slower segment sets the duration; the faster one is stretched to it, so both start and
    arrive together. sample() is one small matrix product: the output is linear in
    (s, s', s'', s''', sin(phi), 1 - cos(phi), phi', phi'', phi''').
    """

    def __init__(self, position: PositionSegment, orientation: OrientationSegment) -> None:
        if abs(position.start_s - orientation.start_s) > 1e-12:
            raise ValueError("a Move's segments must start at the same time")
        duration = max(position.duration_s, orientation.duration_s)
        self.position = position.stretched(duration)
        self.orientation = orientation.stretched(duration)
        self.start_s = position.start_s
        self.duration_s = duration
        self.end_s = self.start_s + duration
        o = self.orientation
        e, u = self.position.direction_W, o.axis_D
        m = np.zeros((10, 30))     # row 9: the constant part (start pose)
        m[0, _P], m[1, _V], m[2, _A], m[3, _J] = e, e, e, e
        m[4, _R], m[5, _R] = o._R0K.ravel(), o._R0K2.ravel()
        m[6, _W0], m[7, _W1], m[8, _W2] = u, u, u
        m[9, _P], m[9, _R] = self.position.p0_W_m, o.R0_WD.ravel()
        self._m = m
        self._pos_profile, self._rot_profile = self.position.profile, o.profile

    @classmethod
    def between(cls, p0_W_m: np.ndarray, R0_WD: np.ndarray, p1_W_m: np.ndarray, R1_WD: np.ndarray,
                start_s: float, limits: MotionLimits) -> Move:
        """The synchronised rest-to-rest move from pose (p0, R0) to pose (p1, R1)."""
        return cls(PositionSegment(p0_W_m, p1_W_m, start_s, limits.v_max_mps, limits.a_max_mps2),
                   OrientationSegment(R0_WD, R1_WD, start_s, limits.w_max_radps, limits.wdot_max_radps2))

    def sample(self, t_s: float) -> ReferenceSample:
        tau = t_s - self.start_s
        s0, s1, s2, s3 = self._pos_profile.sample(tau)
        phi, d1, d2, d3 = self._rot_profile.sample(tau)
        w = np.array((s0, s1, s2, s3, math.sin(phi), 1.0 - math.cos(phi), d1, d2, d3, 1.0))
        return _sample_from_flat(w @ self._m)


# --------------------------------------------------------------------------------- trajectory


@dataclass(frozen=True)
class Waypoint:
    p_W_m: np.ndarray    # (3,) position [m; W]
    R_WD: np.ndarray     # (3, 3) attitude


class Trajectory:
    """Waypoints traversed with synchronised rest-to-rest moves.

    Timeline from start_s: hover_start_s at rest on the first waypoint, then the moves with dwell_s
    at rest between consecutive ones, then hover_end_s at rest on the last. Before start_s and after
    the end the reference rests on the first and last waypoint.
    """

    def __init__(self, waypoints: Sequence[Waypoint], limits: MotionLimits, *, start_s: float = 0.0,
                 hover_start_s: float = 0.0, dwell_s: float = 0.0, hover_end_s: float = 0.0) -> None:
        if not waypoints:
            raise ValueError("a trajectory needs at least one waypoint")
        if min(hover_start_s, dwell_s, hover_end_s) < 0.0:
            raise ValueError("hover and dwell times must be >= 0")
        self.waypoints = tuple(Waypoint(_read_only(np.reshape(w.p_W_m, 3)), _read_only(np.reshape(w.R_WD, (3, 3))))
                               for w in waypoints)
        self.limits = limits
        self.start_s = float(start_s)
        moves: list[Move] = []
        arrivals = [self.start_s]
        t = self.start_s + hover_start_s
        for i, (a, b) in enumerate(zip(self.waypoints[:-1], self.waypoints[1:])):
            if i > 0:
                t += dwell_s
            move = Move.between(a.p_W_m, a.R_WD, b.p_W_m, b.R_WD, t, limits)
            moves.append(move)
            t = move.end_s
            arrivals.append(t)
        self.moves = tuple(moves)
        self.arrival_times_s = tuple(arrivals)   # when the reference reaches (and rests on) each waypoint
        self.end_s = t + hover_end_s
        self.duration_s = self.end_s - self.start_s
        self._move_starts = [m.start_s for m in moves]
        first = self.waypoints[0]
        self._rest = _rest_sample(first.p_W_m, first.R_WD)

    def sample(self, t_s: float) -> ReferenceSample:
        """The reference at t_s [s]."""
        if not self.moves:
            return self._rest
        i = bisect.bisect_right(self._move_starts, t_s) - 1
        return self.moves[max(i, 0)].sample(t_s)


PAPER_SIM1_ANGLE_RAD = 0.94 * math.pi
# Section IV.B, the second (corrected) list: (p_d [m; W], eta_d = [roll, pitch, yaw] [rad]).
PAPER_SIM2_VERTICES = (
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((0.0, 3.0, 1.0), (0.0, -math.pi / 2, 0.0)),
    ((2.0, 3.0, 1.0), (-math.pi / 4, 0.0, -math.pi / 4)),
    ((2.0, 0.0, 0.0), (-1.41, -1.08, 0.25)),
    ((0.0, 0.0, 0.0), (0.31, -1.08, 0.25)),
)
PAPER_SIM2_LIMITS = MotionLimits(v_max_mps=1.0, a_max_mps2=1.0, w_max_radps=1.0, wdot_max_radps2=0.2)


def paper_simulation_1(hover_start_s: float = 1.0, hover_end_s: float = 3.0,
                       angle_rad: float = PAPER_SIM1_ANGLE_RAD, w_max_radps: float = 1.0,
                       wdot_max_radps2: float = 0.5) -> Trajectory:
    """Section IV.A: p_d = 0, R_d = R_X(theta(t)), theta: 0 -> 0.94 pi rest to rest."""
    limits = MotionLimits(v_max_mps=1.0, a_max_mps2=1.0, w_max_radps=w_max_radps, wdot_max_radps2=wdot_max_radps2)
    waypoints = [Waypoint(np.zeros(3), np.eye(3)), Waypoint(np.zeros(3), rot_x(angle_rad))]
    return Trajectory(waypoints, limits, hover_start_s=hover_start_s, hover_end_s=hover_end_s)


def paper_simulation_2(hover_start_s: float = 1.0, hover_end_s: float = 3.0, dwell_s: float = 0.0,
                       limits: MotionLimits = PAPER_SIM2_LIMITS) -> Trajectory:
    """Section IV.B: the square V1..V5, R = R_Z(yaw) R_Y(pitch) R_X(roll), rest to rest."""
    waypoints = [Waypoint(np.array(p), euler_rpy_to_rot(*eta)) for p, eta in PAPER_SIM2_VERTICES]
    return Trajectory(waypoints, limits, hover_start_s=hover_start_s, dwell_s=dwell_s, hover_end_s=hover_end_s)


# --------------------------------------------------------------- exponential transients
#
# Streams and braking use the free response of a critically damped linear filter of order 4,
# (d/dt + lam)^4 e = 0, whose solution is e(tau) = exp(-lam tau) f(tau) with f a cubic. The
# reference is x(tau) = P(tau) - e(tau), P the quadratic being tracked. With f's coefficients
# chosen from x's value and first three derivatives at tau = 0, x is continuous up to its third
# derivative there (its fourth jumps, which a jerk-level law does not see). The solution is exact
# for any tau: nothing is integrated, so the result does not depend on the tick rate.


def _exp_poly_coeffs(lam: float, e0, e1, e2, e3) -> list[list]:
    """dc[n][k]: e^(n)(tau) = exp(-lam tau) sum_k dc[n][k] tau^k, from e's derivatives at 0.

    Works on floats and on numpy arrays alike. f = exp(lam tau) e has Taylor coefficients
    c_n = (1/n!) sum_k C(n, k) lam^(n-k) e_k; differentiating exp(-lam tau) f maps f -> f' - lam f.
    """
    c = [e0, e1 + lam * e0, 0.5 * (e2 + 2.0 * lam * e1 + lam * lam * e0),
         (e3 + 3.0 * lam * e2 + 3.0 * lam * lam * e1 + lam ** 3 * e0) / 6.0]
    dc = [c]
    for _ in range(3):
        prev = dc[-1]
        dc.append([(k + 1) * prev[k + 1] - lam * prev[k] if k < 3 else -lam * prev[3] for k in range(4)])
    return dc


def _decay_time(lam: float, dc: list[list], tol: float) -> float:
    """A delay after which the transient and its first three derivatives are all below tol.

    Bounds |e^(n)| by exp(-lam tau) sum_k |dc[n][k]| tau^k, which decreases for lam*tau >= 3.
    """
    b = [sum(float(np.sum(np.abs(dc[n][k]))) for n in range(4)) for k in range(4)]
    if not any(b):
        return 0.0
    s = 3.0
    while s < 800.0:
        tau = s / lam
        if math.exp(-s) * (b[0] + tau * (b[1] + tau * (b[2] + tau * b[3]))) < tol:
            return tau
        s += 0.25
    return s / lam


def _brake_limit(x0, x1, x2, x3, lam: float):
    """Where the filter comes to rest when the tracked target is frozen at that point.

    With P = x0 + (x3 + 3 lam x2 + 3 lam^2 x1)/lam^3 the cubic coefficient of f vanishes and the
    velocity decays as a (d/dt + lam)^3 free response: x moves on and stops without coming back
    (monotonically when it starts from a steady velocity).
    """
    return x0 + (x3 + 3.0 * lam * x2 + 3.0 * lam * lam * x1) / lam ** 3


class _ExpPoly:
    """Scalar x(t) = P(tau) - exp(-lam tau) f(tau), tau = t - t0; P = p0 + p1 tau + p2 tau^2.

    Starts from x's value and derivatives x = (x0, x1, x2, x3) at t0 and tracks P = (p0, p1, p2).
    """

    __slots__ = ("t0", "lam", "p0", "p1", "p2", "dc", "end_s", "settle_s", "final")

    def __init__(self, t0: float, lam: float, x: Sequence[float], p: Sequence[float]) -> None:
        self.t0, self.lam = t0, lam
        self.p0, self.p1, self.p2 = (float(v) for v in p)
        self.dc = [[float(c) for c in row] for row in
                   _exp_poly_coeffs(lam, self.p0 - x[0], self.p1 - x[1], 2.0 * self.p2 - x[2], -x[3])]
        moving = self.p1 != 0.0 or self.p2 != 0.0
        self.end_s = math.inf if moving else t0 + _decay_time(lam, self.dc, _DECAY_TOL)
        self.settle_s = math.inf if moving else t0 + _decay_time(lam, self.dc, _SETTLE_TOL)
        self.final = self.p0     # the limit when the target is constant

    def sample(self, t_s: float) -> tuple[float, float, float, float]:
        if t_s >= self.end_s:
            return self.final, 0.0, 0.0, 0.0
        tau = t_s - self.t0
        if tau < 0.0:
            tau = 0.0
        eps = math.exp(-self.lam * tau)
        (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3), (d0, d1, d2, d3) = self.dc
        p1, p2 = self.p1, self.p2
        return (self.p0 + tau * (p1 + tau * p2) - eps * (a0 + tau * (a1 + tau * (a2 + tau * a3))),
                p1 + 2.0 * p2 * tau - eps * (b0 + tau * (b1 + tau * (b2 + tau * b3))),
                2.0 * p2 - eps * (c0 + tau * (c1 + tau * (c2 + tau * c3))),
                -eps * (d0 + tau * (d1 + tau * (d2 + tau * d3))))


class _VecExpPoly:
    """The (3,) vector version of _ExpPoly, as rows of the position evaluation matrix:

    [x, x', x'', x'''] (12,) = [1, tau, tau^2, eps, eps tau, eps tau^2, eps tau^3] @ rows (7, 12).
    """

    __slots__ = ("t0", "lam", "rows", "end_s", "settle_s", "final")

    def __init__(self, t0: float, lam: float, x: Sequence[np.ndarray], p: Sequence[np.ndarray]) -> None:
        p0, p1, p2 = (np.asarray(v, dtype=float) for v in p)
        dc = _exp_poly_coeffs(lam, p0 - x[0], p1 - x[1], 2.0 * p2 - x[2], -np.asarray(x[3], dtype=float))
        z = np.zeros(3)
        rows = [np.concatenate((p0, p1, 2.0 * p2, z)), np.concatenate((p1, 2.0 * p2, z, z)),
                np.concatenate((p2, z, z, z))]
        rows += [-np.concatenate([dc[n][k] for n in range(4)]) for k in range(4)]
        self.t0, self.lam, self.rows = t0, lam, np.array(rows)
        moving = bool(np.any(p1) or np.any(p2))
        self.end_s = math.inf if moving else t0 + _decay_time(lam, dc, _DECAY_TOL)
        self.settle_s = math.inf if moving else t0 + _decay_time(lam, dc, _SETTLE_TOL)
        self.final = _read_only(p0)

    def basis(self, t_s: float) -> tuple[float, ...]:
        tau = t_s - self.t0
        if tau < 0.0:
            tau = 0.0
        eps = math.exp(-self.lam * tau)
        et = eps * tau
        return 1.0, tau, tau * tau, eps, et, et * tau, et * tau * tau


class _ProfileAt:
    """A RestToRestProfile started at start_s, with the interface of _ExpPoly."""

    __slots__ = ("profile", "start_s", "end_s", "settle_s", "final")

    def __init__(self, profile: RestToRestProfile, start_s: float) -> None:
        self.profile, self.start_s = profile, start_s
        self.end_s = self.settle_s = start_s + profile.duration_s
        self.final = profile.distance

    def sample(self, t_s: float) -> tuple[float, float, float, float]:
        return self.profile.sample(t_s - self.start_s)


# ------------------------------------------------------------------------- attitude chains
#
# An attitude chain is R = R_base @ B_1(t) @ ... @ B_n(t), B_i = exp([u_i]^ phi_i(t)) about an axis
# fixed in B_i's own frame, so B_i's body rate is u_i phi_i' with derivatives u_i phi_i'', u_i phi_i'''.
# The chain is evaluated left to right in plain floats (R as 9 row-major values, rates as 3-tuples):
# at 1 kHz that is cheaper than a dozen tiny numpy operations per factor.


class _AxisFactor:
    """One factor exp([u]^ phi(t)); u (3,) unit. axis is 0, 1, 2 for a basis axis, else -1."""

    __slots__ = ("u", "axis", "k", "k2", "fn")

    def __init__(self, u: np.ndarray, fn: _ExpPoly | _ProfileAt, axis: int = -1) -> None:
        self.u = tuple(np.asarray(u, dtype=float).tolist())
        self.axis = axis
        self.k = hat(self.u)
        self.k2 = hat_squared(self.u)
        self.fn = fn


def _compose(r, o0, o1, o2, f: _AxisFactor, phi: float, d1: float, d2: float, d3: float):
    """Append B = exp([u]^ phi) to a chain with attitude r and rates o0, o1, o2 (omega_a, ', '').

    With x = B^T omega_a, y = B^T omega_a', z = B^T omega_a'', omega_b = u phi' and
    d/dt B^T = -[omega_b]^ B^T:
        omega   = x + u phi'
        omega'  = y - phi' u x x + u phi''
        omega'' = z - phi'' u x x + phi'^2 u x (u x x) - 2 phi' u x y + u phi'''
    Returns (R @ B, omega, omega', omega'').
    """
    if f.axis >= 0:
        return _compose_basis(r, o0, o1, o2, f.axis, phi, d1, d2, d3)
    ux, uy, uz = f.u
    s = math.sin(phi)
    c = math.cos(phi)
    v = 1.0 - c
    vx, vy, vz = v * ux, v * uy, v * uz
    sx, sy, sz = s * ux, s * uy, s * uz
    # B = cos I + (1 - cos) u u^T + sin [u]^
    b00, b11, b22 = c + vx * ux, c + vy * uy, c + vz * uz
    b01, b10 = vx * uy - sz, vx * uy + sz
    b02, b20 = vx * uz + sy, vx * uz - sy
    b12, b21 = vy * uz - sx, vy * uz + sx
    a0, a1, a2 = o0
    x0, x1, x2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    a0, a1, a2 = o1
    y0, y1, y2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    a0, a1, a2 = o2
    z0, z1, z2 = b00 * a0 + b10 * a1 + b20 * a2, b01 * a0 + b11 * a1 + b21 * a2, b02 * a0 + b12 * a1 + b22 * a2
    cx0, cx1, cx2 = uy * x2 - uz * x1, uz * x0 - ux * x2, ux * x1 - uy * x0          # u x x
    cy0, cy1, cy2 = uy * y2 - uz * y1, uz * y0 - ux * y2, ux * y1 - uy * y0          # u x y
    cc0, cc1, cc2 = uy * cx2 - uz * cx1, uz * cx0 - ux * cx2, ux * cx1 - uy * cx0    # u x (u x x)
    e1, e2 = 2.0 * d1, d1 * d1
    n0 = (x0 + ux * d1, x1 + uy * d1, x2 + uz * d1)
    n1 = (y0 - d1 * cx0 + ux * d2, y1 - d1 * cx1 + uy * d2, y2 - d1 * cx2 + uz * d2)
    n2 = (z0 - d2 * cx0 + e2 * cc0 - e1 * cy0 + ux * d3, z1 - d2 * cx1 + e2 * cc1 - e1 * cy1 + uy * d3,
          z2 - d2 * cx2 + e2 * cc2 - e1 * cy2 + uz * d3)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    rn = (r00 * b00 + r01 * b10 + r02 * b20, r00 * b01 + r01 * b11 + r02 * b21, r00 * b02 + r01 * b12 + r02 * b22,
          r10 * b00 + r11 * b10 + r12 * b20, r10 * b01 + r11 * b11 + r12 * b21, r10 * b02 + r11 * b12 + r12 * b22,
          r20 * b00 + r21 * b10 + r22 * b20, r20 * b01 + r21 * b11 + r22 * b21, r20 * b02 + r21 * b12 + r22 * b22)
    return rn, n0, n1, n2


def _compose_basis(r, o0, o1, o2, i: int, phi: float, d1: float, d2: float, d3: float):
    """_compose for u = e_i: with (i, j, k) cyclic, B^T x = (x_i, c x_j + s x_k, c x_k - s x_j),
    e_i x x = (0, -x_k, x_j) and e_i x (e_i x x) = (0, -x_j, -x_k) in (i, j, k) order."""
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sin(phi)
    c = math.cos(phi)
    x = [0.0, 0.0, 0.0]
    x[i], x[j], x[k] = o0[i], c * o0[j] + s * o0[k], c * o0[k] - s * o0[j]
    y = [0.0, 0.0, 0.0]
    y[i], y[j], y[k] = o1[i], c * o1[j] + s * o1[k], c * o1[k] - s * o1[j]
    z = [0.0, 0.0, 0.0]
    z[i], z[j], z[k] = o2[i], c * o2[j] + s * o2[k], c * o2[k] - s * o2[j]
    xj, xk, yj, yk = x[j], x[k], y[j], y[k]
    e2 = d1 * d1
    z[i] += d3
    z[j] += d2 * xk - e2 * xj + 2.0 * d1 * yk
    z[k] += -d2 * xj - e2 * xk - 2.0 * d1 * yj
    y[i] += d2
    y[j] += d1 * xk
    y[k] -= d1 * xj
    x[i] += d1
    rn = list(r)
    for row in (0, 3, 6):
        a, b = r[row + j], r[row + k]
        rn[row + j], rn[row + k] = c * a + s * b, c * b - s * a
    return rn, x, y, z


_IDENTITY9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_EULER_MIDDLE_MAX_RAD = 1.0   # beyond this |pitch| of F's X-Y-Z angles the rate map gets ill-conditioned


def _euler_xyz(r: np.ndarray) -> tuple[float, float, float]:
    """(a, b, c) with r = R_X(a) R_Y(b) R_Z(c)."""
    b = math.asin(max(-1.0, min(1.0, r[0, 2])))
    return math.atan2(-r[1, 2], r[2, 2]), b, math.atan2(-r[0, 1], r[0, 0])


def _euler_chain(angles, d1, d2, d3):
    """F = R_X(a) R_Y(b) R_Z(c) with angle derivatives d1, d2, d3 (each (3,)): (R, omega, ', '')."""
    r, o0, o1, o2 = _IDENTITY9, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for i in range(3):
        r, o0, o1, o2 = _compose_basis(r, o0, o1, o2, i, angles[i], d1[i], d2[i], d3[i])
    return r, o0, o1, o2


def _euler_derivatives(angles: Sequence[float], w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angle derivatives (d1, d2, d3) of F = R_X R_Y R_Z at `angles` giving F's body rate and its two
    derivatives = the columns of w (3, 3).

    At fixed angles omega_F = E d1 (E's columns: the rate of a unit d1 on each axis), and the
    highest derivative enters omega_F' and omega_F'' through the same E: solve order by order.
    """
    zero = np.zeros(3)
    e = np.column_stack([_euler_chain(angles, _E_AXES[m], zero, zero)[1] for m in range(3)])
    d1 = np.linalg.solve(e, w[:, 0])
    d2 = np.linalg.solve(e, w[:, 1] - np.array(_euler_chain(angles, d1, zero, zero)[2]))
    d3 = np.linalg.solve(e, w[:, 2] - np.array(_euler_chain(angles, d1, d2, zero)[3]))
    return d1, d2, d3


def _relative_rates(w: np.ndarray, wa: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rates of R_b (columns omega_b, ', '') given those of R_a @ R_b (w) and of R_a (wa), R_b = b now.

    Inverts _compose: with x, y, z = b^T (omega_a, omega_a', omega_a''),
        omega_b   = omega - x
        omega_b'  = omega' - y + omega_b x x
        omega_b'' = omega'' - z + 2 omega_b x y + omega_b' x x - omega_b x (omega_b x x).
    """
    x, y, z = (b.T @ wa).T
    ob = w[:, 0] - x
    ob1 = w[:, 1] - y + np.cross(ob, x)
    ob2 = w[:, 2] - z + 2.0 * np.cross(ob, y) + np.cross(ob1, x) - np.cross(ob, np.cross(ob, x))
    return np.column_stack((ob, ob1, ob2))


# ------------------------------------------------------------------------ live reference


class Retargetable:
    """The firmware's live reference: retargetable at any time, with streamed pass-through.

    Position = base + an optional exponential transient (a stream, or a braking) + a sum of active
    rest-to-rest displacement segments. A retarget adds the segment (new target - old target)
    starting now; each segment starts at rest, so the sum stays C^3. Finished segments and
    decayed transients fold into the base.

    Attitude = R_base @ B_1(t) @ ... @ B_n(t), each B_i = exp([u_i]^ phi_i(t)) about a fixed axis.
    A retarget appends the geodesic from I to R_old_target^T R_new_target, started now; the body
    rates compose exactly (_compose). Finished leading factors fold into R_base.

    Limits (`limits`) hold for each planned segment; overlapping segments (a retarget while a move
    is under way) add up and may exceed them while they overlap. Streams are not limited.

    Time: call with non-decreasing t_s (the firmware clock). sample(t) folds what has finished by
    t, so a later call with an earlier t is exact only back to that fold. Call stream_* once per
    received setpoint, with the time it was received, not once per tick.
    """

    def __init__(self, initial: ReferenceSample, limits: MotionLimits, t_s: float = 0.0, *,
                 stream_bandwidth_radps: float = _DEFAULT_STREAM_BANDWIDTH_RADPS) -> None:
        """Start from `initial` at t_s. If it is not at rest, the reference brakes from it (hold_*)."""
        if not stream_bandwidth_radps > 0.0:
            raise ValueError("stream_bandwidth_radps must be > 0")
        self.limits = limits
        self.stream_bandwidth_radps = float(stream_bandwidth_radps)
        # position channel
        self._p_base = np.array(initial.p_W_m, dtype=float).reshape(3)
        self._p_piece: _VecExpPoly | None = None
        # (start, profile, displacement (3,) [m; W], its direction (3,) unit)
        self._p_segments: list[tuple[float, RestToRestProfile, np.ndarray, np.ndarray]] = []
        self._p_target = self._p_base.copy()
        self._p_streaming = False
        # attitude channel
        self._r_base = _orthonormalize(initial.R_WD)
        self._factors: list[_AxisFactor] = []
        self._r_target = self._r_base.copy()
        self._r_streaming = False
        self._revision = 0
        self._rebuild_position()
        self._rebuild_orientation()
        p_rates = (initial.v_W_mps, initial.a_W_mps2, initial.j_W_mps3)
        if any(np.any(x) for x in p_rates):
            self._brake_position(t_s, self._p_base.copy(), *(np.array(x, dtype=float) for x in p_rates))
        w = np.column_stack((initial.omega_D_radps, initial.omega_dot_D_radps2,
                             initial.omega_ddot_D_radps3)).astype(float)
        if np.any(w):
            self._brake_orientation(t_s, self._r_base, w)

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
        """The earliest time at which sampling folds a finished piece (inf: none pending).

        Before it the structure, and so a packed copy of it (controller.trajectory_fast), is fixed.
        """
        return min(self._fold_p_s, self._fold_r_s)

    @property
    def revision(self) -> int:
        """Increases with every change of the structure (a command, or a fold)."""
        return self._revision

    def fold(self, t_s: float) -> None:
        """Fold what has finished by t_s into the bases, as sample(t_s) does first."""
        self._fold(t_s)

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

    def retarget_orientation(self, t_s: float, R_WD: np.ndarray) -> None:
        """Turn to R_WD (3, 3) from time t_s on along a geodesic, rest to rest under the limits.

        While an attitude stream is active it ends first (hold_orientation), as for position.
        """
        self._fold(t_s)
        if self._r_streaming:
            self.hold_orientation(t_s)
        factor = self._orientation_factor(t_s, R_WD)
        if factor is not None:
            self._add_orientation_factor(factor, R_WD)

    def retarget_pose(self, t_s: float, p_W_m: np.ndarray, R_WD: np.ndarray) -> None:
        """retarget_position and retarget_orientation with a common duration (the slower one's)."""
        self._fold(t_s)
        if self._p_streaming:
            self.hold_position(t_s)
        if self._r_streaming:
            self.hold_orientation(t_s)
        p = np.array(p_W_m, dtype=float).reshape(3)
        segment = self._position_segment(t_s, p)
        factor = self._orientation_factor(t_s, R_WD)
        duration = max(segment[1].duration_s if segment else 0.0, factor.fn.profile.duration_s if factor else 0.0)
        if segment is not None:
            self._add_position_segment((t_s, segment[1].stretched(duration), *segment[2:]), p)
        if factor is not None:
            factor.fn = _ProfileAt(factor.fn.profile.stretched(duration), t_s)
            self._add_orientation_factor(factor, R_WD)

    def hold_position(self, t_s: float) -> np.ndarray:
        """Stop smoothly from the current motion and hold where the reference stops; returns that.

        Ends a stream and drops the moves under way. The braking is the (d/dt + lam)^3 decay of the
        velocity (_brake_limit) with lam = min(stream bandwidth, a_max / (0.27 |v|)): within a_max
        when braking from a steady velocity.
        """
        self._fold(t_s)
        p, v, a, j = (x.copy() for x in self._position_state(t_s))
        self._p_streaming = False
        self._p_segments = []
        self._p_piece = None
        self._p_base = p
        self._p_target = p.copy()
        if np.any(v) or np.any(a) or np.any(j):
            self._brake_position(t_s, p, v, a, j)
        else:
            self._rebuild_position()
        return self._p_target.copy()

    def hold_orientation(self, t_s: float) -> np.ndarray:
        """Stop turning smoothly and hold the attitude where the reference stops; returns that.

        As hold_position, with lam = min(stream bandwidth, wdot_max / (0.27 |omega|)).
        """
        self._fold(t_s)
        r, w0, w1, w2 = self._orientation_state(t_s)
        self._r_streaming = False
        self._brake_orientation(t_s, np.array(r), np.column_stack((w0, w1, w2)))
        return self._r_target.copy()

    def stream_position(self, t_s: float, p_W_m: np.ndarray, v_W_mps: np.ndarray | None = None,
                        a_W_mps2: np.ndarray | None = None) -> None:
        """Pass a streamed setpoint through: at t_s the desired position is p (3,) [m; W], moving at
        v [m/s; W] with acceleration a [m/s^2; W] (None or NaN entries: 0; NaN position entries:
        keep the reference's own value on that axis, i.e. follow v there).

        The target is extrapolated, p + v tau + a tau^2/2 (tau = t - t_s), and tracked by a
        critically damped order-4 filter, (d/dt + lam)^4 error = 0, started from the reference's
        current p, v, a, j: the reference stays C^3 at every new sample, and follows a consistent
        stream (each sample on the previous one's extrapolation) exactly once the start-up error
        has decayed (about 3.5/lam). lam = stream_bandwidth_radps. Not limited: use
        retarget_position for a limited move. Ends planned moves.
        """
        self._fold(t_s)
        x = [s.copy() for s in self._position_state(t_s)]
        p = np.array(p_W_m, dtype=float).reshape(3)
        p = np.where(np.isnan(p), x[0], p)
        v = np.zeros(3) if v_W_mps is None else np.nan_to_num(np.array(v_W_mps, dtype=float).reshape(3), nan=0.0)
        a = np.zeros(3) if a_W_mps2 is None else np.nan_to_num(np.array(a_W_mps2, dtype=float).reshape(3), nan=0.0)
        self._p_streaming = True
        self._p_segments = []
        self._p_base = np.zeros(3)
        self._p_piece = _VecExpPoly(t_s, self.stream_bandwidth_radps, x, (p, v, 0.5 * a))
        self._p_target = p.copy()
        self._rebuild_position()

    def stream_orientation(self, t_s: float, R_WD: np.ndarray | None = None,
                           omega_D_radps: np.ndarray | None = None) -> None:
        """Pass a streamed attitude through: at t_s the desired attitude is R_WD (3, 3) (None: the
        reference's own), turning at the body rate omega_D (3,) [rad/s; D] (None/NaN entries: 0).

        The target R_s(t) = R_WD exp([omega_D]^ tau) is tracked as R_d = R_s(t) @ F(t), with
        F = R_X(z1) R_Y(z2) R_Z(z3) starting at R_s^T R_d (so R_d is continuous) with the angle
        derivatives that keep omega, omega', omega'' continuous, each angle then decaying to 0
        under the same order-4 filter as stream_position (lam = stream_bandwidth_radps). If the
        attitude error is too large for those angles (|z2| > 1 rad), a geodesic factor decaying to
        I takes it and F starts at I. Not limited: use retarget_orientation for a limited turn.
        Ends planned turns.
        """
        self._fold(t_s)
        r, w0, w1, w2 = (np.array(x) for x in self._orientation_state(t_s))
        w = np.column_stack((w0, w1, w2))
        target = r if R_WD is None else _orthonormalize(R_WD)
        omega = np.zeros(3) if omega_D_radps is None else np.nan_to_num(
            np.array(omega_D_radps, dtype=float).reshape(3), nan=0.0)
        lam = self.stream_bandwidth_radps
        factors: list[_AxisFactor] = []
        rate = float(np.linalg.norm(omega))
        if rate > 0.0:
            factors.append(_AxisFactor(omega / rate, _ExpPoly(t_s, lam, (0.0, rate, 0.0, 0.0), (0.0, rate, 0.0))))
        error = target.T @ r
        angles = _euler_xyz(error)
        if abs(angles[1]) > _EULER_MIDDLE_MAX_RAD:
            rotvec = so3_log(error)
            theta = float(np.linalg.norm(rotvec))
            factors.append(_AxisFactor(rotvec / theta, _ExpPoly(t_s, lam, (theta, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))))
            angles = (0.0, 0.0, 0.0)
        self._r_base, self._factors = target.copy(), factors
        self._rebuild_orientation()
        _, wa0, wa1, wa2 = self._orientation_state(t_s)
        f_now = np.array(_euler_chain(angles, np.zeros(3), np.zeros(3), np.zeros(3))[0]).reshape(3, 3)
        rates = _relative_rates(w, np.column_stack((wa0, wa1, wa2)), f_now)
        for i, d in enumerate(zip(*_euler_derivatives(angles, rates))):
            if angles[i] != 0.0 or any(d):
                self._factors.append(_AxisFactor(_E_AXES[i], _ExpPoly(t_s, lam, (angles[i], *d), (0.0, 0.0, 0.0)),
                                                 axis=i))
        self._r_streaming = True
        self._r_target = target.copy()
        self._rebuild_orientation()

    # ------------------------------------------------------------------ sampling

    def sample(self, t_s: float) -> ReferenceSample:
        """The reference at t_s [s] (folds what has finished by then)."""
        self._fold(t_s)
        if self._rest is not None:
            return self._rest
        p, v, a, j = self._position_state(t_s)
        r, w0, w1, w2 = self._orientation_state(t_s)
        return _make_sample(p, v, a, j, r, w0, w1, w2)

    def _position_state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a, j), each (3,) in W."""
        if self._p_m is None:
            return self._p_rest
        basis: list[float] = [1.0]
        if self._p_piece is not None:
            basis.extend(self._p_piece.basis(t_s))
        for start, profile, _, _ in self._p_segments:
            basis.extend(profile.sample(t_s - start))
        out = np.array(basis) @ self._p_m
        return out[0:3], out[3:6], out[6:9], out[9:12]

    def _orientation_state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R_WD (3, 3), omega_D, omega_dot_D, omega_ddot_D (3,) [rad/s^k; D])."""
        factors = self._factors
        if not factors:
            return self._r_rest
        f = factors[0]
        phi, d1, d2, d3 = f.fn.sample(t_s)
        s, v = math.sin(phi), 1.0 - math.cos(phi)
        if len(factors) == 1:
            # R_base exp([u]^ phi) = R_base + sin(phi) R_base K + (1 - cos(phi)) R_base K^2: linear.
            out = np.array((1.0, s, v, d1, d2, d3)) @ self._r_m
        else:
            r = [b + s * k + v * k2 for b, k, k2 in zip(self._r_base_t, self._r_k_t, self._r_k2_t)]
            ux, uy, uz = f.u
            o0, o1, o2 = (ux * d1, uy * d1, uz * d1), (ux * d2, uy * d2, uz * d2), (ux * d3, uy * d3, uz * d3)
            for f in factors[1:]:
                r, o0, o1, o2 = _compose(r, o0, o1, o2, f, *f.fn.sample(t_s))
            out = np.array((*r, *o0, *o1, *o2))
        return out[0:9].reshape(3, 3), out[9:12], out[12:15], out[15:18]

    # ------------------------------------------------------------------ internals

    def _position_segment(self, t_s: float,
                          p: np.ndarray) -> tuple[float, RestToRestProfile, np.ndarray, np.ndarray] | None:
        disp = p - self._p_target
        distance = math.hypot(*disp.tolist())       # not np.linalg.norm: see _orthonormalize
        if distance < _NOOP_TOL:
            return None
        return t_s, RestToRestProfile(distance, self.limits.v_max_mps, self.limits.a_max_mps2), disp, disp / distance

    def _add_position_segment(self, segment: tuple[float, RestToRestProfile, np.ndarray, np.ndarray],
                              p: np.ndarray) -> None:
        self._p_segments.append(segment)
        self._p_target = p.copy()
        self._rebuild_position()

    def _orientation_factor(self, t_s: float, R_WD: np.ndarray) -> _AxisFactor | None:
        rotvec = so3_log(self._r_target.T @ np.asarray(R_WD, dtype=float))
        angle = math.hypot(*rotvec.tolist())
        if angle < _NOOP_TOL:
            return None
        profile = RestToRestProfile(angle, self.limits.w_max_radps, self.limits.wdot_max_radps2)
        return _AxisFactor(rotvec / angle, _ProfileAt(profile, t_s))

    def _add_orientation_factor(self, factor: _AxisFactor, R_WD: np.ndarray) -> None:
        self._factors.append(factor)
        self._r_target = _orthonormalize(R_WD)
        self._rebuild_orientation()

    def _brake_position(self, t_s: float, p: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray) -> None:
        speed = float(np.linalg.norm(v))
        lam = self.stream_bandwidth_radps
        if speed > 0.0:
            lam = min(lam, self.limits.a_max_mps2 / (_BRAKE_ACC_PEAK * speed))
        stop = _brake_limit(p, v, a, j, lam)
        self._p_base = np.zeros(3)
        self._p_piece = _VecExpPoly(t_s, lam, (p, v, a, j), (stop, np.zeros(3), np.zeros(3)))
        self._p_target = stop.copy()
        self._rebuild_position()

    def _brake_orientation(self, t_s: float, r: np.ndarray, w: np.ndarray) -> None:
        """Replace the attitude chain by r @ R_X(z1) R_Y(z2) R_Z(z3), the angles braking from 0."""
        self._r_base = r
        self._factors = []
        self._r_target = r.copy()
        if np.any(w):
            rate = float(np.linalg.norm(w[:, 0]))
            lam = self.stream_bandwidth_radps
            if rate > 0.0:
                lam = min(lam, self.limits.wdot_max_radps2 / (_BRAKE_ACC_PEAK * rate))
            hold = r
            for i, d in enumerate(zip(*_euler_derivatives((0.0, 0.0, 0.0), w))):
                if any(d):
                    stop = _brake_limit(0.0, *d, lam)
                    self._factors.append(_AxisFactor(_E_AXES[i], _ExpPoly(t_s, lam, (0.0, *d), (stop, 0.0, 0.0)),
                                                     axis=i))
                    hold = hold @ so3_exp(_E_AXES[i] * stop)
            self._r_target = _orthonormalize(hold)
        self._rebuild_orientation()

    def _fold(self, t_s: float) -> None:
        """Fold finished segments and decayed transients into the bases (exact at their end)."""
        changed = False
        piece = self._p_piece
        if piece is not None and piece.end_s <= t_s:
            self._p_base = self._p_base + piece.final
            self._p_piece = None
            changed = True
        if self._p_segments and any(start + prof.duration_s <= t_s for start, prof, _, _ in self._p_segments):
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
                self._r_base = _orthonormalize(self._r_base @ so3_exp(np.array(f.u) * f.fn.final))
            if not self._factors and not self._r_streaming:
                self._r_base = self._r_target.copy()
            self._rebuild_orientation()

    def _rebuild_position(self) -> None:
        """Precompute the evaluation matrix: [p, v, a, j] = [1, piece basis, segment s..s'''] @ M.

        Rebuilt on every retarget and fold: a stream of moving setpoints keeps a dozen segments
        under way, so M is filled in one piece, not row by row."""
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
        self._p_rest = (_read_only(self._p_base), _ZERO3, _ZERO3, _ZERO3)
        ends = [start + prof.duration_s for start, prof, _, _ in segments]
        if piece is not None:
            ends.append(piece.end_s)
        self._fold_p_s = min(ends, default=math.inf)
        self._update_rest()

    def _rebuild_orientation(self) -> None:
        """Precompute R_base K, R_base K^2 of the first factor (and its linear map when alone)."""
        self._r_rest = (_read_only(self._r_base), _ZERO3, _ZERO3, _ZERO3)
        self._fold_r_s = self._factors[0].fn.end_s if self._factors else math.inf
        if self._factors:
            f = self._factors[0]
            rk, rk2 = self._r_base @ f.k, self._r_base @ f.k2
            self._r_base_t = tuple(self._r_base.ravel().tolist())
            self._r_k_t, self._r_k2_t = tuple(rk.ravel().tolist()), tuple(rk2.ravel().tolist())
            m = np.zeros((6, 18))
            m[0, 0:9], m[1, 0:9], m[2, 0:9] = self._r_base.ravel(), rk.ravel(), rk2.ravel()
            m[3, 9:12], m[4, 12:15], m[5, 15:18] = f.u, f.u, f.u
            self._r_m = m
        self._update_rest()

    def _update_rest(self) -> None:
        self._revision += 1
        if self._p_m is None and not self._factors:
            self._rest = _rest_sample(self._p_base, self._r_base)
        else:
            self._rest = None
