"""The zenoh publisher with a real Vehicle and real zenoh sessions on loopback: rates, samples
carrying the vehicle's typed state field by field, the non-blocking congestion policy, a subscriber
that is absent or stalled, and the cost of publishing per simulated second."""

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from numba import config as numba_config

from controller.trajectories import paper_simulation_1
from firmware_sim.api import AttitudeSetpoint, FlightMode, PositionSetpoint, SetpointFrame
from firmware_sim.pacing import loop_cpu
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus import encoding, schema
from gcs_bridge.zenoh_bus.encoding import ChannelStats
from gcs_bridge.zenoh_bus.publisher import MAX_QUEUED_SAMPLES, RATE_GROUPS, StatePublisher, ZenohPublisher
from gcs_bridge.zenoh_bus.session import Session, drain, open_session, session_config, subscribe, wait_connected
from tools.ports import free_port

WAIT_S = 10.0
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="threads' CPU affinity is read from /proc")
compiled_only = pytest.mark.skipif(numba_config.DISABLE_JIT, reason="NUMBA_DISABLE_JIT: nothing is compiled")


class Collector:
    """Every sample a real subscriber received, decoded, per topic."""

    def __init__(self, session: Session, key: str = "tiltquad/**", gate: threading.Event | None = None):
        self.samples: dict[str, list[encoding.Sample]] = {}
        self._gate = gate
        self._lock = threading.Lock()
        self.subscriber = subscribe(session, key, self._on_sample)

    def _on_sample(self, key: str, payload: bytes) -> None:
        if self._gate is not None:
            self._gate.wait()
        decoded = encoding.decode_all(payload)
        with self._lock:
            self.samples.setdefault(key, []).extend(decoded)

    def count(self, key: str) -> int:
        with self._lock:
            return len(self.samples.get(key, []))

    def newest_seq(self, key: str) -> int:
        with self._lock:
            return max((s.seq for s in self.samples.get(key, [])), default=-1)

    def wait_for(self, key: str, n: int, timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.count(key) < n:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True


@pytest.fixture
def link():
    """(vehicle-side session config, subscriber session) connected over loopback TCP."""
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    with open_session(session_config(connect=[endpoint])) as subscriber_session:
        yield session_config(listen=[endpoint], vehicle=True), subscriber_session


def publishing_vehicle(config, params=None, **kwargs):
    vehicle = Vehicle(ParameterTable(params or {}), **kwargs)
    return vehicle, ZenohPublisher.open(config, vehicle)


def wait_matched(publisher: ZenohPublisher, subscriber_session, topics=tuple(t.name for t in schema.TOPICS)) -> None:
    assert wait_connected(subscriber_session, WAIT_S)
    deadline = time.monotonic() + WAIT_S
    while not all(publisher.matching(t) for t in topics):
        assert time.monotonic() < deadline, "the subscriber never became known to the publisher"
        time.sleep(0.01)


def test_topics_arrive_at_their_parameter_rates_with_consecutive_seq(link):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config, {"ZN_RATE_STATE": 200, "ZN_RATE_STATUS": 20}, system_id=3)
    with publisher:
        collector = Collector(sub_session)
        wait_matched(publisher, sub_session)
        rates = publisher.attach()
        assert rates == {"truth": 200, "estimate": 200, "setpoint": 100, "reference": 100, "controller": 100,
                         "actuators": 100, "status": 20, "navigator": 20, "link": 1}
        vehicle.step(vehicle.tick_hz)               # one simulated second
        for topic, rate in rates.items():
            key = f"tiltquad/3/{topic}"
            assert collector.wait_for(key, rate), (topic, collector.count(key))
            got = collector.samples[key]
            assert [s.seq for s in got] == list(range(rate))
            assert [s.time_us for s in got] == [(i + 1) * 1_000_000 // rate for i in range(rate)]
            assert all(s.topic.name == topic for s in got)


def at(record, path):
    """The field of a BOARD_STATE record at path ("truth", "p_W_m")."""
    for part in path:
        record = record[part]
    return np.asarray(record)


def test_samples_carry_the_vehicles_typed_state_field_by_field(link):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config)
    gathered = [t for t in schema.TOPICS if any(f.source for f in t.fields)]
    with publisher:
        collector = Collector(sub_session)
        wait_matched(publisher, sub_session)
        publisher.attach()
        vehicle.step(10)                             # before the law ever ran: its outputs are zeros
        assert collector.wait_for("tiltquad/1/controller", 1)
        idle = collector.samples["tiltquad/1/controller"][-1].values
        assert all(np.all(np.asarray(idle[name]) == 0.0) for name in idle.dtype.names)
        assert vehicle.arm().accepted and vehicle.takeoff(1.5).accepted
        vehicle.step(2990)                           # a publishing tick of every 100 Hz topic
        state, counters = vehicle.state.copy(), dict(vehicle.counters)
        for topic in ("truth", "setpoint", "reference", "controller", "actuators", "status"):
            assert collector.wait_for(f"tiltquad/1/{topic}", 300 if topic != "status" else 30)

        def last(topic):
            sample = collector.samples[f"tiltquad/1/{topic}"][-1]
            assert sample.time_us == state["time_us"] == 3_000_000
            return sample.values

        for topic in gathered:
            values = last(topic.name)
            for f in topic.fields:
                np.testing.assert_array_equal(values[f.name], at(state, f.source), f"{topic.name}.{f.name}")
        truth, controller = last("truth"), last("controller")
        assert truth["p_W_m"][2] > 0.3 and not truth["on_ground"]      # it is climbing: not all zeros
        assert controller["sigma_min_A"] > 0 and controller["H"] > 0
        np.testing.assert_array_equal(last("reference")["R_WD"], state["reference"]["R_WD"])   # (3, 3)
        setpoint = last("setpoint")
        np.testing.assert_allclose(setpoint["target_p_W_m"][2], 1.5)
        assert np.all(np.isnan(setpoint["pos_p_m"])) and np.isnan(setpoint["att_age_s"])   # none sent
        actuators = last("actuators")
        assert np.all(np.abs(np.abs(actuators["out_rotor_speed_radps"]) - np.abs(actuators["rotor_speed_radps"]))
                      < 30.0)
        status = collector.samples["tiltquad/1/status"][-1]
        assert status.values["armed"] == 1.0 and schema.FLIGHT_MODES[int(status.values["mode"])] == "TAKEOFF"
        assert schema.PHASES[int(status.values["phase"])] == "flying"
        assert schema.LANDED_STATES[int(status.values["landed_state"])] == vehicle.landed_state.name
        assert status.values["ticks"] == counters["ticks"] == 3000
        for name in schema.STATUS_COUNTERS:
            assert status.values[name] == counters[name]


