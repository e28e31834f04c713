"""End to end over real UDP with MAVSDK 4.x: connect, telemetry, arm, offboard, stop -> hold, land; files by FTP."""

import asyncio
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.calibration import CalibrationAsync
from mavsdk.asyncio.plugins.ftp import FtpAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from mavsdk.plugins.calibration.calibration import CalibrationResult
from mavsdk.plugins.ftp.ftp import FtpError, FtpResult

TARGET = PositionNedYaw(1.0, 0.5, -2.0, 90.0)       # north, east, down [m], yaw [deg]


async def first(generator, condition, timeout_s, what):
    """The first item of a MAVSDK subscription that satisfies condition."""
    async def scan():
        async for item in generator:
            if condition(item):
                return item
    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except asyncio.TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


async def fly(port):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=30.0)
        assert system is not None and await system.get_system_id() == 1
        telemetry, action, offboard, param = (TelemetryAsync(system), ActionAsync(system),
                                              OffboardAsync(system), ParamAsync(system))
        # MAVSDK's position health is SYS_STATUS's GPS bit, set once the estimator fuses the GPS.
        health = await first(telemetry.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok
                             and h.is_global_position_ok and h.is_local_position_ok, 20, "armable, home, position")
        assert health.is_gyrometer_calibration_ok and health.is_magnetometer_calibration_ok
        home = await telemetry.home()
        assert abs(home.latitude_deg - 47.397742) < 1e-6 and abs(home.absolute_altitude_m - 488.0) < 0.01
        assert await telemetry.flight_mode() == FlightMode.HOLD
        # PX4's parameter names through MAVSDK's own calls.
        await action.set_takeoff_altitude(3.0)
        assert abs(await param.get_param_float("MIS_TAKEOFF_ALT") - 3.0) < 1e-6
        assert await param.get_param_int("PWM_MAIN_MIN1") == 1000

        await action.arm()
        await first(telemetry.subscribe_armed(), bool, 10, "armed")
        await offboard.set_position_ned(TARGET)
        await offboard.start()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 10, "OFFBOARD")

        def arrived(pv):
            p = pv.position
            return abs(p.north_m - 1.0) < 0.05 and abs(p.east_m - 0.5) < 0.05 and abs(p.down_m + 2.0) < 0.05
        await first(telemetry.subscribe_position_velocity_ned(), arrived, 40, "the position target")
        heading = await first(telemetry.subscribe_heading(), lambda h: abs(h.heading_deg - 90.0) < 2.0, 20,
                              "heading 90 deg")
        assert heading is not None
        position = await telemetry.position()
        assert abs(position.relative_altitude_m - 2.0) < 0.15        # the estimate, at an instant (its noise)
        # PX4's ALTITUDE and VFR_HUD streams, and the origin MAVSDK asks for.
        altitude = await telemetry.altitude()
        assert abs(altitude.altitude_relative_m - 2.0) < 0.15 and abs(altitude.altitude_amsl_m - 490.0) < 0.15
        metrics = await telemetry.fixedwing_metrics()
        # 0..1 (a level hover takes 0.29 of the rotors' full thrust; a turn's end moves it)
        assert 0.1 < metrics.throttle_percentage < 0.8 and abs(metrics.absolute_altitude_m - 490.0) < 0.15
        origin = await telemetry.get_gps_global_origin()
        assert abs(origin.latitude_deg - 47.397742) < 1e-6 and abs(origin.altitude_m - 488.0) < 0.01
        # SYSTEM_TIME (onboard link, 1 Hz): the Unix time, from the wall clock at boot at the simulation's pace
        # (twice real time here, for the minute at most the vehicle has been up).
        unix_us = await first(telemetry.subscribe_unix_epoch_time(), lambda _t: True, 5, "SYSTEM_TIME")
        assert abs(unix_us * 1e-6 - time.time()) < 60.0
        # The ground truth (HIL_STATE_QUATERNION), streamed on request as PX4 SITL's.
        await telemetry.set_rate_ground_truth(10.0)
        truth = await first(telemetry.subscribe_ground_truth(), lambda g: g.absolute_altitude_m > 0.0, 5,
                            "ground truth")
        assert abs(truth.absolute_altitude_m - 490.0) < 0.3 and abs(truth.latitude_deg - 47.397742) < 1e-4
        # FLIGHT_INFORMATION, which MAVSDK's Info asks for: its durations from PX4's boot-clock times.
        flight = await first(InfoAsync(system).subscribe_flight_information(),
                             lambda f: f.duration_since_takeoff_ms > 0, 5, "FLIGHT_INFORMATION")
        assert flight.flight_uid == 0 and flight.duration_since_arming_ms > flight.duration_since_takeoff_ms

        await offboard.stop()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10, "HOLD after stop")
        await action.land()
        await first(telemetry.subscribe_landed_state(), lambda s: s == LandedState.LANDING, 10, "landing")
        await first(telemetry.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 60, "on the ground")
        await first(telemetry.subscribe_armed(), lambda armed: not armed, 20, "disarmed after landing")


