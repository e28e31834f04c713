"""The emulated vehicle through its Python API, in lockstep: modes, refusals, flights, the
commander's state machine, the scheduler's tasks and wakeups, and batching that changes nothing."""

import ctypes
import gc
import logging
import math
import os
import sys
import weakref

import numpy as np
import pytest

from controller.rotations import quat_to_rot, rot_to_quat, rot_x
from firmware_sim.api import AttitudeSetpoint, EventKind, FlightMode, LandedState, Outcome, PositionSetpoint
from firmware_sim.pacing import (RealtimePacer, frozen_heap, realtime_priority, run_lockstep, run_lockstep_until,
                                 run_until)
from firmware_sim.params import ParameterError, ParameterTable
from firmware_sim.commander import Phase
from firmware_sim.vehicle import Vehicle

ALL = (True, True, True)


def position_sp(p, yaw=None):
    return PositionSetpoint(position_W_m=np.array(p, dtype=float), position_valid=ALL, yaw_rad=yaw)


def airborne(altitude_m=2.0, **params) -> Vehicle:
    v = Vehicle(ParameterTable(params))
    assert v.arm().accepted
    assert v.takeoff(altitude_m).accepted
    assert run_until(v, lambda: hovering(v), 15.0)
    return v


def hovering(v) -> bool:
    """In HOLD at rest where the reference holds (a take-off holds from NAV_MC_ALT_RAD below its altitude on)."""
    arrived = np.linalg.norm(v.state["estimate"]["p_W_m"] - v.commander.reference.target_position) < 0.05
    return v.mode is FlightMode.HOLD and v.commander.reference.is_settled(v.time_us * 1e-6) and arrived


@pytest.fixture(scope="module")
def flying() -> Vehicle:
    return airborne()


def test_starts_disarmed_on_the_ground_and_arms_to_idle():
    v = Vehicle()
    s = v.state
    assert not v.armed and v.mode is FlightMode.HOLD and v.landed_state is LandedState.ON_GROUND
    assert v.prearm_check() == ""
    np.testing.assert_array_equal(s["outputs"]["outputs_us"][:4], 1000)
    np.testing.assert_array_equal(s["outputs"]["outputs_us"][4:], 1500)
    assert v.arm().accepted
    run_lockstep(v, 0.5)
    assert v.phase is Phase.IDLE
    np.testing.assert_allclose(np.abs(s["esc"]["speed_radps"]), v.params["MOT_W_IDLE"], atol=1.0)
    # the idle thrust unloads the landing gear's springs a little; the feet stay down
    np.testing.assert_allclose(s["truth"]["p_W_m"], 0.0, atol=1e-3)
    assert s["truth"]["feet_in_contact"] == 4


def test_the_state_view_is_live_and_read_only():
    v = Vehicle()
    truth = v.state["truth"]
    with pytest.raises(ValueError):
        truth["p_W_m"][0] = 1.0
    v.arm()
    v.takeoff(1.0)
    run_lockstep(v, 3.0)
    assert truth["p_W_m"][2] > 0.1 and v.state["time_us"] == v.time_us == 3_000_000


def test_arming_refused_with_a_reason():
    v = Vehicle()
    v.inject_fault("motor_stop", 2)
    result = v.arm()
    assert result.outcome is Outcome.DENIED and "rotor 3" in result.reason
    assert not v.armed
    assert any(e.kind is EventKind.REFUSED and "Arming denied" in e.text for e in v.events)
    assert v.arm(force=True).accepted


def test_auto_disarm_com_disarm_prflt_plus_the_spin_up_time_after_arming_without_takeoff():
    v = Vehicle()
    wait_s = v.params["COM_DISARM_PRFLT"] + v.params["MOT_SPINUP_T"]      # PX4: + COM_SPOOLUP_TIME
    v.arm()
    run_lockstep(v, wait_s - 0.1)
    assert v.armed
    run_lockstep(v, 0.2)
    assert not v.armed


@pytest.mark.parametrize("param", ["COM_DISARM_PRFLT", "COM_DISARM_LAND"])
def test_auto_disarm_off_at_zero_as_px4(param):
    if param == "COM_DISARM_LAND":
        v = airborne(1.0, COM_DISARM_LAND=0.0)
        v.land()
        assert run_until(v, lambda: v.phase is Phase.IDLE, 20.0)        # landed
    else:
        v = Vehicle(ParameterTable({param: 0.0}))
        assert v.arm().accepted
    run_lockstep(v, 15.0)
    assert v.armed


