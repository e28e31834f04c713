"""ESC and tilt-servo models (firmware_sim.actuators): step responses, limits, ideal mode, spin
direction, faults; driven here through their compiled steps on their own records."""

import math

import numpy as np
import pytest

from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim.actuators import ESC, SERVO, configure, esc_step, fault_lines, servo_step
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle

DT_S = 0.001
ONE_MINUS_INV_E = 1.0 - math.exp(-1.0)   # 63.2 %: a first-order step response at t = tau


class EscBank:
    """The four ESC models on an ESC record, configured from params at every step."""

    def __init__(self, params: ParameterTable) -> None:
        self.params = params
        self.state = np.zeros(1, ESC)[0]
        self.state["thrust_scale"] = 1.0

    def step(self, target, dt_s):
        esc_step(configure(self.params, dt_s), self.state, np.asarray(target, dtype=float))

    def reset(self, speed_radps):
        self.state["speed_radps"], self.state["accel_radps2"] = speed_radps, 0.0

    @property
    def rotor_speed_radps(self):
        return self.state["speed_radps"]

    @property
    def rotor_accel_radps2(self):
        return self.state["accel_radps2"]

    @property
    def faults(self):
        servo = np.zeros(1, SERVO)[0]
        servo["rate_scale"] = 1.0
        return fault_lines(self.state, servo)


class ServoBank:
    """The four servo models on a SERVO record, configured from params at every step."""

    def __init__(self, params: ParameterTable) -> None:
        self.params = params
        self.state = np.zeros(1, SERVO)[0]
        self.state["rate_scale"] = 1.0

    def step(self, target, dt_s):
        servo_step(configure(self.params, dt_s), self.state, np.asarray(target, dtype=float))

    def set_stuck(self, index, angle_rad):
        self.state["stuck"][index] = angle_rad is not None
        self.state["stuck_rad"][index] = 0.0 if angle_rad is None else angle_rad

    @property
    def tilt_rad(self):
        return self.state["tilt_rad"]

    @property
    def tilt_rate_radps(self):
        return self.state["rate_radps"]

    @property
    def tilt_accel_radps2(self):
        return self.state["accel_radps2"]

    @property
    def faults(self):
        esc = np.zeros(1, ESC)[0]
        esc["thrust_scale"] = 1.0
        return fault_lines(esc, self.state)


def run(bank, target, ticks, dt_s=DT_S):
    for _ in range(ticks):
        bank.step(target, dt_s)


# ---- ESC -------------------------------------------------------------------------------

def test_esc_step_response_reaches_63_percent_at_tau_and_then_the_target():
    params = ParameterTable({"ESC_TAU": 0.03})
    esc = EscBank(params)
    target = 400.0 * SPIN_DIRECTION
    run(esc, target, 30)                                            # t = tau
    np.testing.assert_allclose(esc.rotor_speed_radps, ONE_MINUS_INV_E * target, rtol=1e-9)
    run(esc, target, 300)                                           # t = 11 tau
    np.testing.assert_allclose(esc.rotor_speed_radps, target, rtol=1e-4)


def test_esc_response_does_not_depend_on_the_tick():
    fast, slow = EscBank(ParameterTable()), EscBank(ParameterTable())
    target = 500.0 * SPIN_DIRECTION
    run(fast, target, 40, dt_s=0.0005)
    run(slow, target, 5, dt_s=0.004)
    np.testing.assert_allclose(fast.rotor_speed_radps, slow.rotor_speed_radps, rtol=1e-12)


