"""The zenoh encoding: the bytes of a sample, how the publisher makes them from the vehicle's state,
how readers decode them, their JSON form, and the loss accounting by sequence numbers.

No zenoh and no I/O here. A sample is, little-endian::

    offset size  field
    0      2     magic b"TQ"
    2      1     schema version (u8, SCHEMA_VERSION)
    3      1     topic id (u8, Topic.id)
    4      4     sequence number (u32): per topic and vehicle, +1 per sample, wraps at 2**32
    8      8     simulated time [us] (u64) of the tick the sample describes
    16     ...   periodic topics: one record of Topic.dtype, the topic's fields packed in order, each
                 of its type and shape (float64, or the state field's own type)

The event topic instead carries, after the header: severity (u8, MAV_SEVERITY numbers), kind (u8,
index in EVENT_KINDS) and the text (UTF-8, the rest of the payload).

A payload carries one event, or one or more samples of one periodic topic back to back, oldest
first: the publisher puts a step's samples of a topic together, so a lockstep run of
ticks costs one put per topic instead of one per sample (split, decode_all).

A gap in a topic's sequence numbers is a lost sample: that is how a recorder proves it lost nothing
(ChannelStats).
"""

from __future__ import annotations

import struct
import sys
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numba import njit

from firmware_sim.api import EventKind, Severity
from firmware_sim.state import BOARD_STATE
from gcs_bridge.zenoh_bus.schema import (ENUM_FIELDS, EVENT_CODE, EVENT_KINDS, EVENTS, SCHEMA_VERSION, TOPICS_BY_ID,
                                         SchemaError, Topic)

MAGIC = b"TQ"
HEADER = struct.Struct("<2sBBIQ")      # magic, version, topic id, seq, time_us
EVENT_HEAD = struct.Struct("<BB")      # severity, kind
SEQ_MODULO = 1 << 32
MAX_GAPS_LISTED = 20

# The state's fields go on the wire as their bytes are in memory.
if sys.byteorder != "little":
    raise ImportError("the zenoh encoding is little-endian: gathering the state's bytes needs a little-endian host")


def payload_size(topic: Topic) -> int:
    """Bytes of a periodic topic's sample."""
    return HEADER.size + topic.dtype.itemsize


def state_bytes(state: np.void) -> np.ndarray:
    """A read-only byte view of a live BOARD_STATE record (Vehicle.state): what SampleBlock gathers from."""
    if state.dtype != BOARD_STATE:
        raise TypeError(f"not a BOARD_STATE record: {state.dtype}")
    view = np.frombuffer(state.data, dtype=np.uint8)
    view.flags.writeable = False          # read-only whatever the record's array allows: one compiled signature
    return view


def _state_offset(path: tuple[str, ...]) -> int:
    dtype, at = BOARD_STATE, 0
    for part in path:
        dtype, offset = dtype.fields[part][:2]
        at += offset
    return at