def test_offboard_refused_in_the_air_without_a_setpoint_stream_and_arming_refused_in_it(flying):
    result = flying.set_mode(FlightMode.OFFBOARD)
    assert result.outcome is Outcome.TEMPORARILY_REJECTED and "setpoints" in result.reason
    assert flying.mode is FlightMode.HOLD
    v = Vehicle()
    assert v.set_mode(FlightMode.OFFBOARD).accepted                  # disarmed: any mode, as PX4
    result = v.arm()
    assert result.outcome is Outcome.DENIED and "Offboard mode not available: no setpoints" in result.reason
    assert not v.armed and v.state["status"]["prearm_ok"] == 0


def test_takeoff_while_disarmed_selects_the_mode_and_arming_takes_off():
    v = Vehicle()                     # QGroundControl's order: NAV_TAKEOFF, then arm once it is accepted
    run_lockstep(v, 0.2)
    assert v.takeoff(None).accepted and v.mode is FlightMode.TAKEOFF and not v.armed
    assert "Using default takeoff altitude: 2.5 m" in [e.text for e in v.events]
    run_lockstep(v, 1.0)
    assert v.phase is Phase.DISARMED
    assert v.arm().accepted
    assert run_until(v, lambda: v.mode is FlightMode.HOLD, 20.0)
    assert 2.5 - v.params["NAV_MC_ALT_RAD"] < v.state["estimate"]["p_W_m"][2] < 2.2   # PX4's take-off reached
    assert run_until(v, lambda: hovering(v), 5.0)
    assert v.state["estimate"]["p_W_m"][2] == pytest.approx(2.5, abs=0.1)            # Hold at its altitude


def test_takeoff_in_the_air_climbs_mis_takeoff_alt_and_never_descends():
    v = airborne(4.0)
    assert v.takeoff(None).accepted
    assert run_until(v, lambda: hovering(v), 20.0)
    assert v.state["estimate"]["p_W_m"][2] == pytest.approx(4.0 + v.params["MIS_TAKEOFF_ALT"], abs=0.1)
    assert v.takeoff(1.0).accepted
    run_lockstep(v, 3.0)
    assert v.state["estimate"]["p_W_m"][2] == pytest.approx(6.5, abs=0.1)
    assert "Already higher than takeoff altitude" in [e.text for e in v.events]
    w = Vehicle()
    result = w.takeoff(-1.0)                           # below the vehicle on the ground: no take-off at all
    assert result.outcome is Outcome.DENIED
    assert result.reason == "Takeoff denied: altitude -1 m out of range (the vehicle is on the ground)"


def test_a_descent_to_the_ground_in_offboard_lands_and_disarms():
    v = airborne(1.0)
    sp = position_sp([0.0, 0.0, -0.5])
    v.add_task(20, lambda _t: v.set_position_setpoint(sp))
    run_lockstep(v, 0.2)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    assert run_until(v, lambda: not v.armed, 15.0)
    texts = [e.text for e in v.events]
    assert "Landed" in texts and "Disarmed after landing" in texts and not v.commander.crashed
    assert v.mode is FlightMode.OFFBOARD              # a mode that may arm stays selected, as on PX4


def test_offboard_takes_off_from_the_ground_on_an_upward_acceleration_as_px4():
    v = Vehicle()
    up = PositionSetpoint(acceleration_W_mps2=np.array([0.0, 0.0, 0.5]), acceleration_valid=ALL)
    v.add_task(20, lambda _t: v.set_position_setpoint(up))
    run_lockstep(v, 0.2)
    assert v.set_mode(FlightMode.OFFBOARD).accepted and v.arm().accepted
    assert run_until(v, lambda: v.state["truth"]["p_W_m"][2] > 0.5, 10.0)


@pytest.mark.parametrize("thrust, climbs", [(0.6, True), (0.5, False)])
def test_offboard_takes_off_on_an_attitude_setpoints_thrust_above_the_weight_alone(thrust, climbs):
    # PX4 flies an attitude setpoint's thrust straight through: more than the weight lifts off.
    v = Vehicle()
    up = AttitudeSetpoint(q_WB=np.array([1.0, 0.0, 0.0, 0.0]), thrust_B=np.array([0.0, 0.0, thrust]))
    v.add_task(20, lambda _t: v.set_attitude_setpoint(up))
    run_lockstep(v, 0.2)
    assert v.set_mode(FlightMode.OFFBOARD).accepted and v.arm().accepted
    assert run_until(v, lambda: v.state["truth"]["p_W_m"][2] > 0.5, 5.0) == climbs
    assert v.armed


