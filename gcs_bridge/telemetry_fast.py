"""The high-rate MAVLink streams encoded in compiled code, straight from the compiled tick's buffer.

TelemetryBuilder (gcs_bridge/telemetry.py) is the specification: for the messages of
FAST_MESSAGE_IDS this module writes the same unsigned MAVLink 2 frames, byte for byte, with
no snapshot, no NED view and no message objects: one call per link and tick for every such
message due (tests/test_telemetry_fast.py holds the two to agreement over a flight). The
frames, the conversions to NED/FRD (gcs_bridge/frames.py) and the geodetic projection
(gcs_bridge/geo.py) are the same formulas in the same order of operations.

Everything else (messages at 5 Hz or less, answers to requests, signed links, a vehicle on
the specification path) stays with TelemetryBuilder.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from controller.jit import JIT, njit
from firmware_sim.tick_fast import quat_to_rot_into, rot_to_quat_into
from firmware_sim.vehicle import BUFFER_FIELDS, BUFFER_R_WD
from gcs_bridge.codec import mavlink as M
from gcs_bridge.geo import EARTH_RADIUS_M, GeoOrigin
from gcs_bridge.telemetry import (AIR_TEMPERATURE_DEGC, EARTH_FIELD_NED_GAUSS, HIGHRES_IMU_ALL_FIELDS,
                                  SEA_LEVEL_PRESSURE_HPA)

ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ATTITUDE_TARGET = M.MAVLINK_MSG_ID_ATTITUDE_TARGET
POSITION_TARGET_LOCAL_NED = M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
SERVO_OUTPUT_RAW = M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
HIGHRES_IMU = M.MAVLINK_MSG_ID_HIGHRES_IMU
TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC

#: The streams encoded here (the 10-100 Hz ones of both PX4 SITL links).
FAST_MESSAGE_IDS = frozenset({ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
                              ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED, SERVO_OUTPUT_RAW, HIGHRES_IMU, TIMESYNC})
# CRC_EXTRA by message id (all of the above are below 256); 0: not a message encoded here.
_FAST_CRC_EXTRA = np.zeros(256, dtype=np.int64)
for _msg_id in FAST_MESSAGE_IDS:
    _FAST_CRC_EXTRA[_msg_id] = M.mavlink_map[_msg_id].crc_extra

# Offsets into the buffer, in the order of _IX_*.
_IX_P, _IX_V, _IX_Q, _IX_OMEGA, _IX_SF, _IX_PD, _IX_VD, _IX_AD, _IX_RWD, _IX_OMD = range(10)
BUFFER_OFFSETS = np.array([BUFFER_FIELDS[name].start for name in (
    "p_W_m", "v_W_mps", "q_WB", "omega_B_radps", "specific_force_B_mps2", "p_d_W_m", "v_d_W_mps", "a_d_W_mps2")]
    + [BUFFER_R_WD.start, BUFFER_FIELDS["omega_d_radps"].start], dtype=np.int64)

# consts: what the messages need besides the buffer.
_K_LAT0_RAD, _K_LON0_RAD, _K_LAT0_DEG, _K_LON0_DEG, _K_ALT0_M, _K_GRAVITY = range(6)
_K_FIELD = 6                    # EARTH_FIELD_NED_GAUSS, 3 values
_N_CONSTS = 9

_V2_HEADER_BYTES, _CRC_BYTES = 10, 2
_MAX_PAYLOAD_BYTES = 255
MAX_FRAME_BYTES = _V2_HEADER_BYTES + _MAX_PAYLOAD_BYTES + _CRC_BYTES


def _consts_for(origin: GeoOrigin, gravity_mps2: float) -> np.ndarray:
    """The constants the kernel reads: the geodetic origin, gravity, Earth's field."""
    out = np.zeros(_N_CONSTS)
    out[_K_LAT0_RAD], out[_K_LON0_RAD] = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    out[_K_LAT0_DEG], out[_K_LON0_DEG], out[_K_ALT0_M] = origin.lat_deg, origin.lon_deg, origin.alt_m
    out[_K_GRAVITY] = gravity_mps2
    out[_K_FIELD:_K_FIELD + 3] = EARTH_FIELD_NED_GAUSS
    return out


# ----------------------------------------------------------------------------- little-endian writers

@njit(inline="always")
def _uint(buf, o, value, n_bytes):
    for k in range(n_bytes):
        buf[o + k] = (value >> (8 * k)) & 0xFF
    return o + n_bytes


