"""The building blocks the reference is planned from (controller.reference assembles them).

- `RestToRestProfile`: a scalar C^3 rest-to-rest motion under speed and acceleration limits, and
  `changed_speed`, which plans moves of such profiles again for a new speed;
- `ExpPoly` / `VecExpPoly`: the free response of a critically damped filter of order 4, which
  streams and braking use;
- `AxisFactor` and the Euler-angle helpers: the factors of an attitude chain.

Each is planned here in Python and evaluated by controller.reference_eval (their `values` are
the program's words). Units are the caller's (m or rad, per second).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from controller.reference_eval import FN_SIZE, KIND_PROFILE, KIND_TRANSIENT, compose_basis, function_sample
from controller.rotations import hat

# max of S'(x) = 30 x^2 (1 - x)^2 (at x = 1/2): the peak acceleration of a ramp v_peak*S(t/T_a)
# is this times v_peak / T_a.
S_ACC_PEAK = 1.875
#: max of |S''(x)| = |60 x - 180 x^2 + 120 x^3| (at x = (3 - sqrt 3) / 6): a ramp's peak jerk is this
#: times v_peak / T_a^2.
JERK_PEAK = 10.0 / math.sqrt(3.0)
#: changed_speed: a new speed this close (relative) to the present one is the same.
SAME_SPEED_REL = 1e-9
#: A move whose slowing down begins within this of now is slowing down [s]: the clock's resolution,
#: so that a change made on this very tick (the same command on two links) counts as made.
SAME_TIME_S = 1e-6
# An exponential transient is folded away (replaced by its limit) once it and its first three
# derivatives are all below this (m, m/s, ... or rad, rad/s, ...): far below any physical effect.
DECAY_TOL = 1e-12
# is_settled(): within this (m, rad, and per second up to the third derivative) of rest.
SETTLE_TOL = 1e-6
E_AXES = tuple(np.eye(3)[i].copy() for i in range(3))
# Beyond this |pitch| of an X-Y-Z angle factorisation the rate map is ill-conditioned.
EULER_MIDDLE_MAX_RAD = 1.0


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


class RestToRestProfile:
    """Scalar motion s(t) from 0 to `distance` >= 0, at rest (s', s'', s''' = 0) at both ends, C^3.

    The speed ramps up as v_peak*S(t/T_a), S(x) = 10x^3 - 15x^4 + 6x^5, cruises at v_peak and ramps
    down symmetrically. max|s''| = 1.875 v_peak/T_a, so T_a = 1.875 v_peak/a_max; a distance too
    short to reach v_max gets v_peak = sqrt(distance*a_max/1.875) and no cruise. Then |s'| <= v_max
    and |s''| <= a_max.
    """

    __slots__ = ("distance", "v_max", "a_max", "v_peak", "t_accel_s", "t_cruise_s", "duration_s", "values")

    def __init__(self, distance: float, v_max: float, a_max: float) -> None:
        if not (math.isfinite(distance) and distance >= 0.0):
            raise ValueError(f"distance must be finite and >= 0, got {distance!r}")
        if not (v_max > 0.0 and a_max > 0.0):
            raise ValueError(f"limits must be > 0, got v_max={v_max!r}, a_max={a_max!r}")
        v_peak = v_max
        if distance < S_ACC_PEAK * v_max * v_max / a_max:
            v_peak = math.sqrt(distance * a_max / S_ACC_PEAK)
        t_accel = S_ACC_PEAK * v_peak / a_max
        t_cruise = max(0.0, distance / v_peak - t_accel) if v_peak > 0.0 else 0.0
        self._set(distance, v_max, a_max, v_peak, t_accel, t_cruise)

    def _set(self, distance, v_max, a_max, v_peak, t_accel, t_cruise) -> None:
        self.distance, self.v_max, self.a_max = distance, v_max, a_max
        self.v_peak, self.t_accel_s, self.t_cruise_s = v_peak, t_accel, t_cruise
        self.duration_s = 2.0 * t_accel + t_cruise
        k_acc = v_peak / t_accel if t_accel > 0.0 else 0.0
        k_jerk = k_acc / t_accel if t_accel > 0.0 else 0.0
        # reference_eval's profile words: distance, v_peak, T_a, duration, s at the cruise's start, k's.
        self.values = [distance, v_peak, t_accel, self.duration_s, 0.5 * v_peak * t_accel, k_acc, k_jerk]

    @classmethod
    def with_ramps(cls, distance: float, v_peak: float, t_accel_s: float) -> RestToRestProfile:
        """The profile over `distance` that ramps up to v_peak in t_accel_s (and down in as long),
        cruising between; its limits are v_peak and S_ACC_PEAK v_peak / t_accel_s. Needs
        distance >= v_peak t_accel_s, the two ramps' length."""
        if not (v_peak > 0.0 and t_accel_s > 0.0 and math.isfinite(distance)
                and distance >= v_peak * t_accel_s * (1.0 - 1e-12)):
            raise ValueError(f"no ramps of {t_accel_s!r} s to {v_peak!r} m/s fit in {distance!r} m")
        new = object.__new__(cls)
        new._set(distance, v_peak, S_ACC_PEAK * v_peak / t_accel_s, v_peak, t_accel_s,
                 max(0.0, distance / v_peak - t_accel_s))
        return new

    def stretched(self, duration_s: float) -> RestToRestProfile:
        """The same shape slowed down to last duration_s >= self.duration_s (limits still hold)."""
        if duration_s < self.duration_s * (1.0 - 1e-12) - 1e-12:
            raise ValueError(f"cannot stretch a {self.duration_s:g} s profile to a shorter {duration_s:g} s")
        new = object.__new__(RestToRestProfile)
        if self.duration_s <= 0.0:
            new._set(self.distance, self.v_max, self.a_max, 0.0, 0.0, max(duration_s, 0.0))
        else:
            k = max(duration_s, self.duration_s) / self.duration_s
            new._set(self.distance, self.v_max, self.a_max, self.v_peak / k, self.t_accel_s * k, self.t_cruise_s * k)
        return new

    def sample(self, t_s: float) -> tuple[float, float, float, float]:
        """(s, s', s'', s''') at t_s after the start; at rest before 0 and after the end."""
        return function_sample(np.array([0.0, *self.values]), 0, KIND_PROFILE, t_s)


