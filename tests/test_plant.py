"""The simulated vehicle in the air (firmware_sim.plant, the multi-body model of eqs (1)-(6)):
its wrench, derivatives and RK4 step against the numpy oracle to 1e-12; the control model's
eq (8) and neglected torque against it; the hover equilibrium; and free flight conserving
angular momentum and energy."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from oracle import SETTINGS, assert_close
from oracle import model as om
from oracle import plant as oracle
from oracle.strategies import unit_quaternions, vectors

from controller import model as cm
from controller.vehicle_model import SPIN_DIRECTION, hover_rotor_speed_radps, make_model
from firmware_sim import plant

MODEL = make_model()
ODD_MODEL = make_model(mass_kg=1.4, k_f_Ns2=2.6e-5, k_m_Nms2=5.1e-7, arm_length_m=0.33, I_B_kgm2=(0.021, 0.034, 0.05),
                       I_P_kgm2=(5e-5, 5e-5, 1.1e-4), gravity_mps2=9.8)
models = st.sampled_from((MODEL, ODD_MODEL))
DT_S = 1e-3
PROPELLER_FIELDS = ("rotor_speed_radps", "rotor_accel_radps2", "tilt_rad", "tilt_rate_radps", "tilt_accel_radps2",
                    "thrust_scale")


def propellers(**fields) -> tuple[np.void, dict]:
    """A PROPELLERS record and the same inputs as a dict of arrays (thrust_scale 1, the rest 0
    unless given)."""
    values = {name: np.zeros(4) for name in PROPELLER_FIELDS} | {"thrust_scale": np.ones(4)}
    values |= {name: np.asarray(value, dtype=float) for name, value in fields.items()}
    props = np.zeros(1, plant.PROPELLERS)[0]
    for name, value in values.items():
        props[name] = value
    return props, values


@st.composite
def propeller_inputs(draw):
    return propellers(rotor_speed_radps=draw(vectors(4, -650.0, 650.0)),
                      rotor_accel_radps2=draw(vectors(4, -1500.0, 1500.0)), tilt_rad=draw(vectors(4, -3.2, 3.2)),
                      tilt_rate_radps=draw(vectors(4, -3.0, 3.0)), tilt_accel_radps2=draw(vectors(4, -10.0, 10.0)),
                      thrust_scale=draw(vectors(4, 0.5, 1.0)))


@st.composite
def plant_states(draw):
    """x = [p, v, q_WB, omega] (13,)."""
    return np.concatenate([draw(vectors(3, -2.0, 2.0)), draw(vectors(3, -3.0, 3.0)), draw(unit_quaternions()),
                           draw(vectors(3, -4.0, 4.0))])


def plant_record(x: np.ndarray) -> np.void:
    s = plant.make_plant_state(x[0:3], x[6:10])
    s["v_W_mps"], s["omega_B_radps"] = x[3:6], x[10:13]
    return s


def state_of(s: np.void) -> np.ndarray:
    return np.concatenate([s["p_W_m"], s["v_W_mps"], s["q_WB"], s["omega_B_radps"]])


@SETTINGS
@given(models, propeller_inputs(), plant_states())
def test_wrench_and_derivatives_match_the_oracle(model, inputs, x):
    props, values = inputs
    force_B, tau_B = oracle.wrench(model, values)
    assert_close(plant.wrench(model, props), np.concatenate([force_B, tau_B]), what="wrench")
    assert_close(plant.derivatives(model, props, x), oracle.derivatives(model, values, x), what="x_dot")


@SETTINGS
@given(models, propeller_inputs(), plant_states())
def test_step_in_the_air_matches_the_oracle(model, inputs, x):
    props, values = inputs
    x[2] = 5.0                                  # well above the ground
    expected_x, expected_a_W, expected_specific_force_B = oracle.step(model, values, x, DT_S)
    for ground in (False, True):                # in the air the ground changes nothing
        s = plant_record(x)
        plant.step(model, props, s, DT_S, ground)
        assert_close(state_of(s), expected_x, what="x")
        assert_close(s["a_W_mps2"], expected_a_W, what="a_W")
        assert_close(s["specific_force_B_mps2"], expected_specific_force_B, what="specific force")
        assert abs(np.linalg.norm(s["q_WB"]) - 1.0) < 1e-15
        assert s["on_ground"] == 0


@SETTINGS
@given(models, vectors(4, -3.2, 3.2), vectors(4, 130.0, 640.0))
def test_force_and_torque_of_eq8_match_the_plant(model, alpha_rad, speed_radps):
    """At zero body and tilt rates the plant's thrust force is F(alpha) w, and its angular
    acceleration through the total inertia is tau(alpha) w (thrust moments and drag)."""
    speeds = SPIN_DIRECTION * speed_radps
    w = speeds * np.abs(speeds)
    props, values = propellers(rotor_speed_radps=speeds, tilt_rad=alpha_rad)
    wrench_B = plant.wrench(model, props)
    np.testing.assert_allclose(wrench_B[:3], om.force_matrix(model, alpha_rad) @ w, rtol=0.0, atol=1e-12)
    omega_dot_B = plant.derivatives(model, props, np.array([0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0]))[10:13]
    np.testing.assert_allclose(oracle.total_inertia(model, values) @ omega_dot_B,
                               om.torque_matrix(model, alpha_rad) @ w, rtol=0.0, atol=1e-12)


@SETTINGS
@given(models, propeller_inputs(), vectors(3, -4.0, 4.0))
def test_the_neglected_torque_is_what_the_plant_adds_to_the_control_model(model, inputs, omega_B_radps):
    """I_B omega_dot (plant) = tau(alpha) w + neglected torque(omega_dot) + the drag of the body's
    rate about each propeller axis (eq (2) spins at omega_P,z, the model's drag at wbar alone)."""
    props, values = inputs
    props["thrust_scale"] = 1.0
    speeds, alpha_rad = values["rotor_speed_radps"], values["tilt_rad"]
    w = speeds * np.abs(speeds)
    x = np.concatenate([np.zeros(6), [1.0, 0.0, 0.0, 0.0], omega_B_radps])      # attitude does not enter
    omega_dot_B = plant.derivatives(model, props, x)[10:13]
    neglected = cm.neglected_torque(model, omega_B_radps, tuple(omega_dot_B), alpha_rad, values["tilt_rate_radps"],
                                    values["tilt_accel_radps2"], speeds, values["rotor_accel_radps2"])
    drag_of_body_rate = np.zeros(3)
    for i in range(4):
        r_p = om.arm_rotation(i, alpha_rad[i])
        spin = (r_p.T @ omega_B_radps)[2] + speeds[i]
        drag_of_body_rate -= model["k_m_Nms2"] * r_p[:, 2] * (spin * abs(spin) - w[i])
    torque_B = om.torque_matrix(model, alpha_rad) @ w + np.array(neglected) + drag_of_body_rate
    assert_close(om.inertia_B(model) @ omega_dot_B, torque_B, 1e-12, floor=1e-3, what="I_B omega_dot")


def test_hover_equilibrium_of_the_plant():
    props, _ = propellers(rotor_speed_radps=SPIN_DIRECTION * hover_rotor_speed_radps(MODEL))
    s = plant.make_plant_state((0.0, 0.0, 1.0))
    for _ in range(1000):
        plant.step(MODEL, props, s, DT_S, False)
    np.testing.assert_allclose(s["p_W_m"], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(s["omega_B_radps"], 0.0, atol=1e-9)
    np.testing.assert_allclose(s["specific_force_B_mps2"], [0.0, 0.0, MODEL["gravity_mps2"]], rtol=1e-12,
                               atol=1e-12)


def angular_momentum_W(model, values: dict, s: np.void) -> np.ndarray:
    """R_WB (I_B omega_B + sum_i B_R_Pi I_P omega_Pi) [kg m^2/s; W]."""
    omega = s["omega_B_radps"]
    L_B = om.inertia_B(model) @ omega
    for i, r_p in enumerate(oracle.propeller_rotations(values)):
        omega_P = r_p.T @ omega + np.array([values["tilt_rate_radps"][i], 0.0, values["rotor_speed_radps"][i]])
        L_B = L_B + r_p @ (om.inertia_P(model) @ omega_P)
    return oracle.quat_to_rot(s["q_WB"]) @ L_B


@pytest.mark.parametrize("spinning", [False, True])
def test_free_flight_conserves_angular_momentum_and_energy(spinning):
    # No thrust or drag (k_f = k_m = 0): a tumbling multi-body with fixed tilts; with spinning rotors
    # held at constant speed the total angular momentum is still conserved.
    model = make_model(k_f_Ns2=0.0, k_m_Nms2=0.0)
    rng = np.random.default_rng(5)
    props, values = propellers(rotor_speed_radps=SPIN_DIRECTION * 300.0 if spinning else np.zeros(4),
                               tilt_rad=rng.uniform(-1, 1, 4))
    s = plant.make_plant_state((0.0, 0.0, 10.0))
    s["v_W_mps"], s["omega_B_radps"] = [1.0, -2.0, 3.0], [1.5, -0.7, 2.0]
    L0 = angular_momentum_W(model, values, s)
    inertia = oracle.total_inertia(model, values)

    def energy():
        omega, v = s["omega_B_radps"], s["v_W_mps"]
        return (0.5 * omega @ inertia @ omega + 0.5 * model["mass_kg"] * v @ v
                + model["mass_kg"] * model["gravity_mps2"] * s["p_W_m"][2])

    E0 = energy()
    for _ in range(2000):
        plant.step(model, props, s, DT_S, False)
    assert np.linalg.norm(s["omega_B_radps"] - [1.5, -0.7, 2.0]) > 0.1        # it tumbled
    np.testing.assert_allclose(angular_momentum_W(model, values, s), L0, rtol=1e-8, atol=1e-10)
    if not spinning:
        assert abs(energy() - E0) < 1e-8 * abs(E0)
    assert abs(np.linalg.norm(s["q_WB"]) - 1.0) < 1e-12


@SETTINGS
@given(unit_quaternions(), st.floats(-1.0, 1.0))
def test_a_new_plant_state_is_at_rest_and_feels_gravity(q_WB, height_m):
    s = plant.make_plant_state((0.3, -0.2, height_m), q_WB)
    assert s["on_ground"] == (height_m <= 0.0)
    np.testing.assert_array_equal(s["v_W_mps"], 0.0)
    np.testing.assert_array_equal(s["omega_B_radps"], 0.0)
    np.testing.assert_allclose(s["specific_force_B_mps2"], oracle.quat_to_rot(q_WB).T @ [0.0, 0.0, 9.81],
                               rtol=0.0, atol=1e-14)
