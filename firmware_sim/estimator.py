"""The state estimator: a complementary filter over the sensors, whose output the law flies on.

Attitude: PX4's attitude_estimator_q (a Mahony passive complementary filter on SO(3)), q_dot =
1/2 q (x) (omega_gyro - b + c), the correction c = ATT_W_ACC (u x u_hat) + ATT_W_MAG R^T (0, 0,
-e_psi) and the gyro bias b_dot = -ATT_W_GYRO_BIAS c (below 10 deg/s, |b| <= ATT_BIAS_MAX). u is
the direction of the specific force f (less its bias b_a); u_hat its prediction: R^T e_z
unaccelerated (used within 0.9..1.1 g), or, while GPS is fused, R^T (R f + k_v) with k_v the
correction the aids make to the velocity (the acceleration the IMU got wrong; Hua, Control Eng.
Practice 2010): this vehicle accelerates without tilting, where gravity alone would misread its
attitude. e_psi is the magnetometer's heading in W less the field's (its declination).

Position and velocity in W: p_dot = v + k_p, v_dot = R (f - b_a) - g e_z + k_v, and the
accelerometer's bias b_a_dot = -EST_W_ACC_BIAS R^T k_v (|b_a| <= EKF2_ABL_LIM): at rest a bias and
a tilt look alike, rotations tell them apart. Each aid (GPS position and velocity, barometric
height; firmware_sim.estimator_parts) sets, when a sample passes its gate, correction rates held
until its next sample is due: a position innovation e with weight w adds 2 w e to k_p and w^2 e to
k_v (the error decays as (s + w)^2), a velocity innovation w_v e. The GPS arrives EKF2_GPS_DELAY
late: its innovation is taken against the estimate of that time (a ring buffer of past estimates)
and corrects the present; the corrections made since count as made to that past estimate too (the
history keeps the estimates less the corrections' running sums), so that a sample sees what the
one before it corrected.

It starts by aligning at rest (EST_ALIGN_T): the attitude from the mean specific force and field
(TRIAD, as attitude_estimator_q initialises), the gyro bias as the mean rate (PX4 calibrates it at
rest), the accelerometer's bias along the specific force as its excess over g, the height
reference from the mean barometer; position zero (the local origin is where it started, as
EKF2's is). The law's rates and accelerations are PX4's: the gyro through a 2nd-order Butterworth
at IMU_GYRO_CUTOFF less the bias, the specific force through one at IMU_ACCEL_CUTOFF less its bias
rotated to W less gravity, the differenced gyro through one at IMU_DGYRO_CUTOFF.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.rotations import quat_to_rot_into
from firmware_sim.estimator_parts import (AID, BIQUAD, FUSION_TIMEOUT_S, HISTORY_TICKS, NO_AID_TIMEOUT_S, biquad,
                                          biquad_settle, butterworth, fuse_baro, fuse_gps, fuse_mag, heading_error,
                                          triad_into)
from firmware_sim.sensors import ACCEL, BARO, GPS, GYRO, MAG

#: phase: aligning at rest, navigating, or the true state (SIM_EST_TRUTH).
PHASE_ALIGNING, PHASE_NAVIGATING, PHASE_TRUTH = 1, 2, 3
#: attitude_estimator_q: the accelerometer is trusted unaccelerated within this band of g ...
_ACC_BAND = (0.9, 1.1)
#: ... and, compensated by the GPS, above this fraction of g (free fall has no direction).
_ACC_COMPENSATED_MIN = 0.5
_BIAS_LEARN_MAX_RATE_RADPS = 0.175      # attitude_estimator_q learns the bias below 10 deg/s
#: EKF2_ABL_LIM: the accelerometer bias is at most this [m/s^2].
ACCEL_BIAS_MAX_MPS2 = 0.4
#: The position accuracy reported grows this fast without GPS.
DEAD_RECKONING_GROWTH_MPS = 1.0

ESTIMATOR_CONFIG = np.dtype([
    ("truth", "u1"),                        # SIM_EST_TRUTH
    ("dt_s", "f8"),
    ("gravity_mps2", "f8"),
    ("w_acc", "f8"), ("w_mag", "f8"), ("w_gyro_bias", "f8"), ("bias_max_radps", "f8"),     # ATT_*
    ("w_xy_gps_p", "f8"), ("w_xy_gps_v", "f8"), ("w_z_baro", "f8"), ("w_z_gps_p", "f8"),  # EST_W_*
    ("w_z_gps_v", "f8"), ("w_acc_bias", "f8"),
    ("gps_delay_ticks", "i8"),
    ("gps_p_noise_m", "f8"), ("gps_v_noise_mps", "f8"), ("gps_p_gate", "f8"), ("gps_v_gate", "f8"),
    ("baro_noise_m", "f8"), ("baro_gate", "f8"), ("head_noise_rad", "f8"), ("head_gate", "f8"),
    ("gyro_lpf", BIQUAD), ("accel_lpf", BIQUAD), ("dgyro_lpf", BIQUAD),
    ("align_us", "i8"),
    ("earth_field_W_gauss", "f8", (3,)),
    ("declination_rad", "f8"),              # the field's heading in W
])

#: What the estimator reports (ESTIMATOR_STATUS, SYS_STATUS, the commander's failsafes).
STATUS = np.dtype([
    ("aligned", "u1"),
    ("attitude_valid", "u1"),               # aligned, gyro and accelerometer sampling
    ("horizontal_valid", "u1"),             # GPS fused within NO_AID_TIMEOUT_S
    ("vertical_valid", "u1"),               # barometer or GPS height fused within it
    ("gps_fusing", "u1"), ("baro_fusing", "u1"), ("mag_fusing", "u1"),     # within FUSION_TIMEOUT_S
    ("gps_glitch", "u1"),                   # the last GPS sample failed its gate
    ("gps_pos_innov_W_m", "f8", (3,)),
    ("gps_vel_innov_W_mps", "f8", (3,)),
    ("baro_innov_m", "f8"),
    ("heading_innov_rad", "f8"),
    ("pos_test_ratio", "f8"), ("vel_test_ratio", "f8"), ("hgt_test_ratio", "f8"), ("mag_test_ratio", "f8"),
    ("pos_horiz_accuracy_m", "f8"), ("pos_vert_accuracy_m", "f8"),
    ("reset_count", "i8"),                  # jumps of the estimate (resets to an aid)
])

ESTIMATOR = np.dtype([
    ("phase", "u1"),
    ("start_us", "i8"),
    ("q_WB", "f8", (4,)),
    ("gyro_bias_B_radps", "f8", (3,)),
    ("p_W_m", "f8", (3,)),
    ("v_W_mps", "f8", (3,)),
    ("accel_bias_B_mps2", "f8", (3,)),      # b_a
    ("baro_ref_m", "f8"),                   # the barometer's altitude of the local origin
    ("align_n", "i8", (4,)),                # samples summed while aligning: gyro, accel, mag, baro
    ("align_gyro_B_radps", "f8", (3,)), ("align_accel_B_mps2", "f8", (3,)), ("align_mag_B_gauss", "f8", (3,)),
    ("align_baro_m", "f8"),
    ("gyro_lpf", "f8", (3, 2)), ("accel_lpf", "f8", (3, 2)), ("dgyro_lpf", "f8", (3, 2)),     # delay lines
    ("gyro_prev_B_radps", "f8", (3,)),
    ("corrected_p_W_m", "f8", (3,)),        # the corrections' sums since the start: to p,
    ("corrected_v_W_mps", "f8", (3,)),      # to v
    ("history_p_W_m", "f8", (HISTORY_TICKS, 3)),        # past estimates less those sums
    ("history_v_W_mps", "f8", (HISTORY_TICKS, 3)),
    ("history_head", "i8"),                 # where the next estimate goes
    ("R_WB", "f8", (3, 3)),                 # q_WB as a rotation (the tick's scratch)
    ("f_B_mps2", "f8", (3,)),               # the specific force less b_a (the tick's scratch)
    ("c_p_W_mps", "f8", (3,)),              # the corrections of the tick: k_p,
    ("c_v_W_mps2", "f8", (3,)),             # k_v
    ("gps", AID), ("baro", AID), ("mag", AID),
    ("mag_B_gauss", "f8", (3,)),            # the last magnetometer sample, used until the next
    ("status", STATUS),
])


def configure(params, dt_s: float, earth_field_W_gauss: tuple[float, float, float]) -> np.void:
    """An ESTIMATOR_CONFIG record from the parameter table, for ticks of dt_s."""
    c = np.zeros(1, ESTIMATOR_CONFIG)[0]
    c["truth"], c["dt_s"], c["gravity_mps2"] = params["SIM_EST_TRUTH"], dt_s, params["VEH_GRAVITY"]
    for name in ("w_acc", "w_mag", "w_gyro_bias"):
        c[name] = params["ATT_" + name.upper()]
    c["bias_max_radps"] = params["ATT_BIAS_MAX"]
    for name in ("w_xy_gps_p", "w_xy_gps_v", "w_z_baro", "w_z_gps_p", "w_z_gps_v", "w_acc_bias"):
        c[name] = params["EST_" + name.upper()]
    c["gps_delay_ticks"] = min(HISTORY_TICKS - 1, round(params["EKF2_GPS_DELAY"] * 1e-3 / dt_s))
    c["gps_p_noise_m"], c["gps_v_noise_mps"] = params["EKF2_GPS_P_NOISE"], params["EKF2_GPS_V_NOISE"]
    c["gps_p_gate"], c["gps_v_gate"] = params["EKF2_GPS_P_GATE"], params["EKF2_GPS_V_GATE"]
    c["baro_noise_m"], c["baro_gate"] = params["EKF2_BARO_NOISE"], params["EKF2_BARO_GATE"]
    c["head_noise_rad"], c["head_gate"] = params["EKF2_HEAD_NOISE"], params["EKF2_HDG_GATE"]
    sample_hz = 1.0 / dt_s
    c["gyro_lpf"] = butterworth(params["IMU_GYRO_CUTOFF"], sample_hz)
    c["accel_lpf"] = butterworth(params["IMU_ACCEL_CUTOFF"], sample_hz)
    c["dgyro_lpf"] = butterworth(params["IMU_DGYRO_CUTOFF"], sample_hz)
    c["align_us"] = round(params["EST_ALIGN_T"] * 1e6)
    c["earth_field_W_gauss"] = earth_field_W_gauss
    c["declination_rad"] = math.atan2(earth_field_W_gauss[1], earth_field_W_gauss[0])
    return c


# ----------------------------------------------------------------------------- the filter

@njit(cache=True)
def _attitude(cfg, est, sen, R: np.ndarray, c_v: np.ndarray, time_us: int) -> None:
    """Mahony's correction from the accelerometer and magnetometer, the bias, and q integrated
    over the tick with the corrected rate (q as R before, R after)."""
    dt, g = cfg["dt_s"], cfg["gravity_mps2"]
    f, gyro, b = est["f_B_mps2"], sen["imu"]["gyro_B_radps"], est["gyro_bias_B_radps"]
    c0 = c1 = c2 = p0 = p1 = p2 = 0.0
    norm_f = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
    if sen["updated"][ACCEL] and norm_f > 0.0:
        use = False
        if time_us < est["gps"]["until_us"] and norm_f > _ACC_COMPENSATED_MIN * g:
            # u_hat = R^T (R f + c_v): what the specific force should be, given the GPS.
            p0 = f[0] + R[0, 0] * c_v[0] + R[1, 0] * c_v[1] + R[2, 0] * c_v[2]
            p1 = f[1] + R[0, 1] * c_v[0] + R[1, 1] * c_v[1] + R[2, 1] * c_v[2]
            p2 = f[2] + R[0, 2] * c_v[0] + R[1, 2] * c_v[1] + R[2, 2] * c_v[2]
            use = True
        elif _ACC_BAND[0] * g < norm_f < _ACC_BAND[1] * g:
            p0, p1, p2 = R[2, 0], R[2, 1], R[2, 2]
            use = True
        if use:
            norm_p = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
            u0, u1, u2 = f[0] / norm_f, f[1] / norm_f, f[2] / norm_f
            p0, p1, p2 = p0 / norm_p, p1 / norm_p, p2 / norm_p
            w = cfg["w_acc"]
            c0, c1, c2 = w * (u1 * p2 - u2 * p1), w * (u2 * p0 - u0 * p2), w * (u0 * p1 - u1 * p0)
    if time_us < est["mag"]["until_us"]:
        e = heading_error(cfg, R, est["mag_B_gauss"])
        if not math.isnan(e):
            k = -cfg["w_mag"] * e                  # about W's z, in B: R^T (0, 0, k)
            c0 += R[2, 0] * k
            c1 += R[2, 1] * k
            c2 += R[2, 2] * k
    if not sen["updated"][GYRO]:
        return                                      # no rate, no propagation
    r0, r1, r2 = gyro[0] - b[0], gyro[1] - b[1], gyro[2] - b[2]
    if math.sqrt(r0 * r0 + r1 * r1 + r2 * r2) < _BIAS_LEARN_MAX_RATE_RADPS:
        k, limit = cfg["w_gyro_bias"] * dt, cfg["bias_max_radps"]
        b[0] = min(max(b[0] - k * c0, -limit), limit)
        b[1] = min(max(b[1] - k * c1, -limit), limit)
        b[2] = min(max(b[2] - k * c2, -limit), limit)
    r0, r1, r2 = r0 + c0, r1 + c1, r2 + c2
    q = est["q_WB"]
    h = 0.5 * dt
    w_, x, y, z = q[0], q[1], q[2], q[3]
    q[0] = w_ + h * (-x * r0 - y * r1 - z * r2)
    q[1] = x + h * (w_ * r0 + y * r2 - z * r1)
    q[2] = y + h * (w_ * r1 - x * r2 + z * r0)
    q[3] = z + h * (w_ * r2 + x * r1 - y * r0)
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    for i in range(4):
        q[i] /= n


@njit(cache=True)
def _add_held(aid, c_p: np.ndarray, c_v: np.ndarray, time_us: int) -> None:
    if time_us < aid["until_us"]:
        for i in range(3):
            c_p[i] += aid["corr_p_W_mps"][i]
            c_v[i] += aid["corr_v_W_mps2"][i]


@njit(cache=True)
def _navigate(cfg, est, sen, time_us: int) -> None:
    """One tick of the filter (see the module docstring)."""
    dt, g = cfg["dt_s"], cfg["gravity_mps2"]
    R, c_p, c_v = est["R_WB"], est["c_p_W_mps"], est["c_v_W_mps2"]
    quat_to_rot_into(est["q_WB"], R)
    for i in range(3):
        c_p[i] = c_v[i] = 0.0
    _add_held(est["gps"], c_p, c_v, time_us)
    _add_held(est["baro"], c_p, c_v, time_us)
    f, b_a = est["f_B_mps2"], est["accel_bias_B_mps2"]
    for i in range(3):
        f[i] = sen["imu"]["accel_B_mps2"][i] - b_a[i]
    if sen["updated"][MAG]:
        fuse_mag(cfg, est, sen["mag_B_gauss"], R, time_us)
    _attitude(cfg, est, sen, R, c_v, time_us)
    k_b = cfg["w_acc_bias"] * dt
    for i in range(3):             # b_a -= w R^T k_v dt, with the attitude the correction was made in
        b_a[i] = min(max(b_a[i] - k_b * (R[0, i] * c_v[0] + R[1, i] * c_v[1] + R[2, i] * c_v[2]),
                         -ACCEL_BIAS_MAX_MPS2), ACCEL_BIAS_MAX_MPS2)
    quat_to_rot_into(est["q_WB"], R)
    p, v = est["p_W_m"], est["v_W_mps"]
    has_accel = sen["updated"][ACCEL] != 0
    for i in range(3):
        a = R[i, 0] * f[0] + R[i, 1] * f[1] + R[i, 2] * f[2] - (g if i == 2 else 0.0) if has_accel else 0.0
        p[i] += (v[i] + c_p[i]) * dt + 0.5 * a * dt * dt
        v[i] += (a + c_v[i]) * dt
    k = est["history_head"]
    for i in range(3):
        est["corrected_p_W_m"][i] += c_p[i] * dt
        est["corrected_v_W_mps"][i] += c_v[i] * dt
        est["history_p_W_m"][k, i] = p[i] - est["corrected_p_W_m"][i]
        est["history_v_W_mps"][k, i] = v[i] - est["corrected_v_W_mps"][i]
    est["history_head"] = (k + 1) % HISTORY_TICKS
    if sen["updated"][GPS]:
        fuse_gps(cfg, est, sen["gps"], time_us)
    if sen["updated"][BARO]:
        fuse_baro(cfg, est, sen["baro"], time_us)


@njit(cache=True)
def _align(cfg, est, sen, time_us: int) -> None:
    """At rest: sum the samples; the attitude from their means, the bias their mean rate; done
    after EST_ALIGN_T."""
    n = est["align_n"]
    imu = sen["imu"]
    _sum(sen["updated"][GYRO], imu["gyro_B_radps"], est["align_gyro_B_radps"], n, 0)
    _sum(sen["updated"][ACCEL], imu["accel_B_mps2"], est["align_accel_B_mps2"], n, 1)
    _sum(sen["updated"][MAG], sen["mag_B_gauss"], est["align_mag_B_gauss"], n, 2)
    if sen["updated"][BARO]:
        n[3] += 1
        est["align_baro_m"] += sen["baro"]["pressure_alt_m"]
    _aligned_attitude(cfg, est)
    if time_us - est["start_us"] >= cfg["align_us"] and n[1] > 0:
        if n[3] > 0:
            est["baro_ref_m"] = est["align_baro_m"] / n[3]
        est["phase"] = PHASE_NAVIGATING
        est["baro"]["fused_us"] = est["gps"]["fused_us"] = est["mag"]["fused_us"] = time_us


@njit(cache=True)
def _sum(updated: int, sample: np.ndarray, total: np.ndarray, n: np.ndarray, k: int) -> None:
    if updated:
        n[k] += 1
        for i in range(3):
            total[i] += sample[i]


@njit(cache=True)
def _aligned_attitude(cfg, est) -> None:
    """q and the gyro bias from the alignment's sums so far (no magnetometer: heading north)."""
    n = est["align_n"]
    if n[0] > 0:
        for i in range(3):
            est["gyro_bias_B_radps"][i] = est["align_gyro_B_radps"][i] / n[0]
    if n[1] == 0:
        return
    # At rest the specific force is g: what it reads beyond is a bias along it (across it, a tilt).
    f = est["align_accel_B_mps2"]
    norm = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
    excess = (norm / n[1] - cfg["gravity_mps2"]) / norm
    for i in range(3):
        est["accel_bias_B_mps2"][i] = excess * f[i]
    field, reference = np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    if n[2] > 0:
        for i in range(3):
            field[i], reference[i] = est["align_mag_B_gauss"][i], cfg["earth_field_W_gauss"][i]
    triad_into(est["align_accel_B_mps2"], field, reference, est["q_WB"])


