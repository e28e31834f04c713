"""One MAVLink 2 channel without I/O: datagrams in -> messages, messages -> frames -> datagrams.

Wraps pymavlink's generated codec (its MAVLink class writing into a buffer), which keeps
the sequence numbers and the signing state. Each UDP datagram is parsed on its own: a
truncated frame is dropped at the end of its datagram instead of swallowing the next one.

Also what the installed pymavlink's dialect (2.4.50) lacks and this project needs: the MAVLink 2
extension fields SET_ATTITUDE_TARGET.thrust_body[3], TIMESYNC.target_system/target_component,
MISSION_COUNT/MISSION_ACK.opaque_id and MISSION_CURRENT's plan ids, and the message
PROTOCOL_VERSION (minimal.xml). Extensions travel after the base payload, so they are read from
and written to the raw payload; the CRC_EXTRA covers base fields only and stays the same.
"""

from __future__ import annotations

import enum
import hashlib
import struct
from dataclasses import dataclass, field

import numpy as np

from pymavlink.dialects.v20 import common as mavlink   # after gcs_bridge/__init__ chose MAVLink 2

MAV_COMP_ID_AUTOPILOT1 = 1
SIGNATURE_KEY_BYTES = 32
#: A MAVLink 2 signature block: link id, 48-bit timestamp, 48-bit signature.
SIGNATURE_BYTES = 13

V1_HEADER_BYTES, V2_HEADER_BYTES, CRC_BYTES = 6, 10, 2
#: Frames sent together share datagrams up to this size: an Ethernet frame's UDP payload
#: (1500 - 20 - 8), so that no datagram is fragmented on the way.
TX_DATAGRAM_BYTES = 1472
# Wire layout of the base fields (largest type first, as mavgen orders them).
_SET_ATTITUDE_TARGET_BASE = struct.Struct("<I4fffffBBB")
_TIMESYNC_BASE = struct.Struct("<qq")
_SET_ATTITUDE_TARGET_BASE_BYTES = _SET_ATTITUDE_TARGET_BASE.size   # 39: then thrust_body
_TIMESYNC_BASE_BYTES = _TIMESYNC_BASE.size                         # 16: then the targets
_HAS_NATIVE_THRUST_BODY = "thrust_body" in mavlink.MAVLink_set_attitude_target_message.fieldnames
_HAS_NATIVE_TIMESYNC_TARGET = "target_system" in mavlink.MAVLink_timesync_message.fieldnames


class FrameError(enum.Enum):
    """Why bytes did not decode to a message (the keys of the bridge's statistics)."""

    BAD_CRC = "bad_crc"
    BAD_PREFIX = "bad_prefix"            # bytes between frames that start no frame
    MALFORMED = "malformed"              # wrong length, bad flags, undecodable payload
    TRUNCATED = "truncated"              # a frame cut off at the end of its datagram
    UNKNOWN_MESSAGE = "unknown_message"  # a message id outside the dialect


@dataclass
class Decoded:
    """The result of one datagram: its messages in order, and what was wrong with the rest."""

    messages: list = field(default_factory=list)
    errors: list[FrameError] = field(default_factory=list)
    cut: bool = False           # frames were left unread past decode's max_frames


