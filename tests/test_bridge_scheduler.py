"""gcs_bridge.telemetry.StreamScheduler, the parameter value encoding and modes."""

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.api import FlightMode
from firmware_sim.params import PARAM_SPECS, ParameterError, ParameterTable
from gcs_bridge import modes
from gcs_bridge.param_protocol import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, decode_value, encode_value
from gcs_bridge.sitl import API_LINK_PHASE_US, GCS_LINK_PHASE_US
from gcs_bridge.telemetry import (ATTITUDE, GCS_LINK_RATES_HZ, HEARTBEAT, HIGHRES_IMU, LOCAL_POSITION_NED,
                                  ONBOARD_LINK_RATES_HZ, StreamScheduler)

TICK_US = 1000


def run(scheduler, seconds, start_us=0):
    counts = {}
    for t in range(start_us, start_us + int(seconds * 1e6), TICK_US):
        if t >= scheduler.next_due_us:
            for msg_id in scheduler.pop_due(t):
                counts[msg_id] = counts.get(msg_id, 0) + 1
    return counts


@pytest.mark.parametrize("rates", [GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ])
def test_default_rates_hold_on_the_tick_grid(rates):
    counts = run(StreamScheduler(rates, TICK_US), 10.0)
    for msg_id, hz in rates.items():
        assert abs(counts[msg_id] - 10 * hz) <= 1, (msg_id, counts[msg_id])


def test_set_interval_stop_default_and_clamp():
    s = StreamScheduler(GCS_LINK_RATES_HZ, TICK_US)
    assert s.interval(ATTITUDE) == 20_000
    assert s.set_interval(ATTITUDE, -1, 0) == -1 and s.interval(ATTITUDE) == -1
    assert ATTITUDE not in run(s, 1.0)
    assert s.set_interval(ATTITUDE, 0, 0) == 20_000
    assert s.set_interval(HIGHRES_IMU, 100, 0) == TICK_US          # at most one per tick
    counts = run(s, 1.0)
    assert counts[HIGHRES_IMU] == 1000
    assert s.set_interval(HIGHRES_IMU, 0, 0) == -1                 # no default on this link: off


def test_next_due_is_the_earliest():
    s = StreamScheduler({HEARTBEAT: 1.0, LOCAL_POSITION_NED: 10.0}, TICK_US)
    assert s.next_due_us == 0
    assert s.pop_due(0) == [HEARTBEAT, LOCAL_POSITION_NED]
    assert s.next_due_us == 100_000
    s.set_interval(LOCAL_POSITION_NED, -1, 0)
    assert s.next_due_us == 1_000_000
    s.set_interval(HEARTBEAT, -1, 0)
    assert s.next_due_us == math.inf


def test_streams_of_one_rate_share_ticks_whenever_requested():
    s = StreamScheduler({}, TICK_US)
    s.set_interval(LOCAL_POSITION_NED, 20_000, 3_000)
    s.set_interval(ATTITUDE, 20_000, 17_000)
    sent = {LOCAL_POSITION_NED: [], ATTITUDE: []}
    for t in range(3_000, 200_000, TICK_US):
        for msg_id in s.pop_due(t):
            sent[msg_id].append(t)
    assert sent[LOCAL_POSITION_NED] == sent[ATTITUDE] == list(range(20_000, 200_000, 20_000))


def test_a_phase_shifts_the_grid_and_survives_stalls_and_new_requests():
    s = StreamScheduler({ATTITUDE: 100.0, HEARTBEAT: 1.0}, TICK_US, phase_us=5_000)
    sent = {ATTITUDE: [], HEARTBEAT: []}
    for t in range(0, 1_100_000, TICK_US):
        if t >= s.next_due_us:
            for msg_id in s.pop_due(t):
                sent[msg_id].append(t)
    assert sent[ATTITUDE] == list(range(5_000, 1_100_000, 10_000))
    assert sent[HEARTBEAT] == [5_000, 1_005_000]
    assert s.pop_due(1_500_000) == [ATTITUDE]                  # late: back on the shifted grid
    assert s.next_due_us == 1_505_000
    s.set_interval(LOCAL_POSITION_NED, 20_000, 1_501_000)
    assert s.pop_due(1_505_000) == [ATTITUDE, LOCAL_POSITION_NED]


def test_the_sitl_links_stream_on_other_ticks_than_each_other_and_zenoh():
    gcs = StreamScheduler(GCS_LINK_RATES_HZ, TICK_US, phase_us=GCS_LINK_PHASE_US)
    api = StreamScheduler(ONBOARD_LINK_RATES_HZ, TICK_US, phase_us=API_LINK_PHASE_US)
    # zenoh publishes its topics on the multiples of their periods, the fastest at ZN_RATE_* [Hz].
    table = ParameterTable()
    zenoh_period_us = 1_000_000 // max(int(table[spec.name]) for spec in table if spec.name.startswith("ZN_RATE_"))
    # The 30 Hz streams (LOCAL_POSITION_NED, ODOMETRY), whose period is no multiple of the others',
    # may join a burst: their grid drifts through every other.
    drifting = {msg_id for msg_id, hz in ONBOARD_LINK_RATES_HZ.items() if hz == 30.0}
    assert len(drifting) == 2
    busy = []
    for t in range(0, 2_000_000, TICK_US):
        gcs_due, api_due = gcs.pop_due(t), api.pop_due(t)
        bursts = ([n for n, due in ((len(gcs_due), gcs_due), (len(api_due), api_due)) if n > 1 and set(due) - drifting]
                  + ([1] if t % zenoh_period_us == 0 else []))
        assert len(bursts) <= 1, (t, gcs_due, api_due)
        busy.append(bool(gcs_due or api_due))
    assert sum(busy) > 2 * 150          # both links did stream


