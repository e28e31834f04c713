"""The encoding of the vehicle's internal state on zenoh: one versioned, compact binary layout.

Pure data layout (no zenoh, no I/O): the publisher encodes with it, the recorder, monitor and
plots decode with it, and the JSON schemas of a recording are generated from it.

Key expressions: ``tiltquad/<system id>/<topic>``, e.g. ``tiltquad/1/truth``.

Every sample is one payload, little-endian::

    offset size  field
    0      2     magic b"TQ"
    2      1     schema version (u8, SCHEMA_VERSION)
    3      1     topic id (u8, Topic.id)
    4      4     sequence number (u32): per topic and vehicle, +1 per sample, wraps at 2**32
    8      8     simulated time [us] (u64) of the tick the sample describes
    16     8*n   the topic's fields as float64, in the order of Topic.fields (periodic topics)

The event topic instead carries, after the header: severity (u8, MAV_SEVERITY numbers), kind
(u8, index in EVENT_KINDS) and the text (UTF-8, the rest of the payload).

A gap in a topic's sequence numbers is a lost sample: that is how a recorder proves it lost
nothing. Enumerations inside float fields (mode, landed state, phase) are indices in the
tuples below. NaN in a field means "not given" (e.g. a setpoint component the client left
out, or a link statistic of a vehicle without a MAVLink link). Any change to a layout or to
an enumeration tuple must increase SCHEMA_VERSION; decoders refuse other versions.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.api import EventKind, FlightMode, LandedState, Severity

MAGIC = b"TQ"
SCHEMA_VERSION = 1
KEY_ROOT = "tiltquad"
HEADER = struct.Struct("<2sBBIQ")      # magic, version, topic id, seq, time_us
EVENT_HEAD = struct.Struct("<BB")      # severity, kind
SEQ_MODULO = 1 << 32

# Enumeration codes (the index is the code). Append only, with a version bump.
FLIGHT_MODES: tuple[str, ...] = ("HOLD", "POSITION", "TAKEOFF", "LAND", "OFFBOARD")
LANDED_STATES: tuple[str, ...] = ("UNDEFINED", "ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING")  # = MAV_LANDED_STATE
PHASES: tuple[str, ...] = ("disarmed", "idle", "spinup", "flying", "spindown")
EVENT_KINDS: tuple[str, ...] = ("armed", "disarmed", "mode_changed", "refused", "failsafe", "fault", "landed",
                                "takeoff", "info")


class SchemaError(ValueError):
    """A payload that is not a sample of this schema version."""


@dataclass(frozen=True)
class Field:
    name: str
    size: int            # number of float64 values
    unit: str
    description: str


@dataclass(frozen=True)
class Topic:
    id: int
    name: str                     # the last part of the key expression
    description: str
    fields: tuple[Field, ...] = ()
    offsets: dict[str, slice] = field(init=False, repr=False, compare=False)
    n_values: int = field(init=False, compare=False)        # float64 values of a sample
    payload_size: int = field(init=False, compare=False)    # bytes of a sample (events: of the header)

    def __post_init__(self) -> None:
        offsets, at = {}, 0
        for f in self.fields:
            offsets[f.name] = slice(at, at + f.size)
            at += f.size
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "n_values", at)
        object.__setattr__(self, "payload_size", HEADER.size + 8 * at)

    @property
    def is_event(self) -> bool:
        return not self.fields


def _f(name: str, size: int, unit: str, description: str) -> Field:
    return Field(name, size, unit, description)


_TRUTH = (
    _f("p_W_m", 3, "m", "position of the body centre in W (x north, y west, z up)"),
    _f("v_W_mps", 3, "m/s", "velocity in W"),
    _f("a_W_mps2", 3, "m/s^2", "acceleration in W"),
    _f("q_WB", 4, "", "attitude quaternion [w, x, y, z], body B to world W"),
    _f("omega_B_radps", 3, "rad/s", "body angular velocity in B (x forward, y left, z up)"),
    _f("specific_force_B_mps2", 3, "m/s^2", "what an accelerometer in B reads"),
    _f("rotor_speed_radps", 4, "rad/s", "signed rotor speeds of propellers 1-4 (ESC model)"),
    _f("tilt_rad", 4, "rad", "tilt angles alpha_1..4 about the arms (servo model)"),
)
_ESTIMATE = (
    _f("p_W_m", 3, "m", "position the controller uses, W"),
    _f("v_W_mps", 3, "m/s", "velocity the controller uses, W"),
    _f("q_WB", 4, "", "attitude the controller uses [w, x, y, z]"),
    _f("omega_B_radps", 3, "rad/s", "body rates the controller uses, B"),
)
_SETPOINT = (
    _f("target_p_W_m", 3, "m", "position the reference generator is heading for, W"),
    _f("target_q_WB", 4, "", "attitude the reference generator is heading for [w, x, y, z]"),
    _f("pos_p_m", 3, "m", "last accepted position setpoint: position (NaN where ignored)"),
    _f("pos_v_mps", 3, "m/s", "last accepted position setpoint: velocity (NaN where ignored)"),
    _f("pos_a_mps2", 3, "m/s^2", "last accepted position setpoint: acceleration (NaN where ignored)"),
    _f("pos_yaw_rad", 1, "rad", "last accepted position setpoint: yaw about z up (NaN: none)"),
    _f("pos_yaw_rate_radps", 1, "rad/s", "last accepted position setpoint: yaw rate (NaN: none)"),
    _f("pos_body_frame", 1, "", "1: the position setpoint is in the heading frame (BODY_NED), 0: in W"),
    _f("pos_age_s", 1, "s", "simulated time since that position setpoint arrived (NaN: never)"),
    _f("att_q_WB", 4, "", "last accepted attitude setpoint [w, x, y, z] (NaN: none)"),
    _f("att_omega_B_radps", 3, "rad/s", "last accepted attitude setpoint: body rates (NaN where ignored)"),
    _f("att_thrust_B", 3, "", "last accepted attitude setpoint: body force, -1..1 of 2 m g (NaN: none)"),
    _f("att_age_s", 1, "s", "simulated time since that attitude setpoint arrived (NaN: never)"),
)
_REFERENCE = (
    _f("p_d_W_m", 3, "m", "desired position p_d, W"),
    _f("v_d_W_mps", 3, "m/s", "its first derivative"),
    _f("a_d_W_mps2", 3, "m/s^2", "its second derivative"),
    _f("j_d_W_mps3", 3, "m/s^3", "its third derivative (the law runs at the jerk level)"),
    _f("q_d_WB", 4, "", "desired attitude R_d as a quaternion [w, x, y, z]"),
    _f("omega_d_radps", 3, "rad/s", "desired angular velocity, desired frame"),
    _f("omega_dot_d_radps2", 3, "rad/s^2", "its first derivative"),
    _f("omega_ddot_d_radps3", 3, "rad/s^3", "its second derivative"),
)
_CONTROLLER = (
    _f("w", 4, "rad^2/s^2", "dynamic extension w: signed squared rotor speeds, eq (13)"),
    _f("w_dot", 4, "rad^2/s^3", "its derivative, the law's output, eq (13)"),
    _f("tilt_rate_cmd_radps", 4, "rad/s", "commanded tilt rates w_alpha, eq (13)"),
    _f("tilt_cmd_rad", 4, "rad", "commanded tilt angles (integrated tilt rates)"),
    _f("H", 1, "", "null-space cost H(w), eq (18) (0 when the law is not running)"),
    _f("sigma_min_A", 1, "", "smallest singular value of the decoupling matrix A, eq (11)"),
    _f("e_p_W_m", 3, "m", "position tracking error p_d - p, W"),
    _f("e_R_rad", 3, "rad", "orientation tracking error e_R, eq (16)"),
)
_ACTUATORS = (
    _f("outputs_us", 8, "us", "the 8 outputs: 1-4 ESCs, 5-8 tilt servos (pulse widths)"),
    _f("out_rotor_speed_radps", 4, "rad/s", "signed rotor speeds that outputs 1-4 stand for"),
    _f("out_tilt_rad", 4, "rad", "tilt angles that outputs 5-8 stand for"),
    _f("rotor_speed_radps", 4, "rad/s", "rotor speeds the ESCs reached"),
    _f("tilt_rad", 4, "rad", "tilt angles the servos reached"),
)
_STATUS = (
    _f("armed", 1, "", "1 armed, 0 disarmed"),
    _f("mode", 1, "", "flight mode: index in FLIGHT_MODES"),
    _f("landed_state", 1, "", "index in LANDED_STATES (MAV_LANDED_STATE numbers)"),
    _f("phase", 1, "", "what drives the rotors: index in PHASES"),
    _f("failsafe", 1, "", "1 while a failsafe is active"),
    _f("prearm_ok", 1, "", "1 if the pre-arm checks pass (or the vehicle is armed)"),
    _f("ticks", 1, "", "ticks run"),
    _f("saturations", 1, "", "output saturations (count of clamped outputs)"),
    _f("refusals", 1, "", "commands and setpoints refused"),
    _f("late_ticks", 1, "", "ticks that started late (real-time pacing)"),
    _f("overruns", 1, "", "ticks that started after the next tick's slot"),
    _f("failsafes", 1, "", "failsafes triggered"),
    _f("rotor_min_clamps", 1, "", "times a rotor was held at MOT_W_MIN"),
)
LINK_MAVLINK_STATS: tuple[str, ...] = (
    "rx_datagrams", "rx_bytes", "rx_messages", "tx_datagrams", "tx_bytes", "tx_errors",
    "bad_crc", "bad_prefix", "malformed", "truncated", "unknown_message", "wrong_target", "ignored",
    "commands", "setpoints", "refused_commands", "refused_setpoints", "refused_params", "flood_dropped",
    "statustext_suppressed", "gcs_lost", "internal_errors",
)
_LINK = tuple(_f(name, 1, "", f"MAVLink: {name.replace('_', ' ')} (NaN: no MAVLink link)")
              for name in LINK_MAVLINK_STATS) + (
    _f("zn_samples", 1, "", "zenoh: samples this vehicle has put, all topics"),
    _f("zn_errors", 1, "", "zenoh: puts that raised (the sample is lost)"),
)

TOPICS: tuple[Topic, ...] = (
    Topic(1, "truth", "the simulated world: the plant's state and its actuators", _TRUTH),
    Topic(2, "estimate", "the state the controller uses (equal to truth: the estimator is perfect)", _ESTIMATE),
    Topic(3, "setpoint", "what the vehicle was asked to do: the generator's target and the last setpoints",
          _SETPOINT),
    Topic(4, "reference", "the reference the law tracks, with its derivatives, eqs (15)-(17)", _REFERENCE),
    Topic(5, "controller", "the law's internals", _CONTROLLER),
    Topic(6, "actuators", "the 8 outputs, what they stand for, and what the actuators did", _ACTUATORS),
    Topic(7, "status", "mode, arming, phase, failsafe and the vehicle's counters", _STATUS),
    Topic(8, "events", "arming, mode changes, refusals with reasons, failsafes, faults (one per event)"),
    Topic(9, "link", "link statistics: MAVLink counters and the publisher's own", _LINK),
)
TOPICS_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
TOPICS_BY_ID: dict[int, Topic] = {t.id: t for t in TOPICS}
EVENTS = TOPICS_BY_NAME["events"]

_MODE_CODE = {FlightMode(name): i for i, name in enumerate(FLIGHT_MODES)}
_EVENT_CODE = {EventKind(name): i for i, name in enumerate(EVENT_KINDS)}


def mode_code(mode: FlightMode) -> int:
    return _MODE_CODE[mode]


def landed_state_code(state: LandedState) -> int:
    return LANDED_STATES.index(state.name)


def key_expr(system_id: int, topic: str) -> str:
    """'tiltquad/<system id>/<topic>'."""
    return f"{KEY_ROOT}/{system_id}/{topic}"


def parse_key(key: str) -> tuple[int, str]:
    """(system id, topic name) of a key expression made by key_expr; SchemaError otherwise."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != KEY_ROOT or not parts[1].isdigit() or parts[2] not in TOPICS_BY_NAME:
        raise SchemaError(f"not a tiltquad key expression: {key!r}")
    return int(parts[1]), parts[2]


