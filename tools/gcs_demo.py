"""Ground-control example: fly the paper's square path, with its orientations, over MAVLink.

Plain pymavlink on the API/offboard link of a running `tiltquad sim` (or one it starts with
--start-sim): measure the command round trip, arm, take off, stream a position target and
an attitude target together in OFFBOARD through V1..V5 of the paper's simulation 2, hover
rolled 30 degrees in place, land. Prints progress and the tracking errors as it goes.

The paper's frames are x north, y west, z up (world) and x forward, y left, z up (body);
MAVLink's are NED and FRD. gcs_bridge.frames does the conversion, so this script only says
where and how the vehicle should be, in the paper's terms.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field

os.environ["MAVLINK20"] = "1"     # before pymavlink loads

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from controller.rotations import euler_rpy_to_rot, rot_to_quat  # noqa: E402
from gcs_bridge import frames  # noqa: E402

M = mavutil.mavlink
TARGET = (1, 1)                                  # system 1, autopilot component
POSITION_ONLY = 0b110111111000                   # type_mask: x, y, z used; the rest ignored
ATTITUDE_ONLY = 0b01000111                       # type_mask: quaternion used; rates, throttle ignored
SETPOINT_PERIOD_S = 0.05                         # 20 Hz, as MAVSDK streams
TELEMETRY_INTERVAL_US = 20_000                   # 50 Hz state and reference
ARRIVED_M = 0.10                                 # within the estimate's noise (docs/sensors.md)
ARRIVED_RAD = math.radians(2.0)
SETTLE_S = 2.0                                   # at rest on each waypoint before moving on
TILTED_HOVER_S = 5.0
LEG_TIMEOUT_S = 40.0                             # simulated seconds

#: The paper's simulation 2 (Section V): positions [m] in its world frame, roll/pitch/yaw [rad].
PAPER_WAYPOINTS = (
    ("V1", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ("V2", (0.0, 3.0, 1.0), (0.0, -math.pi / 2, 0.0)),
    ("V3", (2.0, 3.0, 1.0), (-math.pi / 4, 0.0, -math.pi / 4)),
    ("V4", (2.0, 0.0, 0.0), (-1.41, -1.08, 0.25)),
    ("V5", (0.0, 0.0, 0.0), (0.31, -1.08, 0.25)),
)


def ned_setpoint(position_W_m, rpy_rad, altitude_m: float) -> tuple[tuple[float, float, float], list[float]]:
    """A waypoint in the paper's frames, raised by altitude_m -> (NED position, NED/FRD quaternion)."""
    x, y, z = position_W_m
    p_NED = tuple(frames.ned_from_world((x, y, z + altitude_m)).tolist())
    q_WB = rot_to_quat(euler_rpy_to_rot(*rpy_rad))
    return p_NED, frames.q_ned_frd_from_q_wb(q_WB).tolist()


def attitude_error_rad(q_a, q_b) -> float:
    """Angle of the rotation between two unit quaternions [rad]."""
    dot = abs(sum(a * b for a, b in zip(q_a, q_b)))
    return 2.0 * math.acos(min(1.0, dot))


@dataclass
class Errors:
    """Tracking errors over one phase: state against the vehicle's own reference."""

    position_m: list[float] = field(default_factory=list)
    attitude_rad: list[float] = field(default_factory=list)

    def summary(self) -> str:
        if not self.position_m:
            return "no samples"
        p, a = np.array(self.position_m), np.degrees(np.array(self.attitude_rad or [0.0]))
        return (f"tracking |p - p_ref| max {100 * p.max():.1f} cm rms {100 * np.sqrt(np.mean(p ** 2)):.1f} cm, "
                f"attitude max {a.max():.2f} deg rms {np.sqrt(np.mean(a ** 2)):.2f} deg")


