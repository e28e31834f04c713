"""The bounded allocation (controller.allocation, through controller.law.compute): whenever the
demand of eq (13) is reachable inside the actuators' limits, A u + b = r to 1e-9 with every limit
kept, and u is the minimum-norm such input in scaled inputs; where it is not, every limit is still
kept, the status says so and the board counts it. Reachability is decided independently, by
scipy's linear-programming feasibility test."""

import numpy as np
from hypothesis import assume, given
from hypothesis import strategies as st
from oracle import SETTINGS, assert_close
from oracle import law as oracle
from oracle.strategies import flight_w, rotations, tilts, vectors
from scipy.optimize import linprog

from controller import allocation, law
from controller.model import decoupling_matrix, drift
from controller.nullspace import null_space_step
from controller.reference_eval import REFERENCE
from controller.vehicle_model import make_model
from test_law import DT_S, ESTIMATE_FIELDS, GAINS, estimate_record, record

MODEL = make_model()


@st.composite
def bounded_cases(draw):
    """A law input near the actuators' limits: rotors from w_min to w_max, tilts near the ends of
    their travel, a tilt-rate limit, some actuators locked, and a demand from small to far out of
    reach."""
    w = draw(flight_w(120.0, 650.0))
    alpha = draw(tilts(2.0))
    travel = draw(vectors(2, 0.0, 0.3))
    tilt_min, tilt_max = alpha - travel[0], alpha + travel[1]
    rate_max = draw(st.floats(1.0, 50.0))
    locks = np.zeros(8, dtype=np.uint8)
    locks[draw(st.lists(st.integers(0, 7), max_size=2, unique=True))] = 1
    rotor_locked, tilt_locked = locks[:4], locks[4:]
    scale = draw(st.sampled_from((0.01, 0.1, 1.0, 10.0)))
    est = {name: draw(vectors(3, -1.0, 1.0)) * scale for name in ESTIMATE_FIELDS if name != "R_WB"}
    est["R_WB"] = draw(rotations())
    ref = {name: draw(vectors(3, -1.0, 1.0)) * scale for name in REFERENCE.names if name != "R_WD"}
    ref["R_WD"] = draw(rotations())
    return w, alpha, tilt_min, tilt_max, rate_max, rotor_locked, tilt_locked, est, ref


def reachable(A, rhs, lo, hi, margin: float) -> bool:
    """Whether some u with lo + margin (hi - lo) <= u <= hi - margin (hi - lo) meets A u = rhs
    (rows and columns scaled to order 1 for the LP)."""
    col = np.maximum(np.abs(lo), np.abs(hi)) + 1e-300
    row = np.abs(A * col).max(axis=1) + 1e-300
    shrink = margin * (hi - lo)
    result = linprog(np.zeros(8), A_eq=(A * col) / row[:, None], b_eq=rhs / row,
                     bounds=list(zip((lo + shrink) / col, (hi - shrink) / col)), method="highs")
    return result.status == 0


