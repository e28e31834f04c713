"""The battery: a simulated pack and the monitor that reports it (PX4's battery library), stepped
between ticks at the commander's rate.

Two packs, as SIM_BAT_DRAIN says:
- 0 (the default): a LiPo pack of BAT1_N_CELLS cells and BAT1_CAPACITY, drained by the electrical
  power the vehicle draws: each motor's mechanical power k_m |w|^3 (the drag torque k_m w^2 times
  the ESC's measured speed) over SIM_MOTOR_EFF, plus SIM_AVIONICS_W. Its terminal voltage is the
  open-circuit voltage of OCV_CELL_V less the sag I R (BAT1_R_INTERNAL), with the current I that
  delivers the power at that voltage. The monitor counts the charge drawn (an exact current
  sensor): remaining = 1 - drawn / capacity.
- > 0: PX4 SITL's battery simulator (simulation/battery_simulator): armed, the charge falls
  linearly from 100 % to 0 % in SIM_BAT_DRAIN seconds, never below SIM_BAT_MIN_PCT; disarmed it
  is full again; voltage linear in the charge between BAT1_V_EMPTY and BAT1_V_CHARGED per cell;
  current -1 A ("no current sensor").
The motors do not feel the pack: its voltage does not limit their speed.

A battery fault (`forced_empty`, MAV_CMD_INJECT_FAILURE battery OFF) makes the monitor read the
pack empty, BAT1_V_EMPTY a cell and nothing remaining, as PX4 SITL's simulator forces it; the
pack itself drains on.

The monitor's warning is PX4's (battery.cpp determineWarning): remaining below BAT_LOW_THR,
BAT_CRIT_THR, BAT_EMERGEN_THR, once the battery has been connected for 2 s. SIM_BAT_ENABLE = 0 or
BAT1_SOURCE = -1: no battery (telemetry says so: voltage unknown, remaining -1).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from firmware_sim.records import field_view

#: battery_status_s warnings (the numbers MAVLink's MAV_BATTERY_CHARGE_STATE is one more than).
WARNING_NONE, WARNING_LOW, WARNING_CRITICAL, WARNING_EMERGENCY = 0, 1, 2, 3
#: A typical LiPo cell's resting voltage [V] at 0, 10, ..., 100 % charge (the common RC chart, 3.27 V
#: empty to 4.20 V full): the curve's shape, scaled so that 0 % is BAT1_V_EMPTY and 100 % BAT1_V_CHARGED.
OCV_CELL_V = (3.27, 3.69, 3.73, 3.77, 3.80, 3.84, 3.87, 3.95, 4.02, 4.11, 4.20)
#: PX4 warns only once the battery has been connected this long (battery.cpp) [us].
WARNING_DELAY_US = 2_000_000
#: The pack and its monitor are sampled at most this often [Hz]: the drain is integrated over the
#: interval, and the monitor's figures change over seconds.
BATTERY_MAX_HZ = 10
#: PX4 SITL's simulated current [A]: "no current sensor".
SITL_CURRENT_A = -1.0
_MAH_PER_AS = 1000.0 / 3600.0

BATTERY = np.dtype([
    ("connected", "u1"),
    ("cells", "u1"),
    ("voltage_V", "f8"),                    # at the terminals
    ("current_A", "f8"),
    ("remaining", "f8"),                    # 0..1, the monitor's
    ("discharged_mAh", "f8"),
    ("time_remaining_s", "f8"),             # at the present current; NaN: unknown
    ("warning", "u1"),                      # WARNING_*
    ("connected_us", "i8"),                 # since when
])


def open_circuit_voltage_V(charge: float, cells: int, v_empty: float, v_charged: float) -> float:
    """The pack's resting voltage at a charge of 0..1 (OCV_CELL_V, scaled to BAT1_V_EMPTY..V_CHARGED)."""
    x = min(max(charge, 0.0), 1.0) * (len(OCV_CELL_V) - 1)
    i = min(int(x), len(OCV_CELL_V) - 2)
    cell = OCV_CELL_V[i] + (x - i) * (OCV_CELL_V[i + 1] - OCV_CELL_V[i])
    shape = (cell - OCV_CELL_V[0]) / (OCV_CELL_V[-1] - OCV_CELL_V[0])
    return cells * (v_empty + shape * (v_charged - v_empty))


def terminal(open_circuit_V: float, power_W: float, resistance_ohm: float) -> tuple[float, float]:
    """(voltage, current) of a source of open-circuit voltage E and internal resistance R delivering
    power P: V = E - I R with V I = P, the larger root; beyond the most it can give (E^2 / 4R), that."""
    if resistance_ohm <= 0.0 or power_W <= 0.0:
        return open_circuit_V, (power_W / open_circuit_V if open_circuit_V > 0.0 else 0.0)
    discriminant = open_circuit_V * open_circuit_V - 4.0 * power_W * resistance_ohm
    voltage = 0.5 * (open_circuit_V + math.sqrt(max(discriminant, 0.0)))
    return voltage, (power_W / voltage if voltage > 0.0 else 0.0)


