"""Ground-control example for a fleet: fly every vehicle of `tiltquad sim --count N` at once.

Plain pymavlink, one connection per vehicle on its API/offboard link (vehicle k of the fleet
sends to 14540 + k, as PX4 SITL's instances do), all read from one loop: arm each, take it off,
stream it a position setpoint of its own (a ring of radius --radius around its start, each at
its own height) and switch it to OFFBOARD; when every vehicle is there, print each one's
LOCAL_POSITION_NED (in its own local frame, from its own start) and GLOBAL_POSITION_INT (its
own geodetic home moved by that), which tell the vehicles apart.

    tiltquad sim --count 10               # one process, ten vehicles
    python -m tools.fleet_demo --count 10
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import sys
import time

os.environ["MAVLINK20"] = "1"     # before pymavlink loads

from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
POSITION_ONLY = 0b110111111000                   # type_mask: x, y, z used; the rest ignored
SETPOINT_PERIOD_S = 0.05                         # 20 Hz, as MAVSDK streams
COMMAND_RETRY_S = 1.0
PX4_OFFBOARD, PX4_AUTO, PX4_AUTO_LOITER = 6, 4, 3     # PX4 custom main mode, AUTO sub mode


class FleetVehicle:
    """One vehicle's API link: the latest message of each type, and its target."""

    def __init__(self, host: str, port: int, system_id: int, target_ned_m: tuple[float, float, float]) -> None:
        self.system_id = system_id
        self.target_ned_m = target_ned_m
        self.master = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=255, source_component=190)
        self.latest: dict[str, object] = {}
        self.acked: dict[int, int] = {}

    def receive(self) -> None:
        while (msg := self.master.recv_msg()) is not None:
            if msg.get_srcSystem() != self.system_id:
                continue
            self.latest[msg.get_type()] = msg
            if msg.get_type() == "COMMAND_ACK":
                self.acked[msg.command] = msg.result

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.master.mav.command_long_send(self.system_id, 1, command, 0, *p)

    def send_setpoint(self) -> None:
        self.master.mav.set_position_target_local_ned_send(0, self.system_id, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                                                           *self.target_ned_m, 0, 0, 0, 0, 0, 0, 0, 0)

    def mode(self) -> tuple[int, int] | None:
        """(PX4 main mode, sub mode) of the latest HEARTBEAT."""
        hb = self.latest.get("HEARTBEAT")
        return None if hb is None else ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF)

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def hovering(self) -> bool:
        """In the air and holding (PX4's AUTO.LOITER): a take-off done."""
        state = self.latest.get("EXTENDED_SYS_STATE")
        return (state is not None and state.landed_state == M.MAV_LANDED_STATE_IN_AIR
                and self.mode() == (PX4_AUTO, PX4_AUTO_LOITER))

    def error_m(self) -> float:
        p = self.latest.get("LOCAL_POSITION_NED")
        return math.inf if p is None else math.dist((p.x, p.y, p.z), self.target_ned_m)

    def report(self) -> dict:
        p, g = self.latest["LOCAL_POSITION_NED"], self.latest["GLOBAL_POSITION_INT"]
        return {"system_id": self.system_id, "target_ned_m": list(self.target_ned_m),
                "local_ned_m": [p.x, p.y, p.z], "lat_deg": g.lat * 1e-7, "lon_deg": g.lon * 1e-7,
                "relative_alt_m": g.relative_alt * 1e-3}


def targets(count: int, radius_m: float, altitude_m: float) -> list[tuple[float, float, float]]:
    """Vehicle k's setpoint [m, NED, its local frame]: on a ring of radius_m, 0.25 m above the one before."""
    return [(radius_m * math.cos(2 * math.pi * k / count), radius_m * math.sin(2 * math.pi * k / count),
             -(altitude_m + 0.25 * k)) for k in range(count)]