class SampleEncoder:
    """One topic's preallocated payload: write fields through `view`, then `finish`.

    The float64 area of the buffer is exposed as numpy views, so filling a sample costs one
    array assignment per field and no allocation.
    """

    def __init__(self, topic: Topic) -> None:
        if topic.is_event:
            raise ValueError("events are variable length: use encode_event")
        self.topic = topic
        self.seq = 0
        self.buffer = bytearray(topic.payload_size)
        self.values = np.frombuffer(self.buffer, dtype="<f8", offset=HEADER.size)
        self._views = {name: self.values[s] for name, s in topic.offsets.items()}

    def view(self, name: str) -> np.ndarray:
        """The writable float64 slice of one field (shape (size,))."""
        return self._views[name]

    def finish(self, time_us: int) -> bytearray:
        """Stamp the header (next sequence number, time) and return the buffer.

        The buffer is reused: hand it to a transport that copies it before the next fill.
        """
        HEADER.pack_into(self.buffer, 0, MAGIC, SCHEMA_VERSION, self.topic.id, self.seq, time_us)
        self.seq = (self.seq + 1) % SEQ_MODULO
        return self.buffer


def encode_event(seq: int, time_us: int, severity: Severity, kind: EventKind, text: str) -> bytes:
    return (HEADER.pack(MAGIC, SCHEMA_VERSION, EVENTS.id, seq % SEQ_MODULO, time_us)
            + EVENT_HEAD.pack(int(severity), _EVENT_CODE[kind]) + text.encode("utf-8"))


