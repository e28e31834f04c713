"""The zenoh encoding: layout, the gather from the typed state, round trips for all inputs,
sequence numbers and their wrap, rejections, enumerations, the JSON form."""

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_sim.api import EventKind, FlightMode, LandedState, Severity
from firmware_sim.commander import Phase
from firmware_sim.state import BOARD_STATE
from gcs_bridge.zenoh_bus import encoding as enc, schema
from gcs_bridge.zenoh_bus.encoding import ChannelStats, SampleBlock

PERIODIC = [t for t in schema.TOPICS if not t.is_event]
FILLED = [t for t in PERIODIC if not any(f.source for f in t.fields)]       # setpoint, status, link
GATHERED = [t for t in PERIODIC if all(f.source for f in t.fields)]         # truth, reference, ...
LOOSE = settings(deadline=None, max_examples=60)        # the first example may compile the kernel



def _span(path) -> tuple[int, int]:
    """(offset, size) of a BOARD_STATE field in the record's bytes."""
    dtype, offset = BOARD_STATE, 0
    for part in path:
        dtype, at_ = dtype.fields[part][:2]
        offset += at_
    return offset, dtype.itemsize


#: Every byte a topic gathers, anywhere else zero (the whole record is larger than hypothesis draws).
SPANS = sorted({_span(f.source) for t in GATHERED for f in t.fields})


def _record(raw: bytes) -> np.void:
    data, k = bytearray(BOARD_STATE.itemsize), 0
    for offset, size in SPANS:
        data[offset:offset + size] = raw[k:k + size]
        k += size
    return np.frombuffer(bytes(data), dtype=BOARD_STATE)[0]


state_records = st.binary(min_size=sum(n for _, n in SPANS), max_size=sum(n for _, n in SPANS)).map(_record)


def at(record, path):
    for part in path:
        record = record[part]
    return np.asarray(record)


def zeros_state() -> np.ndarray:
    return enc.state_bytes(np.zeros(1, BOARD_STATE)[0])


def test_header_layout_is_the_documented_one():
    truth = schema.TOPICS_BY_NAME["truth"]
    state = np.zeros(1, BOARD_STATE)
    state[0]["truth"]["p_W_m"] = (-7.0, 1.0, 2.0)
    block = SampleBlock([truth])
    block.stamp(enc.state_bytes(state[0]), 2**40 + 5)
    payload = bytes(block.payload("truth"))
    assert payload[:2] == b"TQ"
    assert payload[2] == schema.SCHEMA_VERSION == 7
    assert payload[3] == truth.id
    assert struct.unpack_from("<I", payload, 4)[0] == 0
    assert struct.unpack_from("<Q", payload, 8)[0] == 2**40 + 5
    assert len(payload) == 16 + truth.dtype.itemsize == enc.payload_size(truth)
    assert struct.unpack_from("<3d", payload, 16) == (-7.0, 1.0, 2.0)     # p_W_m, the first field


@LOOSE
@given(state=state_records, time_us=st.integers(0, 2**63 - 1))
def test_every_gathered_topic_carries_the_states_fields_bit_for_bit(state, time_us):
    block = SampleBlock(GATHERED)
    block.stamp(enc.state_bytes(state), time_us)
    for topic in GATHERED:
        sample = enc.decode(bytes(block.payload(topic.name)))
        assert (sample.topic, sample.seq, sample.time_us) == (topic, 0, time_us)
        for f in topic.fields:
            got, want = np.asarray(sample.values[f.name]), at(state, f.source)
            assert got.shape == want.shape == f.shape and got.dtype == want.dtype
            assert got.tobytes() == want.tobytes(), (topic.name, f.name)


