"""The failsafes and the battery through the vehicle's Python API, in lockstep, against PX4's rules
(docs/px4_behaviour.md sections 4 and 5): which trigger acts, with which action, when, saying what,
and what ends it; the pack's physics and PX4 SITL's simulated battery."""

import math

import numpy as np
import pytest

from firmware_sim.api import EventKind, FailsafeAction, FailsafeCause, FlightMode, ManualControl, PositionSetpoint
from firmware_sim.battery import OCV_CELL_V, open_circuit_voltage_V, terminal
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.geofence import Breach
from firmware_sim.mission import AltitudeReference, FenceCircle, FenceVertex, GlobalPosition, PlanKind
from firmware_sim.pacing import run_lockstep, run_until
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle

ALL = (True, True, True)
LAT0, LON0 = 47.397742, 8.545594


def texts(v):
    return [e.text for e in v.events]


def airborne(altitude_m=3.0, gcs=False, **params):
    """Hovering in HOLD; with gcs, a ground station's heartbeats at 10 Hz until `v.gcs_on[0]` is False."""
    v = Vehicle(ParameterTable(params))
    v.gcs_on = [gcs]
    v.add_task(10, lambda _t: v.gcs_heartbeat() if v.gcs_on[0] else None)
    run_lockstep(v, 0.2)
    assert v.arm().accepted and v.takeoff(altitude_m).accepted
    assert run_until(v, lambda: v.mode is FlightMode.HOLD and v.commander.reference.is_settled(v.time_us * 1e-6),
                     20.0)                # Hold from NAV_MC_ALT_RAD below, then at the altitude
    return v


def offboard(v, target_W_m):
    """OFFBOARD, streaming a position setpoint at 20 Hz until v.streaming[0] is False."""
    v.streaming = [True]
    sp = PositionSetpoint(position_W_m=np.array(target_W_m, dtype=float), position_valid=ALL)
    v.add_task(20, lambda _t: v.set_position_setpoint(sp) if v.streaming[0] else None)
    run_lockstep(v, 0.2)
    assert v.set_mode(FlightMode.OFFBOARD).accepted


@pytest.mark.parametrize("action, mode", [(0, FlightMode.HOLD), (3, FlightMode.RTL), (4, FlightMode.LAND),
                                          (5, FlightMode.HOLD)])
def test_offboard_loss_takes_com_obl_rc_act_at_once(action, mode):
    v = airborne(COM_OBL_RC_ACT=action)
    offboard(v, (1.0, 0.0, 3.0))
    run_lockstep(v, 1.0)
    v.streaming[0] = False
    t_lost = v.time_us * 1e-6
    assert run_until(v, lambda: v.mode is not FlightMode.OFFBOARD, 3.0)
    assert v.time_us * 1e-6 - t_lost == pytest.approx(v.params["COM_OF_LOSS_T"], abs=0.05)   # no Hold delay
    assert v.mode is mode and v.failsafe and v.failsafe_cause[0] is FailsafeCause.OFFBOARD_LOSS
    assert v.state["navigator"]["failsafe_cause"] == list(FailsafeCause).index(FailsafeCause.OFFBOARD_LOSS)
    assert v.state["status"]["failsafe"] == 1                        # HEARTBEAT: MAV_STATE_CRITICAL
    assert any(t.startswith("Offboard setpoints lost for 1 s: ") for t in texts(v))


def test_offboard_loss_with_sticks_falls_back_to_position_mode():
    v = airborne(COM_RC_LOSS_T=1.0)
    v.add_task(50, lambda _t: v.manual_control(ManualControl()))
    offboard(v, (1.0, 0.0, 3.0))
    run_lockstep(v, 1.0)
    v.streaming[0] = False
    assert run_until(v, lambda: v.mode is FlightMode.POSITION, 2.0)
    assert v.failsafe_cause == (FailsafeCause.OFFBOARD_LOSS, FailsafeAction.POSITION)


