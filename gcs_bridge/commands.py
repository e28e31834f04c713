"""COMMAND_LONG / COMMAND_INT / SET_MODE -> vehicle calls and the COMMAND_ACK result.

A Command carries the seven parameters with NaN for "unset" (the MAVLink rule, and what
MAVSDK sends in unused fields). execute() returns a Reply: the MAV_RESULT, the reason
when refused, and any messages the requester asked for (REQUEST_MESSAGE and friends),
which the handlers send before the ACK, as PX4 does.

The results are PX4's (mavlink_receiver.cpp, Commander.cpp): a mode switch, an arm or disarm,
a takeoff or a landing the vehicle refuses is TEMPORARILY_REJECTED, whatever the reason; an
ARM_DISARM whose param1 rounds to neither 0 nor 1 is UNSUPPORTED; a message that cannot be sent
on request is DENIED; a SET_MESSAGE_INTERVAL that cannot be done FAILED; an unknown command
UNSUPPORTED.

Global coordinates (DO_REPOSITION, DO_ORBIT, DO_SET_HOME): COMMAND_LONG's p5, p6 in degrees,
COMMAND_INT's x, y in degrees x 1e7 (INT32_MAX: not given), the altitude above sea level in either,
whatever the COMMAND_INT frame of 0, 3, 5 and 6 says, as PX4 v1.16 reads them (PX4 main answers
UNSUPPORTED_MAV_FRAME to anything but 5; MAVSDK sends 3 for orbit and home, QGroundControl 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_sim.api import CommandResult, FlightMode
from firmware_sim.geodesy import local_from_geodetic
from gcs_bridge import frames, modes
from gcs_bridge.codec import MAVLINK_MSG_ID_PROTOCOL_VERSION, mavlink
from gcs_bridge.telemetry import PX4_STREAMS, StreamScheduler

M = mavlink
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_ORBIT = 34
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_SET_HOME = 179
MAV_CMD_DO_FLIGHTTERMINATION = 185
MAV_CMD_DO_REPOSITION = 192
MAV_CMD_PREFLIGHT_CALIBRATION = 241
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_CMD_MISSION_START = 300
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_HOME_POSITION = 410
MAV_CMD_INJECT_FAILURE = 420
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_PROTOCOL_VERSION = 519
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_MAGIC = 21196
#: Commands that only ask something of the link they came on (its streams, a message): cheap,
#: and nothing the vehicle does changes with them.
LINK_COMMANDS = frozenset({MAV_CMD_GET_MESSAGE_INTERVAL, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE,
                           MAV_CMD_REQUEST_PROTOCOL_VERSION, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})
#: Commands PX4 takes addressed to any of its components (evaluate_target_ok).
ANY_COMPONENT_COMMANDS = frozenset({MAV_CMD_REQUEST_PROTOCOL_VERSION, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
#: PX4's main modes without sub modes in DO_SET_MODE (the sub mode is not read).
_PX4_PLAIN_MAIN_MODES = frozenset({modes.Px4MainMode.MANUAL, modes.Px4MainMode.ALTCTL, modes.Px4MainMode.ACRO,
                                   modes.Px4MainMode.STABILIZED, modes.Px4MainMode.OFFBOARD})
#: The AUTO sub modes DO_SET_MODE takes: take-off, loiter, mission, RTL, land, follow target,
#: precision landing and the external modes 11-18 (not READY, RTGS or VTOL take-off).
_PX4_AUTO_SUB_MODES = frozenset({
    *(int(m) for m in modes.Px4AutoSubMode if m not in (modes.Px4AutoSubMode.READY, modes.Px4AutoSubMode.RTGS)),
    *range(11, 19)})
#: MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME (pymavlink 2.4.50 stops at 8): PX4 main's answer to a
#: COMMAND_INT in a frame the command cannot take.
UNSUPPORTED_MAV_FRAME = 9
#: The commands whose every refusal PX4's commander answers TEMPORARILY_REJECTED.
_TEMPORARY_REFUSALS = frozenset({MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE, MAV_CMD_NAV_TAKEOFF,
                                 MAV_CMD_NAV_LAND, MAV_CMD_NAV_RETURN_TO_LAUNCH})

# COMMAND_INT frames for NAV_TAKEOFF's altitude (z)
_FRAMES_AMSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_FRAMES_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

#: COMMAND_INT frames whose x, y, z are latitude, longitude [deg x 1e7] and altitude (read as AMSL).
_FRAMES_GLOBAL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                  M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
_INT32_MAX = 2**31 - 1
#: COMMAND_LONG p5 and p6 both within a float32 step of INT32_MAX (2^31 - 128 .. 2^31 + 256): PX4
#: takes them for COMMAND_INT's "not given" sent in the wrong message, and DENIES the command.
_INT32_MAX_AS_FLOAT32 = (2.0**31 - 128.0, 2.0**31 + 256.0)
#: SET_MESSAGE_INTERVAL: PX4 makes the interval a rate, and a rate of 1e-6 Hz or less stops the stream [us].
_SLOWEST_INTERVAL_US = 1e12
#: COMMAND_INT x = y = a float NaN's bits, which PX4 refuses (DENIED).
_NAN_AS_INT = 0x7FF80000
#: DO_REPOSITION p2: MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, the only flag PX4 takes.
REPOSITION_CHANGE_MODE = 1

#: REQUEST_MESSAGE p7 (response target): 2 = broadcast on the link, else the requester.
RESPONSE_BROADCAST = 2


@dataclass(frozen=True)
class Command:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None = None           # COMMAND_INT's frame; None for COMMAND_LONG

    def param(self, n: int) -> float:
        """Parameter n (1..7); NaN when unset."""
        return float(self.params[n - 1])

    def lat_lon_deg(self) -> tuple[float, float] | None:
        """p5, p6 as degrees (NaN: not given); None if COMMAND_INT carries a NaN's bits (PX4: DENIED)."""
        if self.frame is None:
            return self.param(5), self.param(6)
        x, y = int(self.params[4]), int(self.params[5])
        if x == y == _NAN_AS_INT:
            return None
        if x == y == _INT32_MAX:
            return math.nan, math.nan
        return x / 1e7, y / 1e7

    @staticmethod
    def from_long(msg: M.MAVLink_command_long_message) -> "Command":
        return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                     msg.param5, msg.param6, msg.param7))

    @staticmethod
    def from_int(msg: M.MAVLink_command_int_message) -> "Command":
        return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                     float(msg.x), float(msg.y), msg.z), frame=msg.frame)


