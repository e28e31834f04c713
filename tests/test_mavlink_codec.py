"""The MAVLink codec round trip, for every message the vehicle streams, sends or accepts (hypothesis):
random field values -> our encoder -> pymavlink's parser -> the same values (to float32).

The streamed messages' encoder is the compiled one: the payload laid out by streams.wire_dtype,
framed by streams.frame_into, byte for byte what pymavlink packs, and signed by pymavlink's packer
(Codec.encode_payload). The others are pymavlink's constructors on our channel (Codec), with the two
extensions the installed pymavlink may lack (SET_ATTITUDE_TARGET.thrust_body, TIMESYNC's target).
"""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from oracle import SETTINGS

from gcs_bridge.codec import (Codec, SetAttitudeTarget, Timesync, mavlink, signature_state, signing_key_from_passphrase,
                              thrust_body_of, timesync_target_of)
from gcs_bridge.handlers import HANDLERS
from gcs_bridge.streams import STREAMED, frame_into, wire_dtype

M = mavlink
#: What the vehicle sends besides the compiled streams: low-rate telemetry, answers, texts.
SENT = ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "ACTUATOR_OUTPUT_STATUS",
        "AUTOPILOT_VERSION", "COMMAND_ACK", "MESSAGE_INTERVAL", "PARAM_VALUE", "STATUSTEXT", "MISSION_COUNT",
        "PING", "TIMESYNC")
_INT_RANGES = {"int8_t": (-2 ** 7, 2 ** 7 - 1), "uint8_t": (0, 2 ** 8 - 1), "int16_t": (-2 ** 15, 2 ** 15 - 1),
               "uint16_t": (0, 2 ** 16 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1),
               "int64_t": (-2 ** 63, 2 ** 63 - 1), "uint64_t": (0, 2 ** 64 - 1)}


def classes(names):
    return [M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")] for name in names]


def scalar(field_type):
    if field_type == "float":
        return st.floats(width=32, allow_nan=False)
    if field_type == "double":
        return st.floats(allow_nan=False)
    return st.integers(*_INT_RANGES[field_type])


def field_values(cls):
    """Values for every field of a message class (extensions included)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    fields = {}
    for name, field_type in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths[name]
        if field_type == "char":
            fields[name] = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=n or 1).map(str.encode)
        elif n:
            fields[name] = st.lists(scalar(field_type), min_size=n, max_size=n)
        else:
            fields[name] = scalar(field_type)
    return st.fixed_dictionaries(fields)


def assert_same_values(msg, values):
    """The decoded message carries the values, floats as float32 carries them."""
    types = dict(zip(msg.fieldnames, msg.fieldtypes))
    for name, value in values.items():
        got = getattr(msg, name)
        if types[name] == "float":
            value = np.float32(value).tolist()
        elif types[name] == "char":
            value = value.decode()
        assert got == value, f"{msg.get_type()}.{name}: {got!r} != {value!r}"


def compiled_frame(cls, values, seq, system_id=1, component_id=1):
    """The frame of a streamed message with these field values, as the compiled encoder writes it."""
    record = np.zeros(1, wire_dtype(cls))
    for name, value in values.items():
        record[0][name] = value
    payload = record.view(np.uint8)
    out = np.zeros(300, dtype=np.uint8)
    end = frame_into(out, 0, cls.id, seq, system_id, component_id, payload, cls.crc_extra)
    return out[:end].tobytes(), payload.tobytes()


@pytest.mark.parametrize("cls", classes(M.mavlink_map[i].msgname for i in STREAMED), ids=lambda c: c.msgname)
@SETTINGS
@given(data=st.data(), seq=st.integers(0, 255))
def test_streamed_messages_encode_as_pymavlink_does(cls, data, seq):
    values = data.draw(field_values(cls))
    frame, payload = compiled_frame(cls, values, seq)
    reference = M.MAVLink(None, srcSystem=1, srcComponent=1)
    reference.seq = seq
    assert frame == cls(**values).pack(reference)
    (msg,) = Codec(255).decode(frame).messages
    assert msg.get_seq() == seq and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
    assert_same_values(msg, values)
    # Signed: the same payload through pymavlink's signing packer; a reader with the key verifies it.
    key = signing_key_from_passphrase("tiltquad")
    vehicle, reader = Codec(1), Codec(255)
    vehicle.enable_signing(key, 1000)
    reader.enable_signing(key, 0)
    (signed,) = reader.decode(vehicle.encode_payload(cls.id, payload)).messages
    assert signature_state(signed) == (True, True)
    assert_same_values(signed, values)


@pytest.mark.parametrize("cls", classes(SENT), ids=lambda c: c.msgname)
@SETTINGS
@given(data=st.data())
def test_messages_the_vehicle_sends_round_trip(cls, data):
    values = data.draw(field_values(cls))
    (msg,) = Codec(255).decode(Codec(1).encode(cls(**values))).messages
    assert_same_values(msg, values)


@pytest.mark.parametrize("cls", [M.mavlink_map[i] for i in sorted(HANDLERS)], ids=lambda c: c.msgname)
@SETTINGS
@given(data=st.data())
def test_messages_the_vehicle_accepts_round_trip(cls, data):
    values = data.draw(field_values(cls))
    (msg,) = Codec(1).decode(Codec(255, 190).encode(cls(**values))).messages
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (255, 190)
    assert_same_values(msg, values)


@SETTINGS
@given(data=st.data(), thrust_body=st.lists(st.floats(width=32, allow_nan=False), min_size=3, max_size=3))
def test_set_attitude_target_with_thrust_body_round_trips(data, thrust_body):
    values = data.draw(field_values(M.MAVLink_set_attitude_target_message))
    values.pop("thrust_body", None)                     # in the pymavlink that has it: set below
    (msg,) = Codec(1).decode(Codec(255).encode(SetAttitudeTarget(**values, thrust_body=thrust_body))).messages
    assert_same_values(msg, values)
    assert thrust_body_of(msg).tolist() == np.float32(thrust_body).tolist()


@SETTINGS
@given(tc1=st.integers(*_INT_RANGES["int64_t"]), ts1=st.integers(*_INT_RANGES["int64_t"]),
       target_system=st.integers(0, 255), target_component=st.integers(0, 255))
def test_timesync_with_its_target_round_trips(tc1, ts1, target_system, target_component):
    (msg,) = Codec(1).decode(Codec(255).encode(Timesync(tc1, ts1, target_system, target_component))).messages
    assert (msg.tc1, msg.ts1) == (tc1, ts1)
    assert timesync_target_of(msg) == (target_system, target_component)