def test_esc_acceleration_is_the_speed_change_over_the_tick():
    esc = EscBank(ParameterTable())
    esc.reset(300.0 * SPIN_DIRECTION)
    before = esc.rotor_speed_radps.copy()
    esc.step(450.0 * SPIN_DIRECTION, DT_S)
    np.testing.assert_allclose(esc.rotor_accel_radps2, (esc.rotor_speed_radps - before) / DT_S, rtol=1e-12)
    # at t = 0 the lag accelerates at (target - w) / tau = 150 / 0.03; the tick mean is a bit less
    assert np.all(np.abs(esc.rotor_accel_radps2) < 150.0 / 0.03)
    assert np.all(np.abs(esc.rotor_accel_radps2) > 0.95 * 150.0 / 0.03)


def test_esc_ideal_mode_follows_the_target_in_one_tick():
    esc = EscBank(ParameterTable({"ESC_TAU": 0.0}))
    target = np.array([200.0, -300.0, 400.0, -500.0])
    esc.step(target, DT_S)
    np.testing.assert_array_equal(esc.rotor_speed_radps, target)
    np.testing.assert_allclose(esc.rotor_accel_radps2, target / DT_S)


def test_esc_spin_direction_is_fixed_and_speed_limited():
    params = ParameterTable({"ESC_TAU": 0.0})
    esc = EscBank(params)
    esc.step(np.array([-300.0, 300.0, 5000.0, -5000.0]), DT_S)     # rotors 1, 2 wrong sign
    w_max = params["ESC_W_MAX_HW"]
    np.testing.assert_array_equal(esc.rotor_speed_radps, [0.0, 0.0, w_max, -w_max])
    rng = np.random.default_rng(1)
    lagged = EscBank(ParameterTable())
    for _ in range(200):
        lagged.step(rng.uniform(-2 * w_max, 2 * w_max, 4), DT_S)
        magnitude = lagged.rotor_speed_radps * SPIN_DIRECTION
        assert np.all(magnitude >= 0.0) and np.all(magnitude <= w_max)


def test_esc_takes_a_new_time_constant():
    params = ParameterTable()
    esc = EscBank(params)
    params.set("ESC_TAU", 0.01)
    target = 400.0 * SPIN_DIRECTION
    run(esc, target, 10)
    np.testing.assert_allclose(esc.rotor_speed_radps, ONE_MINUS_INV_E * target, rtol=1e-9)


def test_stopped_motor_spins_down_with_its_lag_and_the_others_keep_going():
    params = ParameterTable({"ESC_TAU": 0.03})
    esc = EscBank(params)
    hover = 350.0 * SPIN_DIRECTION
    esc.reset(hover)
    esc.state["stopped"][1] = 1
    assert esc.faults == ("rotor 2: stopped",)
    run(esc, hover, 30)
    assert esc.rotor_speed_radps[1] == pytest.approx(hover[1] * math.exp(-1.0), rel=1e-9)
    np.testing.assert_allclose(esc.rotor_speed_radps[[0, 2, 3]], hover[[0, 2, 3]])
    assert esc.rotor_accel_radps2[1] > 0.0                          # rotor 2 spins negative: decelerating
    run(esc, hover, 500)
    assert abs(esc.rotor_speed_radps[1]) < 1e-3
    esc.state["stopped"][1] = 0
    assert esc.faults == ()
    run(esc, hover, 500)
    np.testing.assert_allclose(esc.rotor_speed_radps, hover, rtol=1e-6)


def test_faults_are_injected_checked_reported_and_cleared_on_the_vehicle():
    v = Vehicle(ParameterTable({"ESC_TAU": 0.0}))
    assert v.inject_fault("thrust_scale", 2, 0.6).accepted
    np.testing.assert_array_equal(v.state["esc"]["thrust_scale"], [1.0, 1.0, 0.6, 1.0])
    assert v.inject_fault("motor_stop", 0).accepted and v.inject_fault("thrust_scale", 0, 0.5).accepted
    assert v.faults == ("rotor 1: stopped, thrust x0.50", "rotor 3: thrust x0.60")
    assert v.inject_fault("servo_stuck", 1, 0.25).accepted
    assert v.faults[-1] == "tilt servo 2: stuck at 0.250 rad"
    for bad in (("thrust_scale", 0, -0.1), ("motor_stop", 4, None), ("servo_stuck", 0, math.inf)):
        assert not v.inject_fault(*bad).accepted, bad
    assert v.inject_fault("wings_off", 0).reason.startswith("unknown fault kind 'wings_off' (one of motor_stop")
    assert v.inject_fault("clear", 0).accepted and v.faults == ()
    np.testing.assert_array_equal(v.state["esc"]["thrust_scale"], 1.0)