@njit(cache=True)
def _output(cfg, est, sen, out) -> None:
    """The ESTIMATE record the law reads: the filtered rates and accelerations with the attitude,
    position and velocity."""
    dt, g = cfg["dt_s"], cfg["gravity_mps2"]
    gyro, f, b = sen["imu"]["gyro_B_radps"], sen["imu"]["accel_B_mps2"], est["gyro_bias_B_radps"]
    b_a = est["accel_bias_B_mps2"]
    for i in range(4):
        out["q_WB"][i] = est["q_WB"][i]
    R = out["R_WB"]
    quat_to_rot_into(out["q_WB"], R)
    for i in range(3):
        out["p_W_m"][i] = est["p_W_m"][i]
        out["v_W_mps"][i] = est["v_W_mps"][i]
        out["omega_B_radps"][i] = biquad(cfg["gyro_lpf"], est["gyro_lpf"][i], gyro[i]) - b[i]
        out["omega_dot_B_radps2"][i] = biquad(cfg["dgyro_lpf"], est["dgyro_lpf"][i],
                                              (gyro[i] - est["gyro_prev_B_radps"][i]) / dt)
        est["gyro_prev_B_radps"][i] = gyro[i]
    f0 = biquad(cfg["accel_lpf"], est["accel_lpf"][0], f[0]) - b_a[0]
    f1 = biquad(cfg["accel_lpf"], est["accel_lpf"][1], f[1]) - b_a[1]
    f2 = biquad(cfg["accel_lpf"], est["accel_lpf"][2], f[2]) - b_a[2]
    for i in range(3):
        out["a_W_mps2"][i] = R[i, 0] * f0 + R[i, 1] * f1 + R[i, 2] * f2
    out["a_W_mps2"][2] -= g


