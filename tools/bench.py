"""`tiltquad bench`: the loop's speed, its real-time behaviour, command latency, start-up, memory.

Everything is measured in one run on this machine (JSON keys):
  lockstep_rtf          the headless loop of the paper (reference, controller, mixer, ESC and
                        servo models, full plant) at SYS_LOOP_HZ in lockstep over simulation 2,
                        logging every tick as `tiltquad paper` does: simulated s per wall s;
  lockstep_rtf_links    the firmware (Vehicle: vehicle logic, the live reference, the same loop)
                        flying the paper's square in OFFBOARD (position and attitude setpoints at
                        50 Hz, lifted 1.5 m off the ground) in lockstep, with MAVLink telemetry
                        on both PX4 SITL links at their default rates going out over UDP, and
                        zenoh publishing at the ZN_RATE_* defaults with a subscriber attached;
                        stepped as `tiltquad sim --lockstep --loop-cpu N` steps (its batches,
                        its sockets read at tools.sim.LOCKSTEP_POLL_HZ, the links' bursts on
                        zenoh's ticks; the quiet ticks between run in one kernel call; the loop
                        alone on CPU --loop-cpu, zenoh's threads on the others);
  reference_rtf         the first --reference-s (10) s of the lockstep_rtf flight on the plain
                        numpy specification (fast=False): its tick costs the same all along
                        (0.214 over 10 s, 0.209 over all 35.6 s), and the whole flight took
                        three of the bench's minutes on a slow machine;
  speedup_vs_reference  lockstep_rtf / reference_rtf;
  tick_us               per stage, median and p99 [us]: the fused headless tick ("tick", over
                        blocks of 100 ticks), its stages called one by one ("reference",
                        "controller", "mixer", "actuators", "plant"; each includes one call from
                        Python), and from the lockstep_rtf_links flight stepped one tick at a
                        time, its sockets read after every tick as in real time, the whole
                        firmware tick ("vehicle_tick") and the tasks within it ("bridge",
                        "publishing");
  realtime_*            `tiltquad sim` in real time at 1 kHz as a process for --realtime-s,
                        while a pymavlink ground station streams position setpoints at 50 Hz
                        and telemetry goes out on both links: lateness of each tick's start
                        behind its slot (p50, p99, max [us]) and overruns (ticks started after
                        the next slot had begun), over every tick of the run. The loop runs
                        under SCHED_FIFO at --rt-priority (`tiltquad sim --rt-priority`, as
                        ArduPilot's Linux main loop) and alone on CPU --loop-cpu, which a
                        spinner under SCHED_IDLE keeps from idling between the ticks
                        (`tiltquad sim --idle-poll`; --no-idle-poll: without);
                        realtime_rt_priority is the priority it got (0: normal scheduling: not
                        permitted, or --rt-priority 0), realtime_loop_cpu the CPU it had to
                        itself (-1: none), realtime_idle_poll whether the spinner ran;
  machine_*             the control for realtime_*, at the same time in a process of its own: a
                        loop that only sleeps to its next slot (same timer slack), every 997 us,
                        on the CPU the loop has to itself (machine_loop_cpu; -1: as the
                        scheduler likes; the spinner, if on, keeps it awake for both), one
                        SCHED_FIFO priority above the loop, so that the loop's ticks never delay
                        it. Its lateness is that processor's (the loop busy-waits the last 0.2
                        ms and wakes less late); on a shared or virtual machine its overruns
                        (wakes more than 1 ms late) are the host's stalls, which realtime_*
                        meets as well. (Its period is not the loop's, so that its wakes drift
                        across the loop's slots instead of meeting them for the whole run.)
                        machine_steal_ms: how long the hypervisor ran something else on that
                        processor meanwhile (Linux's steal time; over all the CPUs when the loop
                        has none to itself);
  command_ack_p50_ms, command_ack_p99_ms   COMMAND_LONG (GET_MESSAGE_INTERVAL) to COMMAND_ACK
                        round trip over loopback, four a second during that run;
  startup_to_heartbeat_s  from starting `tiltquad sim` to its first HEARTBEAT (median of
                        --startups starts; the numba cache is warm: the lockstep runs above
                        compiled or loaded it first; the bytecode is compiled, as for an
                        installed package, whatever PYTHONDONTWRITEBYTECODE says);
  rss_mb                the largest resident memory of that real-time `tiltquad sim` process.
Lockstep figures are medians over --repeats runs: the machine may be shared. The real-time
process records its lateness with the pacer's own samples (RealtimePacer keep_lateness), run
as `python -m tools.bench --sim-child`; that is the only difference from `tiltquad sim`.
"""