@pytest.mark.parametrize("truth_state", [0, 1])
def test_the_estimate_topic_is_the_estimators_and_the_truth_only_on_the_truth_path(link, truth_state):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config, {"SIM_EST_TRUTH": truth_state})
    with publisher:
        collector = Collector(sub_session)
        wait_matched(publisher, sub_session, ("truth", "estimate"))
        publisher.attach()
        assert vehicle.arm().accepted and vehicle.takeoff(1.0).accepted
        vehicle.step(3000)
        assert collector.wait_for("tiltquad/1/estimate", 300) and collector.wait_for("tiltquad/1/truth", 300)
        estimate, truth = (collector.samples[f"tiltquad/1/{topic}"] for topic in ("estimate", "truth"))
        assert [s.time_us for s in estimate] == [s.time_us for s in truth]
        p_error = np.array([e.values["p_W_m"] - t.values["p_W_m"] for e, t in zip(estimate, truth)])
        q_error = np.array([e.values["q_WB"] - t.values["q_WB"] for e, t in zip(estimate, truth)])
        if truth_state:
            assert not p_error.any() and not q_error.any()
            assert estimate[-1].values["phase"] == 3
        else:
            assert 0.001 < np.abs(p_error).max() < 0.5 and 1e-5 < np.abs(q_error).max() < 0.05
            assert estimate[-1].values["gps_fusing"] == 1 and estimate[-1].values["attitude_valid"] == 1