@njit(cache=True)
def _report(cfg, est, sen, time_us: int) -> None:
    st = est["status"]
    navigating = est["phase"] == PHASE_NAVIGATING
    gps, baro, mag = est["gps"], est["baro"], est["mag"]
    fresh, dead_reckoning = FUSION_TIMEOUT_S * 1e6, NO_AID_TIMEOUT_S * 1e6
    st["aligned"] = navigating
    st["attitude_valid"] = navigating and sen["healthy"][GYRO] != 0 and sen["healthy"][ACCEL] != 0
    st["gps_fusing"] = navigating and time_us - gps["fused_us"] <= fresh
    st["baro_fusing"] = navigating and time_us - baro["fused_us"] <= fresh
    st["mag_fusing"] = navigating and time_us - mag["fused_us"] <= fresh
    st["horizontal_valid"] = navigating and time_us - gps["fused_us"] <= dead_reckoning
    st["vertical_valid"] = navigating and min(time_us - gps["fused_us"], time_us - baro["fused_us"]) <= dead_reckoning
    reading = sen["gps"]
    growth = DEAD_RECKONING_GROWTH_MPS * 1e-6
    st["pos_horiz_accuracy_m"] = reading["eph_m"] + growth * (time_us - gps["fused_us"])
    st["pos_vert_accuracy_m"] = min(reading["epv_m"] + growth * (time_us - gps["fused_us"]),
                                    cfg["baro_noise_m"] + growth * (time_us - baro["fused_us"]))