#: A move along one line: (its start [s], its profile).
Move = tuple[float, RestToRestProfile]


def changed_speed(t_s: float, moves: list[Move], v1: float, a_max: float) -> tuple[float, list[Move]] | None:
    """The moves along one line (the sum of whose profiles is the motion) planned again so that
    from t_s on their sum goes smoothly to speed v1 > 0 within a_max, as PX4's flight tasks change
    speed, and still comes to rest where it did. Returns (how far the base moves along the line [m],
    the new moves), the moves themselves if they go at v1 already, or None: the change needs
    the moves all cruising at t_s, or one move still speeding up to a lower speed than v1, and
    room left to reach v1 and stop.

    Cruising at v0 (the sum of the peaks): the moves become two that add up to them until t_s: one
    at v0 that slows to rest over T = S_ACC_PEAK max(v0, v1) / a_max from t_s, and one from rest at
    t_s that speeds up to v1 over the same T. Their sum goes from v0 to v1 as v0 + (v1 - v0)
    S((t - t_s) / T), continuous up to the jerk at t_s; the final slowing down takes T too.

    Speeding up to v0 < v1: the move keeps its ramp to v0 and a second one, from rest when that
    ramp ends, ramps the rest of the way to v1 within a_max and within the first ramp's jerk (a
    small step up is not a jolt); at the end the second slows to rest before the first begins to.
    Both then cruise, so a later change is the case above.

    A speed within SAME_SPEED_REL of the one the moves are headed for (the peaks of those not yet
    slowing down) is that speed: a replanning that computes it again along the line, or the same
    command again (a ground station's retry) in the middle of a change, changes nothing.
    """
    headed_for = sum(profile.v_peak for start, profile in moves
                     if t_s < start + profile.t_accel_s + profile.t_cruise_s - SAME_TIME_S)
    if math.isclose(v1, headed_for, rel_tol=SAME_SPEED_REL):
        return 0.0, moves
    if any(t_s < start + profile.t_accel_s for start, profile in moves):
        if len(moves) != 1:
            return None
        (start, profile), = moves
        v0, t0_s = profile.v_peak, profile.t_accel_s
        if v1 < v0:
            return None
        jerk_max = JERK_PEAK * v0 / t0_s ** 2                      # the first ramp's peak jerk
        ramp_s = max(S_ACC_PEAK * (v1 - v0) / a_max, math.sqrt(JERK_PEAK * (v1 - v0) / jerk_max))
        cruise_s = (profile.distance - v0 * t0_s - (v0 + v1) * ramp_s) / v1       # the second move's
        if cruise_s < 0.0:
            return None
        return 0.0, [(start, RestToRestProfile.with_ramps(v0 * (t0_s + 2.0 * ramp_s + cruise_s), v0, t0_s)),
                     (start + t0_s, RestToRestProfile.with_ramps((v1 - v0) * (ramp_s + cruise_s), v1 - v0, ramp_s))]
    if not all(t_s <= start + profile.t_accel_s + profile.t_cruise_s and profile.v_peak > 0.0
               for start, profile in moves):
        return None
    v0 = sum(profile.v_peak for _, profile in moves)
    ramp_s = S_ACC_PEAK * max(v0, v1) / a_max
    done_m = sum(profile.sample(t_s - start)[0] for start, profile in moves)
    slowing_m = 0.5 * v0 * ramp_s             # what the cruise at v0 covers while slowing to rest
    new_m = sum(profile.distance for _, profile in moves) - done_m - slowing_m
    if new_m < v1 * ramp_s:
        return None
    # The slowing part as a profile that began its ramp up T before t_s, ending it (at v0) then.
    return done_m - slowing_m, [(t_s - ramp_s, RestToRestProfile.with_ramps(2.0 * slowing_m, v0, ramp_s)),
                                (t_s, RestToRestProfile.with_ramps(new_m, v1, ramp_s))]