def test_the_status_topic_shows_trajectory_mode(link):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config, {"ZN_RATE_STATUS": 100})
    with publisher:
        collector = Collector(sub_session, "tiltquad/1/status")
        wait_matched(publisher, sub_session, ("status",))
        publisher.attach()
        vehicle.fly_trajectory(paper_simulation_1())
        vehicle.step(100)
        assert vehicle.mode is FlightMode.TRAJECTORY
        assert collector.wait_for("tiltquad/1/status", 10)
        last = collector.samples["tiltquad/1/status"][-1]
        assert schema.FLIGHT_MODES[int(last.values["mode"])] == "TRAJECTORY" and last.values["armed"] == 1.0
        assert encoding.to_json_dict(last)["mode_name"] == "TRAJECTORY"


def test_the_setpoint_topic_carries_the_last_accepted_setpoints_as_they_change(link):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config)
    with publisher:
        collector = Collector(sub_session, "tiltquad/1/setpoint")
        wait_matched(publisher, sub_session, ("setpoint",))
        publisher.attach()
        vehicle.step(10)
        pos = PositionSetpoint(position_W_m=np.array([1.0, 2.0, 3.0]), position_valid=(True, False, True),
                               velocity_W_mps=np.array([0.1, 0.2, 0.3]), velocity_valid=(False, True, False),
                               yaw_rad=0.5, frame=SetpointFrame.BODY)
        assert vehicle.set_position_setpoint(pos).accepted
        vehicle.step(10)
        att = AttitudeSetpoint(q_WB=np.array([0.0, 1.0, 0.0, 0.0]), omega_B_radps=np.array([0.0, 0.1, 0.0]),
                               omega_valid=(False, True, False), thrust_B=np.array([0.0, 0.0, 0.5]))
        assert vehicle.set_attitude_setpoint(att).accepted
        vehicle.step(10)
        assert vehicle.set_position_setpoint(PositionSetpoint(velocity_W_mps=np.zeros(3), velocity_valid=(True,) * 3,
                                                              yaw_rate_radps=0.2)).accepted
        vehicle.step(10)
        assert collector.wait_for("tiltquad/1/setpoint", 4)
        none, position, both, replaced = (s.values for s in collector.samples["tiltquad/1/setpoint"][:4])
        nan = np.nan
        for sample in (none, position, both, replaced):       # not flying: unmoved from the aligning estimate
            np.testing.assert_array_equal(sample["target_p_W_m"], vehicle.setpoints.target_position_W_m)
            np.testing.assert_array_equal(sample["target_q_WB"], none["target_q_WB"])
            assert abs(none["target_q_WB"][0]) > 0.999
        assert np.all(np.isnan(none["pos_p_m"])) and np.isnan(none["pos_age_s"])
        for sample in (position, both):
            np.testing.assert_array_equal(sample["pos_p_m"], [1.0, nan, 3.0])
            np.testing.assert_array_equal(sample["pos_v_mps"], [nan, 0.2, nan])
            assert np.all(np.isnan(sample["pos_a_mps2"]))
            assert (sample["pos_yaw_rad"], sample["pos_body_frame"]) == (0.5, 1.0)
            assert np.isnan(sample["pos_yaw_rate_radps"])
        assert position["pos_age_s"] == pytest.approx(0.01) and both["pos_age_s"] == pytest.approx(0.02)
        assert np.all(np.isnan(position["att_q_WB"])) and np.isnan(position["att_age_s"])
        for sample in (both, replaced):
            np.testing.assert_array_equal(sample["att_q_WB"], [0.0, 1.0, 0.0, 0.0])
            np.testing.assert_array_equal(sample["att_omega_B_radps"], [nan, 0.1, nan])
            np.testing.assert_array_equal(sample["att_thrust_B"], [0.0, 0.0, 0.5])
        assert replaced["att_age_s"] == pytest.approx(0.02)
        assert np.all(np.isnan(replaced["pos_p_m"])) and replaced["pos_yaw_rate_radps"] == 0.2
        assert (replaced["pos_body_frame"], replaced["pos_age_s"]) == (0.0, pytest.approx(0.01))


def test_events_are_published_as_they_happen_with_their_own_sequence(link):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config)
    with publisher:
        collector = Collector(sub_session, "tiltquad/1/events")
        wait_matched(publisher, sub_session, ["events"])
        publisher.attach()
        vehicle.step(10)
        vehicle.takeoff(1e6)                         # refused: out of range
        vehicle.arm()
        vehicle.step(10)
        vehicle.disarm()
        assert collector.wait_for("tiltquad/1/events", 3)
        events = collector.samples["tiltquad/1/events"]
        assert [e.seq for e in events] == [0, 1, 2]
        assert [e.kind.value for e in events] == ["refused", "armed", "disarmed"]
        assert "out of range" in events[0].text and events[0].time_us == 10_000
        assert events[2].time_us == 20_000


