"""Pacing policies around the step() of a Vehicle or a Fleet of them: lockstep (as fast as
possible) or paced to a clock.

The vehicle never reads a clock; pacing is the only place that does, and the clock and the
sleep are injected so the policy itself can be tested. Also here: how the loop's thread is
scheduled (SCHED_FIFO, its timer slack, a CPU of its own, kept from idling), and the heap it
runs with (frozen_heap).
"""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterator, Protocol

import numpy as np

log = logging.getLogger(__name__)

#: SCHED_FIFO priorities Linux accepts (sched_get_priority_min/max).
RT_PRIORITY_RANGE = (1, 99)


class Stepped(Protocol):
    """What pacing steps: a firmware_sim Vehicle, or a Fleet of them."""

    tick_hz: int
    dt_us: int

    @property
    def time_us(self) -> int: ...

    def step(self, ticks: int = 1) -> None: ...

    def count(self, name: str, n: int = 1) -> None: ...


def run_lockstep(vehicle: Stepped, duration_s: float) -> None:
    """Advance the vehicle by duration_s of simulated time, as fast as the machine allows."""
    vehicle.step(int(round(duration_s * vehicle.tick_hz)))


def run_lockstep_until(vehicle: Stepped, stop: Callable[[], bool], max_speed: float = 0.0, batch_ticks: int = 50,
                       clock_ns: Callable[[], int] = time.monotonic_ns,
                       sleep_s: Callable[[float], None] = time.sleep, end_us: int | None = None) -> None:
    """Lockstep in batches of batch_ticks until stop() (checked between batches) or, if given,
    the first tick that ends at or after end_us [us] (the last batch cut short there).

    max_speed > 0: never more than max_speed times real time, waiting between batches, so
    that a ground station living in wall time can keep up (PX4's speed factor); the ticks
    stay those of lockstep. 0: as fast as the machine allows.
    """
    start_ns, start_us = clock_ns(), vehicle.time_us
    while not stop() and (end_us is None or vehicle.time_us < end_us):
        ticks_left = batch_ticks if end_us is None else -(-(end_us - vehicle.time_us) // vehicle.dt_us)
        vehicle.step(min(batch_ticks, ticks_left))
        if max_speed > 0.0:
            ahead_s = (vehicle.time_us - start_us) * 1e-6 / max_speed - (clock_ns() - start_ns) * 1e-9
            if ahead_s > 0.0:
                sleep_s(ahead_s)


def run_until(vehicle: Stepped, condition: Callable[[], bool], timeout_s: float) -> bool:
    """Lockstep until condition() holds (checked every tick) or timeout_s simulated seconds pass."""
    for _ in range(int(round(timeout_s * vehicle.tick_hz))):
        if condition():
            return True
        vehicle.step()
    return condition()


_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


@contextmanager
def frozen_heap() -> Iterator[None]:
    """While inside, every object alive at entry is out of the cyclic garbage collector's view
    (gc.freeze). What start-up made (numba, pymavlink, zenoh: ~120,000 objects) would otherwise be
    traversed by every full collection, ~35 ms of a 1 ms loop, and the traversals evict the loop's
    data from the caches: a lockstep run with links loses up to a third of its speed to them.
    Objects made inside are collected as usual; at exit the frozen ones are collectable again."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


@contextmanager
def fine_timer_slack() -> Iterator[None]:
    """This thread's timer slack at 1 ns while inside (Linux; elsewhere nothing changes).

    Linux lets a sleep overshoot by the thread's timer slack, 50 us by default: 5 % of a
    1 kHz slot on every tick, and every sleep(0) of the final busy-wait costs as much.
    """
    if not sys.platform.startswith("linux"):
        yield
        return
    prctl = ctypes.CDLL(None).prctl
    previous_ns = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)
    try:
        yield
    finally:
        prctl(_PR_SET_TIMERSLACK, previous_ns, 0, 0, 0)


def check_loop_cpu(cpu: int | None) -> int | None:
    """The CPU if it is None (off) or one this process may run on; ValueError otherwise."""
    if cpu is None or not hasattr(os, "sched_getaffinity"):
        return cpu
    allowed = os.sched_getaffinity(0)
    if cpu not in allowed:
        raise ValueError(f"loop CPU {cpu}: this process may run on CPUs {','.join(map(str, sorted(allowed)))} only")
    return cpu


def _other_threads() -> list[int]:
    """The native ids of this process's threads but the calling one (Linux: /proc/self/task)."""
    me = threading.get_native_id()
    try:
        return [tid for tid in map(int, os.listdir("/proc/self/task")) if tid != me]
    except OSError:
        return []


@contextmanager
def loop_cpu(cpu: int | None) -> Iterator[bool]:
    """This thread alone on CPU `cpu` while inside, and the process's other threads (zenoh's
    runtime: its transmit, receive and network tasks) on the CPUs left; yields whether it took.

    Every zenoh put wakes zenoh's transmit thread. Where the scheduler has put that thread on
    the loop's CPU, it runs inside the put: measured on 2 cores, a put then costs 7-12 us
    instead of 2-3, and the links run loses a third of its speed, for seconds at a time. (Linux
    flight stacks are given cores of their own, isolcpus, so that nothing else delays the loop.)
    Threads this one starts while inside share its CPU. None leaves the affinity alone; with
    fewer than two CPUs to run on, or without CPU affinity (off Linux), nothing changes and a
    warning says so.
    """
    if check_loop_cpu(cpu) is None:
        yield False
        return
    if not hasattr(os, "sched_setaffinity"):
        log.warning("loop CPU %s: no CPU affinity on this platform; affinity unchanged", cpu)
        yield False
        return
    allowed = os.sched_getaffinity(0)
    others = allowed - {cpu}
    if not others:
        log.warning("loop CPU %s: the process has no other CPU for its helper threads; affinity unchanged", cpu)
        yield False
        return
    moved = []
    for tid in _other_threads():
        try:
            previous = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, others)
        except OSError:             # the thread ended meanwhile
            continue
        moved.append((tid, previous))
    os.sched_setaffinity(0, {cpu})
    try:
        yield True
    finally:
        os.sched_setaffinity(0, allowed)
        for tid, previous in moved:
            try:
                os.sched_setaffinity(tid, previous)
            except OSError:
                pass


