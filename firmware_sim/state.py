"""The board's typed state and configuration: what the tick reads and writes, and what the
outside world (telemetry, zenoh, tests) reads back.

BOARD_STATE is a numpy structured dtype, one record per vehicle, whose fields carry frame and
unit in their names; BOARD_CONFIG holds the parameter table packed for the tick. Readers take
`Vehicle.state` (a read-only view of the live record) and read fields by name, e.g.
state["truth"]["p_W_m"] or state["control"]["e_R_rad"]; nothing outside firmware_sim writes it.

    time_us, tick       the simulated clock [us] and the ticks run
    truth               the plant (plant.PLANT): p, v, q, omega, a, specific force, on_ground
    propellers          the propeller groups' motion the plant is driven by (plant.PROPELLERS)
    esc, servo          the actuator models' state (actuators.ESC, actuators.SERVO)
    sensors             the sensors' readings, generator, faults and health (sensors.SENSORS)
    estimator           the complementary filter's state and status (estimator.ESTIMATOR)
    estimate            what the law feeds back (controller.law.ESTIMATE): the estimator's
                        output, or the truth (SIM_EST_TRUTH)
    imu_memory          the truth path's last velocity and body rate, from which its
                        accelerations are differenced
    reference           the reference sample of the tick (controller.reference_eval.REFERENCE)
    control             the law's state and outputs (controller.law.CONTROL)
    drive               what drives the rotors (DRIVE_*) and the ramp it follows
    commands            the rotor-speed and tilt commands of the tick, before the mixer
    outputs             the mixer's 8 outputs and what they stand for (mixer.MIXER_OUTPUT)
    fd                  the failure detector (firmware_sim.failure_detector.FD)
    counters            outputs saturated, bounded and unreachable allocations, actuator failures,
                        invalid states of the law and the plant
    status              the commander's mode, phase, arming, landed state, failsafe, pre-arm
    navigator           home and the active failsafe (firmware_sim.navigator, failsafe)
    battery             the pack as its monitor reports it (firmware_sim.battery.BATTERY)
    work                the scratch arrays of the law and the plant (WORK): no meaning between
                        ticks, and none allocated in one
"""

from __future__ import annotations

import numpy as np

from controller import law
from controller.law import ACTUATOR_LIMITS, CONTROL, ESTIMATE, GAINS
from controller.reference_eval import REFERENCE
from controller.vehicle_model import MODEL
from firmware_sim.actuators import ACTUATORS, ESC, SERVO
from firmware_sim.battery import BATTERY
from firmware_sim.estimator import ESTIMATOR, ESTIMATOR_CONFIG
from firmware_sim.failure_detector import FD, FD_CONFIG
from firmware_sim.mixer import MIXER, MIXER_OUTPUT
from firmware_sim import plant
from firmware_sim.plant import GROUND, PLANT, PROPELLERS
from firmware_sim.sensors import SENSOR_CONFIG, SENSORS

#: What drives the rotors (drive["mode"]).
DRIVE_DISARMED = 0      # outputs at their disarmed values, rotors stopped
DRIVE_IDLE = 1          # armed on the ground: rotors at drive["idle_speed_radps"], tilts at zero
DRIVE_RAMP = 2          # a smoothstep from ramp_from to ramp_to (spin-up, spin-down), tilts to zero
DRIVE_LAW = 3           # the feedback-linearizing law

DRIVE = np.dtype([
    ("mode", "i8"),
    ("idle_speed_radps", "f8"),
    ("ramp_from_radps", "f8", (4,)),        # signed rotor speeds at the ramp's start
    ("ramp_to_radps", "f8", (4,)),          # and at its end
    ("ramp_tilt_from_rad", "f8", (4,)),     # tilts at its start (they go to zero)
    ("ramp_start_us", "i8"),
    ("ramp_duration_s", "f8"),
])

COMMANDS = np.dtype([
    ("rotor_speed_radps", "f8", (4,)),      # signed, SPIN_DIRECTION
    ("tilt_rad", "f8", (4,)),
])

IMU_MEMORY = np.dtype([
    ("v_W_mps", "f8", (3,)),
    ("omega_B_radps", "f8", (3,)),
])

