"""`tiltquad sim`: one vehicle, or a fleet of them in one process, in real time (or faster),
MAVLink on PX4 SITL's ports.

Instance i is system i + 1; its GCS link listens on 18570 + i and sends to 14550, its
API/offboard link listens on 14580 + i and sends to 14540 + i. --count N runs instances
i..i+N-1 in this process (tools.fleet: each at its own start position and geodetic home),
ticked together by one loop. Loopback only unless --address says otherwise. Prints where to
connect, then a one-line status; Ctrl-C stops.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import math
import os
import signal
import sys
import tempfile
import time
from datetime import datetime, timezone

from firmware_sim.pacing import (RealtimePacer, check_loop_cpu, check_rt_priority, frozen_heap, idle_poll,
                                 loop_cpu, run_lockstep_until)
from firmware_sim.params import ParameterError
from firmware_sim.vehicle import SINGLE_UNIT_FAULT_KINDS, fault_refusal
from gcs_bridge.codec import SIGNATURE_KEY_BYTES, signing_key_from_passphrase
from gcs_bridge.sitl import LOOPBACK, SitlPorts
from gcs_bridge.zenoh_bus import session as zenoh_config
from tools import compile as kernels, fleet

HELP = "run a vehicle (or --count N of them) with MAVLink on PX4 SITL's UDP ports (Ctrl-C stops)"

STATUS_TASK_HZ = 10
LOCKSTEP_BATCH_TICKS = 50
#: A lockstep run reads its sockets this often [Hz, simulated; or the largest divisor of the
#: tick rate below]: at tens of times real time that is still thousands of times a wall
#: second, and the ticks between run in one kernel call.
LOCKSTEP_POLL_HZ = 100
_SIGNING_EPOCH = datetime(2015, 1, 1, tzinfo=timezone.utc).timestamp()


_PR_SET_PDEATHSIG = 1
#: MAVLink's system ids are 1-255; vehicle k of a run is instance + k + 1.
MAX_SYSTEM_ID = 255


def lockstep_poll_hz(tick_hz: int) -> int:
    """The rate a lockstep run reads its sockets at: the largest divisor of tick_hz up to LOCKSTEP_POLL_HZ."""
    return max(rate for rate in range(1, LOCKSTEP_POLL_HZ + 1) if tick_hz % rate == 0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--instance", type=int, default=0, help="vehicle instance i: system id i+1, ports +i")
    parser.add_argument("--count", type=int, default=1, metavar="N",
                        help="run N vehicles in this process: instances i..i+N-1, each with its own system id, "
                             "ports and zenoh key prefix (default 1)")
    place = parser.add_mutually_exclusive_group()
    place.add_argument("--spacing", type=float, default=None, metavar="M",
                       help="with --count: start the vehicles on a square grid M metres apart "
                            f"(default {fleet.DEFAULT_SPACING_M:g})")
    place.add_argument("--positions", default=None, metavar="N,E;N,E;...",
                       help="with --count: each vehicle's start position north, east [m] of instance i's")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="real-time factor (default 1)")
    pace.add_argument("--lockstep", action="store_true", help="run as fast as possible (deterministic ticks)")
    parser.add_argument("--max-speed", type=float, default=0.0, metavar="S",
                        help="with --lockstep: at most S times real time, so that a ground station can keep up "
                             "(default 0: no limit)")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="real-time pacing under SCHED_FIFO at priority N (1-99; Linux, root or CAP_SYS_NICE), "
                             "as ArduPilot runs its Linux main loop at 12; default 0: normal scheduling")
    parser.add_argument("--loop-cpu", type=int, default=None, metavar="N",
                        help="run the loop's thread alone on CPU N and the helper threads (zenoh's) on the "
                             "others (Linux); default: wherever the scheduler puts them")
    parser.add_argument("--idle-poll", action="store_true",
                        help="with --loop-cpu, in real time: keep the loop's CPU from idling between ticks (a "
                             "spinner under SCHED_IDLE, as Linux's idle=poll), so that a virtual machine's host "
                             "does not deschedule it; costs that whole CPU")
    parser.add_argument("--rate", type=int, default=None, help="loop rate SYS_LOOP_HZ [Hz] (default 1000)")
    parser.add_argument("--address", default=LOOPBACK, help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--remote", default=LOOPBACK, help="host the links send telemetry to (default 127.0.0.1)")
    for name, what, zero, each in (
            ("gcs-port", "GCS link listen", "any", "; vehicle k: +k"),
            ("gcs-remote-port", "GCS link send-to", "none, only to who sends to it", "; every vehicle's"),
            ("api-port", "API link listen", "any", "; vehicle k: +k"),
            ("api-remote-port", "API link send-to", "none, only to who sends to it", "; vehicle k: +k")):
        parser.add_argument(f"--{name}", type=int, default=None,
                            help=f"{what} port (default: PX4 SITL's; 0 = {zero}{each})")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="set a parameter (every vehicle's)")
    parser.add_argument("--signing-key", default=None,
                        help="turn MAVLink 2 signing on: 64 hex digits, or a passphrase (SHA-256, as MAVProxy)")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND:N[=VALUE]@TIME_S",
                        help="inject a fault at a simulated time: motor_stop, motor_stuck, thrust_scale (VALUE: "
                             "k_f factor), servo_stuck (VALUE: angle [rad]), servo_slow of rotor or servo N 1-4; or "
                             "{gyro,accel,mag,baro,gps}_{off,stuck,garbage,drift} or battery_{empty,ok} with N 1 "
                             "(repeatable; every vehicle; a fault the vehicle would refuse stops the start)")
    parser.add_argument("--ftp-root", default=None, metavar="DIR",
                        help="the vehicle's files for MAVLink FTP, as PX4 SITL's rootfs (a fleet's vehicle: "
                             "DIR/<system id>; default: an empty temporary directory, removed at the stop)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this much simulated time [s]")
    parser.add_argument("--stop-with-parent", type=int, default=None, metavar="PID",
                        help="stop when process PID, which started this one, ends, however it ends (Linux; the "
                             "pytest harness's vehicles)")
    parser.add_argument("--status-interval", type=float, default=1.0, help="status line period [s] (0: none)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log link events (new peers, losses)")
    zenoh_config.add_vehicle_arguments(parser)


def parse_fault(text: str) -> tuple[int, str, int, float | None]:
    """KIND:N[=VALUE]@TIME_S -> (time [us], kind, index 0-3 as Vehicle.inject_fault takes it,
    value). N numbers the rotor or tilt servo 1-4, as MAV_CMD_INJECT_FAILURE's instance and the
    vehicle's messages do; a sensor's or the battery's N is 1 (each is one). ValueError for a fault
    the vehicle would refuse: said at the start, not when its time comes."""
    try:
        what, at = text.rsplit("@", 1)
        kind, rest = what.split(":", 1)
        number, _, value = rest.partition("=")
        time_s, n, amount = float(at), int(number), (float(value) if value else None)
    except ValueError:
        raise ValueError(f"--fault {text!r}: expected KIND:N[=VALUE]@TIME_S") from None
    if not (math.isfinite(time_s) and time_s >= 0.0):
        raise ValueError(f"--fault {text!r}: the time must be finite and >= 0 [s]")
    single = kind in SINGLE_UNIT_FAULT_KINDS
    if n not in ((1,) if single else range(1, 5)):
        raise ValueError(f"--fault {text!r}: " + (f"a {kind.partition('_')[0]}'s N is 1 (the vehicle has one)"
                                                   if single else "N numbers the rotor or tilt servo, 1-4"))
    refusal = fault_refusal(kind, 0 if single else n - 1, amount)
    if refusal is not None:
        raise ValueError(f"--fault {text!r}: {refusal}")
    return int(round(time_s * 1e6)), kind, 0 if single else n - 1, amount


def schedule_faults(vehicle, faults: list[tuple[int, str, int, float | None]]) -> None:
    """Inject each fault after the first tick that ends at or after its time."""
    pending = sorted(faults, key=lambda f: f[0])
    if not pending:
        return

    def next_fault_us() -> float:
        return pending[0][0] if pending else math.inf

    def inject(time_us: int) -> None:
        while pending and time_us >= pending[0][0]:
            _, kind, index, value = pending.pop(0)
            result = vehicle.inject_fault(kind, index, value)
            if not result.accepted:
                print(f"tiltquad sim: fault {kind}:{index + 1} refused: {result.reason}", file=sys.stderr)

    vehicle.add_wakeup(next_fault_us, inject)


def stop_with_parent(parent_pid: int) -> None:
    """SIGTERM, which stops the run as Ctrl-C does, when the parent process parent_pid ends
    (Linux's PR_SET_PDEATHSIG; elsewhere nothing): a harness killed outright leaves no vehicle
    behind. The signal comes when the parent's thread that started this process ends."""
    if not sys.platform.startswith("linux"):
        return
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:      # it ended before the request: nobody will send the signal
        os.kill(os.getpid(), signal.SIGTERM)


def signing_key(text: str) -> bytes:
    """64 hex digits -> those 32 bytes; anything else -> SHA-256 of the passphrase."""
    try:
        key = bytes.fromhex(text)
        if len(key) == SIGNATURE_KEY_BYTES:
            return key
    except ValueError:
        pass
    return signing_key_from_passphrase(text)


def signing_timestamp_10us() -> int:
    """MAVLink's signing clock now: 10 us units since 2015-01-01 UTC."""
    return int((time.time() - _SIGNING_EPOCH) * 1e5)


def parameter_overrides(args: argparse.Namespace) -> dict[str, float]:
    """--param NAME=VALUE and --rate as overrides of the parameter table."""
    overrides: dict[str, float] = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            raise ParameterError(f"--param {item!r}: expected NAME=VALUE")
        try:
            overrides[name.strip()] = float(value)
        except ValueError:
            raise ParameterError(f"--param {item!r}: {value.strip()!r} is not a number") from None
        if name.strip() == "MAV_SYS_ID":
            raise ParameterError(f"--param {item!r}: --instance sets it (MAV_SYS_ID = instance + 1)")
    if args.rate is not None:
        overrides["SYS_LOOP_HZ"] = args.rate
    return overrides


def _bad_input(stats: dict[str, int]) -> tuple[int, int]:
    """(bad frames, refused messages) of link statistics."""
    s = stats
    return (s["bad_crc"] + s["bad_prefix"] + s["malformed"] + s["truncated"] + s["unknown_message"],
            s["refused_commands"] + s["refused_setpoints"] + s["refused_params"] + s["unsigned_refused"])


def status_line(links: fleet.FleetLinks) -> str:
    """One line: the vehicle's time, mode, position and link counters; for a fleet, how many are
    armed, flying and in failsafe, and the links' counters summed."""
    f, s = links.fleet, links.stats()
    bad, refused = _bad_input(s)
    if len(f) == 1:
        vehicle, bridge = f.vehicles[0], links.bridges[0]
        n, w, u = (float(c) + 0.0 for c in vehicle.state["estimate"]["p_W_m"])      # + 0.0: no "-0.00"
        peers = "/".join(str(len(link.peers)) for link in bridge.core.links)
        what = (f"{'ARMED' if vehicle.armed else 'disarmed'} {vehicle.mode.value} {vehicle.landed_state.name}"
                f"{' FAILSAFE' if vehicle.failsafe else ''} | N {n:6.2f} E {0.0 - w:6.2f} U {u:6.2f} m "
                f"| peers {peers} ")
    else:
        what = (f"{len(f)} vehicles: {sum(v.armed for v in f.vehicles)} armed, {sum(v.in_air for v in f.vehicles)} "
                f"in the air, {sum(v.failsafe for v in f.vehicles)} in failsafe | ")
    c = f.counters
    return (f"t {f.time_us / 1e6:8.1f} s | {what}rx {s['rx_messages']} tx {s['tx_datagrams']} bad {bad} "
            f"refused {refused} dropped {s['flood_dropped']} | late {c['late_ticks']} overruns {c['overruns']}")


def _check_pacing(args: argparse.Namespace) -> None:
    if not args.speed > 0:
        raise ValueError(f"--speed {args.speed:g}: must be > 0")
    check_rt_priority(args.rt_priority)
    check_loop_cpu(args.loop_cpu)
    if args.rt_priority and args.lockstep:
        raise ValueError("--rt-priority paces real time; a --lockstep run takes all the processor it can")
    if args.idle_poll and args.lockstep:
        raise ValueError("--idle-poll keeps real time's CPU awake for its ticks; a --lockstep run has no slots")
    if args.idle_poll and args.loop_cpu is None:
        raise ValueError("--idle-poll keeps the loop's CPU busy between ticks: give that CPU with --loop-cpu")
    if args.max_speed and not args.lockstep:
        raise ValueError("--max-speed limits a --lockstep run; real time runs at --speed")
    if args.max_speed < 0:
        raise ValueError(f"--max-speed {args.max_speed:g}: must be >= 0")


def _positions(args: argparse.Namespace) -> list[tuple[float, float]]:
    """Where each vehicle starts; ValueError for instances without MAVLink system ids (1-255)."""
    if args.instance < 0 or args.instance + max(args.count, 1) > MAX_SYSTEM_ID:
        raise ValueError(f"--instance {args.instance} --count {args.count}: vehicle k's MAVLink id is instance "
                         f"+ k + 1, which must be 1-{MAX_SYSTEM_ID}")
    if args.positions is not None:
        return fleet.parse_positions(args.positions, args.count)
    if args.spacing is not None and args.count == 1:
        raise ValueError("--spacing places the vehicles of a fleet: give --count N")
    return fleet.grid_positions(args.count, fleet.DEFAULT_SPACING_M if args.spacing is None else args.spacing)


def _ports(args: argparse.Namespace) -> SitlPorts:
    """Vehicle 0's ports: PX4 SITL's for --instance, or as given."""
    default = SitlPorts.for_instance(args.instance)
    return SitlPorts(default.gcs_local if args.gcs_port is None else args.gcs_port,
                     default.gcs_remote if args.gcs_remote_port is None else args.gcs_remote_port,
                     default.api_local if args.api_port is None else args.api_port,
                     default.api_remote if args.api_remote_port is None else args.api_remote_port)


def _print_banner(args: argparse.Namespace, links: fleet.FleetLinks, ports: SitlPorts,
                  positions: list[tuple[float, float]]) -> None:
    f = links.fleet
    if args.lockstep:
        pacing = f"lockstep (at most x{args.max_speed:g})" if args.max_speed else "lockstep (as fast as possible)"
    else:
        pacing = f"real time x{args.speed:g}"
    if args.rt_priority:
        pacing += f", SCHED_FIFO priority {args.rt_priority}"
    if args.loop_cpu is not None:
        pacing += f", loop on CPU {args.loop_cpu}"
    if args.idle_poll:
        pacing += " (kept from idling)"
    signing = ", signing on" if args.signing_key else ""
    if len(f) == 1:
        (gcs_host, gcs_port), (api_host, api_port) = links.bridges[0].local_addresses
        print(f"tiltquad sim: instance {args.instance}, system id {f.vehicles[0].system_id}, {f.tick_hz} Hz loop, "
              f"{pacing}{signing}")
        for name, host, port, remote, clients in (
                ("GCS", gcs_host, gcs_port, ports.gcs_remote, "QGroundControl; mavproxy.py --master=udpin:{}"),
                ("API", api_host, api_port, ports.api_remote, "MAVSDK udpin://{0}; pymavlink udpin:{0}")):
            to = (f"sends to {args.remote}:{remote}  ({clients.format(f'{args.remote}:{remote}')})" if remote
                  else f"sends to those that send to it (pymavlink udpout:{host}:{port})")
            print(f"  {name} link: vehicle at udp {host}:{port}, {to}")
    else:
        last = args.instance + len(f) - 1
        print(f"tiltquad sim: {len(f)} vehicles, instances {args.instance}-{last}, system ids "
              f"{f.vehicles[0].system_id}-{f.vehicles[-1].system_id}, {f.tick_hz} Hz loop, {pacing}{signing}")
        for k, (vehicle, bridge) in enumerate(zip(f.vehicles, links.bridges)):
            (gcs_host, gcs_port), (_, api_port) = bridge.local_addresses
            p, home = ports.for_vehicle(k), vehicle.params
            print(f"  system id {vehicle.system_id}: GCS link udp {gcs_host}:{gcs_port} -> {p.gcs_remote}, "
                  f"API link udp {gcs_host}:{api_port} -> {p.api_remote}; starts N {positions[k][0]:g} "
                  f"E {positions[k][1]:g} m, home {home['SIM_HOME_LAT']:.7f}, {home['SIM_HOME_LON']:.7f}")
        print(f"  ground stations on {args.remote}:{ports.gcs_remote} see every vehicle (by system id); each "
              f"API link sends to its own port (MAVSDK udpin://{args.remote}:PORT; pymavlink udpin:{args.remote}:PORT)")
    print("  or send to the vehicle's address from anywhere (pymavlink udpout:HOST:PORT): it answers the sender")
    ftp = links.bridges[0].core.ftp
    if ftp:
        where = ftp[0].root if len(f) == 1 else ftp[0].root.parent / "<system id>"
        print(f"  files (MAVLink FTP): {where}{'' if args.ftp_root else ', removed at the stop'}")
    if links.publishers:
        listen = args.zenoh_listen or [zenoh_config.vehicle_endpoint(args.instance)]
        ids = (f"{f.vehicles[0].system_id}" if len(f) == 1
               else f"{{{f.vehicles[0].system_id}..{f.vehicles[-1].system_id}}}")
        print(f"  zenoh: tiltquad/{ids}/... on {', '.join(listen)}"
              f"{' -> ' + ', '.join(args.zenoh_connect) if args.zenoh_connect else ''}")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    if args.stop_with_parent is not None:           # first: the compilation below can take a minute
        stop_with_parent(args.stop_with_parent)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        _check_pacing(args)
        positions = _positions(args)
        overrides = parameter_overrides(args)
        faults = [parse_fault(f) for f in args.fault]
        if args.ftp_root is not None:
            try:
                os.makedirs(args.ftp_root, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"--ftp-root {args.ftp_root!r}: {exc.strerror}") from None
        kernels.ensure(lambda text: print(f"tiltquad sim: {text}", flush=True))
        kernels.preload()
        vehicles = fleet.make_vehicles(args.instance, overrides, positions, realtime=not args.lockstep)
    except (ParameterError, ValueError) as exc:
        print(f"tiltquad sim: {exc}", file=sys.stderr)
        return 2
    ports = _ports(args)
    if args.ftp_root is not None:
        return _run(args, vehicles, ports, positions, faults, args.ftp_root)
    with tempfile.TemporaryDirectory(prefix="tiltquad-files-") as scratch:
        return _run(args, vehicles, ports, positions, faults, scratch)


def _run(args: argparse.Namespace, vehicles, ports: SitlPorts, positions, faults, ftp_root: str) -> int:
    try:
        links = fleet.FleetLinks(vehicles, ports, lockstep=args.lockstep, host=args.address, remote_host=args.remote,
                                 ftp_root=ftp_root)
    except OSError as exc:
        given = [f"--{n}" for n in ("gcs-port", "api-port") if getattr(args, n.replace("-", "_")) is not None]
        hint = (f"is a port of {' or '.join(given)} taken?" if given else
                f"is another instance running? try --instance {args.instance + len(vehicles)}")
        print(f"tiltquad sim: cannot open the UDP ports ({exc}); {hint}", file=sys.stderr)
        return 1
    if args.signing_key:
        links.enable_signing(signing_key(args.signing_key), signing_timestamp_10us())
    if not args.no_zenoh:
        try:
            links.publish(zenoh_config.open_session(zenoh_config.vehicle_config(args, args.instance)))
        except Exception as exc:        # zenoh raises its own error types: port taken, bad endpoint
            links.close()
            print(f"tiltquad sim: cannot start zenoh ({exc}); --no-zenoh runs without it", file=sys.stderr)
            return 1
    f = links.fleet
    links.attach(lockstep_poll_hz(f.tick_hz) if args.lockstep else None)
    for vehicle in vehicles:
        schedule_faults(vehicle, faults)

    stop_requested = False

    def request_stop(_signum, _frame) -> None:
        nonlocal stop_requested
        stop_requested = True

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)

    end_us = None if args.duration is None else int(args.duration * 1e6)

    def stop() -> bool:
        return stop_requested or (end_us is not None and f.time_us >= end_us)

    _print_banner(args, links, ports, positions)
    interactive = sys.stdout.isatty()
    last_status = [time.monotonic()]

    def show_status(_time_us: int) -> None:
        now = time.monotonic()
        if args.status_interval > 0 and now - last_status[0] >= args.status_interval:
            last_status[0] = now
            line = status_line(links)
            print("\r" + line if interactive else line, end="" if interactive else "\n", flush=True)

    f.add_task(STATUS_TASK_HZ, show_status)
    try:
        # No collection before the freeze: it would cost its 35 ms before the first HEARTBEAT.
        with frozen_heap(), loop_cpu(args.loop_cpu), idle_poll(args.loop_cpu if args.idle_poll else None):
            if args.lockstep:
                run_lockstep_until(f, stop, args.max_speed, LOCKSTEP_BATCH_TICKS, sleep_s=links.wait, end_us=end_us)
            else:
                RealtimePacer(f, speed=args.speed, sleep_s=links.wait, rt_priority=args.rt_priority).run(stop)
    finally:
        links.close()
    if interactive:
        print()
    print("tiltquad sim: stopped at " + status_line(links))
    print("  link statistics: " + " ".join(f"{k}={v}" for k, v in links.stats().items() if v), flush=True)
    return 0