def test_gcs_loss_holds_then_takes_nav_dll_act_and_a_new_mode_ends_it():
    v = airborne(gcs=True, NAV_DLL_ACT=3, COM_DL_LOSS_T=5)
    v.gcs_on[0] = False
    t_stop = v.time_us * 1e-6
    assert run_until(v, lambda: "Connection to ground station lost" in texts(v), 15.0)
    assert v.time_us * 1e-6 - t_stop == pytest.approx(2.5 + 5.0, abs=0.15)   # present 2.5 s, then COM_DL_LOSS_T
    assert v.mode is FlightMode.HOLD and v.failsafe
    assert "Failsafe activated: entering Hold for 5 seconds (GCS connection lost: then Land)" in texts(v)
    assert run_until(v, lambda: v.mode is FlightMode.LAND, 5.1)               # after COM_FAIL_ACT_T
    assert v.set_mode(FlightMode.HOLD).accepted                               # the pilot takes over ...
    run_lockstep(v, 0.05)
    assert not v.failsafe                                                     # ... at the next check
    run_lockstep(v, 3.0)
    assert v.mode is FlightMode.HOLD and v.in_air                             # and it does not come back
    v.gcs_on[0] = True
    run_lockstep(v, 0.5)
    assert "GCS connection regained" in texts(v)


def test_asking_for_the_mode_flown_during_the_hold_delay_takes_over_as_any_mode_request():
    v = airborne(gcs=True, NAV_DLL_ACT=3, COM_DL_LOSS_T=5)
    v.gcs_on[0] = False
    assert run_until(v, lambda: v.failsafe, 15.0) and v.mode is FlightMode.HOLD        # the Hold delay
    assert v.set_mode(FlightMode.HOLD).accepted                                         # PX4: a user takeover
    run_lockstep(v, v.params["COM_FAIL_ACT_T"] + 2.0)
    assert v.mode is FlightMode.HOLD and not v.failsafe and v.in_air
    w = airborne(gcs=True, NAV_DLL_ACT=3, COM_DL_LOSS_T=5, COM_FAIL_ACT_T=0)           # Land at once
    w.gcs_on[0] = False
    assert run_until(w, lambda: w.failsafe, 15.0) and w.mode is FlightMode.LAND
    assert w.land().accepted and not w.failsafe                                          # NAV_LAND: the same


def test_gcs_loss_is_ignored_in_excepted_modes_and_blocks_arming_without_a_gcs():
    v = Vehicle(ParameterTable({"NAV_DLL_ACT": 2}))
    result = v.arm()
    assert not result.accepted and result.reason == "Arming denied: Preflight Fail: No connection to the GCS"
    v = airborne(gcs=True, NAV_DLL_ACT=2, COM_DL_LOSS_T=5, COM_DLL_EXCEPT=2)     # bit 1: Hold, RTL, Land, ...
    v.gcs_on[0] = False
    run_lockstep(v, 12.0)
    assert "Connection to ground station lost" in texts(v) and v.mode is FlightMode.HOLD and not v.failsafe


def test_manual_control_loss_takes_nav_rcl_act_only_after_sticks_were_there():
    v = airborne()                                    # no sticks since arming: their absence is no loss
    run_lockstep(v, 3.0)
    assert not v.failsafe and "Manual control lost" not in texts(v)
    v = airborne(NAV_RCL_ACT=2, COM_FAIL_ACT_T=0)
    sticks = [True]
    v.add_task(50, lambda _t: v.manual_control(ManualControl()) if sticks[0] else None)
    run_lockstep(v, 0.2)
    assert v.set_mode(FlightMode.POSITION).accepted
    run_lockstep(v, 1.0)
    sticks[0] = False
    assert run_until(v, lambda: v.mode is FlightMode.RTL, 1.0)                  # COM_RC_LOSS_T, no delay
    assert "Manual control lost" in texts(v)
    assert "Failsafe activated (manual control lost: switching to Return)" in texts(v)
    sticks[0] = True
    run_lockstep(v, 0.2)
    assert any(t.startswith("Manual control regained after") for t in texts(v))


def global_at(north_m, east_m):
    lat, lon = geodetic_from_local(LAT0, LON0, north_m, -east_m)
    return GlobalPosition(lat, lon, 0.0, AltitudeReference.AMSL)


