"""End to end over real UDP, in lockstep: what PX4 SITL scripts do once they fly. MAVSDK 4.x flies a
mission and returns to launch, goes to locations at set speeds, breaches an uploaded geofence and
flies POSCTL and ALTCTL with its manual_control plugin; pymavlink, on the GCS link, sees the
mission's progress, the positions and the texts, and stops its heartbeats to see NAV_DLL_ACT act;
PX4 SITL's battery drain runs down to the low-battery action."""

import asyncio
import math
import threading
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.geofence import GeofenceAsync
from mavsdk.asyncio.plugins.manual_control import ManualControlAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from mavsdk.plugins.action.action import ActionError, ActionResult
from mavsdk.plugins.geofence import FenceType, GeofenceData, Point, Polygon
from mavsdk.plugins.mission import MissionItem, MissionPlan
from pymavlink import mavutil

from firmware_sim.geodesy import geodetic_from_local, local_from_geodetic
from test_e2e_mavsdk import first

M = mavutil.mavlink
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0          # SIM_HOME_*: the local origin, and home
LOCKSTEP = ("--lockstep", "--max-speed", "4", "--status-interval", "0")
#: Flown on the true state: for the tests that hold the tracked speeds to a few per cent, finer than
#: the estimate's velocity error (some 0.05 m/s on GPS).
TRUE_STATE = ("--param", "SIM_EST_TRUTH=1")
#: A 20 m square, 10 m up: (north, east) [m] of its corners.
SQUARE_NE = ((20.0, 0.0), (20.0, 20.0), (0.0, 20.0), (0.0, 0.0))
PX4_RTL, PX4_LAND, PX4_HOLD = (4, 5), (4, 6), (4, 3)


def lat_lon(north_m, east_m):
    return geodetic_from_local(LAT0, LON0, north_m, -east_m)


class Watcher(threading.Thread):
    """pymavlink on the vehicle's GCS link, as a ground station: its heartbeat (10 Hz, while
    `heartbeats`), and what arrives: MISSION_ITEM_REACHED in order, texts, local positions and
    velocities with their simulated time, the PX4 mode."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250, source_component=190)
        self.heartbeats = True
        self.reached, self.texts, self.track, self.modes, self.targets = [], [], [], [], []
        self.acks = []                  # (command, result): this thread reads the link, command() waits here
        self.armed = False
        self._closing = threading.Event()
        self.start()

    def run(self):
        next_heartbeat = 0.0
        while not self._closing.is_set():
            if self.heartbeats and time.monotonic() >= next_heartbeat:
                self.master.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
                next_heartbeat = time.monotonic() + 0.1
            msg = self.master.recv_match(blocking=True, timeout=0.02)
            if msg is None or msg.get_srcSystem() != 1:
                continue
            kind = msg.get_type()
            if kind == "MISSION_ITEM_REACHED" and (not self.reached or self.reached[-1] != msg.seq):
                self.reached.append(msg.seq)
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)
            elif kind == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))
            elif kind == "LOCAL_POSITION_NED":
                self.track.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
            elif kind == "POSITION_TARGET_LOCAL_NED":
                self.targets.append((msg.time_boot_ms * 1e-3, math.hypot(msg.vx, msg.vy)))
            elif kind == "HEARTBEAT":
                mode = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
                if not self.modes or self.modes[-1] != mode:
                    self.modes.append(mode)
                self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def said(self, text):
        return any(text in t for t in list(self.texts))

    def wait(self, predicate, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}; texts: {self.texts[-8:]}, modes: {self.modes}")

    def command(self, command, *params):
        """COMMAND_LONG, resent until acknowledged; its result."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(5):
            seen = len(self.acks)
            self.master.mav.command_long_send(1, 1, command, attempt, *p)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                for acked, result in self.acks[seen:]:
                    if acked == command:
                        return result
                time.sleep(0.01)
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def now_s(self):
        """The vehicle's simulated time, as its last local position says [s]."""
        return self.track[-1][0] if self.track else 0.0

    async def sim_sleep(self, seconds):
        """Wait this much simulated time (a lockstep vehicle's clock is not the wall's)."""
        until = self.now_s() + seconds
        while self.now_s() < until:
            await asyncio.sleep(0.01)

    def take_off(self, altitude_m):
        """Once the vehicle is there: arm, and NAV_TAKEOFF to altitude_m above home."""
        self.wait(lambda: self.modes, 30, "a heartbeat")
        time.sleep(0.5)
        assert self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert self.command(M.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan,
                            ALT0 + altitude_m) == M.MAV_RESULT_ACCEPTED

    def speeds(self, t0_s, t1_s, target=False):
        """Horizontal speeds [m/s] between two simulated times: the vehicle's, or its reference's."""
        if target:
            return [speed for t, speed in list(self.targets) if t0_s <= t <= t1_s]
        return [math.hypot(vx, vy) for t, _x, _y, _z, vx, vy, _vz in list(self.track) if t0_s <= t <= t1_s]

    def close(self):
        self._closing.set()
        self.join()
        self.master.close()