@dataclass
class Reply:
    result: int
    text: str = ""                      # for a person (STATUSTEXT): why refused, or a note
    send: list[int] = field(default_factory=list)    # message ids to send once, after the ACK
    broadcast: bool = False             # send them to the whole link, not just the requester
    interval: tuple[int, int] | None = None          # a MESSAGE_INTERVAL (id, us) to send
    #: The ACK's result says it all (an unknown command, a message the vehicle has not): the text
    #: goes to the log, not to a STATUSTEXT, as PX4 answers these (and pollers repeat them).
    quiet: bool = False

    @staticmethod
    def of(result: CommandResult) -> "Reply":
        return Reply(result.outcome.value, "" if result.accepted else result.reason)

    def as_px4(self, command: int) -> "Reply":
        """This reply with PX4's result for `command` (see _TEMPORARY_REFUSALS)."""
        if command in _TEMPORARY_REFUSALS and self.result == DENIED:
            self.result = TEMPORARILY_REJECTED
        return self


def _unset(value: float) -> bool:
    return not math.isfinite(value)


def _uint8(value: float) -> int:
    """A float parameter as PX4 casts it to a uint8_t; NaN and values outside 0..255: 0."""
    return int(value) & 0xFF if math.isfinite(value) and 0 <= value < 256 else 0


