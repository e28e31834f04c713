"""`tiltquad plot FILE`: the paper-style figures of a recording, as PNG files.

From a `tiltquad record` MCAP file, per vehicle: tracking errors e_p, e_R (the paper's Figs.
6e-f, 9c-d), the reference p_d and eta_d against the flown pose (Fig. 9a-b), H(w) (Fig. 6a),
||w|| (Fig. 6b), the tilt angles alpha (Figs. 6c-d), the 8 actuator outputs, the estimator's
errors against the truth, and a timeline of modes and events. Every time axis is simulated
time, shaded by flight mode, with the events marked. One vehicle: the figures go into the
output folder; several: into <out>/system<id>/.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from controller.rotations import quat_to_rot, rot_to_euler_rpy
from gcs_bridge.zenoh_bus.schema import FLIGHT_MODES
from tools.record import VehicleRecording, read_recording

HELP = "draw the paper-style figures of a recording (PNG files)"

MODE_COLOURS = {"HOLD": "#dde8f5", "POSITION": "#dde8f5", "TAKEOFF": "#e3f2dc", "LAND": "#f5ecd7",
                "OFFBOARD": "#efe0f2", "TRAJECTORY": "#f2efdc"}
EVENT_COLOURS = {"refused": "tab:red", "failsafe": "tab:red", "fault": "tab:red", "armed": "black",
                 "disarmed": "black"}
AXES = ("x", "y", "z")
_DPI = 110


def _figure(height_in: float) -> Figure:
    return Figure(figsize=(9, height_in), layout="constrained")


def _mode_spans(rec: VehicleRecording) -> list[tuple[float, float, str]]:
    """(start [s], end [s], mode name) from the status topic."""
    status = rec.topics.get("status")
    if status is None or not len(status.time_s):
        return []
    t = status.time_s
    codes = status.fields["mode"].astype(int)
    spans, start = [], 0
    for i in range(1, len(codes) + 1):
        if i == len(codes) or codes[i] != codes[start]:
            end = t[i] if i < len(codes) else t[-1]
            spans.append((t[start], end, FLIGHT_MODES[codes[start]]))
            start = i
    return spans


def _decorate(ax, rec: VehicleRecording, spans: list[tuple[float, float, str]]) -> None:
    """Shade the flight modes and mark the events on a time axis."""
    for t0, t1, mode in spans:
        ax.axvspan(t0, t1, color=MODE_COLOURS.get(mode, "#eeeeee"), alpha=0.6, lw=0, zorder=0)
    for e in rec.events:
        ax.axvline(e.time_s, color=EVENT_COLOURS.get(e.kind, "0.55"), lw=0.7, ls=":", zorder=1)
    ax.grid(True, lw=0.3)


def _series(fig: Figure, rec, spans, rows: list[tuple[str, Callable[[object], None]]], title: str) -> Figure:
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (ylabel, draw) in zip(axes, rows):
        _decorate(ax, rec, spans)
        draw(ax)
        ax.set_ylabel(ylabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize="small", ncol=4)
    axes[-1].set_xlabel("simulated time [s]")
    fig.suptitle(f"{title} (system {rec.system_id})")
    return fig


def _lines(topic, name: str, labels: tuple[str, ...], first_column: int = 0):
    """Draw columns first_column.. of a field, one labelled line each."""
    def draw(ax) -> None:
        values = topic.fields[name]
        for i, label in enumerate(labels):
            ax.plot(topic.time_s, values[:, first_column + i], lw=1.0, label=label, color=f"C{i}")
    return draw


def _euler(rotations) -> np.ndarray:
    """(n, 3, 3) rotation matrices -> (n, 3) roll, pitch, yaw [rad], yaw unwrapped."""
    out = np.array([rot_to_euler_rpy(np.ascontiguousarray(r)) if np.all(np.isfinite(r)) else np.full(3, np.nan)
                    for r in rotations]).reshape(-1, 3)
    out[:, 2] = np.unwrap(out[:, 2])
    return out


def fig_tracking_errors(rec, spans) -> Figure:
    c = rec.topics["controller"]
    return _series(_figure(6), rec, spans, [
        ("e_p [m]", _lines(c, "e_p_W_m", tuple(f"e_p,{a}" for a in AXES))),
        ("e_R [rad]", _lines(c, "e_R_rad", tuple(f"e_R,{a}" for a in AXES))),
    ], "Tracking errors (Fig. 6e-f, 9c-d)")


def fig_reference(rec, spans) -> Figure:
    r, s = rec.topics["reference"], rec.topics["truth"]
    eta_d, eta = _euler(r.fields["R_WD"]), _euler(quat_to_rot(q) for q in s.fields["q_WB"])

    def position(ax) -> None:
        for i, a in enumerate(AXES):
            ax.plot(r.time_s, r.fields["p_W_m"][:, i], lw=1.0, color=f"C{i}", label=f"p_d,{a}")
            ax.plot(s.time_s, s.fields["p_W_m"][:, i], "--", lw=0.8, color=f"C{i}", label=f"p_{a}")

    def attitude(ax) -> None:
        for i, a in enumerate(("roll", "pitch", "yaw")):
            ax.plot(r.time_s, eta_d[:, i], lw=1.0, color=f"C{i}", label=f"{a}_d")
            ax.plot(s.time_s, eta[:, i], "--", lw=0.8, color=f"C{i}", label=a)

    return _series(_figure(6), rec, spans, [("position [m]", position), ("eta [rad]", attitude)],
                   "Reference p_d, eta_d (solid) and flown (dashed) (Fig. 9a-b)")


def fig_estimate(rec, spans) -> Figure:
    """The estimate against the truth (both topics are published on the same ticks)."""
    e, s = rec.topics["estimate"], rec.topics["truth"]
    n = min(len(e.time_s), len(s.time_s))
    t = e.time_s[:n]
    dq = [quat_to_rot(a).T @ quat_to_rot(b) for a, b in zip(s.fields["q_WB"][:n], e.fields["q_WB"][:n])]
    angle = np.degrees(np.arccos(np.clip((np.trace(np.array(dq), axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))

    def position(ax) -> None:
        for i, a in enumerate(AXES):
            ax.plot(t, e.fields["p_W_m"][:n, i] - s.fields["p_W_m"][:n, i], lw=1.0, color=f"C{i}", label=f"p_{a}")

    def velocity(ax) -> None:
        for i, a in enumerate(AXES):
            ax.plot(t, e.fields["v_W_mps"][:n, i] - s.fields["v_W_mps"][:n, i], lw=1.0, color=f"C{i}", label=f"v_{a}")

    return _series(_figure(7), rec, spans, [
        ("position [m]", position), ("velocity [m/s]", velocity),
        ("attitude [deg]", lambda ax: ax.plot(t, angle, lw=1.0, color="C3")),
    ], "Estimate less truth")


def fig_h(rec, spans) -> Figure:
    c = rec.topics["controller"]
    return _series(_figure(3.5), rec, spans, [
        ("H(w)", lambda ax: ax.plot(c.time_s, c.fields["H"], lw=1.0, color="C3")),
    ], "Null-space cost H(w), eq (18) (Fig. 6a)")


def fig_w_norm(rec, spans) -> Figure:
    c = rec.topics["controller"]
    norm = np.linalg.norm(c.fields["w"], axis=1)
    return _series(_figure(3.5), rec, spans, [
        ("||w|| [rad^2/s^2]", lambda ax: ax.plot(c.time_s, norm, lw=1.0, color="C0")),
    ], "||w|| (Fig. 6b)")


def fig_tilt(rec, spans) -> Figure:
    s, c = rec.topics["truth"], rec.topics["controller"]

    def tilt(ax) -> None:
        for i in range(4):
            ax.plot(s.time_s, s.fields["tilt_rad"][:, i], lw=1.0, color=f"C{i}", label=f"alpha_{i + 1}")
            ax.plot(c.time_s, c.fields["alpha_rad"][:, i], ":", lw=0.8, color=f"C{i}")

    return _series(_figure(4), rec, spans, [("alpha [rad]", tilt)],
                   "Tilt angles alpha (solid) and commands (dotted) (Fig. 6c-d)")


def fig_outputs(rec, spans) -> Figure:
    a = rec.topics["actuators"]
    return _series(_figure(6), rec, spans, [
        ("ESC outputs 1-4 [us]", _lines(a, "outputs_us", tuple(f"out {i}" for i in range(1, 5)))),
        ("servo outputs 5-8 [us]", _lines(a, "outputs_us", tuple(f"out {i}" for i in range(5, 9)), first_column=4)),
    ], "The 8 actuator outputs")


def fig_timeline(rec, spans) -> Figure:
    fig = _figure(2.0 + 0.25 * len(rec.events))
    ax = fig.subplots()
    _decorate(ax, rec, spans)
    modes = dict.fromkeys(m for *_, m in spans)
    handles = [Patch(color=MODE_COLOURS.get(mode, "#eeeeee"), label=mode) for mode in modes]
    status = rec.topics.get("status")
    if status is not None:
        handles += ax.step(status.time_s, status.fields["armed"], where="post", color="black", lw=1.0,
                           label="armed")
    n = max(len(rec.events), 1)
    for i, e in enumerate(rec.events):
        y = 1.15 + 0.9 * (n - i) / n
        ax.plot([e.time_s], [y], "o", ms=3, color=EVENT_COLOURS.get(e.kind, "0.35"))
        ax.annotate(f"{e.time_s:.2f} s  {e.text}", (e.time_s, y), fontsize=7, xytext=(4, -3),
                    textcoords="offset points", color=EVENT_COLOURS.get(e.kind, "0.15"))
    ax.set_ylim(-0.1, 2.2)
    ax.set_yticks([0, 1], ["disarmed", "armed"])
    ax.set_xlabel("simulated time [s]")
    ax.legend(handles=handles, loc="lower right", fontsize="small", ncol=6)
    fig.suptitle(f"Modes and events (system {rec.system_id})")
    return fig


FIGURES: dict[str, tuple[tuple[str, ...], Callable]] = {
    "tracking_errors": (("controller",), fig_tracking_errors),
    "reference": (("reference", "truth"), fig_reference),
    "H": (("controller",), fig_h),
    "w_norm": (("controller",), fig_w_norm),
    "tilt": (("truth", "controller"), fig_tilt),
    "estimate": (("estimate", "truth"), fig_estimate),
    "outputs": (("actuators",), fig_outputs),
    "timeline": ((), fig_timeline),
}


def plot_vehicle(rec: VehicleRecording, out_dir: Path, dpi: int = _DPI) -> list[Path]:
    """Draw every figure whose topics the recording has; returns the PNG paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    spans = _mode_spans(rec)
    paths = []
    for name, (needs, draw) in FIGURES.items():
        if not all(t in rec.topics and len(rec.topics[t].time_s) for t in needs):
            continue
        fig = draw(rec, spans)
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        paths.append(path)
    return paths


