"""The 8-output mixer (firmware_sim.mixer): maps, 1 us quantization, calibration, reverse,
saturation, round trips; driven through its compiled functions on its own records."""

import math

import numpy as np
import pytest

from controller.vehicle_model import SPIN_DIRECTION
from firmware_sim import mixer as mixing
from firmware_sim.params import ParameterTable
from test_actuators import EscBank, ServoBank

W_MAX = 700.0                      # ESC_W_MAX_HW default [rad/s]
RAD_PER_US = math.pi / 500.0       # SRV_RAD_PER_US default
ESC_OUTPUTS, SERVO_OUTPUTS = slice(0, 4), slice(4, 8)


class Mixer:
    """firmware_sim.mixer on the calibration of params."""

    def __init__(self, params: ParameterTable) -> None:
        self.cal = mixing.calibrate(params)

    def to_outputs(self, rotor_speed_cmd_radps, tilt_cmd_rad, out=None):
        out = np.zeros(1, mixing.MIXER_OUTPUT)[0] if out is None else out
        mixing.mix(self.cal, np.asarray(rotor_speed_cmd_radps, dtype=float), np.asarray(tilt_cmd_rad, dtype=float),
                   out)
        return out

    def to_physical(self, outputs_us):
        return mixing.to_physical(self.cal, np.asarray(outputs_us, dtype=float))

    def disarmed_outputs(self):
        out = np.zeros(1, mixing.MIXER_OUTPUT)[0]
        mixing.disarmed(self.cal, out)
        return out["outputs_us"]


def mix(params, speeds=(0.0, 0.0, 0.0, 0.0), tilts=(0.0, 0.0, 0.0, 0.0)):
    return Mixer(params).to_outputs(np.array(speeds, dtype=float) * SPIN_DIRECTION, np.array(tilts, dtype=float))


def test_default_map_hover_and_ends():
    out = mix(ParameterTable(), speeds=(0.0, 350.0, W_MAX, 140.0), tilts=(0.0, 0.1, -math.pi, math.pi / 2))
    np.testing.assert_array_equal(out["outputs_us"], np.round(out["outputs_us"]))      # whole microseconds
    np.testing.assert_array_equal(out["outputs_us"], [1000, 1500, 2000, 1200,
                                                   1500, 1500 + round(0.1 / RAD_PER_US), 1000, 1750])
    np.testing.assert_array_equal(out["saturated"], False)
    np.testing.assert_allclose(out["rotor_speed_radps"], np.array([0.0, 350.0, W_MAX, 140.0]) * SPIN_DIRECTION)
    np.testing.assert_allclose(out["tilt_rad"], [0.0, 16 * RAD_PER_US, -math.pi, math.pi / 2])


def test_outputs_are_quantized_to_one_microsecond():
    mixer = Mixer(ParameterTable())
    speed_per_us, tilt_per_us = W_MAX / 1000.0, RAD_PER_US
    base = mixer.to_outputs(350.0 * SPIN_DIRECTION, np.full(4, 0.2))
    nudged = mixer.to_outputs((350.0 + 0.4 * speed_per_us) * SPIN_DIRECTION, np.full(4, 0.2 + 0.4 * tilt_per_us))
    np.testing.assert_array_equal(nudged["outputs_us"], base["outputs_us"])     # under half a step: no change
    stepped = mixer.to_outputs((350.0 + speed_per_us) * SPIN_DIRECTION, np.full(4, 0.2 + tilt_per_us))
    np.testing.assert_array_equal(stepped["outputs_us"] - base["outputs_us"], 1)
    # the physical values are those of the whole pulses, within half a step of the command
    rng = np.random.default_rng(7)
    for _ in range(200):
        speeds = rng.uniform(0.0, W_MAX, 4) * SPIN_DIRECTION
        tilts = rng.uniform(-3.0, 3.0, 4)
        out = mixer.to_outputs(speeds, tilts)
        assert np.all(np.abs(out["rotor_speed_radps"] - speeds) <= 0.5 * speed_per_us + 1e-9)
        assert np.all(np.abs(out["tilt_rad"] - tilts) <= 0.5 * tilt_per_us + 1e-12)
        rotor_speed, tilt = mixer.to_physical(out["outputs_us"])
        np.testing.assert_array_equal(rotor_speed, out["rotor_speed_radps"])
        np.testing.assert_array_equal(tilt, out["tilt_rad"])


CALIBRATIONS = [
    {},
    {"PWM_MAIN_REV": 0b1010_0101},
    {"PWM_MAIN_MIN1": 1100, "PWM_MAIN_MAX1": 1900, "PWM_MAIN_MIN6": 1050, "PWM_MAIN_MAX6": 1950,
     "PWM_MAIN_TRIM6": 1620, "PWM_MAIN_TRIM7": 1380, "PWM_MAIN_REV": 0b0100_0010, "SRV_RAD_PER_US": 0.004},
    {"SRV_ANG_LIM_EN": 1, "SRV_ANG_MIN": -0.7, "SRV_ANG_MAX": 2.5, "PWM_MAIN_REV": 0b1000_0000},
]


