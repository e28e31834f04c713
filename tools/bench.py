"""`tiltquad bench`: the loop's speed, its real-time behaviour, command latency, start-up, memory.

Everything is measured in one run on this machine (JSON keys; `runs` in the JSON says what
each figure ran):
  lockstep_rtf          the vehicle (firmware_sim.vehicle: the board tick with its commander,
                        reference, law, mixer, ESC and servo models, the full plant, the sensors and
                        the estimator, as a default vehicle flies) flying the paper's square
                        (simulation 2, TRAJECTORY mode, from in the air) in lockstep, nothing
                        attached: simulated s per wall s, the median of --repeats runs;
  lockstep_rtf_links    the same flight with MAVLink on both PX4 SITL links (UDP on loopback, PX4's
                        default rates) and zenoh publishing at the ZN_RATE_* defaults with a
                        subscriber, stepped as `tiltquad sim --lockstep --loop-cpu N` steps;
  tick_us               median and p99 [us]: the board's compiled tick ("tick", in the runs of ticks
                        lockstep makes), and, from the links' flight stepped one tick at a time as
                        in real time, the whole vehicle tick ("vehicle_tick") and the links' and
                        zenoh's work in it, their sends at the step's end included ("bridge",
                        "publishing"); and each stage of the board's tick alone
                        (firmware_sim.board.run_stage: "reference", "law_mixer", "actuators",
                        "plant", "sensors", and "estimator", the sensors and estimator less the
                        sensors), on copies of the flying vehicle's state;
  the rest              tools.bench_realtime: realtime_*, machine_*, command_ack_*,
                        startup_to_heartbeat_s, compile_s, rss_mb; tools.bench_fleet:
                        fleet_realtime_vehicles, fleet_realtime, fleet_lockstep_vehicle_s_per_s.
`--markdown` writes the table of figures and targets to docs/performance.md (the README links it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Callable

import numpy as np

import gcs_bridge  # noqa: F401  (MAVLink 2 before pymavlink is imported)
from tools import bench_fleet, bench_realtime, compile as kernels
from tools.ports import free_port

HELP = "measure the loop: lockstep speed, real-time lateness, command round trip, start-up, memory"

TARGETS: dict[str, tuple[str, float]] = {
    "lockstep_rtf": (">=", 200.0), "lockstep_rtf_links": (">=", 100.0),
    "realtime_lateness_p99_us": ("<=", 200.0), "realtime_lateness_max_us": ("<=", 2000.0),
    "realtime_overruns": ("<=", 0.0), "command_ack_p99_ms": ("<=", 2.0),
    "startup_to_heartbeat_s": ("<=", 2.0), "rss_mb": ("<=", 200.0), "fleet_realtime_vehicles": (">=", 20.0),
}
RUNS = {
    "lockstep_rtf": "the vehicle's board tick (commander, reference, law, mixer, ESC/servo models, full plant, "
                    "sensors, estimator) flying the paper's square in lockstep, no links",
    "lockstep_rtf_links": "the same flight with MAVLink on both PX4 SITL links and zenoh publishing to a subscriber",
    "realtime_lateness_p99_us": "`tiltquad sim` in real time (SCHED_FIFO, its own CPU kept from idling), a pymavlink "
                                "ground station streaming setpoints at 50 Hz",
    "realtime_lateness_max_us": "the latest tick's start behind its slot in that run",
    "realtime_overruns": "ticks of that run that started after the next tick's slot had begun",
    "command_ack_p99_ms": "COMMAND_LONG to COMMAND_ACK round trip during that run",
    "startup_to_heartbeat_s": "`tiltquad sim` started, to its first HEARTBEAT, kernels cached",
    "compile_s": "`tiltquad compile` into an empty numba cache",
    "rss_mb": "the largest resident memory of the real-time `tiltquad sim`",
    "fleet_realtime_vehicles": "the most vehicles one `tiltquad sim --count N` keeps at 1 kHz in real time (<= 1 % of "
                               "the ticks over 500 us late, p99 lateness < 500 us), every vehicle hovering with both "
                               "links streaming PX4's default rates to a ground station and zenoh on; N in steps of "
                               "--fleet-step, the loop scheduled as the real-time run's",
    "fleet_realtime": "each N of that search: late ticks, lateness p50/p99/max, overruns, vehicles in the air",
    "fleet_lockstep_vehicle_s_per_s": "N vehicles stepped as `tiltquad sim --count N --lockstep` steps them, each "
                                      "flying the paper's square, links to sinks, zenoh to a subscriber: simulated "
                                      "vehicle-seconds per wall second",
}
ARDUPILOT_LINUX_MAIN_PRIORITY = 12
PAPER_LIFT_M = 5.0
MARKDOWN_PATH = Path(__file__).resolve().parents[1] / "docs" / "performance.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--markdown", action="store_true", help=f"also write the table to {MARKDOWN_PATH}")
    parser.add_argument("--repeats", type=int, default=5, help="lockstep runs per figure (median; default 5)")
    parser.add_argument("--flight-s", type=float, default=None,
                        help="simulated seconds of each lockstep flight (default: all of simulation 2)")
    parser.add_argument("--realtime-s", type=float, default=60.0, help="length of the real-time run [s]")
    parser.add_argument("--rt-priority", type=int, default=ARDUPILOT_LINUX_MAIN_PRIORITY, metavar="N",
                        help="SCHED_FIFO priority of the real-time run's loop (0: normal scheduling; "
                             f"default {ARDUPILOT_LINUX_MAIN_PRIORITY}, ArduPilot's Linux main loop)")
    parser.add_argument("--loop-cpu", type=int, default=None, metavar="N",
                        help="the CPU the loops with links run alone on (`tiltquad sim --loop-cpu`; -1: none; "
                             "default: the last CPU this process may use, none if it may use only one)")
    parser.add_argument("--idle-poll", action=argparse.BooleanOptionalAction, default=True,
                        help="the real-time run's loop CPU kept from idling (`tiltquad sim --idle-poll`; "
                             "default: on, where the loop has a CPU)")
    parser.add_argument("--startups", type=int, default=3, help="starts timed for startup_to_heartbeat_s")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                        help="time `tiltquad compile` into an empty cache (compile_s; about a minute)")
    fleet = parser.add_argument_group("fleets (tools.bench_fleet)")
    fleet.add_argument("--fleet", action=argparse.BooleanOptionalAction, default=True,
                       help="measure fleets in one process (fleet_*; several minutes)")
    fleet.add_argument("--fleet-realtime-s", type=float, default=60.0, help="length of each real-time fleet run [s]")
    fleet.add_argument("--fleet-step", type=int, default=10, metavar="N",
                       help="real-time fleets of N, 2N, ... vehicles until one falls behind (default 10)")
    fleet.add_argument("--fleet-max", type=int, default=200, metavar="N", help="the largest real-time fleet tried")
    fleet.add_argument("--fleet-counts", default=",".join(map(str, bench_fleet.FLEET_LOCKSTEP_COUNTS)), metavar="N,N",
                       help="lockstep fleets measured (default %(default)s)")
    fleet.add_argument("--fleet-flight-s", type=float, default=5.0,
                       help="simulated seconds of each lockstep fleet's flight (default 5)")


def bench_loop_cpu(requested: int | None) -> int | None:
    """The CPU the bench's loops run alone on: as requested (-1: none), else the last CPU this
    process may use if it may use two or more."""
    from firmware_sim.pacing import check_loop_cpu

    if requested is not None:
        return None if requested == -1 else check_loop_cpu(requested)
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return allowed[-1] if len(allowed) >= 2 else None


def _stats_us(samples_ns) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=float) * 1e-3
    if a.size == 0:
        return {"median": math.nan, "p99": math.nan}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


class _Timer:
    """Accumulates the time spent in wrapped callables, per tick."""

    def __init__(self) -> None:
        self.current_ns = 0

    def wrap(self, fn: Callable[..., None]) -> Callable[..., None]:
        clock = time.perf_counter_ns

        def timed(*args) -> None:
            t0 = clock()
            fn(*args)
            self.current_ns += clock() - t0
        return timed

    def take(self) -> int:
        value, self.current_ns = self.current_ns, 0
        return value


def _timed_tasks(vehicle, timer: _Timer | None, attach: Callable[[], object]):
    """Run attach() with every task, wakeup and step end it registers on `vehicle` wrapped by `timer`."""
    if timer is None:
        return attach()
    add_task, add_wakeup, add_step_end = vehicle.add_task, vehicle.add_wakeup, vehicle.add_step_end
    vehicle.add_task = lambda rate_hz, fn, phase_ticks=0: add_task(rate_hz, timer.wrap(fn), phase_ticks)
    vehicle.add_wakeup = lambda due_us, fn: add_wakeup(due_us, timer.wrap(fn))
    vehicle.add_step_end = lambda fn: add_step_end(timer.wrap(fn))
    try:
        return attach()
    finally:
        del vehicle.add_task, vehicle.add_wakeup, vehicle.add_step_end


def _flying_vehicle():
    """A vehicle flying the paper's square from in the air (TRAJECTORY), PAPER_LIFT_M up."""
    from controller.trajectories import paper_simulation_2
    from firmware_sim.vehicle import Vehicle

    vehicle = Vehicle()
    vehicle.fly_trajectory(paper_simulation_2().lifted(PAPER_LIFT_M))
    return vehicle


