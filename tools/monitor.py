"""`tiltquad monitor`: the live state of one or more vehicles in the terminal, from zenoh.

Subscribes to tiltquad/** and redraws a text panel per vehicle: mode, arming, pose (true, and
estimated with the aids the estimator fuses), reference and tracking errors, H(w) and the
conditioning of A, rotors, tilts, the 8 outputs, link statistics, sequence gaps and the latest
events. The zenoh callback only reads the
header and keeps the newest payload per key; decoding happens when a frame is drawn.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from controller.rotations import quat_to_rot, rot_to_euler_rpy
from gcs_bridge.zenoh_bus import encoding, schema, session as zs
from gcs_bridge.zenoh_bus.encoding import ChannelStats

HELP = "show the live state of the vehicles on zenoh in the terminal"

EVENTS_SHOWN = 6
_CLEAR = "\x1b[H\x1b[J"


@dataclass
class VehicleView:
    system_id: int
    latest: dict[str, bytes] = field(default_factory=dict)           # topic -> newest payload
    received_s: dict[str, float] = field(default_factory=dict)       # topic -> wall time it arrived
    channels: dict[str, ChannelStats] = field(default_factory=dict)
    events: deque = field(default_factory=lambda: deque(maxlen=EVENTS_SHOWN))

    def sample(self, topic: str) -> encoding.Sample | None:
        """The newest sample of a topic."""
        payload = self.latest.get(topic)
        return None if payload is None else encoding.decode(encoding.split(payload)[-1])


class LiveState:
    """The newest sample of every topic of every vehicle seen, fed by a zenoh subscriber."""

    def __init__(self, clock_s=time.monotonic) -> None:
        self._clock_s = clock_s
        self._lock = threading.Lock()
        self.vehicles: dict[int, VehicleView] = {}

    def add(self, key: str, payload: bytes) -> None:
        try:
            system_id, name = schema.parse_key(key)
            seqs = [encoding.decode_header(sample)[1] for sample in encoding.split(payload)]
        except schema.SchemaError:          # not tiltquad samples of this version: not shown
            return
        with self._lock:
            view = self.vehicles.get(system_id)
            if view is None:
                view = self.vehicles[system_id] = VehicleView(system_id)
            channel = view.channels.setdefault(name, ChannelStats(key))
            for seq in seqs:
                channel.add(seq)
            view.latest[name] = payload
            view.received_s[name] = self._clock_s()
            if name == "events":
                view.events.append(payload)

    def complete(self) -> bool:
        """Whether some vehicle is seen and every vehicle seen has sent what a frame shows first:
        its status and its true state."""
        with self._lock:
            return bool(self.vehicles) and all({"status", "truth"} <= v.latest.keys() for v in self.vehicles.values())

    def subscribe(self, session: zs.Session, key: str = schema.selector()) -> zs.Subscriber:
        """Feed from a subscriber on `session` (undeclare the result to stop)."""
        return zs.subscribe(session, key, self.add)

    def render(self) -> str:
        """One frame of text for every vehicle seen so far."""
        with self._lock:
            views = [VehicleView(v.system_id, dict(v.latest), dict(v.received_s),
                                 {k: replace(c) for k, c in v.channels.items()}, deque(v.events))
                     for _, v in sorted(self.vehicles.items())]
        if not views:
            return "waiting for tiltquad/** on zenoh ..."
        now = self._clock_s()
        return "\n\n".join(render_vehicle(v, now) for v in views)


def _vec(values: np.ndarray, fmt: str = "{:8.3f}") -> str:
    return " ".join("     nan" if not math.isfinite(x) else fmt.format(x) for x in values)


def _deg(values: np.ndarray) -> str:
    return _vec(np.degrees(values), "{:7.1f}")


def render_vehicle(view: VehicleView, now_s: float) -> str:
    lines = []
    status, truth = view.sample("status"), view.sample("truth")
    head = f"system {view.system_id}"
    if status is not None:
        mode = schema.FLIGHT_MODES[int(status.values["mode"])]
        landed = schema.LANDED_STATES[int(status.values["landed_state"])]
        phase = schema.PHASES[int(status.values["phase"])]
        head += (f"  t {status.time_us / 1e6:9.2f} s  {'ARMED' if status.values['armed'] else 'disarmed'} "
                 f"{mode} {landed} ({phase}){'  FAILSAFE' if status.values['failsafe'] else ''}"
                 f"{'' if status.values['prearm_ok'] else '  pre-arm checks fail'}")
    stale = [t for t, at in view.received_s.items() if t != "events" and now_s - at > 2.0]
    if stale:
        head += f"  (no news for 2 s: {', '.join(sorted(stale))})"
    lines.append(head)
    if truth is not None:
        rpy = rot_to_euler_rpy(quat_to_rot(truth.values["q_WB"]))
        lines.append(f"  position  x y z  {_vec(truth.values['p_W_m'])} m    "
                     f"velocity {_vec(truth.values['v_W_mps'])} m/s")
        lines.append(f"  attitude  r p y  {_deg(rpy)} deg  rates    {_deg(truth.values['omega_B_radps'])} deg/s")
        lines.append(f"  rotors           {_vec(truth.values['rotor_speed_radps'], '{:8.1f}')} rad/s   "
                     f"tilts {_deg(truth.values['tilt_rad'])} deg")
    est = view.sample("estimate")
    if est is not None:
        v = est.values
        aids = " ".join(name if v[f"{name}_fusing"] else name.upper() + " LOST" for name in ("gps", "baro", "mag"))
        rpy_e = rot_to_euler_rpy(quat_to_rot(v["q_WB"]))
        lines.append(f"  estimate  x y z  {_vec(v['p_W_m'])} m    r p y {_deg(rpy_e)} deg  {aids}"
                     f"{'' if v['attitude_valid'] else '  ATTITUDE INVALID'}")
    ref = view.sample("reference")
    if ref is not None:
        rpy_d = rot_to_euler_rpy(np.ascontiguousarray(ref.values["R_WD"]))
        lines.append(f"  reference p_d    {_vec(ref.values['p_W_m'])} m    eta_d {_deg(rpy_d)} deg")
    ctrl = view.sample("controller")
    if ctrl is not None:
        lines.append(f"  law       |e_p| {np.linalg.norm(ctrl.values['e_p_W_m']):.4f} m  "
                     f"|e_R| {np.linalg.norm(ctrl.values['e_R_rad']):.4f} rad  H(w) {ctrl.values['H']:.4g}  "
                     f"||w|| {np.linalg.norm(ctrl.values['w']):.4g}  sigma_min(A) {ctrl.values['sigma_min_A']:.3g}")
    act = view.sample("actuators")
    if act is not None:
        out = act.values["outputs_us"]
        lines.append(f"  outputs   ESC {_vec(out[:4], '{:5.0f}')} | servo {_vec(out[4:], '{:5.0f}')} us")
    link = view.sample("link")
    if link is not None:
        v = link.values
        bad = sum(v[k] for k in ("bad_crc", "bad_prefix", "malformed", "truncated", "unknown_message"))
        refused = sum(v[k] for k in ("refused_commands", "refused_setpoints", "refused_params"))
        mav = ("no MAVLink link" if not math.isfinite(v["rx_messages"]) else
               f"MAVLink rx {v['rx_messages']:.0f} tx {v['tx_datagrams']:.0f} bad {bad:.0f} "
               f"refused {refused:.0f} dropped {v['flood_dropped']:.0f}")
        lines.append(f"  link      {mav} | zenoh put {v['zn_samples']:.0f} errors {v['zn_errors']:.0f}")
    missing = sum(c.missing for c in view.channels.values())
    counts = " ".join(f"{name} {c.samples}" for name, c in sorted(view.channels.items()))
    lines.append(f"  received  {counts}  | missing {missing}")
    for payload in view.events:
        e = encoding.decode(payload)
        lines.append(f"  event {e.time_us / 1e6:9.2f} s  {e.severity.name:8s} {e.kind.value:12s} {e.text}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--system-id", type=int, default=None, help="only this vehicle (default: all)")
    parser.add_argument("--interval", type=float, default=0.5, help="redraw period [s]")
    parser.add_argument("--once", action="store_true",
                        help="print one frame once each vehicle's status and state arrived, then exit")
    parser.add_argument("--timeout", type=float, default=10.0, help="with --once: give up after this long [s]")
    zs.add_client_arguments(parser)


def run(args: argparse.Namespace) -> int:
    key = schema.selector(args.system_id)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    state = LiveState()
    interactive = sys.stdout.isatty() and not args.once
    session = zs.open_tool_session("tiltquad monitor", lambda: zs.client_config(args))
    if session is None:
        return 1
    with session:
        subscriber = state.subscribe(session, key)
        try:
            if args.once:
                deadline = time.monotonic() + args.timeout
                while not state.complete() and time.monotonic() < deadline and not stop.is_set():
                    stop.wait(0.05)
                if not state.vehicles:
                    print(f"tiltquad monitor: nothing on {key} within {args.timeout:g} s")
                    return 1
                print(state.render(), flush=True)
                return 0
            while not stop.is_set():
                frame = state.render()
                print((_CLEAR + frame) if interactive else frame + "\n", flush=True)
                stop.wait(args.interval)
        finally:
            subscriber.undeclare()
    return 0