@pytest.mark.parametrize("name, zones, breach_north_m", [
    ("inclusion polygon", [FenceVertex(position=global_at(n, e), inclusion=True, vertex_count=4)
                           for n, e in ((8, -8), (8, 8), (-8, 8), (-8, -8))], 8.0),
    ("exclusion circle", [FenceCircle(position=global_at(12, 0), inclusion=False, radius_m=3.0)], 9.0),
    ("inclusion circle", [FenceCircle(position=global_at(0, 0), inclusion=True, radius_m=6.0)], 6.0),
])
def test_a_fence_breach_takes_gf_action(name, zones, breach_north_m):
    v = airborne(GF_ACTION=5, MPC_XY_VEL_MAX=1.0, SIM_EST_TRUTH=1)        # Land; the breach to centimetres
    v.plans.replace(PlanKind.FENCE, zones)
    offboard(v, (20.0, 0.0, 3.0))
    assert run_until(v, lambda: v.mode is not FlightMode.OFFBOARD, 30.0)
    assert v.mode is FlightMode.HOLD and v.failsafe_cause == (FailsafeCause.GEOFENCE, FailsafeAction.HOLD)
    assert v.state["truth"]["p_W_m"][0] == pytest.approx(breach_north_m, abs=0.05), name
    assert "Geofence: approaching or outside geofence" in texts(v)
    assert run_until(v, lambda: v.mode is FlightMode.LAND, 5.1)          # after the Hold delay
    assert run_until(v, lambda: not v.armed, 20.0)
    assert v.state["truth"]["p_W_m"][0] < breach_north_m + 1.0            # braked within a metre at 1 m/s


def test_a_new_fence_drops_the_zones_home_or_the_flying_vehicle_breaks_as_px4():
    v = Vehicle(ParameterTable({"SIM_EST_TRUTH": 1}))
    keep, around_home = (FenceCircle(position=global_at(0, 0), inclusion=True, radius_m=60.0),
                         FenceCircle(position=global_at(0, 0), inclusion=False, radius_m=5.0))
    v.plans.replace(PlanKind.FENCE, [keep, around_home])
    run_lockstep(v, 0.2)
    assert "Geofence invalid, doesn't contain Home position" in texts(v)
    assert v.arm().accepted                           # the exclusion around home is gone: home is inside the fence
    assert v.takeoff(3.0).accepted and run_until(v, lambda: v.mode is FlightMode.HOLD, 20.0)
    offboard(v, (20.0, 0.0, 3.0))
    assert run_until(v, lambda: abs(v.state["truth"]["p_W_m"][0] - 20.0) < 0.1, 30.0)
    around_vehicle = FenceCircle(position=global_at(20, 0), inclusion=False, radius_m=5.0)
    v.plans.replace(PlanKind.FENCE, [keep, around_vehicle])
    run_lockstep(v, 1.0)
    assert "Geofence invalid, doesn't contain current vehicle position" in texts(v)
    assert v.mode is FlightMode.OFFBOARD and not v.failsafe          # kept out of a zone it was in: no breach
    assert v.plans.fence_zones()[1] == (keep, around_vehicle)         # the plan keeps every item, as PX4's
    v.set_parameter("GF_ACTION", 0)                                  # no action: PX4 checks only home
    v.plans.replace(PlanKind.FENCE, [around_vehicle])
    run_lockstep(v, 0.2)
    assert texts(v).count("Geofence invalid, doesn't contain current vehicle position") == 1
    assert v.navigator.breach(v.state["estimate"]["p_W_m"]) is not Breach.NONE


def test_gf_max_hor_dist_and_gf_predict_and_a_warning_only():
    v = airborne(GF_ACTION=1, GF_MAX_VER_DIST=5.0)                       # a warning: said, nothing done
    assert v.reposition(math.nan, math.nan, 5.5).accepted and "Reposition is outside geofence" in texts(v)
    offboard(v, (0.0, 0.0, 7.0))
    assert run_until(v, lambda: "Geofence: exceeding maximum altitude above Home" in texts(v), 10.0)
    assert v.mode is FlightMode.OFFBOARD and not v.failsafe
    stops = []
    for predict in (0, 1):
        v = airborne(GF_ACTION=2, GF_MAX_HOR_DIST=10.0, GF_PREDICT=predict, MPC_XY_VEL_MAX=3.0)
        offboard(v, (30.0, 0.0, 3.0))
        assert run_until(v, lambda: v.mode is FlightMode.HOLD, 30.0)
        assert "Geofence: exceeding maximum distance to Home" in texts(v)
        run_lockstep(v, 5.0)
        stops.append(v.state["truth"]["p_W_m"][0])
    assert stops[1] < 10.5 < stops[0]                                    # predicted: it stops at the fence