COUNTERS = np.dtype([
    ("saturations", "i8"),                  # outputs clamped by the mixer
    ("allocation_bounded", "i8"),           # ticks the law's demand was met with inputs at a limit
    ("allocation_unreachable", "i8"),       # ticks it was out of the actuators' reach (priority solution)
    ("actuator_failures", "i8"),            # ticks the failure detector found an actuator failed
    ("control_invalid", "i8"),              # ticks the law's output was not finite (it held)
    ("plant_invalid", "i8"),                # ticks the plant left its valid range (it was held)
])

#: The commander's state as codes (it keeps them current): what telemetry reports.
STATUS = np.dtype([
    ("armed", "u1"),
    ("mode", "u1"),                         # index in list(api.FlightMode)
    ("phase", "u1"),                        # index in list(commander.Phase)
    ("landed_state", "u1"),                 # MAV_LANDED_STATE (api.LandedState values)
    ("failsafe", "u1"),                     # 1 while a failsafe is active
    ("prearm_ok", "u1"),                    # 1 if the pre-arm checks pass (or the vehicle is armed)
    ("crashed", "u1"),                      # 1 from a detected crash until a reboot
    ("terminated", "u1"),                   # 1 after a flight termination until a reboot
    ("manual_control", "u1"),               # 1 while manual control (sticks) is there
    ("calibrating", "u1"),                  # 1 while a pre-flight calibration runs
    # 1 on the axes (W; NED's the same) whose position the offboard setpoint in force leaves to
    # a velocity or an acceleration, where PX4's position setpoint is NaN
    ("position_unset", "u1", (3,)),
])

#: The navigator's state that telemetry reports: home and which failsafe acts (api.FailsafeCause,
#: api.FailsafeAction, as indices in list(api.FailsafeCause) and the action's value).
NAVIGATOR = np.dtype([
    ("home_p_W_m", "f8", (3,)),
    ("home_yaw_rad", "f8"),
    ("home_time_us", "i8"),                 # when home was set
    ("failsafe_cause", "u1"),
    ("failsafe_action", "u1"),
])

#: The tick's scratch: the arrays the law and the plant compute in, fields of the board's record
#: so that the tick allocates nothing (controller.allocation says why).
WORK = np.dtype([
    ("law", law.WORK),
    ("plant", plant.WORK),
])

BOARD_STATE = np.dtype([
    ("time_us", "i8"),
    ("tick", "i8"),
    ("truth", PLANT),
    ("propellers", PROPELLERS),
    ("esc", ESC),
    ("servo", SERVO),
    ("fd", FD),
    ("sensors", SENSORS),
    ("estimator", ESTIMATOR),
    ("estimate", ESTIMATE),
    ("imu_memory", IMU_MEMORY),
    ("reference", REFERENCE),
    ("control", CONTROL),
    ("drive", DRIVE),
    ("commands", COMMANDS),
    ("outputs", MIXER_OUTPUT),
    ("counters", COUNTERS),
    ("status", STATUS),
    ("navigator", NAVIGATOR),
    ("battery", BATTERY),
    ("work", WORK),
])

BOARD_CONFIG = np.dtype([
    ("dt_us", "i8"),                        # the tick [us]
    ("dt_s", "f8"),
    ("model", MODEL),                       # the controller's model of the vehicle
    ("plant", MODEL),                       # the simulated vehicle (SIM_*_SCALE mismatch)
    ("gains", GAINS),
    ("gains_degraded", GAINS),              # after a rotor failure (CTL_FAIL_POLE)
    ("limits", ACTUATOR_LIMITS),
    ("mixer", MIXER),
    ("actuators", ACTUATORS),
    ("fd", FD_CONFIG),
    ("sensors", SENSOR_CONFIG),
    ("estimator", ESTIMATOR_CONFIG),
    ("measured_accelerations", "u1"),       # CTL_ACC_FB
    ("compensate", "u1"),                   # CTL_COMP
    ("ground", GROUND),                     # the landing gear and the ground (zeros: free space)
    ("diagnostic_ticks", "i8"),             # sigma_min_A every this many ticks
])
