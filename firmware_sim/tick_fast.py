"""The compiled fast path of the tick: mixer, ESC and servo models, torque feedforward, and the
headless flight loop fused into one numba kernel.

firmware_sim.mixer, firmware_sim.actuators and controller.feedforward are the specification;
the functions here repeat their arithmetic operation for operation on flat float64 arrays
(Python's round() and numpy's are both round-half-even, as is numba's), and the kernels call
controller.law_fast, controller.trajectory_fast and firmware_sim.plant_fast for the rest. So
a run on this path agrees with the specification to the few ulp by which the compiled law,
sampler and plant differ from numpy's (tests/test_fast_path.py).

Flat layouts (float64 unless said):
  mixer calibration (N_MIX_CAL,) = [ESC_W_MAX_HW, per ESC (zero, span, spin), per servo
      (trim, rad_per_us, lo, hi, lo_int, hi_int)] (firmware_sim.mixer's calibration tuples);
  ESC state (N_ESC,) = [speed (4) rad/s, accel (4) rad/s^2, thrust scale (4), stopped (4, 0/1)];
  servo state (N_SERVO,) = [tilt (4) rad, rate (4) rad/s, accel (4) rad/s^2, stuck (4, 0/1), stuck angle (4) rad];
  actuator parameters (N_ACT,) = [dt, ESC gain 1 - exp(-dt/tau), ESC_W_MAX_HW, servo lag (0/1),
      servo gain, servo step limit SRV_RATE_MAX dt, angle limits (0/1), SRV_ANG_MIN, SRV_ANG_MAX];
  feedforward parameters (N_FF,) = [I_B (9), I_P (9), the arms' Rz (4 x 9), dt].
"""

from __future__ import annotations

import math

import numpy as np

from controller import law_fast, model as control_model
from controller.jit import JIT, njit
from controller.law_fast import law_kernel
from controller.trajectory_fast import sample_retargetable, sample_trajectory
from controller.vehicle_model import SPIN_DIRECTION, VehicleModel
from firmware_sim import plant_fast
from firmware_sim.actuators import EscBank, ServoBank, _lag_decay
from firmware_sim.mixer import Mixer
from firmware_sim.plant_fast import step_kernel

# The kernels take rotors 1 and 3 to spin positive, 2 and 4 negative.
assert tuple(SPIN_DIRECTION) == (1.0, -1.0, 1.0, -1.0)

N_MIX_CAL = 37
ESC_SPEED, ESC_ACCEL, ESC_THRUST_SCALE, ESC_STOPPED = 0, 4, 8, 12
N_ESC = 16
SRV_TILT, SRV_RATE, SRV_ACCEL, SRV_STUCK, SRV_STUCK_RAD = 0, 4, 8, 12, 16
N_SERVO = 20
A_DT, A_ESC_GAIN, A_ESC_W_MAX, A_SRV_LAG, A_SRV_GAIN, A_SRV_STEP, A_SRV_LIMITS, A_SRV_MIN, A_SRV_MAX = range(9)
N_ACT = 9
FF_I_B, FF_I_P, FF_R_Z, FF_DT = 0, 9, 18, 54
N_FF = 55


# ------------------------------------------------------------------------------ packing

def pack_mixer(mixer: Mixer) -> np.ndarray:
    """A Mixer's calibration as the (N_MIX_CAL,) vector mixer_kernel reads."""
    values = [mixer._w_max_radps]
    for cal in mixer._esc:
        values += [cal.zero_us, cal.span_us, cal.spin]
    for cal in mixer._servo:
        values += [cal.trim_us, cal.rad_per_us, cal.lo_us, cal.hi_us, cal.lo_int_us, cal.hi_int_us]
    return np.array(values, dtype=float)