@pytest.mark.parametrize("spread", [True, False])
def test_sitl_bridges_spread_the_links_bursts_unless_in_lockstep(spread):
    from firmware_sim.vehicle import Vehicle
    from gcs_bridge.sitl import SitlPorts, sitl_bridge

    with sitl_bridge(Vehicle(), SitlPorts(0, 9, 0, 9), spread_bursts=spread) as bridge:
        gcs, api = (link.scheduler for link in bridge.core.links)
        # Every stream's first due time is its phase: the 1 Hz HEARTBEAT's grid starts there.
        assert (gcs.next_due_us, api.next_due_us) == ((GCS_LINK_PHASE_US, API_LINK_PHASE_US) if spread else (0, 0))


def test_a_stall_resumes_without_a_burst():
    s = StreamScheduler({LOCAL_POSITION_NED: 10.0}, TICK_US)
    s.pop_due(0)
    assert s.pop_due(5_000_000) == [LOCAL_POSITION_NED]       # five seconds late: one, not fifty
    assert s.next_due_us == 5_100_000


def f32(value: float) -> bytes:
    return struct.pack("<f", value)


def bytewise(n: int) -> bytes:
    return struct.pack("<i", n)


def test_param_values_encode_like_px4():
    table = ParameterTable()
    for spec in PARAM_SPECS:
        value_bytes, param_type = encode_value(spec, table[spec.name])
        if spec.is_int:
            assert param_type == MAV_PARAM_TYPE_INT32 and value_bytes == bytewise(int(table[spec.name]))
        else:
            assert param_type == MAV_PARAM_TYPE_REAL32 and value_bytes == f32(table[spec.name])
        # What goes out comes back as the same number (float32 precision for floats).
        assert decode_value(spec, value_bytes, param_type) == pytest.approx(table[spec.name], rel=1e-6)


@given(st.integers(-2**31, 2**31 - 1))
def test_every_int32_round_trips_bytewise(n):
    spec = ParameterTable.spec("CAL_GYRO0_ID")          # the whole int32 range
    value_bytes, param_type = encode_value(spec, n)
    assert decode_value(spec, value_bytes, param_type) == n


def test_int_params_written_as_plain_floats():
    spec = ParameterTable.spec("PWM_MAIN_MIN1")
    assert decode_value(spec, f32(1100.0), MAV_PARAM_TYPE_INT32) == 1100.0     # pymavlink's default C cast
    assert decode_value(spec, f32(1100.0), MAV_PARAM_TYPE_REAL32) == 1100.0
    assert decode_value(spec, bytewise(1100), MAV_PARAM_TYPE_INT32) == 1100.0


def test_param_writes_are_read_by_their_type_as_px4_reads_them():
    seed = ParameterTable.spec("SIM_SEED")
    assert decode_value(seed, bytewise(10_000_000), MAV_PARAM_TYPE_INT32) == 10_000_000    # bytes of a normal float
    assert decode_value(seed, bytewise(2**30), MAV_PARAM_TYPE_INT32) == 2**30              # bytes of 2.0
    assert decode_value(seed, bytewise(2_140_000_000), MAV_PARAM_TYPE_INT32) == 2_140_000_000   # a signalling NaN's
    assert decode_value(seed, f32(10_000_000.0), MAV_PARAM_TYPE_REAL32) == 10_000_000
    # A float parameter sent as INT32, and types PX4 does not take: refused.
    with pytest.raises(ParameterError, match="type mismatch"):
        decode_value(ParameterTable.spec("CTL_KP1"), bytewise(8), MAV_PARAM_TYPE_INT32)
    with pytest.raises(ParameterError, match="param type 4 unsupported"):
        decode_value(ParameterTable.spec("PWM_MAIN_MIN1"), f32(1100.0), 4)           # MAV_PARAM_TYPE_INT16


def test_custom_modes_round_trip():
    for mode in FlightMode:
        main, sub = modes.split_custom_mode(modes.custom_mode(mode))
        # TRAJECTORY shows as AUTO.MISSION, which a request means as MISSION
        assert modes.mode_from_px4(main, sub) is (FlightMode.MISSION if mode is FlightMode.TRAJECTORY else mode)
    assert modes.custom_mode(FlightMode.OFFBOARD) == 6 << 16
    assert modes.custom_mode(FlightMode.HOLD) == 4 << 16 | 3 << 24
    assert modes.mode_from_px4(modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.MISSION) is FlightMode.MISSION
    assert modes.mode_from_px4(modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.RTL) is FlightMode.RTL
    assert modes.mode_from_px4(modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.READY) is None
    assert modes.px4_mode_name(4, 4) == "AUTO.MISSION"
    assert modes.base_mode(FlightMode.HOLD, armed=True) & modes.MODE_FLAG_SAFETY_ARMED