@LOOSE
@given(data=st.data())
def test_every_filled_topic_round_trips_whatever_floats_it_holds(data):
    block = SampleBlock(FILLED + GATHERED[:1])          # with a gathered topic between them: offsets move
    written = {}
    for topic in FILLED:
        n = topic.dtype.itemsize // 8
        written[topic.name] = np.array(data.draw(st.lists(st.floats(), min_size=n, max_size=n)))
        block.values(topic.name)[:] = written[topic.name]
    block.stamp(zeros_state(), 17)
    for topic in FILLED:
        sample = enc.decode(bytes(block.payload(topic.name)))
        for name, where in enc.value_slices(topic).items():
            np.testing.assert_array_equal(np.atleast_1d(sample.values[name]), written[topic.name][where])


@LOOSE
@given(first=st.integers(0, enc.SEQ_MODULO - 1), n=st.integers(1, 4))
def test_sequence_numbers_count_up_per_topic_and_wrap_at_32_bits(first, n):
    topics = PERIODIC[:3]
    block = SampleBlock(topics)
    block.seqs[:] = first, 0, enc.SEQ_MODULO - 1
    seen = []
    for _ in range(n):
        block.stamp(zeros_state(), 0)
        seen.append([enc.decode(bytes(block.payload(t.name))).seq for t in topics])
    assert seen == [[(first + i) % enc.SEQ_MODULO, i, (enc.SEQ_MODULO - 1 + i) % enc.SEQ_MODULO] for i in range(n)]


def test_only_a_topic_of_publisher_filled_floats_offers_values_and_events_are_not_blocks():
    with pytest.raises(ValueError, match="float64 fields"):
        SampleBlock(PERIODIC).values("truth")
    with pytest.raises(ValueError, match="encode_event"):
        SampleBlock([schema.EVENTS])
    with pytest.raises(TypeError, match="BOARD_STATE"):
        enc.state_bytes(np.zeros(1, schema.TOPICS_BY_NAME["truth"].dtype)[0])


@LOOSE
@given(seq=st.integers(0, 2**40), time_us=st.integers(0, 2**63 - 1), severity=st.sampled_from(list(Severity)),
       kind=st.sampled_from(list(EventKind)), text=st.text())
def test_events_round_trip_with_any_text(seq, time_us, severity, kind, text):
    sample = enc.decode(enc.encode_event(seq, time_us, severity, kind, text))
    assert (sample.topic, sample.seq, sample.time_us) == (schema.EVENTS, seq % enc.SEQ_MODULO, time_us)
    assert (sample.severity, sample.kind, sample.text) == (severity, kind, text)


@LOOSE
@given(first=st.integers(0, enc.SEQ_MODULO - 1), jumps=st.lists(st.integers(1, 10_000), max_size=30))
def test_channel_stats_count_exactly_the_samples_skipped_across_the_wrap(first, jumps):
    stats = ChannelStats("k")
    seq = first
    stats.add(seq)
    for jump in jumps:
        seq = (seq + jump) % enc.SEQ_MODULO
        stats.add(seq)
    assert stats.samples == len(jumps) + 1 and stats.reordered == 0
    assert stats.missing == sum(j - 1 for j in jumps) and stats.last_seq == seq
    assert len(stats.gaps) == min(enc.MAX_GAPS_LISTED, sum(j > 1 for j in jumps))


def test_channel_stats_count_repeats_and_late_samples_as_reordered():
    stats = ChannelStats("k")
    for seq in (5, 6, 7, 10, 11, 11, 9, 12):
        stats.add(seq)
    assert (stats.samples, stats.first_seq, stats.last_seq) == (8, 5, 12)
    assert stats.missing == 2 and stats.gaps == [(7, 2)] and stats.reordered == 2


def _payload(name: str = "reference") -> bytes:
    block = SampleBlock([schema.TOPICS_BY_NAME[name]])
    block.stamp(zeros_state(), 0)
    return bytes(block.payload(name))


