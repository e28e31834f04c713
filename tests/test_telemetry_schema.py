"""The zenoh sample encoding: layout, round trips, rejections, enumerations, JSON form."""

import json
import struct

import numpy as np
import pytest

from firmware_sim import telemetry_schema as ts
from firmware_sim.api import EventKind, FlightMode, LandedState, Severity
from firmware_sim.vehicle import Phase

PERIODIC = [t for t in ts.TOPICS if not t.is_event]


def filled(topic: ts.Topic, time_us: int = 1234567) -> tuple[ts.SampleEncoder, bytes]:
    enc = ts.SampleEncoder(topic)
    enc.values[:] = np.arange(topic.n_values) * 1.5 - 7.0     # a distinct value in every slot
    return enc, bytes(enc.finish(time_us))


def test_header_layout_is_the_documented_one():
    topic = ts.TOPICS_BY_NAME["truth"]
    enc, payload = filled(topic, time_us=2**40 + 5)
    assert payload[:2] == b"TQ"
    assert payload[2] == ts.SCHEMA_VERSION
    assert payload[3] == topic.id
    assert struct.unpack_from("<I", payload, 4)[0] == 0
    assert struct.unpack_from("<Q", payload, 8)[0] == 2**40 + 5
    assert len(payload) == 16 + 8 * topic.n_values
    assert struct.unpack_from("<d", payload, 16)[0] == -7.0


@pytest.mark.parametrize("topic", PERIODIC, ids=lambda t: t.name)
def test_every_periodic_topic_round_trips_field_by_field(topic):
    enc, payload = filled(topic)
    sample = ts.decode(payload)
    assert sample.topic is topic and sample.seq == 0 and sample.time_us == 1234567
    at = 0
    for f in topic.fields:
        expected = np.arange(at, at + f.size) * 1.5 - 7.0
        np.testing.assert_array_equal(sample.values[f.name], expected)
        at += f.size
    assert at == topic.n_values


def test_views_write_into_their_own_field_only():
    topic = ts.TOPICS_BY_NAME["controller"]
    enc = ts.SampleEncoder(topic)
    enc.values[:] = 0.0
    enc.view("e_R_rad")[:] = [1.0, 2.0, 3.0]
    enc.view("H")[0] = 9.0
    sample = ts.decode(bytes(enc.finish(0)))
    np.testing.assert_array_equal(sample.values["e_R_rad"], [1.0, 2.0, 3.0])
    assert sample.scalar("H") == 9.0
    assert sum(float(np.sum(np.abs(v))) for v in sample.values.values()) == 15.0


def test_sequence_numbers_count_up_and_wrap_at_32_bits():
    enc = ts.SampleEncoder(ts.TOPICS_BY_NAME["status"])
    assert [ts.decode(bytes(enc.finish(t))).seq for t in range(3)] == [0, 1, 2]
    enc.seq = ts.SEQ_MODULO - 1
    assert ts.decode(bytes(enc.finish(0))).seq == ts.SEQ_MODULO - 1
    assert ts.decode(bytes(enc.finish(0))).seq == 0


@pytest.mark.parametrize("kind", list(EventKind))
def test_events_round_trip_with_unicode_text(kind):
    payload = ts.encode_event(7, 99, Severity.CRITICAL, kind, "Arming denied: α > 10°")
    sample = ts.decode(payload)
    assert (sample.topic, sample.seq, sample.time_us) == (ts.EVENTS, 7, 99)
    assert sample.severity is Severity.CRITICAL and sample.kind is kind
    assert sample.text == "Arming denied: α > 10°"


@pytest.mark.parametrize("mutate, message", [
    (lambda p: b"XX" + p[2:], "magic"),
    (lambda p: p[:2] + bytes([ts.SCHEMA_VERSION + 1]) + p[3:], "version"),
    (lambda p: p[:3] + bytes([200]) + p[4:], "topic id"),
    (lambda p: p[:-8], "bytes, expected"),
    (lambda p: p[:10], "shorter than the header"),
])
def test_decode_refuses_what_is_not_a_sample_of_this_version(mutate, message):
    _, payload = filled(ts.TOPICS_BY_NAME["reference"])
    with pytest.raises(ts.SchemaError, match=message):
        ts.decode(mutate(payload))


def test_decode_refuses_an_event_with_an_unknown_kind():
    payload = bytearray(ts.encode_event(0, 0, Severity.INFO, EventKind.INFO, "x"))
    payload[17] = len(ts.EVENT_KINDS)
    with pytest.raises(ts.SchemaError):
        ts.decode(bytes(payload))


def test_enumerations_cover_the_firmware_types():
    assert set(ts.FLIGHT_MODES) == {m.value for m in FlightMode}
    assert set(ts.EVENT_KINDS) == {k.value for k in EventKind}
    assert set(ts.PHASES) == {p.value for p in Phase}
    for state in LandedState:     # the codes are MAV_LANDED_STATE numbers
        assert ts.landed_state_code(state) == state.value
    assert [ts.mode_code(FlightMode(name)) for name in ts.FLIGHT_MODES] == list(range(len(ts.FLIGHT_MODES)))


def test_topics_are_unique_and_fields_named_uniquely():
    assert len({t.id for t in ts.TOPICS}) == len({t.name for t in ts.TOPICS}) == len(ts.TOPICS)
    for topic in ts.TOPICS:
        names = [f.name for f in topic.fields]
        assert len(names) == len(set(names)), topic.name
        assert all(not n.endswith("_name") for n in names)      # reserved for enumeration names in JSON


def test_key_expressions_round_trip_and_foreign_keys_are_refused():
    assert ts.key_expr(3, "truth") == "tiltquad/3/truth"
    assert ts.parse_key("tiltquad/3/truth") == (3, "truth")
    for bad in ("tiltquad/x/truth", "tiltquad/1/nope", "other/1/truth", "tiltquad/1/truth/extra"):
        with pytest.raises(ts.SchemaError):
            ts.parse_key(bad)


def check_against_schema(message: dict, schema: dict) -> None:
    """The JSON Schema subset json_schema uses: type, items, min/maxItems, enum, required."""
    assert schema["type"] == "object"
    assert set(message) == set(schema["properties"]) == set(schema["required"])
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
        check(value, schema["properties"][name])


@pytest.mark.parametrize("topic", ts.TOPICS, ids=lambda t: t.name)
def test_json_form_matches_its_schema_and_is_strict_json(topic):
    if topic.is_event:
        sample = ts.decode(ts.encode_event(4, 5, Severity.WARNING, EventKind.REFUSED, "no"))
    else:
        enc, _ = filled(topic)
        enc.values[0] = np.nan
        if topic.name == "status":
            enc.view("mode")[0] = ts.mode_code(FlightMode.OFFBOARD)
            enc.view("landed_state")[0] = 2
            enc.view("phase")[0] = 3
        sample = ts.decode(bytes(enc.finish(5)))
    message = ts.to_json_dict(sample)
    text = json.dumps(message, allow_nan=False)      # NaN became null
    check_against_schema(json.loads(text), ts.json_schema(topic))
    if topic.name == "status":
        assert (message["mode_name"], message["landed_state_name"], message["phase_name"]) == \
               ("OFFBOARD", "IN_AIR", "flying")
    if not topic.is_event:
        first = topic.fields[0]
        assert (message[first.name] if first.size == 1 else message[first.name][0]) is None