class ProfileAt:
    """A RestToRestProfile started at start_s, with the interface of ExpPoly."""

    __slots__ = ("profile", "start_s", "end_s", "settle_s", "final")

    def __init__(self, profile: RestToRestProfile, start_s: float) -> None:
        self.profile, self.start_s = profile, start_s
        self.end_s = self.settle_s = start_s + profile.duration_s
        self.final = profile.distance

    def words(self) -> tuple[float, list[float]]:
        """(kind, the FN_SIZE words) of reference_eval.function_sample."""
        values = [self.start_s, *self.profile.values]
        return KIND_PROFILE, values + [0.0] * (FN_SIZE - len(values))


# --------------------------------------------------------------- exponential transients
#
# Streams and braking use the free response of a critically damped linear filter of order 4,
# (d/dt + lam)^4 e = 0, whose solution is e(tau) = exp(-lam tau) f(tau) with f a cubic. The
# reference is x(tau) = P(tau) - e(tau), P the quadratic being tracked. With f's coefficients
# chosen from x's value and first three derivatives at tau = 0, x is continuous up to its third
# derivative there (its fourth jumps, which a jerk-level law does not see). The solution is exact
# for any tau: nothing is integrated, so the result does not depend on the tick rate.


def exp_poly_coeffs(lam: float, e0, e1, e2, e3) -> list[list]:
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


def decay_time(lam: float, dc: list[list], tol: float) -> float:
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


#: Peak of |d/ds e^-s (1 + s + s^2/2)| = e^-s s^2/2 (at s = 2): the largest deceleration of a
#: (s + lam)^3 velocity decay from v0 is this times lam * v0 (used to pick the braking rate).
BRAKE_ACC_PEAK = 2.0 * math.exp(-2.0)


def brake_rate(speed: float, acc_max: float, bandwidth: float) -> float:
    """The braking's lam: the bandwidth, or slower so that braking from `speed` stays within acc_max."""
    return min(bandwidth, acc_max / (BRAKE_ACC_PEAK * speed)) if speed > 0.0 else bandwidth


#: The stream filter's largest acceleration, (d/dt + lam)^4 e = 0 started from a velocity error
#: e' = dv alone, is this times lam dv; from a position error e = dp alone, this times lam^2 dp
#: (the free responses' peaks, found numerically).
STREAM_ACC_PEAK_V = 0.629
STREAM_ACC_PEAK_P = 0.131
#: ... and its largest velocity from the position error alone, this times lam dp.
STREAM_VEL_PEAK_P = 0.224


