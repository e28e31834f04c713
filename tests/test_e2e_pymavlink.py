"""End to end over real UDP with pymavlink: arm, offboard, fly, tilted hover, land; signing."""

import hashlib
import math
import os
import socket
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from gcs_bridge.codec import SetAttitudeTarget  # noqa: E402

M = mavutil.mavlink
TARGET_NED = (1.0, -0.5, -2.0)
ROLL_RAD = math.radians(30.0)
POSITION_ONLY = 0b110111111000          # x, y, z used; velocity, acceleration, yaw rate ignored
#: What the telemetry (the estimate) may be from the targets at an instant: its noise (docs/sensors.md).
AT_M, AT_RAD = 0.2, math.radians(2.0)


class Flight:
    """The latest of each telemetry message, and setpoints streamed at 20 Hz while waiting."""

    def __init__(self, master):
        self.master = master
        self.latest = {}
        self.texts = []
        self.stream = lambda: None

    def pump(self, seconds):
        end = time.monotonic() + seconds
        while True:
            remaining = end - time.monotonic()
            msg = self.master.recv_match(blocking=True, timeout=max(0.0, min(remaining, 0.02)))
            if msg is not None:
                self.latest[msg.get_type()] = msg
                if msg.get_type() == "STATUSTEXT":
                    self.texts.append(msg.text)
            if remaining <= 0:
                return

    def until(self, condition, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.stream()
            self.pump(0.05)
            if condition():
                return
        raise AssertionError(f"timed out waiting for {what}; last: {self.latest.get('LOCAL_POSITION_NED')} "
                             f"{self.latest.get('ATTITUDE')} texts {self.texts[-5:]}")

    def hold(self, sim_s, timeout_s=60.0):
        """Stream and read until the vehicle's clock (ATTITUDE's time_boot_ms) has gone on by sim_s:
        the same flight however fast this machine runs the vehicle."""
        start_ms = self.latest["ATTITUDE"].time_boot_ms
        deadline = time.monotonic() + timeout_s
        while self.latest["ATTITUDE"].time_boot_ms - start_ms < sim_s * 1e3:
            if time.monotonic() >= deadline:
                raise AssertionError(f"the vehicle's clock did not advance {sim_s} s in {timeout_s} s")
            self.stream()
            self.pump(0.05)

    def command(self, command, *params):
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(3):
            self.master.mav.command_long_send(1, 1, command, 0, *p)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                ack = self.master.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
                if ack is not None and ack.command == command:
                    return ack.result
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def at(self, ned, tol_m):
        p = self.latest.get("LOCAL_POSITION_NED")
        return p is not None and math.dist((p.x, p.y, p.z), ned) < tol_m

    def attitude(self, roll, tol_rad):
        a = self.latest.get("ATTITUDE")
        return a is not None and abs(a.roll - roll) < tol_rad and abs(a.pitch) < tol_rad


def test_pymavlink_flies_the_vehicle(tiltquad_sim):
    sim = tiltquad_sim("--speed", "2", "--status-interval", "0")
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.api_remote}", source_system=255,
                                        source_component=190)
    try:
        hb = master.wait_heartbeat(timeout=30)
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
        assert master.flightmode == "LOITER"              # pymavlink decodes PX4's Hold
        flight = Flight(master)

        # Junk first: the vehicle shrugs it off and keeps answering.
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(200):
            junk.sendto(bytes([0xFD, i % 256]) + os.urandom(i % 40), ("127.0.0.1", sim.api_port))
        junk.close()

        def position_target():
            master.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                                                          *TARGET_NED, 0, 0, 0, 0, 0, 0, 0, 0)

        flight.stream = position_target
        for _ in range(5):                              # setpoints stream before the switch (PX4 rule)
            flight.stream()
            flight.pump(0.05)
        assert flight.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        master.set_mode("OFFBOARD")                     # pymavlink's own PX4 mode switch
        flight.until(lambda: master.flightmode == "OFFBOARD", 10, "OFFBOARD")
        flight.until(lambda: flight.at(TARGET_NED, AT_M), 40, "the position target")

        # Tilted hover: the same position with a 30 deg roll, from the attitude target alone.
        q = [math.cos(ROLL_RAD / 2), math.sin(ROLL_RAD / 2), 0.0, 0.0]

        def position_and_attitude():
            position_target()
            master.mav.send(SetAttitudeTarget(0, 1, 1, 0b01000111, q, 0, 0, 0, 0))   # attitude only

        flight.stream = position_and_attitude
        flight.until(lambda: flight.at(TARGET_NED, AT_M) and flight.attitude(ROLL_RAD, AT_RAD), 40,
                     "the tilted hover")
        flight.hold(2.0)
        assert flight.at(TARGET_NED, AT_M) and flight.attitude(ROLL_RAD, AT_RAD)

        flight.stream = lambda: None
        assert flight.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        flight.until(lambda: master.flightmode == "LAND", 5, "LAND")
        flight.until(lambda: not master.motors_armed(), 60, "landed and disarmed")
        assert flight.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND
        assert abs(flight.latest["LOCAL_POSITION_NED"].z) < AT_M
    finally:
        master.close()
        code, out = sim.stop()
    assert code == 0 and "stopped" in out, out
    assert "malformed=" in out or "truncated=" in out or "bad_crc=" in out     # the junk was counted


def test_signing_over_udp(tiltquad_sim):
    sim = tiltquad_sim("--signing-key", "correct horse battery staple", "--status-interval", "0")
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.api_remote}", source_system=255,
                                        source_component=190)
    try:
        assert master.wait_heartbeat(timeout=30) is not None
        flight = Flight(master)
        assert flight.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED
        assert not master.motors_armed()
        master.setup_signing(hashlib.sha256(b"correct horse battery staple").digest(), sign_outgoing=True)
        assert flight.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 30.0
        while not master.motors_armed() and time.monotonic() < deadline:
            flight.pump(0.1)             # the next HEARTBEAT, a simulated second away: however long that is here
        assert master.motors_armed()
        assert master.mav.signing.goodsig_count > 0 and master.mav.signing.badsig_count == 0
    finally:
        master.close()
        code, out = sim.stop()
    assert code == 0 and "signing on" in out and "unsigned_refused=1" in out, out
