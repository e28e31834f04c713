"""The zenoh edge with a real Vehicle and real zenoh sessions on loopback: rates, contents,
the non-blocking congestion policy, and a subscriber that is absent or stalled."""

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from firmware_sim import telemetry_schema as ts
from firmware_sim.api import AttitudeSetpoint, PositionSetpoint, SetpointFrame
from firmware_sim.pacing import loop_cpu
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_publisher import RATE_GROUPS, ZenohPublisher
from tools.ports import free_port
from tools.record import ChannelStats
from tools.zenoh_config import session_config, wait_connected

WAIT_S = 10.0
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="threads' CPU affinity is read from /proc")


class Collector:
    """Every sample a real subscriber received, decoded, per topic."""

    def __init__(self, session: zenoh.Session, key: str = "tiltquad/**", gate: threading.Event | None = None):
        self.samples: dict[str, list[ts.Sample]] = {}
        self._gate = gate
        self._lock = threading.Lock()
        self.subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._gate is not None:
            self._gate.wait()
        decoded = ts.decode(sample.payload.to_bytes())
        with self._lock:
            self.samples.setdefault(str(sample.key_expr), []).append(decoded)

    def count(self, key: str) -> int:
        with self._lock:
            return len(self.samples.get(key, []))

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
    with zenoh.open(session_config(connect=[endpoint])) as subscriber_session:
        yield session_config(listen=[endpoint], vehicle=True), subscriber_session


def publishing_vehicle(config, params=None, **kwargs):
    vehicle = Vehicle(ParameterTable(params or {}), **kwargs)
    return vehicle, ZenohPublisher.open(config, vehicle)