def stream_rate(speed_error: float, position_error: float, acc_max: float, bandwidth: float,
                speed_max: float = math.inf) -> float:
    """The stream filter's lam: the bandwidth, or slower so that the response to a velocity error
    of speed_error [m/s] and a position error of position_error [m] keeps within about acc_max
    [m/s^2]: each alone within it; together, or restarted by every sample of a stream still far
    from the reference, a few per cent above (10.1 m/s^2 for a 12 m/s step at 9.8, measured); and
    the speed the position error alone makes within speed_max. The same for an attitude's angle
    and rate errors [rad, rad/s] and bounds."""
    lam = bandwidth
    if STREAM_VEL_PEAK_P * position_error * lam > speed_max:
        lam = speed_max / (STREAM_VEL_PEAK_P * position_error)
    # Compared as products: an error too small to slow the filter is never divided by.
    if STREAM_ACC_PEAK_V * speed_error * lam > acc_max:
        lam = acc_max / (STREAM_ACC_PEAK_V * speed_error)
    if STREAM_ACC_PEAK_P * position_error * lam * lam > acc_max:
        lam = math.sqrt(acc_max / (STREAM_ACC_PEAK_P * position_error))
    return lam


def brake_limit(x0, x1, x2, x3, lam: float):
    """Where the filter comes to rest when the tracked target is frozen at that point.

    With P = x0 + (x3 + 3 lam x2 + 3 lam^2 x1)/lam^3 the cubic coefficient of f vanishes and the
    velocity decays as a (d/dt + lam)^3 free response: x moves on and stops without coming back
    (monotonically when it starts from a steady velocity).
    """
    return x0 + (x3 + 3.0 * lam * x2 + 3.0 * lam * lam * x1) / lam ** 3


class ExpPoly:
    """Scalar x(t) = P(tau) - exp(-lam tau) f(tau), tau = t - t0; P = p0 + p1 tau + p2 tau^2.

    Starts from x's value and derivatives x = (x0, x1, x2, x3) at t0 and tracks P = (p0, p1, p2).
    """

    __slots__ = ("t0", "lam", "p0", "p1", "p2", "dc", "end_s", "settle_s", "final")

    def __init__(self, t0: float, lam: float, x: Sequence[float], p: Sequence[float]) -> None:
        self.t0, self.lam = t0, lam
        self.p0, self.p1, self.p2 = (float(v) for v in p)
        self.dc = [[float(c) for c in row] for row in
                   exp_poly_coeffs(lam, self.p0 - x[0], self.p1 - x[1], 2.0 * self.p2 - x[2], -x[3])]
        moving = self.p1 != 0.0 or self.p2 != 0.0
        self.end_s = math.inf if moving else t0 + decay_time(lam, self.dc, DECAY_TOL)
        self.settle_s = math.inf if moving else t0 + decay_time(lam, self.dc, SETTLE_TOL)
        self.final = self.p0     # the limit when the target is constant

    def words(self) -> tuple[float, list[float]]:
        """(kind, the FN_SIZE words) of reference_eval.function_sample."""
        return KIND_TRANSIENT, [self.t0, self.lam, self.p0, self.p1, self.p2, self.end_s, self.final,
                                *(c for row in self.dc for c in row)]

    def sample(self, t_s: float) -> tuple[float, float, float, float]:
        """(x, x', x'', x''') at t_s."""
        kind, words = self.words()
        return function_sample(np.array(words), 0, kind, t_s)


class VecExpPoly:
    """The (3,) vector version of ExpPoly, as rows of the position evaluation matrix:

    [x, x', x'', x'''] (12,) = [1, tau, tau^2, eps, eps tau, eps tau^2, eps tau^3] @ rows (7, 12).
    """

    __slots__ = ("t0", "lam", "rows", "end_s", "settle_s", "final")

    def __init__(self, t0: float, lam: float, x: Sequence[np.ndarray], p: Sequence[np.ndarray]) -> None:
        p0, p1, p2 = (np.asarray(v, dtype=float) for v in p)
        dc = exp_poly_coeffs(lam, p0 - x[0], p1 - x[1], 2.0 * p2 - x[2], -np.asarray(x[3], dtype=float))
        z = np.zeros(3)
        rows = [np.concatenate((p0, p1, 2.0 * p2, z)), np.concatenate((p1, 2.0 * p2, z, z)),
                np.concatenate((p2, z, z, z))]
        rows += [-np.concatenate([dc[n][k] for n in range(4)]) for k in range(4)]
        self.t0, self.lam, self.rows = t0, lam, np.array(rows)
        moving = bool(np.any(p1) or np.any(p2))
        self.end_s = math.inf if moving else t0 + decay_time(lam, dc, DECAY_TOL)
        self.settle_s = math.inf if moving else t0 + decay_time(lam, dc, SETTLE_TOL)
        self.final = p0.copy()


