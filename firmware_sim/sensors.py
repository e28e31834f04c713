"""The board's sensors, sampled from the plant in the tick, with seeded noise and injectable faults.

IMU (gyro, accelerometer) every tick; magnetometer, barometer and GPS at their own rates (the
nearest whole number of ticks), phase-shifted so that they do not fall due on one tick. Models
and default parameters (docs/sensors.md says where each comes from):
  gyro, accel   scale * truth + bias + white noise, clipped to the range (each clipped axis sample
                counted); the bias a Gauss-Markov process from a turn-on value (PX4's Gazebo IMU
                plugin, ADIS16448 defaults), stepped every BIAS_STEP_TICKS ticks with its exact
                discrete transition; and PX4's vibration metrics of what they deliver (VehicleIMU:
                the length of the change from one sample to the next, filtered 0.99 / 0.01); then
                the firmware's calibration, as PX4's sensors module applies it: the gyro less
                CAL_GYRO0_*OFF, both turned by the board's rotation SENS_BOARD_*_OFF (and the
                magnetometer too);
  magnetometer  Earth's field at home in the body, + offsets + white noise (PX4 sensor_mag_sim);
  barometer     the standard atmosphere at the plant's altitude + white noise + drift + offset
                (PX4 sensor_baro_sim);
  GPS           position and velocity + white noise, delivered SIM_GPS_DELAY after it was taken
                through a ring buffer of pending samples; fix, satellites, DOPs, accuracies as PX4
                sensor_gps_sim reports them.
The noise comes from a per-board xoshiro128** generator whose state is part of the record (seeded
from SIM_SEED and the system id): the same inputs make the same readings, bit for bit.

Faults, one slot per sensor (codes FAULT_*; PX4's FAILURE_TYPE numbers where PX4 has the kind):
OFF no samples; STUCK samples that keep the last reading; GARBAGE readings uniform in
[-value, value] (the full scale when no value; the barometer: [0, value] Pa); DRIFT the reading
plus value * (time since the fault) on every component (DEFAULT_DRIFT_PER_S when no value). The
firmware cannot see a fault, only its effects: a sensor is healthy while its samples arrive.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.rotations import euler_rpy_to_rot, quat_to_rot_rows

#: D = diag(1, -1, -1): a body-frame vector (x forward, y left, z up) <-> PX4's FRD, in which the
#: calibration parameters are given (gcs_bridge.frames' flip, which the firmware cannot import).
FRD_FLIP = np.array([1.0, -1.0, -1.0])

#: Sensor codes: the index into the per-sensor arrays, and MAVLink's FAILURE_UNIT number.
GYRO, ACCEL, MAG, BARO, GPS = range(5)
SENSOR_NAMES = ("gyro", "accel", "mag", "baro", "gps")
N_SENSORS = len(SENSOR_NAMES)
#: Fault kinds (FAILURE_TYPE 0-3; 4, PX4's "wrong", is a drift here).
FAULT_OK, FAULT_OFF, FAULT_STUCK, FAULT_GARBAGE, FAULT_DRIFT = range(5)
FAULT_KINDS = ("ok", "off", "stuck", "garbage", "drift")
#: A fault's drift per second when none is given [rad/s^2, m/s^3, gauss/s, Pa/s, m/s].
DEFAULT_DRIFT_PER_S = (0.01, 0.05, 0.01, 10.0, 0.5)
#: Standard gravity [m/s^2]: the unit of "g" in accelerometer ranges, milli-g fields and impacts.
STANDARD_GRAVITY_MPS2 = 9.80665
MAG_FULL_SCALE_GAUSS = 4.0
BARO_FULL_SCALE_PA = 120000.0
GPS_FULL_SCALE_M = 1000.0
#: Earth's magnetic field at the default home (Zurich), [gauss; W] (NED (0.216, 0.011, 0.426)).
EARTH_FIELD_W_GAUSS = (0.216, -0.011, -0.426)
#: The International Standard Atmosphere at sea level, and its troposphere.
ISA_PRESSURE_PA, ISA_TEMPERATURE_K, ISA_LAPSE_K_PER_M, ISA_EXPONENT = 101325.0, 288.15, 0.0065, 5.2559
KELVIN_AT_0_DEGC = 273.15
#: PX4 sensor_gps_sim: with at least 4 satellites a 3D fix and these figures, else none and 100s.
GPS_MIN_SATELLITES, GPS_FIX_3D, GPS_NO_FIX = 4, 3, 0
GPS_FIX_FIGURES = (0.9, 1.78, 0.7, 1.1, 0.4)        # eph [m], epv [m], hdop, vdop, speed accuracy [m/s]
GPS_NO_FIX_FIGURES = (100.0, 100.0, 100.0, 100.0, 100.0)
GPS_PENDING = 16                                     # samples in flight (SIM_GPS_RATE x SIM_GPS_DELAY < 16)
#: The IMU biases step every this many ticks (a bias moves microradians per second).
BIAS_STEP_TICKS = 10
#: Phases [ticks] of mag, baro and GPS, so that no two fall due on one tick.
_PHASE_TICKS = (0, 0, 1, 2, 3)
#: A sensor is healthy while its last sample is at most this many sample periods old.
HEALTH_TIMEOUT_PERIODS = 2.5
_M32 = 0xFFFFFFFF
_U32_TO_UNIT = 2.0 ** -32

RNG = np.dtype([
    ("state", "i8", (4,)),                  # xoshiro128**: four 32-bit words
    ("spare", "f8"),                        # Box-Muller's second normal, kept for the next draw
    ("has_spare", "u1"),
])

FAULT = np.dtype([
    ("kind", "u1"),                         # FAULT_*
    ("value", "f8"),                        # its amplitude or drift rate (NaN: the default)
    ("since_us", "i8"),                     # when it was injected
])

IMU_READING = np.dtype([
    ("gyro_B_radps", "f8", (3,)),           # the gyro's reading [rad/s; B]
    ("accel_B_mps2", "f8", (3,)),           # the accelerometer's (specific force) [m/s^2; B]
    ("gyro_bias_imu_radps", "f8", (3,)),    # the sensors' true biases, IMU frame (the estimator reads
                                            # them only to restart from the truth: reading_biases)
    ("accel_bias_imu_mps2", "f8", (3,)),
    ("gyro_clips", "i8", (3,)),             # axis samples clipped to the range, per axis
    ("accel_clips", "i8", (3,)),
    ("gyro_vibration_radps", "f8"),         # PX4's vibration metrics (the module docstring)
    ("accel_vibration_mps2", "f8"),
])

#: The vibration metrics' filter, per sample (VehicleIMU::UpdateAccelVibrationMetrics).
VIBRATION_KEEP = 0.99

BARO_READING = np.dtype([
    ("pressure_Pa", "f8"),
    ("pressure_alt_m", "f8"),               # the standard-atmosphere altitude of that pressure (AMSL)
    ("temperature_degC", "f8"),
    ("drift_Pa", "f8"),                     # SIM_BARO_DRIFT accumulated
])

GPS_READING = np.dtype([
    ("p_W_m", "f8", (3,)),                  # position [m; W] (GPS_RAW_INT projects it to lat/lon)
    ("v_W_mps", "f8", (3,)),
    ("taken_us", "i8"),                     # when the receiver measured it (delivered SIM_GPS_DELAY later)
    ("fix_type", "u1"),                     # GPS_FIX_TYPE
    ("satellites_used", "u1"),
    ("eph_m", "f8"), ("epv_m", "f8"), ("hdop", "f8"), ("vdop", "f8"), ("speed_accuracy_mps", "f8"),
])

GPS_QUEUE = np.dtype([
    ("due_us", "i8", (GPS_PENDING,)),
    ("taken_us", "i8", (GPS_PENDING,)),
    ("p_W_m", "f8", (GPS_PENDING, 3)),
    ("v_W_mps", "f8", (GPS_PENDING, 3)),
    ("head", "i8"),                         # the oldest pending sample
    ("count", "i8"),
])

SENSORS = np.dtype([
    ("rng", RNG),
    ("imu", IMU_READING),
    ("mag_B_gauss", "f8", (3,)),
    ("baro", BARO_READING),
    ("gps", GPS_READING),
    ("gps_queue", GPS_QUEUE),
    ("fault", FAULT, (N_SENSORS,)),
    ("updated", "u1", (N_SENSORS,)),        # 1: a new sample this tick
    ("sample_us", "i8", (N_SENSORS,)),      # the time of each sensor's last sample
    ("present", "u1", (N_SENSORS,)),        # fitted and enabled (SENS_EN_*)
    ("healthy", "u1", (N_SENSORS,)),        # present, and its samples arrive
])

SENSOR_CONFIG = np.dtype([
    ("present", "u1", (N_SENSORS,)),
    ("period_ticks", "i8", (N_SENSORS,)),
    ("health_timeout_us", "i8", (N_SENSORS,)),
    ("gyro_noise_radps", "f8"),             # per sample: density / sqrt(dt)
    ("gyro_bias_phi", "f8"),                # Gauss-Markov transition over BIAS_STEP_TICKS
    ("gyro_bias_step_radps", "f8"),         # and its standard deviation
    ("gyro_bias0_radps", "f8"),             # turn-on bias standard deviation
    ("gyro_scale", "f8"), ("gyro_range_radps", "f8"),
    ("gyro_offset_imu_radps", "f8", (3,)),  # the firmware's calibration: subtracted (CAL_GYRO0_*OFF)
    ("R_B_imu", "f8", (3, 3)),              # then the board's rotation, IMU frame -> body (SENS_BOARD_*_OFF)
    ("accel_noise_mps2", "f8"), ("accel_bias_phi", "f8"), ("accel_bias_step_mps2", "f8"),
    ("accel_bias0_mps2", "f8"), ("accel_scale", "f8"), ("accel_range_mps2", "f8"),
    ("mag_noise_gauss", "f8"), ("mag_offset_B_gauss", "f8", (3,)), ("earth_field_W_gauss", "f8", (3,)),
    ("baro_noise_Pa", "f8"), ("baro_drift_Pa_per_sample", "f8"), ("baro_offset_Pa", "f8"),
    ("home_alt_m", "f8"),
    ("gps_xy_noise_m", "f8"), ("gps_z_noise_m", "f8"), ("gps_xy_vel_noise_mps", "f8"), ("gps_z_vel_noise_mps", "f8"),
    ("gps_delay_us", "i8"), ("gps_satellites", "i8"),
])


def _gauss_markov(density: float, tau_s: float, step_s: float) -> tuple[float, float]:
    """(phi, sigma) of a first-order Gauss-Markov process with random walk `density` [unit/s/sqrt(Hz)]
    and correlation time tau_s, over step_s (Maybeck 4-114, as the Gazebo IMU plugin steps it)."""
    phi = math.exp(-step_s / tau_s)
    return phi, density * math.sqrt(tau_s / 2.0 * (1.0 - phi * phi))


def configure(params, dt_s: float) -> np.void:
    """A SENSOR_CONFIG record from the parameter table, for ticks of dt_s."""
    c = np.zeros(1, SENSOR_CONFIG)[0]
    tick_hz = 1.0 / dt_s
    present = (1, 1, params["SENS_EN_MAGSIM"], params["SENS_EN_BAROSIM"], params["SENS_EN_GPSSIM"])
    rates = (tick_hz, tick_hz, params["SIM_MAG_RATE"], params["SENS_BARO_RATE"], params["SIM_GPS_RATE"])
    for k in range(N_SENSORS):
        c["present"][k] = present[k]
        c["period_ticks"][k] = max(1, round(tick_hz / rates[k]))
        c["health_timeout_us"][k] = round(HEALTH_TIMEOUT_PERIODS * c["period_ticks"][k] * dt_s * 1e6)
    step_s = BIAS_STEP_TICKS * dt_s
    c["gyro_noise_radps"] = params["SIM_GYRO_NOISE"] / math.sqrt(dt_s)
    c["gyro_bias_phi"], c["gyro_bias_step_radps"] = _gauss_markov(params["SIM_GYRO_RW"], params["SIM_GYRO_TAU"],
                                                                   step_s)
    c["gyro_bias0_radps"], c["gyro_scale"] = params["SIM_GYRO_BIAS0"], params["SIM_GYRO_SCALE"]
    c["gyro_range_radps"] = params["SIM_GYRO_RANGE"]
    c["gyro_offset_imu_radps"] = FRD_FLIP * [params[f"CAL_GYRO0_{a}OFF"] for a in "XYZ"]
    R_frd = euler_rpy_to_rot(*(math.radians(params[f"SENS_BOARD_{a}_OFF"]) for a in "XYZ"))
    c["R_B_imu"] = FRD_FLIP[:, None] * R_frd * FRD_FLIP[None, :]          # D R D
    c["accel_noise_mps2"] = params["SIM_ACC_NOISE"] / math.sqrt(dt_s)
    c["accel_bias_phi"], c["accel_bias_step_mps2"] = _gauss_markov(params["SIM_ACC_RW"], params["SIM_ACC_TAU"],
                                                                    step_s)
    c["accel_bias0_mps2"], c["accel_scale"] = params["SIM_ACC_BIAS0"], params["SIM_ACC_SCALE"]
    c["accel_range_mps2"] = params["SIM_ACC_RANGE"]
    c["mag_noise_gauss"] = params["SIM_MAG_NOISE"]
    c["mag_offset_B_gauss"] = (params["SIM_MAG_OFFSET_X"], params["SIM_MAG_OFFSET_Y"], params["SIM_MAG_OFFSET_Z"])
    c["earth_field_W_gauss"] = EARTH_FIELD_W_GAUSS
    c["baro_noise_Pa"], c["baro_offset_Pa"] = params["SIM_BARO_NOISE"], params["SIM_BARO_OFF_P"]
    c["baro_drift_Pa_per_sample"] = params["SIM_BARO_DRIFT"] * c["period_ticks"][BARO] * dt_s
    c["home_alt_m"] = params["SIM_HOME_ALT"]
    c["gps_xy_noise_m"], c["gps_z_noise_m"] = params["SIM_GPS_P_NOISE"], params["SIM_GPS_Z_NOISE"]
    c["gps_xy_vel_noise_mps"], c["gps_z_vel_noise_mps"] = params["SIM_GPS_V_NOISE"], params["SIM_GPS_VZ_NOISE"]
    c["gps_delay_us"] = round(params["SIM_GPS_DELAY"] * 1e3)
    c["gps_satellites"] = params["SIM_GPS_USED"]
    return c


def seed_state(seed: int, system_id: int) -> np.ndarray:
    """The generator's four words for (SIM_SEED, system id): splitmix64 of both, so that nearby
    seeds and vehicles get unrelated streams (plain Python: run once, before the first tick)."""
    x = ((int(seed) & 0xFFFFFFFF) << 32 | (int(system_id) & 0xFFFFFFFF)) & 0xFFFFFFFFFFFFFFFF
    words = []
    for _ in range(2):
        x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
        z ^= z >> 31
        words += [z >> 32, z & 0xFFFFFFFF]
    if not any(words):
        words[0] = 1            # xoshiro's one forbidden state
    return np.array(words, dtype=np.int64)


# ----------------------------------------------------------------------------- the generator

@njit(cache=True)
def _rotl32(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & _M32


@njit(cache=True)
def next_u32(words: np.ndarray) -> int:
    """xoshiro128** (Blackman and Vigna): the next 32-bit output; words (4,) int64 in [0, 2^32).
    Every intermediate stays below 2^44, so int64 holds it compiled and as Python alike."""
    s0, s1, s2, s3 = words[0], words[1], words[2], words[3]
    result = (_rotl32((s1 * 5) & _M32, 7) * 9) & _M32
    t = (s1 << 9) & _M32
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    words[0], words[1], words[2], words[3] = s0, s1, s2, _rotl32(s3, 11)
    return result


@njit(cache=True)
def uniform(rng) -> float:
    """A uniform draw in (0, 1)."""
    return (next_u32(rng["state"]) + 0.5) * _U32_TO_UNIT


@njit(cache=True)
def normal(rng) -> float:
    """A standard normal draw (Box-Muller, both of each pair used)."""
    if rng["has_spare"]:
        rng["has_spare"] = 0
        return rng["spare"]
    radius = math.sqrt(-2.0 * math.log(uniform(rng)))
    angle = 2.0 * math.pi * uniform(rng)
    rng["spare"], rng["has_spare"] = radius * math.sin(angle), 1
    return radius * math.cos(angle)


# ----------------------------------------------------------------------------- the atmosphere

@njit(cache=True)
def pressure_from_altitude(alt_m: float) -> float:
    """Static pressure [Pa] at an altitude AMSL [m], the standard troposphere."""
    return ISA_PRESSURE_PA * (1.0 - ISA_LAPSE_K_PER_M * alt_m / ISA_TEMPERATURE_K) ** ISA_EXPONENT


@njit(cache=True)
def altitude_from_pressure(pressure_Pa: float) -> float:
    """The inverse: the altitude AMSL [m] of a static pressure [Pa]."""
    return ISA_TEMPERATURE_K / ISA_LAPSE_K_PER_M * (1.0 - (max(pressure_Pa, 1.0) / ISA_PRESSURE_PA)
                                                     ** (1.0 / ISA_EXPONENT))


# ----------------------------------------------------------------------------- faults

@njit(cache=True)
def _deliver(sen, code: int, out: np.ndarray, x0: float, x1: float, x2: float, n: int, full_scale: float,
             time_us: int) -> None:
    """Write a clean reading (n <= 3 components) into out through the sensor's fault, and mark the
    sample. OFF delivers nothing; STUCK a sample that keeps the last reading."""
    fault = sen["fault"][code]
    kind = fault["kind"]
    if kind == FAULT_OFF:
        return
    sen["updated"][code] = 1
    sen["sample_us"][code] = time_us
    if kind == FAULT_STUCK:
        return
    value = fault["value"]
    if kind == FAULT_GARBAGE:
        amplitude = full_scale if math.isnan(value) else value
        low = 0.0 if code == BARO else -amplitude
        for i in range(n):
            out[i] = low + (amplitude - low) * uniform(sen["rng"])
        return
    drift = 0.0
    if kind == FAULT_DRIFT:
        rate = DEFAULT_DRIFT_PER_S[code] if math.isnan(value) else value
        drift = rate * (time_us - fault["since_us"]) * 1e-6
    out[0] = x0 + drift
    if n > 1:
        out[1] = x1 + drift
        out[2] = x2 + drift


@njit(cache=True)
def _clip(x: float, limit: float, clips: np.ndarray, axis: int) -> float:
    if x > limit:
        clips[axis] += 1
        return limit
    if x < -limit:
        clips[axis] += 1
        return -limit
    return x


@njit(cache=True)
def _vibration(metric: float, last: tuple, x0: float, x1: float, x2: float) -> float:
    """The metric after a sample (x0, x1, x2) that followed the reading `last` (3 floats)."""
    change = math.sqrt((x0 - last[0]) ** 2 + (x1 - last[1]) ** 2 + (x2 - last[2]) ** 2)
    return VIBRATION_KEEP * metric + (1.0 - VIBRATION_KEEP) * change


@njit(cache=True)
def _turned(r: np.ndarray, x0: float, x1: float, x2: float) -> tuple[float, float, float]:
    """r (3, 3) times the vector (x0, x1, x2), as scalars (no array made in the tick)."""
    return (r[0, 0] * x0 + r[0, 1] * x1 + r[0, 2] * x2, r[1, 0] * x0 + r[1, 1] * x1 + r[1, 2] * x2,
            r[2, 0] * x0 + r[2, 1] * x1 + r[2, 2] * x2)


# ----------------------------------------------------------------------------- the sensors

@njit(cache=True)
def _imu(cfg, sen, truth, tick: int, time_us: int) -> None:
    """Gyro and accelerometer, every tick."""
    imu, rng = sen["imu"], sen["rng"]
    gb, ab = imu["gyro_bias_imu_radps"], imu["accel_bias_imu_mps2"]
    if tick % BIAS_STEP_TICKS == 0:
        for i in range(3):
            gb[i] = cfg["gyro_bias_phi"] * gb[i] + cfg["gyro_bias_step_radps"] * normal(rng)
            ab[i] = cfg["accel_bias_phi"] * ab[i] + cfg["accel_bias_step_mps2"] * normal(rng)
    omega, force = truth["omega_B_radps"], truth["specific_force_B_mps2"]
    g_lim, a_lim, gc, ac = cfg["gyro_range_radps"], cfg["accel_range_mps2"], imu["gyro_clips"], imu["accel_clips"]
    g0 = _clip(cfg["gyro_scale"] * omega[0] + gb[0] + cfg["gyro_noise_radps"] * normal(rng), g_lim, gc, 0)
    g1 = _clip(cfg["gyro_scale"] * omega[1] + gb[1] + cfg["gyro_noise_radps"] * normal(rng), g_lim, gc, 1)
    g2 = _clip(cfg["gyro_scale"] * omega[2] + gb[2] + cfg["gyro_noise_radps"] * normal(rng), g_lim, gc, 2)
    a0 = _clip(cfg["accel_scale"] * force[0] + ab[0] + cfg["accel_noise_mps2"] * normal(rng), a_lim, ac, 0)
    a1 = _clip(cfg["accel_scale"] * force[1] + ab[1] + cfg["accel_noise_mps2"] * normal(rng), a_lim, ac, 1)
    a2 = _clip(cfg["accel_scale"] * force[2] + ab[2] + cfg["accel_noise_mps2"] * normal(rng), a_lim, ac, 2)
    # The firmware's calibration (as PX4's sensors module applies it): less the gyro's offset,
    # turned by the board's rotation.
    off, r = cfg["gyro_offset_imu_radps"], cfg["R_B_imu"]
    g0, g1, g2 = _turned(r, g0 - off[0], g1 - off[1], g2 - off[2])
    a0, a1, a2 = _turned(r, a0, a1, a2)
    gyro, accel = imu["gyro_B_radps"], imu["accel_B_mps2"]
    g_last, a_last = (gyro[0], gyro[1], gyro[2]), (accel[0], accel[1], accel[2])
    _deliver(sen, GYRO, gyro, g0, g1, g2, 3, g_lim, time_us)
    _deliver(sen, ACCEL, accel, a0, a1, a2, 3, a_lim, time_us)
    if sen["updated"][GYRO]:
        imu["gyro_vibration_radps"] = _vibration(imu["gyro_vibration_radps"], g_last, gyro[0], gyro[1], gyro[2])
    if sen["updated"][ACCEL]:
        imu["accel_vibration_mps2"] = _vibration(imu["accel_vibration_mps2"], a_last, accel[0], accel[1], accel[2])


@njit(cache=True)
def _mag(cfg, sen, truth, time_us: int) -> None:
    """Earth's field in the body, R_WB^T field_W, with offsets and noise."""
    r = quat_to_rot_rows(truth["q_WB"])
    field, offset, sigma = cfg["earth_field_W_gauss"], cfg["mag_offset_B_gauss"], cfg["mag_noise_gauss"]
    rng = sen["rng"]
    m0 = r[0] * field[0] + r[3] * field[1] + r[6] * field[2] + offset[0] + sigma * normal(rng)
    m1 = r[1] * field[0] + r[4] * field[1] + r[7] * field[2] + offset[1] + sigma * normal(rng)
    m2 = r[2] * field[0] + r[5] * field[1] + r[8] * field[2] + offset[2] + sigma * normal(rng)
    m0, m1, m2 = _turned(cfg["R_B_imu"], m0, m1, m2)    # the board's rotation: PX4 turns its magnetometers too
    _deliver(sen, MAG, sen["mag_B_gauss"], m0, m1, m2, 3, MAG_FULL_SCALE_GAUSS, time_us)


