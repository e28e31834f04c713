"""The vehicle's side of zenoh: publishes its state from vehicle tasks on ``tiltquad/<system id>/<topic>``.

The firmware knows nothing of this. After a publishing tick, one compiled call per rate gathers
the topics of that rate from the vehicle's typed state (Vehicle.state, by the field names the
schema gives) into one preallocated block and stamps their headers; the topics not in the state
(setpoint, status, link) are written into the block from the vehicle's properties first. Each
topic's sample is queued. At the end of the loop's step (the vehicle's, or its fleet's) each
topic's queued samples go in one put, one payload, oldest first (encoding.split): one sample after
every tick in real time, a run's samples once per run of ticks in lockstep (a put costs zenoh
1.5-3 us whatever its size up to about a kilobyte, and the first after a pause wakes its transmit
thread); sooner when more than MAX_QUEUED_SAMPLES would wait. Events are put as they happen, one
each. Rates come from the ZN_RATE_* parameters (each a divisor of SYS_LOOP_HZ, 0 = off, read at
attach).

StatePublisher makes the samples; a Sink takes them, one put function per key expression.
ZenohSink puts them on a zenoh session (ZenohPublisher is the two together); any other sink gets
the same payloads, e.g. the recorder's McapSink, which writes them straight into an MCAP file for
a lockstep run that needs no network (tools/record.py).

Congestion policy, on purpose: a slow or absent subscriber must never stall the loop.
  - Periodic topics: CongestionControl.DROP at priority DATA, batched. With nobody subscribed
    a put is routed nowhere; with a subscriber that falls behind, the session's transmit queue
    fills and the put drops the sample without waiting (the vehicle's session config,
    session.session_config(vehicle=True), sets wait_before_drop = 0). A drop shows up at the
    subscriber as a gap in that topic's sequence numbers.
  - Events: also DROP (BLOCK would stall the loop for up to 5 s, then close the link), but at
    priority INTERACTIVE_HIGH and express: their own queue, which the periodic flood cannot
    fill, and sent at once rather than batched.
zenoh does not tell a publisher that it dropped; the sequence numbers are how loss is seen. A
put that raises is counted (zn_errors on the link topic) and the loop carries on.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Protocol

import numpy as np
import zenoh

from controller.rotations import rot_to_quat
from firmware_sim.api import AttitudeSetpoint, Event, PositionSetpoint, SetpointFrame
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus import encoding
from gcs_bridge.zenoh_bus.schema import (LINK_MAVLINK_STATS, STATUS_COUNTERS, TOPICS, TOPICS_BY_NAME, key_expr,
                                         landed_state_code, mode_code, phase_code)

#: Periodic samples queued at most before they are put: a long step at high rates puts them in
#: bursts of about one zenoh batch (64 kB), which the transmit queue (session.py) holds.
MAX_QUEUED_SAMPLES = 256
#: Rate parameter -> the topics published together at that rate.
RATE_GROUPS: dict[str, tuple[str, ...]] = {
    "ZN_RATE_STATE": ("truth", "estimate"), "ZN_RATE_REF": ("setpoint", "reference"), "ZN_RATE_CTRL": ("controller",),
    "ZN_RATE_ACT": ("actuators",), "ZN_RATE_STATUS": ("status", "navigator"), "ZN_RATE_LINK": ("link",)}


class Sink(Protocol):
    """Where a StatePublisher's samples go."""

    #: What a put may raise that is counted (zn_errors) rather than stopping the loop.
    errors: tuple[type[BaseException], ...]

    def declare(self, key: str, *, event: bool) -> Callable[[bytes | bytearray], object]:
        """The put function of one key expression (event: the events topic, else a periodic one)."""

    def close(self) -> None:
        """Release what the sink holds (called once, by StatePublisher.close)."""


class ZenohSink:
    """Puts on an open zenoh session (closed with the sink if owns_session), with the congestion
    policy of the module docstring."""

    errors = (zenoh.ZError,)

    def __init__(self, session: zenoh.Session, owns_session: bool = False) -> None:
        self.session = session
        self._owns_session = owns_session
        self.publishers: dict[str, zenoh.Publisher] = {}

    def declare(self, key: str, *, event: bool) -> Callable[[bytes | bytearray], object]:
        priority = zenoh.Priority.INTERACTIVE_HIGH if event else zenoh.Priority.DATA
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                             priority=priority, express=event)
        self.publishers[key] = pub
        return pub.put

    def close(self) -> None:
        for pub in self.publishers.values():
            pub.undeclare()
        if self._owns_session:
            self.session.close()