@pytest.mark.parametrize("overrides", CALIBRATIONS)
def test_round_trip_outputs_to_physical_to_outputs(overrides):
    params = ParameterTable(overrides)
    mixer = Mixer(params)
    rng = np.random.default_rng(3)
    lo = np.array([params[f"PWM_MAIN_MIN{i}"] for i in range(1, 9)])
    hi = np.array([params[f"PWM_MAIN_MAX{i}"] for i in range(1, 9)])
    if params["SRV_ANG_LIM_EN"]:
        # keep the servo pulses inside the angle limits too
        probe = mixer.to_outputs(np.zeros(4), np.full(4, -10.0))["outputs_us"][SERVO_OUTPUTS]
        other = mixer.to_outputs(np.zeros(4), np.full(4, 10.0))["outputs_us"][SERVO_OUTPUTS]
        lo[SERVO_OUTPUTS], hi[SERVO_OUTPUTS] = np.minimum(probe, other), np.maximum(probe, other)
    for _ in range(300):
        outputs_us = rng.integers(lo, hi + 1)
        rotor_speed, tilt = mixer.to_physical(outputs_us)
        again = mixer.to_outputs(rotor_speed, tilt)
        np.testing.assert_array_equal(again["outputs_us"], outputs_us)
        np.testing.assert_array_equal(again["saturated"], False)


def test_esc_min_max_calibration_moves_the_pulses():
    params = ParameterTable({"PWM_MAIN_MIN1": 1100, "PWM_MAIN_MAX1": 1900, "PWM_MAIN_MIN2": 950})
    out = mix(params, speeds=(W_MAX / 2, 0.0, 0.0, W_MAX))
    assert out["outputs_us"][0] == 1500
    assert out["outputs_us"][1] == 950
    assert out["outputs_us"][3] == 2000
    out = mix(params, speeds=(0.0, W_MAX, 0.0, 0.0))
    assert out["outputs_us"][0] == 1100 and out["outputs_us"][1] == 2000


def test_esc_reverse_mirrors_the_pulse_within_its_range():
    params = ParameterTable({"PWM_MAIN_REV": 0b0000_0001, "PWM_MAIN_MIN1": 1100})
    mixer = Mixer(params)
    out = mixer.to_outputs(np.array([0.0, -0.0, 0.0, 0.0]), np.zeros(4))
    assert out["outputs_us"][0] == 2000 and out["outputs_us"][1] == 1000
    out = mixer.to_outputs(np.array([W_MAX, 0.0, 0.0, 0.0]), np.zeros(4))
    assert out["outputs_us"][0] == 1100
    out = mixer.to_outputs(np.array([W_MAX / 4, 0.0, 0.0, 0.0]), np.zeros(4))
    assert out["outputs_us"][0] == 2000 - 225
    assert out["rotor_speed_radps"][0] == pytest.approx(W_MAX / 4)


def test_servo_trim_and_reverse():
    params = ParameterTable({"PWM_MAIN_TRIM5": 1600, "PWM_MAIN_REV": 0b0010_0000})   # output 6 reversed
    out = mix(params, tilts=(0.0, 0.1, 0.1, 0.0))
    assert out["outputs_us"][4] == 1600
    assert out["outputs_us"][5] == 1500 - round(0.1 / RAD_PER_US)      # reversed: pulse goes down
    assert out["outputs_us"][6] == 1500 + round(0.1 / RAD_PER_US)
    np.testing.assert_allclose(out["tilt_rad"][1:3], 16 * RAD_PER_US)   # both stand for +0.1 rad
    rotor_speed, tilt = Mixer(params).to_physical(np.array([1000, 1000, 1000, 1000, 1600, 1400, 1600, 1500]))
    np.testing.assert_allclose(tilt, [0.0, 100 * RAD_PER_US, 100 * RAD_PER_US, 0.0])
    np.testing.assert_array_equal(rotor_speed, 0.0)


def test_saturation_flags_and_clamping():
    mixer = Mixer(ParameterTable())
    speeds = np.array([800.0, 300.0, -300.0, -700.0])    # over the top; wrong sign (rotors 2, 3); at the top
    tilts = np.array([math.pi + 0.1, -4.0, math.pi, 0.3])
    out = mixer.to_outputs(speeds, tilts)
    np.testing.assert_array_equal(out["saturated"], [True, True, True, False, True, True, False, False])
    np.testing.assert_array_equal(out["outputs_us"][ESC_OUTPUTS], [2000, 1000, 1000, 2000])
    np.testing.assert_allclose(out["rotor_speed_radps"], [W_MAX, 0.0, 0.0, -W_MAX])
    np.testing.assert_array_equal(out["outputs_us"][SERVO_OUTPUTS][:3], [2000, 1000, 2000])
    np.testing.assert_allclose(out["tilt_rad"][:3], [math.pi, -math.pi, math.pi])