def test_state_at_the_tick_rate_arrives_without_a_missing_tick(link):
    config, sub_session = link
    rates = {name: 1000 for name in RATE_GROUPS}
    vehicle, publisher = publishing_vehicle(config, rates)
    with publisher:
        collector = Collector(sub_session)
        wait_matched(publisher, sub_session)
        publisher.attach()
        vehicle.arm()
        vehicle.takeoff()
        vehicle.step(2000)
        for t in schema.TOPICS:
            if t.is_event:
                continue
            key = f"tiltquad/1/{t.name}"
            assert collector.wait_for(key, 2000), (key, collector.count(key))
            stats = ChannelStats(key)
            for s in collector.samples[key]:
                stats.add(s.seq)
            assert stats.samples == 2000 and stats.missing == 0 and stats.reordered == 0
            assert [s.time_us for s in collector.samples[key]][:3] == [1000, 2000, 3000]


def _thread_affinities() -> dict[str, set[int]]:
    """name-tid -> CPUs, for every thread of this process but the calling one."""
    me = threading.get_native_id()
    out = {}
    for tid in map(int, os.listdir("/proc/self/task")):
        if tid != me:
            with open(f"/proc/self/task/{tid}/comm") as comm:
                out[f"{comm.read().strip()}-{tid}"] = os.sched_getaffinity(tid)
    return out


@pytest.mark.serial
@linux_only
def test_with_a_loop_cpu_the_loop_has_its_cpu_to_itself_and_zenohs_threads_the_others(link, caplog):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config)
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed)
    seen = []
    vehicle.add_task(100, lambda _t: seen.append(os.sched_getaffinity(0)))
    with publisher:
        collector = Collector(sub_session)
        wait_matched(publisher, sub_session)
        publisher.attach()
        before = _thread_affinities()
        with loop_cpu(cpu) as pinned:
            inside = _thread_affinities()
            vehicle.step(100)
        assert collector.wait_for("tiltquad/1/truth", 10)
        after = _thread_affinities()
    assert any(name.startswith("tx-") for name in inside)        # zenoh's transmit thread is among them
    if len(allowed) >= 2:
        assert pinned and seen == [{cpu}] * 10
        assert all(cpus == allowed - {cpu} for cpus in inside.values()), inside
    else:                   # one CPU: nothing to keep apart, and a warning says so
        assert not pinned and seen == [allowed] * 10 and inside == before
        assert "no other CPU" in caplog.text
    assert os.sched_getaffinity(0) == allowed
    still_there = before.keys() & after.keys()
    assert {name: after[name] for name in still_there} == {name: before[name] for name in still_there}


@linux_only
def test_a_loop_cpu_this_process_may_not_use_is_refused():
    with pytest.raises(ValueError, match="may run on CPUs"):
        with loop_cpu(max(os.sched_getaffinity(0)) + 1):
            pass


def test_rate_zero_turns_a_topic_off_and_a_rate_must_divide_the_tick():
    vehicle = Vehicle(ParameterTable({"ZN_RATE_CTRL": 0, "ZN_RATE_LINK": 0}))
    with open_session(session_config()) as session:
        publisher = ZenohPublisher(session, vehicle)
        rates = publisher.attach()
        assert "controller" not in rates and "link" not in rates and rates["truth"] == 100
        publisher.close()
        bad = Vehicle(ParameterTable({"ZN_RATE_STATE": 300}))
        publisher = ZenohPublisher(session, bad)
        with pytest.raises(ValueError, match="ZN_RATE_STATE = 300 Hz does not divide SYS_LOOP_HZ = 1000"):
            publisher.attach()
        bad.step(100)
        bad.arm()
        assert publisher.samples == 0          # refused whole: no topic, no event
        publisher.close()