#: idle_poll's spinner: on its CPU at the lowest priority there is until its parent is gone
#: (looked at every few milliseconds: a parent killed outright cannot stop it). Ctrl-C, which
#: the terminal sends to both, is the parent's to act on.
_SPINNER = """\
import os, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
parent, cpu = int(sys.argv[1]), int(sys.argv[2])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
print("spinning", flush=True)
while os.getppid() == parent:
    for _ in range(100_000):
        pass
"""


@contextmanager
def idle_poll(cpu: int | None) -> Iterator[int | None]:
    """CPU `cpu` kept from idling while inside; yields the pid of the process that keeps it
    busy (None: nothing runs).

    Linux's idle=poll, for one CPU and from user space: a process spinning on that CPU under
    SCHED_IDLE, which every other task there preempts at once, so that it only fills the time
    the loop sleeps. On a virtual machine a vCPU that idles halts, and the host gives its
    physical CPU to other work; waking it for the next tick then waits for the host's
    scheduler, for milliseconds at a time. Measured on this project's 2-vCPU host, seven pairs
    of 60 s real-time runs side by side (README, "Performance"): 0-19 overruns with it, none in
    four runs, and 0-542 without, none in one. The price: that CPU is busy all the time.

    None: nothing. Without SCHED_IDLE (off Linux), or if the spinner cannot start, nothing
    runs and a warning says why. Check the CPU first (check_loop_cpu).
    """
    if cpu is None:
        yield None
        return
    if not hasattr(os, "SCHED_IDLE"):
        log.warning("idle poll on CPU %s: no SCHED_IDLE on this platform; the CPU may idle", cpu)
        yield None
        return
    spinner, why_not = None, None
    try:
        spinner = subprocess.Popen([sys.executable, "-I", "-S", "-c", _SPINNER, str(os.getpid()), str(cpu)],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
    except OSError as exc:
        why_not = str(exc)
    if spinner is not None and spinner.stdout.readline() != "spinning\n":
        spinner.wait()
        error = spinner.stderr.read().strip().splitlines()
        why_not = error[-1] if error else f"exit status {spinner.returncode}"
    if why_not is not None:
        log.warning("idle poll on CPU %s: the spinner did not start (%s); the CPU may idle", cpu, why_not)
    try:
        yield None if why_not is not None else spinner.pid
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
            spinner.stdout.close()
            spinner.stderr.close()


def check_rt_priority(priority: int) -> int:
    """The priority if it is 0 (off) or a SCHED_FIFO priority; ValueError otherwise."""
    low, high = RT_PRIORITY_RANGE
    if priority != 0 and not low <= priority <= high:
        raise ValueError(f"real-time priority {priority}: must be 0 (off) or {low}..{high}")
    return priority


@contextmanager
def realtime_priority(priority: int) -> Iterator[bool]:
    """This thread under SCHED_FIFO at `priority` while inside; yields whether it took.

    ArduPilot's Linux HAL runs its main loop so (SCHED_FIFO, priority 12), and PX4 on Linux
    its work queues: no process of normal priority, a test suite or a compiler beside the
    emulator say, can then delay a tick. Threads started before (zenoh's) keep their policy.
    0 leaves the scheduling alone; without the right to it (root or CAP_SYS_NICE) or off
    Linux, the loop runs at normal priority and a warning says so.
    """
    if check_rt_priority(priority) == 0:
        yield False
        return
    if not hasattr(os, "sched_setscheduler"):
        log.warning("real-time priority %d: no SCHED_FIFO on this platform; normal priority", priority)
        yield False
        return
    previous = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning("real-time priority %d refused (%s); the loop runs at normal priority", priority,
                    exc.strerror)
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, *previous)