from __future__ import annotations

import argparse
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
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from tools.ports import free_port, free_ports
import gcs_bridge  # noqa: F401  (MAVLink 2 before pymavlink is imported)

HELP = "measure the loop: lockstep speed, real-time lateness, command round trip, start-up, memory"

TARGETS: dict[str, tuple[str, float]] = {
    "lockstep_rtf": (">=", 100.0), "lockstep_rtf_links": (">=", 50.0),
    "realtime_lateness_p99_us": ("<=", 200.0), "realtime_lateness_max_us": ("<=", 2000.0),
    "realtime_overruns": ("<=", 0.0), "command_ack_p99_ms": ("<=", 2.0),
    "startup_to_heartbeat_s": ("<=", 1.0), "rss_mb": ("<=", 200.0),
}
SETPOINT_HZ = 50
COMMAND_PROBE_HZ = 4
SQUARE_LIFT_M = 1.5
SQUARE_VERTEX_S = 6.0
REFERENCE_S = 10.0
ARDUPILOT_LINUX_MAIN_PRIORITY = 12
_STAGE_BLOCK_TICKS = 100
_PROBE_PERIOD_US = 997
_MAV_CMD_GET_MESSAGE_INTERVAL = 510
_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_DO_SET_MODE = 176
_PX4_OFFBOARD = 6
_POSITION_AND_YAW_ONLY = 0x9F8         # SET_POSITION_TARGET_LOCAL_NED type_mask: x, y, z, yaw


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--repeats", type=int, default=5, help="lockstep runs per figure (median; default 5)")
    parser.add_argument("--flight-s", type=float, default=None,
                        help="simulated seconds of each lockstep flight (default: all of simulation 2)")
    parser.add_argument("--reference-s", type=float, default=REFERENCE_S,
                        help=f"simulated seconds of the specification's flight (default {REFERENCE_S:g}, "
                             "at most --flight-s)")
    parser.add_argument("--realtime-s", type=float, default=60.0, help="length of the real-time run [s]")
    parser.add_argument("--rt-priority", type=int, default=ARDUPILOT_LINUX_MAIN_PRIORITY, metavar="N",
                        help="SCHED_FIFO priority of the real-time runs' loop (0: normal scheduling; "
                             f"default {ARDUPILOT_LINUX_MAIN_PRIORITY}, ArduPilot's Linux main loop)")
    parser.add_argument("--loop-cpu", type=int, default=None, metavar="N",
                        help="the CPU the loops with links run alone on (`tiltquad sim --loop-cpu`; -1: none; "
                             "default: the last CPU this process may use, none if it may use only one)")
    parser.add_argument("--idle-poll", action=argparse.BooleanOptionalAction, default=True,
                        help="the real-time run's loop CPU kept from idling (`tiltquad sim --idle-poll`; "
                             "default: on, where the loop has a CPU)")
    parser.add_argument("--startups", type=int, default=3, help="starts timed for startup_to_heartbeat_s")


def bench_loop_cpu(requested: int | None) -> int | None:
    """The CPU the bench's loops run alone on: as requested (-1: none), else the last CPU this
    process may use if it may use two or more."""
    from firmware_sim.pacing import check_loop_cpu

    if requested is not None:
        return None if requested == -1 else check_loop_cpu(requested)
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return allowed[-1] if len(allowed) >= 2 else None


# ----------------------------------------------------------------------------- statistics

def _stats_us(samples_ns) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=float) * 1e-3
    if a.size == 0:
        return {"median": math.nan, "p99": math.nan}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


class _Timer:
    """Accumulates the time spent in wrapped callables, per tick."""

    def __init__(self) -> None:
        self.current_ns = 0

    def wrap(self, fn: Callable[[int], None]) -> Callable[[int], None]:
        clock = time.perf_counter_ns

        def timed(time_us: int) -> None:
            t0 = clock()
            fn(time_us)
            self.current_ns += clock() - t0
        return timed

    def take(self) -> int:
        value, self.current_ns = self.current_ns, 0
        return value