class CommandDispatcher:
    """Executes commands against one vehicle; `streamable` and `requestable`: the messages a link
    can stream and send on request."""

    def __init__(self, vehicle, streamable: frozenset[int], requestable: frozenset[int]) -> None:
        self._vehicle = vehicle
        self._streamable = streamable
        self._requestable = requestable
        self._handlers = {
            MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            MAV_CMD_DO_SET_MODE: self._do_set_mode,
            MAV_CMD_NAV_TAKEOFF: self._takeoff,
            MAV_CMD_NAV_LAND: self._land,
            MAV_CMD_NAV_RETURN_TO_LAUNCH: self._return_to_launch,
            MAV_CMD_MISSION_START: self._mission_start,
            MAV_CMD_DO_SET_HOME: self._set_home,
            MAV_CMD_GET_HOME_POSITION: self._get_home_position,
            MAV_CMD_DO_REPOSITION: self._reposition,
            MAV_CMD_DO_CHANGE_SPEED: self._change_speed,
            MAV_CMD_DO_ORBIT: self._orbit,
            MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            MAV_CMD_GET_MESSAGE_INTERVAL: self._get_interval,
            MAV_CMD_REQUEST_MESSAGE: self._request_message,
            MAV_CMD_REQUEST_PROTOCOL_VERSION: self._request_protocol_version,
            MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._request_capabilities,
            MAV_CMD_INJECT_FAILURE: self._inject_failure,
            MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._reboot,
            MAV_CMD_DO_FLIGHTTERMINATION: self._flight_termination,
            MAV_CMD_PREFLIGHT_CALIBRATION: self._preflight_calibration,
        }

    @property
    def commands(self) -> frozenset[int]:
        """The MAV_CMDs it executes (any other is UNSUPPORTED)."""
        return frozenset(self._handlers)

    def execute(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        """Run one command; `scheduler` is the stream schedule of the link it came on."""
        low, high = _INT32_MAX_AS_FLOAT32
        if cmd.frame is None and low <= cmd.param(5) <= high and low <= cmd.param(6) <= high:
            return Reply(DENIED, f"Command {_command_name(cmd.command)}: param5/param6 invalid (INT32_MAX "
                                 "means 'not given' in COMMAND_INT only)")
        handler = self._handlers.get(cmd.command)
        if handler is None:
            return Reply(UNSUPPORTED, f"Command {_command_name(cmd.command)} unsupported", quiet=True)
        return handler(cmd, scheduler).as_px4(cmd.command)

    def set_mode(self, base_mode: float, main: float, sub: float) -> Reply:
        """DO_SET_MODE's (or SET_MODE's) base mode and PX4 main/sub mode, read as PX4's commander
        reads them (Commander.cpp, VEHICLE_CMD_DO_SET_MODE): with the CUSTOM flag the PX4 mode,
        its sub mode read only for AUTO (0: AUTO.MISSION) and POSCTL (2: Position Slow, any other:
        POSCTL); without it the base mode's flags (AUTO: AUTO.MISSION; MANUAL_INPUT with GUIDED:
        POSCTL, with STABILIZE: STABILIZED, else MANUAL). A main mode PX4 does not know, or no mode
        at all, changes nothing and is ACCEPTED, as there."""
        base_i = _uint8(base_mode)
        if base_i & modes.MODE_FLAG_CUSTOM:
            main_i, sub_i = _uint8(main), _uint8(sub)
            if main_i == modes.Px4MainMode.AUTO:
                if sub_i == 0:
                    sub_i = modes.Px4AutoSubMode.MISSION
                elif sub_i not in _PX4_AUTO_SUB_MODES:
                    return Reply(TEMPORARILY_REJECTED, "Unsupported auto mode")
            elif main_i == modes.Px4MainMode.POSCTL:
                sub_i = sub_i if sub_i == modes.Px4PosctlSubMode.SLOW else 0
            elif main_i in _PX4_PLAIN_MAIN_MODES:
                sub_i = 0
            else:
                return Reply(ACCEPTED)
        elif base_i & modes.MODE_FLAG_AUTO:
            main_i, sub_i = modes.Px4MainMode.AUTO, modes.Px4AutoSubMode.MISSION
        elif base_i & modes.MODE_FLAG_MANUAL_INPUT:
            main_i, sub_i = (modes.Px4MainMode.POSCTL if base_i & modes.MODE_FLAG_GUIDED else
                             modes.Px4MainMode.STABILIZED if base_i & modes.MODE_FLAG_STABILIZE else
                             modes.Px4MainMode.MANUAL), 0
        else:
            return Reply(ACCEPTED)
        mode = modes.mode_from_px4(main_i, sub_i)
        if mode is None:
            return Reply(TEMPORARILY_REJECTED, f"Mode {modes.px4_mode_name(main_i, sub_i)} not available: "
                                               f"this vehicle flies {modes.AVAILABLE}")
        return Reply.of(self._vehicle.set_mode(mode)).as_px4(MAV_CMD_DO_SET_MODE)

    def _arm_disarm(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        arm = cmd.param(1)
        action = round(arm) if math.isfinite(arm) else None       # PX4 rounds (lroundf)
        force = math.isfinite(cmd.param(2)) and round(cmd.param(2)) == FORCE_MAGIC
        if action == 1:
            return Reply.of(self._vehicle.arm(force=force))
        if action == 0:
            return Reply.of(self._vehicle.disarm(force=force))
        return Reply(UNSUPPORTED, f"Unsupported ARM_DISARM param: {arm:.3f} (1 arms, 0 disarms)")

    def _do_set_mode(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        return self.set_mode(cmd.param(1), cmd.param(2), cmd.param(3))

    def _takeoff(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """PX4's NAV_TAKEOFF: p7 is an AMSL altitude (COMMAND_INT: z in the given frame, above
        home in a relative one); unset: MIS_TAKEOFF_ALT above the vehicle (the commander's takeoff
        says which it flies)."""
        z = cmd.param(7)
        if _unset(z):
            return Reply.of(self._vehicle.takeoff(None))
        if cmd.frame is None or cmd.frame in _FRAMES_AMSL:
            z_W_m = z - self._vehicle.params["SIM_HOME_ALT"]       # the local origin is at SIM_HOME_ALT
        elif cmd.frame in _FRAMES_RELATIVE:
            z_W_m = z + float(self._vehicle.navigator.home_W_m[2])
        else:
            return Reply(UNSUPPORTED_MAV_FRAME, f"Takeoff: frame {cmd.frame} unsupported (use a global frame)")
        return Reply.of(self._vehicle.takeoff(z_W_m))

    def _land(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        return Reply.of(self._vehicle.land())

    def _return_to_launch(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        reply = Reply.of(self._vehicle.set_mode(FlightMode.RTL))
        if reply.result == ACCEPTED:
            reply.text = "Returning to launch"
        return reply

    def _mission_start(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """p1 the first item (-1: the current one), as PX4 takes it; p2 (the last) ignored, as by PX4."""
        first = cmd.param(1)
        if not (math.isfinite(first) and first >= -1):
            return Reply(DENIED, f"Mission start denied: first item {first:g} (-1: the current one)")
        return Reply.of(self._vehicle.start_mission(None if first < 0 else int(first)))

    def _set_home(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """p1 > 0.5: here; else p5-p7 (global, AMSL) and p4 the heading [deg]."""
        if cmd.frame is not None and cmd.frame not in _FRAMES_GLOBAL:
            return Reply(UNSUPPORTED_MAV_FRAME, f"Set home: frame {cmd.frame} unsupported (use a global frame)")
        if math.isfinite(cmd.param(1)) and cmd.param(1) > 0.5:
            return Reply.of(self._vehicle.set_home())
        lat_lon = cmd.lat_lon_deg()
        if lat_lon is None:
            return Reply(DENIED, "Set home denied: latitude and longitude are NaN")
        yaw = cmd.param(4)
        yaw_W = frames.yaw_w_from_yaw_ned(math.radians(yaw)) if math.isfinite(yaw) else None
        return Reply.of(self._vehicle.set_home(*lat_lon, cmd.param(7), yaw_W))

    def _get_home_position(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        return Reply(ACCEPTED, send=[M.MAVLINK_MSG_ID_HOME_POSITION])

    def _reposition(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """PX4's: p2 must be exactly the change-mode flag (else UNSUPPORTED); p1 ground speed, p4 yaw
        [rad], p5-p7 the position (global, AMSL); NaN: not given."""
        flags = int(cmd.param(2)) if math.isfinite(cmd.param(2)) and cmd.param(2) >= 0 else 0
        if flags != REPOSITION_CHANGE_MODE:
            return Reply(UNSUPPORTED, f"DO_REPOSITION: flags {cmd.param(2):g} unsupported (param2 must be "
                                      f"{REPOSITION_CHANGE_MODE}, MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)")
        local = self._local(cmd)
        if isinstance(local, Reply):
            return local
        yaw = cmd.param(4)
        yaw_W = frames.yaw_w_from_yaw_ned(yaw) if math.isfinite(yaw) else math.nan
        speed = cmd.param(1) if math.isfinite(cmd.param(1)) else -1.0
        return Reply.of(self._vehicle.reposition(*local, speed, yaw_W))

    def _change_speed(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """PX4's navigator: p2 > 0 the cruise speed, else back to MPC_XY_CRUISE; p1 = 1 (ground speed)
        changes the move under way; always ACCEPTED."""
        speed = cmd.param(2) if math.isfinite(cmd.param(2)) else -1.0
        return Reply.of(self._vehicle.change_speed(speed, cmd.param(1) == 1.0))

    def _orbit(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """p1 radius [m] (> 0 clockwise), p2 speed [m/s], p3 yaw behaviour, p5-p7 the centre."""
        local = self._local(cmd)
        if isinstance(local, Reply):
            return local
        return Reply.of(self._vehicle.orbit(cmd.param(1), cmd.param(2), cmd.param(3), *local))

    def _local(self, cmd: Command) -> tuple[float, float, float] | Reply:
        """p5-p7 in the local frame [m; W] (NaN where not given), or the refusal."""
        if cmd.frame is not None and cmd.frame not in _FRAMES_GLOBAL:
            return Reply(UNSUPPORTED_MAV_FRAME, f"{_command_name(cmd.command)}: frame {cmd.frame} unsupported "
                                                "(use a global frame)")
        lat_lon = cmd.lat_lon_deg()
        if lat_lon is None:
            return Reply(DENIED, f"{_command_name(cmd.command)}: latitude and longitude are NaN")
        lat, lon = lat_lon
        if math.isfinite(lat) != math.isfinite(lon) or (math.isfinite(lat) and (abs(lat) > 90.0 or abs(lon) > 180.0)):
            return Reply(DENIED, f"{_command_name(cmd.command)}: position {lat:g}, {lon:g} invalid")
        params = self._vehicle.params
        x = y = math.nan
        if math.isfinite(lat):
            x, y = local_from_geodetic(params["SIM_HOME_LAT"], params["SIM_HOME_LON"], lat, lon)
        alt = cmd.param(7)
        return x, y, alt - params["SIM_HOME_ALT"] if math.isfinite(alt) else math.nan
    def _inject_failure(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """PX4's failure injection, gated by SYS_FAILURE_EN: p1 FAILURE_UNIT, p2 FAILURE_TYPE, p3 the
        1-based instance (0: all). Motors: ok, off, stuck (the rotor holds its speed; on PX4 the
        ESC telemetry goes missing); servos: ok, stuck, off (stuck where it is), slow; gyro,
        accelerometer, magnetometer, barometer, GPS: ok, off, stuck, garbage, wrong (a drift);
        the battery, instance 0 as PX4 SITL's simulator takes it: ok, off (read empty)."""
        if not self._vehicle.params["SYS_FAILURE_EN"]:
            return Reply(DENIED, "Failure injection disabled (SYS_FAILURE_EN 0)")
        unit, kind, instance = (round(cmd.param(n)) if math.isfinite(cmd.param(n)) else -1 for n in (1, 2, 3))
        faults = _FAILURES.get((unit, kind))
        if faults is None:
            return Reply(UNSUPPORTED, f"Failure injection: unit {unit} type {kind} unsupported")
        if instance not in range(5):
            return Reply(DENIED, f"Failure injection: instance {instance} outside 0 (all) .. 4")
        if faults == "clear":
            return Reply.of(self._vehicle.inject_fault("clear", 0))
        if unit == M.FAILURE_UNIT_SYSTEM_BATTERY:           # PX4 SITL's battery simulator: instance 0 only
            if instance != 0:
                return Reply(UNSUPPORTED, f"Failure injection: battery instance {instance} unsupported (0: the "
                                          "battery)")
            return Reply.of(self._vehicle.inject_fault(faults, 0))
        if unit in _SENSOR_UNITS:                           # one of each sensor: instance 0 (all) or 1
            if instance > 1:
                return Reply(DENIED, f"Failure injection: {faults.partition('_')[0]} instance {instance}: "
                                     "the vehicle has one")
            return Reply.of(self._vehicle.inject_fault(faults, 0))
        for index in range(4) if instance == 0 else (instance - 1,):
            result = self._vehicle.inject_fault(faults, index)
            if not result.accepted:
                return Reply.of(result)
        return Reply(ACCEPTED)

    def _preflight_calibration(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """As PX4's commander reads it (parameters truncated, in its order): p1 = 1 the gyro,
        p5 = 2 the level (board offsets): ACCEPTED, then it runs on, in PX4's "[cal]" texts; armed
        or busy, TEMPORARILY_REJECTED; all 0 cancels a calibration running: ACCEPTED. The accelerometer (p5 = 1, 4)
        and the magnetometer (p2 = 1) need the vehicle turned by hand, and the barometer, RC trims,
        airspeed and ESCs have nothing to calibrate here: UNSUPPORTED."""
        p = [int(v) if math.isfinite(v) else 0 for v in cmd.params]
        if self._vehicle.armed:
            return Reply(TEMPORARILY_REJECTED, "Calibration denied: armed")
        if p[0] == 1:
            return Reply.of(self._vehicle.calibrate("gyro"))
        if p[1] == 1:
            return Reply(UNSUPPORTED, "Calibration: the magnetometer needs the vehicle turned by hand (not emulated)")
        if p[4] == 2:
            return Reply.of(self._vehicle.calibrate("level"))
        if not any(p):                                  # cancels one running, as PX4's workers read it
            self._vehicle.cancel_calibration()
            return Reply(ACCEPTED)
        if p[4] in (1, 4):
            return Reply(UNSUPPORTED, "Calibration: the accelerometer needs the vehicle turned by hand (not emulated)")
        return Reply(UNSUPPORTED, "Calibration: only gyro (p1 = 1) and level (p5 = 2) are emulated")

    def _reboot(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """p1 = 1 restarts the firmware (the simulated vehicle stays where it is; PX4 SITL, built
        without reset, denies it); p1 = 0 does nothing, ACCEPTED as on PX4; the rest, shut-down and
        the bootloader, is DENIED, PX4's answer for what the board cannot do."""
        what = cmd.param(1)
        action = int(what) if math.isfinite(what) else None        # PX4 truncates (const int param1)
        if action == 0:
            return Reply(ACCEPTED)
        if action != 1:
            return Reply(DENIED, "Reboot: only p1 = 1 (reboot the autopilot) is emulated")
        return Reply.of(self._vehicle.reboot())

    def _flight_termination(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """PX4's: p1 > 0.5 terminates an armed vehicle; anything else is DENIED."""
        if not cmd.param(1) > 0.5:
            return Reply(DENIED, "Flight termination: p1 > 0.5 terminates")
        return Reply.of(self._vehicle.terminate_flight())

    def _message_id(self, value: float, allowed: frozenset[int]) -> tuple[int | None, str]:
        """A message id parameter, rounded as PX4 does, if it is one of `allowed`."""
        if _unset(value) or not 0 <= value <= 0xFFFFFF:
            return None, f"message id {value:g} invalid"
        msg_id = round(value)
        if msg_id not in allowed:
            return None, f"message {_message_name(msg_id)} not available"
        return msg_id, ""

    def _set_interval(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        """PX4's rules: any message PX4 has a stream for (PX4_STREAMS; those the vehicle has no
        data for send nothing) but the heartbeat, whose rate is fixed; a negative interval stops,
        0 or NaN restores the default, one of _SLOWEST_INTERVAL_US or more (an infinity too) stops;
        params 3, 4 and 7 (a response target) must be unset or 0."""
        # The versions, which it sends on request only, FAIL as before: it has them, but streams them not.
        settable = (PX4_STREAMS - self._requestable) | self._streamable
        msg_id, reason = self._message_id(cmd.param(1), settable - {M.MAVLINK_MSG_ID_HEARTBEAT})
        if msg_id is None:
            return Reply(FAILED, f"Set interval: {reason}", quiet=True)
        if any(math.isfinite(cmd.param(n)) and round(cmd.param(n)) != 0 for n in (3, 4, 7)):
            return Reply(FAILED, "Set interval: params 3, 4 and 7 unsupported")
        interval = cmd.param(2)
        if math.isnan(interval) or interval == 0.0:
            interval_us = 0
        elif interval < 0 or interval >= _SLOWEST_INTERVAL_US:
            interval_us = -1
        else:
            # PX4 keeps it in an int, as MESSAGE_INTERVAL does: a longer one is held at INT32_MAX
            # (a Pixhawk's float-to-int conversion saturates), a shorter one than 1 us is the fastest.
            interval_us = min(max(int(interval), 1), _INT32_MAX)
        if msg_id in self._streamable:
            scheduler.set_interval(msg_id, interval_us, self._vehicle.time_us)
        else:
            scheduler.set_interval_without_data(msg_id, interval_us)
        return Reply(ACCEPTED)

    def _get_interval(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        """The stream's interval; 0 (MESSAGE_INTERVAL's "not available") for a message not
        streamed on the link, whatever the reason, as PX4 answers (get_message_interval)."""
        value = cmd.param(1)
        msg_id = round(value) if math.isfinite(value) and 0 <= value <= 0xFFFF else 0
        return Reply(ACCEPTED, interval=(msg_id, max(scheduler.interval(msg_id), 0)))

    def _request_message(self, cmd: Command, scheduler: StreamScheduler) -> Reply:
        """A message once; MESSAGE_INTERVAL is answered as GET_MESSAGE_INTERVAL of p2, as by PX4.
        Messages the vehicle has not (COMPONENT_METADATA, COMPONENT_INFORMATION, AVAILABLE_MODES:
        QGroundControl then uses its own PX4 tables) are DENIED, PX4's answer for a message
        without a stream."""
        if cmd.param(1) == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._get_interval(Command(MAV_CMD_GET_MESSAGE_INTERVAL, (cmd.param(2), *cmd.params[1:])),
                                      scheduler)
        msg_id, reason = self._message_id(cmd.param(1), self._requestable)
        if msg_id is None:
            return Reply(DENIED, f"Request message: {reason}", quiet=True)
        return Reply(ACCEPTED, send=[msg_id], broadcast=cmd.param(7) == RESPONSE_BROADCAST)

    def _request_protocol_version(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        return Reply(ACCEPTED, send=[MAVLINK_MSG_ID_PROTOCOL_VERSION])

    def _request_capabilities(self, cmd: Command, _scheduler: StreamScheduler) -> Reply:
        """The legacy request for AUTOPILOT_VERSION (PX4 reads none of its parameters)."""
        return Reply(ACCEPTED, send=[M.MAVLINK_MSG_ID_AUTOPILOT_VERSION])


#: FAILURE_UNIT_SENSOR_* -> the sensor's name in the vehicle's fault kinds.
_SENSOR_UNITS = {M.FAILURE_UNIT_SENSOR_GYRO: "gyro", M.FAILURE_UNIT_SENSOR_ACCEL: "accel",
                 M.FAILURE_UNIT_SENSOR_MAG: "mag", M.FAILURE_UNIT_SENSOR_BARO: "baro",
                 M.FAILURE_UNIT_SENSOR_GPS: "gps"}
#: FAILURE_TYPE -> the sensor fault it injects (PX4's "wrong" value: a drift away from the truth).
_SENSOR_TYPES = {M.FAILURE_TYPE_OK: "ok", M.FAILURE_TYPE_OFF: "off", M.FAILURE_TYPE_STUCK: "stuck",
                 M.FAILURE_TYPE_GARBAGE: "garbage", M.FAILURE_TYPE_WRONG: "drift"}
#: (FAILURE_UNIT, FAILURE_TYPE) -> the vehicle's fault kind ("clear": every actuator healthy).
_FAILURES = {
    **{(unit, kind): f"{sensor}_{fault}" for unit, sensor in _SENSOR_UNITS.items()
       for kind, fault in _SENSOR_TYPES.items()},
    (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OK): "clear",
    (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF): "motor_stop",
    (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_STUCK): "motor_stuck",
    (M.FAILURE_UNIT_SYSTEM_SERVO, M.FAILURE_TYPE_OK): "clear",
    (M.FAILURE_UNIT_SYSTEM_SERVO, M.FAILURE_TYPE_OFF): "servo_stuck",
    (M.FAILURE_UNIT_SYSTEM_SERVO, M.FAILURE_TYPE_STUCK): "servo_stuck",
    (M.FAILURE_UNIT_SYSTEM_SERVO, M.FAILURE_TYPE_SLOW): "servo_slow",
    (M.FAILURE_UNIT_SYSTEM_BATTERY, M.FAILURE_TYPE_OK): "battery_ok",
    (M.FAILURE_UNIT_SYSTEM_BATTERY, M.FAILURE_TYPE_OFF): "battery_empty",
}


def _command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else str(command)


def _message_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)