def test_a_thrust_scale_fault_leaves_the_speed_alone():
    esc = EscBank(ParameterTable({"ESC_TAU": 0.0}))
    esc.state["thrust_scale"][2] = 0.6
    esc.step(300.0 * SPIN_DIRECTION, DT_S)
    np.testing.assert_array_equal(esc.rotor_speed_radps, 300.0 * SPIN_DIRECTION)


# ---- tilt servos --------------------------------------------------------------------------

def test_servo_step_response_reaches_63_percent_at_tau_and_then_the_target():
    servos = ServoBank(ParameterTable({"SRV_TAU": 0.05, "SRV_RATE_MAX": 8.0}))
    target = np.array([0.2, -0.2, 0.1, 0.3])       # initial rate 0.3 / 0.05 = 6 rad/s: under the limit
    run(servos, target, 50)
    np.testing.assert_allclose(servos.tilt_rad, ONE_MINUS_INV_E * target, rtol=1e-9)
    run(servos, target, 600)
    np.testing.assert_allclose(servos.tilt_rad, target, rtol=1e-4)
    np.testing.assert_allclose(servos.tilt_rate_radps, 0.0, atol=1e-3)


def test_servo_rate_limit_is_respected():
    servos = ServoBank(ParameterTable({"SRV_TAU": 0.05, "SRV_RATE_MAX": 3.0}))
    target = np.array([2.0, -2.0, 0.5, 0.0])
    for _ in range(400):
        before = servos.tilt_rad.copy()
        servos.step(target, DT_S)
        assert np.all(np.abs(servos.tilt_rate_radps) <= 3.0 + 1e-12)
        np.testing.assert_allclose(servos.tilt_rate_radps, (servos.tilt_rad - before) / DT_S, atol=1e-9)
    # the big steps moved at the limit for a while: 2 rad at 3 rad/s is at least 0.67 s
    assert abs(servos.tilt_rad[0]) < 2.0 - 0.5
    run(servos, target, 1500)
    np.testing.assert_allclose(servos.tilt_rad, target, atol=1e-6)


def test_servo_angle_limits_clamp_the_target_when_enabled():
    limits = {"SRV_ANG_MIN": -0.5, "SRV_ANG_MAX": 1.0, "SRV_TAU": 0.03, "SRV_RATE_MAX": 20.0}
    target = np.array([2.0, -3.0, 0.7, -0.4])
    servos = ServoBank(ParameterTable(limits | {"SRV_ANG_LIM_EN": 1}))
    for _ in range(600):
        servos.step(target, DT_S)
        assert np.all(servos.tilt_rad <= 1.0) and np.all(servos.tilt_rad >= -0.5)
    np.testing.assert_allclose(servos.tilt_rad, [1.0, -0.5, 0.7, -0.4], atol=1e-6)
    free = ServoBank(ParameterTable(limits | {"SRV_ANG_LIM_EN": 0}))
    run(free, target, 600)
    np.testing.assert_allclose(free.tilt_rad, target, atol=1e-6)


