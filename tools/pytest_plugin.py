"""pytest plugin: test a ground-control script against a simulated tiltquad vehicle.

Registered as the pytest11 entry point "tiltquad", so installing tiltquad is enough.

Fixtures:
  tiltquad_launch   factory: tiltquad_launch(params=..., faults=..., lockstep=..., speed=...,
                    rt_priority=...) starts a `tiltquad sim` subprocess on free ports and
                    returns a SimVehicle; every vehicle it started is stopped after the test.
  tiltquad_vehicle  one vehicle, configured by @pytest.mark.tiltquad(...) (same keywords) or the
                    command-line defaults.
  tiltquad_link     a GroundLink (pymavlink) connected to tiltquad_vehicle's API link, heartbeat
                    received: arm, set modes, stream setpoints, wait until a condition holds in
                    simulated time.
Every vehicle is recorded over zenoh (the recorder listens, the vehicle connects to it, so the
recording starts with the flight). A failed test keeps its recording and the vehicle's log, and
their paths are printed at the end of the run; a passed test's are deleted unless
--tiltquad-keep-recordings.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import pytest

from tools.ports import free_port, free_ports  # noqa: F401  (part of the plugin's API)

# pymavlink picks MAVLink 1 or 2 when mavutil is first imported; the vehicle speaks MAVLink 2.
os.environ.setdefault("MAVLINK20", "1")

LOOPBACK = "127.0.0.1"
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
MAV_RESULT_ACCEPTED = 0
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
FORCE_ARM_MAGIC = 21196
#: PX4 custom modes (main, sub) as the vehicle announces them.
PX4_MODES: dict[str, tuple[int, int]] = {
    "POSCTL": (3, 0), "OFFBOARD": (6, 0), "HOLD": (4, 3), "TAKEOFF": (4, 2), "LAND": (4, 6),
}
_MODE_NAMES = {v: k for k, v in PX4_MODES.items()}
# type_mask of SET_POSITION_TARGET_LOCAL_NED: use position (and yaw if given), ignore the rest.
_POSITION_ONLY = 0x1F8 | 0x800          # ignore velocity, acceleration and yaw rate
_IGNORE_YAW = 0x400
#: A lockstep vehicle in a test runs at most this many times real time: a script living in
#: wall time (setpoints at 20-50 Hz, PX4's 1 s offboard loss timeout) cannot follow a vehicle
#: that flies a simulated second in 15 ms of wall time. At S times real time the offboard
#: timeout is 1/S s of wall time, and GroundLink's reader parses the API link's hundreds of messages a
#: simulated second in Python; on a loaded 2-core machine (pytest -n 2, a vehicle per worker) a
#: test process that is not scheduled for 1/S s loses its stream. 5 leaves it 200 ms.
LOCKSTEP_MAX_SPEED = 5.0
_READ_BATCH = 64                        # messages the reader takes in before it wakes the waiters
_STREAM_CHECK_S = 0.001                 # how often a setpoint stream looks at the clocks [s]

_STASH_CALL = pytest.StashKey["pytest.TestReport"]()
_KEPT = pytest.StashKey[list]()




@dataclass(frozen=True)
class Fault:
    """An actuator fault the vehicle injects at a simulated time: kind "motor_stop",
    "thrust_scale" (value: k_f factor) or "servo_stuck" (value: angle [rad], None: where it is);
    index 0-3 is the propeller group."""

    kind: str
    index: int
    value: float | None = None
    at_s: float = 0.0

    def argument(self) -> str:
        """The `tiltquad sim --fault` form: KIND:INDEX[=VALUE]@TIME_S."""
        value = "" if self.value is None else f"={self.value!r}"
        return f"{self.kind}:{self.index}{value}@{self.at_s!r}"


class GroundLink:
    """A pymavlink connection to one vehicle, read by a background thread.

    `latest[name]` is the newest message of each type; `sim_time_s` the vehicle's time_boot_ms
    (simulated time) of the newest message that carries it. Commands wait for their
    COMMAND_ACK. Heartbeats go out at 1 Hz as a ground station's do.
    """

    def __init__(self, url: str, system_id: int = 1, *, source_system: int = 255, source_component: int = 190,
                 heartbeat_hz: float = 1.0) -> None:
        # Imported here, not at the top: the plugin loads in every pytest run. gcs_bridge first
        # (it selects MAVLink 2 before pymavlink is imported).
        from gcs_bridge.udp import RECEIVE_BUFFER_BYTES
        from pymavlink import mavutil
        self._mavutil = mavutil
        self.master = mavutil.mavlink_connection(url, source_system=source_system,
                                                 source_component=source_component, dialect="common")
        self.mav = self.master.mav
        port = getattr(self.master, "port", None)
        if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM:
            # Lockstep telemetry arrives many times faster than real time: room for its bursts.
            port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.system_id = system_id
        self.latest: dict[str, object] = {}
        self.statustexts: deque[str] = deque(maxlen=200)
        self.sim_time_s = 0.0
        self._acks: deque = deque(maxlen=100)
        self._changed = threading.Condition()
        self._send_lock = threading.Lock()
        self._closed = threading.Event()
        self._streams: list[SetpointStream] = []
        self._heartbeat_period_s = 1.0 / heartbeat_hz if heartbeat_hz > 0 else None
        self._reader = threading.Thread(target=self._read_loop, name="mavlink-reader", daemon=True)
        self._reader.start()

    # ----------------------------------------------------------------- receiving

    def _read_loop(self) -> None:
        next_heartbeat = time.monotonic()
        while not self._closed.is_set():
            if self._heartbeat_period_s is not None and time.monotonic() >= next_heartbeat:
                next_heartbeat += self._heartbeat_period_s
                self.send(lambda m: m.heartbeat_send(6, 8, 0, 0, 4))   # GCS, INVALID autopilot, ACTIVE
            try:
                msg = self.master.recv_match(blocking=True, timeout=0.05)
                if msg is None:
                    continue
                # Then what else has arrived, taken in and announced at once: a lockstep vehicle
                # sends thousands of messages a second, and a wake-up of the waiters for each
                # one took the reader's time.
                batch = [msg]
                while len(batch) < _READ_BATCH and (msg := self.master.recv_msg()) is not None:
                    batch.append(msg)
            except OSError:
                if self._closed.is_set():
                    return
                continue
            with self._changed:
                for msg in batch:
                    if msg.get_srcSystem() == self.system_id:
                        self._take(msg)
                self._changed.notify_all()

    def _take(self, msg) -> None:
        """One message of our vehicle into the state the waiters read (under self._changed)."""
        name = msg.get_type()
        self.latest[name] = msg
        t_ms = getattr(msg, "time_boot_ms", None)
        if t_ms is not None:
            self.sim_time_s = max(self.sim_time_s, t_ms * 1e-3)
        if name == "COMMAND_ACK":
            self._acks.append(msg)
        elif name == "STATUSTEXT":
            self.statustexts.append(msg.text)

    def wait_for(self, predicate: Callable[[], bool], wall_timeout_s: float) -> bool:
        """Wait (wall clock) until predicate() holds; re-checked on every batch of messages."""
        deadline = time.monotonic() + wall_timeout_s
        with self._changed:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, 0.1))
            return True

    def wait_heartbeat(self, timeout_s: float = 10.0):
        if not self.wait_for(lambda: "HEARTBEAT" in self.latest, timeout_s):
            raise TimeoutError(f"no HEARTBEAT from system {self.system_id} within {timeout_s:g} s")
        return self.latest["HEARTBEAT"]

    def wait_until(self, condition: Callable[[GroundLink], bool], timeout_s: float, what: str = "",
                   wall_timeout_s: float | None = None) -> float:
        """Wait until condition(link) holds, at most timeout_s of *simulated* time.

        Returns the simulated time [s] it held at. TimeoutError after timeout_s simulated seconds,
        or after wall_timeout_s (default 10 + 10 x timeout_s) if the vehicle stops answering.
        """
        start = self.sim_time_s
        wall = 10.0 + 10.0 * timeout_s if wall_timeout_s is None else wall_timeout_s
        held = self.wait_for(lambda: condition(self) or self.sim_time_s - start >= timeout_s, wall)
        if held and condition(self):
            return self.sim_time_s
        raise TimeoutError(f"{what or 'condition'} did not hold within {timeout_s:g} s of simulated time "
                           f"(t = {self.sim_time_s:.2f} s; mode {self.mode}, armed {self.armed}, "
                           f"last messages: {list(self.statustexts)[-3:]})")

    # ----------------------------------------------------------------- state

    @property
    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        """PX4 mode name from the latest heartbeat (e.g. "OFFBOARD", "HOLD"), or "" before one."""
        hb = self.latest.get("HEARTBEAT")
        if hb is None:
            return ""
        main, sub = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
        return _MODE_NAMES.get((main, sub), _MODE_NAMES.get((main, 0), f"{main}.{sub}"))

    def position_ned(self) -> tuple[float, float, float] | None:
        """(north, east, down) [m] from the latest LOCAL_POSITION_NED."""
        msg = self.latest.get("LOCAL_POSITION_NED")
        return None if msg is None else (msg.x, msg.y, msg.z)

    # ----------------------------------------------------------------- sending

    def send(self, fn: Callable) -> None:
        """fn(mav) under the link's send lock (streams send from their own threads)."""
        with self._send_lock:
            fn(self.mav)

    def command(self, command: int, *params: float, timeout_s: float = 3.0, attempts: int = 3) -> int:
        """COMMAND_LONG; returns the MAV_RESULT of its COMMAND_ACK.

        As ground stations do (MAVLink's command protocol), the command goes out again with
        the confirmation field counting up when no ACK came within timeout_s / attempts: in
        lockstep the telemetry arrives many times faster than in real time, and a burst can
        overflow this socket's receive buffer and take an ACK with it.
        """
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        found = []

        def acked() -> bool:
            found[:] = [a for a in self._acks if a.command == command]
            return bool(found)
        for confirmation in range(attempts):
            with self._changed:
                self._acks.clear()
            self.send(lambda m: m.command_long_send(self.system_id, 1, command, confirmation, *p))
            if self.wait_for(acked, timeout_s / attempts):
                return found[-1].result
        raise TimeoutError(f"no COMMAND_ACK for command {command} within {timeout_s:g} s ({attempts} attempts)")

    def arm(self, force: bool = False) -> int:
        return self.command(400, 1, FORCE_ARM_MAGIC if force else 0)

    def disarm(self, force: bool = False) -> int:
        return self.command(400, 0, FORCE_ARM_MAGIC if force else 0)

    def set_mode(self, name: str) -> int:
        """MAV_CMD_DO_SET_MODE with PX4's custom mode for name (a key of PX4_MODES)."""
        main, sub = PX4_MODES[name]
        return self.command(176, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def set_mode_offboard(self) -> int:
        return self.set_mode("OFFBOARD")

    def takeoff(self, altitude_m: float = math.nan) -> int:
        return self.command(22, 0, 0, 0, math.nan, math.nan, math.nan, altitude_m)

    def land(self) -> int:
        return self.command(21, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def set_parameter(self, name: str, value: float, timeout_s: float = 3.0) -> float:
        """PARAM_SET; returns the value the vehicle's PARAM_VALUE echoes."""
        with self._changed:
            self.latest.pop("PARAM_VALUE", None)
        self.send(lambda m: m.param_set_send(self.system_id, 1, name.encode(), float(value),
                                             self._mavutil.mavlink.MAV_PARAM_TYPE_REAL32))
        if not self.wait_for(lambda: getattr(self.latest.get("PARAM_VALUE"), "param_id", None) == name, timeout_s):
            raise TimeoutError(f"no PARAM_VALUE for {name}")
        return self.latest["PARAM_VALUE"].param_value

    def send_position_ned(self, north_m: float, east_m: float, down_m: float, yaw_rad: float | None = None) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED) with position (and yaw) only."""
        mask = _POSITION_ONLY | (_IGNORE_YAW if yaw_rad is None else 0)
        self.send(lambda m: m.set_position_target_local_ned_send(
            0, self.system_id, 1, 1, mask, north_m, east_m, down_m, 0, 0, 0, 0, 0, 0,
            0.0 if yaw_rad is None else yaw_rad, 0))

    def stream_position(self, north_m: float, east_m: float, down_m: float, yaw_rad: float | None = None,
                        rate_hz: float = 20.0) -> SetpointStream:
        """Send a position setpoint at rate_hz from a thread until stopped or closed: of the wall
        clock, or of the vehicle's simulated time when that runs faster (a lockstep vehicle can
        fly 50 s in a wall second, and would find a wall-clock stream lost).

        Change the target with stream.update(...). Streaming before OFFBOARD is what PX4 asks.
        """
        stream = SetpointStream(self, (north_m, east_m, down_m, yaw_rad), rate_hz)
        self._streams.append(stream)
        return stream

    def close(self) -> None:
        for stream in self._streams:
            stream.stop()
        self._closed.set()
        self._reader.join()
        self.master.close()

    def __enter__(self) -> GroundLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SetpointStream:
    """A position setpoint sent periodically by a thread (see GroundLink.stream_position)."""

    def __init__(self, link: GroundLink, target: tuple, rate_hz: float) -> None:
        self._link = link
        self._target = target
        self._period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self.sent = 0
        self._thread = threading.Thread(target=self._run, name="setpoint-stream", daemon=True)
        self._thread.start()

    def update(self, north_m: float, east_m: float, down_m: float, yaw_rad: float | None = None) -> None:
        self._target = (north_m, east_m, down_m, yaw_rad)

    def _run(self) -> None:
        next_wall_s, next_sim_s = time.monotonic(), self._link.sim_time_s
        while not self._stop.is_set():
            now_s, sim_s = time.monotonic(), self._link.sim_time_s
            if now_s >= next_wall_s or sim_s >= next_sim_s:
                self._link.send_position_ned(*self._target)
                self.sent += 1
                next_wall_s, next_sim_s = now_s + self._period_s, sim_s + self._period_s
            self._stop.wait(min(self._period_s, _STREAM_CHECK_S))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def __enter__(self) -> SetpointStream:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class SimVehicle:
    """A `tiltquad sim` subprocess on free loopback ports, recorded over zenoh."""

    def __init__(self, workdir: Path, name: str, *, params: Mapping[str, float] | None = None,
                 faults: Sequence[Fault] = (), lockstep: bool = False, speed: float = 1.0, system_id: int = 1,
                 record: bool = True, rt_priority: int = 0, max_speed: float = 0.0,
                 extra_args: Sequence[str] = ()) -> None:
        """rt_priority: the real-time loop under SCHED_FIFO at this priority (`tiltquad sim
        --rt-priority`; 0: normal scheduling; a lockstep vehicle ignores it). max_speed: a
        lockstep vehicle runs at most this many times real time (`--max-speed`; 0: no limit)."""
        self.system_id = system_id
        self.instance = system_id - 1
        self.gcs_port, self.gcs_remote_port, self.api_port, self.api_remote_port = free_ports(4, "udp")
        self.zenoh_endpoint = f"tcp/{LOOPBACK}:{free_port('tcp')}"
        workdir.mkdir(parents=True, exist_ok=True)
        self.log_path = workdir / f"{name}.log"
        self.recording_path: Path | None = workdir / f"{name}.mcap" if record else None
        self.report = None
        self._links: list[GroundLink] = []
        self._recorder = self._session = None
        args = [sys.executable, "-m", "tools.cli", "sim", "--instance", str(self.instance),
                "--gcs-port", str(self.gcs_port), "--gcs-remote-port", str(self.gcs_remote_port),
                "--api-port", str(self.api_port), "--api-remote-port", str(self.api_remote_port),
                "--status-interval", "0", "--zenoh-listen", self.zenoh_endpoint]
        if lockstep:
            args += ["--lockstep", "--max-speed", repr(float(max_speed))]
        else:
            args += ["--speed", repr(float(speed))]
        if rt_priority and not lockstep:
            args += ["--rt-priority", str(int(rt_priority))]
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

    def _start_recorder(self) -> str:
        from gcs_bridge.zenoh_bus.session import open_session, session_config
        from tools.record import Recorder
        endpoint = f"tcp/{LOOPBACK}:{free_port('tcp')}"
        self._session = open_session(session_config(listen=[endpoint]))
        self._recorder = Recorder(self._session, self.recording_path).start()
        return endpoint

    def _wait_started(self) -> None:
        """Until the recorder has the vehicle's first sample (or the vehicle died)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._recorder.samples:
            if self.process.poll() is not None:
                self.stop()
                raise RuntimeError(f"tiltquad sim exited with {self.process.returncode}:\n{self.log_text()}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"tiltquad sim did not connect to the recorder in {START_TIMEOUT_S:g} s")
            time.sleep(0.02)

    @property
    def api_url(self) -> str:
        """pymavlink URL of the API/offboard link, as a PX4 script uses it (udpin:...:14540)."""
        return f"udpin:{LOOPBACK}:{self.api_remote_port}"

    @property
    def gcs_url(self) -> str:
        """pymavlink URL of the GCS link, as a ground station uses it (udpin:...:14550)."""
        return f"udpin:{LOOPBACK}:{self.gcs_remote_port}"

    def connect(self, link: str = "api", timeout_s: float = 10.0) -> GroundLink:
        """A GroundLink on the "api" or "gcs" link, once the vehicle's heartbeat arrived.
        Each link's URL binds a port: use the other link for your own script."""
        ground = GroundLink({"api": self.api_url, "gcs": self.gcs_url}[link], self.system_id)
        self._links.append(ground)
        ground.wait_heartbeat(timeout_s)
        return ground

    def log_text(self) -> str:
        """What the vehicle printed so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self):
        """Stop the vehicle (SIGINT, as Ctrl-C), then the recorder; returns its RecordingReport."""
        for link in self._links:
            link.close()
        self._links.clear()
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
    record=True, rt_priority=None, max_speed=None) -> SimVehicle. Stopped after the test;
    recordings kept if the test failed."""
    config = request.config
    base = config.getoption("--tiltquad-recordings")
    workdir = Path(base) if base else tmp_path_factory.mktemp("tiltquad")
    started: list[SimVehicle] = []
    test_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in request.node.name)

    def start(*, params: Mapping[str, float] | None = None, faults: Sequence[Fault] = (),
              lockstep: bool | None = None, speed: float | None = None, system_id: int = 1,
              record: bool = True, rt_priority: int | None = None, max_speed: float | None = None,
              extra_args: Sequence[str] = ()) -> SimVehicle:
        vehicle = SimVehicle(workdir, f"{test_name}-{len(started)}", params=params, faults=faults,
                             lockstep=config.getoption("--tiltquad-lockstep") if lockstep is None else lockstep,
                             speed=config.getoption("--tiltquad-speed") if speed is None else speed,
                             system_id=system_id, record=record, extra_args=extra_args,
                             rt_priority=config.getoption("--tiltquad-rt-priority") if rt_priority is None
                             else rt_priority,
                             max_speed=config.getoption("--tiltquad-lockstep-max-speed") if max_speed is None
                             else max_speed)
        started.append(vehicle)
        return vehicle

    yield start
    for vehicle in started:
        vehicle.stop()
    report = request.node.stash.get(_STASH_CALL, None)
    failed = report is not None and report.failed
    for vehicle in started:
        if failed or config.getoption("--tiltquad-keep-recordings"):
            config.stash[_KEPT].append((request.node.nodeid, vehicle.recording_path, vehicle.log_path))
        else:
            for path in (vehicle.recording_path, vehicle.log_path):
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
