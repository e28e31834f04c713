"""The one parameter table: name, default, unit, range and description of every parameter.

The plant, the controller's model and the MAVLink parameter protocol all read this table.
Names follow PX4 where PX4 has the same parameter (COM_*, MIS_*, PWM_MAIN_*, SENS_*, ATT_*,
EKF2_*, IMU_*), so that clients that write PX4 names work. The plant differs from the
controller's model only through the SIM_*_SCALE parameters of the vehicle (model mismatch on
purpose); the other SIM_* parameters are the simulated world and its sensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from controller.vehicle_model import make_model


class ParameterError(ValueError):
    """A parameter name that does not exist, or a value outside its range."""


@dataclass(frozen=True)
class ParamSpec:
    name: str           # at most 16 characters (MAVLink param_id)
    default: float
    unit: str
    min: float
    max: float
    description: str
    is_int: bool = False
    live: bool = True   # False: takes effect at the next start only


def _float(name, default, unit, lo, hi, description, live=True) -> ParamSpec:
    return ParamSpec(name, float(default), unit, float(lo), float(hi), description, False, live)


def _int(name, default, unit, lo, hi, description, live=True) -> ParamSpec:
    return ParamSpec(name, float(default), unit, float(lo), float(hi), description, True, live)


def _mixer_specs() -> list[ParamSpec]:
    specs = []
    for i in range(1, 9):
        what = f"ESC {i}" if i <= 4 else f"tilt servo {i - 4}"
        specs += [
            _int(f"PWM_MAIN_MIN{i}", 1000, "us", 800, 1400, f"Output {i} ({what}): pulse at the low end of its range"),
            _int(f"PWM_MAIN_MAX{i}", 2000, "us", 1600, 2200,
                 f"Output {i} ({what}): pulse at the high end of its range"),
            _int(f"PWM_MAIN_TRIM{i}", 1500, "us", 1200, 1800,
                 f"Output {i} ({what}): pulse at zero angle (servos; unused by ESCs)"),
        ]
    specs.append(_int("PWM_MAIN_REV", 0, "", 0, 255, "Bitmask: bit i-1 set reverses output i"))
    return specs


PARAM_SPECS: tuple[ParamSpec, ...] = tuple([
    # Vehicle (DESIGN.md, default vehicle)
    _float("VEH_MASS", 0.97, "kg", 0.1, 10.0, "Total mass m of body and propeller groups"),
    _float("VEH_GRAVITY", 9.81, "m/s^2", 9.7, 9.9, "Gravity g"),
    _float("VEH_KF", 1.94e-5, "N s^2", 1e-7, 1e-3, "Thrust coefficient k_f, eq (4)"),
    _float("VEH_KM", 2.69e-7, "N m s^2", 1e-9, 1e-4, "Drag-torque coefficient k_m, eq (2)"),
    _float("VEH_ARM_L", 0.29, "m", 0.05, 2.0, "Arm length L (body centre to tilt axis origin)"),
    _float("VEH_IBXX", 0.027, "kg m^2", 1e-4, 10.0, "Body inertia I_B, xx"),
    _float("VEH_IBYY", 0.026, "kg m^2", 1e-4, 10.0, "Body inertia I_B, yy"),
    _float("VEH_IBZZ", 0.047, "kg m^2", 1e-4, 10.0, "Body inertia I_B, zz"),
    _float("VEH_IPXX", 3.5e-5, "kg m^2", 0.0, 1e-2, "Propeller-group inertia I_P, xx (tilt axis)"),
    _float("VEH_IPYY", 3.5e-5, "kg m^2", 0.0, 1e-2, "Propeller-group inertia I_P, yy"),
    _float("VEH_IPZZ", 6e-5, "kg m^2", 0.0, 1e-2, "Propeller-group inertia I_P, zz (spin axis)"),
    _float("VEH_GEAR_R", 0.2, "m", 0.02, 2.0, "Landing gear: feet this far out, on the diagonals between the arms"),
    _float("VEH_GEAR_H", 0.15, "m", 0.01, 1.0, "Landing gear: feet this far below the body centre"),
    # Rotor speeds (the paper, Fig. 4)
    _float("MOT_W_MIN", 120.0, "rad/s", 10.0, 1000.0, "Lowest rotor speed in flight (h(w) barrier)"),
    _float("MOT_W_REST", 350.0, "rad/s", 20.0, 1500.0, "Rest rotor speed (minimum of h(w))"),
    _float("MOT_W_MAX", 650.0, "rad/s", 30.0, 2000.0, "Highest rotor speed in flight (h(w) barrier)"),
    _float("MOT_W_IDLE", 150.0, "rad/s", 10.0, 1000.0, "Rotor speed when armed on the ground"),
    _float("MOT_SPINUP_T", 1.5, "s", 0.2, 10.0, "Time to ramp the rotors from idle to hover speed at take-off"),
    # Actuators
    _float("ESC_W_MAX_HW", 700.0, "rad/s", 50.0, 3000.0, "Rotor speed at full ESC command (PWM_MAIN_MAX)"),
    _float("ESC_TAU", 0.03, "s", 0.0, 0.5, "ESC/motor first-order time constant (0 = ideal)"),
    _float("SRV_TAU", 0.05, "s", 0.0, 0.5, "Tilt-servo first-order time constant (0 = ideal)"),
    _float("SRV_RATE_MAX", 8.0, "rad/s", 0.1, 100.0, "Tilt-servo rate limit"),
    _int("SRV_ANG_LIM_EN", 0, "", 0, 1, "1: clamp tilt angles to SRV_ANG_MIN..SRV_ANG_MAX"),
    _float("SRV_ANG_MIN", -math.pi, "rad", -2 * math.pi, 0.0, "Lowest tilt angle when limited"),
    _float("SRV_ANG_MAX", math.pi, "rad", 0.0, 2 * math.pi, "Highest tilt angle when limited"),
    _float("SRV_RAD_PER_US", math.pi / 500.0, "rad/us", 1e-4, 0.1, "Tilt-servo gain: angle per microsecond from trim"),
    _float("PWM_RES_US", 1.0, "us", 0.0, 10.0, "Output pulse resolution (PWM timer step); 0: continuous (the paper)"),
    # Controller, eqs (15), (17), (18), (19)
    _float("CTL_KP1", 7.5, "1/s", 0.0, 100.0, "K_p1: position loop gain on the acceleration error, eq (15)"),
    _float("CTL_KP2", 18.75, "1/s^2", 0.0, 1000.0, "K_p2: position loop gain on the velocity error, eq (15)"),
    _float("CTL_KP3", 15.62, "1/s^3", 0.0, 10000.0, "K_p3: position loop gain on the position error, eq (15)"),
    _float("CTL_KW1", 7.5, "1/s", 0.0, 100.0, "K_w1: attitude loop gain on the angular-acceleration error, eq (17)"),
    _float("CTL_KW2", 18.75, "1/s^2", 0.0, 1000.0, "K_w2: attitude loop gain on the angular-velocity error, eq (17)"),
    _float("CTL_KW3", 15.62, "1/s^3", 0.0, 10000.0, "K_w3: attitude loop gain on the orientation error, eq (17)"),
    _float("CTL_KH", 3.0e5, "rad^4/s^5", 0.0, 1e7, "k_H: step size of the null-space gradient term, eq (19)"),
    _float("CTL_KH1", 1.0, "", 0.0, 1e3, "k_h1: weight of h(w) below rest speed, eq (18)"),
    _float("CTL_KH2", 10.0, "s^2/rad^2", 0.0, 1e3, "k_h2: weight of h(w) above rest speed, eq (18)"),
    _float("CTL_FAIL_POLE", 5.0, "rad/s", 1.0, 30.0, "After a rotor failure the attitude loop's gains are "
           "(s + this)^3: faster than the paper's, for the roll its one rotor must hold"),
    _int("CTL_COMP", 0, "", 0, 1, "1: feed forward the propeller groups' gyroscopic and reaction torques"),
    _int("CTL_ACC_FB", 1, "", 0, 1, "Acceleration fed back in eqs (15), (17): 0 the control model's, 1 measured (IMU)"),
    # Reference generation
    _float("REF_VEL_MAX", 1.0, "m/s", 0.05, 20.0, "Largest speed of planned motions"),
    _float("REF_ACC_MAX", 1.0, "m/s^2", 0.05, 20.0, "Largest acceleration of planned motions"),
    _float("REF_ANGVEL_MAX", 1.0, "rad/s", 0.05, 20.0, "Largest angular speed of planned motions"),
    _float("REF_ANGACC_MAX", 0.5, "rad/s^2", 0.05, 50.0, "Largest angular acceleration of planned motions"),
    _float("REF_POS_MAX", 500.0, "m", 1.0, 1e5, "Setpoints farther than this from home are refused"),
    # Commander (PX4 names)
    _float("MIS_TAKEOFF_ALT", 2.5, "m", 0.2, 100.0, "Climb of a take-off given no altitude, from where the vehicle is"),
    _float("COM_OF_LOSS_T", 1.0, "s", 0.2, 60.0, "Offboard setpoint loss timeout, then COM_OBL_RC_ACT"),
    _int("COM_OBL_RC_ACT", 0, "", 0, 7, "Offboard loss: 0 Position (no sticks: Hold), 1 Altitude (no sticks: Hold), "
         "2 Stabilized (as 1), 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm"),
    _float("COM_DISARM_LAND", 2.0, "s", -1.0, 20.0, "Disarm this long after landing (<= 0: never)"),
    _float("COM_DISARM_PRFLT", 10.0, "s", -1.0, 60.0,
           "Disarm this long + MOT_SPINUP_T after arming, no take-off (<= 0: never)"),
    # The navigator (PX4 names; multicopter defaults, ROMFS rc.mc_defaults, where PX4 has them)
    _float("NAV_ACC_RAD", 2.0, "m", 0.05, 200.0, "Horizontal acceptance radius of waypoints that give none"),
    _float("NAV_MC_ALT_RAD", 0.8, "m", 0.05, 200.0, "Vertical acceptance radius of waypoints"),
    _float("MIS_YAW_ERR", 12.0, "deg", 1.0, 90.0, "Heading error within which a waypoint's yaw counts as reached"),
    _float("RTL_RETURN_ALT", 30.0, "m", 0.0, 1000.0, "Return altitude above the destination (RTL)"),
    _float("RTL_DESCEND_ALT", 10.0, "m", 0.0, 500.0, "Altitude above the destination RTL waits at (RTL_LAND_DELAY)"),
    _float("RTL_LAND_DELAY", 0.0, "s", -1.0, 300.0, "Wait at RTL_DESCEND_ALT before landing (0: land at once, -1: "
           "loiter there)"),
    _float("RTL_MIN_DIST", 10.0, "m", 0.5, 100.0, "Within this of the destination the return altitude follows "
           "RTL_CONE_ANG"),
    _int("RTL_CONE_ANG", 45, "deg", 0, 90, "Half-angle of the cone above the destination (0: always climb to "
         "RTL_RETURN_ALT)"),
    _float("MPC_XY_CRUISE", 5.0, "m/s", 0.5, 20.0, "Horizontal speed of automatic flight (missions, RTL, goto)"),
    _float("MPC_XY_VEL_MAX", 12.0, "m/s", 0.5, 20.0, "Largest horizontal speed of automatic flight"),
    _float("MPC_Z_VEL_MAX_UP", 3.0, "m/s", 0.5, 8.0, "Largest climb rate"),
    _float("MPC_Z_VEL_MAX_DN", 1.5, "m/s", 0.5, 4.0, "Largest descent rate (landing: above MPC_LAND_ALT1)"),
    _float("MPC_Z_V_AUTO_UP", 3.0, "m/s", 0.5, 8.0, "Climb rate of automatic flight"),
    _float("MPC_Z_V_AUTO_DN", 1.5, "m/s", 0.5, 4.0, "Descent rate of automatic flight"),
    _float("MPC_TKO_SPEED", 1.5, "m/s", 1.0, 5.0, "Take-off climb rate"),
    _float("MPC_LAND_SPEED", 0.7, "m/s", 0.6, 4.0, "Landing descent rate below MPC_LAND_ALT2"),
    _float("MPC_LAND_ALT1", 10.0, "m", 0.0, 122.0, "Above this, landings descend at MPC_Z_VEL_MAX_DN"),
    _float("MPC_LAND_ALT2", 5.0, "m", 0.0, 122.0, "Below this, landings descend at MPC_LAND_SPEED"),
    _float("MPC_ACC_UP_MAX", 4.0, "m/s^2", 2.0, 15.0, "Largest upward acceleration of automatic flight"),
    _float("MPC_ACC_DOWN_MAX", 3.0, "m/s^2", 2.0, 15.0, "Largest downward acceleration of automatic flight"),
    _float("MPC_JERK_MAX", 8.0, "m/s^3", 0.5, 500.0, "Largest jerk of the sticks' speed changes"),
    _float("MPC_VEL_MANUAL", 10.0, "m/s", 3.0, 20.0, "Horizontal speed at full stick (position mode)"),
    _float("MPC_ACC_HOR", 3.0, "m/s^2", 2.0, 15.0, "Horizontal acceleration of automatic flight (position mode's "
           "sticks: twice this)"),
    _float("MPC_HOLD_MAX_XY", 0.8, "m/s", 0.0, 3.0, "Sticks centred below this speed: hold the position"),
    _float("MPC_HOLD_MAX_Z", 0.6, "m/s", 0.0, 3.0, "Throttle centred below this climb rate: hold the altitude"),
    _float("MPC_TILTMAX_AIR", 45.0, "deg", 20.0, 89.0, "Tilt limit in flight: bounds offboard's accelerations "
           "(g tan of it)"),
    _float("MPC_MAN_TILT_MAX", 35.0, "deg", 1.0, 85.0, "Tilt at full stick (altitude mode)"),
    _float("MC_ROLLRATE_MAX", 220.0, "deg/s", 0.0, 1800.0, "Largest roll rate: bounds offboard's attitude turns"),
    _float("MC_PITCHRATE_MAX", 220.0, "deg/s", 0.0, 1800.0, "Largest pitch rate: bounds offboard's attitude turns"),
    _float("MC_YAWRATE_MAX", 200.0, "deg/s", 0.0, 1800.0, "Largest yaw rate: bounds offboard's attitude turns"),
    _float("MPC_MAN_Y_MAX", 150.0, "deg/s", 0.0, 400.0, "Yaw rate at full stick"),
    _float("MAN_DEADZONE", 0.1, "", 0.0, 1.0, "Stick deadzone (then PX4's expo 0.6)"),
    _float("MC_ORBIT_RAD_MAX", 1000.0, "m", 1.0, 10000.0, "Largest orbit radius"),
    _int("COM_FLIGHT_UUID", 0, "", 0, 2**31 - 1,
         "Next flight's number (FLIGHT_INFORMATION); every disarm counts it up"),
    _int("COM_HOME_EN", 1, "", 0, 1, "1: home set automatically (at arming) and settable by DO_SET_HOME"),
    # Failsafes (PX4 names and defaults: commander_params.c, geofence_params.c)
    _int("NAV_DLL_ACT", 0, "", 0, 6, "GCS connection loss: 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, "
         "6 Disarm"),
    _int("COM_DL_LOSS_T", 10, "s", 5, 300, "No GCS heartbeat this long: the GCS connection is lost"),
    _int("NAV_RCL_ACT", 2, "", 0, 6, "Manual control loss (POSCTL, ALTCTL): 0 disabled, 1 Hold, 2 Return, 3 Land, "
         "5 Terminate, 6 Disarm"),
    _float("COM_RC_LOSS_T", 0.5, "s", 0.0, 35.0, "No manual control input this long: manual control is lost"),
    _int("COM_RCL_EXCEPT", 0, "", 0, 7, "Bitmask: ignore manual control loss in 0 Mission, 1 Hold/RTL/Land/Takeoff, "
         "2 Offboard"),
    _int("COM_DLL_EXCEPT", 0, "", 0, 7, "Bitmask: ignore GCS connection loss in the same modes"),
    _float("COM_FAIL_ACT_T", 5.0, "s", 0.0, 25.0, "Hold this long before a failsafe's Return or Land (0: at once)"),
    _int("GF_ACTION", 2, "", 0, 5, "Geofence breach: 0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land"),
    _float("GF_MAX_HOR_DIST", 0.0, "m", 0.0, 10000.0, "Largest horizontal distance from home (0: no limit)"),
    _float("GF_MAX_VER_DIST", 0.0, "m", 0.0, 10000.0, "Largest altitude above home (0: no limit)"),
    _int("GF_SOURCE", 0, "", 0, 1, "Position the fence is checked with: 0 estimate, 1 the GPS fix"),
    _int("GF_PREDICT", 0, "", 0, 1, "1: check where the vehicle would stop if it braked now"),
    _float("BAT_LOW_THR", 0.15, "", 0.12, 0.5, "Battery remaining below this: low (warning)"),
    _float("BAT_CRIT_THR", 0.07, "", 0.05, 0.5, "Battery remaining below this: critical (COM_LOW_BAT_ACT)"),
    _float("BAT_EMERGEN_THR", 0.05, "", 0.03, 0.5, "Battery remaining below this: emergency (COM_LOW_BAT_ACT)"),
    _int("COM_LOW_BAT_ACT", 3, "", 0, 3, "Battery action: 0 warning, 1 Return, 2 Land at critical, 3 Return at "
         "critical, Land at emergency (PX4 SITL)"),
    # The battery (firmware_sim.battery): the pack and its monitor
    _int("BAT1_N_CELLS", 4, "", 0, 16, "Battery cells (PX4 SITL: 4)"),
    _float("BAT1_V_EMPTY", 3.6, "V", 2.5, 4.5, "Cell voltage of an empty battery"),
    _float("BAT1_V_CHARGED", 4.05, "V", 2.5, 4.5, "Cell voltage of a full battery"),
    _float("BAT1_CAPACITY", 2200.0, "mAh", 10.0, 100000.0, "Battery capacity (the pack's; PX4's default -1, "
           "unknown, leaves a simulated pack undefined)"),
    _float("BAT1_R_INTERNAL", 0.02, "Ohm", 0.0, 0.2, "Battery internal resistance (the pack's; PX4: -1, estimated)"),
    _int("BAT1_SOURCE", 0, "", -1, 2, "Battery monitor: -1 none, 0 power module, 1 external, 2 ESCs"),
    # Failures (PX4 names where PX4 has them; detection from ESC and servo feedback is this board's)
    _int("SYS_FAILURE_EN", 1, "", 0, 1, "1: MAV_CMD_INJECT_FAILURE is accepted (PX4 SITL's rcS sets 1)"),
    _int("FD_ACT_EN", 1, "", 0, 1, "1: check the actuators' feedback for failures"),
    _int("CA_FAILURE_MODE", 1, "", 0, 1, "1: a failed actuator leaves the allocation (three-rotor flight); 0: kept"),
    _int("COM_ACT_FAIL_ACT", 0, "", 0, 4, "After an actuator failure: 0 carry on, 1 hold, 2 land, 3 return (RTL), "
         "4 terminate"),
    _float("FD_ROTOR_DEV", 0.2, "", 0.02, 1.0, "A rotor this far off its expected speed (fraction) ..."),
    _float("FD_ROTOR_TIME", 0.005, "s", 0.001, 1.0, "... for this long has failed"),
    _float("FD_SERVO_DEV", 0.1, "rad", 0.005, 1.0, "A tilt servo this far off its expected angle ..."),
    _float("FD_SERVO_TIME", 0.05, "s", 0.001, 1.0, "... for this long has failed"),
    _float("FD_CRASH_ACC", 120.0, "m/s^2", 20.0, 1000.0, "An impact above this specific force is a crash"),
    _float("FD_CRASH_TILT", 60.0, "deg", 10.0, 180.0, "Armed on the ground tilted beyond this: tipped over, a crash"),
    # The loop
    _int("SYS_LOOP_HZ", 1000, "Hz", 250, 2000, "Tick rate of the emulated microcontroller", live=False),
    # The simulated world (plant only)
    _float("SIM_MASS_SCALE", 1.0, "", 0.5, 2.0, "Plant mass = VEH_MASS x this (model mismatch)"),
    _float("SIM_IB_SCALE", 1.0, "", 0.5, 2.0, "Plant I_B = VEH_IB* x this (model mismatch)"),
    _float("SIM_KF_SCALE", 1.0, "", 0.5, 2.0, "Plant k_f = VEH_KF x this (model mismatch)"),
    _float("SIM_GND_K", 1000.0, "N/m", 50.0, 1e5, "Ground contact: stiffness of each foot"),
    _float("SIM_GND_C", 15.0, "N s/m", 0.0, 1e3, "Ground contact: damping of each foot"),
    _float("SIM_GND_MU", 0.8, "", 0.0, 2.0, "Ground contact: Coulomb friction coefficient"),
    _float("SIM_HOME_LAT", 47.397742, "deg", -90.0, 90.0, "Geodetic latitude of the local origin"),
    _float("SIM_HOME_LON", 8.545594, "deg", -180.0, 180.0, "Geodetic longitude of the local origin"),
    _float("SIM_HOME_ALT", 488.0, "m", -500.0, 9000.0, "Altitude (AMSL) of the local origin"),
    _int("SIM_BAT_ENABLE", 1, "", 0, 1, "1: simulate the battery (0: none, as PX4 SITL without its simulator)"),
    _float("SIM_BAT_DRAIN", 0.0, "s", 0.0, 86400.0, "PX4 SITL's battery: empty after this long armed (floor "
           "SIM_BAT_MIN_PCT); 0: the pack, drained by the motors' power"),
    _float("SIM_BAT_MIN_PCT", 50.0, "%", 0.0, 100.0, "PX4 SITL's battery (SIM_BAT_DRAIN > 0) stops draining here"),
    _float("SIM_MOTOR_EFF", 0.7, "", 0.1, 1.0, "Motor and ESC efficiency: mechanical over electrical power"),
    _float("SIM_AVIONICS_W", 5.0, "W", 0.0, 100.0, "Electrical power of everything but the motors"),
    # Simulated sensors (firmware_sim/sensors.py; docs/sensors.md gives each default's source)
    _int("SIM_SEED", 0, "", 0, 2**31 - 1, "Seed of the sensors' noise (with the system id)", live=False),
    _float("SIM_GYRO_NOISE", 3.394e-4, "rad/s/sqrt(Hz)", 0.0, 0.1, "Gyro white-noise density (Gazebo ADIS16448)"),
    _float("SIM_GYRO_RW", 3.879e-5, "rad/s^2/sqrt(Hz)", 0.0, 0.01, "Gyro bias random walk (Gazebo ADIS16448)"),
    _float("SIM_GYRO_TAU", 1000.0, "s", 1.0, 1e6, "Gyro bias correlation time (Gazebo ADIS16448)"),
    _float("SIM_GYRO_BIAS0", 8.727e-3, "rad/s", 0.0, 0.5, "Gyro turn-on bias, standard deviation (Gazebo)"),
    _float("SIM_GYRO_SCALE", 1.0, "", 0.5, 1.5, "Gyro scale factor"),
    _float("SIM_GYRO_RANGE", 34.9, "rad/s", 1.0, 100.0, "Gyro range, +- (2000 deg/s)"),
    _float("SIM_ACC_NOISE", 4.0e-3, "m/s^2/sqrt(Hz)", 0.0, 1.0, "Accelerometer white-noise density (Gazebo)"),
    _float("SIM_ACC_RW", 6.0e-3, "m/s^3/sqrt(Hz)", 0.0, 1.0, "Accelerometer bias random walk (Gazebo ADIS16448)"),
    _float("SIM_ACC_TAU", 300.0, "s", 1.0, 1e6, "Accelerometer bias correlation time (Gazebo ADIS16448)"),
    _float("SIM_ACC_BIAS0", 0.196, "m/s^2", 0.0, 5.0, "Accelerometer turn-on bias, standard deviation (Gazebo)"),
    _float("SIM_ACC_SCALE", 1.0, "", 0.5, 1.5, "Accelerometer scale factor"),
    _float("SIM_ACC_RANGE", 156.9, "m/s^2", 10.0, 2000.0, "Accelerometer range, +- (16 g)"),
    _int("SENS_IMU_CLPNOTI", 1, "", 0, 1, "1: say when the gyro or accelerometer keeps clipping (PX4)"),
    _int("SENS_EN_MAGSIM", 1, "", 0, 1, "1: the simulated magnetometer is fitted", live=False),
    _float("SIM_MAG_RATE", 50.0, "Hz", 1.0, 200.0, "Magnetometer sample rate (PX4 SIH)", live=False),
    _float("SIM_MAG_NOISE", 0.02, "gauss", 0.0, 1.0, "Magnetometer noise, standard deviation (PX4 sensor_mag_sim)"),
    _float("SIM_MAG_OFFSET_X", 0.0, "gauss", -2.0, 2.0, "Magnetometer offset, body x"),
    _float("SIM_MAG_OFFSET_Y", 0.0, "gauss", -2.0, 2.0, "Magnetometer offset, body y"),
    _float("SIM_MAG_OFFSET_Z", 0.0, "gauss", -2.0, 2.0, "Magnetometer offset, body z"),
    # The firmware's calibration of its IMU (PX4's names and frame, FRD; firmware_sim.calibration)
    *(_float(f"CAL_GYRO0_{a}OFF", 0.0, "rad/s", -10.0, 10.0, f"Gyro offset the IMU subtracts, {a.lower()} (FRD)")
      for a in "XYZ"),
    *(_float(f"SENS_BOARD_{a}_OFF", 0.0, "deg", -180.0, 180.0, f"Board rotation offset, {what} (FRD)")
      for a, what in (("X", "roll"), ("Y", "pitch"), ("Z", "yaw"))),
    _int("SENS_EN_BAROSIM", 1, "", 0, 1, "1: the simulated barometer is fitted", live=False),
    _float("SENS_BARO_RATE", 20.0, "Hz", 1.0, 200.0, "Barometer sample rate (PX4 default)", live=False),
    _float("SIM_BARO_NOISE", 1.0, "Pa", 0.0, 100.0, "Barometer noise, standard deviation (PX4 sensor_baro_sim)"),
    _float("SIM_BARO_DRIFT", 0.0, "Pa/s", -100.0, 100.0, "Barometer pressure drift"),
    _float("SIM_BARO_OFF_P", 0.0, "Pa", -10000.0, 10000.0, "Barometer pressure offset"),
    _int("SENS_EN_GPSSIM", 1, "", 0, 1, "1: the simulated GPS is fitted", live=False),
    _float("SIM_GPS_RATE", 8.0, "Hz", 1.0, 20.0, "GPS sample rate (PX4 sensor_gps_sim)", live=False),
    _float("SIM_GPS_DELAY", 120.0, "ms", 0.0, 500.0, "GPS latency (Gazebo GPS plugin)", live=False),
    _int("SIM_GPS_USED", 10, "", 0, 50, "GPS satellites used; fewer than 4: no fix"),
    _float("SIM_GPS_P_NOISE", 0.2, "m", 0.0, 100.0, "GPS horizontal position noise, standard deviation"),
    _float("SIM_GPS_Z_NOISE", 0.5, "m", 0.0, 100.0, "GPS vertical position noise, standard deviation"),
    _float("SIM_GPS_V_NOISE", 0.07, "m/s", 0.0, 10.0, "GPS horizontal velocity noise, standard deviation"),
    _float("SIM_GPS_VZ_NOISE", 0.158, "m/s", 0.0, 10.0, "GPS vertical velocity noise, standard deviation"),
    # State estimator (firmware_sim/estimator.py): PX4's names where PX4 has the quantity
    _int("SIM_EST_TRUTH", 0, "", 0, 1, "1: fly on the true state (the paper's assumption), 0: on the estimator"),
    _float("EST_ALIGN_T", 1.0, "s", 0.1, 30.0, "Alignment at rest after power-on", live=False),
    _float("ATT_W_ACC", 0.2, "1/s", 0.0, 10.0, "Complementary filter: accelerometer weight"),
    _float("ATT_W_MAG", 0.1, "1/s", 0.0, 10.0, "Complementary filter: magnetometer (heading) weight"),
    _float("ATT_W_GYRO_BIAS", 0.1, "1/s", 0.0, 10.0, "Complementary filter: gyro bias weight"),
    _float("ATT_BIAS_MAX", 0.05, "rad/s", 0.0, 2.0, "Gyro bias limit"),
    _float("EST_W_XY_GPS_P", 0.5, "1/s", 0.0, 10.0, "Position filter: GPS horizontal position weight"),
    _float("EST_W_XY_GPS_V", 2.0, "1/s", 0.0, 10.0, "Position filter: GPS horizontal velocity weight"),
    _float("EST_W_Z_BARO", 1.0, "1/s", 0.0, 10.0, "Position filter: barometric height weight"),
    _float("EST_W_Z_GPS_P", 0.05, "1/s", 0.0, 10.0, "Position filter: GPS height weight"),
    _float("EST_W_Z_GPS_V", 1.0, "1/s", 0.0, 10.0, "Position filter: GPS vertical velocity weight"),
    _float("EST_W_ACC_BIAS", 0.05, "1/s", 0.0, 10.0, "Position filter: vertical accelerometer bias weight"),
    _float("EKF2_GPS_DELAY", 110.0, "ms", 0.0, 300.0, "GPS measurement delay relative to the IMU"),
    _float("EKF2_GPS_P_NOISE", 0.5, "m", 0.01, 10.0, "GPS position measurement noise (its gate)"),
    _float("EKF2_GPS_V_NOISE", 0.3, "m/s", 0.01, 5.0, "GPS velocity measurement noise (its gate)"),
    _float("EKF2_GPS_P_GATE", 5.0, "SD", 1.0, 100.0, "Gate of the GPS position innovation"),
    _float("EKF2_GPS_V_GATE", 5.0, "SD", 1.0, 100.0, "Gate of the GPS velocity innovation"),
    _float("EKF2_BARO_NOISE", 3.5, "m", 0.01, 15.0, "Barometric height measurement noise (its gate)"),
    _float("EKF2_BARO_GATE", 5.0, "SD", 1.0, 100.0, "Gate of the barometric height innovation"),
    _float("EKF2_HEAD_NOISE", 0.3, "rad", 0.01, 1.0, "Magnetic heading measurement noise (its gate)"),
    _float("EKF2_HDG_GATE", 2.6, "SD", 1.0, 100.0, "Gate of the heading innovation"),
    _float("IMU_GYRO_CUTOFF", 40.0, "Hz", 0.0, 1000.0, "Low-pass (2nd-order Butterworth) of the rates the law reads"),
    _float("IMU_ACCEL_CUTOFF", 30.0, "Hz", 0.0, 1000.0, "Low-pass of the accelerations the law reads"),
    _float("IMU_DGYRO_CUTOFF", 20.0, "Hz", 0.0, 1000.0, "Low-pass of the angular accelerations the law reads"),
    # State on zenoh (gcs_bridge/zenoh_bus): per-topic rates, each a divisor of SYS_LOOP_HZ, 0 = off
    _int("ZN_RATE_STATE", 100, "Hz", 0, 2000, "zenoh: rate of the truth and estimate topics", live=False),
    _int("ZN_RATE_REF", 100, "Hz", 0, 2000, "zenoh: rate of setpoint and reference", live=False),
    _int("ZN_RATE_CTRL", 100, "Hz", 0, 2000, "zenoh: rate of the controller internals", live=False),
    _int("ZN_RATE_ACT", 100, "Hz", 0, 2000, "zenoh: rate of the actuator outputs", live=False),
    _int("ZN_RATE_STATUS", 10, "Hz", 0, 2000, "zenoh: rate of mode, arming and counters", live=False),
    _int("ZN_RATE_LINK", 1, "Hz", 0, 2000, "zenoh: rate of the link statistics", live=False),
] + _mixer_specs() + [
    # What QGroundControl reads from a PX4 vehicle once the parameters are in (its setup pages'
    # "complete" checks, the guided-speed limit), with PX4 SITL's values (ROMFS init.d-posix/rcS
    # and PX4's defaults): without them it warns "Parameters are missing from firmware". Kept for
    # the clients; the vehicle does not act on them.
    _int("SYS_AUTOSTART", 10040, "", 0, 9999999, "Airframe id (PX4 SITL's SIH quadcopter; nonzero: set up)"),
    _int("SYS_AUTOCONFIG", 0, "", 0, 1, "1: reset the parameters to the airframe's at the next start"),
    _int("MAV_SYS_ID", 1, "", 1, 255, "MAVLink system id: the vehicle's, set at each start (instance + 1, as "
         "PX4 SITL's rcS sets it)", live=False),
    _int("MAV_COMP_ID", 1, "", 1, 250, "MAVLink component id (the autopilot's, 1)", live=False),
    _int("SYS_HITL", 0, "", -1, 2, "Hardware in the loop: -1 external, 0 off, 1 HITL, 2 SIH"),
    _int("SYS_HAS_MAG", 1, "", 0, 4, "Magnetometers the pre-flight checks expect"),
    _int("CAL_GYRO0_ID", 1310988, "", -2147483648, 2147483647, "Device id of the calibrated gyro (simulated)"),
    _int("CAL_ACC0_ID", 1310988, "", -2147483648, 2147483647, "Device id of the calibrated accelerometer"),
    _int("CAL_MAG0_ID", 197388, "", -2147483648, 2147483647, "Device id of the calibrated magnetometer"),
    _int("COM_RC_IN_MODE", 1, "", 0, 8, "Manual control source: 0 RC, 1 MAVLink (PX4 SITL), 2-3 either, 4 none"),
    *(_int(f"RC_MAP_{axis}", 0, "", 0, 18, f"RC channel of {what} (0: unassigned)")
      for axis, what in (("ROLL", "roll"), ("PITCH", "pitch"), ("YAW", "yaw"), ("THROTTLE", "throttle"),
                         ("FLTMODE", "the flight-mode switch"))),
])

SPECS_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in PARAM_SPECS}
if any(len(s.name) > 16 for s in PARAM_SPECS):
    raise RuntimeError("a parameter name is longer than MAVLink's 16 characters")
if len(SPECS_BY_NAME) != len(PARAM_SPECS):
    raise RuntimeError("a parameter name appears twice in PARAM_SPECS")


class ParameterTable:
    """Current values of every parameter, range-checked, with change listeners."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._values = {s.name: s.default for s in PARAM_SPECS}
        self._listeners: list[Callable[[str, float], None]] = []
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    def __iter__(self) -> Iterator[ParamSpec]:
        return iter(PARAM_SPECS)

    def __len__(self) -> int:
        return len(PARAM_SPECS)

    @staticmethod
    def spec(name: str) -> ParamSpec:
        try:
            return SPECS_BY_NAME[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    @staticmethod
    def index(name: str) -> int:
        return PARAM_SPECS.index(ParameterTable.spec(name))

    def set(self, name: str, value: float) -> float:
        """Set a parameter after checking its range; returns the stored value."""
        spec = self.spec(name)
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(f"{name}: {value} is not a finite number")
        if spec.is_int:
            value = float(round(value))
        if not spec.min <= value <= spec.max:
            raise ParameterError(f"{name}: {value:g} outside [{spec.min:g}, {spec.max:g}] {spec.unit}")
        self._values[name] = value
        for listener in self._listeners:
            listener(name, value)
        return value

    def subscribe(self, listener: Callable[[str, float], None]) -> None:
        """Call listener(name, value) after every successful set."""
        self._listeners.append(listener)

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)

    def vehicle_model(self) -> np.void:
        """The controller's model of the vehicle (a controller.vehicle_model.MODEL record)."""
        v = self._values
        return make_model(
            mass_kg=v["VEH_MASS"], gravity_mps2=v["VEH_GRAVITY"], k_f_Ns2=v["VEH_KF"], k_m_Nms2=v["VEH_KM"],
            arm_length_m=v["VEH_ARM_L"], I_B_kgm2=(v["VEH_IBXX"], v["VEH_IBYY"], v["VEH_IBZZ"]),
            I_P_kgm2=(v["VEH_IPXX"], v["VEH_IPYY"], v["VEH_IPZZ"]), rotor_speed_min_radps=v["MOT_W_MIN"],
            rotor_speed_rest_radps=v["MOT_W_REST"], rotor_speed_max_radps=v["MOT_W_MAX"])

    def plant_model(self) -> np.void:
        """The simulated vehicle: the controller's model times the SIM_*_SCALE mismatches."""
        v = self._values
        model = self.vehicle_model()
        model["mass_kg"] *= v["SIM_MASS_SCALE"]
        model["k_f_Ns2"] *= v["SIM_KF_SCALE"]
        model["I_B_kgm2"] *= v["SIM_IB_SCALE"]
        return model