def test_a_battery_warning_worse_than_at_arming_takes_com_low_bat_act():
    v = airborne(SIM_BAT_DRAIN=20.0, SIM_BAT_MIN_PCT=0.0, COM_LOW_BAT_ACT=2)   # Land at critical
    assert run_until(v, lambda: "Low battery" in texts(v), 30.0)
    assert not v.failsafe                                                # low only warns
    assert run_until(v, lambda: "Critical battery" in texts(v), 5.0)
    assert v.failsafe_cause == (FailsafeCause.BATTERY_CRITICAL, FailsafeAction.HOLD)
    assert run_until(v, lambda: v.mode is FlightMode.LAND, 5.1)
    assert run_until(v, lambda: not v.armed, 20.0)


def test_a_battery_read_empty_takes_com_low_bat_act_at_its_emergency():
    v = airborne(COM_LOW_BAT_ACT=3)                                      # Return at critical, Land at emergency
    assert v.inject_fault("battery_empty", 0).accepted
    assert run_until(v, lambda: "Emergency battery level" in texts(v), 2.0)
    b = v.state["battery"]
    assert b["remaining"] == 0.0 and b["voltage_V"] == pytest.approx(4 * v.params["BAT1_V_EMPTY"])
    assert run_until(v, lambda: v.mode is FlightMode.LAND, 10.0)
    assert v.inject_fault("battery_ok", 0).accepted
    run_lockstep(v, 0.5)
    assert v.state["battery"]["remaining"] > 0.9 and v.faults == ()


def test_a_critical_battery_refuses_arming():
    v = airborne(BAT1_CAPACITY=20.0, COM_LOW_BAT_ACT=0)                  # a small pack, warnings only
    assert run_until(v, lambda: "Critical battery" in texts(v), 30.0)
    assert not v.failsafe and v.mode is FlightMode.HOLD
    v.land()
    assert run_until(v, lambda: not v.armed, 20.0)
    result = v.arm()
    assert not result.accepted and result.reason in ("Arming denied: Critical battery",
                                                     "Arming denied: Emergency battery level")


def test_the_pack_is_drained_by_the_motors_power():
    v = airborne()
    b0 = v.state["battery"].copy()
    run_lockstep(v, 30.0)
    b = v.state["battery"]
    k_m = v.params["VEH_KM"]
    mechanical_W = sum(k_m * abs(w) ** 3 for w in v.state["esc"]["speed_radps"])
    power_W = mechanical_W / v.params["SIM_MOTOR_EFF"] + v.params["SIM_AVIONICS_W"]
    # P = V I, at the monitor's last sample (at most 1 / BATTERY_MAX_HZ ago: the speeds have moved on)
    assert b["voltage_V"] * b["current_A"] == pytest.approx(power_W, rel=1e-2)
    assert 60.0 < power_W < 80.0                                           # hovering: 4 x 11.6 W / 0.7 + 5 W
    assert b["remaining"] < b0["remaining"] and b["voltage_V"] < b0["voltage_V"]
    drawn_mAh = b["discharged_mAh"] - b0["discharged_mAh"]
    assert drawn_mAh == pytest.approx(b["current_A"] * 30.0 / 3.6, rel=0.02)
    assert b["remaining"] == pytest.approx(1.0 - b["discharged_mAh"] / v.params["BAT1_CAPACITY"])
    # The sag: the open-circuit voltage less I R.
    ocv = open_circuit_voltage_V(b["remaining"], 4, v.params["BAT1_V_EMPTY"], v.params["BAT1_V_CHARGED"])
    assert ocv - b["voltage_V"] == pytest.approx(b["current_A"] * v.params["BAT1_R_INTERNAL"], rel=1e-2)


