"""pytest plugin: test a ground-control script against simulated tiltquad vehicles.

Registered as the pytest11 entry point "tiltquad", so installing tiltquad is enough.

Fixtures:
  tiltquad_launch   factory: tiltquad_launch(params=..., faults=..., lockstep=..., speed=...,
                    rt_priority=...) starts a `tiltquad sim` subprocess and returns a SimVehicle;
                    with count=N, one `tiltquad sim --count N` and a SimFleet of N vehicles.
                    Every process it started is stopped after the test.
  tiltquad_vehicle  one vehicle, configured by @pytest.mark.tiltquad(...) (same keywords) or the
                    command-line defaults.
  tiltquad_link     a GroundLink (pymavlink, tools.ground_link) connected to tiltquad_vehicle's API
                    link, heartbeat received: arm, set modes, stream setpoints, wait until a
                    condition holds in simulated time.
Ports come from tools.ports: a block of this process's own below the OS's ephemeral ports, one
block per pytest-xdist worker, each port checked free; so `pytest -n auto` runs vehicles side by
side without two of them (or a vehicle and a client's socket) meeting on a port.
Every process is recorded over zenoh (the recorder listens, the vehicles connect to it, so the
recording starts with the flight). A failed test keeps its recording and the vehicles' log, and
their paths are printed at the end of the run; a passed test's are deleted unless
--tiltquad-keep-recordings.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import pytest

from tools.ground_link import GroundLink, SetpointStream  # noqa: F401  (part of the plugin's API)
from tools.ports import free_port, free_port_run, free_ports  # noqa: F401  (part of the plugin's API)

LOOPBACK = "127.0.0.1"
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
#: A lockstep vehicle in a test runs at most this many times real time: a script living in
#: wall time (setpoints at 20-50 Hz, PX4's 1 s offboard loss timeout) cannot follow a vehicle
#: that flies a simulated second in 15 ms of wall time. At S times real time the offboard
#: timeout is 1/S s of wall time, and GroundLink's reader parses the API link's hundreds of
#: messages a simulated second in Python; on a loaded 2-core machine (pytest -n 2, a vehicle per worker) a
#: test process that is not scheduled for 1/S s loses its stream. 5 leaves it 200 ms.
LOCKSTEP_MAX_SPEED = 5.0

_STASH_CALL = pytest.StashKey["pytest.TestReport"]()
_KEPT = pytest.StashKey[list]()


@dataclass(frozen=True)
class Fault:
    """A fault the vehicle injects at a simulated time, as `tiltquad sim --fault` takes it: kind
    "motor_stop", "motor_stuck", "thrust_scale" (value: k_f factor), "servo_stuck" (value: angle
    [rad], None: where it is), "servo_slow" of rotor or servo `number` 1-4, or a sensor's
    (e.g. "gps_off", number 1). ValueError at once for a fault the vehicle would refuse."""

    kind: str
    number: int
    value: float | None = None
    at_s: float = 0.0

    def __post_init__(self) -> None:
        from tools.sim import parse_fault       # the firmware's modules, loaded only by a test with faults

        parse_fault(self.argument())

    def argument(self) -> str:
        """The `tiltquad sim --fault` form: KIND:N[=VALUE]@TIME_S."""
        value = "" if self.value is None else f"={self.value!r}"
        return f"{self.kind}:{self.number}{value}@{self.at_s!r}"


class SimFleet:
    """A `tiltquad sim --count N` subprocess on free loopback ports, recorded over zenoh: N vehicles,
    system ids system_id..system_id+N-1, `vehicles[k]` (a SimVehicle) each."""

    def __init__(self, workdir: Path, name: str, *, count: int = 1, params: Mapping[str, float] | None = None,
                 faults: Sequence[Fault] = (), lockstep: bool = False, speed: float = 1.0, system_id: int = 1,
                 record: bool = True, rt_priority: int = 0, max_speed: float = 0.0,
                 positions: Sequence[tuple[float, float]] | None = None, spacing_m: float | None = None,
                 extra_args: Sequence[str] = ()) -> None:
        """rt_priority: the real-time loop under SCHED_FIFO at this priority (`tiltquad sim
        --rt-priority`; 0: normal scheduling; a lockstep fleet ignores it). max_speed: a
        lockstep fleet runs at most this many times real time (`--max-speed`; 0: no limit).
        positions [(north, east) m] or spacing_m: where the vehicles start (`--positions`,
        `--spacing`; default the grid's)."""
        self.count = count
        # Every listen and API send-to port one up per vehicle (gcs_bridge.sitl), the GCS link's
        # send-to port shared: runs of consecutive free ports.
        self.gcs_remote_port = free_port()
        self.gcs_port, self.api_port, self.api_remote_port = (free_port_run(count) for _ in range(3))
        self.zenoh_endpoint = f"tcp/{LOOPBACK}:{free_port('tcp')}"
        workdir.mkdir(parents=True, exist_ok=True)
        self.log_path = workdir / f"{name}.log"
        self.recording_path: Path | None = workdir / f"{name}.mcap" if record else None
        self.report = None
        self.vehicles = [SimVehicle(self, k, system_id + k) for k in range(count)]
        self._recorder = self._session = None
        args = [sys.executable, "-m", "tools.cli", "sim", "--instance", str(system_id - 1), "--count", str(count),
                "--gcs-port", str(self.gcs_port), "--gcs-remote-port", str(self.gcs_remote_port),
                "--api-port", str(self.api_port), "--api-remote-port", str(self.api_remote_port),
                "--status-interval", "0", "--zenoh-listen", self.zenoh_endpoint, "--stop-with-parent", str(os.getpid())]
        if lockstep:
            args += ["--lockstep", "--max-speed", repr(float(max_speed))]
        else:
            args += ["--speed", repr(float(speed))]
        if rt_priority and not lockstep:
            args += ["--rt-priority", str(int(rt_priority))]
        if positions is not None:
            args += ["--positions", ";".join(f"{n!r},{e!r}" for n, e in positions)]
        elif spacing_m is not None:
            args += ["--spacing", repr(float(spacing_m))]
        for key, value in (params or {}).items():
            args += ["--param", f"{key}={value!r}"]
        for fault in faults:
            args += ["--fault", fault.argument()]
        if record:
            args += ["--zenoh-connect", self._start_recorder()]
        args += list(extra_args)
        self.command = args
        self._log = open(self.log_path, "w")
        self.process = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        if record:
            self._wait_started()

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> SimVehicle:
        return self.vehicles[index]

    def __iter__(self) -> Iterator[SimVehicle]:
        return iter(self.vehicles)

    def _start_recorder(self) -> str:
        from gcs_bridge.zenoh_bus.session import open_session, session_config
        from tools.record import Recorder
        endpoint = f"tcp/{LOOPBACK}:{free_port('tcp')}"
        self._session = open_session(session_config(listen=[endpoint]))
        self._recorder = Recorder(self._session, self.recording_path).start()
        return endpoint

    def _wait_started(self) -> None:
        """Until the recorder has a sample of every vehicle (or the process died)."""
        prefixes = [f"tiltquad/{v.system_id}/" for v in self.vehicles]
        deadline = time.monotonic() + START_TIMEOUT_S
        while not all(any(key.startswith(p) for key in self._recorder.channels) for p in prefixes):
            if self.process.poll() is not None:
                self.stop()
                raise RuntimeError(f"tiltquad sim exited with {self.process.returncode}:\n{self.log_text()}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"tiltquad sim did not connect to the recorder in {START_TIMEOUT_S:g} s")
            time.sleep(0.02)

    def gone(self) -> str | None:
        """Why the vehicles cannot answer (the process ended, and how its log ends); None while it runs."""
        if self.process.poll() is None:
            return None
        tail = " | ".join(self.log_text().strip().splitlines()[-5:])
        return f"tiltquad sim exited with {self.process.returncode} (log {self.log_path}: ...{tail})"

    def log_text(self) -> str:
        """What the process printed so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self):
        """Stop the process (SIGINT, as Ctrl-C), then the recorder; returns its RecordingReport."""
        for vehicle in self.vehicles:
            vehicle.close_links()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
        if self._recorder is not None:
            self.report = self._recorder.stop()
            self._recorder = None
            self._session.close()
        return self.report

    def __enter__(self) -> SimFleet:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class SimVehicle:
    """One vehicle of a running `tiltquad sim` (its SimFleet: `fleet`): its system id, its ports
    and the pymavlink URLs to reach it. A one-vehicle fleet's process is its own: `process`,
    `log_path`, `recording_path`, `report`, `log_text()` and `stop()` are the fleet's."""

    def __init__(self, fleet: SimFleet, index: int, system_id: int) -> None:
        self.fleet = fleet
        self.index = index
        self.system_id = system_id
        self.instance = system_id - 1
        self.gcs_port, self.api_port = fleet.gcs_port + index, fleet.api_port + index
        self.gcs_remote_port, self.api_remote_port = fleet.gcs_remote_port, fleet.api_remote_port + index
        self._links: list[GroundLink] = []

    @property
    def api_url(self) -> str:
        """pymavlink URL of the API/offboard link, as a PX4 script uses it (udpin:...:14540)."""
        return f"udpin:{LOOPBACK}:{self.api_remote_port}"

    @property
    def gcs_url(self) -> str:
        """pymavlink URL of the GCS link, as a ground station uses it (udpin:...:14550); in a fleet
        every vehicle's GCS link sends there, as with PX4 SITL."""
        return f"udpin:{LOOPBACK}:{self.gcs_remote_port}"

    def connect(self, link: str = "api", timeout_s: float = 10.0) -> GroundLink:
        """A GroundLink on the "api" or "gcs" link, once the vehicle's heartbeat arrived.
        Each link's URL binds a port: use the other link for your own script (and in a fleet,
        one GroundLink at a time on the shared GCS link)."""
        ground = GroundLink({"api": self.api_url, "gcs": self.gcs_url}[link], self.system_id,
                            vehicle_gone=self.fleet.gone)
        self._links.append(ground)
        ground.wait_heartbeat(timeout_s)
        return ground

    def close_links(self) -> None:
        """Close the GroundLinks that connect() made."""
        for link in self._links:
            link.close()
        self._links.clear()

    @property
    def process(self) -> subprocess.Popen:
        return self.fleet.process

    @property
    def command(self) -> list[str]:
        return self.fleet.command

    @property
    def log_path(self) -> Path:
        return self.fleet.log_path

    @property
    def recording_path(self) -> Path | None:
        return self.fleet.recording_path

    @property
    def report(self):
        return self.fleet.report

    def log_text(self) -> str:
        return self.fleet.log_text()

    def stop(self):
        """Stop the process this vehicle runs in (its whole fleet); returns the RecordingReport."""
        return self.fleet.stop()

    def __enter__(self) -> SimVehicle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# --------------------------------------------------------------------- pytest hooks and fixtures

def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("tiltquad", "tiltquad simulated vehicle")
    group.addoption("--tiltquad-lockstep", action="store_true", help="run vehicles in lockstep (see below)")
    group.addoption("--tiltquad-speed", type=float, default=1.0, help="real-time factor of vehicles (default 1)")
    group.addoption("--tiltquad-lockstep-max-speed", type=float, default=LOCKSTEP_MAX_SPEED, metavar="S",
                    help="lockstep vehicles run at most S times real time, so that scripts in wall time keep "
                         f"up with them (default {LOCKSTEP_MAX_SPEED:g}; 0: as fast as possible)")
    group.addoption("--tiltquad-rt-priority", type=int, default=0, metavar="N",
                    help="real-time vehicles' loop under SCHED_FIFO at priority N, so that a busy machine "
                         "(parallel tests) cannot delay their ticks (needs root or CAP_SYS_NICE; default 0: off)")
    group.addoption("--tiltquad-keep-recordings", action="store_true", help="keep recordings of passed tests too")
    group.addoption("--tiltquad-recordings", default=None, metavar="DIR",
                    help="where recordings go (default: pytest's temporary directory)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "tiltquad(**kwargs): options of the tiltquad_vehicle fixture "
                                       "(params, faults, lockstep, speed, system_id, record, rt_priority, max_speed)")
    config.stash[_KEPT] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call) -> Iterator:
    """Keep the test's outcome where the fixtures' teardown can see it."""
    outcome = yield
    report = outcome.get_result()
    if report.when == "call" or (report.when == "setup" and report.failed):
        item.stash[_STASH_CALL] = report


def pytest_terminal_summary(terminalreporter, exitstatus, config: pytest.Config) -> None:
    kept = config.stash.get(_KEPT, [])
    if kept:
        terminalreporter.section("tiltquad recordings")
        for nodeid, recording, log in kept:
            terminalreporter.write_line(f"{nodeid}:")
            if recording is not None:
                terminalreporter.write_line(f"  recording {recording}  (tiltquad plot {recording})")
            terminalreporter.write_line(f"  vehicle log {log}")


@pytest.fixture
def tiltquad_launch(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """Factory: tiltquad_launch(params=None, faults=(), lockstep=None, speed=None, system_id=1,
    record=True, rt_priority=None, max_speed=None, count=None, positions=None, spacing_m=None)
    -> a SimVehicle, or with count=N a SimFleet of N vehicles (system ids system_id.. on).
    Stopped after the test; recordings kept if the test failed."""
    config = request.config
    base = config.getoption("--tiltquad-recordings")
    workdir = Path(base) if base else tmp_path_factory.mktemp("tiltquad")
    started: list[SimFleet] = []
    # The node id, not the name: two modules' tests of one name would share a file otherwise.
    test_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in request.node.nodeid)

    def start(*, params: Mapping[str, float] | None = None, faults: Sequence[Fault] = (),
              lockstep: bool | None = None, speed: float | None = None, system_id: int = 1,
              record: bool = True, rt_priority: int | None = None, max_speed: float | None = None,
              count: int | None = None, positions: Sequence[tuple[float, float]] | None = None,
              spacing_m: float | None = None, extra_args: Sequence[str] = ()) -> SimVehicle | SimFleet:
        fleet = SimFleet(workdir, f"{test_name}-{len(started)}", count=1 if count is None else count, params=params,
                         faults=faults, system_id=system_id, record=record, positions=positions,
                         spacing_m=spacing_m, extra_args=extra_args,
                         lockstep=config.getoption("--tiltquad-lockstep") if lockstep is None else lockstep,
                         speed=config.getoption("--tiltquad-speed") if speed is None else speed,
                         rt_priority=config.getoption("--tiltquad-rt-priority") if rt_priority is None
                         else rt_priority,
                         max_speed=config.getoption("--tiltquad-lockstep-max-speed") if max_speed is None
                         else max_speed)
        started.append(fleet)
        return fleet.vehicles[0] if count is None else fleet

    yield start
    for fleet in started:
        fleet.stop()
    report = request.node.stash.get(_STASH_CALL, None)
    failed = report is not None and report.failed
    for fleet in started:
        if failed or config.getoption("--tiltquad-keep-recordings"):
            config.stash[_KEPT].append((request.node.nodeid, fleet.recording_path, fleet.log_path))
        else:
            for path in (fleet.recording_path, fleet.log_path):
                if path is not None:
                    path.unlink(missing_ok=True)
    if not base and not any(workdir.iterdir()):
        workdir.rmdir()


@pytest.fixture
def tiltquad_vehicle(request: pytest.FixtureRequest, tiltquad_launch) -> SimVehicle:
    """A vehicle started with the keywords of @pytest.mark.tiltquad(...), if any."""
    marker = request.node.get_closest_marker("tiltquad")
    return tiltquad_launch(**(marker.kwargs if marker else {}))


@pytest.fixture
def tiltquad_link(tiltquad_vehicle: SimVehicle) -> GroundLink:
    """A GroundLink to tiltquad_vehicle's API link, its first heartbeat received."""
    return tiltquad_vehicle.connect()