def test_an_offboard_position_alone_is_flown_within_px4s_offboard_limits():
    v = airborne(2.0)
    target = v.state["estimate"]["p_W_m"] + np.array([10.0, 0.0, 1.0])
    sp = position_sp(target)
    v.add_task(20, lambda _t: v.set_position_setpoint(sp))
    run_lockstep(v, 0.2)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    ref = v.state["reference"]
    speeds, accelerations = [], []
    v.add_task(100, lambda _t: (speeds.append(float(np.hypot(*ref["v_W_mps"][:2]))),
                                accelerations.append(float(np.hypot(*ref["a_W_mps2"][:2])))))
    assert run_until(v, lambda: np.linalg.norm(v.state["truth"]["p_W_m"] - target) < 0.1, 8.0)
    p = v.params
    assert 3.0 < max(speeds) <= p["MPC_XY_VEL_MAX"]
    assert 0.9 * p["MPC_ACC_HOR"] < max(accelerations) <= p["MPC_ACC_HOR"] * 1.001


@pytest.mark.parametrize("mode", [FlightMode.RTL, FlightMode.LAND, FlightMode.ORBIT])
def test_modes_that_may_not_arm_as_px4(mode):
    v = Vehicle()
    assert v.set_mode(mode).accepted and v.mode is mode               # disarmed: any mode
    assert v.prearm_check() == "Mode not suitable for arming"
    result = v.arm()
    assert result.outcome is Outcome.DENIED and result.reason == "Arming denied: Mode not suitable for arming"
    assert v.set_mode(FlightMode.HOLD).accepted and v.arm().accepted


def test_disarming_leaves_a_mode_that_may_not_arm_for_the_mode_before_it():
    v = airborne(2.0)                                                 # TAKEOFF, then HOLD
    assert v.set_mode(FlightMode.RTL).accepted
    assert run_until(v, lambda: not v.armed, 30.0)
    texts = [e.text for e in v.events]
    assert texts[-2:] == ["Disarmed after landing", "Mode RTL -> HOLD"]
    assert v.mode is FlightMode.HOLD and v.arm().accepted


@pytest.mark.parametrize("bad", [
    position_sp([math.nan, 0, 2]),
    position_sp([0, 0, 1e6]),
    PositionSetpoint(),
    PositionSetpoint(yaw_rad=0.3),                     # PX4: invalid, missing position, velocity or acceleration
])
def test_bad_position_setpoints_are_refused_whole(flying, bad):
    before = flying.commander.reference.target_position
    result = flying.set_position_setpoint(bad)
    assert result.outcome is Outcome.DENIED and result.reason
    np.testing.assert_array_equal(flying.commander.reference.target_position, before)


def test_a_yaw_alone_is_no_proof_of_life_for_offboard(flying):
    for _ in range(10):                                  # PX4 publishes no offboard_control_mode for it
        assert not flying.set_position_setpoint(PositionSetpoint(yaw_rad=0.3)).accepted
        run_lockstep(flying, 0.05)
    assert flying.set_mode(FlightMode.OFFBOARD).outcome is Outcome.TEMPORARILY_REJECTED
    assert flying.mode is FlightMode.HOLD


@pytest.mark.parametrize("q", [np.array([1.0, 0.1, 0, 0]), np.array([math.nan, 0, 0, 1.0]), np.array([1.0, 0, 0])])
def test_bad_attitude_setpoints_are_refused(flying, q):
    assert flying.set_attitude_setpoint(AttitudeSetpoint(q_WB=q)).outcome is Outcome.DENIED


@pytest.mark.parametrize("omega", [np.array([0.1, 0.0]), np.array([0.0, math.inf, 0.0]), np.array([0.0, 0.0, 50.0])])
def test_bad_body_rate_setpoints_are_refused(flying, omega):
    result = flying.set_attitude_setpoint(AttitudeSetpoint(omega_B_radps=omega, omega_valid=ALL))
    assert result.outcome is Outcome.DENIED and "body rate" in result.reason


