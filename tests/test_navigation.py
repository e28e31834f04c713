"""The navigator through the vehicle's Python API, in lockstep: missions item by item, RTL, home,
reposition and speeds, orbit, landings, and the sticks of POSCTL and ALTCTL, against PX4's rules
(docs/px4_behaviour.md sections 2, 3 and 6)."""

import math

import numpy as np
import pytest

from controller.rotations import quat_to_rot
from firmware_sim.api import EventKind, FlightMode, LandedState, ManualControl, Outcome
from firmware_sim.commander import Phase
from firmware_sim.geodesy import geodetic_from_local
from firmware_sim.manual import deadzone, expo, jerk_limited
from firmware_sim.mission import (AltitudeReference, BodyTilt, ChangeSpeed, Delay, GlobalPosition, Jump, Land,
                                  LocalPosition, LoiterTime, PlanKind, RallyPoint, SpeedType, Takeoff, Waypoint,
                                  FenceCircle)
from firmware_sim.offboard import along_line
from firmware_sim.pacing import run_lockstep, run_until
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle


def here(x, y, z):
    return LocalPosition((float(x), float(y), float(z)))


def texts(v):
    return [e.text for e in v.events]


class Recorder:
    """What a test looks at, sampled after every commander step: mission items reached (in order,
    with the time), the truth, the reference."""

    def __init__(self, v):
        self.v, self.reached, self.samples, self.attitudes = v, [], [], []
        v.add_task(50, self.sample)

    def sample(self, time_us):
        s = self.v.state
        if self.v.plans.last_reached >= 0 and (not self.reached or self.reached[-1][1] != self.v.plans.last_reached):
            self.reached.append((time_us * 1e-6, self.v.plans.last_reached))
        self.samples.append((time_us * 1e-6, s["truth"]["p_W_m"].copy(), s["truth"]["v_W_mps"].copy(),
                             s["reference"]["v_W_mps"].copy(), s["truth"]["q_WB"].copy(), self.v.mode))
        self.attitudes.append((time_us * 1e-6, s["reference"]["R_WD"].copy()))

    def max_ref_speed(self, t0=0.0, t1=math.inf, horizontal=True):
        return max(math.hypot(*(r[:2] if horizontal else r[2:])) for t, _p, _v, r, _q, _m in self.samples
                   if t0 <= t <= t1)


def vehicle(**params):
    """A vehicle flying on the true state (SIM_EST_TRUTH): these tests hold the navigator's moves to
    centimetres, far inside the estimate's GPS-level error."""
    return Vehicle(ParameterTable({"SIM_EST_TRUTH": 1, **params}))


def airborne(altitude_m=3.0, **params):
    v = vehicle(**params)
    assert v.arm().accepted and v.takeoff(altitude_m).accepted
    assert run_until(v, lambda: v.mode is FlightMode.HOLD and v.commander.reference.is_settled(v.time_us * 1e-6),
                     20.0)                # Hold from NAV_MC_ALT_RAD below, then at the altitude
    return v


def test_a_mission_flies_its_items_in_order_and_survives_a_mode_switch():
    v = vehicle()
    items = [Takeoff(position=here(0, 0, 3)), Waypoint(position=here(5, 0, 3)),
             BodyTilt(roll_rad=0.3, pitch_rad=0.0), Waypoint(position=here(5, 5, 3), hold_s=1.0),
             Jump(target_seq=1, repeat_count=1),
             ChangeSpeed(speed_type=SpeedType.GROUND, speed_mps=1.0), LoiterTime(position=here(0, 5, 3), time_s=2.0),
             Delay(delay_s=1.5), Land(position=here(0, 0, 0))]
    v.plans.replace(PlanKind.MISSION, items)
    rec = Recorder(v)
    assert v.set_mode(FlightMode.MISSION).accepted and v.arm().accepted        # disarmed switch, then arm: off
    assert run_until(v, lambda: v.plans.last_reached == 1, 30.0)
    current = v.plans.current_seq
    assert v.set_mode(FlightMode.HOLD).accepted                                # paused ...
    run_lockstep(v, 2.0)
    assert v.plans.current_seq == current and v.plans.last_reached == 1
    assert v.set_mode(FlightMode.MISSION).accepted                             # ... and resumed at that item
    assert run_until(v, lambda: not v.armed, 120.0)
    # The jump flies 1..3 twice (repeat count 1); the jump itself is never "reached".
    assert [seq for _t, seq in rec.reached] == [0, 1, 2, 3, 1, 2, 3, 5, 6, 7, 8]
    times = dict((seq, t) for t, seq in rec.reached)                           # the last time each was reached
    assert times[7] - times[6] >= 1.5                                           # NAV_DELAY held its 1.5 s
    assert v.plans.finished and "Mission finished, landed" in texts(v) and v.mode is FlightMode.MISSION
    assert np.linalg.norm(v.state["truth"]["p_W_m"][:2]) < 0.1
    # After the BodyTilt the position items hold 0.3 rad of roll (here at the loiter's end, turned to face
    # it; the paper's attitude gains are slow for PX4's 3 m/s^2: the body within 0.1 rad of it); the leg to
    # (0, 5) at ChangeSpeed's 1 m/s.
    R_WD = next(R for t, R in rec.attitudes if t >= times[6])
    assert math.atan2(R_WD[2, 1], R_WD[2, 2]) == pytest.approx(0.3, abs=1e-6)   # R = Rz(heading) Rx(roll)
    assert math.cos(math.atan2(R_WD[1, 0], R_WD[0, 0])) == pytest.approx(-1.0, abs=1e-9)   # facing (0, 5) from (5, 5)
    R = quat_to_rot(next(q for t, _p, _v, _r, q, _m in rec.samples if t >= times[6]))
    assert math.atan2(R[2, 1], R[2, 2]) == pytest.approx(0.3, abs=0.1)
    assert rec.max_ref_speed(times[5], times[6]) == pytest.approx(1.0, abs=1e-3)