@njit(cache=True)
def update(cfg, est, sen, out, time_us: int) -> None:
    """One tick: the estimator (ESTIMATOR record est) takes the tick's samples (SENSORS sen) and
    writes the estimate (ESTIMATE out)."""
    if est["phase"] == PHASE_ALIGNING:
        _align(cfg, est, sen, time_us)
        for i in range(3):
            est["p_W_m"][i] = est["v_W_mps"][i] = 0.0
    else:
        _navigate(cfg, est, sen, time_us)
    _output(cfg, est, sen, out)
    _report(cfg, est, sen, time_us)


# ----------------------------------------------------------------------------- (re)starts

@njit(cache=True)
def _settle_filters(cfg, est, sen) -> None:
    gyro, f = sen["imu"]["gyro_B_radps"], sen["imu"]["accel_B_mps2"]
    for i in range(3):
        biquad_settle(cfg["gyro_lpf"], est["gyro_lpf"][i], gyro[i])
        biquad_settle(cfg["accel_lpf"], est["accel_lpf"][i], f[i])
        biquad_settle(cfg["dgyro_lpf"], est["dgyro_lpf"][i], 0.0)
        est["gyro_prev_B_radps"][i] = gyro[i]


@njit(cache=True)
def _clear(aid, time_us: int) -> None:
    for i in range(3):
        aid["corr_p_W_mps"][i] = aid["corr_v_W_mps2"][i] = 0.0
    aid["until_us"] = aid["arrived_us"] = aid["fused_us"] = time_us
    aid["rejected_since_us"] = -1