def _flight_s(flight_s: float | None) -> float:
    from controller.trajectories import paper_simulation_2
    return paper_simulation_2().duration_s if flight_s is None else flight_s


def measure_lockstep(flight_s: float | None, repeats: int) -> dict:
    """lockstep_rtf, and the board's tick per tick of its runs of ticks."""
    from firmware_sim import board
    from firmware_sim.pacing import frozen_heap, run_lockstep

    flight_s = _flight_s(flight_s)
    rtfs, tick_ns = [], []
    for _ in range(max(1, repeats)):
        vehicle = _flying_vehicle()
        with frozen_heap():                 # as `tiltquad sim` runs its loop
            t0 = time.perf_counter()
            run_lockstep(vehicle, flight_s)
            rtfs.append(flight_s / (time.perf_counter() - t0))
    vehicle = _flying_vehicle()
    run_ticks = board.run_ticks

    def timed(config, state, program, n_ticks):
        t0 = time.perf_counter_ns()
        done = run_ticks(config, state, program, n_ticks)
        if done:
            tick_ns.append((time.perf_counter_ns() - t0) / done)
        return done
    board.run_ticks = timed
    try:
        with frozen_heap():
            run_lockstep(vehicle, flight_s)
    finally:
        board.run_ticks = run_ticks
    return {"lockstep_rtf": float(np.median(rtfs)), "runs": rtfs,
            "tick_us": {"tick": _stats_us(tick_ns), **measure_stages()}}


