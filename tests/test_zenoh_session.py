"""The zenoh session configs: explicit endpoints, multicast off, the default port scheme, the
command-line options, and a tool reaching a vehicle the way it would from another host."""

import argparse
import json
import time

import pytest
import zenoh

from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus import session as zs
from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
from tools.ports import free_port
from tools.record import Recorder

WAIT_S = 10.0


def get(conf, key):
    return json.loads(conf.get_json(key))


def parse(add, argv):
    parser = argparse.ArgumentParser()
    add(parser)
    return parser.parse_args(argv)


def test_vehicle_instances_listen_on_loopback_by_default_with_a_non_blocking_queue():
    args = parse(zs.add_vehicle_arguments, [])
    for instance in (0, 3):
        conf = zs.vehicle_config(args, instance)
        assert get(conf, "mode") == "peer"
        assert get(conf, "listen/endpoints") == [f"tcp/127.0.0.1:{7448 + instance}"] == [zs.vehicle_endpoint(instance)]
        assert get(conf, "connect/endpoints") == []
        assert get(conf, "scouting/multicast/enabled") is False
        assert get(conf, "transport/link/tx/queue/congestion_control/drop/wait_before_drop") == 0
        assert get(conf, "transport/link/tx/queue/size/data") == 16


def test_a_router_relays_with_the_vehicle_s_deep_queue_and_a_tool_keeps_zenoh_s():
    """A router relays a lockstep vehicle's bursts: 16 batches, as the vehicle's (zenoh's default of
    2 dropped samples on their way to a recorder that lagged a millisecond); it still waits before
    it drops, as zenoh does."""
    router = zs.session_config(mode="router", listen=["tcp/127.0.0.1:7447"])
    assert get(router, "transport/link/tx/queue/size/data") == 16
    assert get(router, "transport/link/tx/queue/congestion_control/drop/wait_before_drop") > 0
    tool = zs.client_config(parse(zs.add_client_arguments, []))
    assert get(tool, "transport/link/tx/queue/size/data") == get(zenoh.Config(), "transport/link/tx/queue/size/data")


def test_vehicle_options_replace_listen_and_add_connect():
    args = parse(zs.add_vehicle_arguments, ["--zenoh-listen", "tcp/0.0.0.0:9000", "--zenoh-connect",
                                            "tcp/10.0.0.1:7447", "--zenoh-connect", "tcp/10.0.0.2:7447"])
    conf = zs.vehicle_config(args, 5)
    assert get(conf, "listen/endpoints") == ["tcp/0.0.0.0:9000"]
    assert get(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    client = zs.vehicle_config(parse(zs.add_vehicle_arguments, ["--zenoh-mode", "client", "--zenoh-connect",
                                                                "tcp/10.0.0.1:7447"]), 0)
    assert get(client, "mode") == "client" and get(client, "listen/endpoints") == []
    assert get(client, "connect/timeout_ms") == zs.CLIENT_CONNECT_TIMEOUT_MS


def test_tools_connect_to_instance_zero_unless_told():
    conf = zs.client_config(parse(zs.add_client_arguments, []))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7448"] and get(conf, "listen/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    conf = zs.client_config(parse(zs.add_client_arguments, ["--connect", "tcp/127.0.0.1:7449", "--connect",
                                                            "tcp/127.0.0.1:7450", "--listen", "tcp/127.0.0.1:9"]))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7449", "tcp/127.0.0.1:7450"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9"]


