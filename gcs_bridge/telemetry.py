"""Telemetry: which messages each link streams, when, and what they say.

StreamScheduler keeps one integer-microsecond interval and due time per message on the
simulated clock (due on multiples of the interval, shifted by the link's phase), and the
earliest due time of all, so the 1 kHz loop pays one comparison per tick when nothing is due.
TelemetryBuilder turns a VehicleSnapshot into MAVLink messages in NED/FRD (conversions through
gcs_bridge.frames only). It is also the specification of gcs_bridge.telemetry_fast, which
encodes the high-rate streams in compiled code from the vehicle's compiled tick.
"""

from __future__ import annotations

import inspect
import math
from functools import cached_property
from typing import Callable, Mapping

import numpy as np

from controller.rotations import quat_to_rot
from firmware_sim.api import VehicleSnapshot
from firmware_sim.params import ParameterTable
from gcs_bridge import frames, modes
from gcs_bridge.codec import Timesync, mavlink
from gcs_bridge.geo import GeoOrigin

M = mavlink
HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = M.MAVLINK_MSG_ID_SYS_STATUS
EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
HOME_POSITION = M.MAVLINK_MSG_ID_HOME_POSITION
ATTITUDE_TARGET = M.MAVLINK_MSG_ID_ATTITUDE_TARGET
POSITION_TARGET_LOCAL_NED = M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
SERVO_OUTPUT_RAW = M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
ACTUATOR_OUTPUT_STATUS = M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
HIGHRES_IMU = M.MAVLINK_MSG_ID_HIGHRES_IMU
TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC

#: PX4 SITL's GCS link (PX4's "normal" mode, with position, attitude, targets and servo
#: outputs raised to 50 Hz by px4-rc.mavlink) [Hz].
GCS_LINK_RATES_HZ: Mapping[int, float] = {
    HEARTBEAT: 1.0, SYS_STATUS: 1.0, EXTENDED_SYS_STATE: 1.0, HOME_POSITION: 0.5,
    ATTITUDE: 50.0, ATTITUDE_QUATERNION: 50.0, LOCAL_POSITION_NED: 50.0, GLOBAL_POSITION_INT: 50.0,
    ATTITUDE_TARGET: 50.0, POSITION_TARGET_LOCAL_NED: 50.0, SERVO_OUTPUT_RAW: 50.0,
}
#: PX4's "onboard" mode, used on the API/offboard link [Hz].
ONBOARD_LINK_RATES_HZ: Mapping[int, float] = {
    HEARTBEAT: 1.0, SYS_STATUS: 5.0, EXTENDED_SYS_STATE: 5.0, HOME_POSITION: 0.5,
    ATTITUDE: 100.0, ATTITUDE_QUATERNION: 50.0, GLOBAL_POSITION_INT: 50.0, HIGHRES_IMU: 50.0,
    LOCAL_POSITION_NED: 30.0, TIMESYNC: 10.0, ATTITUDE_TARGET: 10.0, POSITION_TARGET_LOCAL_NED: 10.0,
    SERVO_OUTPUT_RAW: 10.0,
}

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAVLINK_VERSION = 3

# MAV_SYS_STATUS_SENSOR bits the vehicle has (all simulated, always healthy but pre-arm).
SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG, SENSOR_ABS_PRESSURE, SENSOR_GPS = 0x1, 0x2, 0x4, 0x8, 0x20
SENSOR_RATE_CONTROL, SENSOR_ATTITUDE, SENSOR_YAW, SENSOR_Z, SENSOR_XY = 0x400, 0x800, 0x1000, 0x2000, 0x4000
SENSOR_MOTOR_OUTPUTS, SENSOR_AHRS, SENSOR_PREARM_CHECK = 0x8000, 0x200000, 0x10000000
SENSORS_PRESENT = (SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_ABS_PRESSURE | SENSOR_GPS
                   | SENSOR_RATE_CONTROL | SENSOR_ATTITUDE | SENSOR_YAW | SENSOR_Z | SENSOR_XY
                   | SENSOR_MOTOR_OUTPUTS | SENSOR_AHRS | SENSOR_PREARM_CHECK)