@dataclass(frozen=True)
class Sample:
    """A decoded sample. Periodic topics fill `values`; events fill severity, kind and text."""

    topic: Topic
    seq: int
    time_us: int
    values: dict[str, np.ndarray] = field(default_factory=dict)    # field name -> (size,) float64
    array: np.ndarray | None = None      # (n_values,) float64: every field, in the topic's order
    severity: Severity | None = None
    kind: EventKind | None = None
    text: str = ""

    def scalar(self, name: str) -> float:
        return float(self.values[name][0])


def decode_header(payload: bytes) -> tuple[Topic, int, int]:
    """(topic, seq, time_us) of a payload; SchemaError if it is not ours."""
    if len(payload) < HEADER.size:
        raise SchemaError(f"payload of {len(payload)} bytes is shorter than the header")
    magic, version, topic_id, seq, time_us = HEADER.unpack_from(payload, 0)
    if magic != MAGIC:
        raise SchemaError(f"bad magic {magic!r}")
    if version != SCHEMA_VERSION:
        raise SchemaError(f"schema version {version}, this decoder reads {SCHEMA_VERSION}")
    topic = TOPICS_BY_ID.get(topic_id)
    if topic is None:
        raise SchemaError(f"unknown topic id {topic_id}")
    return topic, seq, time_us


