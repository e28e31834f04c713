"""`tiltquad campaign FILE`: every scenario of a scenario file (tools/scenarios.py) flown in
lockstep as one task on Dask distributed, the results in one Parquet table and a summary plot.

The engine is Dask's, not ours: an embedded LocalCluster by default (worker processes, one thread
each: the vehicle and its compiled kernels are not thread-safe), or a running scheduler with
`--scheduler tcp://host:port` (its workers need tiltquad installed). Each task flies one scenario
(tools.scenario_run.run_scenario); an exception in a scenario, or a task Dask lost, is a failed
scenario with its error text, never a failed campaign.

What it writes in --out DIR:
    results.parquet     one row per scenario: id, its grid values, seed, every figure, verdict,
                        failed_criteria, error, wall and simulated time, its recording (if kept)
    summary.png         passed and failed per value of each grid axis, and each criterion's figure
                        across the scenarios against its bound
    recordings/*.mcap   the recording of every scenario that did not pass (`tiltquad plot` draws
                        it), with its id, seed and parameters in the metadata "tiltquad.campaign"

`--only ID` flies just that scenario (repeatable): the same seed, the same figures, bit for bit.
Exit status: 0 every scenario passed, 1 some did not, 2 the file or an id was refused.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import json
import logging
import math
import os
import signal
import re
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

from firmware_sim.params import SPECS_BY_NAME
from tools.scenario_run import ERROR, PASSED, ScenarioResult, run_scenario
from tools.scenarios import FIGURES, NO_FAULT, Scenario, ScenarioFileError, load, value_text

HELP = "fly a scenario file's grid of lockstep scenarios on Dask (a Parquet table and a summary plot)"

RESULTS_NAME, SUMMARY_NAME, RECORDINGS_DIR = "results.parquet", "summary.png", "recordings"
_FLAG_FIGURES = ("terminated", "crashed", "ends_disarmed")      # 0/1: their criteria show in the verdicts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="the scenario file (TOML; docs/campaigns.md)")
    parser.add_argument("--out", type=Path, default=Path("out/campaign"), help="folder for the results")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="a running Dask scheduler (tcp://host:port); default: an embedded LocalCluster")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes of the embedded cluster (default: the CPU count)")
    parser.add_argument("--only", action="append", default=[], metavar="ID",
                        help="fly only the scenario with this id (repeatable)")
    parser.add_argument("--list", action="store_true", help="print the scenarios' ids and stop")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        scenarios = select(load(args.file), args.only)
    except ScenarioFileError as exc:
        print(f"tiltquad campaign: {exc}", file=sys.stderr)
        return 2
    if args.list:
        print("\n".join(s.id for s in scenarios))
        return 0
    if args.workers is not None and args.workers < 1:
        print(f"tiltquad campaign: --workers {args.workers}: at least 1", file=sys.stderr)
        return 2
    started = time.perf_counter()
    results, workers, flying_s = fly_all(scenarios, args.scheduler, args.workers, progress=not args.no_progress)
    # Stopped by Ctrl-C: what was flown is written all the same, and the summary says how much was not.
    flown = [(scenario, result) for scenario, result in zip(scenarios, results) if result is not None]
    if not flown:                           # stopped before any result: the last run's output stays
        print(f"tiltquad campaign: nothing flown; {args.out} left as it was", file=sys.stderr)
        return 130
    rows = write_results(args.out, [s for s, _ in flown], [r for _, r in flown], str(args.file))
    draw_summary(rows, [s for s, _ in flown], args.out / SUMMARY_NAME)
    summary = _summary(rows, time.perf_counter() - started, flying_s, workers, args.out)
    summary["not_flown"] = len(scenarios) - len(flown)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary, rows, args.file)
    if summary["not_flown"]:
        return 130
    return 0 if summary["failed"] == 0 else 1


def select(scenarios: list[Scenario], ids: Sequence[str]) -> list[Scenario]:
    """The scenarios with these ids (all if none), in the file's order; ScenarioFileError names an
    unknown id and the ids nearest it."""
    if not ids:
        return scenarios
    by_id = {s.id: s for s in scenarios}
    for wanted in ids:
        if wanted not in by_id:
            near = difflib.get_close_matches(wanted, by_id, n=3, cutoff=0.5)
            raise ScenarioFileError(f"no scenario {wanted!r}" + (f" (nearest: {', '.join(near)})" if near else ""))
    return [s for s in scenarios if s.id in set(ids)]


# --------------------------------------------------------------------- the engine


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int | None) -> Iterator[Any]:
    """A Dask client on `scheduler`, or on an embedded LocalCluster of `workers` processes."""
    from dask.distributed import Client, LocalCluster
    if scheduler is not None:
        with Client(scheduler) as client:
            yield client
        return
    # The workers ignore Ctrl-C (SIGINT, which a terminal sends the whole process group): this
    # process stops them, keeping what they flew, rather than each dying with a traceback. Their
    # logs below CRITICAL stay quiet: a worker stopped mid-scenario logs its closed connections,
    # and a scenario's own failure comes back as its task's exception.
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
    finally:
        signal.signal(signal.SIGINT, previous)
    with cluster, Client(cluster) as client:
        yield client


def fly_all(scenarios: Sequence[Scenario], scheduler: str | None = None, workers: int | None = None,
            progress: bool = True) -> tuple[list[ScenarioResult], int, float]:
    """Every scenario flown as a Dask task: (results in the scenarios' order, the workers, the
    wall time from the first submission to the last result [s]). After Ctrl-C, the scenarios not
    flown have None."""
    from dask.distributed import as_completed
    from tqdm import tqdm
    workers = min(workers or os.cpu_count() or 1, len(scenarios))
    results: list[ScenarioResult | None] = [None] * len(scenarios)
    with _client(scheduler, workers) as client:
        n_workers = len(client.scheduler_info()["workers"])
        started = time.perf_counter()
        futures = client.map(run_scenario, scenarios, pure=False)
        index = {future.key: i for i, future in enumerate(futures)}
        failed = 0
        # On a terminal only (disable=None), unless turned off.
        with tqdm(total=len(scenarios), unit="scenario", disable=None if progress else True, file=sys.stderr) as bar:
            try:
                for future in as_completed(futures):
                    i = index[future.key]
                    if future.status == "error":       # the task, not the scenario, failed (a lost worker)
                        results[i] = _lost(scenarios[i], future.exception())
                    else:
                        results[i] = future.result()
                    future.release()
                    failed += results[i].verdict != PASSED
                    bar.set_postfix(failed=failed, refresh=False)
                    bar.update()
            except KeyboardInterrupt:
                client.cancel([f for f, r in zip(futures, results) if r is None])
                print(f"\ntiltquad campaign: interrupted; {results.count(None)} scenarios not flown", file=sys.stderr)
        flying_s = time.perf_counter() - started
    return results, n_workers, flying_s


def _lost(scenario: Scenario, exc: BaseException) -> ScenarioResult:
    return ScenarioResult(scenario.id, ERROR, "", f"{type(exc).__name__}: {exc}", dict.fromkeys(FIGURES, math.nan),
                          math.nan, 0.0, math.nan, None)


# --------------------------------------------------------------------- the results


def recording_name(scenario_id: str) -> str:
    """A file name for a scenario's recording: its id with '/' as '__' and nothing a shell quotes."""
    return re.sub(r"[^A-Za-z0-9_.=+-]", "_", scenario_id.replace("/", "__")) + ".mcap"