class StatePublisher:
    """Publishes one vehicle's state into a sink (which it closes with itself)."""

    def __init__(self, sink: Sink, vehicle: Vehicle, *,
                 link_stats: Callable[[], Mapping[str, int]] | None = None) -> None:
        """link_stats: returns the MAVLink link's counters (BridgeCore.stats); None for a vehicle
        without MAVLink (those fields are NaN)."""
        self.sink = sink
        self.vehicle = vehicle
        self._link_stats = link_stats
        self._closed = False
        self._state = encoding.state_bytes(vehicle.state)
        sid = vehicle.system_id
        self._puts = {t.name: sink.declare(key_expr(sid, t.name), event=t.is_event) for t in TOPICS}
        self._sink_errors = sink.errors
        self._event_seq = 0
        self._queued: dict[Callable[[bytes | bytearray], object], list[bytes | bytearray]] = {}    # put -> samples
        self._queued_count = 0
        self.samples = 0          # samples made, all topics, less the puts that raised
        self.errors = 0           # puts that raised
        self._setpoints_written = (_UNSET, _UNSET, _UNSET, b"")     # status, its setpoints, target R_WD
        self._fills: dict[str, Callable[[np.ndarray, int], None]] = {
            "setpoint": self._fill_setpoint, "status": self._fill_status, "link": self._fill_link}
        # Compile, or load from numba's cache, the gathering kernel now: not in the loop's first
        # publishing tick (milliseconds: overruns in real time).
        encoding.SampleBlock((TOPICS_BY_NAME["truth"],)).stamp(self._state, 0)

    def attach(self, phase_ticks: int = 0, loop=None) -> dict[str, int]:
        """Register the publishing tasks and the event listener; returns topic -> rate [Hz].
        phase_ticks: each rate's topics go out on the ticks that are phase_ticks modulo its period
        (a fleet staggers its vehicles' bursts so). loop: what steps the vehicle (a Fleet; None:
        the vehicle itself), at the end of whose steps the samples are put.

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
            self.vehicle.add_task(rate, self._task(tuple(t for t, r in rates.items() if r == rate)), phase_ticks)
        self.vehicle.add_event_listener(self._on_event)
        (self.vehicle if loop is None else loop).add_step_end(self.send)
        return rates

    def send(self) -> None:
        """Put the periodic samples made since the last call: each topic's in one payload, in the
        order they were made (at the end of each step of the loop attach was given)."""
        if not self._queued_count:
            return
        queued, self._queued, self._queued_count = self._queued, {}, 0
        failed = 0
        for put, payloads in queued.items():
            try:
                put(payloads[0] if len(payloads) == 1 else b"".join(payloads))
            except self._sink_errors:
                failed += len(payloads)
        self.samples -= failed
        self.errors += failed

    def close(self) -> None:
        """Put what is queued, stop publishing (the vehicle's tasks become no-ops) and close the sink."""
        if self._closed:
            return
        self.send()
        self._closed = True
        self.sink.close()

    def __enter__(self) -> StatePublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------- publishing

    def _task(self, topics: tuple[str, ...]) -> Callable[[int], None]:
        block = encoding.SampleBlock([TOPICS_BY_NAME[name] for name in topics])
        fills = [(self._fills[name], block.values(name)) for name in topics if name in self._fills]
        puts = [(self._puts[name], name) for name in topics]
        state = self._state

        def publish(time_us: int) -> None:
            if self._closed:
                return
            for fill, values in fills:
                fill(values, time_us)
            block.stamp(state, time_us)
            if self._queued_count + len(puts) > MAX_QUEUED_SAMPLES:
                self.send()
            for put, name in puts:
                self._queued.setdefault(put, []).append(block.payload(name))
            self._queued_count += len(puts)
            self.samples += len(puts)       # as made: the link topic's count is the same however stepped
        return publish

    def _on_event(self, event: Event) -> None:
        if self._closed:
            return
        try:
            self._puts["events"](encoding.encode_event(self._event_seq, event.time_us, event.severity, event.kind,
                                                       event.text))
            self.samples += 1
        except self._sink_errors:
            self.errors += 1
        self._event_seq += 1

    # ----------------------------------------------------------------- the topics not in the state

    def _fill_setpoint(self, values: np.ndarray, time_us: int) -> None:
        # The block keeps what was written: a part is rewritten only when it changed (a new
        # setpoint object, a new target attitude); making it costs 2-10 us, comparing 0.2 us.
        sp = self.vehicle.setpoints
        pos, att = sp.position, sp.attitude
        if sp is not self._setpoints_written[0]:    # the vehicle hands out one status until it changes
            _, written_pos, written_att, written_R_WD = self._setpoints_written
            R_WD = sp.target_R_WD.tobytes()
            if pos is not written_pos:
                values[_SP_POSITION] = _position_values(pos)
            if att is not written_att:
                values[_SP_ATTITUDE] = _attitude_values(att)
            if R_WD != written_R_WD:
                values[_SP_TARGET_Q] = rot_to_quat(np.ascontiguousarray(sp.target_R_WD, dtype=float))
            values[_SP_TARGET_P] = sp.target_position_W_m
            self._setpoints_written = (sp, pos, att, R_WD)
        values[_SP_POS_AGE] = math.nan if pos is None else (time_us - sp.position_time_us) * 1e-6
        values[_SP_ATT_AGE] = math.nan if att is None else (time_us - sp.attitude_time_us) * 1e-6

    def _fill_status(self, values: np.ndarray, _time_us: int) -> None:
        v = self.vehicle
        c = v.counters
        values[:] = (float(v.armed), mode_code(v.mode), landed_state_code(v.landed_state), phase_code(v.phase),
                     float(v.failsafe), float(v.armed or not v.prearm_check()), *(c[name] for name in STATUS_COUNTERS))

    def _fill_link(self, values: np.ndarray, _time_us: int) -> None:
        stats = self._link_stats() if self._link_stats is not None else {}
        values[:] = [*(stats.get(name, math.nan) for name in LINK_MAVLINK_STATS), self.samples, self.errors]



class ZenohPublisher(StatePublisher):
    """Publishes one vehicle's state on an open zenoh session (which the caller owns, unless made
    with `open`)."""

    def __init__(self, session: zenoh.Session, vehicle: Vehicle, *,
                 link_stats: Callable[[], Mapping[str, int]] | None = None, owns_session: bool = False) -> None:
        super().__init__(ZenohSink(session, owns_session), vehicle, link_stats=link_stats)
        self.session = session

    @classmethod
    def open(cls, config: zenoh.Config, vehicle: Vehicle, *,
             link_stats: Callable[[], Mapping[str, int]] | None = None) -> ZenohPublisher:
        """Open a session with `config` (session.session_config) owned by the publisher."""
        return cls(zenoh.open(config), vehicle, link_stats=link_stats, owns_session=True)

    def matching(self, topic: str) -> bool:
        """Whether a subscriber for this topic is known to the session (zenoh's matching status)."""
        return self.sink.publishers[key_expr(self.vehicle.system_id, topic)].matching_status.matching


_SP = encoding.value_slices(TOPICS_BY_NAME["setpoint"])
_SP_TARGET_P, _SP_TARGET_Q = _SP["target_p_W_m"], _SP["target_q_WB"]
_SP_POSITION = slice(_SP["pos_p_m"].start, _SP["pos_body_frame"].stop)      # what _position_values makes
_SP_ATTITUDE = slice(_SP["att_q_WB"].start, _SP["att_thrust_B"].stop)       # what _attitude_values makes
_SP_POS_AGE, _SP_ATT_AGE = _SP["pos_age_s"].start, _SP["att_age_s"].start
_UNSET = object()         # not a setpoint, nor None: the first sample writes every part


def _masked(values, valid) -> np.ndarray:
    return np.where(valid, values, math.nan)


def _position_values(pos: PositionSetpoint | None) -> np.ndarray:
    """pos_p_m .. pos_body_frame of the setpoint topic (NaN where ignored or absent)."""
    if pos is None:
        return np.full(12, math.nan)
    return np.concatenate((_masked(pos.position_W_m, pos.position_valid),
                           _masked(pos.velocity_W_mps, pos.velocity_valid),
                           _masked(pos.acceleration_W_mps2, pos.acceleration_valid),
                           np.array([pos.yaw_rad, pos.yaw_rate_radps, pos.frame is SetpointFrame.BODY],
                                    dtype=float)))        # None becomes NaN


def _attitude_values(att: AttitudeSetpoint | None) -> np.ndarray:
    """att_q_WB .. att_thrust_B of the setpoint topic (NaN where ignored or absent)."""
    if att is None:
        return np.full(10, math.nan)
    q = np.full(4, math.nan) if att.q_WB is None else att.q_WB
    thrust = np.full(3, math.nan) if att.thrust_B is None else att.thrust_B
    return np.concatenate((q, _masked(att.omega_B_radps, att.omega_valid), thrust))
