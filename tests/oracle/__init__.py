"""Independent numpy references ("oracles") for the compiled math, and what the tests share.

Each oracle module restates one piece of the paper plainly with numpy, independently of the
compiled code in controller/ and firmware_sim/: it shares only the MODEL and GAINS records as
inputs (everything else is passed as plain arrays). The tests check the compiled functions
against them.

`SETTINGS` is the hypothesis configuration every property test here uses: derandomized (the
same examples on every run and machine), no example database, no deadline (the compiled code
runs as plain Python under NUMBA_DISABLE_JIT=1).
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, settings

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=60,
                    suppress_health_check=[HealthCheck.too_slow])


def normwise_error(actual, expected, floor: float = 1.0) -> float:
    """max|actual - expected| / max(floor, max|expected|): a relative error for large values and an
    absolute one for values below `floor`."""
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    return float(np.max(np.abs(actual - expected)) / max(floor, float(np.max(np.abs(expected)))))


def assert_close(actual, expected, tol: float = 1e-12, floor: float = 1.0, what: str = "") -> None:
    """normwise_error(actual, expected, floor) <= tol."""
    error = normwise_error(actual, expected, floor)
    assert error <= tol, f"{what}: normwise error {error:.3g} > {tol:g}\nactual   {actual}\nexpected {expected}"
