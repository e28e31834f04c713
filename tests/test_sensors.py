"""The simulated sensors alone: the seeded generator, readings that are the truth when every error
is zero, the GPS latency buffer, each fault kind, and two lockstep flights bit for bit."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.rotations import quat_to_rot
from firmware_sim import sensors
from firmware_sim.params import ParameterTable
from firmware_sim.sensors import ACCEL, BARO, EARTH_FIELD_W_GAUSS, GPS, GYRO, MAG, SENSOR_NAMES, seed_state
from firmware_sim.state import BOARD_STATE
from firmware_sim.vehicle import Vehicle

DT_S = 1e-3
#: Every error of every sensor zero.
PERFECT = {"SIM_GYRO_NOISE": 0.0, "SIM_GYRO_RW": 0.0, "SIM_GYRO_BIAS0": 0.0, "SIM_ACC_NOISE": 0.0,
           "SIM_ACC_RW": 0.0, "SIM_ACC_BIAS0": 0.0, "SIM_MAG_NOISE": 0.0, "SIM_BARO_NOISE": 0.0,
           "SIM_GPS_P_NOISE": 0.0, "SIM_GPS_Z_NOISE": 0.0, "SIM_GPS_V_NOISE": 0.0, "SIM_GPS_VZ_NOISE": 0.0}
unit = st.floats(-1.0, 1.0)


class Rig:
    """A board state's sensors sampling its truth tick by tick."""

    def __init__(self, params=None, seed=0):
        self.cfg = sensors.configure(ParameterTable({**PERFECT, **(params or {})}), DT_S)
        self.state = np.zeros(1, BOARD_STATE)[0]
        self.sen, self.truth = self.state["sensors"], self.state["truth"]
        self.sen["rng"]["state"] = seed_state(seed, 1)
        self.truth["q_WB"] = (1.0, 0.0, 0.0, 0.0)
        sensors.start(self.cfg, self.sen, 0)

    @property
    def tick(self):
        return int(self.state["tick"])

    @property
    def time_us(self):
        return int(self.state["time_us"])

    def step(self):
        self.state["tick"] += 1
        self.state["time_us"] += 1000
        sensors.sample(self.cfg, self.sen, self.truth, self.tick, self.time_us)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), system_id=st.integers(1, 255))
def test_the_generator_repeats_itself_for_a_seed_and_not_for_another(seed, system_id):
    draws = []
    for s, sid in ((seed, system_id), (seed, system_id), (seed + 1, system_id), (seed, system_id + 1)):
        rng = np.zeros(1, sensors.RNG)[0]
        rng["state"] = seed_state(s, sid)
        draws.append([sensors.normal(rng) for _ in range(8)] + [sensors.uniform(rng) for _ in range(8)])
    assert draws[0] == draws[1]
    assert draws[0] != draws[2] and draws[0] != draws[3]
    assert all(0.0 < u < 1.0 for u in draws[0][8:])


def test_normal_draws_have_zero_mean_and_unit_variance():
    rng = np.zeros(1, sensors.RNG)[0]
    rng["state"] = seed_state(7, 1)
    x = np.array([sensors.normal(rng) for _ in range(40000)])
    assert abs(x.mean()) < 0.02 and abs(x.std() - 1.0) < 0.02          # 4 standard errors
    assert abs(np.mean(x[:-1] * x[1:])) < 0.02                          # the pair's two halves uncorrelated


@settings(max_examples=30, deadline=None)
@given(q=st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1),
       omega=st.tuples(unit, unit, unit), force=st.tuples(unit, unit, unit), z=st.floats(-5.0, 500.0))
def test_sensors_without_errors_read_the_truth(q, omega, force, z):
    rig = Rig()
    rig.truth["q_WB"] = np.array(q) / np.linalg.norm(q)
    rig.truth["omega_B_radps"], rig.truth["specific_force_B_mps2"] = np.array(omega) * 5.0, np.array(force) * 20.0
    rig.truth["p_W_m"], rig.truth["v_W_mps"] = (3.0, -2.0, z), (1.0, 2.0, -0.5)
    for _ in range(1000):
        rig.step()
    imu = rig.sen["imu"]
    assert np.array_equal(imu["gyro_B_radps"], rig.truth["omega_B_radps"])
    assert np.array_equal(imu["accel_B_mps2"], rig.truth["specific_force_B_mps2"])
    np.testing.assert_allclose(rig.sen["mag_B_gauss"], quat_to_rot(rig.truth["q_WB"]).T @ EARTH_FIELD_W_GAUSS,
                               rtol=0, atol=1e-15)
    assert rig.sen["baro"]["pressure_alt_m"] == pytest.approx(ParameterTable()["SIM_HOME_ALT"] + z, abs=1e-6)
    assert np.array_equal(rig.sen["gps"]["p_W_m"], rig.truth["p_W_m"])
    assert np.array_equal(rig.sen["gps"]["v_W_mps"], rig.truth["v_W_mps"])
    assert rig.sen["gps"]["fix_type"] == 3 and rig.sen["gps"]["satellites_used"] == 10
    assert all(rig.sen["healthy"]) and not imu["gyro_clips"].any() and not imu["accel_clips"].any()


