"""The compiled stream encoder against its specification, TelemetryBuilder: the same frames, byte
for byte, over the paper's square (pitch at -90 deg, headings of both signs, velocities of both signs)
flown from homes in both hemispheres."""

import pytest

from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.codec import Codec
from gcs_bridge.core import BridgeCore, LinkConfig, frame_unsigned
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ
from gcs_bridge.telemetry_fast import FAST_MESSAGE_IDS
from tools.bench import fly_square_offboard

HOMES = {"zurich": {}, "south-west": {"SIM_HOME_LAT": -33.45, "SIM_HOME_LON": -70.66, "SIM_HOME_ALT": 520.0}}


def flying_vehicle(home: dict) -> Vehicle:
    vehicle = Vehicle(ParameterTable(home))
    fly_square_offboard(vehicle)        # arms, climbs 1.5 m, flies the paper's square with its attitudes
    return vehicle


@pytest.mark.parametrize("home", HOMES.values(), ids=HOMES.keys())
def test_every_compiled_frame_is_the_specifications(home):
    vehicle = flying_vehicle(home)
    core = BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, ("127.0.0.1", 14550))])
    mav = core.links[0].codec.mav
    ids = sorted(FAST_MESSAGE_IDS)
    compared = 0
    for tick in range(30_000):
        if tick % 47 == 0:
            view = core.telemetry.view(vehicle.snapshot())
            seq0 = tick % 256
            frames = core._fast.frames(ids, seq0, mav.srcSystem, mav.srcComponent, vehicle.time_us,
                                       core.telemetry.origin, vehicle.params["VEH_GRAVITY"])
            for i, msg_id in enumerate(ids):
                mav.seq = (seq0 + i) % 256
                payload = core.telemetry.payload(msg_id, view)
                expected = (frame_unsigned(mav, *payload) if payload is not None       # TIMESYNC packs itself
                            else core.links[0].codec.encode(core.telemetry.build(msg_id, view)))
                assert frames[i] == expected, (msg_id, tick)
                compared += 1
            assert core._fast.joined(ids, seq0, mav.srcSystem, mav.srcComponent, vehicle.time_us,
                                     core.telemetry.origin, vehicle.params["VEH_GRAVITY"]) == b"".join(frames)
        vehicle.step()
    assert compared == len(ids) * 639


def test_a_message_it_does_not_encode_is_left_to_the_builder():
    vehicle = flying_vehicle({})
    core = BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, ("127.0.0.1", 14550))])
    heartbeat, attitude = 0, min(FAST_MESSAGE_IDS)
    frames = core._fast.frames([heartbeat, attitude, heartbeat], 0, 1, 1, vehicle.time_us, core.telemetry.origin, 9.81)
    assert frames[0] is None and frames[2] is None and frames[1] is not None and frames[1][4] == 1   # seq 0 + 1
    assert core._fast.joined([heartbeat, attitude], 0, 1, 1, vehicle.time_us, core.telemetry.origin, 9.81) is None
    assert core._fast.joined([attitude], 1, 1, 1, vehicle.time_us, core.telemetry.origin, 9.81) == frames[1]


def test_the_links_send_the_same_datagrams_with_and_without_the_compiled_encoder():
    cores = []
    for compiled in (True, False):
        vehicle = flying_vehicle({})
        cores.append(BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, ("127.0.0.1", 14550)),
                                          LinkConfig("api", ONBOARD_LINK_RATES_HZ, ("127.0.0.1", 14540),
                                                     phase_us=6000)],
                                compiled_telemetry=compiled))
    assert cores[0]._fast is not None and cores[1]._fast is None
    sent = [[], []]
    for _ in range(3000):               # every stream of both links, HEARTBEAT and the 0.5 Hz ones included
        for core, out in zip(cores, sent):
            core.vehicle.step()
            core.tick(core.vehicle.time_us)
            out.extend((link, address, datagram) for link, destinations, datagrams in core.take_outgoing()
                       for address in destinations for datagram in datagrams)
    messages = sum(len(Codec(255).decode(datagram).messages) for _, _, datagram in sent[0])
    assert messages > 1500 and sent[0] == sent[1]
    assert [link.codec.mav.seq for link in cores[0].links] == [link.codec.mav.seq for link in cores[1].links]
