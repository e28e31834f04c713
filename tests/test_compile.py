"""The kernels in numba's cache (tools/compile.py): a read-only checkout caches them in numba's
user-wide cache and loads them from there; a change to any file with kernels is noticed, and the
cached kernels of every such file are removed before they compile again."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("controller", "firmware_sim", "gcs_bridge", "tools")

pytestmark = pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="nothing is compiled or cached")

PROBE = """
import json, numpy as np
from controller import rotations
rotations.quat_to_rot(np.array([1.0, 0.0, 0.0, 0.0]))
stats = rotations.quat_to_rot.stats
print(json.dumps({"path": stats.cache_path, "hits": sum(stats.cache_hits.values()),
                  "misses": sum(stats.cache_misses.values()), "file": rotations.__file__}))
"""


def copy_of_the_sources(tmp_path: Path) -> Path:
    tree = tmp_path / "checkout"
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
    return tree


def run(tree: Path, code: str, *, read_only: bool = False, **env: str) -> str:
    """code in a Python whose packages are those of tree; read_only: tree mounted read-only (a
    bind mount in a mount namespace of its own: even root cannot write there)."""
    environment = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    environment.update(PYTHONPATH=str(tree), MAVLINK20="1", **env)
    command = [sys.executable, "-c", code]
    if read_only:
        command = ["unshare", "--mount", "sh", "-c", 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" "$0" '
                   '&& exec "$@"', str(tree), *command]
    result = subprocess.run(command, cwd=tree, env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return result.stdout


def can_mount_read_only() -> bool:
    return shutil.which("unshare") is not None and subprocess.run(
        ["unshare", "--mount", "sh", "-c", "mount --bind / / && mount -o remount,bind,ro / /"],
        capture_output=True).returncode == 0


@pytest.mark.skipif(not can_mount_read_only(), reason="needs a mount namespace (Linux, CAP_SYS_ADMIN) to mount the "
                                                      "checkout read-only")
def test_a_read_only_checkout_caches_its_kernels_in_numbas_user_wide_cache(tmp_path):
    tree = copy_of_the_sources(tmp_path)
    cache_home = tmp_path / "cache home"
    first = json.loads(run(tree, PROBE, read_only=True, XDG_CACHE_HOME=str(cache_home)))
    second = json.loads(run(tree, PROBE, read_only=True, XDG_CACHE_HOME=str(cache_home)))
    assert not list(tree.rglob("*.nbi"))
    assert first["file"].startswith(str(tree))
    assert Path(first["path"]).is_relative_to(cache_home)          # not beside the read-only sources
    assert first["misses"] == 1 and first["hits"] == 0
    assert second["hits"] == 1 and second["misses"] == 0           # the second start loads it


def test_a_changed_kernel_file_is_noticed_and_every_kernel_file_s_cache_removed(tmp_path):
    tree = copy_of_the_sources(tmp_path)
    cache = tmp_path / "cache"
    check = "from tools import compile as k; print(k.is_current())"
    run(tree, PROBE, NUMBA_CACHE_DIR=str(cache))
    cached = [p for p in cache.rglob("rotations.*.nbi")]
    assert cached
    # A stamp of the present sources: current. (What `tiltquad compile` writes after building.)
    run(tree, "from tools import compile as k; import json\n"
              "dirs = k._cache_dirs(k.kernel_modules())\n"
              "k._stamp_path(dirs).parent.mkdir(parents=True, exist_ok=True)\n"
              "k._stamp_path(dirs).write_text(json.dumps({'digest': k._digest(k.kernel_modules())}))",
        NUMBA_CACHE_DIR=str(cache))
    assert run(tree, check, NUMBA_CACHE_DIR=str(cache)).strip() == "True"
    law = tree / "controller" / "law.py"
    law.write_text(law.read_text() + "\n# a change the cached kernels do not have\n")
    assert run(tree, check, NUMBA_CACHE_DIR=str(cache)).strip() == "False"
    removed = int(run(tree, "from tools import compile as k; print(k.invalidate())", NUMBA_CACHE_DIR=str(cache)))
    assert removed >= len(cached) and not [p for p in cache.rglob("rotations.*.nbi")]   # another file's kernels too


FLIGHT_AFTER_PRELOAD = """
import json, time
from controller.trajectories import paper_simulation_2
from firmware_sim.vehicle import Vehicle
from gcs_bridge.sitl import SitlPorts, sitl_bridge
from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
from gcs_bridge.zenoh_bus.session import session_config
from tools import compile as kernels

preloaded = kernels.preload()
before = {name: len(signatures) for name, signatures in kernels.loaded_entry_points().items()}
vehicle = Vehicle()
with sitl_bridge(vehicle, SitlPorts(0, 9, 0, 9)) as bridge, ZenohPublisher.open(session_config(), vehicle) as publisher:
    bridge.attach(vehicle)
    publisher.attach()
    vehicle.fly_trajectory(paper_simulation_2().lifted(5.0))
    vehicle.step(int(paper_simulation_2().duration_s * vehicle.tick_hz) + 1000)
    vehicle.inject_fault("motor_stop", 2)
    vehicle.step(1000)
after = {name: len(signatures) for name, signatures in kernels.loaded_entry_points().items()}
print(json.dumps({"preloaded": preloaded, "loaded_in_flight": sorted(n for n in after if after[n] != before.get(n))}))
"""


def test_a_start_preloads_every_kernel_a_flight_then_calls():
    """A kernel loads from the cache on its first call, milliseconds in the middle of a real-time
    flight: `tiltquad sim` preloads them. A flight through the paper's square and a rotor
    failure, with both links and zenoh, then loads nothing (the suite's cache: conftest built it)."""
    result = json.loads(run(ROOT, FLIGHT_AFTER_PRELOAD).splitlines()[-1])
    assert result["preloaded"] > 20
    assert result["loaded_in_flight"] == []
