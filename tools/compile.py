"""`tiltquad compile`: build every compiled kernel into numba's cache, once (the set-up step).

The kernels (every function of controller/, firmware_sim/ and gcs_bridge/ under @njit(cache=True))
compile on their first call, tens of seconds in all; numba then keeps them in its cache (the
__pycache__ beside each file, or its user-wide cache for a read-only install, or
NUMBA_CACHE_DIR) and a start loads them. `make` runs this right after the install, and `tiltquad
sim` runs it before anything else, saying so on its first line, when the cache is not current.

numba keys a cached function to its own file only: a kernel that calls kernels of other files
would keep their old code after those changed. So a digest of every file with kernels (and of
numba's version) is kept in the cache beside the board's kernels (KERNELS_STAMP); when it
differs, the cached kernels of all those files are removed, and everything compiles anew by
flying the workloads a start flies (`warm`).

A kernel loads from the cache on its first call: milliseconds each, which a real-time loop cannot
spare mid-flight (a rotor failure's first hover solution, a reference's first fold). So the build
also records the kernels Python calls, with their signatures, as a start that flies the same
workloads finds them (ENTRY_POINTS, written by a second process that loads them from the cache),
and `tiltquad sim` loads them all before its first tick (`preload`).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import logging
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

HELP = "compile every kernel into numba's cache (the set-up step; a start then loads them)"

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("controller", "firmware_sim", "gcs_bridge")
KERNELS_STAMP = "tiltquad_kernels.json"
ENTRY_POINTS = "tiltquad_entry_points.pkl"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true", help="remove the cached kernels and compile them all again")


def jit_disabled() -> bool:
    from numba.core import config
    return bool(config.DISABLE_JIT)


def kernel_modules() -> list[str]:
    """The modules with compiled kernels (their source has @njit)."""
    names = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if "@njit" in path.read_text():
                names.append(".".join(path.relative_to(ROOT).with_suffix("").parts))
    return names


def _digest(modules: list[str]) -> str:
    import numba
    h = hashlib.sha256(f"{numba.__version__} {sys.version}".encode())
    for name in modules:
        h.update((ROOT / Path(*name.split("."))).with_suffix(".py").read_bytes())
    return h.hexdigest()


def _own_kernels(name: str) -> list:
    """The compiled kernels module `name` defines (not those it imports)."""
    from numba.core.dispatcher import Dispatcher

    return [value for value in vars(importlib.import_module(name)).values()
            if isinstance(value, Dispatcher) and value.py_func.__module__ == name]


def _cache_dirs(modules: list[str]) -> dict[str, Path]:
    """module -> the directory numba caches its kernels in, as numba's own locator chose it."""
    return {name: Path(kernels[0].stats.cache_path) for name in modules if (kernels := _own_kernels(name))}


def _stamp_path(dirs: dict[str, Path]) -> Path:
    return dirs["firmware_sim.board"] / KERNELS_STAMP


def _entry_points_path(dirs: dict[str, Path]) -> Path:
    return dirs["firmware_sim.board"] / ENTRY_POINTS


def loaded_entry_points() -> dict[str, list]:
    """The kernels this process has called from Python, 'module:qualname' -> their signatures. (In
    a process that loads the kernels from the cache, a kernel another kernel calls has none: it
    is compiled into its caller.)"""
    return {f"{name}:{kernel.py_func.__qualname__}": list(kernel.signatures)
            for name in kernel_modules() for kernel in _own_kernels(name) if kernel.overloads}


def _record_entry_points(path: Path) -> None:
    """Fly `warm` with the kernels from the cache and record what it called (ENTRY_POINTS)."""
    warm()
    modules = kernel_modules()
    partial = path.with_name(f"{path.name}.{os.getpid()}")       # a start never reads half of it
    partial.write_bytes(pickle.dumps({"digest": _digest(modules), "kernels": loaded_entry_points()}))
    os.replace(partial, path)


def record_entry_points(dirs: dict[str, Path]) -> None:
    """Write ENTRY_POINTS, from a second process: in one that compiled them, every kernel looks called."""
    recorder = subprocess.run([sys.executable, "-m", "tools.compile", "--record-entry-points",
                               str(_entry_points_path(dirs))], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True, cwd=ROOT)
    if recorder.returncode != 0:
        print(f"tiltquad compile: cannot record the kernels a start loads ({recorder.stderr.strip()[-500:]})",
              file=sys.stderr)


def preload() -> int:
    """Load from the cache every kernel the build's record lists (none without a record of the
    present sources); returns how many signatures were loaded."""
    if jit_disabled():
        return 0
    modules = kernel_modules()
    path = _entry_points_path(_cache_dirs(modules))
    try:
        record = pickle.loads(path.read_bytes())
    except (OSError, pickle.UnpicklingError, AttributeError, ImportError, EOFError) as exc:
        log.warning("kernels not preloaded: no record of them (%s); each loads on its first call", exc)
        return 0
    if record.get("digest") != _digest(modules):
        log.warning("kernels not preloaded: their record is of other sources; each loads on its first call")
        return 0
    loaded = 0
    for key, signatures in record["kernels"].items():
        module, qualname = key.split(":")
        kernel = getattr(importlib.import_module(module), qualname)
        for signature in signatures:
            kernel.compile(signature)
            loaded += 1
    return loaded