@njit(cache=True)
def _clear_aids(est, time_us: int) -> None:
    _clear(est["gps"], time_us)
    _clear(est["baro"], time_us)
    _clear(est["mag"], time_us)


@njit(cache=True)
def start(cfg, est, sen, out, time_us: int) -> None:
    """Power on at rest: align from the sensors' first samples on (see the module docstring)."""
    est["phase"], est["start_us"] = PHASE_ALIGNING, time_us
    for k in range(4):
        est["align_n"][k] = 0
    for i in range(3):
        est["align_gyro_B_radps"][i] = est["align_accel_B_mps2"][i] = est["align_mag_B_gauss"][i] = 0.0
        est["p_W_m"][i] = est["v_W_mps"][i] = 0.0
    est["align_baro_m"] = 0.0
    for i in range(3):
        est["corrected_p_W_m"][i] = est["corrected_v_W_mps"][i] = est["accel_bias_B_mps2"][i] = 0.0
    for k in range(HISTORY_TICKS):
        for i in range(3):
            est["history_p_W_m"][k, i] = est["history_v_W_mps"][k, i] = 0.0
    _clear_aids(est, time_us)
    _settle_filters(cfg, est, sen)
    _align(cfg, est, sen, time_us)
    _output(cfg, est, sen, out)
    _report(cfg, est, sen, time_us)


