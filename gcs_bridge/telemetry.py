"""Telemetry: which messages each link streams, when, and the frames of the ones due.

StreamScheduler keeps one integer-microsecond interval and due time per message on the
simulated clock (due on multiples of the interval, shifted by the link's phase), and the
earliest due time of all, so the 1 kHz loop pays one comparison per tick when nothing is due.
Telemetry encodes what is due on a link: every stream in compiled code (gcs_bridge.streams), the
messages sent only on request (ACTUATOR_OUTPUT_STATUS, AUTOPILOT_VERSION, PROTOCOL_VERSION,
GPS_GLOBAL_ORIGIN, FLIGHT_INFORMATION) with pymavlink's constructors, each message in one place.
(MISSION_CURRENT and MISSION_ITEM_REACHED come from the mission protocol, as on PX4:
gcs_bridge.mission_protocol.)
"""

from __future__ import annotations

import math
import time
from importlib import metadata
from typing import Callable, Mapping, Sequence

import numpy as np

from gcs_bridge import streams
from gcs_bridge.codec import (MAVLINK_MSG_ID_PROTOCOL_VERSION, TX_DATAGRAM_BYTES, Codec, ProtocolVersion, mavlink,
                              payload_of)
from gcs_bridge.streams import (ALTITUDE, ATTITUDE, ATTITUDE_QUATERNION, ATTITUDE_TARGET, BATTERY_STATUS,
                                ESTIMATOR_STATUS, EXTENDED_SYS_STATE, GLOBAL_POSITION_INT, GPS_RAW_INT, HEARTBEAT,
                                HIGHRES_IMU, HOME_POSITION, LOCAL_POSITION_NED, ODOMETRY, POSITION_TARGET_LOCAL_NED,
                                SCALED_PRESSURE, SERVO_OUTPUT_RAW, SYS_STATUS, SYSTEM_TIME, TIMESYNC, VFR_HUD,
                                VIBRATION)

M = mavlink
ACTUATOR_OUTPUT_STATUS = M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
AUTOPILOT_VERSION = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
PROTOCOL_VERSION = MAVLINK_MSG_ID_PROTOCOL_VERSION
GPS_GLOBAL_ORIGIN = M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
FLIGHT_INFORMATION = M.MAVLINK_MSG_ID_FLIGHT_INFORMATION

