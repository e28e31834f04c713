"""The zenoh edge: publishes a vehicle's internal state from vehicle tasks.

The controller and plant know nothing of this; it reads the vehicle's snapshot, internals and
counters after a tick (on the compiled path, gathers them from the tick's buffer), encodes
them with firmware_sim.telemetry_schema into preallocated buffers, and puts them on
``tiltquad/<system id>/<topic>``. Rates come from the ZN_RATE_*
parameters (each a divisor of SYS_LOOP_HZ, 0 = off, read at attach). Events are published
as they happen.

Congestion policy, on purpose: a slow or absent subscriber must never stall the loop.
  - Periodic topics: CongestionControl.DROP at priority DATA, batched. With nobody
    subscribed a put is routed nowhere; with a subscriber that falls behind, the session's
    transmit queue fills and the put drops the sample without waiting (the vehicle's session
    config in tools/zenoh_config.py sets wait_before_drop = 0). A drop shows up at the
    subscriber as a gap in that topic's sequence numbers.
  - Events: also DROP (BLOCK would stall the loop for up to 5 s, then close the link), but
    at priority INTERACTIVE_HIGH and express: their own queue, which the periodic flood cannot
    fill, and sent at once rather than batched.
zenoh does not tell a publisher that it dropped; the sequence numbers are how loss is seen.
A put that raises is counted (zn_errors on the link topic) and the loop carries on.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping

import numpy as np
import zenoh

from controller.jit import JIT, njit
from controller.rotations import rot_to_quat
from firmware_sim import telemetry_schema as ts
from firmware_sim.api import AttitudeSetpoint, Event, PositionSetpoint, SetpointFrame
from firmware_sim.tick_fast import rot_to_quat_into
from firmware_sim.vehicle import BUFFER_FIELDS, BUFFER_INTERNALS, BUFFER_R_WD

#: Rate parameter -> the topics published together at that rate.
RATE_GROUPS: dict[str, tuple[str, ...]] = {
    "ZN_RATE_STATE": ("truth", "estimate"),
    "ZN_RATE_REF": ("setpoint", "reference"),
    "ZN_RATE_CTRL": ("controller",),
    "ZN_RATE_ACT": ("actuators",),
    "ZN_RATE_STATUS": ("status",),
    "ZN_RATE_LINK": ("link",),
}


class ZenohPublisher:
    """Publishes one vehicle's state on an open zenoh session (which the caller owns,
    unless made with `open`)."""

    def __init__(self, session: zenoh.Session, vehicle, *,
                 link_stats: Callable[[], Mapping[str, int]] | None = None, owns_session: bool = False) -> None:
        """vehicle: a firmware_sim Vehicle. link_stats: returns the MAVLink link's counters
        (BridgeCore.stats); None for a vehicle without MAVLink (those fields are NaN)."""
        self.session = session
        self.vehicle = vehicle
        self._link_stats = link_stats
        self._owns_session = owns_session
        self._closed = False
        sid = vehicle.system_id
        self._enc = {t.name: ts.SampleEncoder(t) for t in ts.TOPICS if not t.is_event}
        self._pub = {
            name: session.declare_publisher(ts.key_expr(sid, name), congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.DATA, express=False)
            for name in self._enc
        }
        self._event_pub = session.declare_publisher(ts.key_expr(sid, "events"),
                                                    congestion_control=zenoh.CongestionControl.DROP,
                                                    priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        self._event_seq = 0
        self.samples = 0          # puts, all topics
        self.errors = 0           # puts that raised
        self._internals_us = -1
        self._internals: dict = {}
        self._setpoint_parts: tuple = (_UNSET, _UNSET, _UNSET, None)     # what the setpoint sample was made of
        self._fill: dict[str, Callable[[ts.SampleEncoder], None]] = {
            "truth": self._fill_truth, "estimate": self._fill_estimate, "setpoint": self._fill_setpoint,
            "reference": self._fill_reference, "controller": self._fill_controller,
            "actuators": self._fill_actuators, "status": self._fill_status, "link": self._fill_link,
        }
        compiled_state = vehicle.compiled_state
        if compiled_state is not None:
            # The same values gathered in one call from the compiled tick's buffer: no snapshot.
            self._buffer, self._outputs_us = compiled_state
            # Compile, or load from numba's cache, the gathering kernel now: not in the loop's
            # first publishing tick (2.5 ms, two overruns in real time).
            _GatheredSamples(("reference",), self._buffer, self._outputs_us).fill(0)

    @classmethod
    def open(cls, config: zenoh.Config, vehicle, *,
             link_stats: Callable[[], Mapping[str, int]] | None = None) -> ZenohPublisher:
        """Open a session with `config` (see tools/zenoh_config.py) owned by the publisher."""
        return cls(zenoh.open(config), vehicle, link_stats=link_stats, owns_session=True)

    def attach(self) -> dict[str, int]:
        """Register the publishing tasks and the event listener; returns topic -> rate [Hz].

        ValueError if a ZN_RATE_* does not divide the tick rate.
        """
        group_rates = {param: int(self.vehicle.params[param]) for param in RATE_GROUPS}
        for param, rate in group_rates.items():       # all checked before any task is added
            if rate and self.vehicle.tick_hz % rate:
                raise ValueError(f"{param} = {rate} Hz does not divide SYS_LOOP_HZ = {self.vehicle.tick_hz} Hz")
        rates: dict[str, int] = {}
        for param, rate in group_rates.items():
            if rate:
                rates.update(dict.fromkeys(RATE_GROUPS[param], rate))
        for rate in dict.fromkeys(rates.values()):        # one task per rate, topics in RATE_GROUPS order
            self.vehicle.add_task(rate, self._task(tuple(t for t, r in rates.items() if r == rate)))
        self.vehicle.add_event_listener(self._on_event)
        return rates

    def matching(self, topic: str) -> bool:
        """Whether a subscriber for this topic is known to the session (zenoh's matching status)."""
        pub = self._event_pub if topic == "events" else self._pub[topic]
        return pub.matching_status.matching

    def close(self) -> None:
        """Stop publishing (the vehicle's tasks become no-ops) and release zenoh resources."""
        if self._closed:
            return
        self._closed = True
        for pub in (*self._pub.values(), self._event_pub):
            pub.undeclare()
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> ZenohPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------- publishing

    def _task(self, topics: tuple[str, ...]) -> Callable[[int], None]:
        gathered = tuple(t for t in topics if t in _GATHERED) if self.vehicle.compiled_state is not None else ()
        block = _GatheredSamples(gathered, self._buffer, self._outputs_us) if gathered else None
        # Per topic, in RATE_GROUPS order: (publisher, None, its bytes in the block) or
        # (publisher, encoder, fill).
        steps = [(self._pub[name], None, block.parts[name]) if name in gathered
                 else (self._pub[name], self._enc[name], self._fill[name]) for name in topics]

        def publish(time_us: int) -> None:
            if self._closed:
                return
            if block is not None:
                block.fill(time_us)
            for pub, enc, fill_or_part in steps:
                if enc is None:
                    self._put(pub, block.payload[fill_or_part])     # a copy: the block is reused
                else:
                    fill_or_part(enc)
                    self._put(pub, enc.finish(time_us))
        return publish

    def _put(self, pub: zenoh.Publisher, payload: bytes | bytearray) -> None:
        try:
            pub.put(payload)
            self.samples += 1
        except zenoh.ZError:
            self.errors += 1

    def _on_event(self, event: Event) -> None:
        if self._closed:
            return
        self._put(self._event_pub, ts.encode_event(self._event_seq, event.time_us, event.severity, event.kind,
                                                   event.text))
        self._event_seq += 1

    def _law(self) -> dict:
        """The vehicle's internals, built once per tick however many topics need them."""
        v = self.vehicle
        if self._internals_us != v.time_us:
            self._internals = v.internals
            self._internals_us = v.time_us
        return self._internals

    # ----------------------------------------------------------------- fields
    # Each fill writes the whole float64 area in one numpy call where it can: this runs inside
    # the loop, and per-field assignments cost about 0.5 us each.

    def _fill_truth(self, enc: ts.SampleEncoder) -> None:
        s = self.vehicle.snapshot()
        np.concatenate([getattr(s, name) for name in _TRUTH_FIELDS], out=enc.values)

    def _fill_estimate(self, enc: ts.SampleEncoder) -> None:
        # The estimator is perfect (firmware_sim/vehicle.py): the law sees the snapshot's state.
        s = self.vehicle.snapshot()
        np.concatenate([getattr(s, name) for name in _ESTIMATE_FIELDS], out=enc.values)

    def _fill_setpoint(self, enc: ts.SampleEncoder) -> None:
        # The sample buffer keeps what was written: a part is rewritten only when it changed
        # (a new status, a new setpoint object, a new target attitude), on plain floats.
        v = self.vehicle
        sp = v.setpoints
        values = enc.values
        last_sp, last_pos, last_att, last_R = self._setpoint_parts
        pos, att = sp.position, sp.attitude
        if sp is not last_sp:
            if pos is not last_pos:
                values[_SP_POSITION] = _position_values(pos)
            if att is not last_att:
                values[_SP_ATTITUDE] = _attitude_values(att)
            R_bytes = sp.target_R_WD.tobytes()
            if R_bytes != last_R:
                values[_SP_TARGET_Q] = rot_to_quat(sp.target_R_WD)
            values[_SP_TARGET_P] = sp.target_position_W_m
            self._setpoint_parts = (sp, pos, att, R_bytes)
        now_us = v.time_us
        values[_SP_POS_AGE] = math.nan if pos is None else (now_us - sp.position_time_us) * 1e-6
        values[_SP_ATT_AGE] = math.nan if att is None else (now_us - sp.attitude_time_us) * 1e-6

    def _fill_reference(self, enc: ts.SampleEncoder) -> None:
        r = self._law()["reference"]
        # q_d_WB as the snapshot makes it, from the same R_WD, without making a snapshot.
        np.concatenate((r.p_W_m, r.v_W_mps, r.a_W_mps2, r.j_W_mps3, rot_to_quat(r.R_WD),
                        r.omega_D_radps, r.omega_dot_D_radps2, r.omega_ddot_D_radps3), out=enc.values)

    def _fill_controller(self, enc: ts.SampleEncoder) -> None:
        law = self._law()
        np.concatenate((law["w"], law["w_dot"], law["tilt_rate_cmd_radps"], law["tilt_cmd_rad"],
                        (law["H"], law["sigma_min_A"]), law["e_p_W_m"], law["e_R_rad"]), out=enc.values)

    def _fill_actuators(self, enc: ts.SampleEncoder) -> None:
        s = self.vehicle.snapshot()
        np.concatenate((s.outputs_us, s.output_rotor_speed_radps, s.output_tilt_rad, s.rotor_speed_radps, s.tilt_rad),
                       out=enc.values, casting="unsafe")

    def _fill_status(self, enc: ts.SampleEncoder) -> None:
        # From the vehicle's own properties, as its snapshot takes them, without making one.
        v = self.vehicle
        c = v.counters
        enc.values[:] = (float(v.armed), ts.mode_code(v.mode), ts.landed_state_code(v.landed_state),
                         ts.PHASES.index(v.phase.value), float(v.failsafe), float(v.armed or not v.prearm_check()),
                         *(c[name] for name in _STATUS_COUNTERS))

    def _fill_link(self, enc: ts.SampleEncoder) -> None:
        stats = self._link_stats() if self._link_stats is not None else {}
        enc.values[:] = [*(stats.get(name, math.nan) for name in ts.LINK_MAVLINK_STATS), self.samples, self.errors]


def _names(topic: str) -> tuple[str, ...]:
    return tuple(f.name for f in ts.TOPICS_BY_NAME[topic].fields)


# Field orders the fills rely on; test_zenoh_publisher checks every field against the vehicle.
_TRUTH_FIELDS = _names("truth")               # = VehicleSnapshot attribute names
_ESTIMATE_FIELDS = _names("estimate")
_STATUS_COUNTERS = _names("status")[6:]       # after armed, mode, landed_state, phase, failsafe, prearm_ok
_ACTUATOR_FIELDS = ("output_rotor_speed_radps", "output_tilt_rad", "rotor_speed_radps", "tilt_rad")   # after outputs_us


# ----------------------------------------------------------------------------- gathered topics

#: Topics gathered from Vehicle.compiled_state, per field: "outputs" (the outputs array),
#: "quaternion" (made from the buffer's R_WD), else the buffer's part of that name
#: (BUFFER_FIELDS, BUFFER_INTERNALS). The rest are filled in Python.
_GATHERED: dict[str, dict[str, str]] = {
    "truth": {name: name for name in _TRUTH_FIELDS},
    "estimate": {name: name for name in _ESTIMATE_FIELDS},
    "reference": {**{name: name for name in _names("reference")}, "q_d_WB": "quaternion"},
    "controller": {name: name for name in _names("controller")},
    "actuators": {"outputs_us": "outputs", **dict(zip(_names("actuators")[1:], _ACTUATOR_FIELDS))},
}
_HEADER_WORDS = ts.HEADER.size // 8


class _GatheredSamples:
    """The samples of some gathered topics, back to back in one buffer, made in one compiled
    call (_gather_samples) from the tick's buffer: the values SampleEncoder's would hold, with
    the same headers and per-topic sequence numbers."""

    def __init__(self, topics: tuple[str, ...], buffer: np.ndarray, outputs_us: np.ndarray) -> None:
        self._buffer, self._outputs_us = buffer, outputs_us
        parts = {**BUFFER_FIELDS, **BUFFER_INTERNALS}
        source, dest, quat_from, quat_to, heads, prefixes = [], [], [], [], [], []
        self.parts: dict[str, slice] = {}
        at = 0                      # in words (8 bytes)
        for name in topics:
            topic = ts.TOPICS_BY_NAME[name]
            heads.append(at)
            prefixes.append(int.from_bytes(ts.HEADER.pack(ts.MAGIC, ts.SCHEMA_VERSION, topic.id, 0, 0)[:4], "little"))
            values_at = at + _HEADER_WORDS
            for f in topic.fields:
                where = _GATHERED[name][f.name]
                to = np.arange(values_at + topic.offsets[f.name].start, values_at + topic.offsets[f.name].stop)
                if where == "quaternion":
                    quat_from.append(BUFFER_R_WD.start)
                    quat_to.append(to[0])
                    continue
                dest.extend(to.tolist())
                if where == "outputs":
                    source.extend(range(-1, -1 - f.size, -1))
                else:
                    source.extend(range(parts[where].start, parts[where].stop))
            self.parts[name] = slice(8 * at, 8 * at + topic.payload_size)
            at += topic.payload_size // 8
        self.payload = bytearray(8 * at)
        self._words = np.frombuffer(self.payload, dtype="<u8")
        self._values = np.frombuffer(self.payload, dtype="<f8")
        self._plan = tuple(np.array(v, dtype=np.int64) for v in (source, dest, quat_from, quat_to, heads, prefixes))
        self._seqs = np.zeros(len(topics), dtype=np.int64)

    def fill(self, time_us: int) -> None:
        """The samples of the tick just run, stamped time_us; each topic's next sequence number."""
        _gather_samples(self._words, self._values, self._buffer, self._outputs_us, *self._plan, self._seqs, time_us)


@njit(**JIT)
def _gather_samples(words, values, buffer, outputs_us, source, dest, quat_from, quat_to, heads, prefixes, seqs,
                    time_us):
    """values[dest[i]] = buffer[source[i]] (source < 0: outputs_us[-1 - source]); the quaternion of
    buffer's R_WD (9,) at quat_from[k] into values[quat_to[k]:+4]; the header of sample j at word
    heads[j]: prefix (magic, version, topic id), sequence number, time_us."""
    for i in range(source.size):
        s = source[i]
        values[dest[i]] = buffer[s] if s >= 0 else outputs_us[-1 - s]
    for k in range(quat_from.size):
        rot_to_quat_into(buffer[quat_from[k]:quat_from[k] + 9], values[quat_to[k]:quat_to[k] + 4])
    for j in range(heads.size):
        words[heads[j]] = np.uint64(prefixes[j]) | (np.uint64(seqs[j]) << np.uint64(32))
        words[heads[j] + 1] = np.uint64(time_us)
        seqs[j] = (seqs[j] + 1) % ts.SEQ_MODULO


_SP = ts.TOPICS_BY_NAME["setpoint"].offsets
_SP_TARGET_P, _SP_TARGET_Q = _SP["target_p_W_m"], _SP["target_q_WB"]
_SP_POSITION = slice(_SP["pos_p_m"].start, _SP["pos_body_frame"].stop)      # what _position_values makes
_SP_ATTITUDE = slice(_SP["att_q_WB"].start, _SP["att_thrust_B"].stop)       # what _attitude_values makes
_SP_POS_AGE, _SP_ATT_AGE = _SP["pos_age_s"].start, _SP["att_age_s"].start
_UNSET = object()         # not a setpoint, nor None: the first sample makes every part


def _masked(values, valid) -> list[float]:
    return [x if ok else math.nan for x, ok in zip(np.asarray(values, dtype=float).tolist(), valid)]


def _position_values(pos: PositionSetpoint | None) -> list[float]:
    """pos_p_m .. pos_body_frame of the setpoint topic (NaN where ignored or absent)."""
    if pos is None:
        return [math.nan] * 12
    return (_masked(pos.position_W_m, pos.position_valid) + _masked(pos.velocity_W_mps, pos.velocity_valid)
            + _masked(pos.acceleration_W_mps2, pos.acceleration_valid)
            + [math.nan if pos.yaw_rad is None else pos.yaw_rad,
               math.nan if pos.yaw_rate_radps is None else pos.yaw_rate_radps,
               float(pos.frame is SetpointFrame.BODY)])


def _attitude_values(att: AttitudeSetpoint | None) -> list[float]:
    """att_q_WB .. att_thrust_B of the setpoint topic (NaN where ignored or absent)."""
    if att is None:
        return [math.nan] * 10
    q = [math.nan] * 4 if att.q_WB is None else np.asarray(att.q_WB, dtype=float).tolist()
    thrust = [math.nan] * 3 if att.thrust_B is None else np.asarray(att.thrust_B, dtype=float).tolist()
    return q + _masked(att.omega_B_radps, att.omega_valid) + thrust
