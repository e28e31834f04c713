"""A ground station for tests and scripts: a pymavlink connection to one vehicle, read by a
background thread, with PX4's commands and modes, a setpoint stream, and waits in simulated
time (the pytest plugin's `tiltquad_link`, tools.pytest_plugin).
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections import deque
from typing import Callable

# pymavlink picks MAVLink 1 or 2 when mavutil is first imported; the vehicle speaks MAVLink 2.
os.environ.setdefault("MAVLINK20", "1")

MAV_RESULT_ACCEPTED = 0
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
FORCE_ARM_MAGIC = 21196
#: PX4's custom modes (main, sub; px4_custom_mode.h), by the names PX4 and QGroundControl give
#: them (AUTO.LOITER is "HOLD").
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "ACRO": (5, 0), "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0), "TAKEOFF": (4, 2), "HOLD": (4, 3), "MISSION": (4, 4), "RTL": (4, 5), "LAND": (4, 6),
    "FOLLOW_TARGET": (4, 8), "PRECLAND": (4, 9),
}
#: The names `mode` reads: these, ORBIT (POSCTL.ORBIT), which MAV_CMD_DO_ORBIT starts, not DO_SET_MODE,
#: and TERMINATION, shown after a flight termination.
_MODE_NAMES = {**{v: k for k, v in PX4_MODES.items()}, (3, 1): "ORBIT", (10, 0): "TERMINATION"}
#: A STATUSTEXT's text field [characters]: a longer text comes in chunks of it (MAVLink 2).
STATUSTEXT_CHUNK = 50
#: Texts of which some chunks are still awaited; past this the oldest is given up.
_PENDING_TEXTS = 16
#: How long takeoff() waits for the HOME_POSITION it asks for [s, wall clock].
HOME_TIMEOUT_S = 10.0
#: A vehicle whose process has ended is read this much longer [s]: the last datagrams it sent.
_LAST_WORDS_S = 0.2
#: A vehicle that has sent nothing for this long [s, wall clock] is not answering: waits end.
SILENT_VEHICLE_S = 5.0
# type_mask of SET_POSITION_TARGET_LOCAL_NED: use position (and yaw if given), ignore the rest.
_POSITION_ONLY = 0x1F8 | 0x800          # ignore velocity, acceleration and yaw rate
_IGNORE_YAW = 0x400
_READ_BATCH = 64                        # messages the reader takes in before it wakes the waiters
_STREAM_CHECK_S = 0.001                 # how often a setpoint stream looks at the clocks [s]


class VehicleGone(RuntimeError):
    """The vehicle a wait was for stopped answering: its process ended, or it went silent."""


class GroundLink:
    """A pymavlink connection to one vehicle, read by a background thread.

    `latest[name]` is the newest message of each type; `sim_time_s` the vehicle's time_boot_ms
    (simulated time) of the newest message that carries it. Commands wait for their
    COMMAND_ACK. Heartbeats go out at 1 Hz as a ground station's do.
    """

    def __init__(self, url: str, system_id: int = 1, *, source_system: int = 255, source_component: int = 190,
                 heartbeat_hz: float = 1.0, vehicle_gone: Callable[[], str | None] | None = None) -> None:
        """vehicle_gone: says why the vehicle cannot answer any more (its process ended), None
        while it can; the waits end with that reason (the harness's vehicles have one)."""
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
        self._text_chunks: dict[int, dict[int, str]] = {}
        self.sim_time_s = 0.0
        self._heard_s: float | None = None            # when the vehicle last sent anything [s, wall]
        self._vehicle_gone = vehicle_gone
        self._gone_at: float | None = None            # when vehicle_gone first said so [s, wall]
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
                        self._heard_s = time.monotonic()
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
            self._take_text(msg)

    def _take_text(self, msg) -> None:
        """A STATUSTEXT, or a chunk of a longer text: chunks share an id and the last one is
        shorter than a message's 50 characters (MAVLink 2); statustexts gets the whole text."""
        if not msg.id:
            self.statustexts.append(msg.text)
            return
        chunks = self._text_chunks.setdefault(msg.id, {})
        chunks[msg.chunk_seq] = msg.text
        if len(msg.text) < STATUSTEXT_CHUNK:
            self.statustexts.append("".join(chunks[k] for k in sorted(chunks)))
            del self._text_chunks[msg.id]
        elif len(self._text_chunks) > _PENDING_TEXTS:         # ends lost: forget the oldest
            del self._text_chunks[next(iter(self._text_chunks))]

    def wait_for(self, predicate: Callable[[], bool], wall_timeout_s: float) -> bool:
        """Wait (wall clock) until predicate() holds; re-checked on every batch of messages.
        VehicleGone if the vehicle stops answering first (SILENT_VEHICLE_S, or vehicle_gone)."""
        deadline = time.monotonic() + wall_timeout_s
        with self._changed:
            while not predicate():
                now = time.monotonic()
                if now >= deadline:
                    return False
                self._check_vehicle(now)
                self._changed.wait(min(deadline - now, 0.1))
            return True

    def _check_vehicle(self, now: float) -> None:
        gone = self._vehicle_gone() if self._vehicle_gone is not None else None
        if gone is not None:            # what it sent last may still be on its way to the reader
            self._gone_at = self._gone_at or now
            if now - self._gone_at < _LAST_WORDS_S:
                return
        elif self._heard_s is not None and now - self._heard_s > SILENT_VEHICLE_S:
            gone = f"nothing from system {self.system_id} for {now - self._heard_s:.1f} s (is the vehicle running?)"
        if gone is not None:
            raise VehicleGone(f"{gone}; last messages: {list(self.statustexts)[-3:]}")

    def wait_heartbeat(self, timeout_s: float = 10.0):
        if not self.wait_for(lambda: "HEARTBEAT" in self.latest, timeout_s):
            raise TimeoutError(f"no HEARTBEAT from system {self.system_id} within {timeout_s:g} s")
        return self.latest["HEARTBEAT"]

    def wait_until(self, condition: Callable[[GroundLink], bool], timeout_s: float, what: str = "",
                   wall_timeout_s: float | None = None) -> float:
        """Wait until condition(link) holds, at most timeout_s of *simulated* time.

        Returns the simulated time [s] it held at. TimeoutError after timeout_s simulated seconds,
        or after wall_timeout_s (default 10 + 10 x timeout_s) of wall time; VehicleGone when the
        vehicle stops answering: its process ended (vehicle_gone), or SILENT_VEHICLE_S of silence.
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
        return _MODE_NAMES.get((main, sub), f"{main}.{sub}")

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
        """MAV_CMD_DO_SET_MODE with PX4's custom mode for name (a key of PX4_MODES: "POSCTL",
        "HOLD", "MISSION", "RTL", ...)."""
        if name not in PX4_MODES:
            raise ValueError(f"mode {name!r}: PX4's are {', '.join(PX4_MODES)}")
        main, sub = PX4_MODES[name]
        return self.command(176, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def set_mode_offboard(self) -> int:
        return self.set_mode("OFFBOARD")

    def takeoff(self, height_m: float | None = None) -> int:
        """MAV_CMD_NAV_TAKEOFF to height_m above home (None: PX4's MIS_TAKEOFF_ALT, as MAVSDK's
        takeoff). The command's altitude is above mean sea level: home's, from HOME_POSITION,
        plus height_m."""
        altitude_m = math.nan
        if height_m is not None:
            with self._changed:
                self.latest.pop("HOME_POSITION", None)          # the home now, not the one streamed last
            if self.command(512, 242) != MAV_RESULT_ACCEPTED or not self.wait_for(
                    lambda: "HOME_POSITION" in self.latest, HOME_TIMEOUT_S):
                raise TimeoutError(f"no HOME_POSITION from system {self.system_id}: no home to climb from")
            altitude_m = self.latest["HOME_POSITION"].altitude * 1e-3 + height_m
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