class Fleet:
    """All the vehicles' links, pumped from one loop; the setpoints stream while it waits."""

    def __init__(self, vehicles: list[FleetVehicle]) -> None:
        self.vehicles = vehicles
        self.streaming = False
        self._next_setpoint = 0.0

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        ports = [v.master.port for v in self.vehicles]
        while (left := end - time.monotonic()) > 0:
            if self.streaming and time.monotonic() >= self._next_setpoint:
                self._next_setpoint = time.monotonic() + SETPOINT_PERIOD_S
                for v in self.vehicles:
                    v.send_setpoint()
            select.select(ports, [], [], min(left, SETPOINT_PERIOD_S))
            for v in self.vehicles:
                v.receive()

    def until(self, condition, timeout_s: float, what: str, retry=None) -> None:
        """Pump until condition(v) holds for every vehicle; retry(v) every COMMAND_RETRY_S for those it does not."""
        deadline, next_retry = time.monotonic() + timeout_s, 0.0
        while not all(condition(v) for v in self.vehicles):
            if time.monotonic() > deadline:
                late = [v.system_id for v in self.vehicles if not condition(v)]
                raise TimeoutError(f"{what}: not within {timeout_s:g} s for system ids {late}")
            if retry is not None and time.monotonic() >= next_retry:
                next_retry = time.monotonic() + COMMAND_RETRY_S
                for v in self.vehicles:
                    if not condition(v):
                        retry(v)
            self.pump(0.05)


def fly(host: str, api_port: int, first_system_id: int, count: int, radius_m: float, altitude_m: float,
        tolerance_m: float, timeout_s: float, land: bool) -> list[dict]:
    """Fly the fleet to its setpoints; returns each vehicle's report (FleetVehicle.report)."""
    fleet = Fleet([FleetVehicle(host, api_port + k, first_system_id + k, target)
                   for k, target in enumerate(targets(count, radius_m, altitude_m))])
    try:
        fleet.until(lambda v: "HEARTBEAT" in v.latest, timeout_s, "a heartbeat")
        print(f"fleet_demo: {count} vehicles, system ids {first_system_id}-{first_system_id + count - 1}", flush=True)
        fleet.until(FleetVehicle.armed, timeout_s, "armed",
                    retry=lambda v: v.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        fleet.until(lambda v: v.acked.get(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED, timeout_s, "take-off",
                    retry=lambda v: v.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan))
        fleet.until(FleetVehicle.hovering, timeout_s, "the take-off to complete")
        print("fleet_demo: every vehicle has taken off; streaming their setpoints", flush=True)
        fleet.streaming = True
        fleet.pump(0.5)                   # setpoints stream before the switch (PX4's offboard rule)
        fleet.until(lambda v: v.mode() == (PX4_OFFBOARD, 0), timeout_s, "OFFBOARD",
                    retry=lambda v: v.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                              PX4_OFFBOARD))
        fleet.until(lambda v: v.error_m() < tolerance_m, timeout_s, "every setpoint reached")
        reports = [v.report() for v in fleet.vehicles]
        for r in reports:
            n, e, d = r["local_ned_m"]
            print(f"  system id {r['system_id']:3d}: LOCAL_POSITION_NED {n:6.2f} {e:6.2f} {d:6.2f} m, "
                  f"GLOBAL_POSITION_INT {r['lat_deg']:.7f} {r['lon_deg']:.7f} {r['relative_alt_m']:.2f} m", flush=True)
        if land:
            fleet.streaming = False
            fleet.until(lambda v: not v.armed(), 4 * timeout_s, "landed and disarmed",
                        retry=lambda v: v.command(M.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan))
            print("fleet_demo: every vehicle has landed", flush=True)
        return reports
    finally:
        for v in fleet.vehicles:
            v.master.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=10, help="vehicles in the fleet (default 10)")
    parser.add_argument("--host", default="127.0.0.1", help="where the vehicles' API links send (this host)")
    parser.add_argument("--api-port", type=int, default=14540, help="vehicle 0's API link send-to port (+k for k)")
    parser.add_argument("--system-id", type=int, default=1, help="vehicle 0's system id (default 1)")
    parser.add_argument("--radius", type=float, default=1.0, help="the setpoints' ring around each start [m]")
    parser.add_argument("--altitude", type=float, default=2.0, help="vehicle 0's setpoint height [m]")
    parser.add_argument("--tolerance", type=float, default=0.1, help="a setpoint is reached within this [m]")
    parser.add_argument("--timeout", type=float, default=60.0, help="each step's timeout [s of wall time]")
    parser.add_argument("--land", action="store_true", help="land every vehicle at the end")
    parser.add_argument("--json", action="store_true", help="print the reports as JSON at the end")
    args = parser.parse_args(argv)
    try:
        reports = fly(args.host, args.api_port, args.system_id, args.count, args.radius, args.altitude,
                      args.tolerance, args.timeout, args.land)
    except TimeoutError as exc:
        print(f"fleet_demo: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(reports))
    return 0


if __name__ == "__main__":
    sys.exit(main())
