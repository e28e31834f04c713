"""The benchmark's real-time figures (`tiltquad bench`): `tiltquad sim` in real time as a process
with a pymavlink ground station beside it, the machine's own lateness as its control, the start
to the first HEARTBEAT, and the time to compile every kernel from an empty cache.

realtime_*   `tiltquad sim` at 1 kHz for --realtime-s while a ground station streams the square's
             position setpoints at 50 Hz and telemetry goes out on both links: each tick's
             lateness behind its slot (p50, p99, max [us]) and overruns (ticks started after
             the next slot had begun). The loop runs under SCHED_FIFO (--rt-priority, as
             ArduPilot's Linux main loop), alone on --loop-cpu, which a spinner under SCHED_IDLE
             keeps from idling (`tiltquad sim --idle-poll`). Run as `python -m tools.bench_realtime
             --sim-child` (sim_child_command), which records the pacer's lateness samples: the only
             difference.
machine_*    the control, at the same time in a process of its own: a loop that only sleeps to
             its next slot (every 997 us, so that its wakes drift across the loop's slots), on the
             loop's CPU one SCHED_FIFO priority above it. Its overruns are the host's stalls;
             machine_steal_ms is the hypervisor's steal time on that CPU meanwhile.
command_ack_* COMMAND_LONG (GET_MESSAGE_INTERVAL) to COMMAND_ACK round trip, four a second.
startup_to_heartbeat_s  from starting `tiltquad sim` to its first HEARTBEAT (median of starts;
             the kernels in the cache, the bytecode compiled as for an installed package).
compile_s    `tiltquad compile` into an empty cache (NUMBA_CACHE_DIR): every kernel built.
rss_mb       the largest resident memory of the real-time `tiltquad sim` process.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

import gcs_bridge  # noqa: F401  (MAVLink 2 before pymavlink is imported)
from tools.ports import free_port, free_ports

SETPOINT_HZ = 50
COMMAND_PROBE_HZ = 4
SQUARE_LIFT_M = 1.5
SQUARE_VERTEX_S = 6.0
_PROBE_PERIOD_US = 997
_MAV_CMD_GET_MESSAGE_INTERVAL = 510
_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_DO_SET_MODE = 176
_PX4_OFFBOARD = 6
_POSITION_AND_YAW_ONLY = 0x9F8         # SET_POSITION_TARGET_LOCAL_NED type_mask: x, y, z, yaw


def square_vertices() -> list[tuple[np.ndarray, np.ndarray]]:
    """The paper's square V1..V5 (position [m; W], attitude q_WB), lifted SQUARE_LIFT_M."""
    from controller.rotations import euler_rpy_to_rot, rot_to_quat
    from controller.trajectories import PAPER_SIM2_VERTICES
    return [(np.array(p) + [0.0, 0.0, SQUARE_LIFT_M], rot_to_quat(euler_rpy_to_rot(*eta)))
            for p, eta in PAPER_SIM2_VERTICES]



def loop_options(cpu: int | None, idle_poll: bool) -> list[str]:
    """`tiltquad sim`'s options for a loop alone on `cpu` (None: anywhere), kept from idling if idle_poll."""
    if cpu is None:
        return []
    return ["--loop-cpu", str(cpu), *(["--idle-poll"] if idle_poll else [])]


def _sim_command(ports: tuple[int, int, int, int], zenoh_port: int, *extra: str) -> list[str]:
    gcs, gcs_remote, api, api_remote = ports
    return ["sim", "--gcs-port", str(gcs), "--gcs-remote-port", str(gcs_remote), "--api-port", str(api),
            "--api-remote-port", str(api_remote), "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}",
            "--status-interval", "0", *extra]


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