def pack_actuators(esc: EscBank, servo: ServoBank, dt_s: float) -> np.ndarray:
    """The banks' time constants and limits for a tick of dt_s, as the (N_ACT,) vector."""
    out = np.zeros(N_ACT)
    out[A_DT] = dt_s
    out[A_ESC_GAIN] = 1.0 - _lag_decay(dt_s, esc._tau_s)
    out[A_ESC_W_MAX] = esc._w_max_radps
    out[A_SRV_LAG] = float(servo._tau_s > 0.0)
    out[A_SRV_GAIN] = 1.0 - _lag_decay(dt_s, servo._tau_s)
    out[A_SRV_STEP] = servo._rate_max_radps * dt_s
    if servo._limits_rad is not None:
        out[A_SRV_LIMITS] = 1.0
        out[A_SRV_MIN], out[A_SRV_MAX] = servo._limits_rad
    return out


def pack_feedforward(model: VehicleModel, dt_s: float) -> np.ndarray:
    """controller.feedforward's constants as the (N_FF,) vector the kernels read."""
    out = np.zeros(N_FF)
    out[FF_I_B:FF_I_B + 9] = np.asarray(model.I_B_kgm2, dtype=float).ravel()
    out[FF_I_P:FF_I_P + 9] = np.asarray(model.I_P_kgm2, dtype=float).ravel()
    out[FF_R_Z:FF_R_Z + 36] = np.array(control_model._R_Z_ARMS).ravel()
    out[FF_DT] = dt_s
    return out


# ------------------------------------------------------------------------------ kernels

@njit(**JIT)
def mixer_kernel(cal, rotor_cmd, tilt_cmd, outputs_us, saturated, speed_out, tilt_out):
    """Mixer.to_outputs: commands (4,), (4,) -> pulses (8,) int64, flags (8,) bool and the
    physical values (4,), (4,) they stand for. Returns the number of saturated outputs."""
    w_max = cal[0]
    n_sat = 0
    for i in range(4):
        zero, span, spin = cal[1 + 3 * i], cal[2 + 3 * i], cal[3 + 3 * i]
        fraction = rotor_cmd[i] * spin / w_max
        in_range = 0.0 <= fraction <= 1.0                 # False for NaN
        if not in_range:
            fraction = 1.0 if fraction > 1.0 else 0.0
        pulse = round(zero + fraction * span)
        outputs_us[i] = pulse
        saturated[i] = not in_range
        n_sat += not in_range
        speed_out[i] = spin * w_max * min(max((pulse - zero) / span, 0.0), 1.0)
    for i in range(4):
        k = 13 + 6 * i
        trim, rad_per_us, lo, hi, lo_int, hi_int = cal[k], cal[k + 1], cal[k + 2], cal[k + 3], cal[k + 4], cal[k + 5]
        pulse = trim + tilt_cmd[i] / rad_per_us
        in_range = lo <= pulse <= hi
        if math.isnan(pulse):
            pulse = trim
        pulse_int = round(min(max(pulse, lo_int), hi_int))
        outputs_us[4 + i] = pulse_int
        saturated[4 + i] = not in_range
        n_sat += not in_range
        tilt_out[i] = (pulse_int - trim) * rad_per_us
    return n_sat


@njit(**JIT)
def esc_kernel(act, esc, target_speed):
    """EscBank.step: the four lags one tick towards the signed target speeds (4,)."""
    dt, gain, w_max = act[A_DT], act[A_ESC_GAIN], act[A_ESC_W_MAX]
    for i in range(4):
        spin = 1.0 if i % 2 == 0 else -1.0                 # SPIN_DIRECTION
        target = target_speed[i] * spin
        if target < 0.0:
            target = 0.0
        if target > w_max:
            target = w_max
        if esc[ESC_STOPPED + i] != 0.0:
            target = 0.0
        target *= spin
        accel = (target - esc[ESC_SPEED + i]) * gain
        esc[ESC_SPEED + i] += accel
        esc[ESC_ACCEL + i] = accel / dt