@SETTINGS
@given(bounded_cases())
def test_reachable_demands_are_met_exactly_and_every_limit_holds(case):
    w, alpha, tilt_min, tilt_max, rate_max, rotor_locked, tilt_locked, est, ref = case
    ctl = np.zeros(1, law.CONTROL)[0]
    law.start(ctl, w, alpha)
    ctl["rotor_locked"], ctl["tilt_locked"] = rotor_locked, tilt_locked
    limits = law.make_limits(tilt_min, tilt_max, rate_max)
    status = law.compute(MODEL, GAINS, limits, estimate_record(est), record(REFERENCE, ref), ctl, law.make_work(),
                         True, False, DT_S)
    u = np.concatenate([ctl["w_dot"], ctl["tilt_rate_radps"]])
    lo, hi = oracle.input_box(MODEL, w, alpha, tilt_min, tilt_max, rate_max, rotor_locked, tilt_locked, DT_S)
    span = np.maximum(hi - lo, 1.0)
    assert np.all(u >= lo - 1e-9 * span) and np.all(u <= hi + 1e-9 * span), (lo, u, hi)

    A = decoupling_matrix(MODEL, est["R_WB"], alpha, w)
    b = drift(MODEL, est["R_WB"], alpha, w, est["omega_B_radps"])
    r = np.concatenate([ctl["jerk_ref_W_mps3"], ctl["omega_ddot_ref_radps3"]])
    unmet = np.concatenate([ctl["unmet_jerk_W_mps3"], ctl["unmet_omega_ddot_B_radps3"]])
    z = null_space_step(w, MODEL, GAINS)
    z[4:] = 0.0
    size = np.linalg.norm(r) + np.linalg.norm(b) + np.abs(A * u).max() + np.abs(A * z).max()
    np.testing.assert_allclose(A @ u + b + unmet, r, rtol=0.0, atol=1e-9 * size)
    if reachable(A, r - b, lo, hi, margin=1e-6):
        assert status in (allocation.EXACT, allocation.BOUNDED)
        assert np.linalg.norm(A @ u + b - r) <= 1e-9 * size
        assert_minimum_norm(u, w, lo, hi, rotor_locked, A)
    elif not reachable(A, r - b, lo - 1e-6 * span, hi + 1e-6 * span, margin=0.0):
        assert status == allocation.UNREACHABLE
    at_limit = ctl["at_limit"].astype(bool)
    movable = lo < hi
    assert np.all(~at_limit | movable)
    if status == allocation.EXACT:
        assert not at_limit.any()


def assert_minimum_norm(u, w, lo, hi, rotor_locked, A):
    """KKT of min |v|^2, A S v = rhs, box, v = S^-1 (u - z): the free inputs are A_s^T lambda for
    one lambda, and the inputs at a limit are where A_s^T lambda lies beyond it."""
    scale = oracle.input_scale(MODEL)
    z = null_space_step(w, MODEL, GAINS)
    z[4:] = 0.0
    z[:4][rotor_locked.astype(bool)] = 0.0
    v, v_lo, v_hi = (u - z) / scale, (lo - z) / scale, (hi - z) / scale
    A_s = A * scale
    tol = 1e-7 * max(1.0, np.abs(v).max())
    free = (v > v_lo + tol) & (v < v_hi - tol)
    if not free.any():
        return
    if np.linalg.matrix_rank(A_s[:, free]) < 6:
        return                          # lambda is not unique: the conditions hold for some
    lam, *_ = np.linalg.lstsq(A_s[:, free].T, v[free], rcond=None)
    y = A_s.T @ lam
    assert np.linalg.norm(A_s[:, free].T @ lam - v[free]) <= 1e-6 * max(1.0, np.linalg.norm(v))
    at_lo, at_hi = (~free) & (v <= v_lo + tol) & (v_lo < v_hi), (~free) & (v >= v_hi - tol) & (v_lo < v_hi)
    assert np.all(y[at_lo] <= v_lo[at_lo] + 1e-6 * max(1.0, np.abs(y).max()))
    assert np.all(y[at_hi] >= v_hi[at_hi] - 1e-6 * max(1.0, np.abs(y).max()))