def _timed_tasks(vehicle, timer: _Timer | None, attach: Callable[[], object]):
    """Run attach() with every task and wakeup it registers on `vehicle` wrapped by `timer`
    (None: unwrapped)."""
    if timer is None:
        return attach()
    add_task, add_wakeup = vehicle.add_task, vehicle.add_wakeup
    vehicle.add_task = lambda rate_hz, fn: add_task(rate_hz, timer.wrap(fn))
    vehicle.add_wakeup = lambda due_us, fn: add_wakeup(due_us, timer.wrap(fn))
    try:
        return attach()
    finally:
        del vehicle.add_task, vehicle.add_wakeup


# ----------------------------------------------------------------------------- headless loop

def _paper_sim2():
    from controller.trajectory import paper_simulation_2
    return paper_simulation_2()


def measure_headless(flight_s: float | None, reference_s: float, repeats: int) -> dict:
    """lockstep_rtf, reference_rtf and the headless tick's stage costs."""
    from firmware_sim.params import ParameterTable
    from firmware_sim.trajectory_flight import fly_trajectory

    trajectory = _paper_sim2()
    flight_s = trajectory.duration_s if flight_s is None else min(flight_s, trajectory.duration_s)
    reference_s = min(reference_s, flight_s)
    params = ParameterTable()
    tick_s = 1.0 / params["SYS_LOOP_HZ"]
    fly_trajectory(trajectory, params, with_mixer=True, duration_s=0.01)      # compile or load the kernel
    walls = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fly_trajectory(trajectory, params, with_mixer=True, duration_s=flight_s)
        walls.append(time.perf_counter() - t0)
    ticks = int(round(flight_s / tick_s)) + 1
    lockstep_rtf = ticks * tick_s / float(np.median(walls))
    t0 = time.perf_counter()
    fly_trajectory(trajectory, params, fast=False, with_mixer=True, duration_s=reference_s)
    reference_rtf = (int(round(reference_s / tick_s)) + 1) * tick_s / (time.perf_counter() - t0)
    return {"lockstep_rtf": lockstep_rtf, "reference_rtf": reference_rtf,
            "speedup_vs_reference": lockstep_rtf / reference_rtf,
            "tick_us": _headless_stages(trajectory, params, flight_s)}


def _headless_stages(trajectory, params, flight_s: float) -> dict[str, dict[str, float]]:
    """The fused tick per block of ticks, then each stage of the same flight called on its own."""
    from controller import law_fast, trajectory_fast
    from controller.law import Gains
    from controller.rotations import rot_to_quat
    from controller.vehicle_model import SPIN_DIRECTION
    from firmware_sim import plant_fast, tick_fast
    from firmware_sim.actuators import EscBank, ServoBank
    from firmware_sim.mixer import Mixer
    from firmware_sim.plant import PlantState
    from firmware_sim.trajectory_flight import fly_trajectory

    clock = time.perf_counter_ns
    blocks = []
    n_blocks = max(1, int(flight_s / (_STAGE_BLOCK_TICKS * 1e-3)))
    for _ in range(min(n_blocks, 200)):
        t0 = clock()
        fly_trajectory(trajectory, params, with_mixer=True, duration_s=(_STAGE_BLOCK_TICKS - 1) * 1e-3,
                       log_every=_STAGE_BLOCK_TICKS)
        blocks.append((clock() - t0) / _STAGE_BLOCK_TICKS)
    out = {"tick": _stats_us(blocks)}

    model = params.vehicle_model()
    gains = Gains(*(params[n] for n in ("CTL_KP1", "CTL_KP2", "CTL_KP3", "CTL_KW1", "CTL_KW2", "CTL_KW3",
                                         "CTL_KH", "CTL_KH1", "CTL_KH2")))
    dt = 1.0 / params["SYS_LOOP_HZ"]
    esc, servo, mixer = EscBank(params), ServoBank(params), Mixer(params)
    esc.reset(SPIN_DIRECTION * model.rotor_speed_rest_radps)
    start = trajectory.sample(0.0)
    x = np.zeros(plant_fast.N_STATE)
    plant_fast.pack_state(PlantState(p_W_m=start.p_W_m.copy(), q_WB=rot_to_quat(start.R_WD)), x)
    traj, law_p = trajectory_fast.pack_trajectory(trajectory), law_fast.pack_params(model, gains)
    plant_p, cal = plant_fast.pack_params(params.plant_model()), tick_fast.pack_mixer(mixer)
    act, ff = tick_fast.pack_actuators(esc, servo, dt), tick_fast.pack_feedforward(model, dt)
    acc_fb = bool(params["CTL_ACC_FB"])
    law_x = np.concatenate([SPIN_DIRECTION * model.rotor_speed_rest_radps**2, np.zeros(4)])
    ref, meas, dist = np.zeros(law_fast.N_REF), np.zeros(law_fast.N_MEAS), np.zeros(law_fast.N_DIST)
    law_out, work = np.zeros(law_fast.N_OUT), np.zeros(law_fast.N_WORK)
    ctrl, cmd = np.zeros(tick_fast.N_CTRL), np.zeros(8)
    outputs, saturated = np.zeros(8, dtype=np.int64), np.zeros(8, dtype=bool)
    mix_speed, mix_tilt = np.zeros(4), np.zeros(4)
    u, x_new, aux, plant_work = (np.zeros(n) for n in (plant_fast.N_INPUTS, plant_fast.N_STATE, plant_fast.N_AUX,
                                                      plant_fast.N_WORK))
    samples: dict[str, list[int]] = {k: [] for k in ("reference", "controller", "mixer", "actuators", "plant")}
    for k in range(int(round(flight_s / dt)) + 1):
        t0 = clock()
        trajectory_fast.sample_trajectory(traj, k * dt, ref)
        t1 = clock()
        tick_fast.control_kernel(law_p, ff, acc_fb, False, x, ctrl, law_x, ref, meas, dist, law_out, work, cmd)
        t2 = clock()
        tick_fast.mixer_kernel(cal, cmd[:4], cmd[4:], outputs, saturated, mix_speed, mix_tilt)
        t3 = clock()
        tick_fast.actuators_kernel(act, esc.state, servo.state, mix_speed, mix_tilt, u)
        t4 = clock()
        plant_fast.step_kernel(plant_p, x, u, dt, False, False, x_new, aux, plant_work)
        t5 = clock()
        x[:] = x_new
        for name, a, b in (("reference", t0, t1), ("controller", t1, t2), ("mixer", t2, t3),
                           ("actuators", t3, t4), ("plant", t4, t5)):
            samples[name].append(b - a)
    out.update({name: _stats_us(v) for name, v in samples.items()})
    return out