class _Sink:
    """The file object the generated codec writes encoded frames into."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Codec:
    """Encoder and parser of one MAVLink channel (one sequence-number space)."""

    def __init__(self, system_id: int, component_id: int = MAV_COMP_ID_AUTOPILOT1) -> None:
        self._sink = _Sink()
        self.mav = mavlink.MAVLink(self._sink, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self._templates: dict[int, mavlink.MAVLink_message] = {}

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """One message -> one frame, with this channel's next sequence number (and signature)."""
        self.mav.send(msg)
        return self._sink.frames.pop()

    def encode_payload(self, msg_id: int, payload: bytes) -> bytes:
        """One message packed elsewhere (its payload, as the compiled streams write it) -> the
        frame encode() would make of it: pymavlink's packer, which signs on a signing channel."""
        cls = mavlink.mavlink_map[msg_id]
        template = self._templates.get(msg_id)
        if template is None:
            # _pack reads nothing of the message but its id: a bare instance does.
            template = self._templates[msg_id] = cls.__new__(cls)
            mavlink.MAVLink_message.__init__(template, msg_id, cls.msgname)
        frame = template._pack(self.mav, cls.crc_extra, payload)
        self.count_sent(1, len(frame))
        return frame

    def count_sent(self, n_frames: int, n_bytes: int) -> None:
        """Frames made elsewhere with this channel's next sequence numbers go out: advance them
        and the counters, as pymavlink's send() does."""
        mav = self.mav
        mav.seq = (mav.seq + n_frames) % 256
        mav.total_packets_sent += n_frames
        mav.total_bytes_sent += n_bytes

    def decode(self, data: bytes, max_frames: int | None = None) -> Decoded:
        """One datagram -> the messages in it and the errors met on the way. max_frames: parse
        at most this many frames (messages and bad ones); the rest is left unread (`cut`), as
        parsing is most of what a frame costs."""
        out = Decoded()
        mav = self.mav
        frames = 0
        try:
            msg = mav.parse_char(data)
            while msg is not None:
                if isinstance(msg, mavlink.MAVLink_bad_data):
                    out.errors.append(_classify(msg.reason))
                elif isinstance(msg, mavlink.MAVLink_unknown):
                    out.errors.append(FrameError.UNKNOWN_MESSAGE)
                else:
                    out.messages.append(msg)
                frames += 1
                if frames == max_frames and mav.buf_len() > 0:
                    out.cut = True
                    break
                msg = mav.parse_char(b"")
        except (mavlink.MAVError, struct.error, ValueError, IndexError):
            out = Decoded(errors=[FrameError.MALFORMED])     # nothing of a datagram that breaks the parser
        if not out.cut and mav.buf_len() > 0:
            out.errors.append(FrameError.TRUNCATED)
        self._reset_parser()
        return out

    def enable_signing(self, key: bytes, timestamp_10us: int, link_id: int = 0) -> None:
        """Sign every outgoing frame; incoming frames are all passed on, marked signed or not.

        timestamp_10us: MAVLink's signing clock (10 us units since 2015-01-01 UTC); it must
        not be far behind the clients' clocks or they drop our frames as replays.
        """
        if len(key) != SIGNATURE_KEY_BYTES:
            raise ValueError(f"a MAVLink signing key has {SIGNATURE_KEY_BYTES} bytes, not {len(key)}")
        signing = self.mav.signing
        signing.secret_key = bytes(key)
        signing.timestamp = int(timestamp_10us)
        signing.link_id = link_id & 0xFF
        signing.sign_outgoing = True
        # The bridge decides per message type what an unsigned frame may do.
        signing.allow_unsigned_callback = lambda _mav, _msg_id: True

    def signed_with_key(self, msg: mavlink.MAVLink_message) -> bool:
        """Whether a received frame carries this channel's key's signature, whatever its timestamp:
        one refused for its timestamp (a minute behind the link's, or a replay) is told from one
        of another key."""
        buf, key = bytes(msg.get_msgbuf()), self.mav.signing.secret_key
        return key is not None and len(buf) > SIGNATURE_BYTES and \
            hashlib.sha256(key + buf[:-6]).digest()[:6] == buf[-6:]

    @property
    def signing_enabled(self) -> bool:
        return self.mav.signing.secret_key is not None

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2


