"""The pytest harness end to end: a whole flight through MAVLink (pymavlink), recorded over
zenoh by the harness; the recording has every topic, no sequence gap, and draws the figures.
Also: failed tests keep their recording and print its path; passed tests do not."""

import json
import math
import socket
import threading

import pytest

import gcs_bridge  # noqa: F401  (MAVLink 2 before pymavlink is imported)
from gcs_bridge.zenoh_bus import schema
from tools.plot import FIGURES, plot_recording
from tools.ground_link import VehicleGone
from tools.pytest_plugin import Fault, GroundLink
from tools.record import read_recording, read_report

pytest_plugins = ("pytester",)

MAV_RESULT_ACCEPTED = 0


def altitude_m(link) -> float:
    position = link.position_ned()
    return -position[2] if position else math.nan


# The stream lives in wall time beside a lockstep vehicle at 5x: PX4's 1 s offboard timeout would be
# 200 ms of a loaded machine's wall time. This test is about the recording: give the stream 3 s.
@pytest.mark.tiltquad(lockstep=True, params={"COM_OF_LOSS_T": 3.0})
def test_a_whole_flight_through_mavlink_is_recorded(tiltquad_vehicle, tiltquad_link, tmp_path):
    link = tiltquad_link
    with link.stream_position(0.0, 0.0, -2.0, rate_hz=50) as stream:        # NED: 2 m up
        link.wait_until(lambda gl: stream.sent >= 5, 5.0, "setpoints streaming")
        assert link.set_mode_offboard() == MAV_RESULT_ACCEPTED
        assert link.arm() == MAV_RESULT_ACCEPTED
        link.wait_until(lambda gl: abs(altitude_m(gl) - 2.0) < 0.1, 20.0, "at 2 m")
        stream.update(1.0, 0.0, -2.0)
        link.wait_until(lambda gl: abs(gl.position_ned()[0] - 1.0) < 0.1, 15.0, "1 m north")
        assert link.mode == "OFFBOARD"
    assert link.land() == MAV_RESULT_ACCEPTED
    link.wait_until(lambda gl: not gl.armed, 40.0, "landed and disarmed")
    report = tiltquad_vehicle.stop()

    assert set(report.channels) == {f"tiltquad/1/{t.name}" for t in schema.TOPICS}
    assert report.lossless, report.text()
    assert report.channels["tiltquad/1/truth"].samples > 1000          # > 10 s at 100 Hz
    assert json.loads(read_report(report.path)["tiltquad/1/truth"])["missing"] == 0
    flight = read_recording(report.path)[1]
    kinds = [e.kind for e in flight.events]
    assert {"armed", "mode_changed", "landed", "disarmed"} <= set(kinds)
    assert any("OFFBOARD" in e.text for e in flight.events)
    z = flight.topics["truth"].fields["p_W_m"][:, 2]
    assert z.max() == pytest.approx(2.0, abs=0.15) and z[-1] < 0.05
    link_stats = flight.topics["link"].fields
    # The stream is paced by the wall clock and the vehicle runs in lockstep, so how many
    # arrive depends on the machine: at least the five sent before the switch to OFFBOARD.
    assert link_stats["setpoints"][-1] >= 5 and link_stats["zn_errors"][-1] == 0
    paths = plot_recording(report.path, tmp_path / "figures")
    assert sorted(p.stem for p in paths) == sorted(FIGURES)


@pytest.mark.tiltquad(lockstep=True, params={"COM_DISARM_PRFLT": -1}, faults=[Fault("servo_stuck", 3, 0.3, 0.5)])
def test_parameters_and_faults_reach_the_vehicle(tiltquad_vehicle, tiltquad_link):
    link = tiltquad_link
    link.wait_until(lambda gl: gl.sim_time_s > 1.0, 5.0, "past the fault time")
    assert any("tilt servo 3" in text for text in link.statustexts)   # the fault's event, numbered as given
    assert link.arm() != MAV_RESULT_ACCEPTED                          # pre-arm: actuator fault
    assert link.set_parameter("COM_DISARM_PRFLT", 5.0) == 5.0


@pytest.mark.tiltquad(lockstep=True)
def test_a_take_off_climbs_to_its_height_above_home_and_the_modes_read_back_by_their_px4_names(tiltquad_link):
    link = tiltquad_link
    assert link.arm() == MAV_RESULT_ACCEPTED
    assert link.takeoff(3.0) == MAV_RESULT_ACCEPTED          # above home: the command's AMSL, worked out
    link.wait_until(lambda gl: gl.mode == "HOLD" and abs(altitude_m(gl) - 3.0) < 0.1, 30.0, "at 3 m, holding")
    assert link.set_mode("RTL") == MAV_RESULT_ACCEPTED
    link.wait_until(lambda gl: gl.mode == "RTL", 5.0, "returning")
    with pytest.raises(ValueError, match="PX4's are MANUAL, ALTCTL, POSCTL"):
        link.set_mode("POSITION")