def test_servo_ideal_mode_sets_the_angle_and_differences_rate_and_acceleration():
    servos = ServoBank(ParameterTable({"SRV_TAU": 0.0, "SRV_RATE_MAX": 100.0}))
    angles = [np.array([0.001, 0.0, -0.002, 0.05]), np.array([0.003, 0.0, -0.002, 0.05])]
    servos.step(angles[0], DT_S)
    np.testing.assert_array_equal(servos.tilt_rad, angles[0])
    np.testing.assert_allclose(servos.tilt_rate_radps, angles[0] / DT_S)
    rate_before = servos.tilt_rate_radps.copy()
    servos.step(angles[1], DT_S)
    np.testing.assert_array_equal(servos.tilt_rad, angles[1])
    np.testing.assert_allclose(servos.tilt_rate_radps, (angles[1] - angles[0]) / DT_S, atol=1e-9)
    np.testing.assert_allclose(servos.tilt_accel_radps2, (servos.tilt_rate_radps - rate_before) / DT_S, atol=1e-6)


def test_an_ideal_servo_still_turns_no_faster_than_its_rate_limit():
    """SRV_TAU = 0 removes the lag, not the servo's top speed (the allocation plans with it)."""
    servos = ServoBank(ParameterTable({"SRV_TAU": 0.0, "SRV_RATE_MAX": 8.0}))
    target = np.array([0.5, -0.5, 0.004, 0.0])
    servos.step(target, DT_S)
    np.testing.assert_allclose(servos.tilt_rad, [0.008, -0.008, 0.004, 0.0], rtol=1e-12)
    run(servos, target, 100)
    np.testing.assert_allclose(servos.tilt_rad, target, rtol=1e-12)


def test_servo_acceleration_is_the_rate_change_over_the_tick():
    servos = ServoBank(ParameterTable())
    servos.state["rate_radps"] = [1.0, 0.0, 0.0, 0.0]
    target = np.array([0.2, 0.1, 0.0, -0.3])
    for _ in range(100):
        rate_before = servos.tilt_rate_radps.copy()
        servos.step(target, DT_S)
        np.testing.assert_allclose(servos.tilt_accel_radps2, (servos.tilt_rate_radps - rate_before) / DT_S,
                                   rtol=1e-12, atol=1e-9)
    # a lag slows down as it arrives
    assert servos.tilt_accel_radps2[3] > 0.0 and servos.tilt_rate_radps[3] < 0.0


def test_stuck_servo_stays_and_the_others_move():
    servos = ServoBank(ParameterTable())
    run(servos, np.full(4, 0.3), 100)
    jammed_at = servos.tilt_rad[2]
    servos.set_stuck(2, jammed_at)
    assert servos.faults == (f"tilt servo 3: stuck at {jammed_at:.3f} rad",)
    target = np.array([-0.4, 0.8, 1.5, 0.0])
    for _ in range(300):
        servos.step(target, DT_S)
        assert servos.tilt_rad[2] == jammed_at
        assert servos.tilt_rate_radps[2] == 0.0
    np.testing.assert_allclose(servos.tilt_rad[[0, 1, 3]], target[[0, 1, 3]], atol=1e-2)
    servos.set_stuck(2, None)
    assert servos.faults == ()
    run(servos, target, 1000)
    assert servos.tilt_rad[2] == pytest.approx(1.5, abs=1e-6)


def test_servo_stuck_elsewhere_goes_there_with_its_lag_and_holds():
    servos = ServoBank(ParameterTable({"SRV_TAU": 0.05}))
    servos.set_stuck(0, 0.2)
    run(servos, np.full(4, -1.0), 50)
    assert servos.tilt_rad[0] == pytest.approx(ONE_MINUS_INV_E * 0.2, rel=1e-9)
    run(servos, np.full(4, -1.0), 1000)
    assert servos.tilt_rad[0] == pytest.approx(0.2, abs=1e-6)


def test_a_vehicle_takes_a_changed_actuator_parameter_at_once():
    v = Vehicle()
    v.set_parameter("ESC_TAU", 0.0)
    assert v._board.config[0]["actuators"]["esc_gain"] == 1.0
    v.set_parameter("SRV_ANG_LIM_EN", 1)
    assert v._board.config[0]["actuators"]["servo_limited"] == 1