@njit(**JIT)
def servo_kernel(act, srv, target_tilt):
    """ServoBank.step: the four servos one tick towards the target angles (4,)."""
    dt = act[A_DT]
    step_max = act[A_SRV_STEP]
    for i in range(4):
        target = target_tilt[i]
        if srv[SRV_STUCK + i] != 0.0:
            target = srv[SRV_STUCK_RAD + i]
        if act[A_SRV_LIMITS] != 0.0:
            if target < act[A_SRV_MIN]:
                target = act[A_SRV_MIN]
            if target > act[A_SRV_MAX]:
                target = act[A_SRV_MAX]
        delta = target - srv[SRV_TILT + i]
        if act[A_SRV_LAG] != 0.0:
            delta *= act[A_SRV_GAIN]
            if delta < -step_max:
                delta = -step_max
            if delta > step_max:
                delta = step_max
        srv[SRV_TILT + i] += delta
        rate = delta / dt
        srv[SRV_ACCEL + i] = (rate - srv[SRV_RATE + i]) / dt
        srv[SRV_RATE + i] = rate


@njit(**JIT)
def actuators_kernel(act, esc, srv, target_speed, target_tilt, u):
    """Both banks one tick towards their targets (4,), (4,); the PropellerInputs the plant reads
    then go into u (plant_fast's N_INPUTS layout)."""
    esc_kernel(act, esc, target_speed)
    servo_kernel(act, srv, target_tilt)
    for i in range(4):
        u[i] = esc[ESC_SPEED + i]
        u[4 + i] = esc[ESC_ACCEL + i]
        u[8 + i] = srv[SRV_TILT + i]
        u[12 + i] = srv[SRV_RATE + i]
        u[16 + i] = srv[SRV_ACCEL + i]
        u[20 + i] = esc[ESC_THRUST_SCALE + i]