@njit(inline="always")
def _f32(buf, o, value, scratch, scratch_bytes):
    scratch[0] = value
    for k in range(4):
        buf[o + k] = scratch_bytes[k]
    return o + 4


@njit(inline="always")
def _round_int(value):
    """Python's int(round(value)): half to even."""
    return np.int64(np.rint(value))


@njit(inline="always")
def _int16(value):
    return max(-32768, min(32767, _round_int(value)))


# ----------------------------------------------------------------------------- the quantities (frames.py, rotations.py)

@njit(inline="always")
def _euler(w, x, y, z):
    """frames.euler_from_quaternion."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@njit(**JIT)
def _to_geodetic(consts, north_m, east_m):
    """GeoOrigin.to_geodetic -> (lat, lon) [deg]."""
    lat0, lon0 = consts[_K_LAT0_RAD], consts[_K_LON0_RAD]
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c == 0.0:
        return consts[_K_LAT0_DEG], consts[_K_LON0_DEG]
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), (math.degrees(lon) + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------- payloads (TelemetryBuilder)

@njit(**JIT)
def _payload(msg_id, f, outputs_us, ix, time_us, consts, buf, o, work, scratch, scratch_bytes):
    """Write msg_id's payload (wire order, untrimmed) at buf[o:]; returns its end (o: not ours)."""
    time_ms = (time_us // 1000) & 0xFFFFFFFF
    p, v, q, om = ix[_IX_P], ix[_IX_V], ix[_IX_Q], ix[_IX_OMEGA]
    # NedView: p, v, omega flipped; q [w, x, -y, -z]
    if msg_id == ATTITUDE:
        roll, pitch, yaw = _euler(f[q], f[q + 1], -f[q + 2], -f[q + 3])
        o = _uint(buf, o, time_ms, 4)
        for value in (roll, pitch, yaw, f[om], -f[om + 1], -f[om + 2]):
            o = _f32(buf, o, value, scratch, scratch_bytes)
    elif msg_id == ATTITUDE_QUATERNION:
        o = _uint(buf, o, time_ms, 4)
        for value in (f[q], f[q + 1], -f[q + 2], -f[q + 3], f[om], -f[om + 1], -f[om + 2], 0.0, 0.0, 0.0, 0.0):
            o = _f32(buf, o, value, scratch, scratch_bytes)
    elif msg_id == LOCAL_POSITION_NED:
        o = _uint(buf, o, time_ms, 4)
        for value in (f[p], -f[p + 1], -f[p + 2], f[v], -f[v + 1], -f[v + 2]):
            o = _f32(buf, o, value, scratch, scratch_bytes)
    elif msg_id == GLOBAL_POSITION_INT:
        lat, lon = _to_geodetic(consts, f[p], -f[p + 1])
        down = -f[p + 2]
        yaw = _euler(f[q], f[q + 1], -f[q + 2], -f[q + 3])[2]
        hdg_cdeg = _round_int(math.degrees(yaw) * 100.0) % 36000
        o = _uint(buf, o, time_ms, 4)
        for value in (_round_int(lat * 1e7), _round_int(lon * 1e7), _round_int((consts[_K_ALT0_M] - down) * 1000.0),
                      _round_int(-down * 1000.0)):
            o = _uint(buf, o, value & 0xFFFFFFFF, 4)
        for value in (_int16(f[v] * 100.0), _int16(-f[v + 1] * 100.0), _int16(-f[v + 2] * 100.0)):
            o = _uint(buf, o, value & 0xFFFF, 2)
        o = _uint(buf, o, hdg_cdeg, 2)
    elif msg_id == SERVO_OUTPUT_RAW:
        o = _uint(buf, o, time_us & 0xFFFFFFFF, 4)
        for k in range(8):
            o = _uint(buf, o, min(0xFFFF, max(0, outputs_us[k])), 2)
        o = _uint(buf, o, 0, 1)                     # port
        for k in range(8):                          # servo9..16
            o = _uint(buf, o, 0, 2)
    elif msg_id == TIMESYNC:
        # A request (TelemetryBuilder.timesync_request): tc1 = 0, ts1 = now [ns]; the
        # target_system/target_component extension 0 (trimmed with the trailing zeros).
        o = _uint(buf, o, 0, 8)
        o = _uint(buf, o, time_us * 1000, 8)
        o = _uint(buf, o, 0, 2)
    elif msg_id == HIGHRES_IMU:
        sf = ix[_IX_SF]
        r = work[4:13]
        quat_to_rot_into(f[q:q + 4], r)
        # R_NED_FRD = D R_WB D with D = diag(1, -1, -1); mag [gauss; FRD] = R_NED_FRD^T field
        bn, be, bd = consts[_K_FIELD], consts[_K_FIELD + 1], consts[_K_FIELD + 2]
        mag_x = r[0] * bn + (-r[3]) * be + (-r[6]) * bd
        mag_y = (-r[1]) * bn + r[4] * be + r[7] * bd
        mag_z = (-r[2]) * bn + r[5] * be + r[8] * bd
        alt_m = consts[_K_ALT0_M] - (-f[p + 2])
        pressure_hpa = SEA_LEVEL_PRESSURE_HPA * (1.0 - 2.25577e-5 * alt_m) ** 5.25588
        o = _uint(buf, o, time_us, 8)
        for value in (f[sf], -f[sf + 1], -f[sf + 2], f[om], -f[om + 1], -f[om + 2], mag_x, mag_y, mag_z,
                      pressure_hpa, 0.0, alt_m, AIR_TEMPERATURE_DEGC):
            o = _f32(buf, o, value, scratch, scratch_bytes)
        o = _uint(buf, o, HIGHRES_IMU_ALL_FIELDS, 2)
        o = _uint(buf, o, 0, 1)                     # id
    elif msg_id == ATTITUDE_TARGET or msg_id == POSITION_TARGET_LOCAL_NED:
        # snapshot.q_d_WB = rot_to_quat(R_WD); NedView.R_d_WD = quat_to_rot(q_d_WB)
        q_d, r_d = work[0:4], work[4:13]
        rot_to_quat_into(f[ix[_IX_RWD]:ix[_IX_RWD] + 9], q_d)
        quat_to_rot_into(q_d, r_d)
        ad, od = ix[_IX_AD], ix[_IX_OMD]
        o = _uint(buf, o, time_ms, 4)
        if msg_id == ATTITUDE_TARGET:
            g = consts[_K_GRAVITY]
            f_x, f_y, f_z = f[ad] / (2.0 * g), f[ad + 1] / (2.0 * g), (f[ad + 2] + g) / (2.0 * g)
            thrust = r_d[2] * f_x + r_d[5] * f_y + r_d[8] * f_z        # (R_d^T f_W)[2]
            for value in (q_d[0], q_d[1], -q_d[2], -q_d[3], f[od], -f[od + 1], -f[od + 2], thrust):
                o = _f32(buf, o, value, scratch, scratch_bytes)
            o = _uint(buf, o, 0, 1)                 # type_mask
        else:
            pd, vd = ix[_IX_PD], ix[_IX_VD]
            yaw = _euler(q_d[0], q_d[1], -q_d[2], -q_d[3])[2]
            yaw_rate = -(r_d[6] * f[od] + r_d[7] * f[od + 1] + r_d[8] * f[od + 2])
            for value in (f[pd], -f[pd + 1], -f[pd + 2], f[vd], -f[vd + 1], -f[vd + 2], f[ad], -f[ad + 1],
                          -f[ad + 2], yaw, yaw_rate):
                o = _f32(buf, o, value, scratch, scratch_bytes)
            o = _uint(buf, o, 0, 2)                 # type_mask
            o = _uint(buf, o, 1, 1)                 # coordinate_frame: MAV_FRAME_LOCAL_NED
    return o


# ----------------------------------------------------------------------------- frames

@njit(**JIT)
def _x25(buf, start, stop, crc):
    """CRC-16/MCRF4XX (MAVLink's X.25) of buf[start:stop], continuing from crc."""
    for k in range(start, stop):
        tmp = buf[k] ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(**JIT)
def encode_frames(msg_ids, n_msgs, seq0, system_id, component_id, f, outputs_us, ix, time_us, consts, out, ends):
    """The frames of msg_ids[:n_msgs], the i-th with sequence number seq0 + i, one after the
    other into out; ends[i] is where the i-th ends (= the previous end: not encoded here, the
    caller builds it). Returns the bytes written."""
    work = np.empty(13)
    scratch = np.empty(1, dtype=np.float32)
    scratch_bytes = scratch.view(np.uint8)
    o = 0
    for i in range(n_msgs):
        msg_id = msg_ids[i]
        start = o
        if 0 <= msg_id < 256 and _FAST_CRC_EXTRA[msg_id] != 0:
            body = start + _V2_HEADER_BYTES
            stop = _payload(msg_id, f, outputs_us, ix, time_us, consts, out, body, work, scratch, scratch_bytes)
            while stop > body + 1 and out[stop - 1] == 0:      # MAVLink 2 trims trailing zeros
                stop -= 1
            out[start] = 0xFD
            out[start + 1] = stop - body
            out[start + 2] = 0
            out[start + 3] = 0
            out[start + 4] = (seq0 + i) & 0xFF
            out[start + 5] = system_id
            out[start + 6] = component_id
            out[start + 7] = msg_id & 0xFF
            out[start + 8] = (msg_id >> 8) & 0xFF
            out[start + 9] = msg_id >> 16
            crc = _x25(out, start + 1, stop, 0xFFFF)
            out[stop] = _FAST_CRC_EXTRA[msg_id]
            crc = _x25(out, stop, stop + 1, crc)
            out[stop] = crc & 0xFF
            out[stop + 1] = crc >> 8
            o = stop + _CRC_BYTES
        ends[i] = o
    return o


_IDS_KEPT = 64          # distinct sets of due messages whose id arrays FastTelemetry keeps


class FastTelemetry:
    """One vehicle's compiled stream encoder: frames for the due messages of one link."""

    def __init__(self, f: np.ndarray, outputs_us: np.ndarray, max_messages: int = 64) -> None:
        """f, outputs_us: Vehicle.compiled_state (live views)."""
        self._f = f
        self._outputs_us = outputs_us
        self._max_messages = max_messages
        self._ids_of: dict[tuple[int, ...], tuple[np.ndarray, bool]] = {}     # -> (ids, all encodable)
        self._ends = np.zeros(max_messages, dtype=np.int64)
        self._out = np.zeros(max_messages * MAX_FRAME_BYTES, dtype=np.uint8)
        self._origin: GeoOrigin | None = None
        self._gravity_mps2 = math.nan
        self._consts = np.zeros(_N_CONSTS)
        # Compile, or load from numba's cache, now: not on the loop's first telemetry tick.
        encode_frames(np.zeros(1, dtype=np.int64), 0, 0, 0, 0, f, outputs_us, BUFFER_OFFSETS, 0, self._consts,
                      self._out, self._ends)

    def frames(self, msg_ids: Sequence[int], seq0: int, system_id: int, component_id: int, time_us: int,
               origin: GeoOrigin, gravity_mps2: float) -> list[bytes | None]:
        """The frame of each message (sequence number seq0 + its position), None for those
        not in FAST_MESSAGE_IDS."""
        data, n, _ = self._encode(msg_ids, seq0, system_id, component_id, time_us, origin, gravity_mps2)
        ends = self._ends[:n].tolist()
        out = [data[start:end] if end > start else None for start, end in zip([0, *ends], ends)]
        out.extend([None] * (len(msg_ids) - n))
        return out

    def joined(self, msg_ids: Sequence[int], seq0: int, system_id: int, component_id: int, time_us: int,
               origin: GeoOrigin, gravity_mps2: float) -> bytes | None:
        """The frames of all the messages, one after the other, as frames() makes them; None
        (and nothing encoded) unless every one is in FAST_MESSAGE_IDS."""
        data, _, complete = self._encode(msg_ids, seq0, system_id, component_id, time_us, origin, gravity_mps2,
                                         only_complete=True)
        return data if complete else None

    def _encode(self, msg_ids: Sequence[int], seq0: int, system_id: int, component_id: int, time_us: int,
                origin: GeoOrigin, gravity_mps2: float,
                only_complete: bool = False) -> tuple[bytes, int, bool]:
        """(the bytes of the frames, how many messages were looked at (the ends are in
        self._ends), whether every message was encoded)."""
        if origin is not self._origin or gravity_mps2 != self._gravity_mps2:
            self._consts = _consts_for(origin, gravity_mps2)
            self._origin, self._gravity_mps2 = origin, gravity_mps2
        # A link's schedule repeats a few sets of due messages: their id arrays are kept.
        ids_key = tuple(msg_ids)
        kept = self._ids_of.get(ids_key)
        if kept is None:
            if len(self._ids_of) >= _IDS_KEPT:
                self._ids_of.clear()
            ids = np.array(ids_key[:self._max_messages], dtype=np.int64)
            complete = ids.size == len(ids_key) and all(msg_id in FAST_MESSAGE_IDS for msg_id in ids_key)
            kept = self._ids_of[ids_key] = ids, complete
        ids, complete = kept
        if only_complete and not complete:
            return b"", 0, False
        n = ids.size
        total = encode_frames(ids, n, seq0, system_id, component_id, self._f, self._outputs_us, BUFFER_OFFSETS,
                              time_us, self._consts, self._out, self._ends)
        return self._out[:total].tobytes(), n, complete