class RealtimePacer:
    """Runs ticks of a vehicle (or of every vehicle of a fleet, in one slot) at wall-clock time x speed.

    A tick that starts later than its slot by more than `late_threshold_us` is late; a tick
    that starts after the next tick's slot has already begun is an overrun. Both are counted
    (vehicle.count). The pacer never skips ticks to catch up: simulated time stays exact,
    and lateness shows up in the counters instead.

    sleep_s waits between ticks and may return early (the UDP bridge's wait does, once it has
    answered what arrived); the pacer then waits again. The last 0.2 ms before a slot it
    busy-waits, calling sleep_s(0.0).

    rt_priority > 0 runs the loop under SCHED_FIFO (see realtime_priority); whether the
    system granted it is in `rt_priority_granted` once run() has started.
    """

    def __init__(self, vehicle: Stepped, speed: float = 1.0, clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep_s: Callable[[float], None] = time.sleep, late_threshold_us: float = 500.0,
                 keep_lateness: int = 0, rt_priority: int = 0) -> None:
        if not speed > 0.0:
            raise ValueError("speed must be > 0")
        self.rt_priority = check_rt_priority(rt_priority)
        self.rt_priority_granted = False
        self.vehicle = vehicle
        self.speed = speed
        self.period_us = vehicle.dt_us / speed
        """The slots' length [us of wall time]: a tick later than this overran."""
        self.late_threshold_us = late_threshold_us
        self._clock_ns = clock_ns
        self._sleep_s = sleep_s
        self._lateness_us = np.zeros(keep_lateness)
        self.lateness_count = 0

    @property
    def lateness_us(self) -> np.ndarray:
        """Lateness of the recorded ticks [us] (the first keep_lateness ticks of the run)."""
        return self._lateness_us[: min(self.lateness_count, len(self._lateness_us))]

    def run(self, stop: Callable[[], bool], max_ticks: int | None = None) -> None:
        """Tick until stop() returns True (checked between ticks) or max_ticks ticks ran."""
        with realtime_priority(self.rt_priority) as granted, fine_timer_slack():
            self.rt_priority_granted = granted
            self._run(stop, max_ticks)

    def _run(self, stop: Callable[[], bool], max_ticks: int | None) -> None:
        v = self.vehicle
        period_ns = self.period_us * 1000.0
        start_ns = self._clock_ns()
        n = 0
        spin_ns = 200_000     # busy-wait the last 0.2 ms: sleep() is too coarse for 1 kHz
        while not stop() and (max_ticks is None or n < max_ticks):
            slot_ns = start_ns + n * period_ns
            now = self._clock_ns()
            while slot_ns - now > spin_ns:       # the sleep may return early (see sleep_s)
                self._sleep_s((slot_ns - now - spin_ns) * 1e-9)
                now = self._clock_ns()
            while self._clock_ns() < slot_ns:
                self._sleep_s(0.0)        # yields the processor, and lets an injected clock move
            late_us = (self._clock_ns() - slot_ns) * 1e-3
            if self.lateness_count < len(self._lateness_us):
                self._lateness_us[self.lateness_count] = late_us
            self.lateness_count += 1
            if late_us > self.late_threshold_us:
                v.count("late_ticks")
            if late_us * 1000.0 > period_ns:
                v.count("overruns")
            v.step()
            n += 1