@njit(**JIT)
def feedforward_kernel(ff, law_p, x, last_out, has_last, prev_tilt_rate, r_wb, omega, dist):
    """NeglectedTorqueFeedforward.update into dist (3,); updates prev_tilt_rate (4,).

    x: the law state [w, alpha]; last_out: the law's previous output (N_OUT,) if has_last.
    """
    kf, km, arm = law_p[law_fast.P_KF], law_p[law_fast.P_KM], law_p[law_fast.P_L]
    ib_inv = law_p[law_fast.P_IB_INV:law_fast.P_IB_INV + 9]
    i_b, i_p, dt = ff[FF_I_B:FF_I_B + 9], ff[FF_I_P:FF_I_P + 9], ff[FF_DT]
    # Eq (7)'s angular acceleration on the controller's own w and alpha.
    t0 = t1 = t2 = 0.0
    for i in range(4):
        jb, _ = law_fast._propeller_columns(i, math.sin(x[4 + i]), math.cos(x[4 + i]), kf, km, arm)
        t0 += jb[3] * x[i]
        t1 += jb[4] * x[i]
        t2 += jb[5] * x[i]
    wd0 = ib_inv[0] * t0 + ib_inv[1] * t1 + ib_inv[2] * t2
    wd1 = ib_inv[3] * t0 + ib_inv[4] * t1 + ib_inv[5] * t2
    wd2 = ib_inv[6] * t0 + ib_inv[7] * t1 + ib_inv[8] * t2
    w0, w1, w2 = omega[0], omega[1], omega[2]
    ibw0 = i_b[0] * w0 + i_b[1] * w1 + i_b[2] * w2
    ibw1 = i_b[3] * w0 + i_b[4] * w1 + i_b[5] * w2
    ibw2 = i_b[6] * w0 + i_b[7] * w1 + i_b[8] * w2
    tq0, tq1, tq2 = -(w1 * ibw2 - w2 * ibw1), -(w2 * ibw0 - w0 * ibw2), -(w0 * ibw1 - w1 * ibw0)
    for i in range(4):
        tilt_rate = last_out[law_fast.O_TILT_RATE.start + i] if has_last else 0.0
        w_dot = last_out[law_fast.O_W_DOT.start + i] if has_last else 0.0
        wi = x[i]
        speed = math.copysign(math.sqrt(abs(wi)), wi) if wi != 0.0 else 0.0
        rotor_accel = w_dot / (2.0 * max(abs(speed), 1.0))
        tilt_accel = (tilt_rate - prev_tilt_rate[i]) / dt
        prev_tilt_rate[i] = tilt_rate
        # r_p = Rz_i Rx(alpha_i)
        s, c = math.sin(x[4 + i]), math.cos(x[4 + i])
        rz = ff[FF_R_Z + 9 * i:FF_R_Z + 9 * i + 9]
        rp = (rz[0], rz[1] * c + rz[2] * s, -rz[1] * s + rz[2] * c,
              rz[3], rz[4] * c + rz[5] * s, -rz[4] * s + rz[5] * c,
              rz[6], rz[7] * c + rz[8] * s, -rz[7] * s + rz[8] * c)
        v0 = rp[0] * w0 + rp[3] * w1 + rp[6] * w2                  # r_p^T omega
        v1 = rp[1] * w0 + rp[4] * w1 + rp[7] * w2
        v2 = rp[2] * w0 + rp[5] * w1 + rp[8] * w2
        op0, op1, op2 = v0 + tilt_rate, v1, v2 + speed
        od0 = rp[0] * wd0 + rp[3] * wd1 + rp[6] * wd2 + tilt_accel  # r_p^T omega_dot - rate e_x x v + (...)
        od1 = rp[1] * wd0 + rp[4] * wd1 + rp[7] * wd2 + tilt_rate * v2
        od2 = rp[2] * wd0 + rp[5] * wd1 + rp[8] * wd2 - tilt_rate * v1 + rotor_accel
        ipo0 = i_p[0] * op0 + i_p[1] * op1 + i_p[2] * op2
        ipo1 = i_p[3] * op0 + i_p[4] * op1 + i_p[5] * op2
        ipo2 = i_p[6] * op0 + i_p[7] * op1 + i_p[8] * op2
        fr0, fr1, fr2 = v0 + tilt_rate, v1, v2                       # the frame's own rate
        r0 = i_p[0] * od0 + i_p[1] * od1 + i_p[2] * od2 + (fr1 * ipo2 - fr2 * ipo1)
        r1 = i_p[3] * od0 + i_p[4] * od1 + i_p[5] * od2 + (fr2 * ipo0 - fr0 * ipo2)
        r2 = i_p[6] * od0 + i_p[7] * od1 + i_p[8] * od2 + (fr0 * ipo1 - fr1 * ipo0)
        tq0 -= rp[0] * r0 + rp[1] * r1 + rp[2] * r2
        tq1 -= rp[3] * r0 + rp[4] * r1 + rp[5] * r2
        tq2 -= rp[6] * r0 + rp[7] * r1 + rp[8] * r2
    dist[0], dist[1], dist[2] = tq0, tq1, tq2


@njit(**JIT)
def integrate_kernel(law_p, x, out, dt):
    """controller.law.integrate in place on x = [w, alpha]; returns how many w_i were held."""
    floor = law_p[law_fast.P_W_MIN] ** 2
    held = 0
    for i in range(4):
        w = x[i] + out[law_fast.O_W_DOT.start + i] * dt
        if abs(w) < floor:
            w = (1.0 if i % 2 == 0 else -1.0) * floor          # SPIN_DIRECTION
            held += 1
        x[i] = w
        x[4 + i] = x[4 + i] + out[law_fast.O_TILT_RATE.start + i] * dt
    return held