class _GroundStation:
    """A pymavlink ground station on the API link: heartbeats, a setpoint stream, commands."""

    def __init__(self, listen_port: int) -> None:
        from pymavlink import mavutil
        self.mav = mavutil.mavlink_connection(f"udpin:127.0.0.1:{listen_port}", source_system=255,
                                              source_component=190)
        self.sock = self.mav.port
        self.vertices = square_vertices()
        self.acks_ms: list[float] = []
        self.lost_acks = 0
        self.vehicle: tuple[int, int] | None = None
        self._pending: tuple[int, float] | None = None
        self._acked: dict[int, int] = {}

    def run(self, duration_s: float, deadline_s: float) -> None:
        mav = self.mav.mav
        clock = time.perf_counter
        start = clock()
        while self.vehicle is None:
            if clock() - start > deadline_s:
                raise RuntimeError("no HEARTBEAT from the vehicle")
            self._receive(0.1)
        t0 = clock()
        next_sp = next_hb = t0
        next_probe = t0 + 1.0
        phase = "stream"
        while clock() - t0 < duration_s:
            now = clock()
            if now >= next_hb:
                mav.heartbeat_send(6, 8, 0, 0, 4)          # a GCS, MAV_AUTOPILOT_INVALID, active
                next_hb += 1.0
            if now >= next_sp:
                self._send_setpoint(now - t0)
                next_sp += 1.0 / SETPOINT_HZ
            if phase == "stream" and now - t0 > 0.3:
                self._command(_MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                phase = "arming"
            elif phase == "arming" and self._acked.pop(_MAV_CMD_COMPONENT_ARM_DISARM, None) is not None:
                self._command(_MAV_CMD_DO_SET_MODE, 1.0, _PX4_OFFBOARD)
                phase = "mode"
            elif phase == "mode" and self._acked.pop(_MAV_CMD_DO_SET_MODE, None) is not None:
                phase = "flying"
            elif phase == "flying" and now >= next_probe:
                if self._pending is not None:
                    self.lost_acks += 1
                self._pending = (_MAV_CMD_GET_MESSAGE_INTERVAL, clock())
                self._command(_MAV_CMD_GET_MESSAGE_INTERVAL, 30.0)     # ATTITUDE's interval
                next_probe += 1.0 / COMMAND_PROBE_HZ
            self._receive(max(0.0, min(next_sp, next_hb, next_probe) - clock()))

    def _command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.mav.command_long_send(self.vehicle[0], self.vehicle[1], command, 0, *p)

    def _send_setpoint(self, t_s: float) -> None:
        p, q = self.vertices[min(int(t_s // SQUARE_VERTEX_S), len(self.vertices) - 1)]
        w, x, y, z = q
        yaw_w = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        if self.vehicle is not None:
            self.mav.mav.set_position_target_local_ned_send(0, self.vehicle[0], self.vehicle[1], 1,
                                                            _POSITION_AND_YAW_ONLY, p[0], -p[1], -p[2], 0.0, 0.0,
                                                            0.0, 0.0, 0.0, 0.0, -yaw_w, 0.0)

    def _receive(self, timeout_s: float) -> None:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return
        while True:
            msg = self.mav.recv_msg()
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "HEARTBEAT" and self.vehicle is None and msg.get_srcComponent() == 1:
                self.vehicle = (msg.get_srcSystem(), msg.get_srcComponent())
            elif kind == "COMMAND_ACK":
                if self._pending is not None and msg.command == self._pending[0]:
                    self.acks_ms.append((time.perf_counter() - self._pending[1]) * 1e3)
                    self._pending = None
                else:
                    self._acked[msg.command] = msg.result

    def close(self) -> None:
        self.mav.close()


def measure_realtime(realtime_s: float, rt_priority: int, cpu: int | None = None, idle_poll: bool = False) -> dict:
    """The real-time figures: lateness and overruns, command round trips, resident memory;
    idle_poll: `tiltquad sim --idle-poll` (with a cpu only)."""
    ports = tuple(free_ports(4))
    with tempfile.TemporaryDirectory() as tmp:
        result_path = Path(tmp) / "realtime.json"
        gcs = _GroundStation(ports[3])
        warmup_s = 2.0
        cmd = sim_child_command(result_path, _sim_command(
            ports, free_port("tcp"), "--duration", f"{realtime_s + warmup_s:g}", "--rt-priority", str(rt_priority),
            *loop_options(cpu, idle_poll)))
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        probe_path = Path(tmp) / "machine.json"
        probe = subprocess.Popen([sys.executable, "-m", "tools.bench_realtime", "--stall-probe", str(probe_path), "--",
                                  f"{realtime_s + warmup_s:g}", str(rt_priority), str(-1 if cpu is None else cpu)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        rss = []
        # The ground station off the loop's CPU, as it is on another computer for a vehicle
        # (after the two processes above were started: they inherit this thread's CPUs).
        allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
        if cpu is not None and allowed - {cpu}:
            os.sched_setaffinity(0, allowed - {cpu})
        try:
            sampler_stop = [False]

            def sample_rss() -> None:
                while not sampler_stop[0] and proc.poll() is None:
                    rss.append(_rss_mb(proc.pid))
                    time.sleep(0.5)
            import threading
            sampler = threading.Thread(target=sample_rss, daemon=True)
            sampler.start()
            gcs.run(realtime_s + warmup_s - 0.5, deadline_s=30.0)
            sampler_stop[0] = True
            _, err = proc.communicate(timeout=30.0)
            _, probe_err = probe.communicate(timeout=30.0)
        finally:
            if allowed:
                os.sched_setaffinity(0, allowed)
            gcs.close()
            for p in (proc, probe):
                if p.poll() is None:
                    p.kill()
                    p.communicate()
        if proc.returncode != 0 or not result_path.exists():
            raise RuntimeError(f"the real-time sim failed ({proc.returncode}): {err[-2000:]}")
        if probe.returncode != 0 or not probe_path.exists():
            raise RuntimeError(f"the stall probe failed ({probe.returncode}): {probe_err[-2000:]}")
        child = json.loads(result_path.read_text())
        machine = json.loads(probe_path.read_text())
    acks = np.asarray(gcs.acks_ms)
    return {
        "realtime_lateness_p50_us": child["lateness_p50_us"], "realtime_lateness_p99_us": child["lateness_p99_us"],
        "realtime_lateness_max_us": child["lateness_max_us"], "realtime_overruns": child["overruns"],
        "realtime_ticks": child["ticks"], "realtime_late_ticks": child["late_ticks"],
        "realtime_rt_priority": child["rt_priority"], "realtime_loop_cpu": child["loop_cpu"],
        "realtime_idle_poll": child["idle_poll"],
        "command_ack_p50_ms": float(np.median(acks)) if acks.size else math.nan,
        "command_ack_p99_ms": float(np.percentile(acks, 99)) if acks.size else math.nan,
        "command_acks": int(acks.size), "command_acks_lost": gcs.lost_acks,
        "rss_mb": float(np.nanmax(rss)) if rss else math.nan,
        **machine,
    }


def _stall_probe(result_path: str, duration_s: float, rt_priority: int, cpu: int) -> int:
    """The control of the real-time run, beside it: a loop that only sleeps to its next slot
    (with the emulator's timer slack), every _PROBE_PERIOD_US for duration_s, on the loop's CPU
    (-1: any) one priority above the loop's (at most 99; 0: normal scheduling, as the loop).
    How late it wakes is that processor's own lateness; its overruns are the host's stalls
    longer than a tick of the loop."""
    from firmware_sim.pacing import RT_PRIORITY_RANGE, fine_timer_slack, realtime_priority
    from firmware_sim.params import ParameterTable

    loop_tick_us = 1e6 / ParameterTable()["SYS_LOOP_HZ"]     # the real-time run's, by default
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    priority = min(rt_priority + 1, RT_PRIORITY_RANGE[1]) if rt_priority else 0
    period_ns = _PROBE_PERIOD_US * 1000
    lateness_us = np.empty(int(duration_s * 1e9 // period_ns))
    steal_at_start_ms = steal_ms(cpu)
    with realtime_priority(priority) as granted, fine_timer_slack():
        start_ns = time.monotonic_ns()
        for k in range(lateness_us.size):
            slot_ns = start_ns + (k + 1) * period_ns
            wait_ns = slot_ns - time.monotonic_ns()
            if wait_ns > 0:
                time.sleep(wait_ns * 1e-9)
            lateness_us[k] = (time.monotonic_ns() - slot_ns) * 1e-3
    Path(result_path).write_text(json.dumps({
        "machine_lateness_p99_us": float(np.percentile(lateness_us, 99)),
        "machine_lateness_max_us": float(lateness_us.max()),
        "machine_overruns": int(np.count_nonzero(lateness_us > loop_tick_us)),
        "machine_rt_priority": priority if granted else 0,
        "machine_loop_cpu": cpu,
        "machine_steal_ms": steal_ms(cpu) - steal_at_start_ms,
    }))
    return 0


def steal_ms(cpu: int = -1) -> float:
    """The time the hypervisor has run something else on CPU `cpu` (-1: on all of them,
    summed) since boot [ms; in clock ticks, 10 ms here]: Linux's steal time in /proc/stat. NaN
    where there is none."""
    label = "cpu" if cpu < 0 else f"cpu{cpu}"
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            fields = line.split()
            if fields and fields[0] == label:
                return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        pass
    return math.nan


def sim_child_command(result_path: Path, argv: list[str], measure_after_s: float = 0.0) -> list[str]:
    """The command that runs `tiltquad argv` (a `sim` command line) as _sim_child: its ticks from
    measure_after_s [s of wall time] on measured, written to result_path."""
    return [sys.executable, "-m", "tools.bench_realtime", "--sim-child", str(result_path), f"{measure_after_s:g}",
            "--", *argv]


def _sim_child(result_path: str, measure_after_s: float, sim_argv: list[str]) -> int:
    """`tiltquad sim` with its pacer keeping every tick's lateness, written to result_path at the end:
    of the ticks from measure_after_s on, how many ran, how late (p50, p99, max), how many were late
    or overran; and how many of its vehicles were armed and in the air at the end."""
    from firmware_sim import pacing
    from tools import cli, sim

    pacers: list[pacing.RealtimePacer] = []
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    loop_cpus: list[set[int]] = []
    spinners: list[int | None] = []

    class RecordingPacer(pacing.RealtimePacer):
        def __init__(self, vehicle, **kwargs) -> None:
            super().__init__(vehicle, keep_lateness=4_000_000, **kwargs)
            pacers.append(self)

        def run(self, stop, max_ticks=None) -> None:
            loop_cpus.append(os.sched_getaffinity(0) if allowed else set())
            super().run(stop, max_ticks)

    @contextmanager
    def recording_idle_poll(cpu):
        with pacing.idle_poll(cpu) as spinner:
            spinners.append(spinner)
            yield spinner

    sim.RealtimePacer = RecordingPacer
    sim.idle_poll = recording_idle_poll
    code = cli.main(sim_argv)
    pacer = pacers[0]
    fleet = pacer.vehicle
    lateness = pacer.lateness_us[int(round(measure_after_s * pacer.speed * fleet.tick_hz)):]
    Path(result_path).write_text(json.dumps({
        "ticks": int(lateness.size), "lateness_p50_us": float(np.median(lateness)),
        "lateness_p99_us": float(np.percentile(lateness, 99)), "lateness_max_us": float(lateness.max()),
        "overruns": int(np.count_nonzero(lateness > pacer.period_us)),
        "late_ticks": int(np.count_nonzero(lateness > pacer.late_threshold_us)),
        "rt_priority": pacer.rt_priority if pacer.rt_priority_granted else 0,
        "loop_cpu": min(loop_cpus[0]) if len(loop_cpus[0]) == 1 < len(allowed) else -1,
        "idle_poll": bool(spinners) and spinners[0] is not None,
        "vehicles": len(fleet), "armed": sum(v.armed for v in fleet.vehicles),
        "in_air": sum(v.in_air for v in fleet.vehicles),
    }))
    return code


def measure_startup(starts: int) -> dict:
    """From starting `tiltquad sim` to the first HEARTBEAT on its GCS link (median of starts),
    with the packages' bytecode compiled (compile_bytecode)."""
    from pymavlink.dialects.v20 import common as mavlink

    compile_bytecode()
    script = Path(sys.executable).with_name("tiltquad")
    base = [str(script)] if script.exists() else [sys.executable, "-m", "tools.cli"]
    times = []
    for _ in range(max(1, starts)):
        ports = free_ports(4)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
            listener.bind(("127.0.0.1", ports[1]))
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            t0 = time.perf_counter()
            proc = subprocess.Popen(base + _sim_command(tuple(ports), free_port("tcp")),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                elapsed = math.nan
                while time.perf_counter() - t0 < 30.0 and math.isnan(elapsed):
                    ready, _, _ = select.select([listener], [], [], 0.5)
                    if not ready:
                        continue
                    data = listener.recv(65535)
                    for msg in parser.parse_buffer(data) or []:
                        if msg.get_type() == "HEARTBEAT":
                            elapsed = time.perf_counter() - t0
                            break
            finally:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        times.append(elapsed)
    return {"startup_to_heartbeat_s": float(np.median(times))}


def compile_bytecode() -> None:
    """The packages' bytecode in their __pycache__, as Python keeps it for an installed package
    (pip compiles it at install; an editable install writes it on the first import, unless
    PYTHONDONTWRITEBYTECODE is set, and then every start compiles 12,000 lines: 0.1-0.15 s).
    Up-to-date files are left as they are."""
    import compileall

    root = Path(__file__).resolve().parents[1]
    for package in ("controller", "firmware_sim", "gcs_bridge", "tools"):
        compileall.compile_dir(root / package, quiet=1)


# ----------------------------------------------------------------------------- report


def measure_compile() -> dict:
    """compile_s: `tiltquad compile` into an empty numba cache, in a process of its own."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "tools.cli", "compile"], env=env, check=True,
                       stdout=subprocess.DEVNULL)
        return {"compile_s": time.perf_counter() - t0}


if __name__ == "__main__":
    argv = sys.argv[1:]
    if len(argv) >= 4 and argv[0] == "--sim-child" and argv[3] == "--":
        sys.exit(_sim_child(argv[1], float(argv[2]), argv[4:]))
    if len(argv) == 6 and argv[0] == "--stall-probe" and argv[2] == "--":
        sys.exit(_stall_probe(argv[1], float(argv[3]), int(argv[4]), int(argv[5])))
    sys.exit("usage: python -m tools.bench_realtime --sim-child RESULT_JSON MEASURE_AFTER_S -- sim [sim options]\n"
             "       python -m tools.bench_realtime --stall-probe RESULT_JSON -- DURATION_S RT_PRIORITY LOOP_CPU")