def wait_matched(publisher: ZenohPublisher, subscriber_session, topics=tuple(t.name for t in ts.TOPICS)) -> None:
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
                         "actuators": 100, "status": 20, "link": 1}
        vehicle.step(vehicle.tick_hz)               # one simulated second
        for topic, rate in rates.items():
            key = f"tiltquad/3/{topic}"
            assert collector.wait_for(key, rate), (topic, collector.count(key))
            got = collector.samples[key]
            assert [s.seq for s in got] == list(range(rate))
            assert [s.time_us for s in got] == [(i + 1) * 1_000_000 // rate for i in range(rate)]
            assert all(s.topic.name == topic for s in got)


@pytest.mark.parametrize("fast", [True, False], ids=["gathered from the compiled tick", "specification"])
def test_samples_carry_the_vehicles_state_internals_and_outputs(link, fast):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config, fast=fast)
    with publisher:
        collector = Collector(sub_session)
        wait_matched(publisher, sub_session)
        publisher.attach()
        vehicle.step(10)                             # before the law ever ran: its outputs are zeros
        assert collector.wait_for("tiltquad/1/controller", 1)
        idle, law = collector.samples["tiltquad/1/controller"][-1].values, vehicle.internals
        for field in ts.TOPICS_BY_NAME["controller"].fields:
            np.testing.assert_array_equal(idle[field.name], np.atleast_1d(law[field.name]))
        assert vehicle.arm().accepted and vehicle.takeoff(1.5).accepted
        vehicle.step(2990)                           # a publishing tick of every 100 Hz topic
        snap, law, counters = vehicle.snapshot(), vehicle.internals, dict(vehicle.counters)
        for topic in ("truth", "estimate", "setpoint", "reference", "controller", "actuators", "status"):
            assert collector.wait_for(f"tiltquad/1/{topic}", 300 if topic != "status" else 30)

        def last(topic):
            sample = collector.samples[f"tiltquad/1/{topic}"][-1]
            assert sample.time_us == snap.time_us
            return sample.values

        truth = last("truth")
        for field in ts.TOPICS_BY_NAME["truth"].fields:
            np.testing.assert_array_equal(truth[field.name], getattr(snap, field.name))
        assert truth["p_W_m"][2] > 0.3                  # it is climbing: the numbers are not all zero
        for field in ts.TOPICS_BY_NAME["estimate"].fields:
            np.testing.assert_array_equal(last("estimate")[field.name], getattr(snap, field.name))
        controller = last("controller")
        for name in ("w", "w_dot", "tilt_rate_cmd_radps", "tilt_cmd_rad", "e_p_W_m", "e_R_rad"):
            np.testing.assert_array_equal(controller[name], law[name])
        assert controller["H"][0] == law["H"] and controller["sigma_min_A"][0] == law["sigma_min_A"] > 0
        reference = last("reference")
        np.testing.assert_array_equal(reference["p_d_W_m"], snap.p_d_W_m)
        np.testing.assert_array_equal(reference["j_d_W_mps3"], law["reference"].j_W_mps3)
        np.testing.assert_array_equal(reference["q_d_WB"], snap.q_d_WB)
        setpoint = last("setpoint")
        np.testing.assert_allclose(setpoint["target_p_W_m"][2], 1.5)
        assert np.all(np.isnan(setpoint["pos_p_m"])) and np.isnan(setpoint["att_age_s"][0])   # none sent
        actuators = last("actuators")
        np.testing.assert_array_equal(actuators["outputs_us"], snap.outputs_us)
        for topic_name, snapshot_name in (("out_rotor_speed_radps", "output_rotor_speed_radps"),
                                          ("out_tilt_rad", "output_tilt_rad"),
                                          ("rotor_speed_radps", "rotor_speed_radps"), ("tilt_rad", "tilt_rad")):
            np.testing.assert_array_equal(actuators[topic_name], getattr(snap, snapshot_name))
        speed_of_outputs = actuators["out_rotor_speed_radps"]
        assert np.all(np.abs(np.abs(speed_of_outputs) - np.abs(snap.rotor_speed_radps)) < 30.0)
        status = collector.samples["tiltquad/1/status"][-1]
        assert status.scalar("armed") == 1.0 and ts.FLIGHT_MODES[int(status.scalar("mode"))] == "TAKEOFF"
        assert ts.PHASES[int(status.scalar("phase"))] == "flying"
        assert status.scalar("ticks") == counters["ticks"] == 3000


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
        assert vehicle.set_position_setpoint(PositionSetpoint(yaw_rate_radps=0.2)).accepted
        vehicle.step(10)
        assert collector.wait_for("tiltquad/1/setpoint", 4)
        none, position, both, replaced = (s.values for s in collector.samples["tiltquad/1/setpoint"][:4])
        nan = np.nan
        for sample in (none, position, both, replaced):
            np.testing.assert_array_equal(sample["target_p_W_m"], vehicle.setpoints.target_position_W_m)
            np.testing.assert_array_equal(sample["target_q_WB"], [1.0, 0.0, 0.0, 0.0])     # not flying: unmoved
        assert np.all(np.isnan(none["pos_p_m"])) and np.isnan(none["pos_age_s"][0])
        for sample in (position, both):
            np.testing.assert_array_equal(sample["pos_p_m"], [1.0, nan, 3.0])
            np.testing.assert_array_equal(sample["pos_v_mps"], [nan, 0.2, nan])
            assert np.all(np.isnan(sample["pos_a_mps2"]))
            assert (sample["pos_yaw_rad"][0], sample["pos_body_frame"][0]) == (0.5, 1.0)
            assert np.isnan(sample["pos_yaw_rate_radps"][0])
        assert position["pos_age_s"][0] == pytest.approx(0.01) and both["pos_age_s"][0] == pytest.approx(0.02)
        assert np.all(np.isnan(position["att_q_WB"])) and np.isnan(position["att_age_s"][0])
        for sample in (both, replaced):
            np.testing.assert_array_equal(sample["att_q_WB"], [0.0, 1.0, 0.0, 0.0])
            np.testing.assert_array_equal(sample["att_omega_B_radps"], [nan, 0.1, nan])
            np.testing.assert_array_equal(sample["att_thrust_B"], [0.0, 0.0, 0.5])
        assert replaced["att_age_s"][0] == pytest.approx(0.02)
        assert np.all(np.isnan(replaced["pos_p_m"])) and replaced["pos_yaw_rate_radps"][0] == 0.2
        assert (replaced["pos_body_frame"][0], replaced["pos_age_s"][0]) == (0.0, pytest.approx(0.01))


def test_events_are_published_as_they_happen_with_their_own_sequence(link):
    config, sub_session = link
    vehicle, publisher = publishing_vehicle(config)
    with publisher:
        collector = Collector(sub_session, "tiltquad/1/events")
        wait_matched(publisher, sub_session, ["events"])
        publisher.attach()
        vehicle.step(10)
        vehicle.takeoff()                            # refused: not armed
        vehicle.arm()
        vehicle.step(10)
        vehicle.disarm()
        assert collector.wait_for("tiltquad/1/events", 3)
        events = collector.samples["tiltquad/1/events"]
        assert [e.seq for e in events] == [0, 1, 2]
        assert [e.kind.value for e in events] == ["refused", "armed", "disarmed"]
        assert "arm first" in events[0].text and events[0].time_us == 10_000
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
        for t in ts.TOPICS:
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
    with zenoh.open(session_config()) as session:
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