def test_a_touchdown_short_of_an_item_stays_landed_and_armed_as_px4():
    v = vehicle()
    v.plans.replace(PlanKind.MISSION, [Takeoff(position=here(0, 0, 3)), Waypoint(position=here(0, 0, -1)),
                                       Waypoint(position=here(0, 0, 3))])
    assert v.set_mode(FlightMode.MISSION).accepted and v.arm().accepted
    assert run_until(v, lambda: "Landed" in texts(v), 30.0)          # reaching for a waypoint below the ground
    run_lockstep(v, 3.0 * v.params["COM_DISARM_LAND"])
    # No take-off again towards the same item, and no auto-disarm while the mission is in progress.
    assert v.armed and v.mode is FlightMode.MISSION and v.plans.current_seq == 1
    assert texts(v).count("Executing Mission") == 1 and not v.commander.crashed
    v.plans.set_current(2)                                             # another item: off again
    assert run_until(v, lambda: v.plans.last_reached == 2, 30.0)
    assert v.state["truth"]["p_W_m"][2] > 2.0


def test_the_landed_state_telemetry_reports_is_px4s():
    v = vehicle()
    v.plans.replace(PlanKind.MISSION, [Takeoff(position=here(0, 0, 3)), Waypoint(position=here(3, 0, 3))])
    seen = []                     # (what the status record says, the phase), as EXTENDED_SYS_STATE reads it
    v.add_task(50, lambda _t: seen.append((LandedState(int(v.state["status"]["landed_state"])), v.commander.phase)))
    assert v.set_mode(FlightMode.MISSION).accepted and v.arm().accepted
    assert run_until(v, lambda: v.plans.last_reached == 1, 40.0)
    assert v.set_mode(FlightMode.RTL).accepted
    assert run_until(v, lambda: not v.armed, 60.0)
    assert all(state is LandedState.ON_GROUND for state, phase in seen if phase is not Phase.FLYING)  # spin-up too
    changes = [state for k, (state, _phase) in enumerate(seen) if k == 0 or state is not seen[k - 1][0]]
    # the mission's take-off item, the leg, RTL's descent (its return at altitude is IN_AIR), the ground
    assert changes == [LandedState.ON_GROUND, LandedState.TAKEOFF, LandedState.IN_AIR, LandedState.LANDING,
                       LandedState.ON_GROUND]


def test_a_waypoint_is_reached_within_its_radius_and_yaw_then_after_its_hold():
    lat, lon = geodetic_from_local(47.397742, 8.545594, 12.0, 0.0)
    v = vehicle()
    v.plans.replace(PlanKind.MISSION, [Waypoint(position=GlobalPosition(lat, lon, 6.0, AltitudeReference.HOME),
                                                acceptance_radius_m=3.0, yaw_rad=math.radians(90.0), hold_s=2.0)])
    rec = Recorder(v)
    assert v.start_mission().accepted and v.armed                               # MISSION_START arms too
    assert run_until(v, lambda: v.plans.finished, 60.0)
    assert "Climb to 6.0 meters above home" in texts(v)                       # from the ground: a climb first
    t_reached = rec.reached[0][0]
    arrived = next(t for t, p, *_ in rec.samples if math.hypot(p[0] - 12.0, p[1]) <= 3.0 and abs(p[2] - 6) <= 0.8)
    assert t_reached >= arrived + 2.0                                           # the hold after the yaw
    assert run_until(v, lambda: v.mode is FlightMode.HOLD, 1.0)                 # "Mission finished, loitering"
    assert "Mission finished, loitering" in texts(v)
    assert v.navigator.heading_rad == pytest.approx(math.radians(90.0), abs=0.01)