@njit(**JIT)
def quat_to_rot_into(q, r):
    """R(q) row-major into r (9,), as controller.rotations.quat_to_rot."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    r[0], r[1], r[2] = 1 - 2 * (q2 * q2 + q3 * q3), 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)
    r[3], r[4], r[5] = 2 * (q1 * q2 + q0 * q3), 1 - 2 * (q1 * q1 + q3 * q3), 2 * (q2 * q3 - q0 * q1)
    r[6], r[7], r[8] = 2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)


@njit(**JIT)
def rot_to_quat_into(r, q):
    """The quaternion of r (9,) row-major into q (4,), as controller.rotations.rot_to_quat
    (Shepperd, w >= 0) in the same order of operations: the compiled telemetry's q_d_WB is then
    the snapshot's, bit for bit."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


# Control state (N_CTRL,): the IMU's previous velocity (3) and body rate (3), the feedforward's
# previous tilt rate (4), and 1.0 once the law has produced an output (0.0 after a reset).
C_PREV_V, C_PREV_OMEGA, C_PREV_TILT_RATE, C_HAS_LAST = 0, 3, 6, 10
N_CTRL = 11


@njit(**JIT)
def control_kernel(law_p, ff, acc_fb, compensate, plant_x, ctrl, law_x, ref, meas, dist, out, work, cmd):
    """Measurement, optional torque feedforward, the law (13), the integration of its state, and
    the commands it stands for: cmd (8,) = [signed rotor speeds (4), tilts (4)].

    Returns how many w_i were held at w_min, or -1 where A lost rank (out then partly written).
    """
    dt = ff[FF_DT]
    for n in range(3):
        meas[n] = plant_x[n]
        meas[3 + n] = plant_x[3 + n]
        meas[15 + n] = plant_x[10 + n]
    quat_to_rot_into(plant_x[6:10], meas[6:15])
    meas[law_fast.M_HAS_A] = 1.0 if acc_fb else 0.0
    meas[law_fast.M_HAS_OMEGA_DOT] = 1.0 if acc_fb else 0.0
    if acc_fb:
        # The IMU's accelerations: velocity and gyro differenced over the last tick.
        for n in range(3):
            meas[18 + n] = (plant_x[3 + n] - ctrl[C_PREV_V + n]) / dt
            meas[21 + n] = (plant_x[10 + n] - ctrl[C_PREV_OMEGA + n]) / dt
    for n in range(3):
        ctrl[C_PREV_V + n] = plant_x[3 + n]
        ctrl[C_PREV_OMEGA + n] = plant_x[10 + n]
    if compensate:
        feedforward_kernel(ff, law_p, law_x, out, ctrl[C_HAS_LAST] != 0.0, ctrl[C_PREV_TILT_RATE:C_PREV_TILT_RATE + 4],
                           meas[6:15], plant_x[10:13], dist)
    else:
        for n in range(3):
            dist[n] = 0.0
    if not law_kernel(law_p, law_x, meas, ref, dist, out, work):
        return -1
    ctrl[C_HAS_LAST] = 1.0
    held = integrate_kernel(law_p, law_x, out, dt)
    for n in range(4):
        w = law_x[n]
        cmd[n] = (1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0)) * math.sqrt(abs(w))     # sign(w) sqrt|w|
        cmd[4 + n] = law_x[4 + n]
    return held


