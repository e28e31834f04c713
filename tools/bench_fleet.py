"""The benchmark's fleet figures (`tiltquad bench`): many vehicles in one process.

fleet_realtime_vehicles  the largest N for which `tiltquad sim --count N` keeps its 1 kHz loop
             in real time for --fleet-realtime-s: at most FLEET_LATE_FRACTION_MAX of the ticks
             late (more than the pacer's 500 us behind their slot) and the p99 lateness below
             FLEET_LATENESS_P99_MAX_US, with every vehicle armed, taken off and hovering, both
             links of each streaming PX4's default rates to a ground station (this process, off
             the loop's CPU) and zenoh publishing. N goes up in steps of --fleet-step until a run
             fails (or --fleet-max); the loop is scheduled as the single real-time run's.
fleet_realtime   each run of that search, by N: ticks, late fraction, lateness p50/p99/max [us],
             overruns, and how many vehicles were in the air at the end (all, or the run failed).
fleet_lockstep_vehicle_s_per_s  by N (FLEET_LOCKSTEP_COUNTS): N vehicles stepped as `tiltquad
             sim --count N --lockstep` steps them (links to sinks, zenoh to a subscriber), each
             flying the paper's square from the air: simulated vehicle-seconds per wall second.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import subprocess
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import gcs_bridge  # noqa: F401  (MAVLink 2 before pymavlink is imported)
from tools.ports import free_port, free_port_run

FLEET_LOCKSTEP_COUNTS = (1, 10, 100)
FLEET_LATE_FRACTION_MAX = 0.01
FLEET_LATENESS_P99_MAX_US = 500.0
PAPER_LIFT_M = 5.0
_COMMAND_RETRY_S = 0.5
_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_NAV_TAKEOFF = 22


def _paper_fleet(count: int):
    """`count` vehicles on the default grid, each flying the paper's square from the air."""
    from controller.trajectories import paper_simulation_2
    from tools import fleet

    trajectory = paper_simulation_2().lifted(PAPER_LIFT_M)
    vehicles = fleet.make_vehicles(0, {}, fleet.grid_positions(count))
    for vehicle in vehicles:
        vehicle.fly_trajectory(trajectory)
    return vehicles


def _lockstep_rig(stack: ExitStack, count: int):
    """The flying fleet with its links to sinks and zenoh to a subscriber, as `tiltquad sim
    --count N --lockstep` wires it. Returns (links, subscriber)."""
    from gcs_bridge.sitl import SitlPorts
    from gcs_bridge.zenoh_bus.session import open_session, session_config, subscribe
    from tools import fleet
    from tools.sim import lockstep_poll_hz

    gcs_remote, api_remote = free_port(), free_port_run(count)
    for port in (gcs_remote, *range(api_remote, api_remote + count)):
        sink = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
        sink.bind(("127.0.0.1", port))
    links = stack.enter_context(fleet.FleetLinks(_paper_fleet(count), SitlPorts(0, gcs_remote, 0, api_remote),
                                                 lockstep=True))
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    links.publish(open_session(session_config(listen=[endpoint], vehicle=True)))
    session = open_session(session_config(connect=[endpoint]))
    stack.callback(session.close)
    subscriber = subscribe(session, "tiltquad/**")
    deadline = time.monotonic() + 10.0
    while not all(p.matching("truth") for p in links.publishers) and time.monotonic() < deadline:
        time.sleep(0.01)
    links.attach(lockstep_poll_hz(links.fleet.tick_hz))
    return links, subscriber


def measure_fleet_lockstep(counts: tuple[int, ...], flight_s: float, cpu: int | None = None) -> dict:
    """fleet_lockstep_vehicle_s_per_s: {str(N): simulated vehicle-seconds per wall second}."""
    from firmware_sim.pacing import frozen_heap, loop_cpu, run_lockstep_until
    from gcs_bridge.zenoh_bus.session import check_received
    from tools.sim import LOCKSTEP_BATCH_TICKS

    rates = {}
    for count in counts:
        with ExitStack() as stack:
            links, subscriber = _lockstep_rig(stack, count)
            stack.enter_context(frozen_heap())
            stack.enter_context(loop_cpu(cpu))
            f = links.fleet
            end_us = f.time_us + int(round(flight_s * 1e6))
            t0 = time.perf_counter()
            run_lockstep_until(f, lambda: False, 0.0, LOCKSTEP_BATCH_TICKS, end_us=end_us)
            rates[str(count)] = count * flight_s / (time.perf_counter() - t0)
            check_received(subscriber)
    return {"fleet_lockstep_vehicle_s_per_s": rates}