#: PX4 SITL's GCS link (PX4's "normal" mode, with position, attitude, targets and servo
#: outputs raised to 50 Hz by px4-rc.mavlink) [Hz].
GCS_LINK_RATES_HZ: Mapping[int, float] = {
    HEARTBEAT: 1.0, SYS_STATUS: 1.0, EXTENDED_SYS_STATE: 1.0, HOME_POSITION: 0.5, BATTERY_STATUS: 0.5,
    ATTITUDE: 50.0, ATTITUDE_QUATERNION: 50.0, LOCAL_POSITION_NED: 50.0, GLOBAL_POSITION_INT: 50.0,
    ATTITUDE_TARGET: 50.0, POSITION_TARGET_LOCAL_NED: 50.0, SERVO_OUTPUT_RAW: 50.0,
    GPS_RAW_INT: 5.0, SCALED_PRESSURE: 1.0, ESTIMATOR_STATUS: 0.5, VFR_HUD: 4.0, ALTITUDE: 1.0, VIBRATION: 0.1,
}
#: PX4's "onboard" mode, used on the API/offboard link [Hz]. GPS_RAW_INT is "unlimited" there:
#: sent as the receiver delivers, SIM_GPS_RATE's default.
ONBOARD_LINK_RATES_HZ: Mapping[int, float] = {
    HEARTBEAT: 1.0, SYS_STATUS: 5.0, EXTENDED_SYS_STATE: 5.0, HOME_POSITION: 0.5, BATTERY_STATUS: 0.5,
    ATTITUDE: 100.0, ATTITUDE_QUATERNION: 50.0, GLOBAL_POSITION_INT: 50.0, HIGHRES_IMU: 50.0,
    LOCAL_POSITION_NED: 30.0, ODOMETRY: 30.0, TIMESYNC: 10.0, ATTITUDE_TARGET: 10.0, POSITION_TARGET_LOCAL_NED: 10.0,
    SERVO_OUTPUT_RAW: 10.0, GPS_RAW_INT: 8.0, ESTIMATOR_STATUS: 1.0, SCALED_PRESSURE: 1.0, VFR_HUD: 10.0,
    ALTITUDE: 10.0, SYSTEM_TIME: 1.0, VIBRATION: 0.5,
}
#: The messages PX4 has a stream for (mavlink_messages.cpp, streams_list): SET_MESSAGE_INTERVAL
#: configures any of them, and a stream sends only when its data comes. Those this vehicle never
#: has data for (no RC receiver, distance sensor, ADS-B, camera or gimbal) are kept as configured
#: and send nothing. By number where pymavlink's dialect lacks them: LINK_NODE_STATUS, ESC_INFO,
#: ESC_STATUS, PROTOCOL_VERSION, COMPONENT_INFORMATION, COMPONENT_METADATA, AVAILABLE_MODES,
#: CURRENT_MODE, UAVIONIX_ADSB_OUT_CFG and _DYNAMIC.
PX4_STREAMS: frozenset[int] = frozenset(getattr(M, f"MAVLINK_MSG_ID_{name}") for name in (
    "ACTUATOR_OUTPUT_STATUS", "ADSB_VEHICLE", "ALTITUDE", "ATTITUDE", "ATTITUDE_QUATERNION", "ATTITUDE_TARGET",
    "AUTOPILOT_STATE_FOR_GIMBAL_DEVICE", "AUTOPILOT_VERSION", "BATTERY_STATUS", "CAMERA_IMAGE_CAPTURED",
    "CAMERA_TRIGGER", "COLLISION", "COMMAND_LONG", "DEBUG", "DEBUG_FLOAT_ARRAY", "DEBUG_VECT", "DISTANCE_SENSOR",
    "EFI_STATUS", "ESTIMATOR_STATUS", "EXTENDED_SYS_STATE", "FLIGHT_INFORMATION", "GIMBAL_DEVICE_ATTITUDE_STATUS",
    "GIMBAL_DEVICE_INFORMATION", "GIMBAL_DEVICE_SET_ATTITUDE", "GIMBAL_MANAGER_INFORMATION",
    "GIMBAL_MANAGER_STATUS", "GLOBAL_POSITION_INT", "GPS2_RAW", "GPS_GLOBAL_ORIGIN", "GPS_RAW_INT",
    "GPS_RTCM_DATA", "GPS_STATUS", "HEARTBEAT", "HIGHRES_IMU", "HIGH_LATENCY2", "HIL_ACTUATOR_CONTROLS",
    "HIL_STATE_QUATERNION", "HOME_POSITION", "HYGROMETER_SENSOR", "LANDING_TARGET", "LOCAL_POSITION_NED",
    "MAG_CAL_REPORT", "MANUAL_CONTROL", "MOUNT_ORIENTATION", "NAMED_VALUE_FLOAT", "NAV_CONTROLLER_OUTPUT",
    "OBSTACLE_DISTANCE", "ODOMETRY", "OPEN_DRONE_ID_ARM_STATUS", "OPEN_DRONE_ID_BASIC_ID",
    "OPEN_DRONE_ID_LOCATION", "OPEN_DRONE_ID_SYSTEM", "OPTICAL_FLOW_RAD", "ORBIT_EXECUTION_STATUS", "PING",
    "POSITION_TARGET_GLOBAL_INT", "POSITION_TARGET_LOCAL_NED", "RAW_RPM", "RC_CHANNELS", "SCALED_IMU",
    "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3", "SERVO_OUTPUT_RAW",
    "STATUSTEXT", "STORAGE_INFORMATION", "SYSTEM_TIME", "SYS_STATUS", "TIMESYNC", "VFR_HUD", "VIBRATION",
    "WIND_COV")) | {8, 290, 291, 300, 395, 397, 435, 436, 10001, 10002}