@pytest.mark.parametrize("mutate, message", [
    (lambda p: b"XX" + p[2:], "magic"),
    (lambda p: p[:2] + bytes([schema.SCHEMA_VERSION + 1]) + p[3:], "version"),
    (lambda p: p[:2] + bytes([2]) + p[3:], "version"),         # version 2 had no estimate topic
    (lambda p: p[:3] + bytes([2]) + p[4:], "topic id"),        # 2 was version 1's estimate topic: never reused
    (lambda p: p[:-8], "bytes, expected"),
    (lambda p: p[:10], "shorter than the header"),
])
def test_decode_refuses_what_is_not_a_sample_of_this_version(mutate, message):
    with pytest.raises(schema.SchemaError, match=message):
        enc.decode(mutate(_payload()))


@LOOSE
@given(topic=st.sampled_from(PERIODIC), n=st.integers(1, 40), time0=st.integers(0, 2**40))
def test_a_payload_of_several_samples_splits_into_them_in_order(topic, n, time0):
    block = SampleBlock([topic])
    made = []
    for i in range(n):
        block.stamp(zeros_state(), time0 + i)
        made.append(bytes(block.payload(topic.name)))
    assert enc.split(b"".join(made)) == made
    decoded = enc.decode_all(b"".join(made))
    assert [(s.topic, s.seq, s.time_us) for s in decoded] == [(topic, i, time0 + i) for i in range(n)]


def test_split_refuses_part_of_a_sample_a_mix_of_topics_and_a_foreign_sample():
    truth, reference = _payload("truth"), _payload()
    with pytest.raises(schema.SchemaError, match="not a whole number"):
        enc.split(truth + truth[:-1])
    with pytest.raises(schema.SchemaError, match="not a whole number"):
        enc.split(truth + reference)            # of other sizes: not whole samples of the first's
    mixed = bytearray(truth * 2)
    mixed[len(truth) + 3] = reference[3]
    with pytest.raises(schema.SchemaError, match="mixes topics"):
        enc.split(bytes(mixed))
    with pytest.raises(schema.SchemaError, match="magic"):
        enc.decode_all(truth + b"XX" + truth[2:])
    event = enc.encode_event(0, 0, Severity.INFO, EventKind.INFO, "one event, whatever its length")
    assert enc.split(event) == [event]


def test_decode_refuses_an_event_with_an_unknown_kind():
    payload = bytearray(enc.encode_event(0, 0, Severity.INFO, EventKind.INFO, "x"))
    payload[17] = len(schema.EVENT_KINDS)
    with pytest.raises(schema.SchemaError):
        enc.decode(bytes(payload))


def test_enumerations_cover_the_firmware_types_and_only_grew():
    assert set(schema.FLIGHT_MODES) == {m.value for m in FlightMode}
    assert schema.FLIGHT_MODES[:5] == ("HOLD", "POSITION", "TAKEOFF", "LAND", "OFFBOARD")    # version 1's codes
    assert schema.mode_code(FlightMode.TRAJECTORY) == 5
    assert set(schema.EVENT_KINDS) == {k.value for k in EventKind}
    assert [schema.phase_code(Phase(name)) for name in schema.PHASES] == list(range(len(Phase)))
    for state in LandedState:     # the codes are MAV_LANDED_STATE numbers
        assert schema.landed_state_code(state) == state.value
    assert [schema.mode_code(FlightMode(name)) for name in schema.FLIGHT_MODES] == list(range(len(FlightMode)))