class TickSink:
    """A sink (publisher.Sink) that notes, for every sample put, the vehicle's tick then and the
    sample's time, and the topic of every put."""

    errors = ()

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.puts: list[tuple[str, int, int]] = []       # (topic, tick at the put, sample's time_us)
        self.payload_topics: list[str] = []              # one per put

    def declare(self, key: str, *, event: bool):
        topic = key.rsplit("/", 1)[1]

        def put(payload) -> None:
            self.payload_topics.append(topic)
            self.puts += [(topic, self.vehicle.tick_index, s.time_us) for s in encoding.decode_all(payload)]
        return put

    def close(self) -> None:
        pass


def test_a_step_puts_its_samples_at_its_end_and_a_long_one_in_bounded_bursts():
    """Real time steps a tick at a time: each sample is put on the tick it was made. A lockstep
    run of ticks puts them at its end, each topic's in one payload, in the order made; a long one
    at high rates in bursts of at most MAX_QUEUED_SAMPLES, none lost. Events do not wait."""
    vehicle = Vehicle(ParameterTable({"ZN_RATE_STATE": 1000}))
    sink = TickSink(vehicle)
    publisher = StatePublisher(sink, vehicle)
    publisher.attach()
    for _ in range(10):
        vehicle.step(1)
    assert sink.puts and all(tick * 1000 == time_us for _topic, tick, time_us in sink.puts)
    assert len(sink.payload_topics) == len(sink.puts)
    sink.puts.clear()
    sink.payload_topics.clear()
    vehicle.step(50)
    assert {tick for _topic, tick, _t in sink.puts} == {60}
    assert [t for topic, _tick, t in sink.puts if topic == "truth"] == list(range(11_000, 61_000, 1000))
    assert sorted(sink.payload_topics) == sorted(set(sink.payload_topics)) and "truth" in sink.payload_topics
    for topic in set(sink.payload_topics):
        times = [time_us for name, _tick, time_us in sink.puts if name == topic]
        assert times == sorted(times)
    sink.puts.clear()
    vehicle.step(2000)
    bursts = {}
    for _topic, tick, _time_us in sink.puts:
        bursts[tick] = bursts.get(tick, 0) + 1
    assert len(bursts) > 10 and max(bursts.values()) <= MAX_QUEUED_SAMPLES
    assert [t for topic, _tick, t in sink.puts if topic == "truth"] == list(range(61_000, 2_061_000, 1000))
    assert all(time_us <= tick * 1000 for _topic, tick, time_us in sink.puts)
    sink.puts.clear()
    vehicle.arm()
    assert [topic for topic, _tick, _t in sink.puts] == ["events"]


class BytesSink(TickSink):
    """Notes the bytes of every sample put, per topic."""

    def declare(self, key: str, *, event: bool):
        topic = key.rsplit("/", 1)[1]
        return lambda payload: self.puts.extend((topic, sample) for sample in encoding.split(payload))


def test_the_samples_are_the_same_however_the_run_is_stepped():
    """A tick at a time (real time) or in runs (lockstep): the same samples, byte for byte, the
    link topic's count of samples too."""
    made = []
    for steps in ([1] * 3000, [3000], [7, 993, 2000]):
        vehicle = Vehicle(ParameterTable({"ZN_RATE_LINK": 10}))
        sink = BytesSink(vehicle)
        StatePublisher(sink, vehicle).attach()
        vehicle.arm()
        for n in steps:
            vehicle.step(n)
        made.append(sorted(sink.puts))
    assert len(made[0]) > 600 and made[0] == made[1] == made[2]


def test_with_no_subscriber_the_loop_runs_and_every_put_succeeds():
    vehicle = Vehicle()
    with open_session(session_config(listen=[f"tcp/127.0.0.1:{free_port('tcp')}"], vehicle=True)) as session:
        with ZenohPublisher(session, vehicle) as publisher:
            publisher.attach()
            vehicle.arm()
            vehicle.step(1000)
            assert publisher.samples == 6 * 100 + 2 * 10 + 1 + 1   # the periodic topics + the arming event
            assert publisher.errors == 0
        vehicle.step(10)                                         # closed: the tasks are no-ops
        assert publisher.samples == 622