@pytest.mark.parametrize("z, repeat, reached", [
    (3.5, 2, [0, 1, 0, 1, 0, 1, 3]),       # new items: both of their jumps, from the flagged item
    (3.0, 1, [0, 1, 3])])                  # the same: kept, with what was reached (0) and the jump taken
def test_a_new_mission_counts_its_jumps_from_zero_and_the_same_one_again_keeps_them(z, repeat, reached):
    v = airborne(3.0)
    rec = Recorder(v)
    def loop(z, repeat):
        return [Waypoint(position=here(5, 0, z)), Waypoint(position=here(0, 0, z)),
                Jump(target_seq=0, repeat_count=repeat), Waypoint(position=here(0, 5, z))]
    v.plans.replace(PlanKind.MISSION, loop(3.0, 1))
    assert v.set_mode(FlightMode.MISSION).accepted
    assert run_until(v, lambda: [seq for _, seq in rec.reached] == [0, 1, 0], 60.0)       # jumped once
    assert v.set_mode(FlightMode.HOLD).accepted
    v.plans.replace(PlanKind.MISSION, loop(z, repeat), current_seq=0)   # its DO_JUMP at the same seq
    rec.reached.clear()
    assert v.set_mode(FlightMode.MISSION).accepted
    assert run_until(v, lambda: v.plans.finished, 120.0)
    assert [seq for _, seq in rec.reached] == reached


def test_missions_px4_would_not_fly_are_refused_with_its_texts():
    v = vehicle()
    assert v.start_mission().reason == "Mission start denied! No valid mission" and not v.armed
    assert v.set_mode(FlightMode.MISSION).accepted                  # disarmed: any mode, as PX4 ...
    assert v.arm().reason == "Arming denied: Mission mode not available: no valid mission"   # ... not armed in it
    assert v.state["status"]["prearm_ok"] == 0
    v.plans.replace(PlanKind.MISSION, [Land(position=here(0, 0, 0))])
    assert not v.arm().accepted and "Mission rejected: starts with landing" in texts(v)
    v.plans.replace(PlanKind.MISSION, [Waypoint(position=here(1, 0, 2)), Takeoff(position=here(0, 0, 3))])
    assert not v.arm().accepted
    assert "Mission rejected: takeoff not first waypoint item" in texts(v)
    lat, lon = geodetic_from_local(47.397742, 8.545594, 0.0, 0.0)
    v.plans.replace(PlanKind.FENCE, [FenceCircle(position=GlobalPosition(lat, lon, 0.0, AltitudeReference.AMSL),
                                                 inclusion=True, radius_m=20.0)])
    v.plans.replace(PlanKind.MISSION, [Waypoint(position=here(10, 0, 2)), Waypoint(position=here(30, 0, 2))])
    assert not v.arm().accepted and "Geofence violation for waypoint 1" in texts(v)
    v.plans.clear(PlanKind.FENCE)
    assert v.arm().accepted                                         # the same mission, now feasible


def test_in_the_air_a_mode_that_cannot_run_is_refused():
    v = vehicle()
    assert v.arm().accepted and v.takeoff(2.0).accepted
    assert run_until(v, lambda: v.mode is FlightMode.HOLD, 15.0)
    result = v.set_mode(FlightMode.MISSION)
    assert result.outcome is Outcome.TEMPORARILY_REJECTED
    assert result.reason == "Switching to Mission is currently not available: no valid mission"
    assert v.set_mode(FlightMode.POSITION).reason.startswith("Switching to Position is currently not available")
    assert v.mode is FlightMode.HOLD


def test_rtl_climbs_to_the_return_altitude_returns_at_cruise_speed_and_lands_at_home():
    v = airborne(5.0)
    assert v.reposition(30.0, 0.0, math.nan).accepted
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 30.0)
    rec = Recorder(v)
    assert v.set_mode(FlightMode.RTL).accepted
    assert run_until(v, lambda: not v.armed, 120.0)
    # Home AMSL + RTL_RETURN_ALT, rounded up: home is where the vehicle was at arming, a few micrometres
    # above 488 m once the spinning rotors unload the landing gear's springs.
    home_amsl_m = v.params["SIM_HOME_ALT"] + v.state["navigator"]["home_p_W_m"][2]
    assert f"RTL: start return at {math.ceil(home_amsl_m + 30.0)} m (30 m above destination)" in texts(v)
    assert "RTL: land at destination" in texts(v)
    assert max(p[2] for _t, p, *_ in rec.samples) == pytest.approx(30.0, abs=0.05)
    assert rec.max_ref_speed() == pytest.approx(5.0, abs=1e-6)                      # MPC_XY_CRUISE
    assert rec.max_ref_speed(horizontal=False) == pytest.approx(3.0, abs=1e-6)      # climb: MPC_Z_V_AUTO_UP
    # The landing: MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, MPC_LAND_SPEED below MPC_LAND_ALT2.
    descent = [(p[2], -r[2]) for _t, p, _v, r, _q, m in rec.samples if r[2] < 0 and m is FlightMode.RTL]
    assert max(speed for z, speed in descent if z > 12.0) == pytest.approx(1.5, abs=0.02)
    assert max(speed for z, speed in descent if 0.5 < z < 4.5) == pytest.approx(0.7, abs=0.02)
    assert np.linalg.norm(v.state["truth"]["p_W_m"]) < 0.05