STAGE_REPEATS, STAGE_CALLS = 30, 1000


def measure_stages() -> dict[str, dict[str, float]]:
    """Each stage of the board's tick alone, per call [us]: STAGE_REPEATS runs of STAGE_CALLS calls,
    each on a fresh copy of the state of a vehicle 5 s into the square."""
    from firmware_sim import board

    vehicle = _flying_vehicle()
    vehicle.step(5 * vehicle.tick_hz)
    config, program = board.Board(vehicle.params).config, vehicle.commander.reference.program   # its config
    per_call: dict[str, list[float]] = {}
    for index, name in enumerate(board.STAGES):
        samples = per_call[name] = []
        for _ in range(STAGE_REPEATS):
            state = vehicle.state.base.copy()           # the live record's 1-record array
            t0 = time.perf_counter_ns()
            board.run_stage(config, state, program, index, STAGE_CALLS)
            samples.append((time.perf_counter_ns() - t0) / STAGE_CALLS)
    both = per_call.pop("sensors_estimator")
    per_call["estimator"] = [total - alone for total, alone in zip(both, per_call["sensors"])]
    return {name: _stats_us(samples) for name, samples in per_call.items()}


def _links_rig(stack: ExitStack, lockstep: bool, bridge_timer: _Timer | None = None,
               publish_timer: _Timer | None = None):
    """The flying vehicle with both PX4 SITL links on loopback UDP and a zenoh publisher with a
    subscriber, wired as `tiltquad sim` wires them (lockstep: sockets read at lockstep_poll_hz,
    bursts not spread). Returns (vehicle, subscriber)."""
    from gcs_bridge.sitl import SitlPorts, sitl_bridge
    from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
    from gcs_bridge.zenoh_bus.schema import selector
    from gcs_bridge.zenoh_bus.session import open_session, session_config, subscribe
    from tools.sim import lockstep_poll_hz

    vehicle = _flying_vehicle()
    sinks = [stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(2)]
    for sink in sinks:
        sink.bind(("127.0.0.1", 0))
    ports = SitlPorts(0, sinks[0].getsockname()[1], 0, sinks[1].getsockname()[1])
    bridge = stack.enter_context(sitl_bridge(vehicle, ports, link_clock_us=lambda: time.monotonic_ns() // 1000,
                                             spread_bursts=not lockstep))
    poll_hz = lockstep_poll_hz(vehicle.tick_hz) if lockstep else None
    _timed_tasks(vehicle, bridge_timer, lambda: bridge.attach(vehicle, poll_hz))
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    publisher = ZenohPublisher.open(session_config(listen=[endpoint], vehicle=True), vehicle,
                                    link_stats=lambda: bridge.core.stats)
    stack.callback(publisher.close)
    session = open_session(session_config(connect=[endpoint]))
    stack.callback(session.close)
    subscriber = subscribe(session, selector(vehicle.system_id))
    deadline = time.monotonic() + 10.0
    while not publisher.matching("truth") and time.monotonic() < deadline:
        time.sleep(0.01)
    _timed_tasks(vehicle, publish_timer, publisher.attach)
    return vehicle, subscriber


