"""`tiltquad bench` plumbing, with tiny durations: every key is there and finite, the table, the JSON
and docs/performance.md say the same, and the targets are judged as TARGETS says. (No timing is
asserted: that is the benchmark's job, not a test's.)"""

import importlib.util
import inspect
import json
import math
import os
from pathlib import Path

import pytest

from tools import bench, bench_realtime, cli

pytestmark = pytest.mark.serial          # the bench pins its loops to a CPU, under SCHED_FIFO, and measures

KEYS = {"lockstep_rtf", "lockstep_rtf_links", "tick_us", "realtime_lateness_p50_us", "realtime_lateness_p99_us",
        "realtime_lateness_max_us", "realtime_overruns", "machine_lateness_p99_us", "machine_lateness_max_us",
        "machine_overruns", "realtime_rt_priority", "realtime_loop_cpu", "realtime_idle_poll", "machine_rt_priority",
        "machine_loop_cpu", "machine_steal_ms", "command_ack_p50_ms", "command_ack_p99_ms",
        "startup_to_heartbeat_s", "rss_mb"}
STAGES = {"tick", "vehicle_tick", "bridge", "publishing", "reference", "law_mixer", "actuators", "plant", "sensors",
          "estimator"}


def test_bench_json_has_every_key_and_the_markdown_page_says_the_same(capsys, tmp_path, monkeypatch):
    bytecode = Path(importlib.util.cache_from_source(inspect.getfile(bench_realtime)))
    bytecode.unlink(missing_ok=True)            # this module is imported: only the bench can remake it
    page = tmp_path / "performance.md"
    monkeypatch.setattr(bench, "MARKDOWN_PATH", page)
    assert cli.main(["bench", "--json", "--markdown", "--no-compile", "--flight-s", "0.3", "--realtime-s", "1.5",
                     "--repeats", "1", "--startups", "1", "--fleet-realtime-s", "1", "--fleet-step", "2",
                     "--fleet-max", "2", "--fleet-counts", "1,3", "--fleet-flight-s", "0.2"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert KEYS <= set(results) and "compile_s" not in results
    # The fleets: one real-time run of 2 vehicles, both flying; lockstep fleets of 1 and 3.
    run = results["fleet_realtime"]["2"]
    assert list(results["fleet_realtime"]) == ["2"] and run["in_air"] == 2 and run["ticks"] >= 1000
    assert results["fleet_realtime_vehicles"] == (2 if run["kept_up"] else 0)
    assert run["kept_up"] == (run["late_fraction"] <= 0.01 and run["lateness_p99_us"] < 500.0)
    rates = results["fleet_lockstep_vehicle_s_per_s"]
    assert list(rates) == ["1", "3"] and all(math.isfinite(r) and r > 0.0 for r in rates.values())
    assert set(results["tick_us"]) == STAGES
    for key in KEYS - {"tick_us"}:
        assert math.isfinite(results[key]), key
    for stage, stats in results["tick_us"].items():
        assert set(stats) == {"median", "p99"} and all(math.isfinite(v) and v >= 0.0 for v in stats.values()), stage
    assert results["command_acks"] > 0 and results["realtime_ticks"] > 1000 and results["machine_steal_ms"] >= 0.0
    assert set(results["targets_met"]) == set(bench.TARGETS) and set(bench.TARGETS) <= set(results["runs"])
    # The real-time process's loop had the CPU the in-process links run had (both -1 with one
    # CPU), and its control ran there too; where the loop had a CPU, a spinner kept it awake.
    assert results["realtime_loop_cpu"] == results["context"]["loop_cpu"] == results["machine_loop_cpu"]
    assert (results["context"]["loop_cpu"] == -1) == (len(os.sched_getaffinity(0)) < 2)
    assert results["realtime_idle_poll"] is (results["realtime_loop_cpu"] != -1)
    assert bytecode.exists()        # the start-up was timed with the bytecode compiled
    text = page.read_text()
    for key, value in results.items():
        if key in bench.TARGETS:
            shown = f"{value:.3g}" if isinstance(value, float) else str(value)
            assert f"| {key} | {shown} |" in text, key
    steal_pct = results["context"]["lockstep_steal_pct"]
    assert math.isnan(steal_pct) or 0.0 <= steal_pct <= 100.0
    assert "lockstep figures: median of 1 runs" in text and f"took {steal_pct:.1f} % of the CPUs' time" in text
    context = results["context"]
    runs = context["lockstep_rtf_links_runs"]
    assert runs == [results["lockstep_rtf_links"]] and context["lockstep_rtf_runs"] == [results["lockstep_rtf"]]
    assert f"links {runs[0]:.3g} to {runs[0]:.3g})" in text
    assert "| fleet_realtime.2 | late " in text and f"| fleet_lockstep_vehicle_s_per_s.3 | {rates['3']:.3g} |" in text


def test_targets_are_judged_as_targets_says():
    results = {key: 1.0 for key in KEYS - {"tick_us"}}
    results["lockstep_rtf"], results["realtime_overruns"] = 250.0, 3.0
    met = bench.targets_met(results)
    assert met["lockstep_rtf"] and not met["lockstep_rtf_links"] and not met["realtime_overruns"]
    assert met["command_ack_p99_ms"] and met["startup_to_heartbeat_s"]
    results["tick_us"] = {stage: {"median": 1.0, "p99": 2.0} for stage in STAGES}
    results["targets_met"], results["runs"] = met, bench.RUNS
    results["context"] = {"cpus": 2, "load_1min": 0.5, "repeats": 3, "loop_cpu": 1, "lockstep_steal_pct": 4.0,
                          "lockstep_rtf_runs": [240.0, 250.0, 260.0], "lockstep_rtf_links_runs": [0.5, 1.0, 130.0]}
    table = bench.format_table(results)
    for key in KEYS - {"tick_us"}:
        assert key in table
    assert "tick_us.vehicle_tick" in table and ">= 200" in table
    rows = {line.split()[0]: line.split()[-1] for line in table.splitlines()[2:-1]}
    assert rows["lockstep_rtf"] == "yes" and rows["lockstep_rtf_links"] == "NO"
    assert "median of 3 runs (no links 240 to 260, links 0.5 to 130)" in table


def test_the_fleet_figures_can_be_left_out(capsys):
    assert cli.main(["bench", "--json", "--no-compile", "--no-fleet", "--flight-s", "0.1", "--realtime-s", "1",
                     "--repeats", "1", "--startups", "1"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert not any(key.startswith("fleet") for key in results)
    assert "fleet_realtime_vehicles" not in results["targets_met"]


def test_a_loop_cpu_this_process_may_not_use_is_refused_before_anything_runs(capsys):
    assert cli.main(["bench", "--loop-cpu", "4096"]) == 2
    assert "loop CPU 4096: this process may run on CPUs" in capsys.readouterr().err


def test_the_steal_time_of_one_cpu_is_part_of_all_cpus_steal_time():
    one_ms = bench_realtime.steal_ms(0)
    assert 0.0 <= one_ms <= bench_realtime.steal_ms(-1)