def decode(payload: bytes) -> Sample:
    topic, seq, time_us = decode_header(payload)
    if topic.is_event:
        if len(payload) < HEADER.size + EVENT_HEAD.size:
            raise SchemaError("event payload too short")
        severity, kind = EVENT_HEAD.unpack_from(payload, HEADER.size)
        if kind >= len(EVENT_KINDS) or severity > max(Severity):
            raise SchemaError(f"event with severity {severity}, kind {kind}")
        text = bytes(payload[HEADER.size + EVENT_HEAD.size:]).decode("utf-8", errors="replace")
        return Sample(topic, seq, time_us, severity=Severity(severity), kind=EventKind(EVENT_KINDS[kind]), text=text)
    if len(payload) != topic.payload_size:
        raise SchemaError(f"{topic.name}: {len(payload)} bytes, expected {topic.payload_size}")
    values = np.frombuffer(payload, dtype="<f8", offset=HEADER.size)
    return Sample(topic, seq, time_us, {name: values[s] for name, s in topic.offsets.items()}, values)


_ENUM_FIELDS = {("status", "mode"): FLIGHT_MODES, ("status", "landed_state"): LANDED_STATES,
                ("status", "phase"): PHASES}


def to_json_dict(sample: Sample) -> dict:
    """The sample as a JSON-ready dict (the message format of a recording).

    Scalars are numbers, vectors lists; NaN becomes null (JSON has no NaN). Status samples
    also carry the names of their enumerations (mode_name, landed_state_name, phase_name).
    """
    out: dict = {"seq": sample.seq, "time_us": sample.time_us}
    topic = sample.topic
    if topic.is_event:
        out.update(severity=int(sample.severity), severity_name=sample.severity.name, kind=sample.kind.value,
                   text=sample.text)
        return out
    flat = [None if v != v else v for v in sample.array.tolist()]
    for f in topic.fields:
        s = topic.offsets[f.name]
        out[f.name] = flat[s.start] if f.size == 1 else flat[s]
        names = _ENUM_FIELDS.get((topic.name, f.name))
        if names is not None:
            code = flat[s.start]
            out[f.name + "_name"] = names[int(code)] if code is not None and 0 <= code < len(names) else None
    return out


def json_schema(topic: Topic) -> dict:
    """A JSON Schema (draft 2020-12) of to_json_dict's output for one topic."""
    props: dict = {
        "seq": {"type": "integer", "description": "sequence number, per topic and vehicle (u32, wraps)"},
        "time_us": {"type": "integer", "description": "simulated time of the sample [us]"},
    }
    number = {"type": ["number", "null"]}
    if topic.is_event:
        props.update(
            severity={"type": "integer", "description": "MAV_SEVERITY: 0 emergency .. 7 debug"},
            severity_name={"type": "string"},
            kind={"type": "string", "enum": list(EVENT_KINDS)},
            text={"type": "string", "description": "for a person: what happened, and why"},
        )
    for f in topic.fields:
        desc = f"{f.description} [{f.unit}]" if f.unit else f.description
        if f.size == 1:
            props[f.name] = {**number, "description": desc}
        else:
            props[f.name] = {"type": "array", "items": number, "minItems": f.size, "maxItems": f.size,
                             "description": desc}
        names = _ENUM_FIELDS.get((topic.name, f.name))
        if names is not None:
            props[f.name + "_name"] = {"type": ["string", "null"], "enum": [*names, None]}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"tiltquad.{topic.name}",
        "description": f"{topic.description} (tiltquad schema version {SCHEMA_VERSION})",
        "type": "object",
        "properties": props,
        "required": list(props),
    }