# ------------------------------------------------------------------------- attitude chains


class AxisFactor:
    """One factor exp([u]^ phi(t)) of an attitude chain; u (3,) unit. axis is 0, 1, 2 for a basis
    axis (reference_eval.compose_basis), else -1."""

    __slots__ = ("u", "axis", "k", "k2", "fn")

    def __init__(self, u: np.ndarray, fn: ExpPoly | ProfileAt, axis: int = -1) -> None:
        self.u = tuple(np.asarray(u, dtype=float).tolist())
        self.axis = axis
        self.k = hat(np.array(self.u))
        self.k2 = self.k @ self.k
        self.fn = fn


def euler_xyz(r: np.ndarray) -> tuple[float, float, float]:
    """(a, b, c) with r = R_X(a) R_Y(b) R_Z(c)."""
    b = math.asin(max(-1.0, min(1.0, r[0, 2])))
    return math.atan2(-r[1, 2], r[2, 2]), b, math.atan2(-r[0, 1], r[0, 0])


def euler_chain(angles, d1, d2, d3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """F = R_X(a) R_Y(b) R_Z(c) with angle derivatives d1, d2, d3 (each (3,)): (R (9,), omega,
    omega', omega'') of F, composed by reference_eval."""
    r = np.eye(3).ravel()
    o0, o1, o2 = np.zeros(3), np.zeros(3), np.zeros(3)
    for i in range(3):
        compose_basis(r, o0, o1, o2, i, float(angles[i]), float(d1[i]), float(d2[i]), float(d3[i]))
    return r, o0, o1, o2


def euler_derivatives(angles: Sequence[float], w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angle derivatives (d1, d2, d3) of F = R_X R_Y R_Z at `angles` giving F's body rate and its two
    derivatives = the columns of w (3, 3).

    At fixed angles omega_F = E d1 (E's columns: the rate of a unit d1 on each axis), and the
    highest derivative enters omega_F' and omega_F'' through the same E: solve order by order.
    """
    zero = np.zeros(3)
    e = np.column_stack([euler_chain(angles, E_AXES[m], zero, zero)[1] for m in range(3)])
    d1 = np.linalg.solve(e, w[:, 0])
    d2 = np.linalg.solve(e, w[:, 1] - euler_chain(angles, d1, zero, zero)[2])
    d3 = np.linalg.solve(e, w[:, 2] - euler_chain(angles, d1, d2, zero)[3])
    return d1, d2, d3


def relative_rates(w: np.ndarray, wa: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rates of R_b (columns omega_b, ', '') given those of R_a @ R_b (w) and of R_a (wa), R_b = b now.

    Inverts reference_eval.compose: with x, y, z = b^T (omega_a, omega_a', omega_a''),
        omega_b   = omega - x
        omega_b'  = omega' - y + omega_b x x
        omega_b'' = omega'' - z + 2 omega_b x y + omega_b' x x - omega_b x (omega_b x x).
    """
    x, y, z = (b.T @ wa).T
    ob = w[:, 0] - x
    ob1 = w[:, 1] - y + np.cross(ob, x)
    ob2 = w[:, 2] - z + 2.0 * np.cross(ob, y) + np.cross(ob1, x) - np.cross(ob, np.cross(ob, x))
    return np.column_stack((ob, ob1, ob2))


# orthonormalize takes one Newton step below this deviation of X^T X from I (the step's error,
# its square, is then below round-off), the SVD above.
_NEWTON_POLAR_TOL = 1e-8


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition): removes accumulated round-off."""
    m = np.asarray(r, dtype=float).reshape(3, 3)
    gram = m.T @ m
    if np.max(np.abs(gram - np.eye(3))) < _NEWTON_POLAR_TOL:
        out = m @ (3.0 * np.eye(3) - gram) * 0.5      # one Newton step towards the polar factor
    else:
        u, _, vt = np.linalg.svd(m)
        out = u @ vt
    if np.linalg.det(out) < 0.0:
        raise ValueError("not a rotation matrix (det < 0)")
    return out


def rates_of(ref: np.void) -> np.ndarray:
    """(3, 3): the columns omega_D, omega_dot_D, omega_ddot_D of a REFERENCE record."""
    return np.column_stack((ref["omega_D_radps"], ref["omega_dot_D_radps2"], ref["omega_ddot_D_radps3"]))