#: Earth's magnetic field at the default origin (Zurich) [gauss; NED], for HIGHRES_IMU.
EARTH_FIELD_NED_GAUSS = np.array([0.216, 0.011, 0.426])
HIGHRES_IMU_ALL_FIELDS = 0x1FFF
SEA_LEVEL_PRESSURE_HPA = 1013.25
AIR_TEMPERATURE_DEGC = 25.0
OUTPUT_COUNT = 8


def interval_us(rate_hz: float) -> int:
    """A rate [Hz] -> an interval [us] (rounded to whole microseconds)."""
    return int(round(1e6 / rate_hz))


class StreamScheduler:
    """Due times of one link's streams on the simulated clock [us]."""

    def __init__(self, default_rates_hz: Mapping[int, float], min_interval_us: int, phase_us: int = 0) -> None:
        """phase_us: streams are due at phase_us + k * interval (modulo the interval), so that
        two links' busy ticks need not coincide."""
        self._defaults = {msg_id: interval_us(hz) for msg_id, hz in default_rates_hz.items()}
        self._min_interval_us = int(min_interval_us)
        self._phase_us = int(phase_us)
        self._interval: dict[int, int] = {}
        self._due: dict[int, int] = {}
        self.next_due_us = 0
        for msg_id, interval in self._defaults.items():
            self._set(msg_id, max(interval, self._min_interval_us), 0)

    def set_interval(self, msg_id: int, interval: int, now_us: int) -> int:
        """SET_MESSAGE_INTERVAL semantics: -1 stops, 0 restores the default, >0 is the interval
        [us], raised to one tick at most. Returns the interval now in force (-1: off)."""
        if interval < 0:
            self._interval.pop(msg_id, None)
            self._due.pop(msg_id, None)
            self._update_next()
            return -1
        if interval == 0:
            interval = self._defaults.get(msg_id, -1)
            if interval < 0:
                return self.set_interval(msg_id, -1, now_us)
        self._set(msg_id, max(int(interval), self._min_interval_us), now_us)
        return self._interval[msg_id]

    def interval(self, msg_id: int) -> int:
        """The interval [us] of a stream, -1 if it is not streaming."""
        return self._interval.get(msg_id, -1)

    def pop_due(self, now_us: int) -> list[int]:
        """The messages due at now_us, in message-id order; schedules their next sending."""
        due = []
        next_due_us = math.inf
        for msg_id, at in self._due.items():
            if at <= now_us:
                due.append(msg_id)
                interval = self._interval[msg_id]
                at += interval
                if at <= now_us:     # after a stall, resume the rhythm (on the grid), not a burst
                    at = self._on_grid(now_us + 1, interval)
                self._due[msg_id] = at
            if at < next_due_us:
                next_due_us = at
        self.next_due_us = next_due_us
        due.sort()
        return due

    def _set(self, msg_id: int, interval: int, now_us: int) -> None:
        self._interval[msg_id] = interval
        # Due on a grid of the interval: streams of one rate go out on the same ticks
        # (state and target pair by timestamp), whenever they were requested.
        self._due[msg_id] = self._on_grid(now_us, interval)
        self._update_next()

    def _on_grid(self, t_us: int, interval: int) -> int:
        """The first time >= t_us on this link's grid of `interval` [us]."""
        phase = self._phase_us % interval
        return -(-(t_us - phase) // interval) * interval + phase

    def _update_next(self) -> None:
        self.next_due_us = min(self._due.values(), default=math.inf)  # type: ignore[arg-type]


def time_boot_ms(time_us: int) -> int:
    return (time_us // 1000) & 0xFFFFFFFF


class NedView:
    """One snapshot in MAVLink's frames (NED, FRD) as plain floats, each quantity computed at
    most once, so that the messages sent on one tick share the work."""

    def __init__(self, snap: VehicleSnapshot, origin: GeoOrigin) -> None:
        self.snap = snap
        self._origin = origin
        # What nearly every message needs, at once; the rest when first asked for.
        self.p: tuple[float, float, float] = frames.flipped(snap.p_W_m)
        self.v: tuple[float, float, float] = frames.flipped(snap.v_W_mps)
        self.omega: tuple[float, float, float] = frames.flipped(snap.omega_B_radps)
        self.q: list[float] = frames.q_ned_frd_from_q_wb(snap.q_WB).tolist()
        self.euler: tuple[float, float, float] = frames.euler_from_quaternion(self.q)

    @cached_property
    def q_d(self) -> list[float]:
        return frames.q_ned_frd_from_q_wb(self.snap.q_d_WB).tolist()

    @cached_property
    def R_d_WD(self) -> np.ndarray:
        return quat_to_rot(self.snap.q_d_WB)

    @cached_property
    def lat_lon(self) -> tuple[float, float]:
        return self._origin.to_geodetic(self.p[0], self.p[1])


class TelemetryBuilder:
    """VehicleSnapshot -> MAVLink telemetry messages."""

    def __init__(self, params: ParameterTable, origin: GeoOrigin, comm_errors: Callable[[], int]) -> None:
        self._params = params
        self.origin = origin
        self._comm_errors = comm_errors
        # msg id -> the message's constructor arguments from a view
        self._build: dict[int, Callable[[NedView], tuple]] = {
            HEARTBEAT: self.heartbeat, SYS_STATUS: self.sys_status, EXTENDED_SYS_STATE: self.extended_sys_state,
            ATTITUDE: self.attitude, ATTITUDE_QUATERNION: self.attitude_quaternion,
            LOCAL_POSITION_NED: self.local_position_ned, GLOBAL_POSITION_INT: self.global_position_int,
            HOME_POSITION: self.home_position, ATTITUDE_TARGET: self.attitude_target,
            POSITION_TARGET_LOCAL_NED: self.position_target_local_ned, SERVO_OUTPUT_RAW: self.servo_output_raw,
            ACTUATOR_OUTPUT_STATUS: self.actuator_output_status, HIGHRES_IMU: self.highres_imu,
            TIMESYNC: self.timesync_request,
        }
        self._classes: dict[int, type] = {msg_id: M.mavlink_map[msg_id] for msg_id in self._build}
        self._classes[TIMESYNC] = Timesync
        self._packers = {msg_id: PayloadPacker(cls) for msg_id, cls in self._classes.items() if cls is not Timesync}

    @property
    def message_ids(self) -> frozenset[int]:
        """Every message id this builder can stream."""
        return frozenset(self._build)

    def view(self, snap: VehicleSnapshot) -> NedView:
        return NedView(snap, self.origin)

    def build(self, msg_id: int, view: NedView) -> M.MAVLink_message:
        return self._classes[msg_id](*self._build[msg_id](view))

    def payload(self, msg_id: int, view: NedView) -> tuple[int, int, bytes] | None:
        """(message id, CRC extra, payload) of a streamed message, packed without the message
        object; None for a message that packs itself (TIMESYNC's extension): use build()."""
        packer = self._packers.get(msg_id)
        if packer is None:
            return None
        return msg_id, packer.crc_extra, packer.payload(self._build[msg_id](view))

    def heartbeat(self, view: NedView) -> tuple:
        snap = view.snap
        if snap.failsafe:
            state = MAV_STATE_CRITICAL
        else:
            state = MAV_STATE_ACTIVE if snap.armed else MAV_STATE_STANDBY
        return (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, modes.base_mode(snap.mode, snap.armed),
                modes.custom_mode(snap.mode), state, MAVLINK_VERSION)

    def sys_status(self, view: NedView) -> tuple:
        health = SENSORS_PRESENT if view.snap.prearm_ok else SENSORS_PRESENT & ~SENSOR_PREARM_CHECK
        return (SENSORS_PRESENT, SENSORS_PRESENT, health, 0, 0xFFFF, -1, -1, 0, min(self._comm_errors(), 0xFFFF),
                0, 0, 0, 0)

    def extended_sys_state(self, view: NedView) -> tuple:
        return 0, view.snap.landed_state.value

    def attitude(self, view: NedView) -> tuple:
        return (time_boot_ms(view.snap.time_us), *view.euler, *view.omega)

    def attitude_quaternion(self, view: NedView) -> tuple:
        return (time_boot_ms(view.snap.time_us), *view.q, *view.omega, [0.0] * 4)

    def local_position_ned(self, view: NedView) -> tuple:
        return (time_boot_ms(view.snap.time_us), *view.p, *view.v)

    def global_position_int(self, view: NedView) -> tuple:
        lat, lon = view.lat_lon
        down = view.p[2]
        vx, vy, vz = view.v
        hdg_cdeg = int(round(math.degrees(view.euler[2]) * 100.0)) % 36000
        return (time_boot_ms(view.snap.time_us), int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round((self.origin.alt_m - down) * 1000.0)), int(round(-down * 1000.0)),
                _int16(vx * 100.0), _int16(vy * 100.0), _int16(vz * 100.0), hdg_cdeg)

    def home_position(self, view: NedView) -> tuple:
        o = self.origin
        return (int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_m * 1000.0)), 0.0, 0.0,
                0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, view.snap.time_us)

    def attitude_target(self, view: NedView) -> tuple:
        return (time_boot_ms(view.snap.time_us), 0, view.q_d, *frames.flipped(view.snap.omega_d_radps),
                float(self.reference_thrust_B(view)[2]))

    def reference_thrust_B(self, view: NedView) -> np.ndarray:
        """The body force the reference asks for, m (a_d + g), in B, normalised to 2 m g."""
        g = self._params["VEH_GRAVITY"]
        f_W = (view.snap.a_d_W_mps2 + np.array([0.0, 0.0, g])) / (2.0 * g)
        return view.R_d_WD.T @ f_W

    def position_target_local_ned(self, view: NedView) -> tuple:
        snap = view.snap
        yaw = frames.euler_from_quaternion(view.q_d)[2]
        yaw_rate = frames.yaw_ned_from_yaw_w((view.R_d_WD @ snap.omega_d_radps)[2])
        return (time_boot_ms(snap.time_us), 1, 0, *frames.flipped(snap.p_d_W_m), *frames.flipped(snap.v_d_W_mps),
                *frames.flipped(snap.a_d_W_mps2), yaw, yaw_rate)

    def servo_output_raw(self, view: NedView) -> tuple:
        snap = view.snap
        outputs = [min(0xFFFF, max(0, int(round(v)))) for v in snap.outputs_us[:OUTPUT_COUNT].tolist()]
        return (snap.time_us & 0xFFFFFFFF, 0, *outputs, *([0] * 8))

    def actuator_output_status(self, view: NedView) -> tuple:
        snap = view.snap
        actuator = snap.outputs_us[:OUTPUT_COUNT].tolist() + [0.0] * (32 - OUTPUT_COUNT)
        return snap.time_us, OUTPUT_COUNT, actuator

    def highres_imu(self, view: NedView) -> tuple:
        snap = view.snap
        R_NED_FRD = frames.r_ned_frd_from_r_wb(quat_to_rot(snap.q_WB))
        mag = (R_NED_FRD.T @ EARTH_FIELD_NED_GAUSS).tolist()
        alt_m = self.origin.alt_m - view.p[2]
        pressure_hpa = SEA_LEVEL_PRESSURE_HPA * (1.0 - 2.25577e-5 * alt_m) ** 5.25588
        return (snap.time_us, *frames.flipped(snap.specific_force_B_mps2), *view.omega, *mag, pressure_hpa, 0.0,
                alt_m, AIR_TEMPERATURE_DEGC, HIGHRES_IMU_ALL_FIELDS, 0)

    def timesync_request(self, view: NedView) -> tuple:
        return 0, view.snap.time_us * 1000


