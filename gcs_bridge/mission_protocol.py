"""The MAVLink mission microservice, sans I/O: uploads, downloads, clears and the current item of
the vehicle's plans (firmware_sim.mission.Plans), as PX4's MavlinkMissionManager does them.

One MissionProtocol per link (PX4 runs one manager per MAVLink instance); they share the plans
and the rule that one upload runs at a time over all links (UploadLock). handle() takes a
message, who sent it and the link clock, and returns what to send: Outputs, each a message or a
STATUSTEXT, to the sender or to the whole link. poll() re-requests a lost item RETRY_US after the
last request, gives a transfer up TIMEOUT_US after the partner's last word ("Operation
timeout"), sends MISSION_CURRENT every CURRENT_INTERVAL_US of simulated time and at once when
the current item changes, and MISSION_ITEM_REACHED when the navigator reports an item reached,
again with the next REACHED_REPEATS MISSION_CURRENTs.

The texts are PX4's (without the trailing TAB that makes QGroundControl drop them), with the
reason appended where the vehicle has one. Every refusal is counted (refused_mission); messages
for another system or component are ignored and counted (wrong_target).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field
from typing import Callable

from firmware_sim.api import Severity
from firmware_sim.mission import PlanError, PlanItem, PlanKind, PlanResult, Plans, check_item
from gcs_bridge.codec import MissionAck, MissionCount, MissionCurrent, mavlink
from gcs_bridge.links import Address
from gcs_bridge.mission_items import is_item_int, item_from_mavlink, mavlink_item
from gcs_bridge.modes import Px4AutoSubMode, Px4MainMode, split_custom_mode

log = logging.getLogger(__name__)
M = mavlink

#: PX4's MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT: an item not received this long after its request
#: is requested again [us, link clock].
RETRY_US = 250_000
#: PX4's MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT: a transfer whose partner says nothing for this
#: long is given up [us, link clock].
TIMEOUT_US = 5_000_000
#: MISSION_CURRENT's rate on every link, 1 Hz [us, simulated].
CURRENT_INTERVAL_US = 1_000_000
#: MISSION_ITEM_REACHED goes out when an item is reached and with this many MISSION_CURRENTs after.
REACHED_REPEATS = 10
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_MISSIONPLANNER = 190
MAV_MISSION_TYPE_ALL = 255
#: MISSION_CURRENT.total without a mission.
NO_MISSION_TOTAL = 0xFFFF
_ANOTHER_UPLOAD = "Mission upload refused: another upload is in progress"
#: The AUTO modes PX4 counts as flying the mission (update_mission_state).
_MISSION_SUB_MODES = (Px4AutoSubMode.MISSION, Px4AutoSubMode.TAKEOFF, Px4AutoSubMode.LAND)


class Transfer(enum.Enum):
    """What a link's mission protocol is doing (PX4's MAVLINK_WPM_STATE_*)."""

    IDLE = "idle"
    RECEIVING = "receiving"      # an upload (GETLIST)
    SENDING = "sending"          # a download (SENDLIST)


class MissionState(enum.IntEnum):
    """MISSION_CURRENT.mission_state (MISSION_STATE; pymavlink 2.4.50 lacks the enum)."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


class MissionMode(enum.IntEnum):
    """MISSION_CURRENT.mission_mode."""

    UNKNOWN = 0
    IN_MISSION_MODE = 1      # AUTO.MISSION, AUTO.TAKEOFF or AUTO.LAND, as PX4 counts them
    SUSPENDED = 2


@dataclass(frozen=True)
class Sender:
    """Who sent a message: its MAVLink system and component, and where it came from."""

    system_id: int
    component_id: int
    address: Address = None

    def is_partner(self, partner: Sender | None) -> bool:
        """The transfer's partner: its ids, as PX4 checks them, and its address too, so that a second
        program with the same ids (another source port) cannot slip items into an upload."""
        return partner is not None and (self.system_id, self.component_id, self.address) == (
            partner.system_id, partner.component_id, partner.address)


@dataclass(frozen=True)
class Output:
    """What to send: a MAVLink message, or a STATUSTEXT; to one address, or the whole link (None)."""

    to: Address | None
    message: object | None = None
    text: str = ""
    severity: Severity = Severity.CRITICAL