def test_with_no_subscriber_the_loop_runs_and_every_put_succeeds():
    vehicle = Vehicle()
    with zenoh.open(session_config(listen=[f"tcp/127.0.0.1:{free_port('tcp')}"], vehicle=True)) as session:
        with ZenohPublisher(session, vehicle) as publisher:
            publisher.attach()
            vehicle.arm()
            vehicle.step(1000)
            assert publisher.samples == 6 * 100 + 10 + 1 + 1     # periodic topics + the arming event
            assert publisher.errors == 0
        vehicle.step(10)                                         # closed: the tasks are no-ops
        assert publisher.samples == 612


def test_a_stalled_subscriber_costs_samples_not_ticks():
    """DROP: while the subscriber's callback is blocked the loop keeps ticking; the samples
    that did not fit show up as a sequence gap once it resumes."""
    endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
    config = session_config(listen=[endpoint], vehicle=True)
    sub_config = session_config(connect=[endpoint])
    # Small kernel socket buffers on both ends (loopback autotuning may grow them to 32 MB), so
    # that what a stalled subscriber leaves in flight is bounded by about 1.2 MB.
    for conf, key in ((config, "so_sndbuf"), (sub_config, "so_rcvbuf")):
        conf.insert_json5(f"transport/link/tcp/{key}", "65536")
    vehicle, publisher = publishing_vehicle(config, {name: 1000 for name in RATE_GROUPS})
    gate = threading.Event()
    with publisher, zenoh.open(sub_config) as sub_session:
        collector = Collector(sub_session, gate=gate)
        wait_matched(publisher, sub_session)
        publisher.attach()
        vehicle.step(5000)          # ~9 MB for a subscriber that takes nothing
        assert vehicle.counters["ticks"] == 5000
        gate.set()
        key = "tiltquad/1/truth"
        previous = -1
        while collector.count(key) != previous:      # let the backlog drain
            previous = collector.count(key)
            time.sleep(0.3)
        vehicle.step(100)
        assert collector.wait_for(key, previous + 100)
        stats = ChannelStats(key)
        for s in collector.samples[key]:
            stats.add(s.seq)
        assert stats.last_seq == 5099            # the newest samples came through ...
        assert stats.missing > 0                 # ... and what was dropped is visible as a gap
        assert stats.samples + stats.missing == 5100
        assert publisher.errors == 0


_LOOP_COMPILES = """
from numba.core.registry import CPUDispatcher
from controller import law_fast, trajectory_fast
from firmware_sim import plant_fast, tick_fast
from firmware_sim.vehicle import Vehicle
from gcs_bridge import telemetry_fast
from gcs_bridge.core import BridgeCore, LinkConfig
from gcs_bridge.telemetry import GCS_LINK_RATES_HZ, ONBOARD_LINK_RATES_HZ
from gcs_bridge.zenoh_publisher import ZenohPublisher
from tools import zenoh_config
from tools.bench import fly_square_offboard

vehicle = Vehicle()
core = BridgeCore(vehicle, [LinkConfig("gcs", GCS_LINK_RATES_HZ, ("127.0.0.1", 9)),
                            LinkConfig("api", ONBOARD_LINK_RATES_HZ, ("127.0.0.1", 9))])
with ZenohPublisher.open(zenoh_config.session_config(), vehicle) as publisher:
    publisher.attach()
    vehicle.add_task(vehicle.tick_hz, core.tick)
    kernels = {f"{m.__name__}.{name}": obj for m in (law_fast, trajectory_fast, plant_fast, tick_fast, telemetry_fast)
               for name, obj in vars(m).items() if isinstance(obj, CPUDispatcher)}
    before = {name: len(k.overloads) for name, k in kernels.items()}
    fly_square_offboard(vehicle)
    vehicle.step(3000)
    print(len(kernels), sorted(name for name, k in kernels.items() if len(k.overloads) != before[name]))
"""


def test_the_loop_compiles_nothing_its_parts_compiled_or_loaded_it_before_the_first_tick():
    """A numba kernel first called with new argument types in the loop compiles (or loads from
    the cache) then: 2.5 ms, two overruns in real time. In a fresh process, a vehicle with both
    links' compiled telemetry and zenoh publishing flies spin-up, the law and the square."""
    result = subprocess.run([sys.executable, "-c", _LOOP_COMPILES], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MAVLINK20": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
    n_kernels, compiled_in_loop = result.stdout.split(maxsplit=1)
    assert int(n_kernels) > 20 and compiled_in_loop.strip() == "[]"