def test_physics_parameters_refused_in_flight_and_ranges_checked(flying):
    with pytest.raises(ParameterError):
        flying.set_parameter("VEH_MASS", 1.2)
    with pytest.raises(ParameterError):
        flying.set_parameter("CTL_KP1", -1.0)
    assert flying.set_parameter("COM_OF_LOSS_T", 1.0) == 1.0


def test_takeoff_hold_tilted_hover_square_path_land_and_disarm():
    """The issue's headline flight, in lockstep through the Python API, on the true state: the law's
    precision (on the sensors: tests/test_estimator.py)."""
    v = airborne(1.5, SIM_EST_TRUTH=1)
    truth = v.state["truth"]
    home = truth["p_W_m"].copy()
    assert abs(home[2] - 1.5) < 0.01

    def stream_for(seconds, pos_sp, att_sp=None, check=None):
        for _ in range(int(seconds * 50)):
            v.set_position_setpoint(pos_sp)
            if att_sp is not None:
                v.set_attitude_setpoint(att_sp)
            run_lockstep(v, 0.02)
            if check is not None:
                check()

    hold = position_sp(home)
    stream_for(0.2, hold)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    # Tilted hover: position held while rolled 30 deg.
    q_roll = rot_to_quat(rot_x(math.radians(30)))
    stream_for(6.0, hold, AttitudeSetpoint(q_WB=q_roll))
    errors = []
    stream_for(3.0, hold, AttitudeSetpoint(q_WB=q_roll),
               check=lambda: errors.append(np.linalg.norm(truth["p_W_m"] - home)))
    R = quat_to_rot(truth["q_WB"].copy())
    assert math.degrees(math.atan2(R[2, 1], R[2, 2])) == pytest.approx(30.0, abs=0.5)
    assert max(errors) < 0.01
    # The paper's square, with its orientations, 1.5 m up.
    from controller.trajectories import PAPER_SIM2_VERTICES
    from controller.rotations import euler_rpy_to_rot
    for p, eta in PAPER_SIM2_VERTICES[1:]:
        target = home + np.array(p)
        stream_for(14.0, position_sp(target), AttitudeSetpoint(q_WB=rot_to_quat(euler_rpy_to_rot(*eta))))
        assert np.linalg.norm(truth["p_W_m"] - target) < 0.05
    assert v.land().accepted
    assert run_until(v, lambda: not v.armed, 30.0)
    assert abs(truth["p_W_m"][2]) < 1e-3 and truth["feet_in_contact"] == 4 and v.landed_state is LandedState.ON_GROUND
    assert v.counters["saturations"] == 0 and v.counters["late_ticks"] == 0
    kinds = [e.kind for e in v.events]
    assert EventKind.LANDED in kinds and kinds[-2:] == [EventKind.DISARMED, EventKind.MODE_CHANGED]
    assert v.mode is FlightMode.OFFBOARD              # LAND may not arm: back to the mode before it


def test_offboard_loss_holds_position_and_says_so():
    v = airborne(1.0, SIM_EST_TRUTH=1)              # to the millimetre: the true state
    target = v.state["truth"]["p_W_m"] + np.array([0.5, 0.0, 0.0])
    for _ in range(10):
        v.set_position_setpoint(position_sp(target))
        run_lockstep(v, 0.02)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    run_lockstep(v, 0.5)
    # The ground station vanishes: one second later the vehicle holds where it is.
    assert run_until(v, lambda: v.mode is FlightMode.HOLD, 2.0)
    assert v.failsafe
    assert any(e.kind is EventKind.FAILSAFE and "holding" in e.text for e in v.events)
    run_lockstep(v, 5.0)
    p1 = v.state["truth"]["p_W_m"].copy()
    run_lockstep(v, 1.0)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], p1, atol=1e-3)
    # The setpoints come back: PX4's fallback ends with its cause, and the vehicle is in OFFBOARD again.
    v.set_position_setpoint(position_sp(target))
    run_lockstep(v, 0.1)
    assert v.mode is FlightMode.OFFBOARD and not v.failsafe
    assert "Offboard setpoints regained: back to Offboard" in [e.text for e in v.events]


def test_offboard_setpoints_back_after_another_mode_was_chosen_change_nothing():
    v = airborne(1.0)
    sp = position_sp(v.state["estimate"]["p_W_m"])
    v.set_position_setpoint(sp)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    assert run_until(v, lambda: v.mode is FlightMode.HOLD, 2.0)       # lost
    assert v.set_mode(FlightMode.POSITION).outcome is Outcome.TEMPORARILY_REJECTED     # no sticks
    assert v.land().accepted                                          # the user's choice
    v.set_position_setpoint(sp)
    run_lockstep(v, 0.1)
    assert v.mode is FlightMode.LAND