@dataclass
class UploadLock:
    """One upload at a time over all links (PX4's _transfer_in_progress)."""

    holder: MissionProtocol | None = None


@dataclass
class _Progress:
    """What this link last said about the mission's progress."""

    current_seq: int = 0
    reached_seq: int = -1
    reached_repeats: int = REACHED_REPEATS
    next_current_us: int = 0
    state: MissionState = MissionState.UNKNOWN


@dataclass
class _Transfer:
    state: Transfer = Transfer.IDLE
    mission_type: int = 0                  # as the partner sent it (maybe no PlanKind)
    partner: Sender | None = None
    as_int: bool = True                    # MISSION_*_INT (PX4's _int_mode) or the float messages
    seq: int = 0                           # the next item to receive or to be asked for
    count: int = 0
    items: list[PlanItem] = field(default_factory=list)    # received, or the snapshot being sent
    current_seq: int | None = None         # the item the upload flagged current
    last_sent_us: int | None = None
    last_received_us: int | None = None
    accepted_id: int | None = None         # the last completed upload's plan id (its final ACK may be lost)


class MissionProtocol:
    """The mission microservice on one link."""

    def __init__(self, plans: Plans, lock: UploadLock, system_id: int, custom_mode: Callable[[], int],
                 count: Callable[[str], None]) -> None:
        """custom_mode: the vehicle's PX4 mode now (HEARTBEAT.custom_mode), for MISSION_CURRENT's
        mission_mode; count: adds one to a bridge statistic."""
        self._plans = plans
        self._lock = lock
        self._system_id = system_id
        self._custom_mode = custom_mode
        self._count = count
        self._t = _Transfer()
        self._progress = _Progress()
        self._handlers: dict[int, Callable[[object, Sender, int], list[Output]]] = {
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_count,
            M.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_item,
            M.MAVLINK_MSG_ID_MISSION_ITEM: self._on_item,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_request_list,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_request,
            M.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_request,
            M.MAVLINK_MSG_ID_MISSION_ACK: self._on_ack,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_clear_all,
            M.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_set_current,
        }

    MESSAGE_IDS = frozenset({
        M.MAVLINK_MSG_ID_MISSION_COUNT, M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM,
        M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST,
        M.MAVLINK_MSG_ID_MISSION_ACK, M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, M.MAVLINK_MSG_ID_MISSION_SET_CURRENT})

    @property
    def state(self) -> Transfer:
        return self._t.state

    # ----------------------------------------------------------------- the interface

    def handle(self, msg, sender: Sender, now_us: int) -> list[Output]:
        """One mission message (an id in MESSAGE_IDS) from `sender`; now_us on the link clock."""
        # PX4 takes mission messages addressed to its system and to the autopilot, the mission
        # planner or every component; not broadcasts to every system.
        if msg.target_system != self._system_id or msg.target_component not in (
                MAV_COMP_ID_AUTOPILOT1, MAV_COMP_ID_MISSIONPLANNER, 0):
            self._count("wrong_target")
            return []
        return self._handlers[msg.get_msgId()](msg, sender, now_us)

    def poll(self, now_us: int, time_us: int) -> list[Output]:
        """Retries and timeouts (now_us, link clock) and the progress messages (time_us, simulated)."""
        out = self._progress_messages(time_us)
        t = self._t
        if t.state is Transfer.IDLE:        # the usual poll
            return out
        if t.state is Transfer.RECEIVING and t.last_sent_us is not None and now_us - t.last_sent_us > RETRY_US:
            out.append(self._request(now_us))
        elif t.last_received_us is not None and now_us - t.last_received_us > TIMEOUT_US:
            self._refused()
            out.append(self._say("Operation timeout", t.partner))
            self._to_idle()
        return out

    # ----------------------------------------------------------------- upload

    def _on_count(self, msg, sender: Sender, now_us: int) -> list[Output]:
        t = self._t
        if t.state is Transfer.IDLE:
            t.last_received_us = now_us
            if self._lock.holder is not None:
                return self._refuse_ack(sender, PlanResult.ERROR, _ANOTHER_UPLOAD, msg.mission_type)
            kind = _kind(msg.mission_type)
            capacity = 0 if kind is None else self._plans.capacity(kind)
            t.partner, t.mission_type, t.accepted_id = sender, msg.mission_type, None
            self._progress.reached_repeats = REACHED_REPEATS     # a new upload stops the repeats, as on PX4
            if msg.count > capacity:
                return self._refuse_ack(sender, PlanResult.NO_SPACE,
                                        f"Mission upload refused: {msg.count} items, at most {capacity}")
            if msg.count == 0:
                if kind is not None:
                    self._plans.clear(kind)
                return [self._ack(sender, PlanResult.ACCEPTED)]
            self._lock.holder = self
            t.state, t.seq, t.count, t.items, t.current_seq = Transfer.RECEIVING, 0, msg.count, [], None
            return [self._request(now_us)]
        if t.state is Transfer.RECEIVING:
            t.last_received_us = now_us
            if not sender.is_partner(t.partner):
                return self._refuse_ack(sender, PlanResult.ERROR, _ANOTHER_UPLOAD)
            if t.seq == 0:
                return [self._request(now_us)]           # our request was lost: ask again
            return self._refuse_ack(sender, PlanResult.ERROR, "WPM: REJ. CMD: Busy")
        return self._refuse_ack(sender, PlanResult.ERROR, "WPM: IGN MISSION_COUNT: Busy")

    def _on_item(self, msg, sender: Sender, now_us: int) -> list[Output]:
        t = self._t
        t.as_int = is_item_int(msg)
        if not sender.is_partner(t.partner):
            self._refused()
            return [self._say("REJ. MIS ITEM: partner id mismatch", sender)]
        if msg.mission_type != t.mission_type:
            return self._refuse_ack(sender, PlanResult.ERROR,
                                    f"Mission item of type {msg.mission_type} in a transfer of type {t.mission_type}")
        if t.state is Transfer.IDLE:
            if t.accepted_id is not None and msg.seq == t.count - 1:
                return [self._ack(sender, PlanResult.ACCEPTED, t.accepted_id)]   # our final ACK was lost
            return self._refuse_ack(sender, PlanResult.ERROR, "IGN MISSION_ITEM: No transfer")
        if t.state is Transfer.SENDING:
            return self._refuse_ack(sender, PlanResult.ERROR, "IGN MISSION_ITEM: Busy")
        t.last_received_us = now_us
        if msg.seq != t.seq:
            return []        # a repeat or one ahead: PX4 ignores it, its re-request recovers
        kind = PlanKind(t.mission_type)
        try:
            item = item_from_mavlink(msg)
            check_item(kind, msg.seq, item)
        except PlanError as exc:
            self._to_idle()
            return self._refuse_ack(sender, exc.result, f"IGN MISSION_ITEM: Invalid item: {exc.reason}")
        t.items.append(item)
        if msg.current:
            t.current_seq = msg.seq
        t.seq += 1
        if t.seq < t.count:
            return [self._request(now_us)]
        try:
            self._plans.replace(kind, t.items, t.current_seq)
        except PlanError as exc:
            self._to_idle()
            return self._refuse_ack(sender, exc.result, f"Mission upload refused: {exc.reason}")
        t.accepted_id = self._plans.plan_id(kind)
        self._to_idle()
        log.info("%s upload: %d items from system %d", kind.name.lower(), t.count, sender.system_id)
        return [self._ack(sender, PlanResult.ACCEPTED, t.accepted_id)]

    def _request(self, now_us: int) -> Output:
        t = self._t
        t.last_sent_us = now_us
        cls = M.MAVLink_mission_request_int_message if t.as_int else M.MAVLink_mission_request_message
        assert t.partner is not None
        return Output(t.partner.address, cls(t.partner.system_id, t.partner.component_id, t.seq, t.mission_type))

    # ----------------------------------------------------------------- download

    def _on_request_list(self, msg, sender: Sender, now_us: int) -> list[Output]:
        t = self._t
        if t.state is Transfer.SENDING and t.seq == t.count:
            self._to_idle()      # all sent, the partner's ACK lost: done
        if t.state is Transfer.IDLE or (t.state is Transfer.SENDING and msg.mission_type == t.mission_type
                                        and sender.is_partner(t.partner)):
            kind = _kind(msg.mission_type)
            t.state, t.mission_type, t.partner, t.seq = Transfer.SENDING, msg.mission_type, sender, 0
            t.accepted_id = None
            t.items = [] if kind is None else list(self._plans.items(kind))
            t.count, t.last_received_us, t.last_sent_us = len(t.items), now_us, now_us
            plan_id = 0 if kind is None else self._plans.plan_id(kind)
            return [Output(sender.address, MissionCount(sender.system_id, sender.component_id, t.count,
                                                        msg.mission_type, plan_id))]
        self._refused()
        return [self._say("Mission download request ignored, already active", sender, Severity.INFO)]

    def _on_request(self, msg, sender: Sender, now_us: int) -> list[Output]:
        t = self._t
        t.as_int = is_item_int(msg)
        if not sender.is_partner(t.partner):
            self._refused()
            return [self._say("WPM: REJ. CMD: partner id mismatch", sender)]
        if t.state is Transfer.IDLE:
            return []        # PX4 ignores these quietly ("some OSDs have buggy mission protocol implementations")
        if t.state is Transfer.RECEIVING:
            self._refused()
            return [self._say("WPM: REJ. CMD: Busy", sender)]
        if msg.mission_type != t.mission_type:      # PX4 only warns in its console
            self._refused()
            return [self._say(f"Mission request of type {msg.mission_type} in a download of type {t.mission_type}",
                              sender)]
        t.last_received_us = now_us
        if msg.seq == t.seq and t.seq < t.count:
            t.seq += 1
        elif msg.seq != t.seq - 1:       # (the one before: a repeat, sent again)
            self._to_idle()
            return self._refuse_ack(sender, PlanResult.ERROR,
                                    f"WPM: REJ. CMD: Req. WP was unexpected: {msg.seq}, expecting {t.seq}")
        item = t.items[msg.seq]
        current = t.mission_type == PlanKind.MISSION and msg.seq == self._plans.current_seq
        t.last_sent_us = now_us
        return [Output(sender.address, mavlink_item(item, msg.seq, PlanKind(t.mission_type), t.as_int, current,
                                                    sender.system_id, sender.component_id))]

    def _on_ack(self, msg, sender: Sender, now_us: int) -> list[Output]:
        t = self._t
        if not sender.is_partner(t.partner):
            self._refused()
            return [self._say("REJ. WP CMD: partner id mismatch", sender)]
        if t.state is Transfer.SENDING and msg.mission_type == t.mission_type:
            t.last_received_us = now_us
            self._to_idle()          # whatever its result: the partner ends the download
        elif t.state is Transfer.RECEIVING:
            if msg.type == PlanResult.UNSUPPORTED:
                t.as_int = not t.as_int       # it speaks the other item messages: ask in those
                return [self._request(now_us)]
            if msg.type == PlanResult.OPERATION_CANCELLED:
                self._to_idle()
        return []

    # ----------------------------------------------------------------- clear and current

    def _on_clear_all(self, msg, sender: Sender, now_us: int) -> list[Output]:
        t = self._t
        if t.state is not Transfer.IDLE:
            self._refused()
            return [self._say("WPM: IGN CLEAR CMD: Busy", sender)]
        t.last_received_us = now_us
        t.mission_type = msg.mission_type
        kinds = list(PlanKind) if msg.mission_type == MAV_MISSION_TYPE_ALL else [_kind(msg.mission_type)]
        for kind in kinds:
            if kind is not None:
                self._plans.clear(kind)
        # PX4 acknowledges a clear of an unknown type too, having cleared nothing.
        return [self._ack(sender, PlanResult.ACCEPTED)]

    def _on_set_current(self, msg, sender: Sender, now_us: int) -> list[Output]:
        """No ACK, as on PX4: the answer is MISSION_CURRENT with the new item (sent by poll())."""
        if self._t.state is not Transfer.IDLE:
            self._refused()
            return [self._say("WPM: IGN WP CURR CMD: Busy", sender)]
        try:
            self._plans.set_current(msg.seq)
        except PlanError as exc:
            self._refused()
            return [self._say(f"WPM: WP CURR CMD: Not in list: {exc.reason}", sender)]
        return []

    # ----------------------------------------------------------------- progress

    def _progress_messages(self, time_us: int) -> list[Output]:
        plans, p = self._plans, self._progress
        if plans.current_seq == p.current_seq and plans.last_reached == p.reached_seq and time_us < p.next_current_us:
            return []                   # the usual poll (100 Hz per link): nothing changed, nothing due
        out: list[Output] = []
        count = plans.count(PlanKind.MISSION)
        changed = False
        if plans.current_seq != p.current_seq:
            p.current_seq, changed = plans.current_seq, True
            if count:
                out.append(Output(None, self._mission_current()))
        if plans.last_reached != p.reached_seq:
            p.reached_seq, p.reached_repeats, changed = plans.last_reached, 0, True
            if count and p.reached_seq >= 0:
                out.append(Output(None, M.MAVLink_mission_item_reached_message(p.reached_seq)))
        # As PX4's send(): the 1 Hz messages wait for a poll on which nothing changed.
        if not changed and time_us >= p.next_current_us:
            p.next_current_us = time_us + CURRENT_INTERVAL_US
            out.append(Output(None, self._mission_current()))
            if count and p.reached_seq >= 0 and p.reached_repeats < REACHED_REPEATS:
                p.reached_repeats += 1
                out.append(Output(None, M.MAVLink_mission_item_reached_message(p.reached_seq)))
        return out

    def _mission_current(self) -> MissionCurrent:
        plans, p = self._plans, self._progress
        count = plans.count(PlanKind.MISSION)
        main, sub = split_custom_mode(self._custom_mode())
        in_mission = main == Px4MainMode.AUTO and sub in _MISSION_SUB_MODES
        mode = MissionMode.IN_MISSION_MODE if in_mission else MissionMode.SUSPENDED
        # PX4's update_mission_state: the first that applies, else the state stays as it was.
        if count == 0 or not plans.valid:
            p.state = MissionState.NO_MISSION
        elif plans.finished:
            p.state = MissionState.COMPLETE
        elif mode is MissionMode.IN_MISSION_MODE:
            p.state = MissionState.ACTIVE
        elif plans.last_reached >= 0:
            p.state = MissionState.PAUSED
        elif plans.current_seq < 1:
            p.state = MissionState.NOT_STARTED
        return MissionCurrent(plans.current_seq, count if count else NO_MISSION_TOTAL, p.state, mode,
                              plans.plan_id(PlanKind.MISSION), plans.plan_id(PlanKind.FENCE),
                              plans.plan_id(PlanKind.RALLY))

    # ----------------------------------------------------------------- helpers

    def _to_idle(self) -> None:
        self._t.state = Transfer.IDLE
        if self._lock.holder is self:
            self._lock.holder = None

    def _ack(self, to: Sender, result: PlanResult, plan_id: int = 0) -> Output:
        return Output(to.address, MissionAck(to.system_id, to.component_id, int(result), self._t.mission_type,
                                             plan_id))

    def _refuse_ack(self, to: Sender, result: PlanResult, text: str, mission_type: int | None = None) -> list[Output]:
        """A MISSION_ACK with `result` and a STATUSTEXT saying why. Its mission_type is the
        transfer's (PX4 echoes that), unless given."""
        self._refused()
        mission_type = self._t.mission_type if mission_type is None else mission_type
        return [Output(to.address, MissionAck(to.system_id, to.component_id, int(result), mission_type, 0)),
                self._say(text, to)]

    def _say(self, text: str, to: Sender | None, severity: Severity = Severity.CRITICAL) -> Output:
        return Output(None if to is None else to.address, text=text, severity=severity)

    def _refused(self) -> None:
        self._count("refused_mission")


def _kind(mission_type: int) -> PlanKind | None:
    try:
        return PlanKind(mission_type)
    except ValueError:
        return None
