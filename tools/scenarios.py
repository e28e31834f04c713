"""The scenario file of `tiltquad campaign`: what a campaign flies, read from TOML and expanded into
scenarios, each with a stable, readable id. Nothing here flies (tools/scenario_run.py does).

    [campaign]           duration_s, sample_hz, and what the seed draws (SEED_EFFECTS)
    [params]             parameter overrides of every scenario (firmware_sim.params names)
    [criteria]           pass/fail bounds on FIGURES: `name = 0.3` (at most), `name = {min = 120}`,
                         `name = false` (a 0/1 figure that must be 0)
    [programs.NAME]      a script (`steps = [{at_s, do, ...}]`, Action) or one of the paper's
                         trajectories (`trajectory = "sim1"`), optional duration_s and criteria
    [faults.NAME]        kind (motor_stop, thrust_scale, servo_stuck), propeller 1..4, value, at_s
    [grid]               axes, expanded as a Cartesian product in the order written: a parameter
                         (`CTL_KP3 = [10.0, 15.62]`), `program`, `fault` (names; "none" is no fault),
                         `seed` (a list, or {count = N}: 0..N-1)

A scenario's id names its value on every axis: "CTL_KP3=15.62/fault=motor4_off/seed=3".
Every error names the file and the table it is in (ScenarioFileError).
"""

from __future__ import annotations

import enum
import itertools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_sim.params import SPECS_BY_NAME, ParameterError, ParameterTable

#: What a scenario measures (tools/scenario_run.py), with units. "In flight": samples while the
#: law flies the vehicle (phase FLYING) off the ground; NaN when it never flew.
FIGURES: dict[str, str] = {
    "max_e_p_m": "largest position error in flight [m]",
    "rms_e_p_m": "RMS position error in flight [m]",
    "final_e_p_m": "position error at the last sample in flight [m]",
    "max_e_R_rad": "largest orientation error |e_R| in flight [rad]",
    "final_e_R_rad": "orientation error at the last sample in flight [rad]",
    "min_rotor_speed_radps": "lowest rotor speed in flight [rad/s]",
    "max_rotor_speed_radps": "highest rotor speed in flight [rad/s]",
    "saturations": "outputs clamped by the mixer [count]",
    "allocation_bounded": "ticks the law's demand was met with inputs at a limit [count]",
    "allocation_unreachable": "ticks the demand was out of the actuators' reach [count]",
    "failsafes": "failsafes triggered [count]",
    "refusals": "commands and setpoints refused [count]",
    "max_touchdown_speed_mps": "fastest descent at a ground contact [m/s]",
    "terminated": "1 if the vehicle disarmed in the air (flight termination)",
    "crashed": "1 if terminated or it touched down faster than CRASH_SPEED_MPS",
    "ends_disarmed": "1 if it ends disarmed on the ground",
}
#: A ground contact faster than this is a crash, not a landing [m/s].
CRASH_SPEED_MPS = 1.0
#: What the seed draws, with numpy's default Generator (PCG64) seeded by it, in this order.
SEED_EFFECTS: dict[str, str] = {
    "fault_time_jitter_s": "the fault strikes U(0, this) s after its at_s",
    "target_jitter_m": "every position target (scripted setpoint, trajectory waypoint after the "
                       "first) moves by N(0, this) m on each axis",
}
#: Passed the scenario's seed when the parameter table has it (seeded sensor noise).
SEED_PARAMETER = "SIM_SEED"
PAPER_TRAJECTORIES = ("sim1", "sim2")
FAULT_KINDS = ("motor_stop", "thrust_scale", "servo_stuck")
NO_FAULT = "none"


class ScenarioFileError(ValueError):
    """A scenario file that cannot be flown as written; the message says where and why."""


class Action(enum.Enum):
    """What a scripted step does."""

    ARM = "arm"
    TAKEOFF = "takeoff"        # altitude_m (default MIS_TAKEOFF_ALT)
    OFFBOARD = "offboard"      # stream p_W_m [m; W, z up], yaw_deg and/or rpy_deg at 20 Hz, fly them
    HOLD = "hold"              # stop streaming, hold position
    LAND = "land"              # stop streaming, land
    DISARM = "disarm"