def test_a_client_neither_listens_nor_goes_without_a_router():
    with pytest.raises(ValueError, match="client"):
        zs.session_config(mode="client", listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"])
    with pytest.raises(ValueError, match="client"):
        zs.session_config(mode="client")
    with pytest.raises(ValueError, match="mode"):
        zs.session_config(mode="broker")


def test_wait_connected_reports_a_missing_peer():
    with zs.open_session(zs.session_config(connect=[f"tcp/127.0.0.1:{free_port('tcp')}"])) as session:
        assert zs.wait_connected(session, 0.2) is False


@pytest.mark.parametrize("who_listens", ["vehicle", "recorder"])
def test_a_recorder_on_another_host_records_a_vehicle_over_tcp(tmp_path, who_listens):
    """The documented configs for two hosts, from the command-line options, with loopback standing
    in for the network: the vehicle listens on every interface and the recorder connects to its
    address, or the recorder listens and the vehicle connects to it. Every sample arrives."""
    port = free_port("tcp")
    if who_listens == "vehicle":
        vehicle_argv, tool_argv = ["--zenoh-listen", f"tcp/0.0.0.0:{port}"], ["--connect", f"tcp/127.0.0.1:{port}"]
    else:
        vehicle_argv = ["--zenoh-listen", f"tcp/127.0.0.1:{free_port('tcp')}", "--zenoh-connect",
                        f"tcp/127.0.0.1:{port}"]
        tool_argv = ["--listen", f"tcp/0.0.0.0:{port}", "--connect", f"tcp/127.0.0.1:{free_port('tcp')}"]
    vehicle_conf = zs.vehicle_config(parse(zs.add_vehicle_arguments, vehicle_argv), 0)
    tool_conf = zs.client_config(parse(zs.add_client_arguments, tool_argv))
    for conf in (vehicle_conf, tool_conf):
        assert get(conf, "scouting/multicast/enabled") is False
    vehicle = Vehicle(system_id=5)
    with zs.open_session(tool_conf) as session, ZenohPublisher.open(vehicle_conf, vehicle) as publisher:
        recorder = Recorder(session, tmp_path / "remote.mcap", key="tiltquad/5/**").start()
        assert zs.wait_connected(session, WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while not (publisher.matching("truth") and publisher.matching("events")):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        publisher.attach()
        vehicle.arm()
        vehicle.step(1000)
        while recorder.samples < publisher.samples and time.monotonic() < deadline + WAIT_S:
            time.sleep(0.02)
        report = recorder.stop()
    assert report.lossless and report.samples == publisher.samples == 6 * 100 + 2 * 10 + 1 + 1
    assert report.channels["tiltquad/5/truth"].first_seq == 0


def test_a_recorder_on_another_host_subscribes_to_a_whole_fleet_over_tcp(tmp_path):
    """`tiltquad sim --count 3 --zenoh-listen tcp/0.0.0.0:PORT`'s one session, with every vehicle's
    keys, and `tiltquad record --connect tcp/<host>:PORT` on tiltquad/**: every sample of every
    vehicle arrives, in order."""
    from gcs_bridge.sitl import SitlPorts
    from tools import fleet

    port = free_port("tcp")
    vehicle_conf = zs.vehicle_config(parse(zs.add_vehicle_arguments, ["--zenoh-listen", f"tcp/0.0.0.0:{port}"]), 0)
    tool_conf = zs.client_config(parse(zs.add_client_arguments, ["--connect", f"tcp/127.0.0.1:{port}"]))
    vehicles = fleet.make_vehicles(0, {}, fleet.grid_positions(3))
    with fleet.FleetLinks(vehicles, SitlPorts(0, free_port(), 0, free_port()), lockstep=True) as links, \
            zs.open_session(tool_conf) as session:
        links.publish(zs.open_session(vehicle_conf))
        recorder = Recorder(session, tmp_path / "fleet.mcap").start()
        assert zs.wait_connected(session, WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while not all(p.matching("truth") and p.matching("events") for p in links.publishers):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        links.attach(100)
        for v in vehicles:
            v.arm()
        links.fleet.step(1000)
        published = sum(p.samples for p in links.publishers)
        while recorder.samples < published and time.monotonic() < deadline + WAIT_S:
            time.sleep(0.02)
        report = recorder.stop()
    assert report.lossless and report.samples == published == 3 * (6 * 100 + 2 * 10 + 1 + 1)
    assert {key.split("/")[1] for key in report.channels} == {"1", "2", "3"}