def write_results(out: Path, scenarios: Sequence[Scenario], results: Sequence[ScenarioResult],
                  source: str) -> list[dict[str, Any]]:
    """results.parquet and the kept recordings in `out` (those of an earlier run removed); returns
    the rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    (out / RECORDINGS_DIR).mkdir(parents=True, exist_ok=True)
    for stale in (out / RECORDINGS_DIR).glob("*.mcap"):
        stale.unlink()
    rows = []
    for scenario, result in zip(scenarios, results):
        recording = None
        if result.recording is not None:
            path = out / RECORDINGS_DIR / recording_name(scenario.id)
            path.write_bytes(result.recording)
            recording = str(path)
        rows.append(_row(scenario, result, recording))
    strings = ("id", "program", "fault", "verdict", "failed_criteria", "error", "recording", "params")
    fields = [pa.field(name, pa.string() if name in strings else pa.int64() if name == "seed" else pa.float64())
              for name in rows[0]]
    table = pa.Table.from_pylist(rows, schema=pa.schema(fields, metadata={"tiltquad.campaign": source}))
    pq.write_table(table, out / RESULTS_NAME)
    return rows


def _row(scenario: Scenario, result: ScenarioResult, recording: str | None) -> dict[str, Any]:
    return {"id": scenario.id, "program": scenario.program.name,
            "fault": scenario.fault.name if scenario.fault else NO_FAULT, "seed": scenario.seed,
            **{name: value for name, value in scenario.axes if name in SPECS_BY_NAME},
            **result.figures, "fault_at_s": result.fault_at_s, "verdict": result.verdict,
            "failed_criteria": result.failed_criteria, "error": result.error, "wall_s": result.wall_s,
            "vehicle_s": result.vehicle_s, "recording": recording, "params": json.dumps(dict(scenario.params))}


def _summary(rows: list[dict], wall_s: float, flying_s: float, workers: int, out: Path) -> dict[str, Any]:
    vehicle_s = sum(r["vehicle_s"] for r in rows)
    failed = [r["id"] for r in rows if r["verdict"] != PASSED]
    return {"scenarios": len(rows), "passed": len(rows) - len(failed), "failed": len(failed),
            "errors": sum(r["verdict"] == ERROR for r in rows), "wall_s": round(wall_s, 3),
            "flying_wall_s": round(flying_s, 3), "workers": workers,
            "scenarios_per_s": round(len(rows) / flying_s, 2), "vehicle_s": round(vehicle_s, 3),
            "vehicle_s_per_wall_s": round(vehicle_s / flying_s, 1),
            "results": str(out / RESULTS_NAME), "summary": str(out / SUMMARY_NAME), "failed_ids": failed}


def _print_summary(summary: dict[str, Any], rows: list[dict], source: Path) -> None:
    shown = [r for r in rows if r["verdict"] != PASSED][:20]
    for r in shown:
        why = r["failed_criteria"] or r["error"].splitlines()[-1]
        print(f"{r['verdict'].upper():6s} {r['id']}: {why}")
    if summary["failed"] > len(shown):
        print(f"... and {summary['failed'] - len(shown)} more (results.parquet has them all)")
    print(f"{summary['scenarios']} scenarios: {summary['passed']} passed, {summary['failed']} failed "
          f"({summary['errors']} errors) in {summary['wall_s']:.1f} s on {summary['workers']} workers: "
          f"{summary['scenarios_per_s']:g} scenarios/s, {summary['vehicle_s_per_wall_s']:g} vehicle-s per wall-s")
    print(f"results: {summary['results']}, plot: {summary['summary']}")
    if summary["not_flown"]:
        print(f"interrupted: {summary['not_flown']} scenarios not flown")
    if shown:
        print(f"rerun one: tiltquad campaign {source} --only '{shown[0]['id']}' --out DIR")


def draw_summary(rows: list[dict], scenarios: Sequence[Scenario], path: Path) -> None:
    """Passed/failed per value of each grid axis (top), each criterion's figure against its bounds
    over the scenarios, grouped by the fault axis if there is one, else by the first (bottom)."""
    from matplotlib.figure import Figure
    axes = [(name, list(dict.fromkeys(dict(s.axes)[name] for s in scenarios))) for name, _ in scenarios[0].axes]
    criteria = [c for c in scenarios[0].criteria if c.figure not in _FLAG_FIGURES]
    columns = max(len(axes), len(criteria), 1)
    fig = Figure(figsize=(3.2 * columns, 6.4), layout="constrained")
    grid = fig.subplots(2, columns, squeeze=False)
    passed = [r["verdict"] == PASSED for r in rows]
    for ax, (name, values) in zip(grid[0], axes):
        by_value = [[p for p, s in zip(passed, scenarios) if dict(s.axes)[name] == v] for v in values]
        labels = [value_text(v) for v in values]
        ok = [sum(group) for group in by_value]
        ax.bar(labels, ok, color="tab:green", label="passed")
        ax.bar(labels, [len(g) - n for g, n in zip(by_value, ok)], bottom=ok, color="tab:red", label="failed")
        ax.set_title(name)
        ax.tick_params(axis="x", labelrotation=45 if len(values) > 4 else 0, labelsize="small")
    grid[0][0].legend(fontsize="small")
    axis_values = dict(axes)
    group_name = "fault" if "fault" in axis_values else next(iter(axis_values), "")
    group_values = axis_values.get(group_name, [None])
    for ax, criterion in zip(grid[1], criteria):
        for k, value in enumerate(group_values):
            members = [(r[criterion.figure], p) for r, p, s in zip(rows, passed, scenarios)
                       if not group_name or dict(s.axes)[group_name] == value]
            for ok_value, colour in ((True, "tab:green"), (False, "tab:red")):
                ys = [y for y, p in members if p == ok_value]
                ax.plot([k + (0.12 if ok_value else -0.12)] * len(ys), ys, "o", ms=3, alpha=0.5, color=colour)
        for bound in (criterion.min, criterion.max):
            if math.isfinite(bound):
                ax.axhline(bound, color="black", ls="--", lw=0.8)
        ax.set_xticks(range(len(group_values)), [value_text(v) for v in group_values], fontsize="small",
                      rotation=45 if len(group_values) > 4 else 0)
        ax.set(title=criterion.figure, xlabel=group_name)
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_ylim(bottom=0.0)
    for ax in [*grid[0][len(axes):], *grid[1][len(criteria):]]:
        ax.set_visible(False)
    fig.suptitle(f"{len(rows)} scenarios: {sum(passed)} passed, {len(rows) - sum(passed)} failed")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