@njit(**JIT)
def fly_kernel(traj, law_p, plant_p, mix_cal, act, ff, flags, n_ticks, log_every, plant_x, law_x, esc, srv, counters,
               log_t, log_p, log_p_d, log_r, log_e_p, log_e_r, log_tilt, log_w, log_speed, log_h, log_sigma):
    """firmware_sim.trajectory_flight.fly_trajectory's loop, whole, on flat arrays.

    flags: [with_mixer, compensate, measured accelerations] (int64). counters (int64):
    [saturations, rotor_min_clamps, tick where A lost rank (-1: none)]. The logs get one row
    per log_every ticks (FlightLog's fields; log_r (n, 9) row-major).
    """
    dt = act[A_DT]
    with_mixer, compensate, acc_fb = flags[0] != 0, flags[1] != 0, flags[2] != 0
    ref = np.zeros(law_fast.N_REF)
    meas = np.zeros(law_fast.N_MEAS)
    dist = np.zeros(law_fast.N_DIST)
    out = np.zeros(law_fast.N_OUT)
    law_work = np.zeros(law_fast.N_WORK)
    plant_work = np.zeros(plant_fast.N_WORK)
    u = np.zeros(plant_fast.N_INPUTS)
    x_new = np.zeros(plant_fast.N_STATE)
    aux = np.zeros(plant_fast.N_AUX)
    ctrl = np.zeros(N_CTRL)
    cmd = np.zeros(8)
    outputs_us = np.zeros(8, dtype=np.int64)
    saturated = np.zeros(8, dtype=np.bool_)
    mix_speed = np.zeros(4)
    mix_tilt = np.zeros(4)
    for k in range(n_ticks):
        t = k * dt
        sample_trajectory(traj, t, ref)
        if k % log_every == 0:          # the state the law sees, before it acts
            i = k // log_every
            log_t[i] = t
            for n in range(3):
                log_p[i, n] = plant_x[n]
                log_p_d[i, n] = ref[n]
            for n in range(9):
                log_r[i, n] = ref[12 + n]
            for n in range(4):
                log_tilt[i, n] = srv[SRV_TILT + n]
                log_w[i, n] = law_x[n]
                log_speed[i, n] = esc[ESC_SPEED + n]
        held = control_kernel(law_p, ff, acc_fb, compensate, plant_x, ctrl, law_x, ref, meas, dist, out, law_work,
                              cmd)
        if held < 0:
            counters[2] = k
            return
        counters[1] += held
        if k % log_every == 0:
            i = k // log_every
            for n in range(3):
                log_e_p[i, n] = out[law_fast.O_E_P.start + n]
                log_e_r[i, n] = out[law_fast.O_E_R.start + n]
            log_h[i] = out[law_fast.O_H]
            log_sigma[i] = law_fast.sigma_min_kernel(law_work)
        if with_mixer:
            counters[0] += mixer_kernel(mix_cal, cmd[0:4], cmd[4:8], outputs_us, saturated, mix_speed, mix_tilt)
            actuators_kernel(act, esc, srv, mix_speed, mix_tilt, u)
        else:
            actuators_kernel(act, esc, srv, cmd[0:4], cmd[4:8], u)
        step_kernel(plant_p, plant_x, u, dt, False, False, x_new, aux, plant_work)
        for n in range(plant_fast.N_STATE):
            plant_x[n] = x_new[n]
    counters[2] = -1


# ------------------------------------------------------------------------------ the firmware tick
#
# The Vehicle's fast path keeps everything its tick reads and writes in one float64 buffer
# (layout VEHICLE_LAYOUT: name -> (offset, size)), one int64 array (V_* below), the mixer's
# pulse and saturation arrays, and the packed reference program (controller.trajectory_fast):
# the Python objects around it (plant state, law state, actuator banks, mixer output,
# reference sample) are views into the buffer, so nothing is copied per tick.

# "ramp": the spin-up or spin-down ramp DRIVE_RAMP follows: rotor speeds from (4) to (4) [rad/s,
# signed], tilts from (4) [rad] to zero, its start [us] and its duration [s].
RAMP_FROM, RAMP_TO, RAMP_TILT_FROM, RAMP_START_US, RAMP_DURATION_S = slice(0, 4), slice(4, 8), slice(8, 12), 12, 13
N_RAMP = 14

