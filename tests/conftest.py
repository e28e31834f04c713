"""Shared test set-up: MAVLink 2 for pymavlink, `tiltquad sim` as a process on free ports, and the
serial tests kept off each other under pytest-xdist."""

import os

# Must precede the first import of pymavlink's mavutil or a dialect anywhere in the run.
os.environ["MAVLINK20"] = "1"

import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import pytest  # noqa: E402

from tools.ports import free_ports  # noqa: E402


@dataclass
class SimProcess:
    proc: subprocess.Popen
    gcs_port: int           # the vehicle's GCS link
    gcs_remote: int         # where it sends GCS telemetry (a client listens here)
    api_port: int
    api_remote: int

    def stop(self):
        """Ctrl-C, as a person would; returns (exit code, everything it printed)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=20)
        return self.proc.returncode, out


@pytest.fixture
def tiltquad_sim():
    """A function starting `tiltquad sim` with extra arguments on free loopback ports."""
    started = []

    def start(*args):
        gcs, gcs_remote, api, api_remote = free_ports(4)
        cmd = [sys.executable, "-m", "tools.cli", "sim", "--gcs-port", str(gcs), "--gcs-remote-port",
               str(gcs_remote), "--api-port", str(api), "--api-remote-port", str(api_remote), "--no-zenoh", *args]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        started.append(SimProcess(proc, gcs, gcs_remote, api, api_remote))
        return started[-1]

    yield start
    for sim in started:
        if sim.proc.poll() is None:
            sim.proc.kill()
            sim.proc.communicate()


@pytest.fixture
def kernel_calls(monkeypatch):
    """A one-element list counting the calls of the board's compiled tick from now on."""
    from firmware_sim import board

    calls = [0]
    kernel = board.run_ticks

    def counted(*args):
        calls[0] += 1
        return kernel(*args)

    monkeypatch.setattr(board, "run_ticks", counted)
    return calls


def pytest_collection_modifyitems(config, items):
    """Tests marked serial (they pin the loop to a CPU, run it under SCHED_FIFO, or measure) all go
    to one pytest-xdist worker, one after another (`--dist loadgroup`, as `make test` runs)."""
    for item in items:
        if item.get_closest_marker("serial"):
            item.add_marker(pytest.mark.xdist_group("serial"))


def pytest_sessionstart(session):
    """The kernels in numba's cache before any test starts `tiltquad sim`: a start that finds the
    cache stale compiles them first (tools/compile.py), longer than a test waits for a heartbeat.
    (Not in pytest-xdist's workers: the controlling process did it before they started.)"""
    if not hasattr(session.config, "workerinput"):
        from tools import compile as kernels
        kernels.ensure(lambda text: print(f"\ntiltquad: {text}", flush=True))