def test_clipped_axis_samples_are_counted_per_axis():
    rig = Rig({"SIM_ACC_RANGE": 20.0, "SIM_GYRO_RANGE": 2.0})
    rig.truth["specific_force_B_mps2"], rig.truth["omega_B_radps"] = (0.0, -25.0, 9.81), (3.0, 0.0, -1.0)
    for _ in range(500):
        rig.step()
    imu = rig.sen["imu"]
    assert imu["accel_clips"].tolist() == [0, 500, 0] and imu["gyro_clips"].tolist() == [500, 0, 0]
    assert imu["accel_B_mps2"].tolist() == [0.0, -20.0, 9.81] and imu["gyro_B_radps"].tolist() == [2.0, 0.0, -1.0]


def test_the_vibration_metric_of_white_noise_is_its_mean_change():
    """PX4's metric, the change between samples filtered 0.99 / 0.01: for white noise of sigma per
    axis and sample its mean is E|x_k - x_k-1| = 4 sigma / sqrt(pi) (the change is normal with
    variance 2 sigma^2 on each of three axes: a chi distribution of three degrees, times sqrt 2 sigma)."""
    params = ParameterTable()
    rig = Rig({"SIM_ACC_NOISE": params["SIM_ACC_NOISE"], "SIM_GYRO_NOISE": params["SIM_GYRO_NOISE"]}, seed=3)
    imu, metrics = rig.sen["imu"], []
    for k in range(20000):
        rig.step()
        if k >= 2000:                           # the filter's start (from a zero reading) forgotten
            metrics.append((imu["accel_vibration_mps2"], imu["gyro_vibration_radps"]))
    accel, gyro = np.mean(metrics, axis=0)
    for metric, density in ((accel, params["SIM_ACC_NOISE"]), (gyro, params["SIM_GYRO_NOISE"])):
        assert metric == pytest.approx(4.0 * density / math.sqrt(DT_S) / math.sqrt(math.pi), rel=0.03)


@settings(max_examples=30, deadline=None)
@given(delay_ms=st.integers(0, 500), rate_hz=st.sampled_from([1.0, 4.0, 5.0, 8.0, 10.0, 20.0]))
def test_the_gps_delivers_each_sample_its_delay_after_the_tick_it_was_taken(delay_ms, rate_hz):
    rig = Rig({"SIM_GPS_DELAY": delay_ms, "SIM_GPS_RATE": rate_hz})
    period_ticks = round(1000 / rate_hz)
    delivered = []
    for _ in range(3000):
        rig.truth["p_W_m"][0] = rig.tick + 1                      # the tick of the sample, as a position
        rig.step()
        if rig.sen["updated"][GPS]:
            delivered.append((rig.tick, rig.sen["gps"]["taken_us"], rig.sen["gps"]["p_W_m"][0]))
    assert len(delivered) >= (3000 - delay_ms) // period_ticks - 1
    for tick, taken_us, x in delivered:
        assert tick * 1000 - taken_us == delay_ms * 1000          # delivered exactly its delay later ...
        assert x == taken_us // 1000                              # ... with the truth of the tick it was taken
    assert np.all(np.diff([t for t, _, _ in delivered]) == period_ticks)


