"""Bounded control allocation: the inputs of eq (13) inside the actuators' limits.

Eq (13) asks for inputs u = [w_dot; tilt rates] with A u = r - b. The law writes them in scaled
inputs v (u = z + S v, controller.law) and the equation in the body frame, M v = d (M = N S,
6 x 8). The actuators bound v: a rotor stays in [w_min, w_max] (a bound on w_dot over the next
tick), a tilt in the servo's travel and under its rate limit, and a locked actuator (a stopped or
stuck rotor, a stuck servo) has lo = hi. This module solves

    min |v|^2  subject to  M v = d,  lo <= v <= hi                                (P)

and, where no v in the box meets M v = d (the demand is out of reach, or the free columns have
lost rank), the priority problem

    min |W (M v - d)|^2 + mu |v|^2  subject to  lo <= v <= hi                     (Q)

W weighs each row as the acceleration it stands for (jerk [m/s^3], angular jerk [rad/s^3]), the
position rows POSITION_WEIGHT times less than the attitude rows: attitude before position, as a
multicopter's allocation gives up thrust before torque.

(P) by its dual: v(lambda) = clip(M^T lambda, lo, hi) and M v(lambda) = d, a piecewise-linear
equation solved by semismooth Newton with a backtracking line search on the (concave) dual
function; each full step is the exact solution for its guess of which inputs are free. The first
step is the unbounded minimum-norm solution, the answer unchanged whenever it lies inside the
limits. (Q) by a primal active-set method on the box.

The solver's arrays are the fields of a WORK record the caller hands in (controller.law keeps
one in its own): a view of a record's field is free, where an allocated array costs an allocation
and every slice of it a reference count, some 12 ns each on the loop's path.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: What solve() returned (CONTROL["allocation"]).
EXACT = 0           # M v = d met, no input at a limit: the unbounded minimum-norm solution
BOUNDED = 1         # M v = d met with some inputs at their limits
UNREACHABLE = 2     # no input in the limits meets the demand: the priority solution (Q)

POSITION_WEIGHT = 0.1       # W of the jerk rows, relative to the angular-jerk rows
_REGULARIZATION = 1e-9      # mu of (Q), relative to the largest diagonal entry of M^T W^2 M
_RANK_TOLERANCE = 1e-12     # a Cholesky pivot below this fraction of the largest diagonal entry
_FEASIBLE_TOLERANCE = 1e-12     # |M v - d| below this fraction of |d| + |M| |v| meets (P)
_MET_TOLERANCE = 1e-10          # and this, a demand that (Q) meets
_PENALTY = 1e6             # rho of (P)'s multiplier method, relative to the largest diagonal entry of M^T M
_PENALTY_MAX = 1e10         # and where it stops growing (I + rho M^T M must stay well inside double)
_MULTIPLIER_STEPS = 40
_STALL = 0.5                # a multiplier step that does not halve the residual: out of reach
_ACTIVE_SET_STEPS = 40
_N_IN, _N_OUT = 8, 6

#: The solver's arrays, written before they are read on every call.
WORK = np.dtype([
    ("g", "f8", (_N_OUT, _N_OUT)),      # the normal matrix of M v = d over the movable inputs
    ("lam", "f8", (_N_OUT,)),           # its right-hand side, then its solution (the unbounded path)
    ("movable", "f8", (_N_IN,)),        # 1 where an input can move
    ("h", "f8", (_N_IN, _N_IN)),        # the box problem's Hessian ((P)'s penalised, or (Q)'s)
    ("multiplier", "f8", (_N_OUT,)),    # lambda of (P)'s method of multipliers
    ("c", "f8", (_N_IN,)),              # the box problem's linear term
    ("unit_weight", "f8", (_N_OUT,)),   # rows unweighted (P)
    ("bound", "i8", (_N_IN,)),          # the box problem's active set (see _box_qp)
    ("sub", "f8", (_N_IN, _N_IN)),      # _box_qp: the free inputs' system,
    ("x", "f8", (_N_IN,)),              # its solution
    ("index", "i8", (_N_IN,)),          # and which inputs they are
])


def make_work() -> np.void:
    """A WORK record for solve (one per caller: solve uses it as scratch)."""
    return np.zeros(1, WORK)[0]


@njit(cache=True)
def cholesky_solve(g: np.ndarray, x: np.ndarray, n: int) -> bool:
    """Solve g[:n, :n] y = x[:n] in place (y into x) for symmetric g (lower triangle filled),
    overwritten by its Cholesky factor; False if g is not positive definite to _RANK_TOLERANCE
    (of its largest diagonal entry: not of a pivot's own, since a row whose every entry is
    round-off, sin(pi) say, has a tiny diagonal of its own)."""
    scale = 0.0
    for j in range(n):
        scale = max(scale, g[j, j])
    for j in range(n):
        acc = g[j, j]
        for k in range(j):
            acc -= g[j, k] * g[j, k]
        if not acc > _RANK_TOLERANCE * scale:
            return False
        pivot = math.sqrt(acc)
        g[j, j] = pivot
        for i in range(j + 1, n):
            acc = g[i, j]
            for k in range(j):
                acc -= g[i, k] * g[j, k]
            g[i, j] = acc / pivot
    for i in range(n):
        acc = x[i]
        for k in range(i):
            acc -= g[i, k] * x[k]
        x[i] = acc / g[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= g[k, i] * x[k]
        x[i] = acc / g[i, i]
    return True


@njit(cache=True)
def _gram(m: np.ndarray, use: np.ndarray, g: np.ndarray) -> None:
    """g = sum over the columns k with use[k] (nonzero) of m_k m_k^T (lower triangle)."""
    for r in range(_N_OUT):
        for c in range(r + 1):
            acc = 0.0
            for k in range(_N_IN):
                if use[k]:
                    acc += m[r, k] * m[c, k]
            g[r, c] = acc


@njit(cache=True)
def _residual(m, d, v, res) -> float:
    """res = d - M v; returns |res|."""
    total = 0.0
    for r in range(_N_OUT):
        acc = d[r]
        for k in range(_N_IN):
            acc -= m[r, k] * v[k]
        res[r] = acc
        total += acc * acc
    return math.sqrt(total)


@njit(cache=True)
def _meets(m, d, v, res, tolerance: float) -> bool:
    """|d - M v| within tolerance of the sizes involved (res = d - M v)."""
    size = 0.0
    for r in range(_N_OUT):
        size += d[r] * d[r]
    spread = 0.0
    for r in range(_N_OUT):
        for k in range(_N_IN):
            spread = max(spread, abs(m[r, k] * v[k]))
    return _residual(m, d, v, res) <= tolerance * (math.sqrt(size) + spread)


@njit(cache=True)
def _box_qp(h, c, lo, hi, v, bound, work) -> None:
    """min 1/2 v^T h v - c^T v on the box lo <= v <= hi, h (8, 8) positive definite, by a primal
    active-set method from v, bound (a feasible start: bound[k] -1 at lo, 1 at hi, 0 free, 2
    locked, lo = hi)."""
    sub, x, index = work["sub"], work["x"], work["index"]
    for _ in range(_ACTIVE_SET_STEPS):
        n = 0
        for k in range(_N_IN):
            if bound[k] == 0:
                index[n] = k
                n += 1
        for a in range(n):
            i = index[a]
            acc = c[i]
            for k in range(_N_IN):
                if bound[k] != 0:
                    acc -= h[i, k] * v[k]
            x[a] = acc
            for b in range(a + 1):
                sub[a, b] = h[i, index[b]]
        cholesky_solve(sub, x, n)       # h is positive definite: this cannot fail
        t, blocking, side = 1.0, -1, 0
        for a in range(n):
            k = index[a]
            delta = x[a] - v[k]
            if x[a] < lo[k] and (lo[k] - v[k]) / delta < t:
                t, blocking, side = (lo[k] - v[k]) / delta, k, -1
            elif x[a] > hi[k] and (hi[k] - v[k]) / delta < t:
                t, blocking, side = (hi[k] - v[k]) / delta, k, 1
        for a in range(n):
            k = index[a]
            v[k] += t * (x[a] - v[k])
        if blocking >= 0:
            v[blocking] = lo[blocking] if side < 0 else hi[blocking]
            bound[blocking] = side
            continue
        # Optimal on this face; release the bound whose multiplier has the wrong sign the most.
        worst, release = 0.0, -1
        for k in range(_N_IN):
            if bound[k] == -1 or bound[k] == 1:
                grad = -c[k]
                for j in range(_N_IN):
                    grad += h[k, j] * v[j]
                pull = grad * bound[k]          # > 0: the objective falls moving off the bound
                if pull > worst:
                    worst, release = pull, k
        if release < 0:
            return
        bound[release] = 0


@njit(cache=True)
def _start(lo, hi, v, bound) -> None:
    """The point of the box nearest 0, as a start for _box_qp."""
    for k in range(_N_IN):
        bound[k] = 0
        if lo[k] >= hi[k]:
            v[k], bound[k] = lo[k], 2
        elif lo[k] > 0.0:
            v[k], bound[k] = lo[k], -1
        elif hi[k] < 0.0:
            v[k], bound[k] = hi[k], 1
        else:
            v[k] = 0.0


@njit(cache=True)
def _normal_matrix(m, row_weight, scale: float, h) -> None:
    """h = scale M^T W^2 M (8, 8, both triangles)."""
    for i in range(_N_IN):
        for j in range(i + 1):
            acc = 0.0
            for r in range(_N_OUT):
                acc += m[r, i] * row_weight[r] * row_weight[r] * m[r, j]
            h[i, j] = h[j, i] = scale * acc


@njit(cache=True)
def _unbounded(m, d, lo, hi, v, work) -> bool:
    """The minimum-norm solution of M v = d over the inputs that can move (the others at their
    value), if it exists and lies inside the box."""
    g, lam, movable = work["g"], work["lam"], work["movable"]
    for k in range(_N_IN):
        movable[k] = 1.0 if lo[k] < hi[k] else 0.0
    _gram(m, movable, g)
    for r in range(_N_OUT):
        acc = d[r]
        for k in range(_N_IN):
            if not movable[k]:
                acc -= m[r, k] * lo[k]
        lam[r] = acc
    if not cholesky_solve(g, lam, _N_OUT):
        return False
    for k in range(_N_IN):
        if movable[k]:
            y = 0.0
            for r in range(_N_OUT):
                y += m[r, k] * lam[r]
            if not lo[k] <= y <= hi[k]:
                return False
            v[k] = y
        else:
            v[k] = lo[k]
    return True


@njit(cache=True)
def _penalized(m, rho: float, h, work) -> None:
    """h = I + rho M^T M."""
    ones = work["unit_weight"]
    for r in range(_N_OUT):
        ones[r] = 1.0
    _normal_matrix(m, ones, rho, h)
    for i in range(_N_IN):
        h[i, i] += 1.0


@njit(cache=True)
def _minimum_norm(m, d, lo, hi, v, res, work) -> bool:
    """(P) by the method of multipliers: v = argmin over the box of |v|^2/2 + lambda^T (d - M v)
    + rho/2 |d - M v|^2, lambda += rho (d - M v), until M v = d. Where a step does not halve the
    residual, rho grows (an ill-conditioned M converges slowly); False where it stops falling at
    the largest rho (out of reach)."""
    if _unbounded(m, d, lo, hi, v, work):
        _residual(m, d, v, res)
        return True
    largest = 0.0
    for k in range(_N_IN):
        acc = 0.0
        for r in range(_N_OUT):
            acc += m[r, k] * m[r, k]
        largest = max(largest, acc)
    if not largest > 0.0:
        return False
    rho, rho_max = _PENALTY / largest, _PENALTY_MAX / largest
    h, lam, c, bound = work["h"], work["multiplier"], work["c"], work["bound"]
    _penalized(m, rho, h, work)
    for r in range(_N_OUT):
        lam[r] = 0.0
    _start(lo, hi, v, bound)
    previous = math.inf
    for _ in range(_MULTIPLIER_STEPS):
        for k in range(_N_IN):
            acc = 0.0
            for r in range(_N_OUT):
                acc += m[r, k] * (lam[r] + rho * d[r])
            c[k] = acc
        _box_qp(h, c, lo, hi, v, bound, work)
        if _meets(m, d, v, res, _FEASIBLE_TOLERANCE):
            return True
        size = _residual(m, d, v, res)
        for r in range(_N_OUT):
            lam[r] += rho * res[r]
        if size > _STALL * previous:
            if rho >= rho_max:
                return False
            rho = min(100.0 * rho, rho_max)
            _penalized(m, rho, h, work)
        previous = size
    return False


@njit(cache=True)
def _priority(m, d, lo, hi, row_weight, v, work) -> None:
    """(Q): min 1/2 v^T H v - c^T v on the box, H = M^T W^2 M + mu I, c = M^T W^2 d."""
    h, c, bound = work["h"], work["c"], work["bound"]
    _normal_matrix(m, row_weight, 1.0, h)
    mu = 0.0
    for i in range(_N_IN):
        mu = max(mu, h[i, i])
    mu = max(mu * _REGULARIZATION, 1e-300)
    for i in range(_N_IN):
        h[i, i] += mu
        c[i] = 0.0
        for r in range(_N_OUT):
            c[i] += m[r, i] * row_weight[r] * row_weight[r] * d[r]
    _start(lo, hi, v, bound)
    _box_qp(h, c, lo, hi, v, bound, work)


@njit(cache=True)
def solve(m: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, row_weight: np.ndarray,
          v: np.ndarray, at_limit: np.ndarray, unmet: np.ndarray, work) -> int:
    """The bounded allocation (module docstring) of the demand d (6,) through the columns m
    (6, 8) within lo <= v <= hi (8,); row_weight (6,) is W of (Q); work a WORK record. Writes v
    (8,), at_limit (8,) (1 where an input that could move sits at a limit) and unmet = d - M v
    (6,); returns EXACT, BOUNDED or UNREACHABLE."""
    met = _minimum_norm(m, d, lo, hi, v, unmet, work)
    if not met:
        _priority(m, d, lo, hi, row_weight, v, work)
        # A demand reachable only at a degenerate vertex of the box can defeat (P)'s steps; (Q)
        # then meets it to its regularization.
        met = _meets(m, d, v, unmet, _MET_TOLERANCE)
    _residual(m, d, v, unmet)
    limited = False
    for k in range(_N_IN):
        at_limit[k] = lo[k] < hi[k] and (v[k] <= lo[k] or v[k] >= hi[k])
        limited = limited or at_limit[k] != 0
    if not met:
        return UNREACHABLE
    return BOUNDED if limited else EXACT
