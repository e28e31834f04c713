"""`tiltquad campaign`: a small scenario file flown end to end through the command line on a real
Dask LocalCluster, its Parquet table read back, a failed scenario's recording read back and its
rerun by id bit-identical in a fresh process; scenario files refused with a clear error; an
exception in a scenario reported as that scenario's failure."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from firmware_sim.vehicle import Vehicle
from tools.record import read_recording, read_report
from tools.scenario_run import ERROR, FAILED, METADATA_NAME, PASSED, run_scenario
from firmware_sim.params import SPECS_BY_NAME
from tools.scenarios import FIGURES, SEED_PARAMETER, ScenarioFileError, expand, load

# Short flights (a take-off, a move, a fault), so that the suite stays quick with NUMBA_DISABLE_JIT.
SMALL = """
[campaign]
duration_s = 3.5
sample_hz = 50
fault_time_jitter_s = 0.2
target_jitter_m = 0.02

[criteria]
min_rotor_speed_radps = { min = 100.0 }
crashed = false

[programs.hop]
steps = [
    { at_s = 0.0, do = "arm" },
    { at_s = 0.0, do = "takeoff", altitude_m = 0.6 },
    { at_s = 2.5, do = "offboard", p_W_m = [0.2, 0.0, 0.6], rpy_deg = [10.0, 0.0, 0.0] },
]

[faults.motor1_off]      # designed to fail: a stopped rotor is below any minimum speed
kind = "motor_stop"
propeller = 1
at_s = 2.8

[faults.bad_thrust]      # the vehicle refuses a negative thrust factor: an exception in the scenario
kind = "thrust_scale"
propeller = 2
value = -1.0
at_s = 2.8

[grid]
fault = ["none", "motor1_off", "bad_thrust"]
seed = [0, 1]
"""


def campaign(*args, check_rc=None):
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "campaign", *map(str, args)], capture_output=True,
                          text=True, timeout=300)
    if check_rc is not None:
        assert proc.returncode == check_rc, proc.stdout + proc.stderr
    return proc


def bits(row):
    """A row's figures as their exact bytes (NaN compares equal to NaN)."""
    return {name: np.float64(row[name]).tobytes() for name in FIGURES}


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("campaign")
    (tmp / "small.toml").write_text(SMALL)
    proc = campaign(tmp / "small.toml", "--out", tmp / "out", "--json", "--workers", 2, "--no-progress", check_rc=1)
    rows = {row["id"]: row for row in pq.read_table(tmp / "out" / "results.parquet").to_pylist()}
    return tmp, json.loads(proc.stdout), rows


def test_the_summary_counts_every_scenario(flown):
    _, summary, rows = flown
    assert summary["scenarios"] == 6 and summary["passed"] == 2 and summary["failed"] == 4
    assert summary["errors"] == 2 and summary["workers"] == 2
    assert summary["wall_s"] > 0 and summary["vehicle_s"] == pytest.approx(sum(r["vehicle_s"] for r in rows.values()))
    assert sorted(summary["failed_ids"]) == sorted(f"fault={f}/seed={s}" for f in ("motor1_off", "bad_thrust")
                                                   for s in (0, 1))