def plot_recording(path: str | Path, out_dir: str | Path | None = None, system_id: int | None = None,
                   dpi: int = _DPI) -> list[Path]:
    """All figures of a recording; out_dir defaults to <file>-plots beside it."""
    path = Path(path)
    out = Path(out_dir) if out_dir is not None else path.with_name(path.stem + "-plots")
    vehicles = read_recording(path)
    if system_id is not None:
        if system_id not in vehicles:
            raise ValueError(f"{path}: no vehicle with system id {system_id} (has {sorted(vehicles)})")
        vehicles = {system_id: vehicles[system_id]}
    if not vehicles:
        raise ValueError(f"{path}: no tiltquad samples")
    paths = []
    for sid, rec in sorted(vehicles.items()):
        paths += plot_vehicle(rec, out if len(vehicles) == 1 else out / f"system{sid}", dpi)
    return paths


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an MCAP file written by tiltquad record")
    parser.add_argument("-o", "--out", default=None,
                        help="output folder (default: beside the file, its name less .mcap plus -plots)")
    parser.add_argument("--system-id", type=int, default=None, help="only this vehicle")
    parser.add_argument("--dpi", type=int, default=_DPI)


def run(args: argparse.Namespace) -> int:
    try:
        with warnings.catch_warnings(record=True, action="always") as caught:
            paths = plot_recording(args.file, args.out, args.system_id, args.dpi)
    except (OSError, ValueError) as exc:
        print(f"tiltquad plot: {exc}")
        return 1
    for warning in caught:
        print(f"tiltquad plot: {warning.message}")
    for p in paths:
        print(p)
    return 0
