"""Vehicles in one process, as `tiltquad sim --count N` runs them (and the bench measures them).

Vehicle k of a fleet starting at instance i is instance i + k: system id i + k + 1, PX4 SITL's
ports for that instance (gcs_bridge.sitl), its state on zenoh under tiltquad/<system id>/ (one
session for the process). Each starts at its own place: its local frame's origin, the geodetic
home SIM_HOME_LAT/LON moved there (firmware_sim.geodesy, the projection GLOBAL_POSITION_INT uses), so
LOCAL_POSITION_NED starts at zero for every vehicle, as on PX4, and GLOBAL_POSITION_INT tells
them apart. One Fleet ticks them; their links share one UdpHub. In real time vehicle k's links
and topics go out k ticks after vehicle 0's, so that the fleet's bursts spread over the ticks.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from firmware_sim.fleet import Fleet
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.sitl import LOOPBACK, SitlPorts, sitl_bridge, system_id_for_instance
from gcs_bridge.udp import UdpBridge, UdpHub

if TYPE_CHECKING:           # for the annotations: a fleet without zenoh does not load it
    import zenoh

    from gcs_bridge.zenoh_bus.publisher import ZenohPublisher

#: The grid's spacing when none is given [m]: well clear of each other's rotors (0.29 m arms).
DEFAULT_SPACING_M = 2.0


def grid_positions(count: int, spacing_m: float = DEFAULT_SPACING_M) -> list[tuple[float, float]]:
    """(north, east) [m] of `count` vehicles on a square grid, row by row: ceil(sqrt(count))
    vehicles a row, spacing_m apart, vehicle 0 at the origin."""
    if count < 1:
        raise ValueError(f"--count {count}: at least one vehicle")
    if not (math.isfinite(spacing_m) and spacing_m >= 0.0):
        raise ValueError(f"--spacing {spacing_m:g}: must be finite and >= 0")
    columns = math.ceil(math.sqrt(count))
    return [(row * spacing_m, column * spacing_m) for row, column in (divmod(k, columns) for k in range(count))]


def parse_positions(text: str, count: int) -> list[tuple[float, float]]:
    """'N,E;N,E;...' [m] -> one (north, east) per vehicle; exactly `count` of them."""
    try:
        positions = [tuple(float(x) for x in item.split(",")) for item in text.split(";") if item.strip()]
    except ValueError:
        raise ValueError(f"--positions {text!r}: expected N,E;N,E;... in metres") from None
    if any(len(p) != 2 or not all(map(math.isfinite, p)) for p in positions):
        raise ValueError(f"--positions {text!r}: each position is two finite numbers, N,E [m]")
    if len(positions) != count:
        raise ValueError(f"--positions gives {len(positions)} positions for {count} vehicles")
    return positions


def home_overrides(params: ParameterTable, north_m: float, east_m: float) -> dict[str, float]:
    """SIM_HOME_LAT/LON moved north_m, east_m from the table's (the projection's y is west)."""
    lat_deg, lon_deg = geodetic_from_local(params["SIM_HOME_LAT"], params["SIM_HOME_LON"], north_m, -east_m)
    return {"SIM_HOME_LAT": lat_deg, "SIM_HOME_LON": lon_deg}


def make_vehicles(first_instance: int, overrides: dict[str, float], positions: Sequence[tuple[float, float]],
                  realtime: bool = False) -> list[Vehicle]:
    """One vehicle per start position, instances from first_instance on, each with `overrides`
    and its own home; realtime: vehicle k's commander runs k ticks after vehicle 0's (in
    lockstep together, so that the quiet ticks between run in one call of the kernel).
    ParameterError for a bad override."""
    base = ParameterTable(overrides)
    return [Vehicle(params=ParameterTable({**overrides, **home_overrides(base, north_m, east_m)}),
                    system_id=system_id_for_instance(first_instance + k), commander_phase_ticks=k if realtime else 0)
            for k, (north_m, east_m) in enumerate(positions)]


class FleetLinks:
    """A fleet's vehicles with PX4 SITL's two links each, on one hub, and their zenoh publishers
    on one session: what `tiltquad sim` runs. Close it (or use `with`) to release the sockets."""

    def __init__(self, vehicles: Sequence[Vehicle], ports: SitlPorts, *, lockstep: bool, host: str = LOOPBACK,
                 remote_host: str = LOOPBACK, ftp_root: Path | None = None) -> None:
        """ports: vehicle 0's (SitlPorts.for_vehicle gives the others'). ftp_root: the files MAVLink
        FTP serves (a fleet's vehicle under ftp_root/<system id>; None: no FTP). OSError if a port
        is taken."""
        self.fleet = Fleet(vehicles)
        self.lockstep = lockstep
        self.hub = UdpHub()
        self.bridges: list[UdpBridge] = []
        self.publishers: list[ZenohPublisher] = []
        self.session: zenoh.Session | None = None

        def clock() -> int:            # peers' liveness, judged in wall time as ground stations live
            return time.monotonic_ns() // 1000
        def files(vehicle: Vehicle) -> Path | None:
            if ftp_root is None:
                return None
            return Path(ftp_root) if len(vehicles) == 1 else Path(ftp_root) / str(vehicle.system_id)
        try:
            for k, vehicle in enumerate(vehicles):
                self.bridges.append(sitl_bridge(vehicle, ports.for_vehicle(k), host=host, remote_host=remote_host,
                                                link_clock_us=clock, spread_bursts=not lockstep,
                                                stagger_us=self.stagger_ticks(k) * vehicle.dt_us, hub=self.hub,
                                                ftp_root=files(vehicle)))
        except OSError:
            self.close()
            raise

    def stagger_ticks(self, index: int) -> int:
        """How many ticks after vehicle 0's vehicle `index`'s bursts go out (as its commander's,
        make_vehicles; 0 in lockstep)."""
        return 0 if self.lockstep else index

    def publish(self, session: zenoh.Session) -> None:
        """A ZenohPublisher per vehicle on `session` (the fleet's; closed with it)."""
        from gcs_bridge.zenoh_bus.publisher import ZenohPublisher

        self.session = session
        for bridge in self.bridges:
            core = bridge.core
            self.publishers.append(ZenohPublisher(session, core.vehicle, link_stats=lambda core=core: core.stats))

    def enable_signing(self, key: bytes, timestamp_10us: int) -> None:
        for bridge in self.bridges:
            bridge.core.enable_signing(key, timestamp_10us)

    def attach(self, poll_hz: int | None = None) -> None:
        """Poll the links from the fleet's loop (poll_hz; None: every tick), and publish."""
        self.hub.attach(self.fleet, poll_hz)
        for k, publisher in enumerate(self.publishers):
            publisher.attach(self.stagger_ticks(k), self.fleet)

    def wait(self, timeout_s: float) -> None:
        """The pacer's sleep: the hub's wait over every link."""
        self.hub.wait(timeout_s)

    def stats(self) -> dict[str, int]:
        """The links' statistics, summed over the fleet."""
        total: dict[str, int] = {}
        for bridge in self.bridges:
            for key, value in bridge.core.stats.items():
                total[key] = total.get(key, 0) + value
        return total

    def close(self) -> None:
        for bridge in self.bridges:
            bridge.close()
        for publisher in self.publishers:
            publisher.close()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> FleetLinks:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