def test_rtl_waits_at_rtl_descend_alt_for_rtl_land_delay_or_loiters_there():
    v = airborne(8.0, RTL_RETURN_ALT=8.0, RTL_DESCEND_ALT=4.0, RTL_LAND_DELAY=3.0)
    assert v.reposition(15.0, 0.0, math.nan).accepted
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 30.0)
    rec = Recorder(v)
    v.set_mode(FlightMode.RTL)
    assert run_until(v, lambda: not v.armed, 90.0)
    at_4m = [t for t, p, *_ in rec.samples if abs(p[2] - 4.0) < 0.8 and np.linalg.norm(p[:2]) < 0.1]
    assert at_4m[-1] - at_4m[0] >= 3.0                         # within NAV_MC_ALT_RAD of it, RTL_LAND_DELAY
    v = airborne(3.0, RTL_DESCEND_ALT=2.0, RTL_LAND_DELAY=-1.0)
    v.set_mode(FlightMode.RTL)
    assert run_until(v, lambda: "RTL: completed, loitering" in texts(v), 30.0)
    run_lockstep(v, 10.0)
    assert v.in_air and v.state["truth"]["p_W_m"][2] == pytest.approx(2.0, abs=0.01)     # at RTL_DESCEND_ALT


def test_rtl_return_altitude_is_px4s_cone():
    v = vehicle()
    rtl, home = v.navigator.rtl, np.zeros(3)
    assert rtl.return_altitude_m(home, np.array([1.5, 0.0, 1.0])) == pytest.approx(3.0)    # within NAV_ACC_RAD: 2 d
    assert rtl.return_altitude_m(home, np.array([6.0, 0.0, 1.0])) == pytest.approx(6.0)    # under the 45 deg cone
    assert rtl.return_altitude_m(home, np.array([3.0, 0.0, 1.0])) == pytest.approx(4.0)    # at least 2 NAV_ACC_RAD
    assert rtl.return_altitude_m(home, np.array([50.0, 0.0, 1.0])) == pytest.approx(30.0)  # RTL_RETURN_ALT
    assert rtl.return_altitude_m(home, np.array([50.0, 0.0, 40.0])) == pytest.approx(40.0)  # never descends first
    v.set_parameter("RTL_CONE_ANG", 0)
    assert rtl.return_altitude_m(home, np.array([1.0, 0.0, 1.0])) == pytest.approx(30.0)


def test_rtl_goes_to_the_closest_rally_point():
    v = airborne(3.0, RTL_RETURN_ALT=5.0)
    lat, lon = geodetic_from_local(47.397742, 8.545594, 20.0, -5.0)
    v.plans.replace(PlanKind.RALLY, [RallyPoint(position=GlobalPosition(lat, lon, 488.0, AltitudeReference.AMSL))])
    assert v.reposition(18.0, 0.0, math.nan).accepted
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 30.0)
    v.set_mode(FlightMode.RTL)
    assert run_until(v, lambda: not v.armed, 60.0)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], (20.0, -5.0, 0.0), atol=0.05)


def test_rtl_ignores_a_rally_point_near_home_or_hardly_closer_than_home():
    v = airborne(3.0)
    rtl = v.navigator.rtl
    def rally(*points_W_m):
        v.plans.replace(PlanKind.RALLY, [RallyPoint(position=GlobalPosition(
            *geodetic_from_local(47.397742, 8.545594, x, y), 488.0, AltitudeReference.AMSL)) for x, y in points_W_m])
    assert v.reposition(20.0, 0.0, math.nan).accepted
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 30.0)
    rally((8.0, 0.0))                                            # 12 m closer, but within 10 m of home
    np.testing.assert_allclose(rtl.destination()[:2], (0.0, 0.0), atol=1e-9)
    rally((20.0, 19.0))                                          # 19 m from here: only 1 m closer than home
    np.testing.assert_allclose(rtl.destination()[:2], (0.0, 0.0), atol=1e-9)
    rally((11.0, 15.0), (20.0, 19.0))         # 17.5 m and 19 m from here: the first is 2 m closer than home
    np.testing.assert_allclose(rtl.destination()[:2], (11.0, 15.0), atol=1e-6)


def test_rtl_descend_alt_takes_px4s_range():
    assert ParameterTable({"RTL_DESCEND_ALT": 0.0})["RTL_DESCEND_ALT"] == 0.0     # rtl_params.c: @min 0