def test_mavsdk_flies_the_vehicle(tiltquad_sim):
    sim = tiltquad_sim("--speed", "2", "--status-interval", "0")
    try:
        asyncio.run(fly(sim.api_remote))
    finally:
        code, out = sim.stop()
    assert code == 0, out


async def transfer_files(port, local_dir):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=30.0)
        ftp = FtpAsync(system)
        listing = await ftp.list_directory("/")
        assert {(e.name, e.entry_type.name, e.size_bytes) for e in listing.entries} == {
            ("log", "DIRECTORY", 0), ("notes.txt", "FILE", 5)}
        await ftp.create_directory("/missions")
        plan = local_dir / "square.plan"
        plan.write_bytes(bytes(range(256)) * 40)                    # 10 kB: many writes, many burst packets
        async for _progress in ftp.upload(str(plan), "/missions"):
            pass
        assert await ftp.are_files_identical(str(plan), "/missions/square.plan")
        back = local_dir / "back"
        back.mkdir()
        for use_burst in (True, False):
            async for _progress in ftp.download("/missions/square.plan", str(back), use_burst):
                pass
            assert (back / "square.plan").read_bytes() == plan.read_bytes()
            (back / "square.plan").unlink()
        await ftp.rename("/missions/square.plan", "/missions/old.plan")
        await ftp.remove_file("/missions/old.plan")
        await ftp.remove_directory("/missions")
        try:
            await ftp.remove_file("/notes.txt/../../outside")
        except FtpError as exc:
            assert exc.result == FtpResult.FILE_PROTECTED
        else:
            raise AssertionError("a path out of the root was taken")


def test_mavsdk_ftp_reads_and_writes_the_vehicles_files(tiltquad_sim, tmp_path):
    """MAVSDK's Ftp plugin against the vehicle's files (PX4 SITL serves its rootfs: `mavlink -x`)."""
    root = tmp_path / "rootfs"
    (root / "log").mkdir(parents=True)
    (root / "notes.txt").write_bytes(b"hello")
    sim = tiltquad_sim("--lockstep", "--max-speed", "4", "--status-interval", "0", "--ftp-root", str(root))
    try:
        asyncio.run(transfer_files(sim.api_remote, tmp_path))
    finally:
        code, out = sim.stop()
    assert code == 0, out
    assert sorted(p.name for p in root.iterdir()) == ["log", "notes.txt"]       # made and removed over MAVLink


async def calibrate(port):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=30.0)
        calibration, param = CalibrationAsync(system), ParamAsync(system)
        for run in (calibration.calibrate_gyro, calibration.calibrate_level_horizon):
            steps = [(result, data) async for result, data in run()]       # MAVSDK reads PX4's "[cal]" texts
            progress = [data.progress for _, data in steps if data.has_progress]
            assert steps[-1][0] == CalibrationResult.SUCCESS and progress and progress == sorted(progress), steps
        assert abs(await param.get_param_float("CAL_GYRO0_XOFF")) > 1e-4
        assert abs(await param.get_param_float("SENS_BOARD_X_OFF")) > 1e-3


def test_mavsdk_calibrates_the_gyro_and_the_level_horizon(tiltquad_sim):
    sim = tiltquad_sim("--lockstep", "--max-speed", "4", "--status-interval", "0")
    try:
        asyncio.run(calibrate(sim.api_remote))
    finally:
        code, out = sim.stop()
    assert code == 0, out