def faulted(sensor, kind, value=None, **params):
    """A rig that flies a changing truth for 1 s, then with the fault for 1 s; its readings."""
    rig = Rig(params)
    code = SENSOR_NAMES.index(sensor)
    readings = []
    for k in range(2000):
        rig.truth["omega_B_radps"] = (math.sin(k * 1e-3), 0.2, -0.1)
        rig.truth["specific_force_B_mps2"] = (0.3, math.cos(k * 1e-3), 9.8)
        rig.truth["q_WB"] = (math.cos(k * 1e-4), 0.0, 0.0, math.sin(k * 1e-4))
        rig.truth["p_W_m"], rig.truth["v_W_mps"] = (0.5 * k * 1e-3, 0.0, 1.0 + k * 1e-3), (0.5, 0.0, 1.0)
        if k == 1000:
            sensors.set_sensor_fault(rig.state, sensor, 1, kind, value)
        rig.step()
        sen = rig.sen
        reading = {GYRO: sen["imu"]["gyro_B_radps"], ACCEL: sen["imu"]["accel_B_mps2"], MAG: sen["mag_B_gauss"],
                   BARO: sen["baro"]["pressure_Pa"], GPS: sen["gps"]["p_W_m"]}[code]
        readings.append((rig.time_us, bool(rig.sen["updated"][code]), np.array(reading, dtype=float).copy(),
                         bool(rig.sen["healthy"][code])))
    return readings


def clean(sensor, time_us):
    """What the sensor reads without a fault at time_us (faulted's truth, no errors)."""
    k = time_us // 1000 - 1
    return {"gyro": np.array([math.sin(k * 1e-3), 0.2, -0.1]), "accel": np.array([0.3, math.cos(k * 1e-3), 9.8]),
            "gps": np.array([0.5 * k * 1e-3, 0.0, 1.0 + k * 1e-3])}.get(sensor)


@pytest.mark.parametrize("sensor", SENSOR_NAMES)
def test_off_stops_the_samples_and_the_sensor_turns_unhealthy(sensor):
    readings = faulted(sensor, "off")
    after = [r for r in readings if r[0] > 1_001_000]
    assert any(r[1] for r in readings[:1000]) and not any(r[1] for r in after)
    assert readings[999][3] and not after[-1][3]
    assert all(np.array_equal(r[2], after[0][2]) for r in after)


@pytest.mark.parametrize("sensor", SENSOR_NAMES)
def test_stuck_keeps_sampling_the_last_reading(sensor):
    readings = faulted(sensor, "stuck")
    after = [r for r in readings if r[0] > 1_001_000]
    assert any(r[1] for r in after) and after[-1][3]
    assert all(np.array_equal(r[2], readings[999][2]) for r in after)
    assert not np.array_equal(readings[500][2], readings[999][2])        # the truth did move


@pytest.mark.parametrize("sensor", SENSOR_NAMES)
def test_garbage_reads_anything_within_its_amplitude(sensor):
    amplitude = 5000.0 if sensor == "baro" else 3.0
    readings = faulted(sensor, "garbage", amplitude)
    sampled = np.array([r[2] for r in readings if r[0] > 1_001_000 and r[1]])
    low = 0.0 if sensor == "baro" else -amplitude
    assert len(sampled) > 3 and np.all((sampled >= low) & (sampled <= amplitude))
    assert np.std(sampled) > 0.2 * amplitude                             # spread over it, not a value


@pytest.mark.parametrize("sensor", ["gyro", "accel", "gps"])
def test_drift_adds_its_rate_times_the_time_since(sensor):
    readings = faulted(sensor, "drift", 0.2)
    for time_us, updated, value, _ in readings[1100:]:
        if updated:
            drift = 0.2 * (time_us - 1_000_000) * 1e-6
            expected = clean(sensor, time_us - (120_000 if sensor == "gps" else 0)) + drift
            np.testing.assert_allclose(value, expected, rtol=0, atol=1e-12)


def test_a_fault_for_a_sensor_or_kind_that_does_not_exist_is_refused():
    state = Vehicle().state.base.copy()[0]
    for args in (("lidar", 0, "off"), ("gps", 2, "off"), ("gps", 0, "wrong"), ("baro", 1, "drift", math.inf)):
        with pytest.raises(ValueError):
            sensors.set_sensor_fault(state, *args)
    sensors.set_sensor_fault(state, "mag", 0, "stuck")
    sensors.set_sensor_fault(state, "gps", 1, "drift", 0.3)
    assert sensors.sensor_faults(state) == {"mag": ("stuck", pytest.approx(math.nan, nan_ok=True)),
                                            "gps": ("drift", 0.3)}
    sensors.set_sensor_fault(state, "mag", 1, "ok")
    assert set(sensors.sensor_faults(state)) == {"gps"}


def flight(seed):
    """A take-off on the sensors, 4 s; the state record's bytes."""
    v = Vehicle(ParameterTable({"SIM_SEED": seed}))
    v.arm()
    v.takeoff(1.0)
    v.step(4000)
    return v.state.tobytes()


def test_two_lockstep_flights_are_bit_identical_for_a_seed_and_differ_for_another():
    first = flight(3)
    assert flight(3) == first
    assert flight(4) != first