def test_home_is_set_at_arming_and_by_do_set_home():
    v = vehicle()
    nav = v.state["navigator"]
    lat, lon = geodetic_from_local(47.397742, 8.545594, 10.0, 5.0)
    assert v.set_home(lat, lon, 490.0, math.radians(30.0)).accepted
    np.testing.assert_allclose(nav["home_p_W_m"], (10.0, 5.0, 2.0), atol=1e-6)
    assert v.arm().accepted                                            # a manual home stays at arming
    np.testing.assert_allclose(nav["home_p_W_m"], (10.0, 5.0, 2.0), atol=1e-6)
    assert v.set_home().accepted                                       # "use current": here, and automatic again
    np.testing.assert_allclose(nav["home_p_W_m"], 0.0, atol=1e-9)
    assert v.set_home(lat, math.nan, 490.0).outcome is Outcome.DENIED
    v.set_parameter("COM_HOME_EN", 0)
    assert v.set_home().outcome is Outcome.DENIED


def test_home_follows_the_vehicle_landed_elsewhere_once_disarmed_as_px4s():
    v = airborne(3.0)
    nav = v.state["navigator"]
    at_arming = nav["home_p_W_m"].copy()
    assert v.reposition(6.0, 0.0, math.nan).accepted
    assert run_until(v, lambda: abs(v.state["truth"]["p_W_m"][0] - 6.0) < 0.05, 20.0)
    assert np.array_equal(nav["home_p_W_m"], at_arming)                          # armed: home stays
    assert v.land().accepted and run_until(v, lambda: not v.armed, 40.0)
    run_lockstep(v, 0.1)
    assert nav["home_p_W_m"][0] == pytest.approx(6.0, abs=0.1)                    # moved more than 1 m
    home = nav["home_p_W_m"].copy()
    run_lockstep(v, 2.0)
    assert np.array_equal(nav["home_p_W_m"], home)                               # and then stays


def test_reposition_flies_at_its_speed_and_a_speed_change_applies_to_the_move_under_way():
    v = airborne(3.0)
    rec = Recorder(v)
    assert v.reposition(80.0, 0.0, math.nan, speed_mps=2.0).accepted
    run_lockstep(v, 8.0)
    assert rec.max_ref_speed() == pytest.approx(2.0, abs=1e-6)
    # The cruising move changes speed as it goes, as PX4's flight task does: straight from the old
    # speed to the new one, no braking first, within MPC_ACC_HOR.
    for change, speed in ((lambda: v.change_speed(4.0).accepted, 4.0),              # DO_CHANGE_SPEED: at once
                          (lambda: v.set_parameter("MPC_XY_VEL_MAX", 3.0) == 3.0, 3.0)):   # the limit, under way too
        t_change, old_speed = v.time_us * 1e-6, math.hypot(*v.state["reference"]["v_W_mps"][:2])
        assert change()
        run_lockstep(v, 6.0)
        speeds = [math.hypot(*r[:2]) for t, _p, _v, r, _q, _m in rec.samples if t >= t_change]
        steps = np.diff(speeds) * np.sign(speed - old_speed)
        assert np.all(steps >= -1e-9), speeds
        assert speeds[-1] == pytest.approx(speed, abs=1e-6)
        assert max(np.abs(np.diff(speeds))) * 50 <= v.params["MPC_ACC_HOR"]
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 40.0)
    run_lockstep(v, 1.0)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], (80.0, 0.0, 3.0), atol=0.01)
    assert v.reposition(math.nan, math.nan, 8.0).accepted                # only an altitude: here, higher
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 30.0)
    run_lockstep(v, 1.0)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], (80.0, 0.0, 8.0), atol=0.01)



@pytest.mark.parametrize("change", ["DO_CHANGE_SPEED", "MPC_XY_VEL_MAX", "MPC_XY_CRUISE"])
def test_a_speed_change_while_the_move_slows_to_its_end_leaves_it_alone(change):
    """What a script does between two gotos (set the next leg's speed while the last one settles):
    the slowing down goes on as planned, not a brake and a new move of the last centimetres."""
    v = airborne(3.0)
    rec = Recorder(v)
    assert v.reposition(10.0, 0.0, math.nan, speed_mps=2.0).accepted
    ref = v.commander.reference
    below_mps = 1.0 if change == "MPC_XY_CRUISE" else 0.3
    assert run_until(v, lambda: ref.is_slowing_to_rest(v.time_us * 1e-6) and not ref.is_settled(v.time_us * 1e-6)
                     and math.hypot(*v.state["reference"]["v_W_mps"][:2]) < below_mps, 20.0)
    t_change = v.time_us * 1e-6
    if change == "DO_CHANGE_SPEED":
        assert v.change_speed(6.0).accepted
    elif change == "MPC_XY_VEL_MAX":
        assert v.set_parameter("MPC_XY_VEL_MAX", 2.5) == 2.5
    else:                                   # below the speed now, but not the move's own 2 m/s
        assert v.set_parameter("MPC_XY_CRUISE", 0.5) == 0.5
    assert run_until(v, lambda: ref.is_settled(v.time_us * 1e-6), 20.0)
    speeds = [math.hypot(*r[:2]) for t, _p, _v, r, _q, _m in rec.samples if t >= t_change]
    assert all(later <= earlier + 1e-9 for earlier, later in zip(speeds, speeds[1:])), speeds[:20]
    run_lockstep(v, 1.0)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], (10.0, 0.0, 3.0), atol=0.01)