VEHICLE_LAYOUT: dict[str, tuple[int, int]] = {}
for _name, _size in (("law_p", law_fast.N_PARAMS), ("plant_p", plant_fast.N_PARAMS), ("mix_cal", N_MIX_CAL),
                     ("act", N_ACT), ("ff", N_FF), ("plant_x", plant_fast.N_STATE), ("plant_aux", plant_fast.N_AUX),
                     ("law_x", law_fast.N_X), ("ctrl", N_CTRL), ("esc", N_ESC), ("servo", N_SERVO),
                     ("ref", law_fast.N_REF), ("meas", law_fast.N_MEAS), ("dist", law_fast.N_DIST),
                     ("out", law_fast.N_OUT), ("law_work", law_fast.N_WORK), ("plant_work", plant_fast.N_WORK),
                     ("u", plant_fast.N_INPUTS), ("x_new", plant_fast.N_STATE), ("cmd", 8), ("mix_speed", 4),
                     ("mix_tilt", 4), ("ramp", N_RAMP)):
    VEHICLE_LAYOUT[_name] = (sum(n for _, n in VEHICLE_LAYOUT.values()), _size)
N_VEHICLE = sum(n for _, n in VEHICLE_LAYOUT.values())
_L = {name: offset for name, (offset, _) in VEHICLE_LAYOUT.items()}
_LAW_P, _PLANT_P, _MIX_CAL, _ACT, _FF = _L["law_p"], _L["plant_p"], _L["mix_cal"], _L["act"], _L["ff"]
_PLANT_X, _PLANT_AUX, _LAW_X, _CTRL, _ESC, _SERVO = (_L["plant_x"], _L["plant_aux"], _L["law_x"], _L["ctrl"],
                                                      _L["esc"], _L["servo"])
_REF, _MEAS, _DIST, _OUT, _LAW_WORK, _PLANT_WORK = (_L["ref"], _L["meas"], _L["dist"], _L["out"], _L["law_work"],
                                                    _L["plant_work"])
_U, _X_NEW, _CMD, _MIX_SPEED, _MIX_TILT = _L["u"], _L["x_new"], _L["cmd"], _L["mix_speed"], _L["mix_tilt"]
_RAMP = _L["ramp"]

# The int64 array: simulated time and tick [us], what drives the rotors (V_MODE_*), options,
# the plant's ground contact, and counters the Python side drains.
V_TIME_US, V_DT_US, V_DRIVE, V_ACC_FB, V_COMPENSATE, V_GROUND, V_ON_GROUND = 0, 1, 2, 3, 4, 5, 6
V_SATURATIONS, V_CLAMPS, V_LOST_RANK = 7, 8, 9
N_VEHICLE_INTS = 10
DRIVE_LAW, DRIVE_COMMANDS, DRIVE_DISARMED, DRIVE_RAMP = 0, 1, 2, 3