def test_the_table_has_a_row_per_scenario_with_its_values_figures_and_verdict(flown):
    tmp, _, rows = flown
    assert list(rows) == [f"fault={f}/seed={s}" for f in ("none", "motor1_off", "bad_thrust") for s in (0, 1)]
    for row in rows.values():
        assert {*FIGURES, "fault", "seed", "verdict", "failed_criteria", "error", "wall_s", "recording"} <= set(row)
        if SEED_PARAMETER in SPECS_BY_NAME:
            assert json.loads(row["params"])[SEED_PARAMETER] == row["seed"]
    for seed in (0, 1):
        ok, motor, bad = (rows[f"fault={f}/seed={seed}"] for f in ("none", "motor1_off", "bad_thrust"))
        assert ok["verdict"] == PASSED and ok["recording"] is None and math.isnan(ok["fault_at_s"])
        assert ok["vehicle_s"] == motor["vehicle_s"] == 3.5 and bad["vehicle_s"] == pytest.approx(bad["fault_at_s"])
        assert ok["max_e_p_m"] < 0.3 and ok["min_rotor_speed_radps"] > 100.0 and ok["crashed"] == 0.0
        assert motor["verdict"] == FAILED and motor["failed_criteria"].startswith("min_rotor_speed_radps = ")
        assert 2.8 <= motor["fault_at_s"] <= 3.0 and motor["seed"] == seed
        assert bad["verdict"] == ERROR and "bad_thrust refused" in bad["error"] and bad["recording"]
        assert bad["failed_criteria"] == ""
    # The seed means something today: it draws the fault's time and moves the offboard target.
    assert rows["fault=none/seed=0"]["max_e_p_m"] != rows["fault=none/seed=1"]["max_e_p_m"]
    assert rows["fault=motor1_off/seed=0"]["fault_at_s"] != rows["fault=motor1_off/seed=1"]["fault_at_s"]
    assert (tmp / "out" / "summary.png").stat().st_size > 10_000


def test_a_failed_scenario_keeps_a_readable_recording_and_reruns_alone_bit_identically(flown):
    tmp, _, rows = flown
    failed = rows["fault=motor1_off/seed=1"]
    vehicle = read_recording(failed["recording"])[1]
    assert {"truth", "controller", "actuators", "status"} <= set(vehicle.topics)
    assert any(e.kind == "fault" for e in vehicle.events)
    assert read_report(failed["recording"])["missing"] == "0"
    with open(failed["recording"], "rb") as f:
        from mcap.reader import make_reader
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}[METADATA_NAME]
    assert meta["id"] == failed["id"] and meta["seed"] == "1" and json.loads(meta["params"]) == json.loads(
        failed["params"])

    # Rerun on a cluster of our own, as on a remote one (`--scheduler`): its worker is a fresh process.
    from dask.distributed import LocalCluster
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        proc = campaign(tmp / "small.toml", "--only", failed["id"], "--out", tmp / "rerun", "--json", "--no-progress",
                        "--scheduler", cluster.scheduler_address, check_rc=1)
    assert json.loads(proc.stdout)["scenarios"] == 1 and json.loads(proc.stdout)["workers"] == 1
    [again] = pq.read_table(tmp / "rerun" / "results.parquet").to_pylist()
    assert again["id"] == failed["id"] and bits(again) == bits(failed)
    assert again["fault_at_s"] == failed["fault_at_s"]


def test_an_exception_in_a_scenario_is_its_failure_with_the_error_text_and_the_recording(monkeypatch):
    [scenario] = expand(_doc(grid={}))

    def broken(self, ticks=1):
        raise ZeroDivisionError("the board broke")
    monkeypatch.setattr(Vehicle, "step", broken)
    result = run_scenario(scenario)
    assert result.verdict == ERROR and "ZeroDivisionError: the board broke" in result.error
    assert result.recording and all(math.isnan(v) for v in result.figures.values())


def test_the_same_scenario_gives_the_same_figures_and_another_seed_others():
    first, second = expand(_doc(grid={"seed": [4, 5]}))
    assert bits(run_scenario(first).figures) == bits(run_scenario(first).figures)
    assert bits(run_scenario(first).figures) != bits(run_scenario(second).figures)


def test_a_trajectory_program_flies_the_paper_in_the_air_its_waypoints_moved_by_the_seed():
    doc = _doc(programs={"flip": {"trajectory": "sim1", "duration_s": 2.0, "criteria": {"ends_disarmed": False}}},
               grid={"seed": [0, 1]})
    first, second = (run_scenario(s) for s in expand(doc))
    assert first.verdict == PASSED and first.figures["max_e_p_m"] < 0.3 and first.figures["ends_disarmed"] == 0.0
    assert bits(first.figures) != bits(second.figures)