async def connect(port):
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.__aenter__()
    await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await mavsdk.first_autopilot(timeout_s=30.0)
    assert system is not None
    return mavsdk, system


async def set_speed(action, speed_mps):
    """DO_CHANGE_SPEED, sent again after a TIMEOUT as a ground station does: MAVSDK waits 0.5 s of
    wall time for the ACK, which a loaded machine's lockstep vehicle (4 x real time) can miss."""
    for attempt in range(3):
        try:
            return await action.set_current_speed(speed_mps)
        except ActionError as exc:
            if exc.result is not ActionResult.TIMEOUT or attempt == 2:
                raise


def run(sim, flight):
    """flight(system, watcher) in MAVSDK on the API link, a Watcher on the GCS link."""
    watcher = Watcher(sim.gcs_remote)

    async def main():
        mavsdk, system = await connect(sim.api_remote)
        try:
            await flight(system, watcher)
        finally:
            await mavsdk.__aexit__(None, None, None)
    try:
        asyncio.run(main())
    finally:
        watcher.close()
        code, out = sim.stop()
    assert code == 0, out
    return watcher


def test_mavsdk_flies_a_square_mission_and_returns_to_launch(tiltquad_sim):
    """4 waypoints: each passed within its acceptance radius, MISSION_ITEM_REACHED in order, the mission
    finished (Hold); then RTL lands at home and disarms; the battery drained by the flight."""
    corners = [lat_lon(*ne) for ne in SQUARE_NE]
    seen = {}

    async def flight(system, watcher):
        mission, action, telemetry = MissionAsync(system), ActionAsync(system), TelemetryAsync(system)
        await first(telemetry.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok, 30, "armable")
        seen["battery_before"] = await first(telemetry.subscribe_battery(), lambda b: b.voltage_v > 0, 10, "battery")
        items = [MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=10.0, speed_m_s=math.nan,
                             is_fly_through=False, acceptance_radius_m=1.0, yaw_deg=math.nan, loiter_time_s=None)
                 for lat, lon in corners]
        await mission.upload_mission(MissionPlan(items))
        await action.arm()
        await mission.start_mission()
        await first(mission.subscribe_mission_progress(), lambda p: p.current == p.total == 4, 120, "mission done")
        assert await mission.is_mission_finished()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10, "Hold after the mission")
        await action.return_to_launch()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH, 10, "RTL")
        await first(telemetry.subscribe_armed(), lambda armed: not armed, 120, "landed and disarmed")
        seen["battery_after"] = await first(telemetry.subscribe_battery(), lambda b: True, 10, "battery")
        seen["position"] = await telemetry.position()

    watcher = run(tiltquad_sim(*LOCKSTEP), flight)
    assert watcher.reached == [0, 1, 2, 3], watcher.reached
    for north, east in SQUARE_NE:
        closest = min(math.hypot(x - north, y - east) for _t, x, y, z, *_v in watcher.track if abs(-z - 10.0) < 0.8)
        assert closest <= 1.0, (north, east, closest)
    assert watcher.said("Mission finished, loitering") and watcher.said("RTL: start return at")
    assert watcher.said("RTL: land at destination")
    north, east = local_from_geodetic(LAT0, LON0, seen["position"].latitude_deg, seen["position"].longitude_deg)
    assert math.hypot(north, east) < 0.3 and abs(seen["position"].relative_altitude_m) < 0.1
    before, after = seen["battery_before"], seen["battery_after"]
    assert after.voltage_v < before.voltage_v and after.remaining_percent < before.remaining_percent
    assert after.capacity_consumed_ah > 0.01                    # ~5 A for over a minute


