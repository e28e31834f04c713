"""gcs_bridge.codec: per-datagram parsing, error kinds, extensions, signing."""

import struct

import numpy as np
import pytest

from gcs_bridge.codec import (Codec, FrameError, SetAttitudeTarget, Timesync, mavlink, received_payload_bytes,
                              signature_state, signing_key_from_passphrase, thrust_body_of, timesync_target_of)


@pytest.fixture
def pair():
    """A client channel (system 255) and the vehicle's channel (system 1)."""
    return Codec(255, 190), Codec(1)


def heartbeat():
    return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)


def test_sequence_numbers_advance(pair):
    client, _ = pair
    frames = [client.encode(heartbeat()) for _ in range(3)]
    assert [f[4] for f in frames] == [0, 1, 2]       # MAVLink 2 header byte 4 is the sequence


def test_several_messages_in_one_datagram(pair):
    client, vehicle = pair
    data = client.encode(heartbeat()) + client.encode(Timesync(0, 42))
    decoded = vehicle.decode(data)
    assert [m.get_type() for m in decoded.messages] == ["HEARTBEAT", "TIMESYNC"]
    assert decoded.errors == []


@pytest.mark.parametrize("damage, error", [
    (lambda f: f[:-1] + bytes([f[-1] ^ 0xFF]), FrameError.BAD_CRC),
    (lambda f: f[:-4], FrameError.TRUNCATED),
    (lambda f: b"\x00\x01garbage" + f, FrameError.BAD_PREFIX),
])
def test_damaged_frames_are_classified(pair, damage, error):
    client, vehicle = pair
    decoded = vehicle.decode(damage(client.encode(heartbeat())))
    assert error in decoded.errors


def test_truncated_frame_does_not_swallow_the_next_datagram(pair):
    client, vehicle = pair
    assert vehicle.decode(client.encode(heartbeat())[:7]).errors == [FrameError.TRUNCATED]
    assert [m.get_type() for m in vehicle.decode(client.encode(heartbeat())).messages] == ["HEARTBEAT"]


def test_unknown_message_id(pair):
    client, vehicle = pair
    frame = bytearray(client.encode(heartbeat()))
    frame[7:10] = (60000).to_bytes(3, "little")      # a message id no dialect has
    assert vehicle.decode(bytes(frame)).errors == [FrameError.UNKNOWN_MESSAGE]


def test_random_bytes_never_raise(pair):
    _, vehicle = pair
    rng = np.random.default_rng(1)
    for n in range(300):
        data = rng.integers(0, 256, size=int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        if n % 3 == 0:
            data = b"\xfd" + data        # start like a MAVLink 2 frame
        vehicle.decode(data)


def test_thrust_body_extension_round_trip(pair):
    client, vehicle = pair
    msg = SetAttitudeTarget(0, 1, 1, 32, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5, thrust_body=[0.25, -0.5, -0.75])
    (decoded,) = vehicle.decode(client.encode(msg)).messages
    assert decoded.get_type() == "SET_ATTITUDE_TARGET" and decoded.type_mask == 32
    np.testing.assert_array_equal(thrust_body_of(decoded), [0.25, -0.5, -0.75])


def test_thrust_body_absent_is_zero(pair):
    client, vehicle = pair
    plain = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
    (decoded,) = vehicle.decode(client.encode(plain)).messages
    np.testing.assert_array_equal(thrust_body_of(decoded), [0.0, 0.0, 0.0])


def test_thrust_body_layout_is_the_spec_one(pair):
    # thrust_body follows the 39 base bytes of SET_ATTITUDE_TARGET as three little-endian floats.
    client, _ = pair
    frame = client.encode(SetAttitudeTarget(0, 1, 1, 32, [1, 0, 0, 0], 0, 0, 0, 0, thrust_body=[0.0, 0.0, -0.5]))
    payload = frame[10:10 + frame[1]]
    assert len(payload) == 51
    assert struct.unpack("<3f", payload[39:51]) == (0.0, 0.0, -0.5)


@pytest.mark.parametrize("mavlink1", [False, True])
def test_received_payload_bytes_are_the_wire_s_in_both_versions(pair, mavlink1):
    _, vehicle = pair
    msg = mavlink.MAVLink_param_set_message(1, 1, b"SIM_SEED", struct.unpack("<f", struct.pack("<i", 7))[0], 6)
    frame = msg.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190), force_mavlink1=mavlink1)
    (decoded,) = vehicle.decode(frame).messages
    assert received_payload_bytes(decoded, 0, 4) == struct.pack("<i", 7)             # param_value's bits
    assert received_payload_bytes(decoded, 22, 4) == bytes([6, 0, 0, 0])             # param_type, then past the end


def test_timesync_target_extension(pair):
    client, vehicle = pair
    (decoded,) = vehicle.decode(client.encode(Timesync(5, 7, 42, 1))).messages
    assert (decoded.tc1, decoded.ts1) == (5, 7)
    assert timesync_target_of(decoded) == (42, 1)


def test_signing_marks_messages(pair):
    client, vehicle = pair
    key = signing_key_from_passphrase("tiltquad")
    vehicle.enable_signing(key, timestamp_10us=1000)
    unsigned = vehicle.decode(client.encode(heartbeat())).messages[0]
    assert signature_state(unsigned) == (False, False)
    client.enable_signing(key, timestamp_10us=2000)
    signed = vehicle.decode(client.encode(heartbeat())).messages[0]
    assert signature_state(signed) == (True, True)
    forged = Codec(255, 190)
    forged.enable_signing(signing_key_from_passphrase("wrong"), timestamp_10us=3000)
    bad = vehicle.decode(forged.encode(heartbeat())).messages[0]
    assert signature_state(bad) == (True, False)


def test_signing_key_must_have_32_bytes(pair):
    with pytest.raises(ValueError):
        pair[1].enable_signing(b"short", 0)