def datagrams_of(frames: list[bytes]) -> list[bytes]:
    """The frames (or runs of whole frames), in order, joined into datagrams of at most
    TX_DATAGRAM_BYTES each."""
    if len(frames) <= 1:
        return frames
    if sum(map(len, frames)) <= TX_DATAGRAM_BYTES:
        return [b"".join(frames)]
    datagrams, part, size = [], [], 0
    for frame in frames:
        if part and size + len(frame) > TX_DATAGRAM_BYTES:
            datagrams.append(b"".join(part))
            part, size = [], 0
        part.append(frame)
        size += len(frame)
    datagrams.append(b"".join(part))
    return datagrams


def _classify(reason: str) -> FrameError:
    if "CRC" in reason:
        return FrameError.BAD_CRC
    if "prefix" in reason:
        return FrameError.BAD_PREFIX
    return FrameError.MALFORMED


def signing_key_from_passphrase(passphrase: str) -> bytes:
    """A 32-byte key from a passphrase, as MAVProxy's `signing setup` derives it (SHA-256)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signature_state(msg: mavlink.MAVLink_message) -> tuple[bool, bool]:
    """(carries a signature, the signature checked out) of a decoded message."""
    carried = bool(msg.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
    return carried, bool(getattr(msg, "_signed", False))


def received_payload_bytes(msg: mavlink.MAVLink_message, offset: int, size: int) -> bytes:
    """`size` bytes of a received message's payload from `offset`, as they came on the wire (a
    float field's bits exactly; zeros where MAVLink 2 trimmed them, and past a MAVLink 1 payload,
    which has no extensions)."""
    buf = bytes(msg.get_msgbuf())
    return (payload_of(buf) if buf else b"")[offset:offset + size].ljust(size, b"\0")


def payload_of(frame: bytes) -> bytes:
    """A MAVLink 1 or 2 frame's payload, as sent (in MAVLink 2, trailing zeros trimmed)."""
    header = V2_HEADER_BYTES if frame[0] == mavlink.PROTOCOL_MARKER_V2 else V1_HEADER_BYTES
    return frame[header:header + frame[1]]


def thrust_body_of(msg: mavlink.MAVLink_set_attitude_target_message) -> np.ndarray:
    """SET_ATTITUDE_TARGET.thrust_body (3,) [normalised; FRD], zeros when not sent."""
    if _HAS_NATIVE_THRUST_BODY:
        return np.asarray(msg.thrust_body, dtype=float)
    return np.array(struct.unpack("<3f", received_payload_bytes(msg, _SET_ATTITUDE_TARGET_BASE_BYTES, 12)), dtype=float)


def timesync_target_of(msg: mavlink.MAVLink_timesync_message) -> tuple[int, int]:
    """TIMESYNC (target_system, target_component); (0, 0) from senders that predate them."""
    if _HAS_NATIVE_TIMESYNC_TARGET:
        return int(msg.target_system), int(msg.target_component)
    system, component = struct.unpack("<BB", received_payload_bytes(msg, _TIMESYNC_BASE_BYTES, 2))
    return system, component


class SetAttitudeTarget(mavlink.MAVLink_set_attitude_target_message):
    """SET_ATTITUDE_TARGET with the thrust_body extension, for clients (tests, examples)."""

    def __init__(self, time_boot_ms: int, target_system: int, target_component: int, type_mask: int,
                 q, body_roll_rate: float, body_pitch_rate: float, body_yaw_rate: float, thrust: float,
                 thrust_body=(0.0, 0.0, 0.0)) -> None:
        super().__init__(time_boot_ms, target_system, target_component, type_mask, q,
                         body_roll_rate, body_pitch_rate, body_yaw_rate, thrust)
        self.thrust_body = [float(v) for v in thrust_body]

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        base = _SET_ATTITUDE_TARGET_BASE.pack(self.time_boot_ms, *self.q, self.body_roll_rate,
                                              self.body_pitch_rate, self.body_yaw_rate, self.thrust,
                                              self.target_system, self.target_component, self.type_mask)
        return self._pack(mav, self.crc_extra, base + struct.pack("<3f", *self.thrust_body), force_mavlink1)