@njit(**JIT)
def vehicle_kernel(f, prog, iv, outputs_us, saturated, n_ticks):
    """Up to n_ticks ticks of the firmware (firmware_sim.vehicle: reference, controller, mixer with
    anti-windup, actuator models, plant), stopping before a tick at or after the reference
    program's next fold. Returns the number of ticks run.

    iv[V_DRIVE]: DRIVE_LAW (the law (13) in flight), DRIVE_RAMP (the spin-up or spin-down ramp in
    "ramp", as firmware_sim.vehicle's: a smoothstep from its start), DRIVE_COMMANDS (the rotor and
    tilt commands in "cmd", written by the caller: idle) or DRIVE_DISARMED (outputs at their
    disarmed values). Where A loses rank, iv[V_LOST_RANK] = 1 and the tick stops before
    the mixer (the caller raises). sigma_min_A, a diagnostic, is that of the last tick run: the
    one after which the caller and its tasks read the buffer.
    """
    law_p, plant_p = f[_LAW_P:_LAW_P + law_fast.N_PARAMS], f[_PLANT_P:_PLANT_P + plant_fast.N_PARAMS]
    cal, act, ff = f[_MIX_CAL:_MIX_CAL + N_MIX_CAL], f[_ACT:_ACT + N_ACT], f[_FF:_FF + N_FF]
    plant_x, aux = f[_PLANT_X:_PLANT_X + plant_fast.N_STATE], f[_PLANT_AUX:_PLANT_AUX + plant_fast.N_AUX]
    law_x, ctrl = f[_LAW_X:_LAW_X + law_fast.N_X], f[_CTRL:_CTRL + N_CTRL]
    esc, srv = f[_ESC:_ESC + N_ESC], f[_SERVO:_SERVO + N_SERVO]
    ref, meas, dist = f[_REF:_REF + law_fast.N_REF], f[_MEAS:_MEAS + law_fast.N_MEAS], f[_DIST:_DIST + law_fast.N_DIST]
    out, law_work = f[_OUT:_OUT + law_fast.N_OUT], f[_LAW_WORK:_LAW_WORK + law_fast.N_WORK]
    plant_work, u = f[_PLANT_WORK:_PLANT_WORK + plant_fast.N_WORK], f[_U:_U + plant_fast.N_INPUTS]
    x_new, cmd = f[_X_NEW:_X_NEW + plant_fast.N_STATE], f[_CMD:_CMD + 8]
    mix_speed, mix_tilt = f[_MIX_SPEED:_MIX_SPEED + 4], f[_MIX_TILT:_MIX_TILT + 4]
    ramp = f[_RAMP:_RAMP + N_RAMP]
    drive, acc_fb, compensate, ground = iv[V_DRIVE], iv[V_ACC_FB] != 0, iv[V_COMPENSATE] != 0, iv[V_GROUND] != 0
    dt = act[A_DT]
    done = 0
    while done < n_ticks:
        t = iv[V_TIME_US] * 1e-6
        if done > 0 and t >= prog[0]:
            break
        sample_retargetable(prog, t, ref)
        if drive == DRIVE_LAW:
            held = control_kernel(law_p, ff, acc_fb, compensate, plant_x, ctrl, law_x, ref, meas, dist, out,
                                  law_work, cmd)
            if held < 0:
                iv[V_LOST_RANK] = 1
                return done
            iv[V_CLAMPS] += held
        else:
            for n in range(3):          # the IMU's memory runs in every phase
                ctrl[C_PREV_V + n] = plant_x[3 + n]
                ctrl[C_PREV_OMEGA + n] = plant_x[10 + n]
            if drive == DRIVE_RAMP:
                x = min(max((iv[V_TIME_US] - ramp[RAMP_START_US]) * 1e-6 / ramp[RAMP_DURATION_S], 0.0), 1.0)
                x = x * x * (3.0 - 2.0 * x)
                for n in range(4):
                    cmd[n] = ramp[n] + x * (ramp[4 + n] - ramp[n])
                    cmd[4 + n] = (1.0 - x) * ramp[8 + n]
        if drive == DRIVE_DISARMED:
            for n in range(8):
                cmd[n] = 0.0
            mixer_kernel(cal, cmd[0:4], cmd[4:8], outputs_us, saturated, mix_speed, mix_tilt)
            for n in range(8):
                saturated[n] = False
        else:
            n_sat = mixer_kernel(cal, cmd[0:4], cmd[4:8], outputs_us, saturated, mix_speed, mix_tilt)
            iv[V_SATURATIONS] += n_sat
            if n_sat and drive == DRIVE_LAW:
                # Anti-windup: the law continues from what the outputs can deliver.
                for n in range(4):
                    if saturated[n]:
                        law_x[n] = mix_speed[n] * abs(mix_speed[n])
                    if saturated[4 + n]:
                        law_x[4 + n] = mix_tilt[n]
        actuators_kernel(act, esc, srv, mix_speed, mix_tilt, u)
        iv[V_ON_GROUND] = step_kernel(plant_p, plant_x, u, dt, ground, iv[V_ON_GROUND] != 0, x_new, aux,
                                      plant_work)
        for n in range(plant_fast.N_STATE):
            plant_x[n] = x_new[n]
        iv[V_TIME_US] += iv[V_DT_US]
        done += 1
    if drive == DRIVE_LAW:
        out[law_fast.O_SIGMA_MIN] = law_fast.sigma_min_kernel(law_work)      # for the last tick, the one read
    return done