class PayloadPacker:
    """One message type's MAVLink payload straight from its constructor arguments: the bytes the
    generated pack() gives, without making the message object (a third of the cost)."""

    def __init__(self, cls: type) -> None:
        self.msg_id = cls.id
        self.crc_extra = cls.crc_extra
        self._pack = cls.unpacker.pack
        # Wire order (largest type first) from constructor order; arrays are spread out.
        self._plan = [(cls.fieldnames.index(name), cls.array_lengths[j])
                      for j, name in enumerate(cls.ordered_fieldnames)]
        self._scalar_order = None
        if not any(n for _, n in self._plan):
            self._scalar_order = [i for i, _ in self._plan]
        # The constructor's defaults of the trailing (extension) fields.
        parameters = list(inspect.signature(cls.__init__).parameters.values())[1:]
        self._defaults = tuple(p.default for p in parameters)
        self._n_fields = len(parameters)

    def payload(self, args: tuple) -> bytes:
        if len(args) < self._n_fields:
            args = (*args, *self._defaults[len(args):])
        if self._scalar_order is not None:
            return self._pack(*[args[i] for i in self._scalar_order])
        values = []
        for i, n in self._plan:
            if n:
                values.extend(args[i][:n])
            else:
                values.append(args[i])
        return self._pack(*values)


def _int16(value: float) -> int:
    return int(max(-32768, min(32767, round(value))))