def test_a_repeated_setpoint_moves_the_reference_again_after_a_hold():
    """A stream repeats its setpoint; the vehicle skips the repeats while its reference is as the
    last one left it. After a HOLD moved the reference, the same setpoints must move it back."""
    v = airborne(1.0)
    start = v.state["truth"]["p_W_m"].copy()
    target = start + np.array([2.0, 0.0, 0.0])
    q_target = rot_to_quat(rot_x(math.radians(20)))

    def stream(duration_s):
        for _ in range(int(round(duration_s / 0.02))):
            assert v.set_position_setpoint(position_sp(target)).accepted
            assert v.set_attitude_setpoint(AttitudeSetpoint(q_WB=q_target)).accepted
            run_lockstep(v, 0.02)

    stream(0.1)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    stream(0.4)                       # under way to the target
    assert v.set_mode(FlightMode.HOLD).accepted
    held = v.setpoints
    assert np.linalg.norm(held.target_position_W_m - target) > 0.5
    assert not np.allclose(held.target_R_WD, quat_to_rot(q_target), atol=1e-3)
    run_lockstep(v, 0.5)
    assert v.set_mode(FlightMode.OFFBOARD).accepted
    stream(0.1)
    back = v.setpoints
    np.testing.assert_allclose(back.target_position_W_m, target, atol=1e-9)
    np.testing.assert_allclose(back.target_R_WD, quat_to_rot(q_target), atol=1e-9)


def test_the_setpoint_status_is_one_object_until_a_setpoint_or_a_target_changes():
    """Vehicle.setpoints hands out the same read-only status while nothing in it changed, and
    a new one whenever a setpoint arrives or the reference's targets move (a retarget, a HOLD)."""
    v = airborne(1.0)
    first = v.setpoints
    assert v.setpoints is first
    with pytest.raises(ValueError):
        first.target_position_W_m[0] = 0.0
    target = v.state["truth"]["p_W_m"] + np.array([1.0, 0.0, 0.0])
    seen = []
    for k in range(60):
        if k < 40:
            assert v.set_position_setpoint(position_sp(target)).accepted
        if k == 5:
            assert v.set_mode(FlightMode.OFFBOARD).accepted
        if k == 40:
            assert v.set_mode(FlightMode.HOLD).accepted
        status = v.setpoints
        np.testing.assert_array_equal(status.target_position_W_m, v.commander.reference.target_position)
        np.testing.assert_array_equal(status.target_R_WD, v.commander.reference.target_orientation)
        assert status.position_time_us == (v.time_us if k < 40 else seen[-1].position_time_us)
        seen.append(status)
        run_lockstep(v, 0.02)
    np.testing.assert_allclose(seen[39].target_position_W_m, target, atol=1e-9)
    assert np.linalg.norm(seen[-1].target_position_W_m - target) > 0.1       # HOLD stopped short of it


def test_a_stopped_motor_is_detected_reported_and_com_act_fail_act_lands():
    v = airborne(2.0)
    v.set_parameter("COM_ACT_FAIL_ACT", 2)
    v.inject_fault("motor_stop", 3)
    assert any(e.kind is EventKind.FAULT and "rotor 4" in e.text for e in v.events)
    run_lockstep(v, 0.2)
    assert any(e.kind is EventKind.FAILSAFE and "Rotor 4 failed" in e.text and "three rotors" in e.text
               for e in v.events)
    assert v.mode is FlightMode.LAND and v.failsafe


def test_lockstep_is_bit_identical():
    def flight():
        v = Vehicle()
        v.arm()
        v.takeoff(1.0)
        run_lockstep(v, 4.0)
        return v.state.tobytes()
    first = flight()
    assert np.frombuffer(first, dtype=Vehicle().state.dtype)[0]["truth"]["p_W_m"][2] > 0.5
    assert flight() == first