# ----------------------------------------------------------------------------- firmware with links

def square_vertices() -> list[tuple[np.ndarray, np.ndarray]]:
    """The paper's square V1..V5 (position [m; W], attitude q_WB), lifted SQUARE_LIFT_M."""
    from controller.rotations import euler_rpy_to_rot, rot_to_quat
    from controller.trajectory import PAPER_SIM2_VERTICES
    return [(np.array(p) + [0.0, 0.0, SQUARE_LIFT_M], rot_to_quat(euler_rpy_to_rot(*eta)))
            for p, eta in PAPER_SIM2_VERTICES]


def fly_square_offboard(vehicle) -> None:
    """An offboard script inside the loop: arm, OFFBOARD, the square's setpoints at 50 Hz."""
    from firmware_sim.api import AttitudeSetpoint, FlightMode, PositionSetpoint
    setpoints = [(PositionSetpoint(position_W_m=p, position_valid=(True, True, True)), AttitudeSetpoint(q_WB=q))
                 for p, q in square_vertices()]
    every = vehicle.tick_hz * SQUARE_VERTEX_S

    def feed(time_us: int) -> None:
        position, attitude = setpoints[min(int(vehicle.tick_index // every), len(setpoints) - 1)]
        vehicle.set_position_setpoint(position)
        vehicle.set_attitude_setpoint(attitude)
        if vehicle.mode is not FlightMode.OFFBOARD:
            vehicle.set_mode(FlightMode.OFFBOARD)

    vehicle.arm()
    feed(0)
    vehicle.add_task(SETPOINT_HZ, feed)


def _links_rig(stack: ExitStack, lockstep: bool, bridge_timer: _Timer | None = None,
               publish_timer: _Timer | None = None):
    """A Vehicle with both PX4 SITL links on loopback UDP and a zenoh publisher with a
    subscriber, its tasks timed by the timers given, wired as `tiltquad sim` wires them:
    lockstep, sockets read at lockstep_poll_hz and bursts not spread; else as in real time.
    Returns (vehicle, subscriber)."""
    import zenoh

    from firmware_sim.params import ParameterTable
    from firmware_sim.vehicle import Vehicle
    from gcs_bridge.sitl import SitlPorts, sitl_bridge
    from gcs_bridge.zenoh_publisher import ZenohPublisher
    from tools import zenoh_config
    from tools.sim import lockstep_poll_hz

    vehicle = Vehicle(ParameterTable())
    gcs_sink, api_sink = (stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(2))
    for sink in (gcs_sink, api_sink):
        sink.bind(("127.0.0.1", 0))
    ports = SitlPorts(0, gcs_sink.getsockname()[1], 0, api_sink.getsockname()[1])
    bridge = stack.enter_context(sitl_bridge(vehicle, ports, link_clock_us=lambda: time.monotonic_ns() // 1000,
                                             spread_bursts=not lockstep))
    poll_hz = lockstep_poll_hz(vehicle.tick_hz) if lockstep else None
    _timed_tasks(vehicle, bridge_timer, lambda: bridge.attach(vehicle, poll_hz))
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    publisher = ZenohPublisher.open(zenoh_config.session_config(listen=[endpoint], vehicle=True), vehicle,
                                    link_stats=lambda: bridge.core.stats)
    stack.callback(publisher.close)
    subscriber_session = zenoh.open(zenoh_config.session_config(connect=[endpoint]))
    stack.callback(subscriber_session.close)
    subscriber = subscriber_session.declare_subscriber(f"tiltquad/{vehicle.system_id}/**",
                                                       zenoh.handlers.RingChannel(4096))
    deadline = time.monotonic() + 10.0
    while not publisher.matching("truth") and time.monotonic() < deadline:
        time.sleep(0.01)
    _timed_tasks(vehicle, publish_timer, publisher.attach)
    fly_square_offboard(vehicle)
    return vehicle, subscriber


def _check_received(subscriber) -> None:
    received = 0
    while subscriber.try_recv() is not None:
        received += 1
    if received == 0:
        raise RuntimeError("the zenoh subscriber received nothing")


def measure_links(flight_s: float | None, repeats: int, cpu: int | None = None) -> dict:
    """lockstep_rtf_links, stepped as `tiltquad sim --lockstep --loop-cpu cpu` steps; then the
    firmware tick's cost with the same links, stepped one tick at a time and polled after every
    tick as in real time. "loop_cpu": the CPU the loop had to itself (-1: none)."""
    from firmware_sim.pacing import loop_cpu, run_lockstep_until
    from tools.sim import LOCKSTEP_BATCH_TICKS

    flight_s = _paper_sim2().duration_s if flight_s is None else flight_s
    rtfs = []
    for _ in range(max(1, repeats)):
        with ExitStack() as stack:
            vehicle, subscriber = _links_rig(stack, lockstep=True)
            pinned = stack.enter_context(loop_cpu(cpu))
            start_us = vehicle.time_us
            end_us = start_us + int(round(flight_s * 1e6))
            t_start = time.perf_counter_ns()
            run_lockstep_until(vehicle, lambda: False, 0.0, LOCKSTEP_BATCH_TICKS, end_us=end_us)
            rtfs.append((vehicle.time_us - start_us) * 1e-6 / ((time.perf_counter_ns() - t_start) * 1e-9))
            _check_received(subscriber)
    with ExitStack() as stack:
        bridge_timer, publish_timer = _Timer(), _Timer()
        vehicle, subscriber = _links_rig(stack, False, bridge_timer, publish_timer)
        stack.enter_context(loop_cpu(cpu))
        n_ticks = int(round(flight_s * vehicle.tick_hz))
        per_tick, per_bridge, per_publish = (np.empty(n_ticks, dtype=np.int64) for _ in range(3))
        clock = time.perf_counter_ns
        step = vehicle.step
        for k in range(n_ticks):
            t0 = clock()
            step()
            per_tick[k] = clock() - t0
            per_bridge[k] = bridge_timer.take()
            per_publish[k] = publish_timer.take()
        _check_received(subscriber)
    return {"lockstep_rtf_links": float(np.median(rtfs)), "loop_cpu": cpu if pinned else -1,
            "tick_us": {"vehicle_tick": _stats_us(per_tick), "bridge": _stats_us(per_bridge),
                        "publishing": _stats_us(per_publish)}}


# ----------------------------------------------------------------------------- real time, as a process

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
        cmd = [sys.executable, "-m", "tools.bench", "--sim-child", str(result_path), "--",
               *_sim_command(ports, free_port("tcp"), "--duration", f"{realtime_s + warmup_s:g}",
                             "--rt-priority", str(rt_priority), *(() if cpu is None else ("--loop-cpu", str(cpu))),
                             *(("--idle-poll",) if idle_poll and cpu is not None else ()))]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        probe_path = Path(tmp) / "machine.json"
        probe = subprocess.Popen([sys.executable, "-m", "tools.bench", "--stall-probe", str(probe_path), "--",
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
    steal_at_start_ms = _steal_ms(cpu)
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
        "machine_steal_ms": _steal_ms(cpu) - steal_at_start_ms,
    }))
    return 0


def _steal_ms(cpu: int = -1) -> float:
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


def _sim_child(result_path: str, sim_argv: list[str]) -> int:
    """`tiltquad sim` with its pacer keeping every tick's lateness, written to result_path at the end."""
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
    lateness = pacer.lateness_us
    Path(result_path).write_text(json.dumps({
        "ticks": int(pacer.lateness_count), "lateness_p50_us": float(np.median(lateness)),
        "lateness_p99_us": float(np.percentile(lateness, 99)), "lateness_max_us": float(lateness.max()),
        "overruns": int(pacer.vehicle.counters["overruns"]), "late_ticks": int(pacer.vehicle.counters["late_ticks"]),
        "rt_priority": pacer.rt_priority if pacer.rt_priority_granted else 0,
        "loop_cpu": min(loop_cpus[0]) if len(loop_cpus[0]) == 1 < len(allowed) else -1,
        "idle_poll": bool(spinners) and spinners[0] is not None,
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

def targets_met(results: dict) -> dict[str, bool]:
    met = {}
    for key, (op, limit) in TARGETS.items():
        value = results.get(key, math.nan)
        met[key] = bool(value >= limit) if op == ">=" else bool(value <= limit)
    return met


def format_table(results: dict) -> str:
    rows = [("key", "value", "target", "met")]
    met = results["targets_met"]
    for key, value in results.items():
        if key in ("tick_us", "targets_met", "context"):
            continue
        target = " ".join((TARGETS[key][0], f"{TARGETS[key][1]:g}")) if key in TARGETS else ""
        rows.append((key, f"{value:.3g}" if isinstance(value, float) else str(value), target,
                     ("yes" if met[key] else "NO") if key in met else ""))
    for stage, s in results["tick_us"].items():
        rows.append((f"tick_us.{stage}", f"median {s['median']:.2f}  p99 {s['p99']:.2f}", "", ""))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    c = results["context"]
    lines.append(f"({c['cpus']} CPUs, load {c['load_1min']:.2f} at start; lockstep figures: median of "
                 f"{c['repeats']} runs; the loops with links alone on CPU {c['loop_cpu']} (-1: none); numba cache "
                 "warm and bytecode compiled before the start-up timing)")
    return "\n".join(lines)


def run_all(args: argparse.Namespace) -> dict:
    results: dict = {}
    load_at_start = os.getloadavg()[0]
    headless = measure_headless(args.flight_s, args.reference_s, args.repeats)
    tick_us = headless.pop("tick_us")
    cpu = bench_loop_cpu(args.loop_cpu)
    links = measure_links(args.flight_s, args.repeats, cpu)
    tick_us.update(links.pop("tick_us"))
    results.update(lockstep_rtf=headless["lockstep_rtf"], lockstep_rtf_links=links["lockstep_rtf_links"],
                   reference_rtf=headless["reference_rtf"], speedup_vs_reference=headless["speedup_vs_reference"])
    results.update(measure_realtime(args.realtime_s, args.rt_priority, cpu, args.idle_poll))
    results.update(measure_startup(args.startups))
    results["tick_us"] = tick_us
    results["targets_met"] = targets_met(results)
    results["context"] = {"cpus": os.cpu_count(), "load_1min": load_at_start, "repeats": args.repeats,
                          "loop_cpu": links["loop_cpu"]}
    return results


def run(args: argparse.Namespace) -> int:
    try:
        bench_loop_cpu(args.loop_cpu)
    except ValueError as exc:
        print(f"tiltquad bench: {exc}", file=sys.stderr)
        return 2
    results = run_all(args)
    print(json.dumps(results, indent=2) if args.json else format_table(results))
    return 0


if __name__ == "__main__":
    argv = sys.argv[1:]
    if len(argv) >= 3 and argv[0] == "--sim-child" and argv[2] == "--":
        sys.exit(_sim_child(argv[1], argv[3:]))
    if len(argv) == 6 and argv[0] == "--stall-probe" and argv[2] == "--":
        sys.exit(_stall_probe(argv[1], float(argv[3]), int(argv[4]), int(argv[5])))
    sys.exit("usage: python -m tools.bench --sim-child RESULT_JSON -- sim [sim options]\n"
             "       python -m tools.bench --stall-probe RESULT_JSON -- DURATION_S RT_PRIORITY LOOP_CPU")