@pytest.mark.tiltquad(lockstep=True, faults=[Fault("motor_stop", 4, at_s=12.0)])
def test_statustexts_longer_than_one_message_read_back_whole(tiltquad_link):
    link = tiltquad_link
    assert link.arm() == MAV_RESULT_ACCEPTED and link.takeoff(2.0) == MAV_RESULT_ACCEPTED
    link.wait_until(lambda gl: any(t.startswith("Rotor 4 failed") for t in gl.statustexts), 20.0, "rotor 4 failed")
    texts = [t for t in link.statustexts if t.startswith("Rotor 4 failed")]
    assert all(len(t) > 50 and "on three rotors" in t for t in texts)     # chunks of 50, read as one


def test_a_fault_the_vehicle_would_refuse_is_refused_when_it_is_made():
    with pytest.raises(ValueError, match="unknown fault kind 'motor_explode'"):
        Fault("motor_explode", 1)
    with pytest.raises(ValueError, match="N numbers the rotor or tilt servo, 1-4"):
        Fault("motor_stop", 0)


def test_a_wait_on_a_vehicle_whose_process_died_ends_at_once_saying_so(tiltquad_launch):
    vehicle = tiltquad_launch(lockstep=True, record=False)
    link = vehicle.connect()
    vehicle.process.kill()
    vehicle.process.wait()
    with pytest.raises(VehicleGone, match="tiltquad sim exited with -9"):
        link.wait_until(lambda gl: False, 1e6, "never")


def test_a_lost_command_ack_is_recovered_by_sending_again_with_the_confirmation_counting_up():
    from pymavlink.dialects.v20 import common as mavlink
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(10.0)
    confirmations = []

    def answer_only_the_second_try() -> None:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        while len(confirmations) < 2:
            data, address = vehicle.recvfrom(2048)
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_LONG":
                    confirmations.append(msg.confirmation)
                    if msg.confirmation == 1:
                        vehicle.sendto(mavlink.MAVLink_command_ack_message(msg.command, 0).pack(mav), address)

    thread = threading.Thread(target=answer_only_the_second_try, daemon=True)
    thread.start()
    with vehicle, GroundLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", heartbeat_hz=0) as link:
        assert link.command(400, 1, timeout_s=6.0) == MAV_RESULT_ACCEPTED
        thread.join(10.0)
    assert confirmations == [0, 1]


def test_a_failed_test_keeps_its_recording_and_prints_the_path(pytester):
    failing = """
        import pytest

        @pytest.mark.tiltquad(lockstep=True)
        def test_fails(tiltquad_link):
            tiltquad_link.wait_until(lambda gl: gl.sim_time_s > 0.5, 5.0)
            assert tiltquad_link.armed, "the script expected an armed vehicle"
        """
    pytester.makepyfile(test_one=failing + """
        def test_passes(tiltquad_launch):
            vehicle = tiltquad_launch(lockstep=True)
            vehicle.connect().wait_until(lambda gl: gl.sim_time_s > 0.2, 5.0)
        """, test_two=failing)
    recordings = pytester.path / "recordings"          # one folder for all: the names must not collide
    result = pytester.runpytest_subprocess("-p", "tiltquad", "--basetemp", str(pytester.path / "base"),
                                           "--tiltquad-recordings", str(recordings))
    result.assert_outcomes(passed=1, failed=2)
    lines = [line.strip() for line in result.outlines]
    assert "the script expected an armed vehicle" in result.stdout.str()
    kept = [line.split()[1] for line in lines if line.startswith("recording ") and line.endswith(".mcap)")]
    assert len(set(kept)) == 2 and all("test_fails" in path for path in kept)
    for path in kept:
        assert set(read_recording(path)[1].topics) >= {"truth", "controller", "status"}
    assert not list(recordings.rglob("*test_passes*"))


@pytest.mark.serial
def test_real_time_vehicles_run_under_sched_fifo_with_the_rt_priority_option(pytester):
    pytester.makepyfile(
        """
        import os

        def fifo_priorities(pid):
            out = []
            for tid in map(int, os.listdir(f"/proc/{pid}/task")):
                try:
                    if os.sched_getscheduler(tid) == os.SCHED_FIFO:
                        out.append(os.sched_getparam(tid).sched_priority)
                except OSError:
                    pass
            return out

        def test_the_loop_thread_is_fifo(tiltquad_vehicle, tiltquad_link):
            tiltquad_link.wait_until(lambda gl: gl.sim_time_s > 0.2, 10.0)
            granted = "real-time priority 12 refused" not in tiltquad_vehicle.log_text()
            assert fifo_priorities(tiltquad_vehicle.process.pid) == ([12] if granted else [])
            assert granted or os.geteuid() != 0

        def test_lockstep_ignores_it(tiltquad_launch):
            vehicle = tiltquad_launch(lockstep=True)
            vehicle.connect().wait_until(lambda gl: gl.sim_time_s > 0.2, 10.0)
            assert fifo_priorities(vehicle.process.pid) == []
        """)
    result = pytester.runpytest_subprocess("-p", "tiltquad", "--tiltquad-rt-priority", "12", "--tiltquad-speed", "2")
    result.assert_outcomes(passed=2)