class SampleBlock:
    """The samples of some periodic topics back to back in one preallocated buffer, made in one
    compiled call (`stamp`): every field with a source copied from the state's bytes, every header
    written with its topic's next sequence number. The publisher writes the other fields before,
    through `values`. The plan (which bytes go where) is derived from the fields' names."""

    def __init__(self, topics: Sequence[Topic]) -> None:
        self.topics = {t.name: t for t in topics}
        runs, heads, prefixes = [], [], []
        self._slices: dict[str, slice] = {}
        at = 0
        for topic in topics:
            if topic.is_event:
                raise ValueError("events are variable length: use encode_event")
            heads.append(at)
            prefixes.append(int.from_bytes(MAGIC + bytes((SCHEMA_VERSION, topic.id)), "little"))
            for f in topic.fields:
                if not f.source:
                    continue
                sub, offset = topic.dtype.fields[f.name][:2]
                src, dst, n = _state_offset(f.source), at + HEADER.size + offset, sub.itemsize
                if runs and runs[-1][0] + runs[-1][2] == src and runs[-1][1] + runs[-1][2] == dst:
                    runs[-1][2] += n            # adjacent in the state and in the sample: one copy
                else:
                    runs.append([src, dst, n])
            self._slices[topic.name] = slice(at, at + payload_size(topic))
            at += payload_size(topic)
        self.buffer = bytearray(at)
        self._bytes = np.frombuffer(self.buffer, dtype=np.uint8)
        self._runs = np.array(runs, dtype=np.int64).reshape(-1, 3)
        self._heads = np.array(heads, dtype=np.int64)
        self._prefixes = np.array(prefixes, dtype=np.int64)
        self.seqs = np.zeros(len(heads), dtype=np.int64)
        """Each topic's next sequence number, in the order of `topics`."""

    def values(self, name: str) -> np.ndarray:
        """The writable float64 values of a topic the publisher fills (no field with a source)."""
        topic = self.topics[name]
        if any(f.source or f.dtype != np.float64 for f in topic.fields):
            raise ValueError(f"{name}: only a topic of float64 fields the publisher fills has values")
        return np.frombuffer(self.buffer, dtype="<f8", count=topic.dtype.itemsize // 8,
                             offset=self._slices[name].start + HEADER.size)

    def stamp(self, state: np.ndarray, time_us: int) -> None:
        """Gather from `state` (state_bytes) and stamp every sample with time_us [us]."""
        _stamp(self._bytes, state, self._runs, self._heads, self._prefixes, self.seqs, time_us)

    def payload(self, name: str) -> bytearray:
        """A copy of one topic's sample as last stamped (the block is reused)."""
        return self.buffer[self._slices[name]]


