"""The estimator's parts: the low-pass filters of what the law reads, the TRIAD alignment, and the
aids (GPS, barometer, magnetometer): their innovations, gates and held corrections.

An aid's sample, when it arrives and passes its gate (EKF2's test ratio, innovation^2 / (gate^2
noise^2) <= 1), sets correction rates that the filter (firmware_sim.estimator) adds to p_dot and
v_dot until the aid's next sample is due; an aid rejected for NO_AID_TIMEOUT_S resets the estimate
to it (the GPS its position and velocity, the barometer its height reference, the magnetometer
the heading); the magnetometer's last sample is kept for the heading correction.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.rotations import rot_to_quat_into, wrap_pi
from firmware_sim.sensors import GPS_FIX_3D

#: Past estimates kept for the delayed GPS [ticks] (EKF2_GPS_DELAY at SYS_LOOP_HZ must fit).
HISTORY_TICKS = 1024
#: Below this fraction of |m| horizontal, the field gives no heading.
_MIN_HORIZONTAL_FIELD = 0.1
#: EKF2_NOAID_TOUT: an aid rejected this long resets the estimate to it; dead reckoning this long
#: keeps the position valid.
NO_AID_TIMEOUT_S = 5.0
#: An aid counts as fused within this of its last accepted sample.
FUSION_TIMEOUT_S = 1.0
#: A correction is held for the interval between its last two samples, at most this long.
_MAX_HOLD_S = 0.5
BIQUAD = np.dtype([("b0", "f8"), ("b1", "f8"), ("b2", "f8"), ("a1", "f8"), ("a2", "f8")])

#: One aid's held correction and its bookkeeping.
AID = np.dtype([
    ("corr_p_W_mps", "f8", (3,)),           # added to p_dot
    ("corr_v_W_mps2", "f8", (3,)),          # added to v_dot
    ("until_us", "i8"),                     # held until
    ("arrived_us", "i8"),                   # its last sample's arrival
    ("fused_us", "i8"),                     # its last accepted sample
    ("rejected_since_us", "i8"),            # -1: accepted
])

def butterworth(cutoff_hz: float, sample_hz: float) -> np.void:
    """2nd-order Butterworth low-pass (PX4's LowPassFilter2p); 0 or at/above Nyquist: none."""
    c = np.zeros(1, BIQUAD)[0]
    if cutoff_hz <= 0.0 or cutoff_hz >= sample_hz / 2.0:
        c["b0"] = 1.0
        return c
    ohm = math.tan(math.pi * cutoff_hz / sample_hz)
    k = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    c["b0"] = c["b2"] = ohm * ohm / k
    c["b1"] = 2.0 * c["b0"]
    c["a1"] = 2.0 * (ohm * ohm - 1.0) / k
    c["a2"] = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / k
    return c


@njit(cache=True)
def biquad(c, delay: np.ndarray, x: float) -> float:
    """One sample through a BIQUAD (direct form II; delay (2,) its state)."""
    w0 = x - c["a1"] * delay[0] - c["a2"] * delay[1]
    y = c["b0"] * w0 + c["b1"] * delay[0] + c["b2"] * delay[1]
    delay[1] = delay[0]
    delay[0] = w0
    return y


@njit(cache=True)
def biquad_settle(c, delay: np.ndarray, x: float) -> None:
    """The delay line of a filter that has long seen x (its gain at rest is 1)."""
    delay[0] = delay[1] = x / (1.0 + c["a1"] + c["a2"])


@njit(cache=True)
def triad_into(up_B: np.ndarray, field_B: np.ndarray, field_W: np.ndarray, q: np.ndarray) -> None:
    """The attitude q_WB (into q) that turns the body's up direction up_B (the specific force at
    rest) to W's z and field_B's horizontal part towards field_W's (TRIAD)."""
    body, world, r = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    _triad_frame(up_B, field_B, body)
    _triad_frame(np.array([0.0, 0.0, 1.0]), field_W, world)
    for i in range(3):
        for j in range(3):
            r[i, j] = world[i, 0] * body[j, 0] + world[i, 1] * body[j, 1] + world[i, 2] * body[j, 2]
    rot_to_quat_into(r, q)


@njit(cache=True)
def _triad_frame(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """Columns: a normalised, a x b normalised, and their cross product."""
    na = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    t1 = (a[0] / na, a[1] / na, a[2] / na)
    c = (t1[1] * b[2] - t1[2] * b[1], t1[2] * b[0] - t1[0] * b[2], t1[0] * b[1] - t1[1] * b[0])
    nc = math.sqrt(c[0] ** 2 + c[1] ** 2 + c[2] ** 2)
    t2 = (c[0] / nc, c[1] / nc, c[2] / nc)
    t3 = (t1[1] * t2[2] - t1[2] * t2[1], t1[2] * t2[0] - t1[0] * t2[2], t1[0] * t2[1] - t1[1] * t2[0])
    for i in range(3):
        out[i, 0], out[i, 1], out[i, 2] = t1[i], t2[i], t3[i]


@njit(cache=True)
def heading_error(cfg, R: np.ndarray, m_B: np.ndarray) -> float:
    """The field's heading in W by the estimate, less the declination [rad]; NaN where the field
    is near vertical."""
    mx = R[0, 0] * m_B[0] + R[0, 1] * m_B[1] + R[0, 2] * m_B[2]
    my = R[1, 0] * m_B[0] + R[1, 1] * m_B[1] + R[1, 2] * m_B[2]
    norm = math.sqrt(m_B[0] ** 2 + m_B[1] ** 2 + m_B[2] ** 2)
    if math.hypot(mx, my) < _MIN_HORIZONTAL_FIELD * norm:
        return math.nan
    return wrap_pi(math.atan2(my, mx) - cfg["declination_rad"])


@njit(cache=True)
def _accept(aid, ratio: float, time_us: int) -> bool:
    """Gate an aid's sample: fused if its test ratio is at most 1, or if it has been rejected for
    NO_AID_TIMEOUT_S (then the caller resets the estimate to it)."""
    if ratio <= 1.0:
        aid["rejected_since_us"] = -1
        return True
    if aid["rejected_since_us"] < 0:
        aid["rejected_since_us"] = time_us
    return False


@njit(cache=True)
def _timed_out(aid, time_us: int) -> bool:
    return aid["rejected_since_us"] >= 0 and time_us - aid["rejected_since_us"] >= NO_AID_TIMEOUT_S * 1e6


@njit(cache=True)
def _hold(aid, time_us: int) -> None:
    """Hold the aid's new corrections until its next sample is due (by the last interval)."""
    interval = min(max(time_us - aid["arrived_us"], 1), int(_MAX_HOLD_S * 1e6))
    aid["until_us"] = time_us + interval
    aid["fused_us"] = time_us


# ----------------------------------------------------------------------------- the aids

@njit(cache=True)
def fuse_gps(cfg, est, gps, time_us: int) -> None:
    """A delivered GPS sample: innovations against the estimate of EKF2_GPS_DELAY ago."""
    aid, st = est["gps"], est["status"]
    if gps["fix_type"] < GPS_FIX_3D:
        aid["arrived_us"] = time_us
        return
    k = (est["history_head"] - 1 - cfg["gps_delay_ticks"]) % HISTORY_TICKS
    e_p, e_v = st["gps_pos_innov_W_m"], st["gps_vel_innov_W_mps"]
    for i in range(3):
        e_p[i] = gps["p_W_m"][i] - est["history_p_W_m"][k, i] - est["corrected_p_W_m"][i]
        e_v[i] = gps["v_W_mps"][i] - est["history_v_W_mps"][k, i] - est["corrected_v_W_mps"][i]
    noise_p = max(cfg["gps_p_noise_m"], gps["eph_m"]) * cfg["gps_p_gate"]
    noise_v = max(cfg["gps_v_noise_mps"], gps["speed_accuracy_mps"]) * cfg["gps_v_gate"]
    st["pos_test_ratio"] = max(e_p[0] ** 2, e_p[1] ** 2) / noise_p ** 2
    st["vel_test_ratio"] = max(e_v[0] ** 2, e_v[1] ** 2, e_v[2] ** 2) / noise_v ** 2
    ratio = max(st["pos_test_ratio"], st["vel_test_ratio"])
    st["gps_glitch"] = ratio > 1.0
    if not _accept(aid, ratio, time_us):
        if _timed_out(aid, time_us):
            _shift(est, e_p, e_v)
            aid["rejected_since_us"] = -1
            st["reset_count"] += 1
        aid["arrived_us"] = time_us
        return
    for i in range(3):
        w, w_v = (cfg["w_z_gps_p"], cfg["w_z_gps_v"]) if i == 2 else (cfg["w_xy_gps_p"], cfg["w_xy_gps_v"])
        aid["corr_p_W_mps"][i] = 2.0 * w * e_p[i]
        aid["corr_v_W_mps2"][i] = w * w * e_p[i] + w_v * e_v[i]
    _hold(aid, time_us)
    aid["arrived_us"] = time_us


@njit(cache=True)
def _shift(est, e_p: np.ndarray, e_v: np.ndarray) -> None:
    """Reset the estimate by (e_p, e_v), a correction like the others (its past moves with it)."""
    for i in range(3):
        est["p_W_m"][i] += e_p[i]
        est["v_W_mps"][i] += e_v[i]
        est["corrected_p_W_m"][i] += e_p[i]
        est["corrected_v_W_mps"][i] += e_v[i]


@njit(cache=True)
def fuse_baro(cfg, est, baro, time_us: int) -> None:
    """A barometer sample: the height above the origin against the estimate now (no delay)."""
    aid, st = est["baro"], est["status"]
    e = baro["pressure_alt_m"] - est["baro_ref_m"] - est["p_W_m"][2]
    st["baro_innov_m"] = e
    st["hgt_test_ratio"] = e * e / (cfg["baro_noise_m"] * cfg["baro_gate"]) ** 2
    if not _accept(aid, st["hgt_test_ratio"], time_us):
        if _timed_out(aid, time_us):
            est["baro_ref_m"] += e               # the barometer's reference moves, not the estimate
            aid["rejected_since_us"] = -1
            st["reset_count"] += 1
        aid["arrived_us"] = time_us
        return
    w = cfg["w_z_baro"]
    aid["corr_p_W_mps"][2] = 2.0 * w * e
    aid["corr_v_W_mps2"][2] = w * w * e
    _hold(aid, time_us)
    aid["arrived_us"] = time_us


@njit(cache=True)
def fuse_mag(cfg, est, m_B: np.ndarray, R: np.ndarray, time_us: int) -> None:
    """A magnetometer sample: kept for the heading correction while it passes its gate."""
    aid, st = est["mag"], est["status"]
    for i in range(3):
        est["mag_B_gauss"][i] = m_B[i]
    e = heading_error(cfg, R, m_B)
    if math.isnan(e):
        aid["arrived_us"] = time_us
        return
    st["heading_innov_rad"] = e
    st["mag_test_ratio"] = e * e / (cfg["head_noise_rad"] * cfg["head_gate"]) ** 2
    if not _accept(aid, st["mag_test_ratio"], time_us):
        if not _timed_out(aid, time_us):
            aid["arrived_us"] = time_us
            return
        _turn_heading(est["q_WB"], -e)
        aid["rejected_since_us"] = -1
        st["reset_count"] += 1
    _hold(aid, time_us)
    aid["arrived_us"] = time_us


@njit(cache=True)
def _turn_heading(q: np.ndarray, angle_rad: float) -> None:
    """q_WB turned by angle_rad about W's z: q <- (cos a/2, 0, 0, sin a/2) (x) q."""
    c, s = math.cos(0.5 * angle_rad), math.sin(0.5 * angle_rad)
    w, x, y, z = q[0], q[1], q[2], q[3]
    q[0], q[1], q[2], q[3] = c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w