class Timesync(mavlink.MAVLink_timesync_message):
    """TIMESYNC with the target_system/target_component extension."""

    def __init__(self, tc1: int, ts1: int, target_system: int = 0, target_component: int = 0) -> None:
        super().__init__(tc1, ts1)
        self.target_system = target_system
        self.target_component = target_component

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        base = _TIMESYNC_BASE.pack(self.tc1, self.ts1)
        extension = struct.pack("<BB", self.target_system, self.target_component)
        return self._pack(mav, self.crc_extra, base + extension, force_mavlink1)


class _Extended:
    """Mixin for a dialect message class: packs the extension fields `extensions` (name, struct
    code) that the class itself lacks after its own payload. Receivers that predate them read
    zeros, as MAVLink 2 intends."""

    extensions: tuple[tuple[str, str], ...] = ()

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        base = self.unpacker.pack(*(getattr(self, name) for name in self.ordered_fieldnames))
        missing = [(name, code) for name, code in self.extensions if name not in self.ordered_fieldnames]
        extension = struct.pack("<" + "".join(code for _, code in missing), *(getattr(self, n) for n, _ in missing))
        return self._pack(mav, self.crc_extra, base + extension, force_mavlink1)


class MissionCount(_Extended, mavlink.MAVLink_mission_count_message):
    """MISSION_COUNT with opaque_id (the plan's id, 0: unknown)."""

    extensions = (("opaque_id", "I"),)

    def __init__(self, target_system: int, target_component: int, count: int, mission_type: int,
                 opaque_id: int = 0) -> None:
        super().__init__(target_system, target_component, count, mission_type)
        self.opaque_id = opaque_id


class MissionAck(_Extended, mavlink.MAVLink_mission_ack_message):
    """MISSION_ACK with opaque_id (the plan's id after an accepted upload)."""

    extensions = (("opaque_id", "I"),)

    def __init__(self, target_system: int, target_component: int, type: int, mission_type: int,
                 opaque_id: int = 0) -> None:
        super().__init__(target_system, target_component, type, mission_type)
        self.opaque_id = opaque_id


class MissionCurrent(_Extended, mavlink.MAVLink_mission_current_message):
    """MISSION_CURRENT with the ids of the mission, fence and rally plans."""

    extensions = (("mission_id", "I"), ("fence_id", "I"), ("rally_points_id", "I"))

    def __init__(self, seq: int, total: int, mission_state: int, mission_mode: int, mission_id: int,
                 fence_id: int, rally_points_id: int) -> None:
        super().__init__(seq, total, mission_state, mission_mode)
        self.mission_id, self.fence_id, self.rally_points_id = mission_id, fence_id, rally_points_id


MAVLINK_MSG_ID_PROTOCOL_VERSION = 300
_PROTOCOL_VERSION_PAYLOAD = struct.Struct("<HHH8s8s")


class ProtocolVersion(mavlink.MAVLink_message):
    """PROTOCOL_VERSION (300, minimal.xml): the MAVLink versions spoken, times 100."""

    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    crc_extra = 217            # of minimal.xml's definition (pymavlink's mavparse computes the same)

    def __init__(self, version: int, min_version: int, max_version: int, spec_version_hash: bytes = bytes(8),
                 library_version_hash: bytes = bytes(8)) -> None:
        super().__init__(self.id, self.msgname)
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash, self.library_version_hash = spec_version_hash, library_version_hash

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = _PROTOCOL_VERSION_PAYLOAD.pack(self.version, self.min_version, self.max_version,
                                                 self.spec_version_hash, self.library_version_hash)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1)

    @staticmethod
    def unpack(payload: bytes) -> "ProtocolVersion":
        """From a received frame's payload (pymavlink 2.4.50 cannot decode it)."""
        return ProtocolVersion(*_PROTOCOL_VERSION_PAYLOAD.unpack(payload.ljust(_PROTOCOL_VERSION_PAYLOAD.size, b"\0")))
