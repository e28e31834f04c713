"""The paper's claims, reproduced on the full plant with the default ESC and servo lags."""

import json

import numpy as np
import pytest

from controller.rotations import rot_x
from controller.trajectory import MotionLimits, Trajectory, Waypoint, paper_simulation_1
from firmware_sim.params import ParameterTable
from firmware_sim.trajectory_flight import fly_trajectory
from tools import cli
from tools.paper import HOVER_END_S, metrics

MIN_SPEED_RADPS = ParameterTable()["MOT_W_MIN"]


@pytest.fixture(scope="module")
def sim1():
    trajectory = paper_simulation_1(hover_end_s=HOVER_END_S)
    return {name: metrics(fly_trajectory(trajectory, ParameterTable(overrides)))
            for name, overrides in (("on", {}), ("off", {"CTL_KH": 0.0}))}


def test_closed_loop_converges_to_a_setpoint():
    limits = MotionLimits(1.0, 1.0, 1.0, 0.5)
    trajectory = Trajectory([Waypoint(np.zeros(3), np.eye(3)), Waypoint(np.array([1.0, -0.5, 0.5]), rot_x(0.5))],
                            limits, hover_end_s=5.0)
    m = metrics(fly_trajectory(trajectory, ParameterTable()))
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
    params = {"CTL_ACC_FB": 0}
    plain = metrics(fly_trajectory(trajectory, ParameterTable(params)))
    comp = metrics(fly_trajectory(trajectory, ParameterTable(params), compensate=True))
    assert comp["rms_e_R_rad"] < 0.5 * plain["rms_e_R_rad"]


def test_paper_command_writes_figures_and_json(tmp_path, capsys):
    assert cli.main(["paper", "--no-comp", "--out", str(tmp_path)]) == 0
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == ["fig5_theta_ideal.png", "fig5_theta_lag.png", "fig6_sim1_ideal.png", "fig6_sim1_lag.png",
                     "fig9_sim2_ideal.png", "fig9_sim2_lag.png"]
    assert "sim2_lag" in capsys.readouterr().out
    assert cli.main(["paper", "--no-comp", "--json"]) == 0
    runs = json.loads(capsys.readouterr().out)["runs"]
    assert set(runs) == {f"{s}_{a}" for s in ("sim1_null_on", "sim1_null_off", "sim2") for a in ("ideal", "lag")}
    assert all(set(r) == {"max_e_p_m", "rms_e_p_m", "max_e_R_rad", "rms_e_R_rad", "final_e_p_m", "final_e_R_rad",
                          "mean_H", "mean_norm_w", "min_rotor_speed_radps", "max_rotor_speed_radps", "min_sigma_A"}
               for r in runs.values())
