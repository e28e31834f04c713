"""`tiltquad router`: a router-mode session that vehicles and recorders reach each other through
(the topology for several hosts, here on loopback)."""

import signal
import subprocess
import sys
import time

from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus import schema
from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
from gcs_bridge.zenoh_bus.session import open_session, session_config
from tools.ports import free_port
from tools.record import Recorder

WAIT_S = 15.0


def test_a_vehicle_and_a_recorder_that_only_know_the_router(tmp_path):
    router = f"tcp/127.0.0.1:{free_port('tcp')}"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "router", "--listen", router,
                             "--status-interval", "0.2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        vehicle = Vehicle(system_id=7)
        # Both are clients of the router: every sample passes through it.
        with open_session(session_config(mode="client", connect=[router])) as rec_session, \
                ZenohPublisher.open(session_config(mode="client", connect=[router], vehicle=True),
                                    vehicle) as publisher:
            recorder = Recorder(rec_session, tmp_path / "via-router.mcap").start()
            deadline = time.monotonic() + WAIT_S
            while not all(publisher.matching(t.name) for t in schema.TOPICS):
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.02)
            assert publisher.session.info.routers_zid() and not publisher.session.info.peers_zid()
            publisher.attach()
            vehicle.arm()
            vehicle.step(1000)
            deadline = time.monotonic() + WAIT_S
            while recorder.samples < publisher.samples and time.monotonic() < deadline:
                time.sleep(0.02)
            report = recorder.stop()
            lines = []
            while "2 clients, 0 peers, 0 routers connected" not in (lines or [""])[-1]:
                lines.append(proc.stdout.readline())        # the router's status line sees both
                assert lines[-1], "".join(lines)
    finally:
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=30)
    assert report.samples == 6 * 100 + 2 * 10 + 1 + 1 and report.lossless
    assert report.channels["tiltquad/7/truth"].first_seq == 0
    assert proc.returncode == 0, output
    assert lines[0].startswith("tiltquad router: zid") and "stopped" in output
