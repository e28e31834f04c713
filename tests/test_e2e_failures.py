"""Failures end to end: `tiltquad sim` (real time, and lockstep) flown by pymavlink over UDP,
failures injected with MAV_CMD_INJECT_FAILURE as on PX4 SITL, and the recording checked.

A rotor lost at a 5 m offboard hover, the setpoint still streaming: the vehicle holds its position
on three rotors and lands on command, upright and slowly. Two rotors lost: it falls, crashes, says
so, and `tiltquad sim` keeps running and answering."""

import math

import numpy as np
import pytest

import gcs_bridge  # noqa: F401  (MAVLink 2 before pymavlink is imported)
from pymavlink.dialects.v20 import common as M
from tools.record import read_recording

HOVER_NED = (0.0, 0.0, -5.0)


def inject_motor_off(link, instance: int) -> int:
    return link.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, instance)


def distance_from_hover_m(link) -> float:
    p = link.position_ned()
    return math.dist(p, HOVER_NED) if p else math.inf


def hover(link):
    stream = link.stream_position(*HOVER_NED, yaw_rad=0.0, rate_hz=50)
    link.wait_until(lambda gl: stream.sent >= 5, 5.0, "setpoints streaming")
    assert link.set_mode_offboard() == M.MAV_RESULT_ACCEPTED
    assert link.arm() == M.MAV_RESULT_ACCEPTED
    link.wait_until(lambda gl: distance_from_hover_m(gl) < 0.05, 30.0, "at 5 m")
    return stream


@pytest.mark.parametrize("lockstep", [False, True], ids=["real-time", "lockstep"])
def test_a_rotor_lost_at_a_5m_hover_over_mavlink_holds_then_lands_on_command(tiltquad_launch, lockstep):
    # In lockstep the script's stream lives in wall time beside a vehicle at 5x (the harness's
    # LOCKSTEP_MAX_SPEED): PX4's 1 s offboard timeout is 200 ms of a loaded machine's wall time.
    # This test is about the rotor, not the stream: give the stream 3 s.
    loss = {"COM_OF_LOSS_T": 3.0} if lockstep else {}
    vehicle = tiltquad_launch(lockstep=lockstep, params={"SYS_FAILURE_EN": 1, **loss})
    link = vehicle.connect()
    with hover(link):
        failed_at_s = link.sim_time_s
        assert inject_motor_off(link, 4) == M.MAV_RESULT_ACCEPTED
        worst = [0.0]

        def hold(gl) -> bool:
            worst[0] = max(worst[0], distance_from_hover_m(gl))
            return gl.sim_time_s - failed_at_s > 8.0
        link.wait_until(hold, 12.0, "8 s on three rotors")
        assert worst[0] < 0.5, worst[0]
        assert link.armed and link.mode == "OFFBOARD", list(link.statustexts)
        assert any("Rotor 4 failed" in t for t in link.statustexts)
        assert link.land() == M.MAV_RESULT_ACCEPTED
    link.wait_until(lambda gl: not gl.armed, 40.0, "landed and disarmed")
    report = vehicle.stop()

    flight = read_recording(report.path)[1]
    texts = [e.text for e in flight.events]
    assert any("fault injected: rotor 4: stopped" in t for t in texts)
    assert any("flying on three rotors" in t for t in texts) and "landed" in {e.kind for e in flight.events}
    assert not any(e.kind == "crash" for e in flight.events)
    truth = flight.topics["truth"].fields
    t_s = flight.topics["truth"].time_s
    hold = (t_s > failed_at_s) & (t_s < failed_at_s + 8.0)
    assert np.max(np.linalg.norm(truth["p_W_m"][hold] - [0.0, 0.0, 5.0], axis=1)) < 0.5
    touchdown = np.flatnonzero(np.diff(truth["on_ground"].astype(int)) == 1)[-1] + 1
    assert -truth["v_W_mps"][touchdown - 1][2] < 1.0                   # the last sample before contact
    w, x, y, z = truth["q_WB"][-1]
    assert math.degrees(math.acos(1.0 - 2.0 * (x * x + y * y))) < 5.0      # upright on its feet


def test_two_rotors_lost_crash_is_reported_and_the_sim_keeps_answering(tiltquad_launch):
    vehicle = tiltquad_launch(params={"SYS_FAILURE_EN": 1})
    link = vehicle.connect()
    with hover(link):
        assert inject_motor_off(link, 4) == M.MAV_RESULT_ACCEPTED
        assert inject_motor_off(link, 1) == M.MAV_RESULT_ACCEPTED
        link.wait_until(lambda gl: any(t.startswith("Crash detected") for t in gl.statustexts), 10.0, "crash")
    link.wait_until(lambda gl: gl.latest["HEARTBEAT"].system_status == M.MAV_STATE_EMERGENCY, 3.0,
                    "heartbeat EMERGENCY")
    crashed_s = link.sim_time_s
    # On its springy gear it bounces, and each hard bounce is an impact: a reboot waits for rest.
    link.wait_until(lambda gl: gl.sim_time_s - crashed_s >= 3.0, 5.0, "at rest")
    assert not link.armed
    assert link.arm() == M.MAV_RESULT_TEMPORARILY_REJECTED                  # until a reboot
    assert link.set_parameter("MIS_TAKEOFF_ALT", 3.0) == 3.0               # it still answers
    assert link.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == M.MAV_RESULT_ACCEPTED
    # Rebooted, the crash is forgotten; the injected faults are not: its rotors 1 and 4 are still off,
    # so the pre-arm checks fail and it is UNINIT, as PX4 says of a vehicle that may not arm.
    link.wait_until(lambda gl: gl.latest["HEARTBEAT"].system_status == M.MAV_STATE_UNINIT, 3.0, "rebooted")
    report = vehicle.stop()
    flight = read_recording(report.path)[1]
    crash = [e for e in flight.events if e.kind == "crash"]
    assert crash and crash[0].severity == M.MAV_SEVERITY_EMERGENCY
    assert vehicle.process.returncode == 0                                  # it stopped on Ctrl-C, as asked