def test_the_open_circuit_voltage_and_the_terminal_are_what_they_say():
    assert open_circuit_voltage_V(1.0, 4, 3.6, 4.05) == pytest.approx(16.2)
    assert open_circuit_voltage_V(0.0, 4, 3.6, 4.05) == pytest.approx(14.4)
    half = (OCV_CELL_V[5] - OCV_CELL_V[0]) / (OCV_CELL_V[-1] - OCV_CELL_V[0])
    assert open_circuit_voltage_V(0.5, 1, 3.6, 4.05) == pytest.approx(3.6 + 0.45 * half)
    voltage, current = terminal(16.0, 80.0, 0.05)
    assert voltage * current == pytest.approx(80.0) and voltage == pytest.approx(16.0 - 0.05 * current)
    assert terminal(16.0, 1e6, 0.05)[0] == pytest.approx(8.0)             # beyond its most: half the voltage


def test_px4_sitl_battery_drains_armed_to_its_floor_and_is_full_disarmed():
    v = airborne(SIM_BAT_DRAIN=60.0)                                    # the floor: SIM_BAT_MIN_PCT 50 %
    run_lockstep(v, 40.0)
    b = v.state["battery"]
    assert b["remaining"] == pytest.approx(0.5) and b["current_A"] == -1.0
    assert b["voltage_V"] == pytest.approx(4 * (3.6 + 0.5 * 0.45))       # linear in the charge, 4 cells
    v.land()
    assert run_until(v, lambda: not v.armed, 30.0)
    run_lockstep(v, 0.1)
    assert v.state["battery"]["remaining"] == 1.0


def test_no_battery_when_the_simulator_is_off():
    v = Vehicle(ParameterTable({"SIM_BAT_ENABLE": 0}))
    run_lockstep(v, 0.1)
    assert v.state["battery"]["connected"] == 0


@pytest.mark.parametrize("action, mode", [(1, FlightMode.HOLD), (3, FlightMode.RTL)])
def test_an_actuator_failures_action_comes_before_the_navigators_failsafes(action, mode):
    v = airborne(5.0, COM_ACT_FAIL_ACT=action, GF_ACTION=2)           # a breach: Hold
    v.inject_fault("motor_stop", 3)
    run_lockstep(v, 1.0)
    assert any("Rotor 4 failed" in t for t in texts(v)) and v.mode is mode
    v.set_parameter("GF_MAX_VER_DIST", 2.0)                           # 5 m up: outside at once
    breached_at = len(v.events)
    run_lockstep(v, 2.0 * v.params["COM_FAIL_ACT_T"])
    assert "geofence breached: no Hold, the vehicle's failure decides" in texts(v)
    later = list(v.events)[breached_at:]
    armed = later[:next((i for i, e in enumerate(later) if e.kind is EventKind.DISARMED), len(later))]
    assert not [e.text for e in armed if e.kind is EventKind.MODE_CHANGED]       # the failure's mode, to the end
    assert not v.commander.crashed and v.failsafe_cause[0] is FailsafeCause.NONE


def test_a_crashed_vehicle_is_not_sent_home_by_a_later_failsafe():
    v = airborne(5.0, gcs=True, NAV_DLL_ACT=2, COM_DL_LOSS_T=5)       # GCS loss: Return
    v.inject_fault("motor_stop", 3)
    v.inject_fault("motor_stop", 0)                                   # two rotors out: it falls
    assert run_until(v, lambda: v.commander.crashed, 10.0)
    crashed_at = len(v.events)
    v.gcs_on[0] = False
    run_lockstep(v, 15.0)                                             # far past COM_DL_LOSS_T
    later = [e.text for e in list(v.events)[crashed_at:]]
    assert "Connection to ground station lost" in later
    assert not any(t.startswith("Failsafe activated") for t in later), later
    assert v.mode is not FlightMode.RTL and not v.armed and v.state["status"]["crashed"] == 1
    assert not v.arm().accepted


def test_gf_source_1_checks_the_fence_on_the_gps_fix():
    v = airborne(GF_ACTION=2, GF_MAX_HOR_DIST=8.0, GF_SOURCE=1, MPC_XY_VEL_MAX=1.0)  # Hold
    offboard(v, (20.0, 0.0, 3.0))
    assert run_until(v, lambda: v.mode is not FlightMode.OFFBOARD, 30.0)
    assert v.failsafe_cause == (FailsafeCause.GEOFENCE, FailsafeAction.HOLD)
    gps_m = math.hypot(*v.state["sensors"]["gps"]["p_W_m"][:2])
    assert 8.0 <= gps_m < 8.0 + 0.5                                  # the fix that crossed: 8 Hz at 1 m/s, noisy