def test_a_stalled_subscriber_costs_samples_not_ticks():
    """DROP: while the subscriber's callback is blocked the loop keeps ticking; the samples
    that did not fit show up as a sequence gap once it resumes."""
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    config = session_config(listen=[endpoint], vehicle=True)
    sub_config = session_config(connect=[endpoint])
    # Small kernel socket buffers on both ends (loopback autotuning may grow them to 32 MB), so
    # that what a stalled subscriber leaves in flight stays well below what the loop makes.
    for conf, key in ((config, "so_sndbuf"), (sub_config, "so_rcvbuf")):
        conf.insert_json5(f"transport/link/tcp/{key}", "65536")
    vehicle, publisher = publishing_vehicle(config, {name: 1000 for name in RATE_GROUPS})
    gate = threading.Event()
    with publisher, open_session(sub_config) as sub_session:
        collector = Collector(sub_session, gate=gate)
        wait_matched(publisher, sub_session)
        publisher.attach()
        vehicle.step(20_000)        # ~36 MB for a subscriber that takes nothing
        assert vehicle.counters["ticks"] == 20_000
        gate.set()
        key = "tiltquad/1/truth"
        made = 20_000
        deadline = time.monotonic() + 3 * WAIT_S
        while collector.newest_seq(key) < made - 1:     # the backlog drains, then what is made arrives
            assert time.monotonic() < deadline, collector.newest_seq(key)
            vehicle.step(100)
            made += 100
            time.sleep(0.1)
        stats = ChannelStats(key)
        for s in collector.samples[key]:
            stats.add(s.seq)
        assert stats.last_seq == made - 1        # the newest samples came through ...
        assert stats.missing > 0                 # ... and what was dropped is visible as a gap
        assert stats.samples + stats.missing == made
        assert publisher.errors == 0


_LOOP_COMPILES = """
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus import encoding
from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
from gcs_bridge.zenoh_bus.session import session_config

vehicle = Vehicle()
with ZenohPublisher.open(session_config(), vehicle) as publisher:
    made = len(encoding._stamp.signatures)
    publisher.attach()
    vehicle.arm()
    vehicle.takeoff(1.0)
    vehicle.step(3000)
    print(made, len(encoding._stamp.signatures), publisher.samples)
"""


@compiled_only
def test_the_gather_is_compiled_or_loaded_before_the_first_tick_not_in_the_loop():
    """A numba kernel first called with new argument types in the loop compiles (or loads from
    the cache) then: milliseconds, overruns in real time. In a fresh process, the publisher's
    construction makes the one signature every publishing tick uses."""
    result = subprocess.run([sys.executable, "-c", _LOOP_COMPILES], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MAVLINK20": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
    made, after, samples = map(int, result.stdout.split())
    assert made == after == 1 and samples > 1500


@compiled_only
def test_publishing_costs_a_few_ms_per_simulated_second(link):
    """At the ZN_RATE_* defaults with a subscriber, over a simulated minute of flight: the time
    the publishing tasks take (the vehicle's own ticks not counted). Asserted on the thread's CPU
    time, which other processes on a loaded machine do not inflate; the wall time is printed."""
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config)
    spent = {"wall": 0.0, "cpu": 0.0}

    def timed(fn):
        def run(time_us: int) -> None:
            wall, cpu = time.perf_counter(), time.thread_time()
            fn(time_us)
            spent["wall"] += time.perf_counter() - wall
            spent["cpu"] += time.thread_time() - cpu
        return run

    with publisher:
        buffered = subscribe(sub_session, "tiltquad/1/truth")        # no Python per sample: no GIL taken
        wait_matched(publisher, sub_session, ("truth",))
        add_task = vehicle.add_task
        vehicle.add_task = lambda rate_hz, fn, phase_ticks=0: add_task(rate_hz, timed(fn), phase_ticks)
        publisher.attach()
        del vehicle.add_task
        vehicle.arm()
        vehicle.takeoff(1.0)
        vehicle.step(60 * vehicle.tick_hz)
        deadline = time.monotonic() + WAIT_S
        received = []
        while not received or encoding.decode_all(received[-1][1])[-1].seq != 5999:      # the newest truth sample
            assert time.monotonic() < deadline
            received += drain(buffered)
            time.sleep(0.01)
    wall_ms, cpu_ms = (spent[k] / 60 * 1e3 for k in ("wall", "cpu"))
    print(f"\nzenoh publishing per simulated second: {wall_ms:.2f} ms wall, {cpu_ms:.2f} ms CPU, "
          f"{publisher.samples / 60:.0f} puts")
    assert publisher.errors == 0 and cpu_ms < 8.0