@njit(cache=True)
def reset(cfg, est, sen, truth, out, time_us: int, gyro_bias_B_radps, accel_bias_B_mps2) -> None:
    """Restart navigating from the true state (PLANT truth), as if aligned and flown long before:
    the true pose and velocity, the readings' true biases (sensors.reading_biases: (3,), body
    frame), the barometer's reference of its last sample, a history at rest."""
    est["phase"] = PHASE_NAVIGATING
    for i in range(4):
        est["q_WB"][i] = truth["q_WB"][i]
    for i in range(3):
        est["p_W_m"][i], est["v_W_mps"][i] = truth["p_W_m"][i], truth["v_W_mps"][i]
        est["gyro_bias_B_radps"][i] = gyro_bias_B_radps[i]
        est["accel_bias_B_mps2"][i] = accel_bias_B_mps2[i]
        est["mag_B_gauss"][i] = sen["mag_B_gauss"][i]
        est["corrected_p_W_m"][i] = est["corrected_v_W_mps"][i] = 0.0
    est["baro_ref_m"] = sen["baro"]["pressure_alt_m"] - truth["p_W_m"][2]
    for k in range(HISTORY_TICKS):
        for i in range(3):
            est["history_p_W_m"][k, i], est["history_v_W_mps"][k, i] = truth["p_W_m"][i], truth["v_W_mps"][i]
    _clear_aids(est, time_us)
    _settle_filters(cfg, est, sen)
    _output(cfg, est, sen, out)
    _report(cfg, est, sen, time_us)


@njit(cache=True)
def mark_truth(est) -> None:
    """The estimate is the true state (SIM_EST_TRUTH): every flag valid, nothing rejected."""
    est["phase"] = PHASE_TRUTH
    st = est["status"]
    st["aligned"] = st["attitude_valid"] = st["horizontal_valid"] = st["vertical_valid"] = 1
    st["gps_fusing"] = st["baro_fusing"] = st["mag_fusing"] = 1
    st["gps_glitch"] = 0
    st["pos_test_ratio"] = st["vel_test_ratio"] = st["hgt_test_ratio"] = st["mag_test_ratio"] = 0.0
    st["pos_horiz_accuracy_m"] = st["pos_vert_accuracy_m"] = 0.0
