"""`tiltquad monitor`: the live panel of several vehicles, in-process and on the command line."""

import subprocess
import sys
import time

from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from gcs_bridge.zenoh_bus.publisher import ZenohPublisher
from gcs_bridge.zenoh_bus.session import open_session, session_config
from tools.monitor import LiveState
from tools.ports import free_port

WAIT_S = 10.0


def wait(condition, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_the_panel_shows_each_vehicle_its_mode_state_and_events():
    ports = [free_port("tcp"), free_port("tcp")]
    endpoints = [f"tcp/127.0.0.1:{p}" for p in ports]
    vehicles = [Vehicle(ParameterTable({"ZN_RATE_STATUS": 100}), system_id=i + 1) for i in range(2)]
    publishers = [ZenohPublisher.open(session_config(listen=[e], vehicle=True), v)
                  for e, v in zip(endpoints, vehicles)]
    state = LiveState()
    try:
        with open_session(session_config(connect=endpoints)) as session:
            subscriber = state.subscribe(session)
            assert wait(lambda: all(p.matching("status") and p.matching("events") for p in publishers))
            for p in publishers:
                p.attach()
            vehicles[0].arm()
            vehicles[0].takeoff(5.0)                # still climbing at 3 s
            vehicles[1].takeoff(1e6)               # refused: out of range
            for v in vehicles:
                v.step(3000)
            assert wait(lambda: len(state.vehicles) == 2 and all(
                v.channels.get("status") and v.channels["status"].samples == 300 for v in state.vehicles.values()))
            frame = state.render()
            subscriber.undeclare()
    finally:
        for p in publishers:
            p.close()
    first, second = frame.split("\n\n")
    assert first.startswith("system 1") and second.startswith("system 2")
    assert "ARMED TAKEOFF" in first and "(flying)" in first
    assert "disarmed HOLD ON_GROUND (disarmed)" in second
    assert "t      3.00 s" in first
    assert "Armed" in first and "Takeoff denied: altitude 1e+06 m out of range" in second
    assert "missing 0" in first and "missing 0" in second
    assert "no MAVLink link" in first


def test_waiting_panel_before_any_data():
    assert "waiting" in LiveState().render()


def test_monitor_once_on_the_command_line():
    port = free_port("tcp")
    vehicle = Vehicle(system_id=4)
    with ZenohPublisher.open(session_config(listen=[f"tcp/127.0.0.1:{port}"], vehicle=True), vehicle) as publisher:
        publisher.attach()
        proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "monitor", "--once",
                                 "--connect", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        while proc.poll() is None:          # keep the vehicle alive and publishing until it printed
            vehicle.step(20)
            time.sleep(0.02)
        output, _ = proc.communicate()
    assert proc.returncode == 0, output
    assert output.startswith("system 4") and "disarmed HOLD" in output


def test_monitor_once_gives_up_without_a_vehicle():
    result = subprocess.run([sys.executable, "-m", "tools.cli", "monitor", "--once", "--timeout", "0.5",
                             "--connect", f"tcp/127.0.0.1:{free_port('tcp')}"], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 1 and "nothing on tiltquad/**" in result.stdout