class Vehicle:
    """The vehicle as this ground station sees it: latest messages, setpoints it streams."""

    def __init__(self, url: str) -> None:
        self.mav = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.latest: dict[str, object] = {}
        self.position_NED: tuple[float, float, float] | None = None
        self.q_NED: list[float] | None = None
        self._next_setpoint = 0.0
        self._pending_state: dict[int, tuple[float, float, float]] = {}
        self._pending_att: dict[int, list[float]] = {}
        self._targets: dict[int, tuple[float, float, float]] = {}
        self._att_targets: dict[int, list[float]] = {}
        self.errors: Errors | None = None

    @property
    def time_s(self) -> float:
        """Simulated time of the last state message [s]."""
        msg = self.latest.get("LOCAL_POSITION_NED")
        return msg.time_boot_ms / 1000.0 if msg is not None else 0.0

    def pump(self, seconds: float) -> None:
        """Receive for `seconds` (wall), streaming the setpoints every SETPOINT_PERIOD_S."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if self.position_NED is not None and now >= self._next_setpoint:
                self._send_setpoints()
                self._next_setpoint = now + SETPOINT_PERIOD_S
            msg = self.mav.recv_match(blocking=True, timeout=max(0.0, min(end - now, 0.01)))
            if msg is not None:
                self._handle(msg)
            if now >= end:
                return

    def _send_setpoints(self) -> None:
        self.mav.mav.set_position_target_local_ned_send(0, *TARGET, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                                                        *self.position_NED, 0, 0, 0, 0, 0, 0, 0, 0)
        if self.q_NED is not None:
            self.mav.mav.set_attitude_target_send(0, *TARGET, ATTITUDE_ONLY, self.q_NED, 0, 0, 0, 0)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        self.latest[kind] = msg
        if kind == "STATUSTEXT":
            print(f"  vehicle says: {msg.text}")
        elif kind == "LOCAL_POSITION_NED":
            self._pair(self._pending_state, self._targets, msg.time_boot_ms, (msg.x, msg.y, msg.z), "p")
        elif kind == "POSITION_TARGET_LOCAL_NED":
            self._pair(self._targets, self._pending_state, msg.time_boot_ms, (msg.x, msg.y, msg.z), "p")
        elif kind == "ATTITUDE_QUATERNION":
            self._pair(self._pending_att, self._att_targets, msg.time_boot_ms, [msg.q1, msg.q2, msg.q3, msg.q4], "q")
        elif kind == "ATTITUDE_TARGET":
            self._pair(self._att_targets, self._pending_att, msg.time_boot_ms, list(msg.q), "q")

    def _pair(self, mine: dict, other: dict, stamp: int, value, what: str) -> None:
        """State and reference of the same tick (same time_boot_ms) -> one error sample."""
        if stamp in other:
            a, b = value, other.pop(stamp)
            if self.errors is not None:
                if what == "p":
                    self.errors.position_m.append(math.dist(a, b))
                else:
                    self.errors.attitude_rad.append(attitude_error_rad(a, b))
        else:
            mine[stamp] = value
            for old in [k for k in mine if k < stamp - 1000]:
                del mine[old]

    def _request(self, send, is_reply, what: str, retries: int = 3):
        """send() up to `retries` times, 1 s apart, until a message with is_reply(msg) arrives."""
        for attempt in range(retries):
            send(attempt)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                msg = self.mav.recv_match(blocking=True, timeout=0.05)
                if msg is None:
                    continue
                self._handle(msg)
                if is_reply(msg):
                    return msg
        raise RuntimeError(f"no {what}")

    def command(self, command: int, *params: float, retries: int = 3) -> int:
        """COMMAND_LONG -> the COMMAND_ACK result (retried like MAVSDK: 3 tries)."""
        p = list(params) + [0.0] * (7 - len(params))
        return self._request(lambda attempt: self.mav.mav.command_long_send(*TARGET, command, attempt, *p),
                             lambda msg: msg.get_type() == "COMMAND_ACK" and msg.command == command,
                             f"COMMAND_ACK for command {command}", retries).result

    def set_param(self, name: str, value: float) -> float:
        """PARAM_SET (a float parameter) -> the value the vehicle reports back in PARAM_VALUE."""
        return self._request(
            lambda attempt: self.mav.mav.param_set_send(*TARGET, name.encode(), value, M.MAV_PARAM_TYPE_REAL32),
            lambda msg: msg.get_type() == "PARAM_VALUE" and msg.param_id == name,
            f"PARAM_VALUE for {name}").param_value

    def wait(self, condition, timeout_s: float, what: str) -> None:
        """Pump until condition(); timeout_s in simulated seconds (and a wall-clock backstop)."""
        started_s, wall_deadline = self.time_s, time.monotonic() + 10 * timeout_s + 30
        while not condition():
            if self.time_s - started_s > timeout_s or time.monotonic() > wall_deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            self.pump(0.02)

    def hold_for(self, sim_seconds: float) -> None:
        self.wait(lambda t0=self.time_s: self.time_s - t0 >= sim_seconds, sim_seconds + 10, "time to pass")

    def at(self, p_NED, q_NED) -> bool:
        pos, att = self.latest.get("LOCAL_POSITION_NED"), self.latest.get("ATTITUDE_QUATERNION")
        if pos is None or att is None:
            return False
        return (math.dist((pos.x, pos.y, pos.z), p_NED) < ARRIVED_M
                and (q_NED is None or attitude_error_rad([att.q1, att.q2, att.q3, att.q4], q_NED) < ARRIVED_RAD))

    def setpoint_error(self, p_NED, q_NED) -> str:
        pos, att = self.latest["LOCAL_POSITION_NED"], self.latest["ATTITUDE_QUATERNION"]
        e_p = math.dist((pos.x, pos.y, pos.z), p_NED)
        e_q = math.degrees(attitude_error_rad([att.q1, att.q2, att.q3, att.q4], q_NED))
        return f"at rest {100 * e_p:.2f} cm and {e_q:.2f} deg from the setpoint"


def measure_round_trip(vehicle: Vehicle, count: int) -> tuple[float, float]:
    """COMMAND_LONG -> COMMAND_ACK round trips [ms] of a harmless command: (median, p99)."""
    samples = []
    for _ in range(count):
        t0 = time.perf_counter()
        vehicle.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, retries=1)
        samples.append((time.perf_counter() - t0) * 1000.0)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(math.ceil(0.99 * len(samples))) - 1)]


def fly(url: str, altitude_m: float, rtt_count: int) -> int:
    vehicle = Vehicle(url)
    print(f"waiting for a vehicle on {url} ...")
    hb = vehicle.mav.wait_heartbeat(timeout=30)
    if hb is None:
        print("no heartbeat: is `tiltquad sim` running?")
        return 1
    print(f"connected to system {vehicle.mav.target_system} (autopilot {hb.autopilot}, mode "
          f"{vehicle.mav.flightmode})")
    for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
                   M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_ATTITUDE_TARGET):
        vehicle.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, TELEMETRY_INTERVAL_US)
    median, p99 = measure_round_trip(vehicle, rtt_count)
    print(f"COMMAND_LONG -> COMMAND_ACK round trip over {rtt_count} commands: median {median:.2f} ms, "
          f"p99 {p99:.2f} ms")

    vehicle.wait(lambda: "HOME_POSITION" in vehicle.latest and "SYS_STATUS" in vehicle.latest and
                 vehicle.latest["SYS_STATUS"].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK,
                 30, "the vehicle to be armable")
    home_alt_m = vehicle.latest["HOME_POSITION"].altitude / 1000.0
    # As MAVSDK's set_takeoff_altitude() does (MIS_TAKEOFF_ALT: the climb of a take-off without an altitude).
    takeoff_m = vehicle.set_param("MIS_TAKEOFF_ALT", altitude_m)
    if vehicle.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != M.MAV_RESULT_ACCEPTED:
        print("arming refused")
        return 1
    print(f"[{vehicle.time_s:6.1f} s] armed; MIS_TAKEOFF_ALT = {takeoff_m:g} m; taking off")
    # PX4's take-off altitude is AMSL: home altitude plus the height wanted.
    if vehicle.command(M.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan,
                       home_alt_m + altitude_m) != M.MAV_RESULT_ACCEPTED:
        print("take-off refused")
        return 1
    vehicle.wait(lambda: vehicle.mav.flightmode == "TAKEOFF", 10, "TAKEOFF")
    vehicle.wait(lambda: vehicle.mav.flightmode == "LOITER", 30, "the take-off to complete")
    # As PX4, Hold begins NAV_MC_ALT_RAD below the take-off altitude and climbs the rest.
    vehicle.wait(lambda: abs(-vehicle.latest["LOCAL_POSITION_NED"].z - altitude_m) < 0.1, 10, "the take-off altitude")
    print(f"[{vehicle.time_s:6.1f} s] at {-vehicle.latest['LOCAL_POSITION_NED'].z:.2f} m, holding")

    results = []
    vehicle.position_NED, vehicle.q_NED = ned_setpoint(*PAPER_WAYPOINTS[0][1:], altitude_m)
    vehicle.pump(0.3)                          # setpoints stream before the switch (PX4's rule)
    if vehicle.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) != M.MAV_RESULT_ACCEPTED:
        print("OFFBOARD refused")
        return 1
    vehicle.wait(lambda: vehicle.mav.flightmode == "OFFBOARD", 5, "OFFBOARD")
    print(f"[{vehicle.time_s:6.1f} s] OFFBOARD: position and attitude targets streamed together")

    previous = "start"
    legs = [(name, *ned_setpoint(p, rpy, altitude_m), SETTLE_S) for name, p, rpy in PAPER_WAYPOINTS]
    # Then the fully actuated party trick: the same place, rolled 30 degrees.
    legs.append(("V5 rolled 30 deg", *ned_setpoint(PAPER_WAYPOINTS[-1][1], (math.radians(30.0), 0.0, 0.0),
                                                   altitude_m), TILTED_HOVER_S))
    for name, p_NED, q_NED, hold_s in legs:
        vehicle.errors = Errors()
        vehicle.position_NED, vehicle.q_NED = p_NED, q_NED
        t0 = vehicle.time_s
        vehicle.wait(lambda: vehicle.at(p_NED, q_NED), LEG_TIMEOUT_S, f"{name}")
        reached = vehicle.time_s - t0
        vehicle.hold_for(hold_s)
        line = (f"[{vehicle.time_s:6.1f} s] {previous} -> {name}: reached in {reached:.1f} s; "
                f"{vehicle.errors.summary()}; {vehicle.setpoint_error(p_NED, q_NED)}")
        print(line)
        results.append((name, vehicle.errors, vehicle.setpoint_error(p_NED, q_NED)))
        previous = name

    vehicle.position_NED, vehicle.q_NED = None, None     # stop streaming: LAND takes over
    vehicle.errors = None
    if vehicle.command(M.MAV_CMD_NAV_LAND) != M.MAV_RESULT_ACCEPTED:
        print("landing refused")
        return 1
    print(f"[{vehicle.time_s:6.1f} s] landing")
    vehicle.wait(lambda: not vehicle.mav.motors_armed(), 60, "landed and disarmed")
    print(f"[{vehicle.time_s:6.1f} s] landed and disarmed")
    print("summary (state against the vehicle's own reference while moving; final error at rest):")
    for name, errors, final in results:
        print(f"  {name:18s} {errors.summary()}; {final}")
    vehicle.mav.close()
    return 0


def start_sim(speed: float) -> subprocess.Popen:
    """`tiltquad sim` for instance 0 on PX4 SITL's ports, as a child process."""
    cmd = [sys.executable, "-m", "tools.cli", "sim", "--speed", str(speed), "--status-interval", "0"]
    return subprocess.Popen(cmd)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="udpin:127.0.0.1:14540",
                        help="pymavlink connection (default: the API link of instance 0)")
    parser.add_argument("--altitude", type=float, default=2.0, help="flight altitude the path is raised by [m]")
    parser.add_argument("--rtt-count", type=int, default=200, help="commands timed for the round trip")
    parser.add_argument("--start-sim", action="store_true", help="start `tiltquad sim` first, stop it at the end")
    parser.add_argument("--speed", type=float, default=1.0, help="real-time factor of the started sim")
    args = parser.parse_args(argv)
    sim = start_sim(args.speed) if args.start_sim else None
    try:
        return fly(args.connect, args.altitude, args.rtt_count)
    except (RuntimeError, KeyboardInterrupt) as exc:
        print(f"demo stopped: {exc}")
        return 1
    finally:
        if sim is not None:
            sim.send_signal(signal.SIGINT)
            sim.wait(timeout=20)


if __name__ == "__main__":
    sys.exit(main())