class _FleetGroundStation:
    """One ground station for a whole fleet: the GCS link's port (drained), and each vehicle's
    API link: heartbeats at 1 Hz, arm and take off, then its telemetry drained unread."""

    def __init__(self, count: int, first_system_id: int, gcs_remote: int, api_remote: int, api_local: int) -> None:
        from gcs_bridge.codec import mavlink

        self._mavlink = mavlink
        self.count = count
        self.system_ids = [first_system_id + k for k in range(count)]
        self.vehicle_addresses = [("127.0.0.1", api_local + k) for k in range(count)]
        self.gcs = self._bind(gcs_remote)
        self.api = [self._bind(api_remote + k) for k in range(count)]
        self._index = {sock: k for k, sock in enumerate(self.api)}
        self._parsers = [self._parser() for _ in range(count)]
        self._encoder = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.heard = [False] * count
        self.step = [0] * count                 # 0: arm, 1: take off, 2: flying
        self.telemetry_bytes = 0

    @staticmethod
    def _bind(port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind(("127.0.0.1", port))
        sock.setblocking(False)
        return sock

    def _parser(self):
        parser = self._mavlink.MAVLink(None)
        parser.robust_parsing = True
        return parser

    def _send(self, k: int, msg) -> None:
        self.api[k].sendto(msg.pack(self._encoder), self.vehicle_addresses[k])

    def _command(self, k: int, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send(k, self._mavlink.MAVLink_command_long_message(self.system_ids[k], 1, command, 0, *p))

    def run(self, duration_s: float, deadline_s: float) -> None:
        """For duration_s: heartbeats, every vehicle armed and taken off (commands resent until
        acknowledged); RuntimeError if a vehicle is not flying by deadline_s."""
        start = time.monotonic()
        next_heartbeat = next_retry = start
        sockets = [self.gcs, *self.api]
        while time.monotonic() - start < duration_s:
            now = time.monotonic()
            if now >= next_heartbeat:
                next_heartbeat += 1.0
                for k in range(self.count):
                    self._send(k, self._mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            if now >= next_retry:
                next_retry = now + _COMMAND_RETRY_S
                for k in range(self.count):
                    if self.heard[k] and self.step[k] == 0:
                        self._command(k, _MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                    elif self.step[k] == 1:
                        self._command(k, _MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
                if now - start > deadline_s and min(self.step) < 2:
                    raise RuntimeError(f"{self.step.count(2)} of {self.count} vehicles took off in {deadline_s:g} s")
            ready, _, _ = select.select(sockets, [], [], max(0.0, min(next_heartbeat, next_retry) - time.monotonic()))
            for sock in ready:
                self._receive(sock)

    def _receive(self, sock: socket.socket) -> None:
        k = self._index.get(sock)              # None: the GCS link's port
        while True:
            try:
                data = sock.recv(65535)
            except BlockingIOError:
                return
            self.telemetry_bytes += len(data)
            if k is None or self.step[k] == 2:
                continue
            for msg in self._parsers[k].parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT":
                    self.heard[k] = True
                elif msg.get_type() == "COMMAND_ACK" and msg.result == 0:
                    if (self.step[k], msg.command) in ((0, _MAV_CMD_COMPONENT_ARM_DISARM), (1, _MAV_CMD_NAV_TAKEOFF)):
                        self.step[k] += 1
                        if self.step[k] == 1:     # take off at once, not at the next retry
                            self._command(k, _MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    def close(self) -> None:
        for sock in (self.gcs, *self.api):
            sock.close()


def measure_fleet_realtime_run(count: int, realtime_s: float, rt_priority: int, cpu: int | None,
                               idle_poll: bool) -> dict:
    """One real-time run of `tiltquad sim --count count`: its lateness figures and whether it kept up."""
    from tools.bench_realtime import loop_options, sim_child_command

    takeoff_s = 5.0 + 0.1 * count                  # heartbeats, arming and take-off, before the measured time
    gcs_remote, api_remote, api_local, gcs_local = (free_port_run(n) for n in (1, count, count, count))
    with tempfile.TemporaryDirectory() as tmp:
        result_path = Path(tmp) / "fleet.json"
        cmd = sim_child_command(result_path, [
            "sim", "--count", str(count), "--gcs-port", str(gcs_local), "--gcs-remote-port", str(gcs_remote),
            "--api-port", str(api_local), "--api-remote-port", str(api_remote), "--zenoh-listen",
            f"tcp/127.0.0.1:{free_port('tcp')}", "--status-interval", "0", "--duration", f"{takeoff_s + realtime_s:g}",
            "--rt-priority", str(rt_priority), *loop_options(cpu, idle_poll)], measure_after_s=takeoff_s)
        gcs = _FleetGroundStation(count, 1, gcs_remote, api_remote, api_local)
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
        if cpu is not None and allowed - {cpu}:
            os.sched_setaffinity(0, allowed - {cpu})     # the ground station off the loop's CPU
        failure, output = "", ""
        try:
            gcs.run(takeoff_s + realtime_s - 0.5, deadline_s=takeoff_s)
            output = proc.communicate(timeout=60.0)[0]
        except RuntimeError as exc:         # not flying in time: what the fleet said tells why
            failure = f"{exc}; "
        finally:
            if allowed:
                os.sched_setaffinity(0, allowed)
            gcs.close()
            if proc.poll() is None:
                proc.kill()
            if not proc.stdout.closed:          # not yet read: it ended early, or was killed
                output = proc.communicate()[0]
        if failure or proc.returncode != 0 or not result_path.exists():
            raise RuntimeError(f"the real-time fleet failed ({failure}exit {proc.returncode}): {output[-2000:]}")
        child = json.loads(result_path.read_text())
    late_fraction = child["late_ticks"] / max(child["ticks"], 1)
    return {"ticks": child["ticks"], "late_fraction": late_fraction, "lateness_p50_us": child["lateness_p50_us"],
            "lateness_p99_us": child["lateness_p99_us"], "lateness_max_us": child["lateness_max_us"],
            "overruns": child["overruns"], "in_air": child["in_air"],
            "kept_up": bool(late_fraction <= FLEET_LATE_FRACTION_MAX
                            and child["lateness_p99_us"] < FLEET_LATENESS_P99_MAX_US and child["in_air"] == count)}


def measure_fleet_realtime(step: int, max_count: int, realtime_s: float, rt_priority: int, cpu: int | None,
                           idle_poll: bool) -> dict:
    """fleet_realtime_vehicles (0 if not even `step` vehicles keep up) and the runs of the search."""
    runs, best = {}, 0
    for count in range(step, max_count + 1, step):
        runs[str(count)] = run = measure_fleet_realtime_run(count, realtime_s, rt_priority, cpu, idle_poll)
        if not run["kept_up"]:
            break
        best = count
    return {"fleet_realtime_vehicles": best, "fleet_realtime": runs}