@njit(cache=True)
def _baro(cfg, sen, truth, time_us: int) -> None:
    """Static pressure at the plant's altitude, with noise, drift and offset."""
    baro = sen["baro"]
    baro["drift_Pa"] += cfg["baro_drift_Pa_per_sample"]
    alt_m = cfg["home_alt_m"] + truth["p_W_m"][2]
    clean = (pressure_from_altitude(alt_m) + cfg["baro_noise_Pa"] * normal(sen["rng"]) + baro["drift_Pa"]
             + cfg["baro_offset_Pa"])
    reading = np.empty(1)
    reading[0] = baro["pressure_Pa"]
    _deliver(sen, BARO, reading, clean, 0.0, 0.0, 1, BARO_FULL_SCALE_PA, time_us)
    if sen["updated"][BARO]:
        baro["pressure_Pa"] = reading[0]
        baro["pressure_alt_m"] = altitude_from_pressure(reading[0])
        baro["temperature_degC"] = ISA_TEMPERATURE_K - ISA_LAPSE_K_PER_M * alt_m - KELVIN_AT_0_DEGC


@njit(cache=True)
def _gps_take(cfg, sen, truth, time_us: int) -> None:
    """The receiver measures now; the sample is delivered gps_delay_us later (dropped when the
    queue is full, as a receiver drops what it cannot send)."""
    q, rng = sen["gps_queue"], sen["rng"]
    if q["count"] == GPS_PENDING:
        return
    k = (q["head"] + q["count"]) % GPS_PENDING
    q["due_us"][k], q["taken_us"][k] = time_us + cfg["gps_delay_us"], time_us
    sigma_p = (cfg["gps_xy_noise_m"], cfg["gps_xy_noise_m"], cfg["gps_z_noise_m"])
    sigma_v = (cfg["gps_xy_vel_noise_mps"], cfg["gps_xy_vel_noise_mps"], cfg["gps_z_vel_noise_mps"])
    for i in range(3):
        q["p_W_m"][k, i] = truth["p_W_m"][i] + sigma_p[i] * normal(rng)
        q["v_W_mps"][k, i] = truth["v_W_mps"][i] + sigma_v[i] * normal(rng)
    q["count"] += 1


