"""Zenoh sessions: the explicit configs of the vehicle and the tools, their command-line options, and
the subscribing helpers the recorder, monitor and router use.

Every config is explicit: multicast scouting is always off (a default zenoh config multicasts on
the network), and endpoints are given, never discovered.

One host (the default, no router to install):
  - vehicle instance i (system id i+1) is a peer listening on tcp/127.0.0.1:7448+i; a fleet
    (`tiltquad sim --instance i --count N`) is one session there, with every vehicle's keys
    (tiltquad/<i+1>/... to tiltquad/<i+N>/...): a tool subscribing to tiltquad/** gets them all;
  - `tiltquad record` and `tiltquad monitor` are peers connecting to instance 0's endpoint (or to
    every endpoint given with --connect, e.g. one per vehicle).
A recorder or monitor on another host, straight to the vehicle (peers, no router):
  - the vehicle listens on an address the other host reaches:
        tiltquad sim --zenoh-listen tcp/0.0.0.0:7448
    and the tool connects to it:  tiltquad record --connect tcp/<vehicle host>:7448
  - or the other way round, the tool listens and the vehicle connects (what the pytest harness does):
        tiltquad record --listen tcp/0.0.0.0:7450  and  tiltquad sim --zenoh-connect tcp/<tool host>:7450
Several hosts, through a router: `tiltquad router` is a router-mode session listening on
tcp/0.0.0.0:7447, zenoh's standard router port; every side is a zenoh client of it: vehicles with
--zenoh-mode client --zenoh-connect tcp/<router host>:7447, tools with --mode client --connect
tcp/<router host>:7447. (A router does not forward between two peers: zenoh peers mesh directly,
which fails across hosts when they listen on loopback.)
Peers keep retrying a connect endpoint that is not up yet (every 0.1 s growing to 1 s), so either
side may start first.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Callable, Sequence

import zenoh

#: What the tools hold: a session (opened by open_session; close it, or use `with`) and a subscription.
Session, Subscriber = zenoh.Session, zenoh.Subscriber

ROUTER_PORT = 7447
VEHICLE_PORT_BASE = 7448
LOOPBACK = "127.0.0.1"

# A deep transmit queue: 16 batches of 64 kB (the most zenoh allows) give a stalled subscriber
# about 1 MB of slack before anything is lost (zenoh's default, 2 batches, drops a lockstep
# vehicle's burst of a few hundred samples whenever the subscriber lags a millisecond). The
# vehicle's, and a router's: it relays the same bursts.
_DEEP_TX_QUEUE = {
    "transport/link/tx/queue/size/data": 16,
    "transport/link/tx/queue/size/interactive_high": 4,
}
# The vehicle's transmit queue. Periodic topics are put with CongestionControl.DROP; when a
# subscriber falls behind and the queue is full, a put drops at once instead of waiting
# (zenoh's default waits up to 1 ms per put, a whole tick).
_VEHICLE_TX = {"transport/link/tx/queue/congestion_control/drop/wait_before_drop": 0, **_DEEP_TX_QUEUE}
#: A client waits this long at start for its router, then fails.
CLIENT_CONNECT_TIMEOUT_MS = 10_000
#: Samples a subscriber without a callback keeps (the newest).
RING_SAMPLES = 4096
_CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5}


def vehicle_endpoint(instance: int = 0, host: str = LOOPBACK) -> str:
    """The endpoint vehicle `instance` listens on by default."""
    return f"tcp/{host}:{VEHICLE_PORT_BASE + instance}"


class SessionError(RuntimeError):
    """zenoh could not open the session: an endpoint it cannot parse or bind, no router to reach."""


def session_config(*, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                   vehicle: bool = False) -> zenoh.Config:
    """A zenoh config with exactly these endpoints, multicast scouting off.

    mode: "peer", "router" or "client" (a client talks through the one peer or router it
    connects to, and does not listen).
    vehicle: apply the vehicle's non-blocking transmit queue settings. A router gets the same deep
    queue (but waits, as zenoh does, before it drops).
    """
    if mode not in ("peer", "router", "client"):
        raise ValueError(f"zenoh mode {mode!r}: use peer, router or client")
    if mode == "client" and (listen or not connect):
        raise ValueError("a zenoh client does not listen, and needs an endpoint to connect to")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    try:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except zenoh.ZError as exc:
        raise SessionError(f"zenoh cannot take the endpoints {[*listen, *connect]}: {exc}") from None
    conf.insert_json5("connect/retry", json.dumps(_CONNECT_RETRY))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client":
        conf.insert_json5("connect/timeout_ms", json.dumps(CLIENT_CONNECT_TIMEOUT_MS))
    tx = _VEHICLE_TX if vehicle else _DEEP_TX_QUEUE if mode == "router" else {}
    for key, value in tx.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def add_vehicle_arguments(parser: argparse.ArgumentParser) -> None:
    """--zenoh-listen / --zenoh-connect / --zenoh-mode / --no-zenoh for a command that runs a vehicle."""
    group = parser.add_argument_group("zenoh (internal state on tiltquad/<system id>/...)")
    group.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                       help=f"listen here (repeatable; default {vehicle_endpoint(0)} + instance)")
    group.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", default=[],
                       help="also connect here, e.g. a recorder that listens, or a router (repeatable)")
    group.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                       help="client: talk only through the router given with --zenoh-connect (default peer)")
    group.add_argument("--no-zenoh", action="store_true", help="do not publish on zenoh")


def vehicle_config(args: argparse.Namespace, instance: int) -> zenoh.Config:
    """The vehicle's session config from add_vehicle_arguments' options."""
    if args.zenoh_mode == "client":
        return session_config(mode="client", listen=args.zenoh_listen or [], connect=args.zenoh_connect,
                              vehicle=True)
    listen = args.zenoh_listen if args.zenoh_listen else [vehicle_endpoint(instance)]
    return session_config(listen=listen, connect=args.zenoh_connect, vehicle=True)


def add_client_arguments(parser: argparse.ArgumentParser) -> None:
    """--connect / --listen / --mode for a tool that subscribes (recorder, monitor)."""
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"connect to a vehicle or router (repeatable; default {vehicle_endpoint(0)})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", default=[],
                        help="also listen here, for vehicles that connect to this tool")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer",
                        help="client: through the router given with --connect (default peer)")


def client_endpoints(args: argparse.Namespace) -> list[str]:
    """The endpoints a tool of add_client_arguments connects to."""
    return args.connect if args.connect else [vehicle_endpoint(0)]


def client_config(args: argparse.Namespace) -> zenoh.Config:
    return session_config(mode=args.mode, connect=client_endpoints(args), listen=args.listen)


def open_session(config: zenoh.Config) -> Session:
    """A session of this config; SessionError (zenoh's reason) if zenoh cannot open it."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise SessionError(f"zenoh cannot open the session: {exc}") from None


def open_tool_session(tool: str, config: Callable[[], zenoh.Config]) -> Session | None:
    """A command-line tool's session of config(), or None once its SessionError is printed to
    stderr as `<tool>: <why>` (the tool then exits 1)."""
    try:
        return open_session(config())
    except SessionError as exc:
        print(f"{tool}: {exc}", file=sys.stderr)
        return None


def subscribe(session: Session, key: str, on_payload: Callable[[str, bytes], None] | None = None) -> Subscriber:
    """Call on_payload(key expression, payload) for every sample matching `key`, on zenoh's
    receiving thread (keep it short: the session waits for it). Undeclare the result to stop.

    on_payload None: no Python runs per sample, so the subscriber takes no GIL from a vehicle's
    loop in the same process (a benchmark, a test); zenoh keeps the newest RING_SAMPLES for `drain`.
    """
    if on_payload is None:
        return session.declare_subscriber(key, zenoh.handlers.RingChannel(RING_SAMPLES))
    return session.declare_subscriber(key, lambda sample: on_payload(str(sample.key_expr), sample.payload.to_bytes()))


def drain(subscriber: Subscriber) -> list[tuple[str, bytes]]:
    """(key expression, payload) of what a subscriber made without on_payload holds, oldest first."""
    out = []
    while (sample := subscriber.try_recv()) is not None:
        out.append((str(sample.key_expr), sample.payload.to_bytes()))
    return out


def check_received(subscriber: Subscriber, timeout_s: float = 10.0) -> None:
    """Wait (wall clock) until a subscriber holds a sample, and drain it; RuntimeError if none comes
    (delivery is asynchronous: on a loaded machine the last samples land after the run)."""
    deadline = time.monotonic() + timeout_s
    while not drain(subscriber):
        if time.monotonic() >= deadline:
            raise RuntimeError("the zenoh subscriber received nothing")
        time.sleep(0.01)


def wait_connected(session: Session, timeout_s: float, poll_s: float = 0.02) -> bool:
    """Wait (wall clock) until the session has a peer or router; True if it has one."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if info.peers_zid() or info.routers_zid():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def describe_transports(session: Session) -> str:
    """'N clients, N peers, N routers connected'."""
    kinds = [str(t.whatami).lower() for t in session.info.transports()]
    return ", ".join(f"{sum(k.endswith(kind) for k in kinds)} {kind}s" for kind in ("client", "peer", "router")) \
        + " connected"