def test_servo_angle_limits_clamp_pulses_and_flag_saturation():
    params = ParameterTable({"SRV_ANG_LIM_EN": 1, "SRV_ANG_MIN": -0.5, "SRV_ANG_MAX": 1.0,
                             "PWM_MAIN_REV": 0b0010_0000})
    out = mix(params, tilts=(1.5, 1.5, -0.6, 0.99))
    np.testing.assert_array_equal(out["saturated"][SERVO_OUTPUTS], [True, True, True, False])
    assert np.all(out["tilt_rad"] <= 1.0) and np.all(out["tilt_rad"] >= -0.5)
    assert out["outputs_us"][4] == math.floor(1500 + 1.0 / RAD_PER_US)
    assert out["outputs_us"][5] == math.ceil(1500 - 1.0 / RAD_PER_US)  # reversed
    assert out["tilt_rad"][0] == pytest.approx(1.0, abs=RAD_PER_US)
    assert out["tilt_rad"][2] == pytest.approx(-0.5, abs=RAD_PER_US)
    unlimited = mix(ParameterTable({"SRV_ANG_MAX": 1.0}), tilts=(1.5, 1.5, -0.6, 0.99))
    np.testing.assert_array_equal(unlimited["saturated"], False)


def test_a_resolution_of_zero_is_continuous_and_coarser_steps_quantize_coarser():
    command = (np.array([351.3, -349.1, 352.0, -350.4]), np.array([0.0123, -0.25, 0.5, 1.0]))
    continuous = Mixer(ParameterTable({"PWM_RES_US": 0.0})).to_outputs(*command)
    np.testing.assert_allclose(continuous["rotor_speed_radps"], command[0], rtol=1e-12)
    np.testing.assert_allclose(continuous["tilt_rad"], command[1], rtol=1e-12)
    coarse = Mixer(ParameterTable({"PWM_RES_US": 4.0})).to_outputs(*command)
    np.testing.assert_array_equal(coarse["outputs_us"] % 4.0, 0.0)
    assert np.all(np.abs(coarse["rotor_speed_radps"] - command[0]) <= 2.0 * W_MAX / 1000.0 + 1e-9)


def test_disarmed_outputs_stop_the_escs_and_centre_the_servos():
    params = ParameterTable({"PWM_MAIN_MIN2": 1050, "PWM_MAIN_REV": 0b0000_1000, "PWM_MAIN_TRIM6": 1530})
    mixer = Mixer(params)
    disarmed = mixer.disarmed_outputs()
    np.testing.assert_array_equal(disarmed, [1000, 1050, 1000, 2000, 1500, 1530, 1500, 1500])
    rotor_speed, tilt = mixer.to_physical(disarmed)
    np.testing.assert_array_equal(rotor_speed, 0.0)
    np.testing.assert_array_equal(tilt, 0.0)


def test_nan_command_gives_the_disarmed_value_and_a_saturation_flag():
    mixer = Mixer(ParameterTable())
    out = mixer.to_outputs(np.array([np.nan, -350.0, 350.0, -350.0]), np.array([0.1, np.nan, 0.0, 0.0]))
    assert out["outputs_us"][0] == 1000 and out["outputs_us"][5] == 1500
    np.testing.assert_array_equal(out["saturated"], [True, False, False, False, False, True, False, False])
    assert np.all(np.isfinite(out["rotor_speed_radps"])) and np.all(np.isfinite(out["tilt_rad"]))


def test_the_outputs_record_is_filled_in_place():
    mixer = Mixer(ParameterTable())
    out = np.zeros(1, mixing.MIXER_OUTPUT)[0]
    assert mixer.to_outputs(350.0 * SPIN_DIRECTION, np.full(4, 0.2), out=out) is out
    np.testing.assert_array_equal(out["outputs_us"], [1500] * 4 + [1500 + round(0.2 / RAD_PER_US)] * 4)


def test_mixer_and_actuators_settle_on_the_quantized_command():
    params = ParameterTable()
    mixer, escs, servos = Mixer(params), EscBank(params), ServoBank(params)
    speed_cmd = np.array([351.3, -349.1, 352.0, -350.4])
    tilt_cmd = np.array([0.0123, -0.25, 0.5, 1.0])
    out = np.zeros(1, mixing.MIXER_OUTPUT)[0]
    for _ in range(1000):
        mixer.to_outputs(speed_cmd, tilt_cmd, out=out)
        escs.step(out["rotor_speed_radps"], 0.001)
        servos.step(out["tilt_rad"], 0.001)
    np.testing.assert_allclose(escs.rotor_speed_radps, out["rotor_speed_radps"], atol=1e-6)
    np.testing.assert_allclose(servos.tilt_rad, out["tilt_rad"], atol=1e-6)
    assert np.all(np.abs(escs.rotor_speed_radps - speed_cmd) <= 0.35 + 1e-6)   # half of 0.7 rad/s per us