@njit(cache=True)
def _gps_deliver(cfg, sen, time_us: int) -> None:
    """The oldest pending sample, once it is due, becomes the reading."""
    q, gps = sen["gps_queue"], sen["gps"]
    if q["count"] == 0 or q["due_us"][q["head"]] > time_us:
        return
    k = q["head"]
    q["head"], q["count"] = (k + 1) % GPS_PENDING, q["count"] - 1
    before = sen["sample_us"][GPS]
    _deliver(sen, GPS, gps["p_W_m"], q["p_W_m"][k, 0], q["p_W_m"][k, 1], q["p_W_m"][k, 2], 3, GPS_FULL_SCALE_M,
             time_us)
    if sen["sample_us"][GPS] == before:
        return
    # Velocity faults as position ones: garbage at a tenth of the scale per second, the drift's rate added.
    fault = sen["fault"][GPS]
    v = np.empty(3)
    for i in range(3):
        v[i] = q["v_W_mps"][k, i]
    if fault["kind"] == FAULT_DRIFT:
        rate = DEFAULT_DRIFT_PER_S[GPS] if math.isnan(fault["value"]) else fault["value"]
        for i in range(3):
            v[i] += rate
    if fault["kind"] == FAULT_GARBAGE:
        amplitude = 0.1 * (GPS_FULL_SCALE_M if math.isnan(fault["value"]) else fault["value"])
        for i in range(3):
            v[i] = amplitude * (2.0 * uniform(sen["rng"]) - 1.0)
    if fault["kind"] != FAULT_STUCK:
        gps["taken_us"] = q["taken_us"][k]
        for i in range(3):
            gps["v_W_mps"][i] = v[i]
    fix = cfg["gps_satellites"] >= GPS_MIN_SATELLITES
    gps["fix_type"] = GPS_FIX_3D if fix else GPS_NO_FIX
    gps["satellites_used"] = cfg["gps_satellites"]
    figures = GPS_FIX_FIGURES if fix else GPS_NO_FIX_FIGURES
    gps["eph_m"], gps["epv_m"], gps["hdop"], gps["vdop"], gps["speed_accuracy_mps"] = figures