def is_current() -> bool:
    """Whether numba's cache holds the kernels of the present sources."""
    modules = kernel_modules()
    stamp = _stamp_path(_cache_dirs(modules))
    try:
        return json.loads(stamp.read_text()).get("digest") == _digest(modules)
    except (OSError, ValueError):
        return False


def invalidate() -> int:
    """Remove the cached kernels of every kernel module; returns how many files went."""
    removed = 0
    for name, directory in _cache_dirs(kernel_modules()).items():
        stem = name.rsplit(".", 1)[1]
        for cached in list(directory.glob(f"{stem}.*.nbi")) + list(directory.glob(f"{stem}.*.nbc")):
            try:
                cached.unlink()
                removed += 1
            except OSError:         # gone already: another process got there first
                pass
    return removed


def warm() -> None:
    """Call every kernel with the types a flight calls it with: a vehicle through its phases and
    modes, streamed setpoints of every kind, a rotor failure, the paper's trajectory, and the
    links' telemetry."""
    import numpy as np

    from controller.trajectories import paper_simulation_2
    from firmware_sim.api import AttitudeSetpoint, FlightMode, PositionSetpoint
    from firmware_sim.vehicle import Vehicle
    from gcs_bridge.sitl import SitlPorts, sitl_bridge

    vehicle = Vehicle()
    bridge = sitl_bridge(vehicle, SitlPorts(0, 9, 0, 9))       # any free ports; telemetry to discard
    bridge.attach(vehicle)
    vehicle.arm()
    vehicle.takeoff(1.0)
    for k in range(60):
        moving = k >= 30
        vehicle.set_position_setpoint(PositionSetpoint(
            position_W_m=np.array([0.5, 0.0, 1.0]), position_valid=(True, True, True),
            velocity_W_mps=np.array([0.2 if moving else 0.0, 0.0, 0.0]), velocity_valid=(moving, False, False),
            yaw_rad=None if moving else 0.3))
        vehicle.set_attitude_setpoint(AttitudeSetpoint(
            q_WB=np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0]), omega_B_radps=np.array([0.0, 0.0, 0.2]),
            omega_valid=(False, False, moving)))
        if k == 5:
            vehicle.set_mode(FlightMode.OFFBOARD)
        vehicle.step(100)
    vehicle.set_mode(FlightMode.HOLD)
    vehicle.inject_fault("motor_stop", 3)             # the failure detector, the three-rotor hover
    vehicle.step(500)
    vehicle.land()
    vehicle.step(8000)
    bridge.close()
    paper = Vehicle()
    paper.fly_trajectory(paper_simulation_2().lifted(5.0))
    paper.step(2000)
    _warm_zenoh(paper)


def _warm_zenoh(vehicle) -> None:
    """The zenoh publisher's gather, on a session of its own that listens nowhere."""
    from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
    from gcs_bridge.zenoh_bus.session import session_config

    with ZenohPublisher.open(session_config(), vehicle) as publisher:
        publisher.attach()
        vehicle.step(100)


def build(note: Callable[[str], None] | None = None) -> float:
    """Remove what is cached, compile everything, record the digest; returns the seconds it took."""
    t0 = time.perf_counter()
    if note is not None:
        note("compiling the kernels into numba's cache (once after an install or a change of them)")
    invalidate()
    warm()
    modules = kernel_modules()
    dirs = _cache_dirs(modules)
    stamp = _stamp_path(dirs)
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps({"digest": _digest(modules)}))
    except OSError as exc:      # a cache numba cannot write either: every start compiles
        print(f"tiltquad compile: cannot record the cache's digest ({exc})", file=sys.stderr)
        return time.perf_counter() - t0
    record_entry_points(dirs)
    return time.perf_counter() - t0


def ensure(note: Callable[[str], None] | None = None) -> float:
    """build() unless the cache is current (or numba's JIT is off), else the record of what a start
    loads if it is missing; returns the seconds spent."""
    if jit_disabled():
        return 0.0
    if is_current():
        return _record_if_missing()
    return build(note)


def _record_if_missing() -> float:
    """The record of what a start loads, if the cache has none; returns the seconds spent."""
    dirs = _cache_dirs(kernel_modules())
    if _entry_points_path(dirs).exists():
        return 0.0
    t0 = time.perf_counter()
    record_entry_points(dirs)
    return time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    if jit_disabled():
        print("tiltquad compile: NUMBA_DISABLE_JIT is set: the kernels run as plain Python, nothing to compile")
        return 0
    if not args.force and is_current():
        _record_if_missing()
        where = os.environ.get("NUMBA_CACHE_DIR") or "beside the sources"
        print(f"tiltquad compile: the kernels in numba's cache are current ({where})")
        return 0
    seconds = build(lambda text: print(f"tiltquad compile: {text}", flush=True))
    print(f"tiltquad compile: done in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--record-entry-points":
        _record_entry_points(Path(sys.argv[2]))
    else:
        sys.exit("usage: python -m tools.compile --record-entry-points PATH  (tiltquad compile runs it)")