def test_a_faster_speed_while_the_move_speeds_up_goes_on_to_it_without_a_dip():
    """MAVSDK's goto_location then set_current_speed: the second command lands while the move is
    still speeding up; PX4's flight task goes on accelerating to the new speed."""
    v = airborne(3.0)
    rec = Recorder(v)
    assert v.reposition(150.0, 0.0, math.nan).accepted                          # at MPC_XY_CRUISE, 5 m/s
    run_lockstep(v, 0.5)
    t_change = v.time_us * 1e-6
    assert v.change_speed(8.0).accepted
    run_lockstep(v, 8.0)
    speeds = [math.hypot(*r[:2]) for t, _p, _v, r, _q, _m in rec.samples if t >= t_change]
    assert np.all(np.diff(speeds) >= -1e-9), speeds
    assert speeds[-1] == pytest.approx(8.0, abs=1e-6)
    assert max(np.diff(speeds)) * 50 <= v.params["MPC_ACC_HOR"]
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 40.0)
    run_lockstep(v, 1.0)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], (150.0, 0.0, 3.0), atol=0.01)


def test_a_move_keeps_its_own_speeds_through_a_cruise_parameter_change():
    """PX4's triplet carries a reposition's speed and a takeoff's MPC_TKO_SPEED: a PARAM_SET of
    MPC_XY_CRUISE or MPC_Z_V_AUTO_UP under way changes neither; MPC_XY_VEL_MAX still caps them,
    and a ground-speed DO_CHANGE_SPEED still overrides the reposition's."""
    v = airborne(3.0)
    rec = Recorder(v)
    assert v.reposition(80.0, 0.0, math.nan, speed_mps=2.0).accepted
    run_lockstep(v, 6.0)
    assert v.set_parameter("MPC_XY_CRUISE", 8.0) == 8.0
    run_lockstep(v, 6.0)
    assert v.change_speed(-1.0).accepted                   # back to the default: from the next move
    run_lockstep(v, 3.0)
    assert rec.max_ref_speed() == pytest.approx(2.0, abs=1e-6)
    assert math.hypot(*v.state["reference"]["v_W_mps"][:2]) == pytest.approx(2.0, abs=1e-6)
    assert v.set_parameter("MPC_XY_VEL_MAX", 1.5) == 1.5
    run_lockstep(v, 6.0)
    assert math.hypot(*v.state["reference"]["v_W_mps"][:2]) == pytest.approx(1.5, abs=1e-6)
    assert v.set_parameter("MPC_XY_VEL_MAX", 12.0) == 12.0 and v.change_speed(3.0).accepted
    run_lockstep(v, 6.0)
    assert math.hypot(*v.state["reference"]["v_W_mps"][:2]) == pytest.approx(3.0, abs=1e-6)

    v = vehicle()
    v.plans.replace(PlanKind.MISSION, [Takeoff(position=here(0, 0, 12)), Waypoint(position=here(0, 0, 12))])
    rec = Recorder(v)
    assert v.set_mode(FlightMode.MISSION).accepted and v.arm().accepted
    assert run_until(v, lambda: v.state["truth"]["p_W_m"][2] > 2.0, 30.0)
    assert v.set_parameter("MPC_XY_CRUISE", 8.0) == 8.0
    assert run_until(v, lambda: v.plans.last_reached == 0, 30.0)
    assert rec.max_ref_speed(horizontal=False) == pytest.approx(v.params["MPC_TKO_SPEED"], abs=1e-6)


def test_hold_in_a_climb_brakes_within_px4s_bound_and_comes_back_to_the_altitude_it_had():
    """PX4's Loiter holds the altitude of the moment Hold came: the climb brakes within
    MPC_ACC_DOWN_MAX (the reference's smooth braking takes 0.81 v^2 / a) and comes back."""
    v = vehicle()
    assert v.arm().accepted and v.takeoff(10.0).accepted
    assert run_until(v, lambda: v.state["estimate"]["p_W_m"][2] > 2.0, 20.0)
    z_hold, climb = v.state["estimate"]["p_W_m"][2], v.state["estimate"]["v_W_mps"][2]
    assert climb > 1.0
    assert v.set_mode(FlightMode.HOLD).accepted
    rec = Recorder(v)
    run_lockstep(v, 10.0)
    highest = max(p[2] for _t, p, *_ in rec.samples)
    assert 0.0 < highest - z_hold < 0.9 * climb ** 2 / v.params["MPC_ACC_DOWN_MAX"]
    assert v.state["truth"]["p_W_m"][2] == pytest.approx(z_hold, abs=0.02)