@njit(cache=True)
def _health(cfg, sen, time_us: int) -> None:
    for k in range(N_SENSORS):
        present = cfg["present"][k] != 0
        sen["present"][k] = present
        sen["healthy"][k] = present and time_us - sen["sample_us"][k] <= cfg["health_timeout_us"][k]


@njit(cache=True)
def sample(cfg, sen, truth, tick: int, time_us: int) -> None:
    """The tick's samples of the plant's state `truth` (a PLANT record) into the SENSORS record."""
    for k in range(N_SENSORS):
        sen["updated"][k] = 0
    _imu(cfg, sen, truth, tick, time_us)
    period = cfg["period_ticks"]
    if cfg["present"][MAG] and (tick + _PHASE_TICKS[MAG]) % period[MAG] == 0:
        _mag(cfg, sen, truth, time_us)
    if cfg["present"][BARO] and (tick + _PHASE_TICKS[BARO]) % period[BARO] == 0:
        _baro(cfg, sen, truth, time_us)
    if cfg["present"][GPS]:
        if (tick + _PHASE_TICKS[GPS]) % period[GPS] == 0:
            _gps_take(cfg, sen, truth, time_us)
        _gps_deliver(cfg, sen, time_us)
    _health(cfg, sen, time_us)


@njit(cache=True)
def start(cfg, sen, time_us: int) -> None:
    """Power on: the turn-on biases drawn, no samples yet (resample takes the first)."""
    imu = sen["imu"]
    for i in range(3):
        imu["gyro_bias_imu_radps"][i] = cfg["gyro_bias0_radps"] * normal(sen["rng"])
        imu["accel_bias_imu_mps2"][i] = cfg["accel_bias0_mps2"] * normal(sen["rng"])
    for k in range(N_SENSORS):
        sen["sample_us"][k] = time_us - 10 * cfg["health_timeout_us"][k]     # none yet