def value_slices(topic: Topic) -> dict[str, slice]:
    """Field name -> its slice of SampleBlock.values of the topic."""
    return {name: slice(offset // 8, (offset + sub.itemsize) // 8)
            for name, (sub, offset) in topic.dtype.fields.items()}


@njit(cache=True)
def _put_le(out, at, value, n_bytes):
    for b in range(n_bytes):
        out[at + b] = (value >> (8 * b)) & 0xFF


@njit(cache=True)
def _stamp(block, state, runs, heads, prefixes, seqs, time_us):
    """block[dst:dst + n] = state[src:src + n] for every run (src, dst, n); then at each head j the
    header: the prefix (magic, version, topic id), seqs[j], time_us; seqs[j] + 1 (mod 2**32)."""
    for k in range(runs.shape[0]):
        src, dst, n = runs[k, 0], runs[k, 1], runs[k, 2]
        block[dst:dst + n] = state[src:src + n]
    for j in range(heads.size):
        _put_le(block, heads[j], prefixes[j], 4)
        _put_le(block, heads[j] + 4, seqs[j], 4)
        _put_le(block, heads[j] + 8, time_us, 8)
        seqs[j] = (seqs[j] + 1) % SEQ_MODULO


def encode_event(seq: int, time_us: int, severity: Severity, kind: EventKind, text: str) -> bytes:
    return (HEADER.pack(MAGIC, SCHEMA_VERSION, EVENTS.id, seq % SEQ_MODULO, time_us)
            + EVENT_HEAD.pack(int(severity), EVENT_CODE[kind]) + text.encode("utf-8"))


@dataclass(frozen=True)
class Sample:
    """A decoded sample. Periodic topics fill `values`; events fill severity, kind and text."""

    topic: Topic
    seq: int
    time_us: int
    values: np.void | None = None        # the topic's record (read-only): values["p_W_m"] is (3,) float64
    severity: Severity | None = None
    kind: EventKind | None = None
    text: str = ""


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
    if len(payload) != payload_size(topic):
        raise SchemaError(f"{topic.name}: {len(payload)} bytes, expected {payload_size(topic)}")
    return Sample(topic, seq, time_us, np.frombuffer(payload, dtype=topic.dtype, count=1, offset=HEADER.size)[0])


def split(payload: bytes | bytearray) -> list[bytes]:
    """The samples of a payload, each as its own payload, oldest first; SchemaError if the first
    header is not ours or the payload is not whole samples of its topic."""
    topic, _, _ = decode_header(payload)
    if topic.is_event:
        return [bytes(payload)]
    size = payload_size(topic)
    if len(payload) % size:
        raise SchemaError(f"{topic.name}: {len(payload)} bytes, not a whole number of {size}-byte samples")
    samples = [bytes(payload[at:at + size]) for at in range(0, len(payload), size)]
    if any(sample[3] != topic.id for sample in samples):
        raise SchemaError(f"{topic.name}: a payload mixes topics")
    return samples


def decode_all(payload: bytes | bytearray) -> list[Sample]:
    """Every sample of a payload (split), decoded, oldest first."""
    return [decode(sample) for sample in split(payload)]


def _no_nan(x):
    if isinstance(x, list):
        return [_no_nan(v) for v in x]
    return None if x != x else x


def to_json_dict(sample: Sample) -> dict:
    """The sample as a JSON-ready dict (the message format of a recording).

    Scalars are numbers, arrays (nested) lists; NaN becomes null (JSON has no NaN). Status samples
    also carry the names of their enumerations (mode_name, landed_state_name, phase_name).
    """
    out: dict = {"seq": sample.seq, "time_us": sample.time_us}
    topic = sample.topic
    if topic.is_event:
        out.update(severity=int(sample.severity), severity_name=sample.severity.name, kind=sample.kind.value,
                   text=sample.text)
        return out
    for f in topic.fields:
        value = out[f.name] = _no_nan(sample.values[f.name].tolist())
        names = ENUM_FIELDS.get((topic.name, f.name))
        if names is not None:
            out[f.name + "_name"] = names[int(value)] if value is not None and 0 <= value < len(names) else None
    return out


def json_schema(topic: Topic) -> dict:
    """A JSON Schema (draft 2020-12) of to_json_dict's output for one topic."""
    props: dict = {
        "seq": {"type": "integer", "description": "sequence number, per topic and vehicle (u32, wraps)"},
        "time_us": {"type": "integer", "description": "simulated time of the sample [us]"},
    }
    if topic.is_event:
        props.update(severity={"type": "integer", "description": "MAV_SEVERITY: 0 emergency .. 7 debug"},
                     severity_name={"type": "string"}, kind={"type": "string", "enum": list(EVENT_KINDS)},
                     text={"type": "string", "description": "for a person: what happened, and why"})
    for f in topic.fields:
        rule: dict = {"type": ["number", "null"]} if f.dtype.kind == "f" else {"type": "integer"}
        for n in reversed(f.shape):
            rule = {"type": "array", "items": rule, "minItems": n, "maxItems": n}
        props[f.name] = {**rule, "description": f"{f.description} [{f.unit}]" if f.unit else f.description}
        names = ENUM_FIELDS.get((topic.name, f.name))
        if names is not None:
            props[f.name + "_name"] = {"type": ["string", "null"], "enum": [*names, None]}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"tiltquad.{topic.name}",
            "description": f"{topic.description} (tiltquad schema version {SCHEMA_VERSION})",
            "type": "object", "properties": props, "required": list(props)}


@dataclass
class ChannelStats:
    """What arrived on one key expression, by sequence number."""

    key: str
    samples: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    missing: int = 0                 # samples skipped by forward jumps of seq
    reordered: int = 0               # samples with a seq at or before the last one
    gaps: list[tuple[int, int]] = field(default_factory=list)   # (seq before the gap, samples missing)

    def add(self, seq: int) -> None:
        self.samples += 1
        if self.last_seq is None:
            self.first_seq = self.last_seq = seq
            return
        # Forward is less than half the sequence space ahead, modulo the wrap.
        jump = (seq - self.last_seq) % SEQ_MODULO
        if jump == 1:
            self.last_seq = seq
        elif 0 < jump < SEQ_MODULO // 2:
            self.missing += jump - 1
            if len(self.gaps) < MAX_GAPS_LISTED:
                self.gaps.append((self.last_seq, jump - 1))
            self.last_seq = seq
        else:
            self.reordered += 1
