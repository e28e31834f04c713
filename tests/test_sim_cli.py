"""`tiltquad sim` as a process: its pacing options, and a real-time priority granted by the kernel
or refused."""

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim.pacing import idle_poll
from tools.ports import free_ports

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO and CPU affinity are Linux's")


def run_sim(*args, prefix=()):
    gcs, gcs_remote, api, api_remote = free_ports(4)
    cmd = [*prefix, sys.executable, "-m", "tools.cli", "sim", "--gcs-port", str(gcs), "--gcs-remote-port",
           str(gcs_remote), "--api-port", str(api), "--api-remote-port", str(api_remote), "--no-zenoh",
           "--status-interval", "0", *args]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    return result.returncode, result.stdout + result.stderr


@pytest.mark.parametrize("args, why", [
    (("--rt-priority", "100"), "must be 0 (off) or 1..99"),
    (("--rt-priority", "5", "--lockstep"), "--rt-priority paces real time"),
    (("--max-speed", "10"), "--max-speed limits a --lockstep run"),
    (("--lockstep", "--max-speed", "-1"), "--max-speed -1: must be >= 0"),
    (("--loop-cpu", "4096"), "loop CPU 4096: this process may run on CPUs"),
    (("--idle-poll",), "give that CPU with --loop-cpu"),
    (("--idle-poll", "--loop-cpu", "0", "--lockstep"), "a --lockstep run has no slots"),
])
def test_bad_pacing_options_are_refused_before_the_vehicle_starts(args, why):
    code, output = run_sim(*args, "--duration", "0.1")
    assert code == 2 and why in output and "system id" not in output


@pytest.mark.parametrize("args, why", [
    (("--fault", "motor_explode:1@1"), "unknown fault kind 'motor_explode'"),
    (("--fault", "motor_stop:0@1"), "N numbers the rotor or tilt servo, 1-4"),
    (("--fault", "motor_stop:5@1"), "N numbers the rotor or tilt servo, 1-4"),
    (("--fault", "thrust_scale:1=-1@0.5"), "thrust_scale must be given and >= 0"),
    (("--fault", "servo_slow:2=3@0.5"), "the rate factor must be in (0, 1]"),
    (("--fault", "gyro_off:2@0.5"), "a gyro's N is 1"),
    (("--fault", "battery_empty:2@0.5"), "a battery's N is 1"),
    (("--fault", "battery_empty:1=0.5@0.5"), "battery_empty takes no value"),
    (("--fault", "motor_stop:1@-1"), "the time must be finite and >= 0"),
    (("--fault", "motor_stop@1"), "expected KIND:N[=VALUE]@TIME_S"),
    (("--instance", "-1"), "which must be 1-255"),
    (("--instance", "250", "--count", "10"), "which must be 1-255"),
    (("--spacing", "3"), "--spacing places the vehicles of a fleet: give --count N"),
    (("--param", "CTL_KP3=abc"), "--param 'CTL_KP3=abc': 'abc' is not a number"),
    (("--param", "MAV_SYS_ID=7"), "--instance sets it (MAV_SYS_ID = instance + 1)"),
    (("--ftp-root", "/dev/null/files"), "--ftp-root '/dev/null/files': Not a directory"),
])
def test_a_fault_or_a_place_the_vehicle_would_refuse_stops_the_start(args, why):
    code, output = run_sim(*args, "--duration", "0.1")
    assert code == 2 and why in output and "system id" not in output


