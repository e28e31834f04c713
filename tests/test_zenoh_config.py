"""The zenoh configs: explicit endpoints, multicast off, the default port scheme, the options."""

import argparse
import json

import pytest

from tools import zenoh_config as zc


def get(conf, key):
    return json.loads(conf.get_json(key))


def parse(add, argv):
    parser = argparse.ArgumentParser()
    add(parser)
    return parser.parse_args(argv)


def test_vehicle_instances_listen_on_loopback_by_default_with_a_non_blocking_queue():
    args = parse(zc.add_vehicle_arguments, [])
    for instance in (0, 3):
        conf = zc.vehicle_config(args, instance)
        assert get(conf, "mode") == "peer"
        assert get(conf, "listen/endpoints") == [f"tcp/127.0.0.1:{7448 + instance}"]
        assert get(conf, "connect/endpoints") == []
        assert get(conf, "scouting/multicast/enabled") is False
        assert get(conf, "transport/link/tx/queue/congestion_control/drop/wait_before_drop") == 0
        assert get(conf, "transport/link/tx/queue/size/data") == 16


def test_vehicle_options_replace_listen_and_add_connect():
    args = parse(zc.add_vehicle_arguments, ["--zenoh-listen", "tcp/0.0.0.0:9000", "--zenoh-connect",
                                            "tcp/10.0.0.1:7447", "--zenoh-connect", "tcp/10.0.0.2:7447"])
    conf = zc.vehicle_config(args, 5)
    assert get(conf, "listen/endpoints") == ["tcp/0.0.0.0:9000"]
    assert get(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    client = zc.vehicle_config(parse(zc.add_vehicle_arguments, ["--zenoh-mode", "client", "--zenoh-connect",
                                                                "tcp/10.0.0.1:7447"]), 0)
    assert get(client, "mode") == "client" and get(client, "listen/endpoints") == []
    assert get(client, "connect/timeout_ms") == zc.CLIENT_CONNECT_TIMEOUT_MS


def test_tools_connect_to_instance_zero_unless_told():
    conf = zc.client_config(parse(zc.add_client_arguments, []))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7448"] and get(conf, "listen/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    conf = zc.client_config(parse(zc.add_client_arguments, ["--connect", "tcp/127.0.0.1:7449", "--connect",
                                                            "tcp/127.0.0.1:7450", "--listen", "tcp/127.0.0.1:9"]))
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7449", "tcp/127.0.0.1:7450"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9"]


def test_a_client_neither_listens_nor_goes_without_a_router():
    with pytest.raises(ValueError, match="client"):
        zc.session_config(mode="client", listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"])
    with pytest.raises(ValueError, match="client"):
        zc.session_config(mode="client")
    with pytest.raises(ValueError, match="mode"):
        zc.session_config(mode="broker")
