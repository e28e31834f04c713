"""Fleets in one process: the same ticks as each vehicle alone, PX4 SITL's ports per instance, a
home of its own per vehicle, one poller for every link, staggered bursts in real time; and
`tiltquad sim --count N` flown by a pymavlink script and by the harness."""

import json
import math
import socket
import subprocess
import sys

import numpy as np
import pytest
from numba.core import config as numba_config

from controller.trajectories import paper_simulation_2
from firmware_sim.fleet import Fleet
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.pacing import RealtimePacer
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.codec import Codec, mavlink
from gcs_bridge.sitl import SitlPorts
from tools import fleet as fleet_tools
from tools.ports import free_port, free_port_run

M = mavlink
LOOPBACK = "127.0.0.1"


def geodetic_ne(lat0_deg, lon0_deg, north_m, east_m):
    """(lat, lon) [deg] of a north/east offset (the projection takes W's x north, y west)."""
    return geodetic_from_local(lat0_deg, lon0_deg, north_m, -east_m)


def flying(params=None, system_id=1):
    v = Vehicle(ParameterTable(params or {}), system_id=system_id)
    v.fly_trajectory(paper_simulation_2().lifted(5.0))
    return v


def test_vehicle_k_of_a_fleet_has_the_ports_of_instance_i_plus_k():
    for instance in (0, 3):
        for k in range(4):
            assert SitlPorts.for_instance(instance).for_vehicle(k) == SitlPorts.for_instance(instance + k)
    assert SitlPorts.for_instance(2).for_vehicle(5) == SitlPorts(18577, 14550, 14587, 14547)
    assert SitlPorts(0, 9000, 0, 9100).for_vehicle(3) == SitlPorts(0, 9000, 0, 9103)      # any stays any


def test_start_positions_on_a_grid_or_as_listed():
    assert fleet_tools.grid_positions(5, 2.0) == [(0.0, 0.0), (0.0, 2.0), (0.0, 4.0), (2.0, 0.0), (2.0, 2.0)]
    assert fleet_tools.grid_positions(1) == [(0.0, 0.0)]
    assert fleet_tools.parse_positions("0,0; 5,-2.5", 2) == [(0.0, 0.0), (5.0, -2.5)]
    for text, count, why in (("0,0", 2, "1 positions for 2"), ("1,2,3", 1, "two finite"), ("a,b", 1, "N,E"),
                             ("nan,0", 1, "two finite")):
        with pytest.raises(ValueError, match=why):
            fleet_tools.parse_positions(text, count)
    with pytest.raises(ValueError, match="at least one"):
        fleet_tools.grid_positions(0)


def test_each_vehicle_is_its_own_instance_with_its_home_moved_to_its_start():
    positions = [(0.0, 0.0), (0.0, 30.0), (-40.0, 10.0)]
    vehicles = fleet_tools.make_vehicles(4, {"SIM_HOME_LAT": 10.0, "CTL_KP3": 12.0}, positions)
    assert [v.system_id for v in vehicles] == [5, 6, 7]
    for v, (north_m, east_m) in zip(vehicles, positions):
        assert (v.params["SIM_HOME_LAT"], v.params["SIM_HOME_LON"]) == geodetic_ne(
            10.0, ParameterTable()["SIM_HOME_LON"], north_m, east_m)
        assert v.params["CTL_KP3"] == 12.0
        assert v.state["truth"]["p_W_m"].tolist() == [0.0, 0.0, 0.0]          # each at its own origin
    lat = [v.params["SIM_HOME_LAT"] for v in vehicles]
    assert lat[0] == 10.0 and abs(lat[1] - 10.0) < 1e-9 and lat[2] < 10.0 - 3e-4       # 40 m south: 0.00036 deg


def test_a_fleet_runs_each_vehicle_s_ticks_bit_for_bit_as_it_runs_alone(kernel_calls):
    """Two different vehicles stepped together (in uneven steps, with a fleet task between) and
    each alone: the same ticks, byte for byte."""
    params = [{}, {"CTL_KP3": 14.0, "SIM_HOME_LAT": 48.0}]
    alone = []
    for k, p in enumerate(params):
        v = flying(p, system_id=k + 1)          # its own system id: its own sensors' noise
        v.step(3000)
        alone.append(v.state.tobytes())
    f = Fleet([flying(p, system_id=k + 1) for k, p in enumerate(params)])
    seen = []
    f.add_task(100, seen.append)
    kernel_calls[0] = 0
    for n in (1, 7, 992, 2000):
        f.step(n)
    assert [v.state.tobytes() for v in f.vehicles] == alone
    assert f.time_us == 3_000_000 == f.vehicles[1].time_us and f.tick_index == 3000
    assert seen == [10_000 * k for k in range(1, 301)]          # after every 10th tick of all the vehicles
    assert kernel_calls[0] < 2 * 3000 / 5                       # the quiet ticks between still run in batches