def scripted_flight(chunk_ticks: int, motor_stop_at_s: float | None = None) -> tuple:
    """Take-off, OFFBOARD to two vertices of the square with position and attitude setpoints at
    50 Hz, the ground station gone (loss failsafe), land, auto-disarm: 21 s stepped in chunks.
    With motor_stop_at_s, rotor 4 stops then, and the vehicle lands on three."""
    v = Vehicle()
    states = []
    q_tilted = rot_to_quat(rot_x(math.radians(15.0)))

    def feed(time_us: int) -> None:
        t = time_us * 1e-6
        if v.mode is FlightMode.OFFBOARD and t < 9.0 or 5.0 <= t < 5.2:
            v.set_position_setpoint(position_sp([0.6, -0.3, 1.2] if t < 7.0 else [0.0, 0.4, 1.0]))
            v.set_attitude_setpoint(AttitudeSetpoint(q_WB=q_tilted if t < 7.0 else (1.0, 0.0, 0.0, 0.0)))

    def script(time_us: int) -> None:
        t = time_us * 1e-6
        if t >= 5.2 and v.mode is FlightMode.HOLD and not v.failsafe:
            v.set_mode(FlightMode.OFFBOARD)
        if t >= 10.2 and v.mode is FlightMode.HOLD and v.failsafe and v.in_air:
            v.land()
        if motor_stop_at_s is not None and abs(t - motor_stop_at_s) < 1e-9:
            v.inject_fault("motor_stop", 3)
        states.append((v.state.tobytes(), v.phase, v.mode, v.time_us))

    v.add_task(50, feed)
    v.add_task(40, script)
    assert v.arm().accepted and v.takeoff(1.0).accepted
    ticks = 21_000
    while ticks:
        n = min(chunk_ticks, ticks)
        v.step(n)
        ticks -= n
    events = [(e.time_us, e.kind, e.text) for e in v.events]
    return states, events, dict(v.counters), v.state.tobytes()


@pytest.mark.parametrize("motor_stop_at_s", [None, 6.0])
def test_runs_of_quiet_ticks_in_one_kernel_call_are_the_same_ticks_bit_for_bit(motor_stop_at_s):
    one_by_one = scripted_flight(1, motor_stop_at_s)
    states, events, _, _ = one_by_one
    kinds = {kind for _, kind, _ in events}
    if motor_stop_at_s is None:
        assert {EventKind.TAKEOFF, EventKind.FAILSAFE, EventKind.LANDED} <= kinds       # every phase was met
        assert states[-1][1] is Phase.DISARMED
        assert any(mode is FlightMode.OFFBOARD for _, _, mode, _ in states)
    else:
        assert any("Rotor 4 failed" in text for _, _, text in events)
    for chunk in (37, 21_000):
        assert scripted_flight(chunk, motor_stop_at_s) == one_by_one, chunk


def test_wakeups_run_after_the_first_tick_at_or_past_their_time_and_bound_the_runs_of_ticks(kernel_calls):
    v = Vehicle()
    kernel_calls[0] = 0
    due = [2500, 7000]
    seen, never = [], []
    v.add_wakeup(lambda: due[0] if due else math.inf, lambda t: (seen.append(t), due.pop(0)))
    v.add_wakeup(lambda: math.inf, never.append)
    v.step(20)
    assert seen == [3000, 7000] and never == []
    # The wakeups and the commander (50 Hz, after tick 0 of its period) bound the runs: up to 3,
    # 7 and 20 ms; nothing else is due.
    assert kernel_calls[0] == 3


def test_tasks_run_at_integer_divisors_after_the_tick():
    v = Vehicle()
    seen = []
    v.add_task(250, seen.append)
    with pytest.raises(ValueError):
        v.add_task(300, seen.append)
    run_lockstep(v, 0.01)
    assert seen == [4000, 8000]



@pytest.mark.parametrize("rate", [250, 500, 2000])
def test_other_tick_rates(rate):
    v = Vehicle(ParameterTable({"SYS_LOOP_HZ": rate}))
    assert v.dt_us == 1_000_000 // rate
    v.arm()
    v.takeoff(1.0)
    assert run_until(v, lambda: v.mode is FlightMode.HOLD, 12.0)


@pytest.mark.parametrize("max_speed, wall_s", [(0.0, 0.0), (10.0, 0.1)])
def test_a_lockstep_run_is_held_to_its_speed_limit_between_batches(max_speed, wall_s):
    v = Vehicle()
    now_ns = [0]                       # a wall clock that only the waits move: the ticks cost nothing

    def sleep(seconds):
        now_ns[0] += int(round(seconds * 1e9))

    run_lockstep_until(v, lambda: v.tick_index >= 1000, max_speed, batch_ticks=50, clock_ns=lambda: now_ns[0],
                       sleep_s=sleep)
    assert v.tick_index == 1000                                   # 1 s of simulated time, in whole batches
    assert now_ns[0] * 1e-9 == pytest.approx(wall_s)              # 1 s at 10x real time: 0.1 s of waiting


