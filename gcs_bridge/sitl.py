"""PX4 SITL's link layout for vehicle instance i, and a bridge wired that way.

Instance i is system i + 1 with two links: the GCS link listens on 18570 + i and sends to
14550 (QGroundControl, MAVProxy), the API/offboard link listens on 14580 + i and sends to
14540 + i (MAVSDK, offboard scripts), as PX4's px4-rc.mavlink numbers them. Loopback only
unless another host is given. The vehicles of a fleet are consecutive instances: every GCS
link sends to the same port (one ground station sees them all, by system id), and each API
link to a port of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gcs_bridge.core import BridgeCore
from gcs_bridge.links import LinkConfig
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ
from gcs_bridge.udp import UdpBridge, UdpHub

GCS_LOCAL_PORT = 18570
GCS_REMOTE_PORT = 14550
API_LOCAL_PORT = 14580
API_REMOTE_PORT = 14540
LOOPBACK = "127.0.0.1"
#: When each link's streams go out [us after a multiple of their period]. zenoh's periodic
#: topics go out on the multiples themselves (gcs_bridge.zenoh_bus); the links 3 and 6 ms
#: later, so that no tick carries two of the three bursts (one that did cost 0.6-1 ms, most of
#: a 1 kHz slot).
GCS_LINK_PHASE_US = 3000
API_LINK_PHASE_US = 6000


@dataclass(frozen=True)
class SitlPorts:
    """Local (listen) and remote (send-to) UDP ports of the GCS and API links."""

    gcs_local: int
    gcs_remote: int
    api_local: int
    api_remote: int

    @staticmethod
    def for_instance(instance: int) -> "SitlPorts":
        return SitlPorts(GCS_LOCAL_PORT + instance, GCS_REMOTE_PORT, API_LOCAL_PORT + instance,
                         API_REMOTE_PORT + instance)

    def for_vehicle(self, index: int) -> "SitlPorts":
        """The ports of vehicle `index` of a fleet whose vehicle 0 has these, as PX4 SITL numbers
        instances: the listen ports and the API link's send-to port one up per vehicle (0 stays 0:
        any listen port, no send-to port), the GCS link's send-to port shared (for_instance(i).for_vehicle(k) is
        for_instance(i + k))."""
        def up(port: int) -> int:
            return port + index if port else 0
        return SitlPorts(up(self.gcs_local), self.gcs_remote, up(self.api_local), up(self.api_remote))


def system_id_for_instance(instance: int) -> int:
    return instance + 1


def sitl_bridge(vehicle, ports: SitlPorts, host: str = LOOPBACK, remote_host: str = LOOPBACK,
                link_clock_us=None, spread_bursts: bool = True, stagger_us: int = 0,
                hub: UdpHub | None = None, ftp_root: Path | None = None) -> UdpBridge:
    """A BridgeCore for `vehicle` with PX4 SITL's two links, on UDP sockets bound to `host`,
    polled by `hub` (None: one of its own), serving the files under ftp_root by MAVLink FTP
    (None: none).

    spread_bursts: the links stream at GCS_LINK_PHASE_US and API_LINK_PHASE_US, later by
    stagger_us (a fleet gives each vehicle its own, so that their bursts fall on different
    ticks); False: on the multiples of their periods, with zenoh's topics. That suits
    lockstep: it has no slot to keep short, and with the bursts on the same ticks, fewer ticks
    have work and the quiet ones between run in one kernel call (15-20 % faster).
    Not yet attached: call .attach(vehicle) (or the hub's attach) to poll it from the loop.
    """
    gcs_phase_us, api_phase_us = ((GCS_LINK_PHASE_US + stagger_us, API_LINK_PHASE_US + stagger_us)
                                  if spread_bursts else (0, 0))
    # Send-to port 0: no default remote; the link streams to the ground stations that talk to it.
    links = [LinkConfig("gcs", GCS_LINK_RATES_HZ, (remote_host, ports.gcs_remote) if ports.gcs_remote else None,
                        gcs_phase_us),
             LinkConfig("api", ONBOARD_LINK_RATES_HZ, (remote_host, ports.api_remote) if ports.api_remote else None,
                        api_phase_us)]
    core = BridgeCore(vehicle, links, link_clock_us=link_clock_us, ftp_root=ftp_root)
    return UdpBridge(core, [(host, ports.gcs_local), (host, ports.api_local)], hub=hub)