def test_mavsdk_goto_location_flies_at_the_speed_set(tiltquad_sim):
    """goto_location at DO_CHANGE_SPEED's speed, then at MPC_XY_CRUISE (PARAM_SET, what MAVSDK 1.x's
    set_maximum_speed did), then a speed above MPC_XY_VEL_MAX flown at MPC_XY_VEL_MAX; then a lower
    speed set in the middle of a leg, and a higher one while a leg still speeds up, each taken
    without braking first."""
    legs = {}

    async def flight(system, watcher):
        action, telemetry, param = ActionAsync(system), TelemetryAsync(system), ParamAsync(system)
        await first(telemetry.subscribe_health(), lambda h: h.is_armable, 30, "armable")
        await action.set_takeoff_altitude(5.0)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 30, "Hold after takeoff")
        amsl = (await telemetry.home()).absolute_altitude_m + 5.0

        async def leg(name, north):
            t0 = watcher.track[-1][0]
            await action.goto_location(*lat_lon(north, 0.0), amsl, math.nan)
            await first(telemetry.subscribe_position_velocity_ned(),
                        lambda pv: abs(pv.position.north_m - north) < 0.1 and abs(pv.velocity.north_m_s) < 0.05,
                        60, f"at {north} m north")
            legs[name] = (watcher.speeds(t0, watcher.now_s(), target=True), watcher.speeds(t0, watcher.now_s()))

        await set_speed(action, 2.0)
        await leg("set_current_speed 2", 30.0)
        await set_speed(action, -1.0)               # back to the default, MPC_XY_CRUISE
        await param.set_param_float("MPC_XY_CRUISE", 3.0)
        await leg("MPC_XY_CRUISE 3", 0.0)
        await param.set_param_float("MPC_XY_VEL_MAX", 2.5)
        await set_speed(action, 6.0)
        await leg("MPC_XY_VEL_MAX 2.5", 30.0)
        # Slower in the middle of a leg: straight from 2.5 m/s to 1 m/s, no braking first.
        await action.goto_location(*lat_lon(0.0, 0.0), amsl, math.nan)
        await first(telemetry.subscribe_position_velocity_ned(), lambda pv: pv.position.north_m < 20.0, 60, "under way")
        t_change = watcher.now_s()
        await set_speed(action, 1.0)
        await first(telemetry.subscribe_position_velocity_ned(),
                    lambda pv: abs(pv.position.north_m) < 0.1 and abs(pv.velocity.north_m_s) < 0.05, 60, "back")
        legs["slower under way"] = watcher.speeds(t_change, watcher.now_s(), target=True)
        # Faster while the move still speeds up (goto, then at once a higher speed): no dip on the way. The
        # change must land while the reference accelerates, 0.6 to 3.5 m/s at REF_ACC_MAX: 2.9 s simulated,
        # 0.7 s of the wall at --max-speed 4, for MAVSDK's command to get through a loaded machine.
        await param.set_param_float("MPC_XY_VEL_MAX", 12.0)
        await set_speed(action, 3.5)
        await action.goto_location(*lat_lon(30.0, 0.0), amsl, math.nan)
        await first(telemetry.subscribe_position_velocity_ned(), lambda pv: pv.velocity.north_m_s > 0.6, 30,
                    "speeding up to 3.5 m/s")
        t_change = watcher.now_s()
        await set_speed(action, 4.0)
        await first(telemetry.subscribe_position_velocity_ned(),
                    lambda pv: abs(pv.position.north_m - 30.0) < 0.1 and abs(pv.velocity.north_m_s) < 0.05, 60,
                    "at 30 m north again")
        legs["faster speeding up"] = watcher.speeds(t_change, watcher.now_s(), target=True)
        await action.return_to_launch()
        await first(telemetry.subscribe_armed(), lambda armed: not armed, 120, "landed and disarmed")

    run(tiltquad_sim(*LOCKSTEP, *TRUE_STATE), flight)
    for name, limit in (("set_current_speed 2", 2.0), ("MPC_XY_CRUISE 3", 3.0), ("MPC_XY_VEL_MAX 2.5", 2.5)):
        planned, flown = (max(speeds) for speeds in legs[name])
        assert limit - 1e-3 <= planned <= limit + 1e-3, (name, planned)      # the reference: the speed, exactly
        assert limit <= flown <= 1.05 * limit, (name, flown)                  # tracked with the actuators' lags
    slower = legs["slower under way"]
    assert abs(slower[0] - 2.5) <= 1e-3 and all(b <= a + 1e-4 for a, b in zip(slower, slower[1:]))
    assert 1.0 - 1e-3 <= slower[len(slower) // 2] <= 1.0 + 1e-3                  # cruising at the new speed
    faster = legs["faster speeding up"]
    peak = faster.index(max(faster))
    assert 0.5 < faster[0] < 3.5 - 1e-3 and 4.0 - 1e-3 <= faster[peak] <= 4.0 + 1e-3    # changed while speeding up
    assert all(b >= a - 1e-4 for a, b in zip(faster[:peak], faster[1:peak + 1])), faster[:peak + 1]


def test_mavsdk_geofence_breach_returns_before_going_far(tiltquad_sim):
    """An inclusion polygon 30 m across, GF_ACTION = 3 (Return): flown out of it in offboard, the vehicle
    holds within a few metres of the fence, returns and lands at home."""
    corners = [Point(*lat_lon(n, e)) for n, e in ((15, -15), (15, 15), (-15, 15), (-15, -15))]

    async def flight(system, watcher):
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        geofence, offboard, param = GeofenceAsync(system), OffboardAsync(system), ParamAsync(system)
        await first(telemetry.subscribe_health(), lambda h: h.is_armable, 30, "armable")
        await geofence.upload_geofence(GeofenceData(polygons=[Polygon(corners, FenceType.INCLUSION)], circles=[]))
        await param.set_param_int("GF_ACTION", 3)
        await param.set_param_float("MPC_XY_VEL_MAX", 2.0)       # offboard position moves at most this
        await action.set_return_to_launch_altitude(5.0)           # RTL_RETURN_ALT
        await action.set_takeoff_altitude(3.0)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 30, "Hold after takeoff")
        await offboard.set_position_ned(PositionNedYaw(40.0, 0.0, -3.0, 0.0))
        await offboard.start()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH, 60, "RTL")
        await first(telemetry.subscribe_armed(), lambda armed: not armed, 180, "landed and disarmed")

    watcher = run(tiltquad_sim(*LOCKSTEP), flight)
    assert watcher.said("Geofence: approaching or outside geofence")
    assert watcher.said("Failsafe activated: entering Hold for 5 seconds")
    farthest = max(x for _t, x, *_ in watcher.track)
    assert 15.0 < farthest < 19.0, farthest                    # 2 m/s, braked in Hold at the move's MPC_ACC_HOR
    _t, x, y, z, *_v = watcher.track[-1]
    assert math.hypot(x, y) < 0.3 and abs(z) < 0.3           # the estimate at home: GPS and barometer noise


