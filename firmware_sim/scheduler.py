"""The scheduler: which tasks run between which ticks.

A periodic task runs after every tick whose index is `phase_ticks` modulo its divisor of the
tick rate (rate_hz must divide it); tasks due after the same tick run in the order they were
added. A wakeup runs after every tick that ends at or after its due time (a callable, asked
before every run of ticks, and after it once a task or a wakeup has run; math.inf: not due).
Between those, the board runs its ticks in one call: `ticks_until_due` says how many. A due
time may change only with what Python does between runs (a task, a wakeup, a message handled),
never with the ticks: so until something runs after a run, the times asked before it hold (a
real-time fleet steps each vehicle one tick at a time, and asks once per tick instead of twice).
A step end runs once at the end of every step() of the loop, however many ticks it ran: where
the edges send what their tasks queued (after every tick in real time, once per run of ticks in
lockstep, where putting each burst on the wire as it is made costs a system call and a wake of
the receiving side's thread for each).

Phases: the commander and zenoh's topics run on tick 0 of their periods (the commander costs a
few microseconds; in lockstep, every tick a task falls due on ends a run of ticks), the MAVLink
links 3 and 6 ms later in real time (gcs_bridge.sitl), so that no slot carries two bursts; in a
real-time fleet, vehicle k's all k ticks later (tools.fleet).
"""

from __future__ import annotations

import math
from typing import Callable

_NEVER = 1 << 62          # a tick index no run reaches


class Scheduler:
    """Tasks and wakeups of one board ticking at tick_hz (ticks of dt_us)."""

    def __init__(self, tick_hz: int, dt_us: int) -> None:
        self.tick_hz = tick_hz
        self.dt_us = dt_us
        self._tasks: list[list] = []          # [next tick, divisor, fn]
        self._next_tick = _NEVER              # the earliest of the tasks' next ticks
        self._wakeups: list[tuple[Callable[[], float], Callable[[int], None]]] = []
        self._due_us: list[float] = []            # the wakeups' due times, as last asked
        self._step_ends: list[Callable[[], None]] = []

    def add_task(self, rate_hz: float, fn: Callable[[int], None], tick: int, phase_ticks: int = 0) -> None:
        """Run fn(time_us) after every tick whose index is phase_ticks modulo tick_hz / rate_hz,
        from the first such tick after `tick` (the present tick index)."""
        divisor = self.tick_hz / rate_hz if rate_hz > 0 else 0.0
        if rate_hz <= 0 or abs(divisor - round(divisor)) > 1e-9 or round(divisor) < 1:
            raise ValueError(f"task rate {rate_hz} Hz is not an integer divisor of the {self.tick_hz} Hz tick")
        divisor = int(round(divisor))
        phase = phase_ticks % divisor
        first = (tick - phase) // divisor * divisor + divisor + phase
        self._tasks.append([first, divisor, fn])
        self._next_tick = min(self._next_tick, first)

    def add_wakeup(self, due_us: Callable[[], float], fn: Callable[[int], None]) -> None:
        """Run fn(time_us) after every tick that ends at or after due_us() [us, simulated]."""
        self._wakeups.append((due_us, fn))

    def add_step_end(self, fn: Callable[[], None]) -> None:
        """Run fn() at the end of every step() of the loop (end_step)."""
        self._step_ends.append(fn)

    def end_step(self) -> None:
        """The step ends, in the order they were added."""
        for fn in self._step_ends:
            fn()

    def ticks_until_due(self, tick: int, time_us: int, limit: int) -> int:
        """How many ticks (1..limit) may run from `tick` before a task or a wakeup is due."""
        n = min(limit, self._next_tick - tick)
        self._due_us = [due_us() for due_us, _ in self._wakeups]
        for due in self._due_us:
            wait_us = due - time_us
            if wait_us < math.inf:
                n = min(n, -(-int(wait_us) // self.dt_us))         # ticks until due, rounded up
        return max(n, 1)

    def run_due(self, tick: int, time_us: int) -> None:
        """After the tick that made the index `tick` (a run that ticks_until_due allowed): the
        tasks due now, then the wakeups."""
        fresh = True            # whether the times asked before the run still hold
        if tick >= self._next_tick:
            next_tick = _NEVER
            for task in self._tasks:
                if task[0] <= tick:
                    task[0] += task[1] * ((tick - task[0]) // task[1] + 1)
                    task[2](time_us)
                if task[0] < next_tick:
                    next_tick = task[0]
            self._next_tick = next_tick
            fresh = False
        asked = self._due_us
        for i, (due_us, fn) in enumerate(self._wakeups):
            if time_us >= (asked[i] if fresh and i < len(asked) else due_us()):
                fn(time_us)
                fresh = False
