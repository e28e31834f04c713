"""`tiltquad router`: a zenoh router for vehicles and tools on several hosts (Ctrl-C stops).

zenohd is not on the package registries; a session in router mode does the same job here.
Vehicles started with --zenoh-mode client --zenoh-connect tcp/<this host>:7447 and tools
started with --mode client --connect tcp/<this host>:7447 reach each other through it, from
any host that reaches this one.
"""

from __future__ import annotations

import argparse
import signal
import threading

from gcs_bridge.zenoh_bus import session as zs

HELP = "run a zenoh router (router-mode session) for several hosts (Ctrl-C stops)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"listen here (repeatable; default tcp/0.0.0.0:{zs.ROUTER_PORT})")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                        help="connect to another router or a vehicle (repeatable)")
    parser.add_argument("--status-interval", type=float, default=10.0, help="print the peers this often [s] (0: never)")


def run(args: argparse.Namespace) -> int:
    listen = args.listen or [f"tcp/0.0.0.0:{zs.ROUTER_PORT}"]
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zs.open_tool_session("tiltquad router",
                                   lambda: zs.session_config(mode="router", listen=listen, connect=args.connect))
    if session is None:
        return 1
    with session:
        print(f"tiltquad router: zid {session.info.zid()}, listening on {', '.join(listen)}"
              + (f", connecting to {', '.join(args.connect)}" if args.connect else ""), flush=True)
        while not stop.is_set():
            stop.wait(args.status_interval if args.status_interval > 0 else None)
            if args.status_interval > 0 and not stop.is_set():
                print(f"  {zs.describe_transports(session)}", flush=True)
    print("tiltquad router: stopped", flush=True)
    return 0