def measure_links(flight_s: float | None, repeats: int, cpu: int | None = None) -> dict:
    """lockstep_rtf_links, stepped as `tiltquad sim --lockstep --loop-cpu cpu` steps; then the vehicle
    tick's cost with the same links, one tick at a time, polled after every tick as in real time."""
    from firmware_sim.pacing import frozen_heap, loop_cpu, run_lockstep_until
    from gcs_bridge.zenoh_bus.session import check_received
    from tools.sim import LOCKSTEP_BATCH_TICKS

    flight_s = _flight_s(flight_s)
    rtfs, pinned = [], False
    for _ in range(max(1, repeats)):
        with ExitStack() as stack:
            vehicle, subscriber = _links_rig(stack, lockstep=True)
            stack.enter_context(frozen_heap())
            pinned = stack.enter_context(loop_cpu(cpu))
            end_us = vehicle.time_us + int(round(flight_s * 1e6))
            t0 = time.perf_counter()
            run_lockstep_until(vehicle, lambda: False, 0.0, LOCKSTEP_BATCH_TICKS, end_us=end_us)
            rtfs.append(flight_s / (time.perf_counter() - t0))
            check_received(subscriber)
    with ExitStack() as stack:
        bridge_timer, publish_timer = _Timer(), _Timer()
        vehicle, subscriber = _links_rig(stack, False, bridge_timer, publish_timer)
        stack.enter_context(frozen_heap())
        stack.enter_context(loop_cpu(cpu))
        n_ticks = int(round(flight_s * vehicle.tick_hz))
        per_tick, per_bridge, per_publish = (np.empty(n_ticks, dtype=np.int64) for _ in range(3))
        clock, step = time.perf_counter_ns, vehicle.step
        for k in range(n_ticks):
            t0 = clock()
            step()
            per_tick[k] = clock() - t0
            per_bridge[k] = bridge_timer.take()
            per_publish[k] = publish_timer.take()
    return {"lockstep_rtf_links": float(np.median(rtfs)), "runs": rtfs, "loop_cpu": cpu if pinned else -1,
            "tick_us": {"vehicle_tick": _stats_us(per_tick), "bridge": _stats_us(per_bridge),
                        "publishing": _stats_us(per_publish)}}


# ----------------------------------------------------------------------------- report

def targets_met(results: dict) -> dict[str, bool]:
    """Each target of a figure that was measured: met or not."""
    met = {}
    for key, (op, limit) in TARGETS.items():
        if key not in results:
            continue
        value = results[key]
        met[key] = bool(value >= limit) if op == ">=" else bool(value <= limit)
    return met


def _rows(results: dict) -> list[tuple[str, str, str, str]]:
    rows = []
    met = results["targets_met"]
    for key, value in results.items():
        if key in ("tick_us", "targets_met", "context", "runs", "fleet_realtime", "fleet_lockstep_vehicle_s_per_s"):
            continue
        target = " ".join((TARGETS[key][0], f"{TARGETS[key][1]:g}")) if key in TARGETS else ""
        rows.append((key, f"{value:.3g}" if isinstance(value, float) else str(value), target,
                     ("yes" if met[key] else "NO") if key in met else ""))
    for stage, s in results["tick_us"].items():
        rows.append((f"tick_us.{stage}", f"median {s['median']:.2f}, p99 {s['p99']:.2f}", "", ""))
    for count, r in results.get("fleet_realtime", {}).items():
        lateness = "/".join(f"{r[f'lateness_{p}_us']:.3g}" for p in ("p50", "p99", "max"))
        rows.append((f"fleet_realtime.{count}", f"late {100 * r['late_fraction']:.3g} %, lateness p50/p99/max "
                     f"{lateness} us, overruns {r['overruns']}, {r['in_air']} in the air", "",
                     "yes" if r["kept_up"] else "NO"))
    for count, rate in results.get("fleet_lockstep_vehicle_s_per_s", {}).items():
        rows.append((f"fleet_lockstep_vehicle_s_per_s.{count}", f"{rate:.3g}", "", ""))
    return rows


