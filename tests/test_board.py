"""The board's tick: what it costs in memory operations (its timing is the benchmark's)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# NUMBA_NRT_STATS counts the compiled code's allocations; it must be set before numba starts.
_COUNT_ALLOCATIONS = """
import json
from numba.core.runtime import rtsys
from controller.trajectories import paper_simulation_2
from firmware_sim import board
from firmware_sim.vehicle import Vehicle

flying, disarmed = Vehicle(), Vehicle()
flying.fly_trajectory(paper_simulation_2().lifted(5.0))
flying.step(2000)
counts = {}
for name, vehicle, stages in (("flying", flying, ("reference", "law_mixer", "actuators", "plant")),
                              ("disarmed", disarmed, ("law_mixer",))):
    config, program = board.Board(vehicle.params).config, vehicle.commander.reference.program
    for stage in stages:
        runs = []
        for n in (1, 2000):
            state = vehicle.state.base.copy()
            before = rtsys.get_allocation_stats().alloc
            board.run_stage(config, state, program, board.STAGES.index(stage), n)
            runs.append(rtsys.get_allocation_stats().alloc - before)
        counts[f"{name} {stage}"] = runs
print(json.dumps(counts))
"""


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1",
                    reason="NUMBA_DISABLE_JIT: nothing is compiled, so there are no compiled allocations to count")
def test_the_reference_law_mixer_actuators_and_plant_allocate_nothing_per_tick():
    """Their arrays are fields of the board's record (state.WORK): an array allocated in the tick
    costs an allocation and each slice of it two atomic reference counts, which once took a third
    of the tick. A call of 2000 ticks allocates what a call of one does (the call's own), in
    flight and disarmed on the ground."""
    env = {**os.environ, "NUMBA_NRT_STATS": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", _COUNT_ALLOCATIONS], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=300, check=True).stdout
    counts = json.loads(out.strip().splitlines()[-1])
    assert {stage: one == many for stage, (one, many) in counts.items()} == dict.fromkeys(counts, True), counts