def test_topics_name_state_fields_that_exist_with_their_units():
    assert schema.TOPICS_BY_NAME["estimate"].id not in (1, 2)          # its own topic, not version 1's id
    assert len({t.id for t in schema.TOPICS}) == len({t.name for t in schema.TOPICS}) == len(schema.TOPICS)
    for topic in schema.TOPICS:
        names = [f.name for f in topic.fields]
        assert len(names) == len(set(names)), topic.name
        assert all(not n.endswith("_name") for n in names)      # reserved for enumeration names in JSON
        for f in (f for f in topic.fields if f.source):
            state_value = at(np.zeros(1, BOARD_STATE)[0], f.source)
            assert (state_value.dtype, state_value.shape) == (f.dtype, f.shape), (topic.name, f.name)
    truth = schema.TOPICS_BY_NAME["truth"]
    assert {f.name: f.unit for f in truth.fields}["omega_B_radps"] == "rad/s"
    assert schema.TOPICS_BY_NAME["reference"].dtype["R_WD"].shape == (3, 3)
    with pytest.raises(ValueError, match="no unit"):
        schema.state_field("truth.q_WB", "a quaternion has no unit suffix")
    with pytest.raises(KeyError):
        schema.state_field("truth.no_such_field_m", "a field the state does not have")


def test_key_expressions_round_trip_and_foreign_keys_are_refused():
    assert schema.key_expr(3, "truth") == "tiltquad/3/truth"
    assert schema.parse_key("tiltquad/3/truth") == (3, "truth")
    assert schema.selector() == "tiltquad/**" and schema.selector(4) == "tiltquad/4/**"
    assert schema.parse_key("tiltquad/3/estimate") == (3, "estimate")
    for bad in ("tiltquad/x/truth", "tiltquad/1/nope", "tiltquad/1/sensors", "other/1/truth",
                "tiltquad/1/truth/extra"):
        with pytest.raises(schema.SchemaError):
            schema.parse_key(bad)


def check_against_schema(message: dict, json_schema: dict) -> None:
    """The JSON Schema subset json_schema uses: type, items, min/maxItems, enum, required."""
    assert json_schema["type"] == "object"
    assert set(message) == set(json_schema["properties"]) == set(json_schema["required"])
    python_types = {"integer": int, "number": (int, float), "null": type(None), "string": str, "array": list}

    def check(value, rule):
        types = rule["type"] if isinstance(rule["type"], list) else [rule["type"]]
        assert any(isinstance(value, python_types[t]) and not (t == "integer" and isinstance(value, bool))
                   for t in types), (value, rule)
        if "enum" in rule:
            assert value in rule["enum"]
        if isinstance(value, list):
            assert rule["minItems"] <= len(value) <= rule["maxItems"]
            for item in value:
                check(item, rule["items"])

    for name, value in message.items():
        check(value, json_schema["properties"][name])


@LOOSE
@given(state=state_records)
def test_the_json_form_of_any_state_matches_its_schema_and_is_strict_json(state):
    block = SampleBlock(PERIODIC)
    for topic in FILLED:
        block.values(topic.name)[:] = np.nan
    block.values("status")[:4] = (1, schema.mode_code(FlightMode.TRAJECTORY), 2, 3)
    block.stamp(enc.state_bytes(state), 5)
    for topic in PERIODIC:
        sample = enc.decode(bytes(block.payload(topic.name)))
        message = enc.to_json_dict(sample)
        text = json.dumps(message, allow_nan=False)          # NaN became null
        check_against_schema(json.loads(text), enc.json_schema(topic))
        if topic.name == "status":
            assert (message["mode_name"], message["landed_state_name"], message["phase_name"]) == \
                   ("TRAJECTORY", "IN_AIR", "flying")
            assert message["failsafe"] is None


def test_the_json_form_of_an_event_matches_its_schema():
    message = enc.to_json_dict(enc.decode(enc.encode_event(4, 5, Severity.WARNING, EventKind.REFUSED, "no")))
    check_against_schema(message, enc.json_schema(schema.EVENTS))
    assert (message["severity_name"], message["kind"], message["text"]) == ("WARNING", "refused", "no")


def test_the_link_topic_carries_every_counter_of_the_mavlink_bridge():
    """The bridge's counters are named in the schema, not taken from gcs_bridge.core at import: a
    counter added there must come here with a version bump, and this says so."""
    from gcs_bridge.core import STAT_KEYS
    assert schema.LINK_MAVLINK_STATS == tuple(STAT_KEYS)