#: Capabilities announced in AUTOPILOT_VERSION: PX4's (0xE8FF) but for what the vehicle lacks;
#: FTP too when it serves files (gcs_bridge.ftp), as PX4 SITL's links do (`mavlink start -x`).
#: FENCE and RALLY tell QGroundControl to download those plans at connect.
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
#: The PX4 release the vehicle answers as (the current stable one): clients check the version
#: (QGroundControl warns below 1.4.1) and enable features by it.
PX4_RELEASE = (1, 16, 0)
#: PX4 SITL's UID ("SIMULATIONID0000" as board UUID words); each instance adds its system id - 1.
PX4_SITL_UID = 0x4954414C44494E4F
#: PROTOCOL_VERSION as PX4 sends it: MAVLink 2 spoken, 1.0 to 2.03 understood (x 100).
PROTOCOL_VERSION_SPOKEN, PROTOCOL_VERSION_MIN, PROTOCOL_VERSION_MAX = 200, 100, 203
OUTPUT_COUNT = 8
ACTUATOR_OUTPUT_STATUS_SLOTS = 32


def unix_time_us() -> int:
    """The system's wall clock [us since 1970]."""
    return time.time_ns() // 1000


def interval_us(rate_hz: float) -> int:
    """A rate [Hz] -> an interval [us] (rounded to whole microseconds)."""
    return int(round(1e6 / rate_hz))