def test_the_grid_is_a_product_with_readable_ids_in_the_order_written():
    scenarios = expand(_doc(grid={"CTL_KP3": [10.0, 15.62], "fault": ["none", "motor1_off"], "seed": {"count": 2}}))
    assert [s.id for s in scenarios][:3] == ["CTL_KP3=10/fault=none/seed=0", "CTL_KP3=10/fault=none/seed=1",
                                             "CTL_KP3=10/fault=motor1_off/seed=0"]
    assert len(scenarios) == 8 and dict(scenarios[-1].params)["CTL_KP3"] == 15.62


def test_the_example_campaign_has_at_least_200_scenarios_of_a_gain_fault_seed_grid():
    scenarios = load("tools/examples/campaign.toml")
    assert len(scenarios) >= 200 and len({s.id for s in scenarios}) == len(scenarios)
    assert [name for name, _ in scenarios[0].axes] == ["CTL_KP3", "fault", "seed"]


@pytest.mark.parametrize("change, message", [
    ({"grid": {"CTL_KP9": [1.0]}}, "[grid] CTL_KP9: not an axis"),
    ({"grid": {"CTL_KP3": [1e9]}}, "[grid] CTL_KP3: CTL_KP3: 1e+09 outside"),
    ({"grid": {"fault": ["motor9"]}}, "[grid] fault: 'motor9' is not one of none, motor1_off"),
    ({"criteria": {"max_error": 1.0}}, "[criteria] max_error: not a figure"),
    ({"faults": {"motor1_off": {"kind": "motor_stop", "propeller": 5, "at_s": 1.0}}}, "propeller: 5 is not 1"),
    ({"programs": {"hop": {"steps": [{"at_s": 0.0, "do": "jump"}]}}}, "steps[0] do: 'jump' is not one of arm"),
    ({"campaign": {"duration_s": 3.0, "sample_hz": 300}}, "sample_hz = 300 does not divide SYS_LOOP_HZ"),
    ({"extra": {}}, "the file: unknown key 'extra'"),
])
def test_a_bad_scenario_file_is_refused_saying_where_and_why(change, message):
    with pytest.raises(ScenarioFileError) as refused:
        expand(_doc(**change))
    assert message in str(refused.value)


def test_the_command_refuses_a_bad_file_and_an_unknown_id(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid\n")
    proc = campaign(bad, "--out", tmp_path / "out", check_rc=2)
    assert str(bad) in proc.stderr and "tiltquad campaign:" in proc.stderr
    good = tmp_path / "good.toml"
    good.write_text(SMALL)
    proc = campaign(good, "--only", "fault=none/seed=7", check_rc=2)
    assert "no scenario 'fault=none/seed=7' (nearest: fault=none/seed=" in proc.stderr
    assert campaign(good, "--list", check_rc=0).stdout.split() == [
        f"fault={f}/seed={s}" for f in ("none", "motor1_off", "bad_thrust") for s in (0, 1)]
    assert "--workers 0: at least 1" in campaign(good, "--workers", 0, check_rc=2).stderr


def test_a_campaign_stopped_by_ctrl_c_writes_what_it_flew_and_says_how_much_it_did_not(tmp_path):
    long = tmp_path / "long.toml"          # a hundred minute-long hovers: far from done when stopped
    long.write_text(SMALL.replace("duration_s = 3.5", "duration_s = 60.0").replace(
        'fault = ["none", "motor1_off", "bad_thrust"]\nseed = [0, 1]', "seed = " + str(list(range(100)))))
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "campaign", str(long), "--out", str(tmp_path / "out"),
                             "--json", "--workers", "1", "--no-progress"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    time.sleep(15.0)                        # the cluster up, likely a few scenarios flown
    os.killpg(proc.pid, signal.SIGINT)      # as a terminal's Ctrl-C: to the workers too
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    if not out:                             # stopped before the first result: nothing written
        assert "nothing flown" in err and not (tmp_path / "out").exists()
        return
    summary = json.loads(out)
    assert summary["not_flown"] > 0 and summary["scenarios"] + summary["not_flown"] == 100
    assert pq.read_table(tmp_path / "out" / "results.parquet").num_rows == summary["scenarios"]


def _doc(**change) -> dict:
    """The small file, parsed, with tables replaced."""
    import tomllib
    doc = tomllib.loads(textwrap.dedent(SMALL))
    doc.update(change)
    return doc
