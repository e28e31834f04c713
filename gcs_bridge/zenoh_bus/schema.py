"""What is published on zenoh: the topics, their fields, the enumerations and the key expressions.

Key expressions: ``tiltquad/<system id>/<topic>``, e.g. ``tiltquad/1/truth``.

A field gathered from the vehicle's state names the BOARD_STATE field it carries
(firmware_sim.state, e.g. "truth.p_W_m"): its type and shape are that field's, its sample name is
that field's name unless the topic renames it, and its unit is the one the name ends in (_m, _mps,
_radps, ...) unless given. A renamed or removed state field fails here, at import: the schema and
the state cannot drift. The publisher fills the other fields (float64) from the vehicle's
properties. NaN in a float field means "not given" (a setpoint component the client left out, a
link counter of a vehicle without MAVLink). Enumerations inside float fields (mode, landed state,
phase) are indices in the tuples below.

Any change to a topic or to an enumeration tuple must increase SCHEMA_VERSION; decoders refuse
other versions. Version 2: the "estimate" topic is gone (there is no estimator yet: "truth" carries
the plant's state), topics carry the state's fields by name, type and shape (reference R_WD is a
3x3 matrix), TRAJECTORY mode. Version 3: the link counter refused_mission. Version 4: the
allocation's counters on the status topic. Version 5: "estimate" again, with a new id (ids are
never reused): what the law flies on and the estimator's status, beside "truth", the plant's.
Version 6: the modes MISSION, RTL, ALTITUDE and ORBIT; the navigator topic (id 11: home, the acting
failsafe, the battery) with the FAILSAFE_CAUSES and FAILSAFE_ACTIONS codes. Version 7: a payload
of a periodic topic may carry several samples of it, back to back (encoding.decode_all).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_sim.api import EventKind, FailsafeAction, FailsafeCause, FlightMode, LandedState
from firmware_sim.commander import Phase
from firmware_sim.state import BOARD_STATE

SCHEMA_VERSION = 7
KEY_ROOT = "tiltquad"

# Enumeration codes (the index is the code). Append only, with a version bump.
FLIGHT_MODES: tuple[str, ...] = ("HOLD", "POSITION", "TAKEOFF", "LAND", "OFFBOARD", "TRAJECTORY", "MISSION", "RTL",
                                 "ALTITUDE", "ORBIT")
LANDED_STATES: tuple[str, ...] = ("UNDEFINED", "ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING")  # = MAV_LANDED_STATE
PHASES: tuple[str, ...] = ("disarmed", "idle", "spinup", "flying", "spindown")
EVENT_KINDS: tuple[str, ...] = ("armed", "disarmed", "mode_changed", "refused", "failsafe", "fault", "landed",
                                "takeoff", "info", "crash")
FAILSAFE_CAUSES: tuple[str, ...] = tuple(cause.name for cause in FailsafeCause)     # = the state's codes
FAILSAFE_ACTIONS: tuple[str, ...] = tuple(action.name for action in FailsafeAction)

#: The unit a state field's name ends in.
_UNIT_OF_SUFFIX = {"m": "m", "mps": "m/s", "mps2": "m/s^2", "mps3": "m/s^3", "rad": "rad", "radps": "rad/s",
                   "radps2": "rad/s^2", "radps3": "rad/s^3", "us": "us", "s": "s", "Nm": "N m"}


class SchemaError(ValueError):
    """A payload or key expression that is not of this schema version."""


@dataclass(frozen=True)
class Field:
    name: str                       # in the sample, the recording and its JSON
    dtype: np.dtype                 # the scalar type, little-endian
    shape: tuple[int, ...]          # () for a scalar
    unit: str
    description: str
    source: tuple[str, ...] = ()    # the BOARD_STATE field it is gathered from; (): the publisher fills it


@dataclass(frozen=True)
class Topic:
    id: int
    name: str                       # the last part of the key expression
    description: str
    fields: tuple[Field, ...] = ()
    dtype: np.dtype = field(init=False, repr=False, compare=False)    # the fields, packed, in order

    def __post_init__(self) -> None:
        object.__setattr__(self, "dtype", np.dtype([(f.name, f.dtype, f.shape) for f in self.fields]))

    @property
    def is_event(self) -> bool:
        return not self.fields


def state_field(path: str, description: str, *, name: str | None = None, unit: str | None = None) -> Field:
    """The field of BOARD_STATE at `path` ("truth.p_W_m"), named and typed as the state has it."""
    parts = tuple(path.split("."))
    dtype = BOARD_STATE
    for part in parts:
        dtype = dtype[part]
    base, shape = dtype.subdtype or (dtype, ())
    if unit is None:
        suffix = parts[-1].rsplit("_", 1)[-1]
        if suffix not in _UNIT_OF_SUFFIX:
            raise ValueError(f"{path}: the name carries no unit: give one")
        unit = _UNIT_OF_SUFFIX[suffix]
    return Field(name or parts[-1], base.newbyteorder("<"), shape, unit, description, parts)


def value_field(name: str, description: str, unit: str = "", size: int = 1) -> Field:
    """A float64 field the publisher fills."""
    return Field(name, np.dtype("<f8"), (size,) if size > 1 else (), unit, description)


_TRUTH = (
    state_field("truth.p_W_m", "position of the body centre in W (x north, y west, z up)"),
    state_field("truth.v_W_mps", "velocity in W"),
    state_field("truth.q_WB", "attitude quaternion [w, x, y, z], body B to world W", unit=""),
    state_field("truth.omega_B_radps", "body angular velocity in B (x forward, y left, z up)"),
    state_field("truth.a_W_mps2", "acceleration in W at the start of the last step"),
    state_field("truth.specific_force_B_mps2", "what an accelerometer in B reads"),
    state_field("truth.on_ground", "1 while resting on the ground", unit=""),
    state_field("propellers.rotor_speed_radps", "signed rotor speeds of propellers 1-4 driving the plant"),
    state_field("propellers.tilt_rad", "tilt angles alpha_1..4 about the arms driving the plant"),
)
_ESTIMATE = (
    state_field("estimate.p_W_m", "estimated position of the body centre in W"),
    state_field("estimate.v_W_mps", "estimated velocity in W"),
    state_field("estimate.q_WB", "estimated attitude [w, x, y, z], B to W", unit=""),
    state_field("estimate.omega_B_radps", "body rates the law reads (low-passed, bias removed)"),
    state_field("estimate.a_W_mps2", "acceleration the law reads (CTL_ACC_FB), W"),
    state_field("estimate.omega_dot_B_radps2", "angular acceleration the law reads (CTL_ACC_FB), B"),
    state_field("estimator.gyro_bias_B_radps", "the estimator's gyro bias"),
    state_field("estimator.accel_bias_B_mps2", "the estimator's accelerometer bias"),
    state_field("estimator.phase", "1 aligning, 2 navigating, 3 the true state (SIM_EST_TRUTH)", unit=""),
    *(state_field(f"estimator.status.{name}", f"1: {what}", unit="") for name, what in (
        ("attitude_valid", "attitude valid"), ("horizontal_valid", "horizontal position valid"),
        ("vertical_valid", "height valid"), ("gps_fusing", "GPS fused within 1 s"),
        ("baro_fusing", "barometer fused within 1 s"), ("mag_fusing", "magnetometer fused within 1 s"),
        ("gps_glitch", "the last GPS sample failed its gate"))),
    state_field("estimator.status.gps_pos_innov_W_m", "GPS position innovation (against the delayed estimate)"),
    state_field("estimator.status.gps_vel_innov_W_mps", "GPS velocity innovation"),
    state_field("estimator.status.baro_innov_m", "barometric height innovation"),
    state_field("estimator.status.heading_innov_rad", "magnetic heading innovation"),
    *(state_field(f"estimator.status.{name}", f"{what} test ratio (> 1: rejected)", unit="") for name, what in (
        ("pos_test_ratio", "GPS position"), ("vel_test_ratio", "GPS velocity"), ("hgt_test_ratio", "height"),
        ("mag_test_ratio", "heading"))),
    state_field("estimator.status.reset_count", "resets of the estimate to an aid", unit=""),
    state_field("sensors.healthy", "1 where gyro, accel, mag, baro, GPS sample (firmware_sim.sensors order)",
                unit=""),
)
_SETPOINT = (
    value_field("target_p_W_m", "position the reference generator is heading for, W", "m", 3),
    value_field("target_q_WB", "attitude the reference generator is heading for [w, x, y, z]", "", 4),
    value_field("pos_p_m", "last accepted position setpoint: position (NaN where ignored)", "m", 3),
    value_field("pos_v_mps", "last accepted position setpoint: velocity (NaN where ignored)", "m/s", 3),
    value_field("pos_a_mps2", "last accepted position setpoint: acceleration (NaN where ignored)", "m/s^2", 3),
    value_field("pos_yaw_rad", "last accepted position setpoint: yaw about z up (NaN: none)", "rad"),
    value_field("pos_yaw_rate_radps", "last accepted position setpoint: yaw rate (NaN: none)", "rad/s"),
    value_field("pos_body_frame", "1: the position setpoint is in the heading frame (BODY_NED), 0: in W"),
    value_field("pos_age_s", "simulated time since that position setpoint arrived (NaN: never)", "s"),
    value_field("att_q_WB", "last accepted attitude setpoint [w, x, y, z] (NaN: none)", "", 4),
    value_field("att_omega_B_radps", "last accepted attitude setpoint: body rates (NaN where ignored)", "rad/s", 3),
    value_field("att_thrust_B", "last accepted attitude setpoint: body force, -1..1 of 2 m g (NaN: none)", "", 3),
    value_field("att_age_s", "simulated time since that attitude setpoint arrived (NaN: never)", "s"),
)
_REFERENCE = (
    state_field("reference.p_W_m", "desired position p_d, W"),
    state_field("reference.v_W_mps", "its first derivative"),
    state_field("reference.a_W_mps2", "its second derivative"),
    state_field("reference.j_W_mps3", "its third derivative (the law runs at the jerk level)"),
    state_field("reference.R_WD", "desired attitude R_d, desired frame D to W", unit=""),
    state_field("reference.omega_D_radps", "desired angular velocity, D"),
    state_field("reference.omega_dot_D_radps2", "its first derivative"),
    state_field("reference.omega_ddot_D_radps3", "its second derivative"),
)
_CONTROLLER = (
    state_field("control.w", "dynamic extension w: signed squared rotor speeds, eq (13)", unit="rad^2/s^2"),
    state_field("control.w_dot", "its derivative, the law's output, eq (13)", unit="rad^2/s^3"),
    state_field("control.tilt_rate_radps", "commanded tilt rates w_alpha, eq (13)"),
    state_field("control.alpha_rad", "commanded tilt angles (integrated tilt rates)"),
    state_field("control.H", "null-space cost H(w), eq (18) (0 when the law is not running)", unit=""),
    state_field("control.sigma_min_A", "smallest singular value of the decoupling matrix A, eq (11)", unit=""),
    state_field("control.e_p_W_m", "position tracking error p_d - p, W"),
    state_field("control.e_R_rad", "orientation tracking error e_R, eq (16)"),
    state_field("control.allocation", "allocation: 0 exact, 1 inputs at a limit, 2 demand out of reach", unit=""),
    state_field("control.at_limit", "1 where an input (w_dot 1-4, tilt rates 1-4) is at its limit", unit=""),
    state_field("control.unmet_jerk_W_mps3", "the part of the jerk demand the actuators could not deliver, W"),
    state_field("control.unmet_omega_ddot_B_radps3", "the part of the angular-jerk demand not delivered, B"),
    state_field("control.rotor_locked", "1 where a rotor has failed and the law holds it", unit=""),
    state_field("control.tilt_locked", "1 where a tilt servo is stuck and the law holds it", unit=""),
)
_ACTUATORS = (
    state_field("outputs.outputs_us", "the 8 outputs: 1-4 ESCs, 5-8 tilt servos (pulse widths)"),
    state_field("outputs.saturated", "1 where the command was beyond the output's range", unit=""),
    state_field("outputs.rotor_speed_radps", "signed rotor speeds that outputs 1-4 stand for",
                name="out_rotor_speed_radps"),
    state_field("outputs.tilt_rad", "tilt angles that outputs 5-8 stand for", name="out_tilt_rad"),
    state_field("esc.speed_radps", "rotor speeds the ESCs reached", name="rotor_speed_radps"),
    state_field("servo.tilt_rad", "tilt angles the servos reached"),
)
#: The vehicle's counters (Vehicle.counters) on the status topic, after its six states.
STATUS_COUNTERS: tuple[str, ...] = ("ticks", "saturations", "refusals", "late_ticks", "overruns", "failsafes",
                                    "allocation_bounded", "allocation_unreachable")
_STATUS = (
    value_field("armed", "1 armed, 0 disarmed"),
    value_field("mode", "flight mode: index in FLIGHT_MODES"),
    value_field("landed_state", "index in LANDED_STATES (MAV_LANDED_STATE numbers)"),
    value_field("phase", "what drives the rotors: index in PHASES"),
    value_field("failsafe", "1 while a failsafe is active"),
    value_field("prearm_ok", "1 if the pre-arm checks pass (or the vehicle is armed)"),
    *(value_field(name, f"counter: {name.replace('_', ' ')} (Vehicle.counters)") for name in STATUS_COUNTERS),
)
_NAVIGATOR = (
    state_field("navigator.home_p_W_m", "home position, W"),
    state_field("navigator.failsafe_cause", "the acting failsafe's cause: index in FAILSAFE_CAUSES", unit=""),
    state_field("navigator.failsafe_action", "its action: index in FAILSAFE_ACTIONS", unit=""),
    state_field("battery.voltage_V", "battery voltage at the terminals", unit="V"),
    state_field("battery.current_A", "battery current (-1: PX4 SITL's battery, no current sensor)", unit="A"),
    state_field("battery.remaining", "battery remaining, 0..1", unit=""),
    state_field("battery.warning", "battery warning: 0 none, 1 low, 2 critical, 3 emergency", unit=""),
)
#: The MAVLink bridge's counters (gcs_bridge.core.STAT_KEYS) on the link topic.
LINK_MAVLINK_STATS: tuple[str, ...] = (
    "rx_datagrams", "rx_bytes", "rx_messages", "tx_datagrams", "tx_bytes", "tx_errors",
    "bad_crc", "bad_prefix", "malformed", "truncated", "unknown_message", "wrong_target", "own_echo", "ignored",
    "unsigned_refused", "bad_signature", "refused_commands", "refused_setpoints", "refused_params",
    "flood_dropped", "statustext_suppressed", "gcs_lost", "peers_evicted", "commands", "setpoints",
    "internal_errors", "refused_mission",
)
_LINK = (
    *(value_field(name, f"MAVLink: {name.replace('_', ' ')} (NaN: no MAVLink link)") for name in LINK_MAVLINK_STATS),
    value_field("zn_samples", "zenoh: samples this vehicle has put, all topics"),
    value_field("zn_errors", "zenoh: puts that raised (the sample is lost)"),
)

# Topic ids are never reused: 2 was "estimate" (version 1).
TOPICS: tuple[Topic, ...] = (
    Topic(1, "truth", "the simulated world: the plant's state and the propellers' motion driving it", _TRUTH),
    Topic(10, "estimate", "what the law flies on (the estimator's output, or the truth: SIM_EST_TRUTH), and the "
          "estimator's status", _ESTIMATE),
    Topic(3, "setpoint", "what the vehicle was asked to do: the generator's target and the last setpoints",
          _SETPOINT),
    Topic(4, "reference", "the reference the law tracks, with its derivatives, eqs (15)-(17)", _REFERENCE),
    Topic(5, "controller", "the law's internals", _CONTROLLER),
    Topic(6, "actuators", "the 8 outputs, what they stand for, and what the actuators did", _ACTUATORS),
    Topic(7, "status", "mode, arming, phase, failsafe and the vehicle's counters", _STATUS),
    Topic(8, "events", "arming, mode changes, refusals with reasons, failsafes, faults (one per event)"),
    Topic(9, "link", "link statistics: MAVLink counters and the publisher's own", _LINK),
    Topic(11, "navigator", "home, the acting failsafe and the battery", _NAVIGATOR),
)
TOPICS_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
TOPICS_BY_ID: dict[int, Topic] = {t.id: t for t in TOPICS}
EVENTS = TOPICS_BY_NAME["events"]
#: Enumerations inside float fields: (topic, field) -> the names of the codes.
ENUM_FIELDS: dict[tuple[str, str], tuple[str, ...]] = {
    ("status", "mode"): FLIGHT_MODES, ("status", "landed_state"): LANDED_STATES, ("status", "phase"): PHASES,
    ("navigator", "failsafe_cause"): FAILSAFE_CAUSES, ("navigator", "failsafe_action"): FAILSAFE_ACTIONS}

_MODE_CODE = {FlightMode(name): i for i, name in enumerate(FLIGHT_MODES)}
_PHASE_CODE = {Phase(name): i for i, name in enumerate(PHASES)}
EVENT_CODE = {EventKind(name): i for i, name in enumerate(EVENT_KINDS)}


def mode_code(mode: FlightMode) -> int:
    return _MODE_CODE[mode]


def phase_code(phase: Phase) -> int:
    return _PHASE_CODE[phase]


def landed_state_code(state: LandedState) -> int:
    return LANDED_STATES.index(state.name)


def key_expr(system_id: int, topic: str) -> str:
    """'tiltquad/<system id>/<topic>'."""
    return f"{KEY_ROOT}/{system_id}/{topic}"


def selector(system_id: int | None = None) -> str:
    """The key expression of every topic of one vehicle, or of every vehicle (None)."""
    return f"{KEY_ROOT}/**" if system_id is None else f"{KEY_ROOT}/{system_id}/**"


def parse_key(key: str) -> tuple[int, str]:
    """(system id, topic name) of a key expression made by key_expr; SchemaError otherwise."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != KEY_ROOT or not parts[1].isdigit() or parts[2] not in TOPICS_BY_NAME:
        raise SchemaError(f"not a tiltquad key expression: {key!r}")
    return int(parts[1]), parts[2]