@dataclass(frozen=True)
class Step:
    at_s: float
    action: Action
    altitude_m: float | None = None
    p_W_m: tuple[float, float, float] | None = None
    yaw_deg: float | None = None
    rpy_deg: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Criterion:
    figure: str
    min: float = -math.inf
    max: float = math.inf

    def failure(self, value: float) -> str:
        """'' if the figure meets the criterion, else why not."""
        if math.isnan(value):
            return f"{self.figure} not measured"
        if value < self.min:
            return f"{self.figure} = {value:.6g} < {self.min:g}"
        if value > self.max:
            return f"{self.figure} = {value:.6g} > {self.max:g}"
        return ""


@dataclass(frozen=True)
class Program:
    name: str
    steps: tuple[Step, ...] = ()           # a script, or
    trajectory: str = ""                   # one of PAPER_TRAJECTORIES, flown altitude_m up
    altitude_m: float = 10.0
    duration_s: float | None = None
    criteria: tuple[Criterion, ...] = ()   # over the campaign's, by figure


@dataclass(frozen=True)
class Fault:
    name: str
    kind: str                              # FAULT_KINDS
    propeller: int                         # 1..4
    value: float | None
    at_s: float


@dataclass(frozen=True)
class Scenario:
    id: str
    axes: tuple[tuple[str, Any], ...]      # (axis, value) in grid order
    program: Program
    fault: Fault | None
    seed: int
    params: tuple[tuple[str, float], ...]  # every override: [params], the grid's, SIM_SEED
    duration_s: float
    sample_hz: int
    criteria: tuple[Criterion, ...]
    fault_time_jitter_s: float = 0.0
    target_jitter_m: float = 0.0


