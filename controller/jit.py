"""numba for every compiled kernel: the one set of options, and numba's start without scipy.

The kernels (controller/law_fast.py and trajectory_fast.py, firmware_sim/plant_fast.py and
tick_fast.py, gcs_bridge/telemetry_fast.py, the zenoh gather) are compiled with JIT: cached in
__pycache__, IEEE arithmetic as in the numpy specification (no fastmath), numpy's error model
(1/0 gives inf, as numpy does, instead of raising), and the GIL released. Kernels the loop
calls from Python carry explicit signatures (C-contiguous float64 arrays): they are compiled,
or loaded from the cache, at import, so the first tick pays for no compilation, and a wrongly
typed array raises TypeError instead of compiling a new specialisation inside the loop.

numba's import checks scipy's version if scipy is there, and numba initialises its registries
on the first kernel it loads, where one of them (numba.np.arraymath) imports scipy.linalg only
to learn whether np.convolve and np.correlate may call BLAS: 0.1-0.15 s of a start-up whose
target is 1 s (`tiltquad bench`). No kernel here calls either, so this module imports numba
and initialises the registries with scipy hidden. scipy stays importable as before, and a
kernel compiled later that calls BLAS or LAPACK (np.dot, np.linalg) imports scipy then:
numba.np.linalg asks for it again at compile time.
"""

from __future__ import annotations

import sys
from importlib.abc import MetaPathFinder

JIT = dict(cache=True, fastmath=False, error_model="numpy", nogil=True)


class _HideScipy(MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "scipy" or name.startswith("scipy."):
            raise ImportError(f"{name}: hidden while numba starts (controller/jit.py)")
        return None


def _start_numba() -> None:
    if "scipy" in sys.modules or "numba.np.arraymath" in sys.modules:
        return              # imported already: nothing left to save
    hide = _HideScipy()
    sys.meta_path.insert(0, hide)
    try:
        from numba.core.registry import cpu_target
        cpu_target.target_context.refresh()
    finally:
        sys.meta_path.remove(hide)


_start_numba()

from numba import njit  # noqa: E402  (after the registries: see above)

__all__ = ["JIT", "njit"]