@njit(cache=True)
def reading_biases(cfg, sen, gyro_bias_B_radps, accel_bias_B_mps2) -> None:
    """Into the two (3,) arrays: the biases of the gyro [rad/s] and accelerometer [m/s^2] readings
    the firmware gets, in the body frame: the sensors' true ones, less the gyro's calibrated
    offset, turned by the board's rotation (as _imu makes the readings)."""
    imu, off, r = sen["imu"], cfg["gyro_offset_imu_radps"], cfg["R_B_imu"]
    gb, ab = imu["gyro_bias_imu_radps"], imu["accel_bias_imu_mps2"]
    gyro_bias_B_radps[0], gyro_bias_B_radps[1], gyro_bias_B_radps[2] = _turned(
        r, gb[0] - off[0], gb[1] - off[1], gb[2] - off[2])
    accel_bias_B_mps2[0], accel_bias_B_mps2[1], accel_bias_B_mps2[2] = _turned(r, ab[0], ab[1], ab[2])


@njit(cache=True)
def resample(cfg, sen, truth, time_us: int) -> None:
    """A sample of IMU, magnetometer and barometer now, and no GPS sample in flight: after the
    plant was moved (Vehicle.fly_trajectory), the readings are of where it is."""
    for k in range(N_SENSORS):
        sen["updated"][k] = 0
    sen["gps_queue"]["count"] = 0
    _imu(cfg, sen, truth, 1, time_us)
    if cfg["present"][MAG]:
        _mag(cfg, sen, truth, time_us)
    if cfg["present"][BARO]:
        _baro(cfg, sen, truth, time_us)
    _health(cfg, sen, time_us)


