"""numba for every compiled kernel: the one set of options, and numba's start (no registries, no scipy).

The kernels (controller/law_fast.py and trajectory_fast.py, firmware_sim/plant_fast.py and
tick_fast.py, gcs_bridge/telemetry_fast.py, the zenoh gather) are compiled with JIT: cached in
__pycache__, IEEE arithmetic as in the numpy specification (no fastmath), numpy's error model
(1/0 gives inf, as numpy does, instead of raising), and the GIL released. Each object that
calls a kernel from the loop calls it once when it is made (Vehicle, FastTelemetry, the zenoh
publisher), so the kernel is compiled, or loaded from the cache, before the first tick. A
kernel called on its caller's arrays (FastLaw's) is compiled for C-contiguous float64 when
needed (`compile_for`), and then refuses other types with TypeError instead of compiling a
new specialisation. No kernel is compiled at import: a start loads only the kernels it calls
(the loop's tick kernel carries the law and the plant it calls inside it).

numba's cache initialises numba's registries (the typing and lowering of everything numba can
compile: numba.np.arraymath, linalg, random and the rest) before it loads a cached kernel,
which needs none of them, only numba's runtime: 0.14-0.38 s of a start-up whose target is
1 s (`tiltquad bench`; 0.73-1.16 s against 0.88-1.30 s, six pairs of five starts side by side).
So this module has numba load the kernels of KERNEL_SOURCES from its cache with the runtime
alone; a kernel that must be compiled still gets the registries (numba's compiler refreshes
them itself), and every other function numba caches loads as numba loads it. numba's import
checks scipy's version if scipy is there (one of the registries imports scipy.linalg too): this
module imports numba with scipy hidden. scipy stays importable as before, and a kernel compiled
later that calls BLAS or LAPACK (np.dot, np.linalg) imports scipy then.

numba compiles its own runtime (NRT: reference counting, the atomics) on every start, through
LLVM's whole code generator: 30-50 ms, and 20 MB resident, the parts of llvmlite that only the
code generator touches. This module keeps the runtime's object code beside the cached kernels
(runtime_cache_path: numba_runtime.<numba, llvmlite, target>.nbo, with a digest checked before
LLVM reads it) and loads it as numba loads a cached kernel, in 15-25 ms.

numba keys a cached kernel to its own file's contents only: a kernel that calls kernels of
another file (the tick kernel calls the law's, the plant's, the reference's) would go on
loading their old code after that file changed (numba does not follow callees across files).
So when the kernel files' contents (or the options here) change, this module removes the
cached kernels of them all (KERNEL_SOURCES) wherever numba keeps them (NUMBA_CACHE_DIR if set,
else the __pycache__ beside each file, else the user-wide cache of a read-only install), and
numba compiles every kernel once again.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import pickle
import sys
import tempfile
from importlib.abc import MetaPathFinder
from pathlib import Path
from typing import Callable, Sequence

JIT = dict(cache=True, fastmath=False, error_model="numpy", nogil=True)

log = logging.getLogger(__name__)

_ROOT = Path(__file__).resolve().parents[1]
#: Every file with kernels: a kernel's cache goes stale when a file it calls into changes.
KERNEL_SOURCES = tuple(_ROOT / f for f in (
    "controller/law_fast.py", "controller/trajectory_fast.py", "firmware_sim/plant_fast.py",
    "firmware_sim/tick_fast.py", "gcs_bridge/telemetry_fast.py", "gcs_bridge/zenoh_publisher.py"))


def kernel_cache_dir(source: Path) -> Path | None:
    """The directory numba caches the kernels of `source` (a .py file) in, as numba's own cache
    locators choose it for a function of that file; None where numba could cache none."""
    namespace: dict = {}
    exec(compile("def stand_in():\n    pass\n", str(source), "exec"), namespace)
    try:
        return Path(njit(cache=True)(namespace["stand_in"]).stats.cache_path)
    except RuntimeError:        # no writable place: numba says so itself when a kernel is made
        return None


def invalidate_on_change(sources: Sequence[Path],
                         cache_dir: Callable[[Path], Path | None] = kernel_cache_dir) -> bool:
    """If the sources' contents differ from those recorded beside the first one's cached
    kernels (a digest, kernel_sources.sha256), record them and remove the cached kernels of
    every source (<stem>.*.nbi and .nbc in its cache_dir); returns whether it did. Where the
    digest cannot be read or written, nothing changes."""
    stamp_dir = cache_dir(sources[0])
    if stamp_dir is None:
        return False
    stamp = stamp_dir / "kernel_sources.sha256"
    try:
        digest = hashlib.sha256(b"".join(path.read_bytes() for path in sources)).hexdigest()
        if stamp.exists() and stamp.read_text() == digest:
            return False
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        return False
    for path in sources:
        directory = cache_dir(path)
        for cached in directory.glob(f"{path.stem}.*.nb[ic]") if directory is not None else ():
            try:
                cached.unlink()
            except OSError:     # gone already: another process got there first
                pass
    return True


def runtime_cache_path(codegen) -> Path | None:
    """Where numba's runtime module compiled by `codegen` (a numba codegen) is kept: beside the
    cached kernels, named for the numba and llvmlite versions and the machine code it is for
    (codegen.magic_tuple(): triple, CPU, features). None where numba could cache no kernel."""
    import llvmlite
    import numba
    directory = kernel_cache_dir(KERNEL_SOURCES[0])
    if directory is None:
        return None
    key = hashlib.sha256(repr((numba.__version__, llvmlite.__version__, codegen.magic_tuple())).encode())
    return directory / f"numba_runtime.{key.hexdigest()[:16]}.nbo"


def _load_runtime(path: Path | None, codegen):
    """The runtime's library from its object code at path; None if it is not there or not
    whole (its digest is checked before LLVM reads any of it)."""
    if path is None:
        return None
    try:
        digest, state = pickle.loads(path.read_bytes())
        if hashlib.sha256(state).hexdigest() != digest:
            return None
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError):
        return None
    try:
        return codegen.unserialize_library(pickle.loads(state))
    except Exception as exc:        # what LLVM says of object code it cannot load: compile instead
        log.warning("numba's runtime at %s does not load (%s); compiling it", path, exc)
        return None


def _save_runtime(path: Path | None, library) -> None:
    if path is None:
        return
    state = pickle.dumps(library.serialize_using_object_code(), protocol=pickle.HIGHEST_PROTOCOL)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=path.name, delete=False) as f:
            f.write(pickle.dumps((hashlib.sha256(state).hexdigest(), state), protocol=pickle.HIGHEST_PROTOCOL))
        os.replace(f.name, path)
    except OSError as exc:      # a read-only cache: the next start compiles the runtime again
        log.debug("numba's runtime not cached at %s: %s", path, exc)


class _HideScipy(MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "scipy" or name.startswith("scipy."):
            raise ImportError(f"{name}: hidden while numba starts (controller/jit.py)")
        return None


def _start_numba() -> None:
    hide = None if "scipy" in sys.modules or "numba" in sys.modules else _HideScipy()
    if hide is not None:
        sys.meta_path.insert(0, hide)
    try:
        from numba.core import caching
        from numba.core.runtime import nrtdynmod, rtsys
    finally:
        if hide is not None:
            sys.meta_path.remove(hide)
    _cache_the_runtime(nrtdynmod)
    numba_load = caching.Cache.load_overload
    if getattr(numba_load, "loads_kernels_without_registries", False):
        return
    if not all(hasattr(caching.Cache, name) for name in ("_load_overload", "_guard_against_spurious_io_errors")):
        return              # a numba whose cache is built otherwise: it loads as numba loads
    kernel_files = {str(path) for path in KERNEL_SOURCES}

    def load_overload(cache, sig, target_context):
        # numba's load_overload, but for the kernels here: rtsys.initialize is all of numba's
        # refresh (the registries) that rebuilding a cached kernel needs.
        code = getattr(getattr(cache, "_py_func", None), "__code__", None)
        if code is None or os.path.realpath(code.co_filename) not in kernel_files:
            return numba_load(cache, sig, target_context)
        rtsys.initialize(target_context)
        with cache._guard_against_spurious_io_errors():
            return cache._load_overload(sig, target_context)

    load_overload.loads_kernels_without_registries = True
    caching.Cache.load_overload = load_overload


def _cache_the_runtime(nrtdynmod) -> None:
    numba_compile = nrtdynmod.compile_nrt_functions
    if getattr(numba_compile, "loads_from_the_cache", False) or not hasattr(nrtdynmod, "create_nrt_module"):
        return              # patched already, or a numba that builds its runtime otherwise

    def compile_nrt_functions(ctx):
        # numba's compile_nrt_functions, with the object code kept as numba keeps a kernel's.
        codegen = ctx.codegen()
        path = runtime_cache_path(codegen)
        library = _load_runtime(path, codegen)
        if library is not None:
            return library
        ir_module, library = nrtdynmod.create_nrt_module(ctx)
        library.enable_object_caching()
        library.add_ir_module(ir_module)
        library.finalize()
        _save_runtime(path, library)
        return library

    compile_nrt_functions.loads_from_the_cache = True
    nrtdynmod.compile_nrt_functions = compile_nrt_functions


_start_numba()

from numba import njit  # noqa: E402  (after _start_numba: numba imported with scipy hidden)

# With this file: numba's cache does not key on the options (JIT) either.
invalidate_on_change((*KERNEL_SOURCES, Path(__file__).resolve()))


@functools.cache         # once per kernel: numba refuses to compile at all once disabled
def compile_for(kernel, signature: str) -> None:
    """Compile kernel (an njit dispatcher) for signature now, or load it from the cache, and
    refuse any other argument types from then on (TypeError): what an eager signature does,
    done when a caller needs the kernel rather than on every import."""
    kernel.compile(signature)
    kernel.disable_compile()


__all__ = ["JIT", "compile_for", "njit"]