def start_sim(*args, zenoh: bool = False) -> subprocess.Popen:
    gcs, gcs_remote, api, api_remote, zenoh_port = free_ports(5)
    bus = ("--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}") if zenoh else ("--no-zenoh",)
    return subprocess.Popen([sys.executable, "-m", "tools.cli", "sim", "--gcs-port", str(gcs), "--gcs-remote-port",
                             str(gcs_remote), "--api-port", str(api), "--api-remote-port", str(api_remote),
                             *bus, "--status-interval", "0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def threads_while_flying(*args, zenoh: bool = False) -> tuple[list[tuple[int, int, int, set[int]]], str]:
    """`tiltquad sim` with args for 3 s of real time: (its threads as (id, policy, priority, CPUs)
    once it flies, everything it printed)."""
    proc = start_sim(*args, "--duration", "3", zenoh=zenoh)
    try:
        banner = [proc.stdout.readline() for _ in range(2)]
        time.sleep(0.5)                             # past the first ticks: the loop runs as it will
        threads = []
        for tid in map(int, os.listdir(f"/proc/{proc.pid}/task")):
            try:
                threads.append((tid, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
                                os.sched_getaffinity(tid)))
            except OSError:
                continue                            # a thread that ended meanwhile
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return threads, "".join(banner) + out


@pytest.mark.serial
@linux_only
def test_the_loop_runs_under_sched_fifo_when_the_kernel_grants_it():
    threads, output = threads_while_flying("--rt-priority", "12")
    assert "SCHED_FIFO priority 12" in output and "stopped at t      3.0 s" in output
    fifo = [tid for tid, policy, priority, _ in threads if policy == os.SCHED_FIFO and priority == 12]
    if "real-time priority 12 refused" in output:
        assert os.geteuid() != 0 and fifo == []
    else:
        assert len(fifo) == 1, threads          # the loop's thread, and no other


@linux_only
def test_without_the_right_to_sched_fifo_the_vehicle_flies_on_and_says_so():
    # As root, drop CAP_SYS_NICE (util-linux's setpriv); as anyone else the kernel refuses anyway.
    prefix = ("setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice") if os.geteuid() == 0 else ()
    assert not prefix or shutil.which("setpriv"), "util-linux's setpriv is needed to drop CAP_SYS_NICE"
    code, output = run_sim("--rt-priority", "12", "--duration", "0.5", prefix=prefix)
    assert code == 0, output
    assert "real-time priority 12 refused" in output and "stopped at t      0.5 s" in output


@pytest.mark.parametrize("rate", ["250", "2000"])
def test_a_lockstep_run_at_other_loop_rates_reads_its_sockets_at_a_divisor_of_them(rate):
    code, output = run_sim("--lockstep", "--rate", rate, "--duration", "0.5")
    assert code == 0, output
    assert f"{rate} Hz loop" in output and "stopped at t      0.5 s" in output


@pytest.mark.serial
@linux_only
def test_a_run_with_its_loop_on_a_cpu_of_its_own_keeps_every_other_thread_off_it():
    cpu = max(os.sched_getaffinity(0))
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: the loop cannot have one to itself (sim warns and leaves the affinity)")
    # With zenoh on, its runtime's threads are the others that must keep off the loop's CPU (how
    # many threads numpy's BLAS starts depends on the environment).
    threads, output = threads_while_flying("--loop-cpu", str(cpu), zenoh=True)
    assert f"loop on CPU {cpu}" in output and "stopped at t      3.0 s" in output
    on_cpu = [tid for tid, _, _, cpus in threads if cpu in cpus]
    assert len(on_cpu) == 1 and len(threads) > 1, threads
    assert [cpus for tid, _, _, cpus in threads if tid in on_cpu] == [{cpu}]


def test_a_lockstep_run_with_a_speed_limit_flies_to_its_duration():
    code, output = run_sim("--lockstep", "--max-speed", "10", "--duration", "0.5")
    assert code == 0, output
    assert "lockstep (at most x10)" in output and "stopped at t      0.5 s" in output


def _alive(pid: int) -> bool:
    """Whether pid is a process that has not ended (a zombie nobody reaped has ended)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.serial
@linux_only
def test_idle_poll_spins_on_its_cpu_at_the_lowest_priority_until_the_loop_is_done():
    cpu = max(os.sched_getaffinity(0))
    with idle_poll(cpu) as spinner:
        assert spinner is not None and _alive(spinner)
        assert os.sched_getscheduler(spinner) == os.SCHED_IDLE and os.sched_getaffinity(spinner) == {cpu}
        # Ctrl-C reaches the spinner too (one process group): the emulator stops it when it stops.
        ignored = next(line for line in Path(f"/proc/{spinner}/status").read_text().splitlines()
                       if line.startswith("SigIgn:"))
        assert int(ignored.split()[1], 16) & (1 << (signal.SIGINT - 1))
    assert not _alive(spinner)
    with idle_poll(None) as nothing:
        assert nothing is None


@linux_only
def test_a_spinner_that_cannot_start_leaves_the_cpu_idle_and_says_why(caplog):
    with caplog.at_level(logging.WARNING, logger="firmware_sim.pacing"), idle_poll(4096) as spinner:
        assert spinner is None
    assert "idle poll on CPU 4096: the spinner did not start (OSError: [Errno 22] Invalid argument)" in caplog.text


@pytest.mark.serial
@linux_only
def test_the_spinner_ends_when_the_process_it_kept_awake_is_killed_outright():
    cpu = max(os.sched_getaffinity(0))
    code = ("import sys, time\nfrom firmware_sim.pacing import idle_poll\n"
            f"with idle_poll({cpu}) as spinner:\n    print(spinner, flush=True)\n    time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        spinner = int(parent.stdout.readline())
        assert _alive(spinner)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        parent.stdout.close()
    deadline = time.monotonic() + 30.0
    while _alive(spinner) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(spinner)


@linux_only
def test_a_vehicle_told_to_stop_with_its_parent_ends_when_the_parent_is_killed_outright():
    gcs, gcs_remote, api, api_remote = free_ports(4)
    code = ("import os, subprocess, sys\n"
            f"sim = subprocess.Popen([sys.executable, '-m', 'tools.cli', 'sim', '--gcs-port', '{gcs}', "
            f"'--gcs-remote-port', '{gcs_remote}', '--api-port', '{api}', '--api-remote-port', '{api_remote}', "
            "'--no-zenoh', '--status-interval', '0', '--stop-with-parent', str(os.getpid())], "
            "stdout=subprocess.PIPE, text=True)\n"
            "sim.stdout.readline()\nprint(sim.pid, flush=True)\nsim.wait()\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        sim = int(parent.stdout.readline())          # its banner printed: it flies
        assert _alive(sim)
    finally:
        parent.send_signal(signal.SIGKILL)          # as a CI's timeout kills a pytest run
        parent.wait()
        parent.stdout.close()
    deadline = time.monotonic() + 30.0
    while _alive(sim) and time.monotonic() < deadline:
        time.sleep(0.05)
    ended = not _alive(sim)
    if not ended:
        os.kill(sim, signal.SIGKILL)
    assert ended


@pytest.mark.serial
@linux_only
def test_a_real_time_run_with_its_cpu_kept_from_idling_says_so_and_flies_to_its_duration():
    cpu = max(os.sched_getaffinity(0))
    code, output = run_sim("--loop-cpu", str(cpu), "--idle-poll", "--duration", "0.5")
    assert code == 0, output
    assert f"loop on CPU {cpu} (kept from idling)" in output and "stopped at t      0.5 s" in output
    assert "idle poll" not in output            # no warning: the spinner ran