def test_a_fleet_is_of_one_clock_and_distinct_system_ids():
    with pytest.raises(ValueError, match="ticks at"):
        Fleet([Vehicle(), Vehicle(ParameterTable({"SYS_LOOP_HZ": 500}), system_id=2)])
    late = Vehicle(system_id=2)
    late.step(3)
    with pytest.raises(ValueError, match="from 3000 us"):
        Fleet([Vehicle(), late])
    with pytest.raises(ValueError, match="share a system id"):
        Fleet([Vehicle(), Vehicle()])
    with pytest.raises(ValueError, match="at least one"):
        Fleet([])


def test_the_real_time_pacer_counts_a_fleet_s_late_ticks_on_every_vehicle():
    f = Fleet([Vehicle(system_id=k + 1) for k in range(3)])
    now = [0]

    def sleep(seconds):
        now[0] += max(int(seconds * 1e9), 1000)

    def stop():
        if f.tick_index == 5:
            now[0] += 3_000_000                       # the 5th tick's slot comes 3 ms late
        return False

    RealtimePacer(f, clock_ns=lambda: now[0], sleep_s=sleep).run(stop, max_ticks=20)
    late = f.counters["late_ticks"]
    assert f.tick_index == 20 and late >= 1 and f.counters["overruns"] >= 1
    assert all(v.counters["late_ticks"] == late and v.tick_index == 20 for v in f.vehicles)


@pytest.fixture
def sinks():
    """sinks(count): a bound socket at the shared GCS send-to port and one at each vehicle's API
    send-to port -> (vehicle 0's ports, the sockets); closed after the test."""
    socks = []

    def make(count):
        gcs_remote, api_remote = free_port(), free_port_run(count)
        for port in (gcs_remote, *range(api_remote, api_remote + count)):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(sock)
            sock.bind((LOOPBACK, port))
            sock.setblocking(False)
        return SitlPorts(0, gcs_remote, 0, api_remote), socks[-count - 1:]
    yield make
    for sock in socks:
        sock.close()


def received(sock):
    out = []
    while True:
        try:
            out += Codec(255, 190).decode(sock.recv(65535)).messages
        except BlockingIOError:
            return out