def warning_of(remaining: float, params) -> int:
    """PX4's determineWarning."""
    if remaining < params["BAT_EMERGEN_THR"]:
        return WARNING_EMERGENCY
    if remaining < params["BAT_CRIT_THR"]:
        return WARNING_CRITICAL
    if remaining < params["BAT_LOW_THR"]:
        return WARNING_LOW
    return WARNING_NONE


class Battery:
    """The pack and its monitor, writing the state's battery record; `step` at its rate."""

    def __init__(self, params, state: np.void, plant: Callable[[], np.void]) -> None:
        """state: the board's BOARD_STATE record (the ESCs' speeds, arming; writes "battery");
        plant: the simulated vehicle's model (its drag coefficient k_m)."""
        self._params = params
        self._b = {name: field_view(state, f"battery.{name}") for name in BATTERY.names}
        self._esc_speed_radps, self._armed = field_view(state, "esc.speed_radps"), field_view(state, "status.armed")
        self._plant = plant
        self._last_us: int | None = None
        self._sitl_charge = 1.0
        self.forced_empty = False
        self.step(int(state["time_us"]))

    def step(self, time_us: int) -> None:
        p, b = self._params, self._b
        dt_s = 0.0 if self._last_us is None else (time_us - self._last_us) * 1e-6
        self._last_us = time_us
        if not p["SIM_BAT_ENABLE"] or p["BAT1_SOURCE"] < 0:
            b["connected"][0], b["warning"][0], b["connected_us"][0] = 0, WARNING_NONE, 0
            return
        if not b["connected"].item():
            b["connected"][0], b["connected_us"][0] = 1, time_us
        cells = int(p["BAT1_N_CELLS"])
        b["cells"][0] = cells
        if p["SIM_BAT_DRAIN"] > 0.0:
            self._sitl(dt_s, cells)
        else:
            self._pack(dt_s, cells)
        if self.forced_empty:
            b["voltage_V"][0], b["remaining"][0], b["time_remaining_s"][0] = cells * p["BAT1_V_EMPTY"], 0.0, 0.0
        warming_up = time_us - b["connected_us"].item() < WARNING_DELAY_US
        b["warning"][0] = WARNING_NONE if warming_up else warning_of(b["remaining"].item(), p)

    def _pack(self, dt_s: float, cells: int) -> None:
        p, b = self._params, self._b
        capacity_mAh = p["BAT1_CAPACITY"]
        k_m = float(self._plant()["k_m_Nms2"])
        mechanical_W = sum(k_m * abs(w) ** 3 for w in self._esc_speed_radps.tolist())
        power_W = mechanical_W / p["SIM_MOTOR_EFF"] + p["SIM_AVIONICS_W"]
        discharged_mAh = b["discharged_mAh"].item()
        ocv = open_circuit_voltage_V(max(1.0 - discharged_mAh / capacity_mAh, 0.0), cells, p["BAT1_V_EMPTY"],
                                     p["BAT1_V_CHARGED"])
        voltage, current = terminal(ocv, power_W, p["BAT1_R_INTERNAL"])
        discharged_mAh += current * dt_s * _MAH_PER_AS
        remaining = max(1.0 - discharged_mAh / capacity_mAh, 0.0)
        b["voltage_V"][0], b["current_A"][0], b["discharged_mAh"][0] = voltage, current, discharged_mAh
        b["remaining"][0] = remaining
        b["time_remaining_s"][0] = remaining * capacity_mAh / (current * _MAH_PER_AS) if current > 0.0 else math.nan

    def _sitl(self, dt_s: float, cells: int) -> None:
        """BatterySimulator::Run, as PX4 writes it."""
        p, b = self._params, self._b
        if self._armed.item():
            self._sitl_charge -= dt_s / p["SIM_BAT_DRAIN"]
        else:
            self._sitl_charge = 1.0
        self._sitl_charge = max(self._sitl_charge, p["SIM_BAT_MIN_PCT"] / 100.0)
        v_empty, v_charged = p["BAT1_V_EMPTY"], p["BAT1_V_CHARGED"]
        b["voltage_V"][0] = cells * (v_empty + self._sitl_charge * (v_charged - v_empty))
        b["current_A"][0] = SITL_CURRENT_A
        b["discharged_mAh"][0] += SITL_CURRENT_A * dt_s * _MAH_PER_AS
        b["remaining"][0] = self._sitl_charge
        b["time_remaining_s"][0] = math.nan