def test_mavsdk_manual_control_flies_position_and_altitude_modes(tiltquad_sim):
    """The manual_control plugin: POSCTL takes off on the throttle, the pitch stick flies north at
    stick x MPC_VEL_MANUAL (PX4's shaping), centred it holds; ALTCTL climbs at the throttle's rate and
    lands and disarms with the throttle down."""
    sticks = [0.0, 0.0, 0.5, 0.0]          # x pitch, y roll, z throttle 0..1 (0.5: centre), r yaw
    marks = {}

    async def flight(system, watcher):
        manual, action, telemetry = ManualControlAsync(system), ActionAsync(system), TelemetryAsync(system)
        stop = asyncio.Event()

        async def stream():
            while not stop.is_set():
                await manual.set_manual_control_input(*sticks)
                await asyncio.sleep(0.02)
        streaming = asyncio.create_task(stream())
        try:
            await first(telemetry.subscribe_health(), lambda h: h.is_armable, 30, "armable")
            await watcher.sim_sleep(0.5)
            await manual.start_position_control()
            await action.arm()
            sticks[2] = 0.9
            await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 4.0, 30, "climbed to 4 m")
            sticks[2] = 0.5
            await watcher.sim_sleep(2.0)
            marks["pitch"] = watcher.now_s()
            sticks[0] = 0.6
            await watcher.sim_sleep(10.0)
            marks["centred"] = watcher.now_s()
            sticks[0] = 0.0
            await first(telemetry.subscribe_velocity_ned(), lambda v: math.hypot(v.north_m_s, v.east_m_s) < 0.02, 30,
                        "stopped")
            await manual.start_altitude_control()
            marks["climb"] = watcher.now_s()
            sticks[2] = 1.0
            await watcher.sim_sleep(2.5)
            marks["descend"] = watcher.now_s()
            sticks[2] = 0.0
            await first(telemetry.subscribe_armed(), lambda armed: not armed, 60, "landed and disarmed")
        finally:
            stop.set()
            await streaming

    watcher = run(tiltquad_sim(*LOCKSTEP, *TRUE_STATE, "--param", "COM_RC_LOSS_T=2"), flight)
    assert (3, 0) in watcher.modes and (2, 0) in watcher.modes             # POSCTL, then ALTCTL
    # Full stick is MPC_VEL_MANUAL (10 m/s); 0.6 shaped (deadzone 0.1, expo 0.6) is 0.325: 3.25 m/s,
    # approached with a time constant of MPC_VEL_MANUAL / (2 MPC_ACC_HOR) = 1.7 s.
    assert 3.2 < max(watcher.speeds(marks["pitch"], marks["centred"])) < 3.27
    # Full throttle climbs at MPC_Z_VEL_MAX_UP (3 m/s); the reference's pass-through lags the jerk-limited
    # speed-up and overshoots it by a few per cent.
    climb = [-vz for t, *_p, vz in watcher.track if marks["climb"] <= t <= marks["descend"]]
    assert max(climb) < 3.0 * 1.05 and abs(climb[-1] - 3.0) < 0.02
    assert abs(watcher.track[-1][3]) < 0.05