def test_a_pause_at_speed_stops_at_px4s_pre_projected_stop_point():
    """A reposition without a position, altitude or yaw pauses at Hold's stop point, PX4's
    Navigator::preproject_stop_point: v (v / (2 MPC_ACC_HOR) + 0.6 s) along the course, at the
    altitude the vehicle had."""
    v = airborne(3.0)
    assert v.reposition(80.0, 0.0, math.nan, speed_mps=5.0).accepted
    assert run_until(v, lambda: v.state["estimate"]["v_W_mps"][0] > 4.99, 20.0)
    p, speed = v.state["estimate"]["p_W_m"].copy(), float(v.state["estimate"]["v_W_mps"][0])
    assert v.reposition(math.nan, math.nan, math.nan).accepted
    run_lockstep(v, 15.0)
    ahead = speed * (speed / (2.0 * v.params["MPC_ACC_HOR"]) + 0.6)
    np.testing.assert_allclose(v.state["truth"]["p_W_m"], p + (ahead, 0.0, 0.0), atol=0.05)


def test_reposition_outside_the_geofence_is_ignored_and_said():
    v = airborne(3.0, GF_MAX_HOR_DIST=20.0)
    assert v.reposition(30.0, 0.0, math.nan).accepted                      # PX4 acknowledges it, and says why not
    assert "Reposition is outside geofence" in texts(v)
    np.testing.assert_allclose(v.commander.reference.target_position, (0.0, 0.0, 3.0), atol=1e-6)


def test_orbit_circles_clockwise_at_its_speed_facing_the_centre():
    v = airborne(3.0)
    assert v.orbit(-4.0, 1.5, 0, 5.0, 0.0, 3.0).accepted                    # radius < 0: counter-clockwise
    assert v.mode is FlightMode.ORBIT
    assert v.orbit(0.5).outcome is Outcome.DENIED and any("Orbit radius limit exceeded" in t for t in texts(v))
    rec = Recorder(v)
    run_lockstep(v, 25.0)
    last = rec.samples[-200:]
    for _t, p, vel, _r, q, _m in last:
        d = p[:2] - (5.0, 0.0)
        assert np.linalg.norm(d) == pytest.approx(4.0, abs=0.02)
        assert np.linalg.norm(vel[:2]) == pytest.approx(1.5, abs=0.02)
        assert np.cross(d, vel[:2]) > 0.0                                   # counter-clockwise seen from above
        heading = 2.0 * math.atan2(q[3], q[0])
        assert math.cos(heading - math.atan2(-d[1], -d[0])) > 0.999          # its front to the centre
    assert v.set_mode(FlightMode.HOLD).accepted
    assert not v.set_mode(FlightMode.ORBIT).accepted                       # not selectable without DO_ORBIT


def test_land_descends_with_px4s_profile():
    v = airborne(14.0)
    rec = Recorder(v)
    assert v.land().accepted
    assert run_until(v, lambda: not v.armed, 60.0)
    descent = [(p[2], -r[2]) for _t, p, _v, r, _q, _m in rec.samples]
    assert max(s for z, s in descent if z > 11.0) == pytest.approx(1.5, abs=0.01)    # MPC_Z_VEL_MAX_DN
    middle = [s for z, s in descent if 5.5 < z < 9.5]                                # slowing down between
    assert all(0.7 < s < 1.5 for s in middle) and middle == sorted(middle, reverse=True)
    assert max(s for z, s in descent if z < 4.5) == pytest.approx(0.7, abs=0.01)     # MPC_LAND_SPEED


def test_along_line_keeps_each_component_within_its_limit():
    assert along_line((3.0, 4.0, 0.0), 5.0, 3.0, 1.5) == pytest.approx(5.0)
    assert along_line((0.0, 0.0, -2.0), 5.0, 3.0, 1.5) == pytest.approx(1.5)
    v = along_line((4.0, 0.0, 3.0), 5.0, 1.0, 1.5)          # climbing: the vertical part binds at 1 m/s
    assert v * 3.0 / 5.0 == pytest.approx(1.0) and v * 4.0 / 5.0 < 5.0


def test_stick_shaping_is_px4s():
    assert deadzone(0.05, 0.1) == 0.0 and deadzone(1.0, 0.1) == 1.0 and deadzone(-0.55, 0.1) == pytest.approx(-0.5)
    assert expo(1.0, 0.6) == 1.0 and expo(0.5, 0.6) == pytest.approx(0.4 * 0.5 + 0.6 * 0.125)
    v = a = 0.0
    peak = 0.0
    for _ in range(500):
        v, a = jerk_limited(v, a, 3.0, 4.0, 8.0, 0.02)
        peak = max(peak, v)
    assert v == 3.0 and a == 0.0 and peak == 3.0                         # eased in, no overshoot