def test_a_lockstep_run_with_an_end_stops_on_its_tick_with_the_last_batch_cut_short():
    v = Vehicle()
    run_lockstep_until(v, lambda: False, batch_ticks=50, end_us=123_400)
    assert v.time_us == 124_000                    # the first tick ending at or after it


def test_realtime_pacer_counts_late_ticks_with_an_injected_clock():
    v = Vehicle()
    now = [0]

    def clock():
        return now[0]

    def sleep(seconds):
        now[0] += max(int(seconds * 1e9), 1000)

    # A clock that jumps 3 ms on the 5th tick: that tick and the next are late.
    def stop():
        if v.tick_index == 5:
            now[0] += 3_000_000
        return False

    pacer = RealtimePacer(v, clock_ns=lambda: clock(), sleep_s=sleep, keep_lateness=20)
    original = v.step

    def step(ticks=1):
        original(ticks)
        now[0] += 100_000      # each tick costs 0.1 ms of wall time
    v.step = step
    pacer.run(stop, max_ticks=20)
    assert v.tick_index == 20
    assert v.counters["late_ticks"] >= 1 and v.counters["overruns"] >= 1


def test_a_frozen_heap_keeps_what_was_alive_out_of_the_collector_and_collects_what_the_loop_makes():
    class Cycle:
        def __init__(self):
            self.me = self
    before = Cycle()
    with frozen_heap():
        assert gc.get_freeze_count() > 0 and not any(o is before for o in gc.get_objects())
        made = weakref.ref(Cycle())             # garbage in a cycle, made inside: collected as usual
        gc.collect()
        assert made() is None
    assert gc.get_freeze_count() == 0 and any(o is before for o in gc.get_objects())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timer slack is a Linux thread attribute")
def test_the_real_time_pacer_narrows_the_timer_slack_while_it_runs():
    prctl = ctypes.CDLL(None).prctl
    get_timer_slack_ns = 30          # PR_GET_TIMERSLACK
    before = prctl(get_timer_slack_ns, 0, 0, 0, 0)
    v = Vehicle()
    seen = []
    v.add_task(v.tick_hz, lambda _t: seen.append(prctl(get_timer_slack_ns, 0, 0, 0, 0)))
    RealtimePacer(v).run(lambda: False, max_ticks=3)
    assert seen == [1, 1, 1]
    assert prctl(get_timer_slack_ns, 0, 0, 0, 0) == before


@pytest.mark.serial
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO is a Linux scheduling policy")
def test_the_real_time_pacer_runs_under_sched_fifo_when_asked_and_permitted(caplog):
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    v = Vehicle()
    seen = []
    v.add_task(v.tick_hz, lambda _t: seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)))
    pacer = RealtimePacer(v, rt_priority=12)
    with caplog.at_level(logging.WARNING, logger="firmware_sim.pacing"):
        pacer.run(lambda: False, max_ticks=3)
    assert v.tick_index == 3
    if pacer.rt_priority_granted:
        assert seen == [(os.SCHED_FIFO, 12)] * 3
    else:       # no right to it: the loop flies on at normal priority, and says so
        assert seen == [before] * 3 and "refused" in caplog.text
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


@pytest.mark.parametrize("priority", [-1, 100])
def test_real_time_priorities_outside_sched_fifo_are_refused(priority):
    with pytest.raises(ValueError, match="must be 0"):
        RealtimePacer(Vehicle(), rt_priority=priority)
    with pytest.raises(ValueError, match="must be 0"):
        with realtime_priority(priority):
            pass


def test_mav_sys_id_reads_the_vehicles_system_id():
    # PX4 SITL's rcS sets MAV_SYS_ID to instance + 1 at each start; clients read it (MAVSDK's
    # get_param_int("MAV_SYS_ID") timed out when it was missing).
    vehicle = Vehicle(ParameterTable({"MAV_SYS_ID": 3}), system_id=7)
    assert (vehicle.params["MAV_SYS_ID"], vehicle.params["MAV_COMP_ID"]) == (7, 1)