def test_gcs_heartbeats_stopping_triggers_nav_dll_act(tiltquad_sim):
    """NAV_DLL_ACT = 2 (Return), COM_DL_LOSS_T = 5: PX4's texts, Hold for COM_FAIL_ACT_T, then RTL."""
    sim = tiltquad_sim(*LOCKSTEP, "--param", "NAV_DLL_ACT=2", "--param", "COM_DL_LOSS_T=5")
    watcher = Watcher(sim.gcs_remote)
    try:
        watcher.take_off(3.0)
        watcher.wait(lambda: watcher.modes[-1] == PX4_HOLD and watcher.track[-1][3] < -2.9, 30, "hovering")
        stopped_at = watcher.track[-1][0]
        watcher.heartbeats = False
        watcher.wait(lambda: watcher.said("Connection to ground station lost"), 30, "GCS lost")
        lost_at = watcher.track[-1][0]
        watcher.wait(lambda: PX4_RTL in watcher.modes, 30, "RTL")
        watcher.heartbeats = True
        # Disarmed, RTL (which may not arm) gives way to the mode before it, as on PX4.
        watcher.wait(lambda: not watcher.armed and watcher.modes[-2:] == [PX4_RTL, PX4_HOLD], 60,
                     "landed and disarmed after RTL, back in Hold")
    finally:
        watcher.close()
        code, out = sim.stop()
    assert code == 0, out
    assert 7.0 <= lost_at - stopped_at <= 8.5                 # 2.5 s (a GCS present) + COM_DL_LOSS_T
    assert watcher.said("Failsafe activated: entering Hold for 5 seconds") and watcher.said("GCS connection regained")


def test_px4_sitl_battery_drain_triggers_the_low_battery_action(tiltquad_sim):
    """SIM_BAT_DRAIN as PX4 SITL: 100 % to 0 % in 30 s armed; COM_LOW_BAT_ACT = 3 warns at low, returns at
    critical, lands at emergency."""
    sim = tiltquad_sim(*LOCKSTEP, "--param", "SIM_BAT_DRAIN=30", "--param", "SIM_BAT_MIN_PCT=0")
    watcher = Watcher(sim.gcs_remote)
    try:
        watcher.take_off(3.0)
        # Wall-clock guards against a hang only: the drain runs on the vehicle's clock, which as
        # plain Python (NUMBA_DISABLE_JIT=1) runs at half the wall's speed.
        watcher.wait(lambda: watcher.said("Low battery"), 300, "low battery")
        watcher.wait(lambda: PX4_LAND in watcher.modes, 300, "land")
        watcher.wait(lambda: not watcher.armed, 300, "landed and disarmed")
    finally:
        watcher.close()
        code, out = sim.stop()
    assert code == 0, out
    texts = watcher.texts
    order = [next(i for i, t in enumerate(texts) if want in t) for want in
             ("Low battery", "Critical battery", "Emergency battery level")]
    assert order == sorted(order)
    landing = watcher.modes.index(PX4_LAND)
    assert watcher.modes[landing - 1] == PX4_HOLD and PX4_RTL not in watcher.modes     # held, then landed