def test_position_mode_flies_the_sticks_and_altitude_mode_tilts_the_body():
    v = vehicle(COM_RC_LOSS_T=1.0)
    sticks = [ManualControl()]
    v.add_task(50, lambda _t: v.manual_control(sticks[0]))
    assert v.set_mode(FlightMode.POSITION).accepted                      # disarmed: any mode, as PX4 ...
    assert "Position mode not available: no manual control" in v.arm().reason     # ... but no sticks yet
    sticks[0] = ManualControl(throttle=0.21)
    run_lockstep(v, 0.1)
    assert v.arm().reason == "Arming denied: throttle above center"     # PX4's arm(): above 0.2
    assert v.arm(force=True).accepted and v.disarm().accepted           # forced: no checks
    sticks[0] = ManualControl()
    run_lockstep(v, 0.1)
    assert v.arm().accepted
    run_lockstep(v, 2.0)
    assert not v.in_air                                                  # throttle centred: no takeoff
    sticks[0] = ManualControl(throttle=0.8)
    assert run_until(v, lambda: v.state["truth"]["p_W_m"][2] > 3.0, 20.0)
    sticks[0] = ManualControl(pitch=1.0)                                 # full forward: MPC_VEL_MANUAL
    run_lockstep(v, 12.0)
    assert v.state["truth"]["v_W_mps"][0] == pytest.approx(10.0, abs=0.05)
    z = v.state["truth"]["p_W_m"][2]
    sticks[0] = ManualControl()
    run_lockstep(v, 12.0)
    assert np.linalg.norm(v.state["truth"]["v_W_mps"]) < 1e-3 and v.state["truth"]["p_W_m"][2] == pytest.approx(
        z, abs=0.05)                                                     # held where it stopped
    assert v.set_mode(FlightMode.ALTITUDE).accepted
    sticks[0] = ManualControl(roll=1.0)
    run_lockstep(v, 1.0)
    R = v.state["reference"]["R_WD"]
    assert math.degrees(math.atan2(R[2, 1], R[2, 2])) == pytest.approx(35.0, abs=0.5)   # MPC_MAN_TILT_MAX, right down
    assert v.state["truth"]["v_W_mps"][1] < -1.0                         # and it accelerates to the right (-y)
    # Altitude mode holds no horizontal speed: brake in Position first, as touching down sliding
    # sideways at several m/s would tip the vehicle over (a crash).
    sticks[0] = ManualControl()
    run_lockstep(v, 2.0)                                                 # centred: drifting, no acceleration
    assert v.set_mode(FlightMode.POSITION).accepted
    assert run_until(v, lambda: np.linalg.norm(v.state["truth"]["v_W_mps"]) < 0.05, 60.0)
    assert v.set_mode(FlightMode.ALTITUDE).accepted
    sticks[0] = ManualControl(throttle=-1.0)
    assert run_until(v, lambda: not v.armed, 30.0)                       # down to the ground: landed, disarmed
    assert EventKind.LANDED in [e.kind for e in v.events]


def test_position_mode_entered_while_accelerating_slows_down_from_where_the_vehicle_is():
    v = vehicle(COM_RC_LOSS_T=1.0)
    sticks = [ManualControl()]
    v.add_task(50, lambda _t: v.manual_control(sticks[0]))
    run_lockstep(v, 0.1)
    assert v.set_mode(FlightMode.ALTITUDE).accepted and v.arm().accepted
    sticks[0] = ManualControl(throttle=0.8)
    assert run_until(v, lambda: v.state["truth"]["p_W_m"][2] > 3.0, 20.0)
    sticks[0] = ManualControl(roll=1.0)                                  # tilted 35 deg: accelerating at g tan 35
    run_lockstep(v, 1.0)
    speed_mps = np.linalg.norm(v.state["reference"]["v_W_mps"])
    assert v.set_mode(FlightMode.POSITION).accepted                      # the roll stick still held
    sticks[0] = ManualControl()
    speeds = []
    v.add_task(50, lambda _t: speeds.append(np.linalg.norm(v.state["reference"]["v_W_mps"])))
    assert run_until(v, lambda: v.commander.reference.is_settled(v.time_us * 1e-6), 60.0)
    # It goes on accelerating until the jerk-limited stick's acceleration has turned, then slows:
    # no faster than that acceleration allows over its ramp (g tan 35 = 6.9 m/s^2, MPC_JERK_MAX 8).
    assert max(speeds) < speed_mps + 4.0, (speed_mps, max(speeds))
    assert v.armed and v.state["truth"]["p_W_m"][2] > 2.0
