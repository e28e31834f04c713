"""A fleet: several vehicles on one clock, stepped together by one loop.

Each vehicle keeps its own board, commander and scheduler; `step(n)` runs the same n ticks of
each of them (each its own `Vehicle.step`, so the one compiled board tick), in runs that end
where one of the fleet's own tasks is due: what the vehicles share, the MAVLink links' poller
say (gcs_bridge.udp.UdpHub). The vehicles do not interact: only their clients may make them.
A fleet of one is how `tiltquad sim` runs a single vehicle.
"""

from __future__ import annotations

from typing import Callable, Sequence

from firmware_sim.scheduler import Scheduler
from firmware_sim.vehicle import Vehicle

#: The pacing's counters, which a fleet keeps for the loop that ticks all its vehicles.
PACING_COUNTERS = ("late_ticks", "overruns")


class Fleet:
    """Vehicles of one tick rate, at one simulated time, stepped together."""

    def __init__(self, vehicles: Sequence[Vehicle]) -> None:
        if not vehicles:
            raise ValueError("a fleet needs at least one vehicle")
        first = vehicles[0]
        for v in vehicles:
            if (v.dt_us, v.time_us) != (first.dt_us, first.time_us):
                raise ValueError(f"vehicle {v.system_id} ticks at {v.dt_us} us from {v.time_us} us, "
                                 f"vehicle {first.system_id} at {first.dt_us} us from {first.time_us} us")
        if len({v.system_id for v in vehicles}) != len(vehicles):
            raise ValueError("two vehicles of a fleet share a system id")
        self.vehicles = list(vehicles)
        self.tick_hz, self.dt_us = first.tick_hz, first.dt_us
        self._tick, self._time_us = first.tick_index, first.time_us
        self._scheduler = Scheduler(self.tick_hz, self.dt_us)
        self._counters = dict.fromkeys(PACING_COUNTERS, 0)

    def __len__(self) -> int:
        return len(self.vehicles)

    @property
    def time_us(self) -> int:
        return self._time_us

    @property
    def tick_index(self) -> int:
        return self._tick

    def step(self, ticks: int = 1) -> None:
        """Run `ticks` ticks of every vehicle; the fleet's tasks run after the tick they are due
        after, once every vehicle has run it."""
        vehicles, scheduler, dt_us = self.vehicles, self._scheduler, self.dt_us
        while ticks > 0:
            n = scheduler.ticks_until_due(self._tick, self._time_us, ticks)
            for v in vehicles:
                v.step(n)
            ticks -= n
            self._tick += n
            self._time_us += n * dt_us
            scheduler.run_due(self._tick, self._time_us)
        scheduler.end_step()

    def add_task(self, rate_hz: float, fn: Callable[[int], None], phase_ticks: int = 0) -> None:
        """Run fn(time_us) after every tick (of all the vehicles) whose index is phase_ticks
        modulo tick_hz / rate_hz."""
        self._scheduler.add_task(rate_hz, fn, self._tick, phase_ticks)

    def add_step_end(self, fn: Callable[[], None]) -> None:
        """Run fn() at the end of every step(), after the vehicles' own step ends."""
        self._scheduler.add_step_end(fn)

    @property
    def counters(self) -> dict[str, int]:
        """The loop's ticks, and its late ticks and overruns (pacing)."""
        return {"ticks": self._tick, **self._counters}

    def count(self, name: str, n: int = 1) -> None:
        """Add to a counter of the pacing (late_ticks, overruns): the fleet's, and every
        vehicle's (each one's status shows the loop it runs in)."""
        self._counters[name] += n
        for v in self.vehicles:
            v.count(name, n)
