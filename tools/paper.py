"""`tiltquad paper`: the paper's two simulations, flown by the emulated vehicle, figures and metrics.

Simulation 1 (0.94 pi about X_B, null-space term on and off) and simulation 2 (the square
V1..V5), each with ideal actuators and with the default ESC/servo lags; then the same with
the accelerations taken from the control model as the paper suggests (_model), and that
with the neglected torques fed forward (_comp). See FAMILIES.

Each run is the firmware's own tick (firmware_sim.vehicle): the vehicle starts in the air at
rest on the trajectory's first pose with w = w_rest, as the paper does, and flies it in
TRAJECTORY mode, PAPER_ALTITUDE_M above the ground, with the paper's actuators (PAPER_OUTPUTS):
continuous outputs, and tilts free to turn beyond +-pi (the _model runs of simulation 1 need
up to 260 degrees; with the default servo range of +-pi they saturate and diverge); and with
the paper's assumption that the law reads the true state (PAPER_TRUTH).

`--sensors` flies simulation 1 (null-space term on), simulation 2 and a hover again on the
sensors and the estimator (SENSOR_RUNS, default actuators), beside the same on the true
state; their errors are the truth's against the reference (the law's own are against its
estimate), with the estimate's against the truth.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from controller.rotations import quat_to_rot, rot_to_euler_rpy, so3_log
from controller.trajectories import PAPER_SIM2_LIMITS, PoseTrajectory, paper_simulation_1, paper_simulation_2
from firmware_sim.params import ParameterTable
from firmware_sim.plant import PLANT
from firmware_sim.vehicle import Vehicle

HELP = "reproduce the paper's simulations 1 and 2 on the full plant (figures + metrics)"

METRICS = ("max_e_p_m", "rms_e_p_m", "max_e_R_rad", "rms_e_R_rad", "final_e_p_m", "final_e_R_rad",
           "mean_H", "mean_norm_w", "min_rotor_speed_radps", "max_rotor_speed_radps", "min_sigma_A")
#: The paper's vehicle flies in free space: its paths are flown this high above the ground.
PAPER_ALTITUDE_M = 10.0
#: Actuator parameters that make the ESCs and servos ideal (the paper's assumption).
IDEAL_ACTUATORS = {"ESC_TAU": 0.0, "SRV_TAU": 0.0, "SRV_RATE_MAX": 100.0}
#: The paper's actuators, in every run: continuous outputs, and tilt servos spanning +-2 pi.
PAPER_OUTPUTS = {"PWM_RES_US": 0.0, "SRV_RAD_PER_US": 2.0 * math.pi / 500.0}
#: The paper's state: the law reads the plant's true state.
PAPER_TRUTH = {"SIM_EST_TRUTH": 1}
#: Metrics of the runs on the sensors, from the truth (SENSOR_METRICS) and of the estimate.
SENSOR_METRICS = ("max_e_p_m", "rms_e_p_m", "final_e_p_m", "max_e_R_rad", "rms_e_R_rad", "final_e_R_rad",
                  "max_est_p_m", "max_est_R_rad")
#: The hover of the sensor runs [s].
HOVER_S = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/paper"), help="folder for the PNG figures")
    parser.add_argument("--json", action="store_true",
                        help="print the metrics as JSON, alone on stdout (the figures still go to --out)")
    parser.add_argument("--no-figures", action="store_true", help="skip drawing the figures")
    parser.add_argument("--no-comp", action="store_true", help="skip the _model and _comp runs")
    parser.add_argument("--sensors", action="store_true",
                        help="also fly sim 1, sim 2 and a hover on the sensors and the estimator, beside the truth")


class FlightLog:
    """The vehicle's state after every tick: a task at the tick rate, so that it records the same
    history however the vehicle is stepped. Arrays of n rows, one per tick."""

    def __init__(self, vehicle: Vehicle, n_ticks: int) -> None:
        self._vehicle = vehicle
        self.n = 0
        self.t_s = np.zeros(n_ticks)
        self.truth = np.zeros(n_ticks, PLANT)                    # the plant, after the tick
        self.reference = np.zeros(n_ticks, vehicle.state["reference"].dtype)   # the tick's sample
        self.control = np.zeros(n_ticks, vehicle.state["control"].dtype)       # the law after the tick
        self.estimate = np.zeros(n_ticks, vehicle.state["estimate"].dtype)     # what it flew on
        self.rotor_speed_radps = np.zeros((n_ticks, 4))           # the ESCs' speeds
        self.tilt_rad = np.zeros((n_ticks, 4))                    # the servos' angles
        vehicle.add_task(vehicle.tick_hz, self._record)

    def _record(self, time_us: int) -> None:
        i, s = self.n, self._vehicle.state
        if i < len(self.t_s):
            self.t_s[i] = time_us * 1e-6
            self.truth[i], self.reference[i], self.control[i] = s["truth"], s["reference"], s["control"]
            self.estimate[i] = s["estimate"]
            self.rotor_speed_radps[i], self.tilt_rad[i] = s["esc"]["speed_radps"], s["servo"]["tilt_rad"]
            self.n += 1

    @property
    def norm_w(self) -> np.ndarray:
        return np.linalg.norm(self.control["w"], axis=1)


def fly(trajectory: PoseTrajectory, overrides: dict[str, float]) -> FlightLog:
    """The vehicle flying trajectory, PAPER_ALTITUDE_M up, with the paper's outputs and state and
    overrides."""
    vehicle = Vehicle(ParameterTable({**PAPER_OUTPUTS, **PAPER_TRUTH, **overrides}))
    lifted = trajectory.lifted(PAPER_ALTITUDE_M)
    n_ticks = int(round(lifted.duration_s * vehicle.tick_hz))
    vehicle.fly_trajectory(lifted)
    log = FlightLog(vehicle, n_ticks)
    vehicle.step(n_ticks)
    return log


def metrics(log: FlightLog) -> dict[str, float]:
    """The summary of one run (errors as vector norms)."""
    e_p = np.linalg.norm(log.control["e_p_W_m"], axis=1)
    e_R = np.linalg.norm(log.control["e_R_rad"], axis=1)
    speeds = np.abs(log.rotor_speed_radps)
    sigma = log.control["sigma_min_A"]
    return {
        "max_e_p_m": float(e_p.max()), "rms_e_p_m": float(np.sqrt(np.mean(e_p**2))),
        "max_e_R_rad": float(e_R.max()), "rms_e_R_rad": float(np.sqrt(np.mean(e_R**2))),
        "final_e_p_m": float(e_p[-1]), "final_e_R_rad": float(e_R[-1]),
        "mean_H": float(np.mean(log.control["H"])), "mean_norm_w": float(np.mean(log.norm_w)),
        "min_rotor_speed_radps": float(speeds.min()), "max_rotor_speed_radps": float(speeds.max()),
        "min_sigma_A": float(sigma[sigma > 0.0].min()),
    }


def _angles_rad(R_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """The angle between each rotation of R_a (n, 3, 3) and each attitude of q_b (n, 4)."""
    return np.array([np.linalg.norm(so3_log(np.ascontiguousarray(a.T) @ quat_to_rot(b))) for a, b in zip(R_a, q_b)])


def true_metrics(log: FlightLog) -> dict[str, float]:
    """The truth's errors against the reference, and the estimate's against the truth."""
    e_p = np.linalg.norm(log.reference["p_W_m"] - log.truth["p_W_m"], axis=1)
    e_R = _angles_rad(log.reference["R_WD"], log.truth["q_WB"])
    est_p = np.linalg.norm(log.estimate["p_W_m"] - log.truth["p_W_m"], axis=1)
    est_R = _angles_rad(np.array([quat_to_rot(q) for q in log.truth["q_WB"]]), log.estimate["q_WB"])
    return {"max_e_p_m": float(e_p.max()), "rms_e_p_m": float(np.sqrt(np.mean(e_p ** 2))),
            "final_e_p_m": float(e_p[-1]), "max_e_R_rad": float(e_R.max()),
            "rms_e_R_rad": float(np.sqrt(np.mean(e_R ** 2))), "final_e_R_rad": float(e_R[-1]),
            "max_est_p_m": float(est_p.max()), "max_est_R_rad": float(est_R.max())}


# Hover after the motion, so the errors can be seen to converge.
HOVER_END_S = 5.0

#: Run families: suffix -> overrides.
#: "" the law with the accelerations of eqs (15), (17) measured (the firmware's IMU);
#: "_model" the paper's sensorless suggestion below eq (17), accelerations from the model (7);
#: "_comp" that, with the torques the model neglects fed forward.
FAMILIES: dict[str, dict[str, float]] = {
    "": {"CTL_ACC_FB": 1},
    "_model": {"CTL_ACC_FB": 0},
    "_comp": {"CTL_ACC_FB": 0, "CTL_COMP": 1},
}


def run_all(include_comp: bool = True) -> dict[str, FlightLog]:
    """Every run of the reproduction, by name (sim1_null_on_ideal, ..., sim2_lag_comp)."""
    sims = {"sim1_null_on": (paper_simulation_1(hover_end_s=HOVER_END_S), None),
            "sim1_null_off": (paper_simulation_1(hover_end_s=HOVER_END_S), 0.0),
            "sim2": (paper_simulation_2(hover_end_s=HOVER_END_S), None)}
    logs: dict[str, FlightLog] = {}
    families = FAMILIES if include_comp else {"": FAMILIES[""]}
    for suffix, family_overrides in families.items():
        for name, (trajectory, k_h) in sims.items():
            for actuators in ("ideal", "lag"):
                overrides = {**family_overrides, **(IDEAL_ACTUATORS if actuators == "ideal" else {})}
                if k_h is not None:
                    overrides["CTL_KH"] = k_h
                logs[f"{name}_{actuators}{suffix}"] = fly(trajectory, overrides)
    return logs


def sensor_runs() -> dict[str, dict[str, FlightLog]]:
    """SENSOR_RUNS (sim 1 with the null-space term, sim 2, a hover; default actuators), each on the
    true state and on the sensors: name -> {"truth": log, "sensors": log}."""
    runs = {"sim1_null_on_lag": paper_simulation_1(hover_end_s=HOVER_END_S),
            "sim2_lag": paper_simulation_2(hover_end_s=HOVER_END_S),
            "hover_lag": PoseTrajectory(((0.0, 0.0, 0.0),), (np.eye(3),), PAPER_SIM2_LIMITS, hover_end_s=HOVER_S)}
    return {name: {"truth": fly(trajectory, {}), "sensors": fly(trajectory, {"SIM_EST_TRUTH": 0})}
            for name, trajectory in runs.items()}


def draw_sensor_figures(runs: dict[str, dict[str, FlightLog]], out: Path) -> list[Path]:
    """Per run: the truth's position and attitude errors, on the true state and on the sensors."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, logs in runs.items():
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for label, log, style in (("true state", logs["truth"], "b-"), ("sensors", logs["sensors"], "r-")):
            axes[0].plot(log.t_s, np.linalg.norm(log.reference["p_W_m"] - log.truth["p_W_m"], axis=1), style,
                         lw=0.8, label=label)
            axes[1].plot(log.t_s[::10], np.degrees(_angles_rad(log.reference["R_WD"][::10], log.truth["q_WB"][::10])),
                         style, lw=0.8, label=label)
        axes[0].set(ylabel="|p_d - p| [m]", title=f"{name}: on the true state and on the sensors")
        axes[1].set(ylabel="attitude error [deg]", xlabel="t [s]")
        for ax in axes:
            ax.legend()
            ax.grid(True, alpha=0.3)
        path = out / f"sensors_{name}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def draw_figures(logs: dict[str, FlightLog], out: Path) -> list[Path]:
    """Figures like the paper's Fig. 5, 6(a-f) and 9(a-d), as PNG files."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name):
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    for act in ("ideal", "lag"):
        on, off = logs[f"sim1_null_on_{act}"], logs[f"sim1_null_off_{act}"]
        theta = np.array([rot_to_euler_rpy(R)[0] for R in on.reference["R_WD"][::10]])
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.plot(on.t_s[::10], np.unwrap(theta))
        ax.set(xlabel="t [s]", ylabel="theta [rad]", title="Fig. 5: theta(t), simulation 1")
        save(fig, f"fig5_theta_{act}.png")

        fig, axes = plt.subplots(3, 2, figsize=(11, 9))
        axes[0, 0].plot(on.t_s, on.control["H"], "r--", label="with z (i)")
        axes[0, 0].plot(off.t_s, off.control["H"], "b-", label="without z (ii)")
        axes[0, 0].set(ylabel="H(w)", title="6(a) H(w)")
        axes[0, 1].plot(on.t_s, on.norm_w, "r--", label="with z (i)")
        axes[0, 1].plot(off.t_s, off.norm_w, "b-", label="without z (ii)")
        axes[0, 1].set(ylabel="||w|| [rad^2/s^2]", title="6(b) ||w||")
        for ax in axes[0]:
            ax.legend()
        alphas, xyz = [f"alpha_{i}" for i in range(1, 5)], ["x", "y", "z"]
        axes[1, 0].plot(on.t_s, on.tilt_rad, label=alphas)
        axes[1, 0].set(ylabel="alpha [rad]", title="6(c) tilt angles, with z (i)")
        axes[1, 1].plot(off.t_s, off.tilt_rad, label=alphas)
        axes[1, 1].set(ylabel="alpha [rad]", title="6(d) tilt angles, without z (ii)")
        axes[2, 0].plot(on.t_s, on.control["e_p_W_m"], label=xyz)
        axes[2, 0].set(ylabel="e_p [m]", title="6(e) position error, with z (i)")
        axes[2, 1].plot(on.t_s, on.control["e_R_rad"], label=xyz)
        axes[2, 1].set(ylabel="e_R [rad]", title="6(f) orientation error, with z (i)")
        for ax in axes[1:].flat:
            ax.legend(fontsize="small")
        for ax in axes.flat:
            ax.set_xlabel("t [s]")
            ax.grid(True, alpha=0.3)
        save(fig, f"fig6_sim1_{act}.png")

        sq = logs[f"sim2_{act}"]
        eta = np.array([rot_to_euler_rpy(R) for R in sq.reference["R_WD"]])
        fig, axes = plt.subplots(2, 2, figsize=(11, 6))
        axes[0, 0].plot(sq.t_s, sq.reference["p_W_m"] - [0.0, 0.0, PAPER_ALTITUDE_M], label=xyz)
        axes[0, 0].set(ylabel="p_d [m]", title="9(a) desired position x, y, z")
        axes[0, 1].plot(sq.t_s, eta, label=["roll", "pitch", "yaw"])
        axes[0, 1].set(ylabel="eta_d [rad]", title="9(b) desired roll, pitch, yaw")
        axes[1, 0].plot(sq.t_s, sq.control["e_p_W_m"], label=xyz)
        axes[1, 0].set(ylabel="e_p [m]", title="9(c) position error")
        axes[1, 1].plot(sq.t_s, sq.control["e_R_rad"], label=xyz)
        axes[1, 1].set(ylabel="e_R [rad]", title="9(d) orientation error")
        for ax in axes.flat:
            ax.legend(fontsize="small")
            ax.set_xlabel("t [s]")
            ax.grid(True, alpha=0.3)
        save(fig, f"fig9_sim2_{act}.png")
    return written


def format_table(table: dict[str, dict[str, float]]) -> str:
    short = ("max_e_p_m", "rms_e_p_m", "max_e_R_rad", "final_e_p_m", "final_e_R_rad", "mean_H", "mean_norm_w",
             "min_rotor_speed_radps", "max_rotor_speed_radps", "min_sigma_A")
    width = max(len(name) for name in table)
    lines = ["run".ljust(width) + "".join(f"{k:>22}" for k in short)]
    for name, row in table.items():
        lines.append(name.ljust(width) + "".join(f"{row[k]:>22.4g}" for k in short))
    return "\n".join(lines)


def comp_summary(table: dict[str, dict[str, float]]) -> dict[str, float]:
    """How much the feedforward cuts the errors of the sensorless law (_comp against _model)."""
    cuts = {}
    for name in table:
        if name.endswith("_model") and name.replace("_model", "_comp") in table:
            twin = table[name.replace("_model", "_comp")]
            for key in ("max_e_p_m", "rms_e_p_m", "max_e_R_rad", "rms_e_R_rad"):
                base = table[name][key]
                cuts[f"{name.removesuffix('_model')}:{key}"] = 1.0 - twin[key] / base if base > 0 else math.nan
    return cuts


def format_sensor_table(table: dict[str, dict[str, dict[str, float]]]) -> str:
    """Each run on the true state and on the sensors, a row each."""
    width = max(len(name) for name in table) + 9
    lines = ["run".ljust(width) + "".join(f"{k:>15}" for k in SENSOR_METRICS)]
    for name, columns in table.items():
        for state, row in columns.items():
            lines.append(f"{name} {state}".ljust(width) + "".join(f"{row[k]:>15.4g}" for k in SENSOR_METRICS))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    logs = run_all(include_comp=not args.no_comp)
    table = {name: metrics(log) for name, log in logs.items()}
    sensors = sensor_runs() if args.sensors else {}
    sensor_table = {name: {state: true_metrics(log) for state, log in pair.items()} for name, pair in sensors.items()}
    figures = [] if args.no_figures else (draw_figures(logs, args.out)
                                          + (draw_sensor_figures(sensors, args.out) if sensors else []))
    if args.json:               # stdout is the JSON alone; the figures are in --out all the same
        print(json.dumps({"runs": table, "comp_cuts": comp_summary(table),
                          **({"sensors": sensor_table} if sensors else {})}, indent=2))
        return 0
    print(format_table(table))
    cuts = comp_summary(table)
    if cuts:
        print("the feedforward (_comp) against the sensorless law (_model):")
        for key, cut in cuts.items():
            print(f"  cuts {key} by {100 * cut:.0f} %")
    if sensors:
        print("on the true state and on the sensors (errors of the truth; est_: of the estimate):")
        print(format_sensor_table(sensor_table))
    for path in figures:
        print(f"wrote {path}")
    return 0