def test_one_hub_reads_every_vehicle_s_links_and_each_answers_for_itself(sinks):
    ports, socks = sinks(3)
    with fleet_tools.FleetLinks(fleet_tools.make_vehicles(0, {}, [(0, 0)] * 3), ports, lockstep=True) as links:
        links.attach(100)
        assert len(links.hub.bridges) == 3 and all(b.hub is links.hub for b in links.bridges)
        links.fleet.step(1)
        gcs = received(socks[0])                      # one ground station hears all three
        assert {m.get_srcSystem() for m in gcs if m.get_type() == "HEARTBEAT"} == {1, 2, 3}
        for sock in socks[1:]:
            assert {m.get_srcSystem() for m in received(sock)} == {socks.index(sock)}
        api_1 = links.bridges[1].local_addresses[1]
        socks[2].sendto(Codec(255, 190).encode(M.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
                        api_1)
        links.fleet.step(10)                          # the fleet's poll, after tick 10
        assert [v.armed for v in links.fleet.vehicles] == [False, True, False]
        acks = [m for m in received(socks[2]) if m.get_type() == "COMMAND_ACK"]
        assert [(a.get_srcSystem(), a.command, a.result) for a in acks] == [(2, 400, 0)]
        assert links.stats()["commands"] == 1


def test_in_real_time_each_vehicle_s_bursts_go_out_on_ticks_of_their_own(sinks):
    count = 10
    ports, socks = sinks(count)
    vehicles = fleet_tools.make_vehicles(0, {}, fleet_tools.grid_positions(count), realtime=True)
    with fleet_tools.FleetLinks(vehicles, ports, lockstep=False) as links:
        links.attach()
        links.fleet.step(40)
        for sock in socks:
            received(sock)
        senders_by_tick = []
        for _ in range(20):                           # one period of the 50 Hz GCS streams
            links.fleet.step(1)
            senders_by_tick.append({m.get_srcSystem() for m in received(socks[0]) if m.get_type() == "ATTITUDE"})
    # Vehicle k's GCS link streams 3 + k ms into each 20 ms (after ticks 43 + k, of ticks 41-60):
    # one vehicle a tick, every one once.
    assert sorted(len(s) for s in senders_by_tick) == [0] * 10 + [1] * 10
    assert [(tick, *s) for tick, s in enumerate(senders_by_tick, 41) if s] == [(43 + k, 1 + k) for k in range(count)]


def run_sim(*args):
    gcs, api, api_remote = (free_port_run(3) for _ in range(3))
    cmd = [sys.executable, "-m", "tools.cli", "sim", "--gcs-port", str(gcs), "--gcs-remote-port", str(free_port()),
           "--api-port", str(api), "--api-remote-port", str(api_remote), "--no-zenoh", "--status-interval", "0", *args]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return result.returncode, result.stdout + result.stderr, (gcs, api, api_remote)


def test_sim_count_runs_consecutive_instances_each_on_its_ports_and_home():
    code, output, (gcs, api, api_remote) = run_sim("--count", "3", "--instance", "4", "--spacing", "10",
                                                   "--lockstep", "--duration", "0.3")
    assert code == 0, output
    assert "3 vehicles, instances 4-6, system ids 5-7" in output and "stopped at t      0.3 s | 3 vehicles" in output
    for k in range(3):
        line = next(line for line in output.splitlines() if line.startswith(f"  system id {5 + k}:"))
        assert f"udp 127.0.0.1:{gcs + k} ->" in line and f"udp 127.0.0.1:{api + k} -> {api_remote + k}" in line
    assert "starts N 0 E 10 m" in output and "starts N 10 E 0 m" in output


@pytest.mark.parametrize("args, why", [
    (("--count", "0"), "at least one vehicle"),
    (("--count", "2", "--positions", "1,1"), "1 positions for 2 vehicles"),
    (("--count", "2", "--spacing", "-1"), "must be finite and >= 0"),
])
def test_a_fleet_that_cannot_be_laid_out_is_refused_before_it_starts(args, why):
    code, output, _ = run_sim(*args, "--duration", "0.1")
    assert code == 2 and why in output and "system id" not in output


# As plain Python (NUMBA_DISABLE_JIT=1) a tick costs ~2.3 ms: ten vehicles in real time tick at about
# 1/25 of the wall's speed, and the wall-clock guards of a real-time fleet grow with it.
FLEET_GUARD_SCALE = 25 if numba_config.DISABLE_JIT else 1


def test_a_pymavlink_script_flies_ten_vehicles_of_one_process_each_to_its_own_setpoint(tiltquad_launch):
    """tools/fleet_demo.py against `tiltquad sim --count 10` in real time over loopback UDP:
    every vehicle armed, taken off and at its own OFFBOARD setpoint; each reports its own
    LOCAL_POSITION_NED (in its local frame) and GLOBAL_POSITION_INT (its home moved by that)."""
    fleet = tiltquad_launch(count=10, spacing_m=3.0, record=False)
    result = subprocess.run([sys.executable, "-m", "tools.fleet_demo", "--count", "10", "--api-port",
                             str(fleet.api_remote_port), "--tolerance", "0.1", "--json",
                             "--timeout", str(60 * FLEET_GUARD_SCALE)],
                            capture_output=True, text=True, timeout=300 * FLEET_GUARD_SCALE)
    assert result.returncode == 0, result.stdout + result.stderr + fleet.log_text()
    reports = json.loads(result.stdout.splitlines()[-1])
    assert [r["system_id"] for r in reports] == list(range(1, 11))
    home = ParameterTable()
    for r, (north_m, east_m) in zip(reports, fleet_tools.grid_positions(10, 3.0)):
        assert math.dist(r["local_ned_m"], r["target_ned_m"]) < 0.1
        # Its home is its start, SIM_HOME moved north_m, east_m; it flew from there.
        lat_deg, lon_deg = geodetic_ne(*geodetic_ne(home["SIM_HOME_LAT"], home["SIM_HOME_LON"], north_m, east_m),
                                       *r["local_ned_m"][:2])
        assert abs(r["lat_deg"] - lat_deg) < 2e-7 and abs(r["lon_deg"] - lon_deg) < 2e-7      # ~2 cm
        assert abs(r["relative_alt_m"] + r["local_ned_m"][2]) < 0.01
    assert len({(round(r["lat_deg"], 6), round(r["lon_deg"], 6)) for r in reports}) == 10
    assert len({tuple(np.round(r["local_ned_m"], 1)) for r in reports}) == 10


def test_the_harness_launches_a_lockstep_fleet_and_records_every_vehicle(tiltquad_launch):
    fleet = tiltquad_launch(count=3, lockstep=True, system_id=11, positions=[(0.0, 0.0), (0.0, 5.0), (5.0, 0.0)])
    assert [v.system_id for v in fleet] == [11, 12, 13] and len(fleet) == 3
    links = [vehicle.connect() for vehicle in fleet]
    for link in links:
        assert link.arm() == 0 and link.takeoff() == 0
    for link in links:
        link.wait_until(lambda gl: gl.mode == "HOLD" and gl.position_ned()[2] < -2.3, 30.0, "taken off")
    # Home is where each estimate was at arming: its start (5 m apart), to the GPS-level error.
    homes = [(link.latest["HOME_POSITION"].x, link.latest["HOME_POSITION"].y) for link in links]
    lat_lon = [(link.latest["HOME_POSITION"].latitude * 1e-7, link.latest["HOME_POSITION"].longitude * 1e-7)
               for link in links]
    for (north_m, east_m), (lat_deg, lon_deg), start in zip(homes, lat_lon, ((0.0, 0.0), (0.0, 5.0), (5.0, 0.0))):
        assert math.hypot(north_m, east_m) < 0.5                        # local: each vehicle's own origin
        expected = geodetic_ne(ParameterTable()["SIM_HOME_LAT"], ParameterTable()["SIM_HOME_LON"], *start)
        assert abs(lat_deg - expected[0]) < 5e-6 and abs(lon_deg - expected[1]) < 7e-6    # within 0.5 m
    report = fleet.stop()
    assert report.lossless
    assert {key.split("/")[1] for key in report.channels} == {"11", "12", "13"}