def load(path: str | Path) -> list[Scenario]:
    """Every scenario of a scenario file, in grid order; ScenarioFileError if it is not valid."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioFileError(f"{path}: {exc}") from None
    try:
        return expand(doc)
    except ScenarioFileError as exc:
        raise ScenarioFileError(f"{path}: {exc}") from None


def expand(doc: dict) -> list[Scenario]:
    """The scenarios of a parsed scenario file (a dict as tomllib gives it)."""
    _keys(doc, "the file", {"campaign", "params", "criteria", "programs", "faults", "grid"})
    campaign = _table(doc, "campaign")
    _keys(campaign, "[campaign]", {"duration_s", "sample_hz", *SEED_EFFECTS})
    params = _params(_table(doc, "params"), "[params]")
    criteria = _criteria(_table(doc, "criteria"), "[criteria]")
    programs = {name: _program(name, spec) for name, spec in _table(doc, "programs").items()}
    faults = {name: _fault(name, spec) for name, spec in _table(doc, "faults").items()}
    if not programs:
        raise ScenarioFileError("no [programs.NAME] table: nothing to fly")
    axes = [(name, _axis(name, values, programs, faults)) for name, values in _table(doc, "grid").items()]
    implicit_program = "program" not in dict(axes)
    if implicit_program:
        if len(programs) > 1:
            raise ScenarioFileError(f"several programs ({', '.join(programs)}): list them in [grid] program")
        axes.insert(0, ("program", list(programs)))
    default_duration = campaign.get("duration_s")
    if default_duration is not None:
        default_duration = _number(default_duration, "[campaign] duration_s", minimum=0.0)
    sample_hz = _number(campaign.get("sample_hz", 100), "[campaign] sample_hz")
    tick_hz = ParameterTable(params)["SYS_LOOP_HZ"]
    if sample_hz != int(sample_hz) or sample_hz <= 0 or tick_hz % sample_hz:
        raise ScenarioFileError(f"[campaign] sample_hz = {sample_hz:g} does not divide SYS_LOOP_HZ = {tick_hz:g}")
    jitters = {name: _number(campaign.get(name, 0.0), f"[campaign] {name}", minimum=0.0) for name in SEED_EFFECTS}

    scenarios = []
    for combo in itertools.product(*(values for _, values in axes)):
        chosen = dict(zip((name for name, _ in axes), combo))
        program = programs[chosen["program"]]
        overrides = {**params, **{name: v for name, v in chosen.items() if name in SPECS_BY_NAME}}
        seed = chosen.get("seed", 0)
        if SEED_PARAMETER in SPECS_BY_NAME:
            _parameter(SEED_PARAMETER, seed, f"[grid] seed {seed}")
            overrides[SEED_PARAMETER] = seed
        duration = program.duration_s if program.duration_s is not None else default_duration
        if not duration:
            raise ScenarioFileError(f"program {program.name}: no duration_s (nor [campaign] duration_s)")
        # The only program is named in the id only when nothing else is.
        shown = [(name, v) for name, v in chosen.items()
                 if not (name == "program" and implicit_program and len(chosen) > 1)]
        fault_name = chosen.get("fault", NO_FAULT)
        scenarios.append(Scenario(
            id="/".join(f"{name}={value_text(v)}" for name, v in shown), axes=tuple(shown), program=program,
            fault=None if fault_name == NO_FAULT else faults[fault_name], seed=seed,
            params=tuple(overrides.items()), duration_s=duration, sample_hz=int(sample_hz),
            criteria=tuple({c.figure: c for c in (*criteria, *program.criteria)}.values()), **jitters))
    return scenarios


# --------------------------------------------------------------------- the tables


def _program(name: str, spec: Any) -> Program:
    where = f"[programs.{name}]"
    spec = _as_table(spec, where)
    _keys(spec, where, {"steps", "trajectory", "altitude_m", "duration_s", "criteria"})
    if ("steps" in spec) == ("trajectory" in spec):
        raise ScenarioFileError(f"{where}: give either steps (a script) or trajectory "
                                f"({', '.join(PAPER_TRAJECTORIES)})")
    trajectory = spec.get("trajectory", "")
    if trajectory and trajectory not in PAPER_TRAJECTORIES:
        raise ScenarioFileError(f"{where} trajectory: {trajectory!r} is not one of {', '.join(PAPER_TRAJECTORIES)}")
    if not isinstance(spec.get("steps", []), list):
        raise ScenarioFileError(f"{where} steps: a list of {{at_s = ..., do = ...}} tables")
    steps = tuple(sorted((_step(f"{where} steps[{i}]", s) for i, s in enumerate(spec.get("steps", []))),
                         key=lambda s: s.at_s))
    duration = spec.get("duration_s")
    return Program(name, steps, trajectory, _number(spec.get("altitude_m", 10.0), f"{where} altitude_m"),
                   None if duration is None else _number(duration, f"{where} duration_s", minimum=0.0),
                   _criteria(_as_table(spec.get("criteria", {}), f"{where} criteria"), f"{where} criteria"))


def _step(where: str, spec: Any) -> Step:
    spec = _as_table(spec, where)
    _keys(spec, where, {"at_s", "do", "altitude_m", "p_W_m", "yaw_deg", "rpy_deg"})
    try:
        action = Action(spec.get("do"))
    except ValueError:
        raise ScenarioFileError(f"{where} do: {spec.get('do')!r} is not one of "
                                f"{', '.join(a.value for a in Action)}") from None
    if action is Action.OFFBOARD and not ({"p_W_m", "rpy_deg"} & spec.keys()):
        raise ScenarioFileError(f"{where}: an offboard step needs p_W_m or rpy_deg")
    optional = {key: spec[key] for key in ("altitude_m", "yaw_deg") if key in spec}
    vectors = {key: _vector(spec[key], f"{where} {key}") for key in ("p_W_m", "rpy_deg") if key in spec}
    return Step(_number(spec.get("at_s"), f"{where} at_s", minimum=0.0), action,
                **{k: _number(v, f"{where} {k}") for k, v in optional.items()}, **vectors)


def _fault(name: str, spec: Any) -> Fault:
    where = f"[faults.{name}]"
    spec = _as_table(spec, where)
    _keys(spec, where, {"kind", "propeller", "value", "at_s"})
    if name == NO_FAULT:
        raise ScenarioFileError(f"{where}: {NO_FAULT!r} is the name of no fault")
    if spec.get("kind") not in FAULT_KINDS:
        raise ScenarioFileError(f"{where} kind: {spec.get('kind')!r} is not one of {', '.join(FAULT_KINDS)}")
    propeller = spec.get("propeller")
    if propeller not in (1, 2, 3, 4) or isinstance(propeller, bool):
        raise ScenarioFileError(f"{where} propeller: {propeller!r} is not 1, 2, 3 or 4")
    value = spec.get("value")
    if spec["kind"] == "thrust_scale" and value is None:
        raise ScenarioFileError(f"{where}: a thrust_scale fault needs its value (the factor on k_f)")
    return Fault(name, spec["kind"], propeller, None if value is None else _number(value, f"{where} value"),
                 _number(spec.get("at_s"), f"{where} at_s", minimum=0.0))


def _criteria(spec: dict, where: str) -> tuple[Criterion, ...]:
    out = []
    for figure, bound in spec.items():
        if figure not in FIGURES:
            raise ScenarioFileError(f"{where} {figure}: not a figure (figures: {', '.join(FIGURES)})")
        if isinstance(bound, bool):
            out.append(Criterion(figure, float(bound), float(bound)))
        elif isinstance(bound, dict):
            _keys(bound, f"{where} {figure}", {"min", "max"})
            out.append(Criterion(figure, **{k: _number(v, f"{where} {figure}.{k}") for k, v in bound.items()}))
        else:
            out.append(Criterion(figure, max=_number(bound, f"{where} {figure}")))
    return tuple(out)


def _params(spec: dict, where: str) -> dict[str, float]:
    for name, value in spec.items():
        _parameter(name, value, f"{where} {name}")
    return {name: float(value) for name, value in spec.items()}


def _axis(name: str, values: Any, programs: dict, faults: dict) -> list:
    where = f"[grid] {name}"
    if name == "seed" and isinstance(values, dict):
        _keys(values, where, {"count"})
        count = values.get("count")
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            raise ScenarioFileError(f"{where} count: {count!r} is not a positive integer")
        return list(range(count))
    if not isinstance(values, list) or not values:
        raise ScenarioFileError(f"{where}: a non-empty list of values")
    if len(set(map(value_text, values))) != len(values):
        raise ScenarioFileError(f"{where}: a value is listed twice")
    if name == "seed":
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
            raise ScenarioFileError(f"{where}: seeds are integers >= 0")
        return values
    if name in ("program", "fault"):
        known = programs if name == "program" else {NO_FAULT: None, **faults}
        for v in values:
            if v not in known:
                raise ScenarioFileError(f"{where}: {v!r} is not one of {', '.join(known)}")
        return values
    if name not in SPECS_BY_NAME:
        raise ScenarioFileError(f"{where}: not an axis (program, fault, seed) nor a parameter")
    for v in values:
        _parameter(name, v, where)
    return [float(v) for v in values]


# --------------------------------------------------------------------- values


def _parameter(name: str, value: Any, where: str) -> None:
    try:
        ParameterTable({name: _number(value, where)})
    except ParameterError as exc:
        raise ScenarioFileError(f"{where}: {exc}") from None


def _number(value: Any, where: str, minimum: float = -math.inf) -> float:
    """value as a float: a finite number >= minimum (None: the key is missing)."""
    if value is None:
        raise ScenarioFileError(f"{where}: missing")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioFileError(f"{where}: {value!r} is not a finite number")
    if value < minimum:
        raise ScenarioFileError(f"{where}: {value!r} is below {minimum:g}")
    return float(value)


def _vector(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        raise ScenarioFileError(f"{where}: three numbers")
    x, y, z = (_number(v, where) for v in value)
    return x, y, z


def value_text(value: Any) -> str:
    """A grid value as its id shows it: the shortest exact form of a number (10, 15.62, 1e-05)."""
    if isinstance(value, float):
        text = repr(value)
        return text[:-2] if text.endswith(".0") else text
    return str(value)


def _table(doc: dict, name: str) -> dict:
    return _as_table(doc.get(name, {}), f"[{name}]")


def _as_table(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise ScenarioFileError(f"{where}: a table")
    return value


def _keys(table: dict, where: str, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioFileError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(allowed))})")
