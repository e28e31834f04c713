"""The paper's claims, reproduced by the emulated vehicle on the full plant, and `tiltquad paper`
flying the vehicle's own tick."""

import json

import numpy as np
import pytest

from controller.rotations import rot_x
from controller.reference_parts import MotionLimits
from controller.trajectories import PoseTrajectory, paper_simulation_1, paper_simulation_2
from firmware_sim.pacing import run_lockstep_until
from firmware_sim.params import ParameterTable
from firmware_sim.vehicle import Vehicle
from tools import cli, paper
from tools.paper import HOVER_END_S, metrics

MIN_SPEED_RADPS = ParameterTable()["MOT_W_MIN"]


@pytest.fixture(scope="module")
def sim1():
    trajectory = paper_simulation_1(hover_end_s=HOVER_END_S)
    return {name: metrics(paper.fly(trajectory, overrides))
            for name, overrides in (("on", {}), ("off", {"CTL_KH": 0.0}))}


def test_closed_loop_converges_to_a_setpoint():
    trajectory = PoseTrajectory(((0.0, 0.0, 0.0), (1.0, -0.5, 0.5)), (np.eye(3), rot_x(0.5)),
                                MotionLimits(1.0, 1.0, 1.0, 0.5), hover_end_s=5.0)
    m = metrics(paper.fly(trajectory, {}))
    assert m["final_e_p_m"] < 1e-3 and m["final_e_R_rad"] < np.radians(0.1)
    assert m["max_e_p_m"] < 0.05


def test_null_space_term_lowers_H_and_the_norm_of_w(sim1):
    # Fig. 6(a-b): lower H(w) and lower ||w|| over the manoeuvre with the term on.
    assert sim1["on"]["mean_H"] < 0.97 * sim1["off"]["mean_H"]
    assert sim1["on"]["mean_norm_w"] < sim1["off"]["mean_norm_w"]


@pytest.mark.parametrize("case", ["on", "off"])
def test_errors_converge_and_every_rotor_keeps_spinning(sim1, case):
    m = sim1[case]
    assert m["final_e_p_m"] <= 1e-3 and m["final_e_R_rad"] <= np.radians(0.1)
    assert m["min_rotor_speed_radps"] >= MIN_SPEED_RADPS
    assert m["min_sigma_A"] > 0.0


def test_feedforward_cuts_the_errors_of_the_sensorless_law():
    trajectory = paper_simulation_1(hover_end_s=HOVER_END_S)
    plain = metrics(paper.fly(trajectory, {"CTL_ACC_FB": 0}))
    comp = metrics(paper.fly(trajectory, {"CTL_ACC_FB": 0, "CTL_COMP": 1}))
    assert comp["rms_e_R_rad"] < 0.5 * plain["rms_e_R_rad"]


def test_tiltquad_paper_flies_the_vehicles_own_tick_bit_for_bit():
    """`tiltquad paper`'s flight (a log task after every tick, so one tick per kernel call) and a
    lockstep Vehicle stepped as `tiltquad sim --lockstep` steps it (runs of 50 ticks) fly the
    same reference into the same history, bit for bit."""
    trajectory = paper_simulation_2(hover_end_s=1.0)
    log = paper.fly(trajectory, {})
    vehicle = Vehicle(ParameterTable({**paper.PAPER_OUTPUTS, **paper.PAPER_TRUTH}))
    vehicle.fly_trajectory(trajectory.lifted(paper.PAPER_ALTITUDE_M))
    seen = []

    def record() -> bool:
        seen.append((vehicle.tick_index, vehicle.state["truth"].copy(), vehicle.state["control"].copy()))
        return False

    run_lockstep_until(vehicle, record, batch_ticks=50, end_us=len(log.t_s) * vehicle.dt_us)
    assert len(seen) > 100 and log.n == len(log.t_s)
    for tick, truth, control in seen[1:]:
        assert log.truth[tick - 1].tobytes() == truth.tobytes(), tick
        assert log.control[tick - 1].tobytes() == control.tobytes(), tick
    assert np.linalg.norm(log.control["e_p_W_m"], axis=1).max() < 0.01       # and it flew the square


FIGURES = ["fig5_theta_ideal.png", "fig5_theta_lag.png", "fig6_sim1_ideal.png", "fig6_sim1_lag.png",
           "fig9_sim2_ideal.png", "fig9_sim2_lag.png"]


def test_paper_command_writes_figures_and_json(tmp_path, capsys):
    assert cli.main(["paper", "--no-comp", "--out", str(tmp_path / "table")]) == 0
    assert sorted(p.name for p in (tmp_path / "table").glob("*.png")) == FIGURES
    out = capsys.readouterr().out
    assert "sim2_lag" in out and "_comp" not in out          # no feedforward runs, no line about them
    assert cli.main(["paper", "--no-comp", "--json", "--out", str(tmp_path / "json")]) == 0
    assert sorted(p.name for p in (tmp_path / "json").glob("*.png")) == FIGURES     # --json draws them too
    first = capsys.readouterr().out
    runs = json.loads(first)["runs"]
    assert set(runs) == {f"{s}_{a}" for s in ("sim1_null_on", "sim1_null_off", "sim2") for a in ("ideal", "lag")}
    assert all(set(r) == set(paper.METRICS) for r in runs.values())
    for name in ("sim1_null_on_lag", "sim1_null_off_lag", "sim2_lag"):
        r = runs[name]
        assert r["final_e_p_m"] <= 1e-3 and r["final_e_R_rad"] <= np.radians(0.1), name
        assert r["min_rotor_speed_radps"] >= MIN_SPEED_RADPS, name
    assert cli.main(["paper", "--no-comp", "--json", "--no-figures", "--out", str(tmp_path / "none")]) == 0
    assert capsys.readouterr().out == first                 # deterministic across runs
    assert not (tmp_path / "none").exists()