class StreamScheduler:
    """Due times of one link's streams on the simulated clock [us].

    Streams of one interval are due on the same grid (the link's phase + multiples of the
    interval), so they are kept together: one due time per interval, its messages in id order."""

    def __init__(self, default_rates_hz: Mapping[int, float], min_interval_us: int, phase_us: int = 0) -> None:
        """phase_us: streams are due at phase_us + k * interval (modulo the interval), so that
        two links' busy ticks need not coincide."""
        self._defaults = {msg_id: interval_us(hz) for msg_id, hz in default_rates_hz.items()}
        self._min_interval_us = int(min_interval_us)
        self._phase_us = int(phase_us)
        self._interval: dict[int, int] = {}
        self._without_data: dict[int, int] = {}     # the intervals of streams that never send
        self._groups: dict[int, list] = {}          # interval -> [due [us], message ids in order]
        self.next_due_us = 0
        for msg_id, interval in self._defaults.items():
            self._set(msg_id, max(interval, self._min_interval_us), 0)

    def set_interval(self, msg_id: int, interval: int, now_us: int) -> int:
        """SET_MESSAGE_INTERVAL semantics: -1 stops, 0 restores the default, >0 is the interval
        [us], raised to one tick at most. Returns the interval now in force (-1: off)."""
        if interval < 0:
            self._remove(msg_id)
            self._update_next()
            return -1
        if interval == 0:
            interval = self._defaults.get(msg_id, -1)
            if interval < 0:
                return self.set_interval(msg_id, -1, now_us)
        self._set(msg_id, max(int(interval), self._min_interval_us), now_us)
        return self._interval[msg_id]

    def set_interval_without_data(self, msg_id: int, interval: int) -> None:
        """SET_MESSAGE_INTERVAL of a stream the vehicle has no data for: kept, for MESSAGE_INTERVAL,
        and never due. -1 stops it, and so does 0 (it has no default rate)."""
        if interval <= 0:
            self._without_data.pop(msg_id, None)
        else:
            self._without_data[msg_id] = max(int(interval), self._min_interval_us)

    def interval(self, msg_id: int) -> int:
        """The interval [us] of a stream, -1 if it is not streaming."""
        return self._interval.get(msg_id, self._without_data.get(msg_id, -1))

    def pop_due(self, now_us: int) -> list[int]:
        """The messages due at now_us, in message-id order; schedules their next sending."""
        due: list[int] = []
        groups_due = 0
        next_due_us = math.inf
        for interval, group in self._groups.items():
            at = group[0]
            if at <= now_us:
                due += group[1]
                groups_due += 1
                at += interval
                if at <= now_us:     # after a stall, resume the rhythm (on the grid), not a burst
                    at = self._on_grid(now_us + 1, interval)
                group[0] = at
            if at < next_due_us:
                next_due_us = at
        self.next_due_us = next_due_us
        if groups_due > 1:
            due.sort()
        return due

    def _set(self, msg_id: int, interval: int, now_us: int) -> None:
        self._remove(msg_id)
        self._interval[msg_id] = interval
        # Due on a grid of the interval: streams of one rate go out on the same ticks (state and
        # target pair by timestamp), whenever they were requested.
        group = self._groups.setdefault(interval, [self._on_grid(now_us, interval), []])
        group[1] = sorted((*group[1], msg_id))
        self._update_next()

    def _remove(self, msg_id: int) -> None:
        interval = self._interval.pop(msg_id, None)
        if interval is not None:
            group = self._groups[interval]
            group[1] = [m for m in group[1] if m != msg_id]
            if not group[1]:
                del self._groups[interval]

    def _on_grid(self, t_us: int, interval: int) -> int:
        """The first time >= t_us on this link's grid of `interval` [us]."""
        phase = self._phase_us % interval
        return -(-(t_us - phase) // interval) * interval + phase

    def _update_next(self) -> None:
        self.next_due_us = min((group[0] for group in self._groups.values()), default=math.inf)


_PLANS_KEPT = 64        # distinct sets of due messages whose split Telemetry keeps


class Telemetry:
    """The frames of one vehicle's telemetry messages, on any link."""

    def __init__(self, vehicle, comm_errors: Callable[[], int],
                 wall_clock_us: Callable[[], int] = unix_time_us, ftp: bool = False) -> None:
        """vehicle: a firmware_sim Vehicle; comm_errors: bad frames received so far (SYS_STATUS);
        wall_clock_us: the clock SYSTEM_TIME's Unix time starts from [us since 1970]; ftp: the
        links serve MAVLink FTP (AUTOPILOT_VERSION says so)."""
        self._vehicle = vehicle
        self._capabilities = CAPABILITIES | (M.MAV_PROTOCOL_CAPABILITY_FTP if ftp else 0)
        self._comm_errors = comm_errors
        self.encoder = streams.StreamEncoder(vehicle.state, vehicle.params)
        self.encoder.start_unix_clock(wall_clock_us() - vehicle.time_us)
        self._build: dict[int, Callable[[], M.MAVLink_message]] = {
            ACTUATOR_OUTPUT_STATUS: self.actuator_output_status, AUTOPILOT_VERSION: self.autopilot_version,
            PROTOCOL_VERSION: self.protocol_version, GPS_GLOBAL_ORIGIN: self.gps_global_origin,
            FLIGHT_INFORMATION: self.flight_information,
        }
        # A link's schedule repeats a few sets of due messages: their split is kept.
        self._plans: dict[tuple[int, ...], tuple[np.ndarray, tuple[int, ...]]] = {}
        vehicle.params.subscribe(lambda _name, _value: self.encoder.configure(vehicle.params))

    @property
    def streamable(self) -> frozenset[int]:
        """Every message a link can stream (the versions only on request)."""
        return self.requestable - {AUTOPILOT_VERSION, PROTOCOL_VERSION}

    @property
    def requestable(self) -> frozenset[int]:
        """Every message a client can ask for (MAV_CMD_REQUEST_MESSAGE)."""
        return frozenset(streams.STREAMED) | frozenset(self._build)

    def frames(self, codec: Codec, msg_ids: Sequence[int]) -> list[bytes]:
        """The frames of msg_ids (each in `requestable`), with the channel's next sequence
        numbers (and signatures): the compiled streams first, then the others in order. Frames
        that fit one datagram may come joined (a run of whole frames, as datagrams_of takes)."""
        key = tuple(msg_ids)
        plan = self._plans.get(key)
        if plan is None:
            if len(self._plans) >= _PLANS_KEPT:
                self._plans.clear()
            plan = self._plans[key] = (np.array([i for i in key if i in streams.STREAMED], dtype=np.int64),
                                       tuple(i for i in key if i not in streams.STREAMED))
        compiled, built = plan
        out: list[bytes] = []
        if len(compiled):
            if SYS_STATUS in key:
                self.encoder.count_errors(self._comm_errors())
            mav = codec.mav
            data, ends = self.encoder.encode(compiled, mav.seq, mav.srcSystem, mav.srcComponent)
            if codec.signing_enabled:
                out = [codec.encode_payload(msg_id, payload_of(frame))
                       for msg_id, frame in zip(compiled.tolist(), streams.split_frames(data, ends))]
            else:
                codec.count_sent(len(compiled), len(data))
                # Frames that fit one datagram stay together (datagrams_of would join them again).
                out = [data] if len(data) <= TX_DATAGRAM_BYTES else streams.split_frames(data, ends)
        if built:
            out.extend(codec.encode(self._build[msg_id]()) for msg_id in built)
        return out

    def actuator_output_status(self) -> M.MAVLink_actuator_output_status_message:
        outputs_us = self._vehicle.state["outputs"]["outputs_us"].tolist()
        return M.MAVLink_actuator_output_status_message(
            self._vehicle.time_us, OUTPUT_COUNT, outputs_us + [0.0] * (ACTUATOR_OUTPUT_STATUS_SLOTS - OUTPUT_COUNT))

    def autopilot_version(self) -> M.MAVLink_autopilot_version_message:
        """As PX4 SITL fills it: the release as flight and middleware version, (major << 24 |
        minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL); in flight_custom_version, where PX4
        puts its git hash and vendor version, bytes 0-2 carry tiltquad's version (QGroundControl
        shows them as the custom version); vendor, product and board 0."""
        major, minor, patch = PX4_RELEASE
        sw = major << 24 | minor << 16 | patch << 8 | M.FIRMWARE_VERSION_TYPE_OFFICIAL
        own_major, own_minor, own_patch = _version_triplet()
        custom = [own_patch, own_minor, own_major, 0, 0, 0, 0, 0]
        uid = PX4_SITL_UID + self._vehicle.system_id - 1
        return M.MAVLink_autopilot_version_message(self._capabilities, sw, sw, 0, 0, custom, [0] * 8, [0] * 8,
                                                   0, 0, uid, [0] * 18)

    def gps_global_origin(self) -> M.MAVLink_gps_global_origin_message:
        """The local frame's geodetic origin (SIM_HOME_*), set at boot. PX4 sends it once its
        estimate has the origin and on request (MAVSDK's get_gps_global_origin asks)."""
        params = self._vehicle.params
        return M.MAVLink_gps_global_origin_message(round(params["SIM_HOME_LAT"] * 1e7),
                                                   round(params["SIM_HOME_LON"] * 1e7),
                                                   round(params["SIM_HOME_ALT"] * 1e3), 0)

    def flight_information(self) -> M.MAVLink_flight_information_message:
        """As PX4's stream fills it: arming and take-off times on the boot clock [us] as
        vehicle_status has them (0: disarmed, or not taken off since arming), whatever the fields'
        names say (MAVSDK's durations are time_boot_ms less them); flight_uuid COM_FLIGHT_UUID;
        no landing time."""
        v = self._vehicle
        return M.MAVLink_flight_information_message(v.time_us // 1000, v.armed_time_us or 0, v.takeoff_time_us or 0,
                                                    int(v.params["COM_FLIGHT_UUID"]), 0)

    @staticmethod
    def protocol_version() -> ProtocolVersion:
        return ProtocolVersion(PROTOCOL_VERSION_SPOKEN, PROTOCOL_VERSION_MIN, PROTOCOL_VERSION_MAX)


def _version_triplet() -> tuple[int, int, int]:
    """tiltquad's own version, each part a byte (AUTOPILOT_VERSION carries them so)."""
    try:
        parts = metadata.version("tiltquad").split(".")
        return tuple((min(int(p), 255) if p.isdigit() else 0)  # type: ignore[return-value]
                     for p in (parts + ["0", "0"])[:3])
    except metadata.PackageNotFoundError:
        return 0, 0, 0