# ----------------------------------------------------------------------------- the fault API

def set_sensor_fault(state: np.void, sensor: str, instance: int, kind: str, value: float | None = None) -> None:
    """Inject a fault into a sensor of a board's BOARD_STATE record (writable): sensor one of
    SENSOR_NAMES, instance as MAV_CMD_INJECT_FAILURE's param 3 (0: all, 1: the first; each sensor
    has one), kind one of FAULT_KINDS ("ok" clears), value its amplitude or drift rate in the
    reading's unit (None: the default; see the module docstring). ValueError for anything else."""
    if sensor not in SENSOR_NAMES:
        raise ValueError(f"unknown sensor {sensor!r}: one of {', '.join(SENSOR_NAMES)}")
    if instance not in (0, 1):
        raise ValueError(f"{sensor} instance {instance}: there is one (0: all, 1: the first)")
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault kind {kind!r}: one of {', '.join(FAULT_KINDS)}")
    amount = math.nan if value is None else float(value)
    if value is not None and not math.isfinite(amount):
        raise ValueError(f"{sensor} fault value must be finite, got {value}")
    fault = state["sensors"]["fault"][SENSOR_NAMES.index(sensor)]
    fault["kind"], fault["value"], fault["since_us"] = FAULT_KINDS.index(kind), amount, state["time_us"]


def silent_sensors(sen: np.void) -> list[str]:
    """The sensors fitted (SENSORS record) that delivered since power-on and have stopped: one
    that has not delivered yet (start dates its last sample before time 0) is starting."""
    return [name for k, name in enumerate(SENSOR_NAMES)
            if sen["present"][k] and not sen["healthy"][k] and sen["sample_us"][k] >= 0]


def sensor_faults(state: np.void) -> dict[str, tuple[str, float]]:
    """The sensors with a fault: name -> (kind, value; NaN: the default)."""
    faults = state["sensors"]["fault"]
    return {name: (FAULT_KINDS[int(faults[k]["kind"])], float(faults[k]["value"]))
            for k, name in enumerate(SENSOR_NAMES) if faults[k]["kind"] != FAULT_OK}