def test_the_unbounded_solution_is_kept_when_it_lies_inside_the_limits():
    """Far from every limit the allocation is eq (13)'s minimum-norm solution itself (EXACT)."""
    w = oracle.SPIN_DIRECTION * 350.0 ** 2
    est = {name: np.zeros(3) for name in ESTIMATE_FIELDS}
    est["R_WB"] = np.eye(3)
    ref = {name: np.zeros(3) for name in REFERENCE.names}
    ref["p_W_m"], ref["R_WD"] = np.array([0.1, 0.0, 0.0]), np.eye(3)
    ctl = np.zeros(1, law.CONTROL)[0]
    law.start(ctl, w, np.zeros(4))
    assert law.compute(MODEL, GAINS, law.make_limits(-np.pi, np.pi, 8.0), estimate_record(est),
                       record(REFERENCE, ref), ctl, law.make_work(), True, False, DT_S) == allocation.EXACT
    expected = oracle.compute(MODEL, GAINS, w, np.zeros(4), est, ref, measured=True)
    assert_close(ctl["w_dot"], expected["w_dot"], what="w_dot")
    assert_close(ctl["tilt_rate_radps"], expected["tilt_rate_radps"], what="tilt rates")


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.lists(st.integers(0, 7), max_size=2, unique=True))
def test_solve_meets_a_demand_inside_the_box_with_the_minimum_norm(seed, locked):
    """A demand made from an input inside the box is met (EXACT or BOUNDED) by the smallest input
    in the box that meets it (the KKT conditions of (P)). (Strictly inside: a demand reachable
    only at a vertex of the box is degenerate, and met by (Q) to its regularization.)"""
    rng = np.random.default_rng(seed)
    m, inside = rng.normal(size=(6, 8)), rng.normal(size=8)
    below, above = rng.uniform(1e-3, 1.0, 8), rng.uniform(1e-3, 1.0, 8)
    lo, hi = inside - below, inside + above
    lo[locked] = hi[locked] = inside[locked]
    d = m @ inside
    v, at_limit, unmet = np.empty(8), np.empty(8, np.uint8), np.empty(6)
    status = allocation.solve(m, d, lo, hi, np.ones(6), v, at_limit, unmet, allocation.make_work())
    assert status in (allocation.EXACT, allocation.BOUNDED)
    assert np.all(v >= lo) and np.all(v <= hi)
    np.testing.assert_allclose(m @ v, d, rtol=0.0, atol=1e-10 * (1.0 + np.abs(d).max()))
    np.testing.assert_allclose(unmet, d - m @ v, rtol=0.0, atol=1e-12 * (1.0 + np.abs(d).max()))
    free = (v > lo) & (v < hi)
    movable = lo < hi
    np.testing.assert_array_equal(at_limit.astype(bool), movable & ~free)
    if np.linalg.matrix_rank(m[:, free]) == 6:         # then lambda is unique
        lam, *_ = np.linalg.lstsq(m[:, free].T, v[free], rcond=None)
        np.testing.assert_allclose(m[:, free].T @ lam, v[free], rtol=0.0, atol=1e-9)
        y = m.T @ lam
        assert np.all(y[movable & (v <= lo)] <= lo[movable & (v <= lo)] + 1e-9)
        assert np.all(y[movable & (v >= hi)] >= hi[movable & (v >= hi)] - 1e-9)
    assert (status == allocation.EXACT) == (not at_limit.any())


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.floats(1.5, 100.0))
def test_solve_keeps_the_box_and_puts_attitude_first_when_the_demand_is_out_of_reach(seed, reach):
    """A demand beyond what the box gives (a corner of it scaled out): UNREACHABLE, inside the
    box, and optimal for (Q): no move of one input towards either of its limits lowers it."""
    rng = np.random.default_rng(seed)
    m, below, above = rng.normal(size=(6, 8)), rng.uniform(0.0, 1.0, 8), rng.uniform(0.0, 1.0, 8)
    lo, hi = -below - 1e-3, above + 1e-3
    direction = np.where(np.arange(8) % 2 == 0, hi, lo)
    d = m @ (direction * reach)
    assume(not reachable(m, d, lo, hi, margin=0.0))
    weight = np.array([0.1, 0.1, 0.1, 1.0, 1.0, 1.0])
    v, at_limit, unmet = np.empty(8), np.empty(8, np.uint8), np.empty(6)
    assert allocation.solve(m, d, lo, hi, weight, v, at_limit, unmet, allocation.make_work()) == allocation.UNREACHABLE
    assert np.all(v >= lo) and np.all(v <= hi)
    assert at_limit.any()
    objective = np.sum((weight * (m @ v - d)) ** 2)
    for k in range(8):
        for bound in (lo[k], hi[k]):
            trial = v.copy()
            trial[k] = 0.5 * (trial[k] + bound)
            assert np.sum((weight * (m @ trial - d)) ** 2) >= objective * (1.0 - 1e-9) - 1e-12