def _context_line(results: dict) -> str:
    c = results["context"]
    spread = ", ".join(f"{name} {min(c[key]):.3g} to {max(c[key]):.3g}"
                       for name, key in (("no links", "lockstep_rtf_runs"), ("links", "lockstep_rtf_links_runs")))
    return (f"{c['cpus']} CPUs, load {c['load_1min']:.2f} at start; lockstep figures: median of {c['repeats']} runs "
            f"({spread}), while the hypervisor took {c['lockstep_steal_pct']:.1f} % of the CPUs' time (steal); "
            f"the loops with links alone on CPU {c['loop_cpu']} (-1: none)")


def format_table(results: dict) -> str:
    rows = [("key", "value", "target", "met"), *_rows(results)]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines + [f"({_context_line(results)})"])


def format_markdown(results: dict) -> str:
    """The page docs/performance.md: what each figure ran, and the table."""
    lines = ["# Performance", "", "Written by `tiltquad bench --markdown` on the machine it ran on "
             f"({_context_line(results)}).", "", "| key | value | target | met |", "|---|---|---|---|"]
    lines += [f"| {k} | {v} | {t} | {m} |" for k, v, t, m in _rows(results)]
    lines += ["", "What each figure ran:", ""] + [f"- `{key}`: {what}" for key, what in RUNS.items()]
    return "\n".join(lines) + "\n"


def run_all(args: argparse.Namespace) -> dict:
    results: dict = {}
    load_at_start = os.getloadavg()[0]
    steal_at_start_ms, wall_at_start_s = bench_realtime.steal_ms(), time.monotonic()
    kernels.preload()           # as `tiltquad sim` starts: no kernel loads inside a measured run
    lockstep = measure_lockstep(args.flight_s, args.repeats)
    tick_us = lockstep.pop("tick_us")
    cpu = bench_loop_cpu(args.loop_cpu)
    links = measure_links(args.flight_s, args.repeats, cpu)
    # What the hypervisor took of every CPU meanwhile: on a shared VM the lockstep figures swing with it.
    lockstep_steal_pct = 100.0 * (bench_realtime.steal_ms() - steal_at_start_ms) / (
        (time.monotonic() - wall_at_start_s) * 1e3 * (os.cpu_count() or 1))
    tick_us.update(links.pop("tick_us"))
    results.update(lockstep_rtf=lockstep["lockstep_rtf"], lockstep_rtf_links=links["lockstep_rtf_links"])
    results.update(bench_realtime.measure_realtime(args.realtime_s, args.rt_priority, cpu, args.idle_poll))
    results.update(bench_realtime.measure_startup(args.startups))
    if args.compile:
        results.update(bench_realtime.measure_compile())
    if args.fleet:
        results.update(bench_fleet.measure_fleet_realtime(args.fleet_step, args.fleet_max, args.fleet_realtime_s,
                                                          args.rt_priority, cpu, args.idle_poll))
        counts = tuple(int(n) for n in args.fleet_counts.split(","))
        results.update(bench_fleet.measure_fleet_lockstep(counts, args.fleet_flight_s, cpu))
    results["tick_us"] = tick_us
    results["targets_met"] = targets_met(results)
    results["runs"] = RUNS
    # Each run's figure: on a shared VM the host's speed swings between runs, the median hides it.
    results["context"] = {"cpus": os.cpu_count(), "load_1min": load_at_start, "repeats": args.repeats,
                          "lockstep_rtf_runs": lockstep["runs"], "lockstep_rtf_links_runs": links["runs"],
                          "loop_cpu": links["loop_cpu"], "lockstep_steal_pct": lockstep_steal_pct}
    return results


def run(args: argparse.Namespace) -> int:
    try:
        bench_loop_cpu(args.loop_cpu)
    except ValueError as exc:
        print(f"tiltquad bench: {exc}", file=sys.stderr)
        return 2
    results = run_all(args)
    print(json.dumps(results, indent=2) if args.json else format_table(results))
    if args.markdown:
        MARKDOWN_PATH.parent.mkdir(exist_ok=True)
        MARKDOWN_PATH.write_text(format_markdown(results))
    return 0
