"""The simulated vehicle (firmware_sim.plant, the multi-body model of eqs (1)-(6) on its landing
gear): its wrench, derivatives (in the air and in contact) and RK4 step against the numpy oracle
to 1e-12; the control model's eq (8) and neglected torque against it; the hover equilibrium; free
flight conserving angular momentum and energy; and the gear: resting, a drop that bounces and
settles, friction, and a tilted vehicle that rights itself or tips over."""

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
FREE_SPACE = np.zeros(1, plant.GROUND)[0]
GEAR = dict(gear_radius_m=0.2, gear_height_m=0.15, stiffness_Npm=1000.0, damping_Nspm=15.0, friction=0.8)
GROUND = plant.make_ground(MODEL, **GEAR)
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
    assert_close(plant.derivatives(model, FREE_SPACE, props, x), oracle.derivatives(model, values, x), what="x_dot")


@SETTINGS
@given(models, propeller_inputs(), plant_states(), st.floats(-0.3, 0.1))
def test_derivatives_in_contact_match_the_oracle(model, inputs, x, height_m):
    props, values = inputs
    x[2] = height_m                             # from deep in the ground to just above it
    ground = plant.make_ground(model, **GEAR)
    wrench = oracle.contact(ground["feet_B_m"], ground["z_m"], GEAR["stiffness_Npm"], GEAR["damping_Nspm"],
                            GEAR["friction"], ground["slip_speed_mps"], x)
    assert_close(plant.derivatives(model, ground, props, x), oracle.derivatives(model, values, x, wrench),
                 what="x_dot")


@SETTINGS
@given(models, propeller_inputs(), plant_states())
def test_step_in_the_air_matches_the_oracle(model, inputs, x):
    props, values = inputs
    x[2] = 5.0                                  # well above the ground
    expected_x, expected_a_W, expected_specific_force_B = oracle.step(model, values, x, DT_S)
    for ground in (FREE_SPACE, GROUND):         # in the air the ground changes nothing
        s = plant_record(x)
        plant.step(model, ground, props, s, plant.make_work(), DT_S)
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
    omega_dot_B = plant.derivatives(model, FREE_SPACE, props,
                                    np.array([0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0]))[10:13]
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
    omega_dot_B = plant.derivatives(model, FREE_SPACE, props, x)[10:13]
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
    s, work = plant.make_plant_state((0.0, 0.0, 1.0)), plant.make_work()
    for _ in range(1000):
        plant.step(MODEL, FREE_SPACE, props, s, work, DT_S)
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

    E0, work = energy(), plant.make_work()
    for _ in range(2000):
        plant.step(model, FREE_SPACE, props, s, work, DT_S)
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


def run_on_gear(s, seconds, props=None, ground=GROUND):
    """Step the plant on the ground for `seconds` (rotors stopped unless props); the largest |specific
    force| felt [m/s^2] and the largest tilt from level [rad] on the way."""
    props = propellers()[0] if props is None else props
    peak, tilt, work = 0.0, 0.0, plant.make_work()
    for _ in range(int(round(seconds / DT_S))):
        plant.step(MODEL, ground, props, s, work, DT_S)
        peak = max(peak, float(np.linalg.norm(s["specific_force_B_mps2"])))
        tilt = max(tilt, float(np.arccos(np.clip(oracle.quat_to_rot(s["q_WB"])[2, 2], -1.0, 1.0))))
    return peak, tilt


def test_the_vehicle_rests_on_its_feet_with_its_centre_at_zero():
    s = plant.make_plant_state()
    run_on_gear(s, 2.0)
    np.testing.assert_allclose(s["p_W_m"], 0.0, atol=1e-9)
    np.testing.assert_allclose(s["q_WB"], [1.0, 0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s["specific_force_B_mps2"], [0.0, 0.0, MODEL["gravity_mps2"]], atol=1e-6)
    assert s["feet_in_contact"] == 4 and s["on_ground"] == 1


@pytest.mark.parametrize("drop_m, impact_g", [(0.02, (1.5, 6.0)), (0.8, (6.0, 30.0))])
def test_a_drop_bounces_is_felt_and_settles(drop_m, impact_g):
    """Nothing levels or stops it: the gear takes the impact, which the accelerometer feels
    (more the harder it lands), and the damping brings it to rest on its feet."""
    s = plant.make_plant_state((0.0, 0.0, drop_m))
    assert s["on_ground"] == 0
    peak, _ = run_on_gear(s, 3.0)
    lo, hi = impact_g
    assert lo * 9.81 < peak < hi * 9.81, peak / 9.81
    np.testing.assert_allclose(s["p_W_m"], 0.0, atol=1e-6)
    np.testing.assert_allclose(s["v_W_mps"], 0.0, atol=1e-6)


def test_friction_stops_a_sliding_vehicle_in_the_distance_coulomb_says():
    s = plant.make_plant_state()
    s["v_W_mps"] = [1.0, 0.0, 0.0]
    run_on_gear(s, 1.0)
    stopping_m = 1.0 / (2.0 * GEAR["friction"] * 9.81)          # v^2 / (2 mu g)
    assert abs(s["p_W_m"][0] - stopping_m) < 0.2 * stopping_m, s["p_W_m"]
    assert abs(s["v_W_mps"][0]) < 1e-3
    frictionless = plant.make_ground(MODEL, **(GEAR | {"friction": 0.0}))
    s = plant.make_plant_state()
    s["v_W_mps"] = [1.0, 0.0, 0.0]
    run_on_gear(s, 1.0, ground=frictionless)
    np.testing.assert_allclose(s["p_W_m"][0], 1.0, rtol=1e-6)


@pytest.mark.parametrize("tilt_deg, tips_over", [(20.0, False), (55.0, True)])
def test_a_tilted_vehicle_on_its_feet_rights_itself_or_tips_over(tilt_deg, tips_over):
    """The gear's feet span atan(0.2 / sqrt(2) / 0.15) = 43 deg: within it the vehicle falls back
    onto its feet, beyond it over the edge."""
    half = np.radians(tilt_deg) / 2.0
    q = np.array([np.cos(half), np.sin(half) / np.sqrt(2.0), np.sin(half) / np.sqrt(2.0), 0.0])   # over a foot
    s = plant.make_plant_state((0.0, 0.0, 0.05), q)
    _, tilt = run_on_gear(s, 3.0)
    final_tilt = np.degrees(np.arccos(np.clip(oracle.quat_to_rot(s["q_WB"])[2, 2], -1.0, 1.0)))
    if tips_over:
        assert final_tilt > 80.0, final_tilt
    else:
        assert final_tilt < 1.0 and s["feet_in_contact"] == 4, final_tilt
