"""The failsafes, as PX4's commander runs them (commander/failsafe/: failsafe.cpp maps the
parameters to actions, framework.cpp orders and delays them), for the navigator.

Triggers, each acting when it starts (and again only after it ended):
- offboard setpoints older than COM_OF_LOSS_T in OFFBOARD: COM_OBL_RC_ACT, at once (PX4's mode
  fallback). Position/Altitude/Stabilized need sticks: without them the vehicle holds (PX4 SITL
  would take NAV_RCL_ACT, Return: see docs/px4_behaviour.md);
- the GCS connection lost (no GCS heartbeat for COM_DL_LOSS_T after the 2.5 s PX4 counts one
  as present): NAV_DLL_ACT, unless the mode is excepted (COM_DLL_EXCEPT) or AUTO.LAND;
- manual control lost (no input for COM_RC_LOSS_T, having had one since arming): NAV_RCL_ACT,
  unless excepted (COM_RCL_EXCEPT) or COM_RC_IN_MODE is 4;
- the geofence breached in the air (firmware_sim.geofence; with GF_PREDICT, where the reference
  would stop if it braked now, as Hold brakes it): GF_ACTION;
- the battery's warning worse than at arming: COM_LOW_BAT_ACT.
The worst action active wins (api.FailsafeAction's order). Return and Land hold for COM_FAIL_ACT_T
first ("Failsafe activated: entering Hold for 5 seconds"), but after offboard loss; Hold, Disarm
and Terminate act at once. A mode picked by anyone else (the pilot, a command, the commander) ends
the failsafe, as PX4's user takeover, and so does disarming; Terminate never ends. In RTL a Return,
in a landing a Return or Land, only warns. Terminate is the commander's flight termination (the
motors off until a reboot). A crash, a flight termination and an actuator failure's action
(COM_ACT_FAIL_ACT, a landing without two rotors) come first: while one decides, every failsafe here
only warns, and a delayed action is dropped.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from firmware_sim.api import FailsafeAction, FailsafeCause, EventKind, FlightMode, Severity
from firmware_sim.battery import WARNING_CRITICAL, WARNING_EMERGENCY, WARNING_LOW, WARNING_NONE
from firmware_sim.geofence import Breach
from firmware_sim.records import field_view
from firmware_sim.sensors import GPS_FIX_3D

if TYPE_CHECKING:
    from firmware_sim.navigator import Navigator

#: PX4 counts a GCS as present this long after its last heartbeat (telemetry_status HEARTBEAT_TIMEOUT_US).
GCS_PRESENT_US = 2_500_000
A = FailsafeAction
#: NAV_DLL_ACT and NAV_RCL_ACT (fromNavDllOrRclActParam); 4 is unused.
_LINK_LOSS_ACTION = {0: A.NONE, 1: A.HOLD, 2: A.RTL, 3: A.LAND, 5: A.TERMINATE, 6: A.DISARM}
#: COM_OBL_RC_ACT (fromOffboardLossActParam); Stabilized flies as Altitude here.
_OFFBOARD_LOSS_ACTION = {0: A.POSITION, 1: A.ALTITUDE, 2: A.ALTITUDE, 3: A.RTL, 4: A.LAND, 5: A.HOLD,
                         6: A.TERMINATE, 7: A.DISARM}
#: GF_ACTION (fromGfActParam).
_GEOFENCE_ACTION = {0: A.NONE, 1: A.WARN, 2: A.HOLD, 3: A.RTL, 4: A.TERMINATE, 5: A.LAND}
#: COM_LOW_BAT_ACT at critical and emergency (fromBatteryWarningActParam; low only warns).
_BATTERY_ACTION = {0: (A.WARN, A.WARN), 1: (A.RTL, A.RTL), 2: (A.LAND, A.LAND), 3: (A.RTL, A.LAND)}
_BATTERY_CAUSE = {WARNING_LOW: FailsafeCause.BATTERY_LOW, WARNING_CRITICAL: FailsafeCause.BATTERY_CRITICAL,
                  WARNING_EMERGENCY: FailsafeCause.BATTERY_EMERGENCY}
_LEVEL_OF = {cause: level for level, cause in _BATTERY_CAUSE.items()}
#: PX4's health texts of the battery warnings (checks/batteryCheck.cpp) and their severities.
_BATTERY_TEXT = {WARNING_LOW: ("Low battery", Severity.CRITICAL),
                 WARNING_CRITICAL: ("Critical battery", Severity.CRITICAL),
                 WARNING_EMERGENCY: ("Emergency battery level", Severity.EMERGENCY)}
#: The modes each action flies, and how PX4's user interface names it.
_MODE_OF = {A.POSITION: FlightMode.POSITION, A.ALTITUDE: FlightMode.ALTITUDE, A.HOLD: FlightMode.HOLD,
            A.RTL: FlightMode.RTL, A.LAND: FlightMode.LAND}
_NAME_OF = {A.WARN: "Warning", A.POSITION: "Position", A.ALTITUDE: "Altitude", A.HOLD: "Hold", A.RTL: "Return",
            A.LAND: "Land", A.DISARM: "Disarm", A.TERMINATE: "Terminate"}
_OFFBOARD_TEXT = {A.POSITION: "position control", A.ALTITUDE: "altitude control", A.HOLD: "holding position",
                  A.RTL: "returning to launch", A.LAND: "landing", A.DISARM: "disarming",
                  A.TERMINATE: "flight termination"}
#: COM_RCL_EXCEPT / COM_DLL_EXCEPT bits: 0 Mission, 1 auto modes, 2 Offboard.
_EXCEPT_BIT = {FlightMode.MISSION: 1, FlightMode.HOLD: 2, FlightMode.RTL: 2, FlightMode.LAND: 2,
               FlightMode.TAKEOFF: 2, FlightMode.ORBIT: 2, FlightMode.OFFBOARD: 4}
_CAUSE_CODE = {cause: i for i, cause in enumerate(FailsafeCause)}


class Failsafes:
    """The failsafe state of one vehicle: which triggers are on, what acts, and the Hold delay."""

    def __init__(self, navigator: Navigator) -> None:
        self._nav = navigator
        self._on: set[FailsafeCause] = set()              # triggers that have started and not ended
        self.cause = FailsafeCause.NONE                   # what the acting failsafe is for
        self.action = A.NONE
        self._mode: FlightMode | None = None              # the mode it set (another one: taken over)
        self._delayed: tuple[A, int] | None = None        # (action, when) after the Hold delay
        self._gcs_heartbeat_us: int | None = None
        self.gcs_lost = True                              # PX4: lost until the first heartbeat (no text)
        self._manual_since_arming = False
        self._manual_lost_us: int | None = None
        self._battery_at_arming = WARNING_NONE
        state = navigator.state
        self._battery_warning = field_view(state, "battery.warning")
        self._cause_code = field_view(state, "navigator.failsafe_cause")
        self._action_code = field_view(state, "navigator.failsafe_action")

    @property
    def active(self) -> bool:
        """Whether a failsafe acts (more than a warning): HEARTBEAT's system status is CRITICAL."""
        return self.action > A.WARN

    # ----------------------------------------------------------------- inputs

    def gcs_heartbeat(self, now_us: int) -> None:
        if self.gcs_lost and self._gcs_heartbeat_us is not None:
            self._nav.emit(EventKind.INFO, Severity.INFO, "GCS connection regained")
        self.gcs_lost = False
        self._gcs_heartbeat_us = now_us

    def on_arming(self) -> None:
        nav = self._nav
        self._battery_at_arming = int(nav.state["battery"]["warning"])
        self._manual_since_arming = nav.manual.sticks(nav.now_us) is not None
        self._clear()

    def on_disarm(self) -> None:
        if self.action is not A.TERMINATE:
            self._clear()

    def taken_over(self) -> None:
        """The user asked for a mode: what the failsafe does, and its delayed action, end (PX4's
        user takeover); a trigger still on acts again only once it has ended and started again."""
        if self.active and self.action is not A.TERMINATE:
            self._clear()

    def reboot(self) -> None:
        self._on.clear()
        self._clear()

    def prearm_check(self) -> str:
        """PX4's arming checks of what the failsafes watch."""
        nav = self._nav
        if nav.params["NAV_DLL_ACT"] > 0 and self.gcs_lost:
            return "Preflight Fail: No connection to the GCS"
        if nav.state["battery"]["warning"] >= WARNING_CRITICAL:
            return _BATTERY_TEXT[int(nav.state["battery"]["warning"])][0]
        breach = nav.breach(nav.position_W_m)
        if nav.params["GF_ACTION"] > 0 and breach is not Breach.NONE:
            return breach.value
        return ""

    # ----------------------------------------------------------------- the periodic check

    def step(self, now_us: int) -> None:
        nav = self._nav
        commander = nav.commander
        self._watch_gcs(now_us)
        if self.active and self.action is not A.TERMINATE and commander.mode is not self._mode:
            self._clear()                                 # taken over
        if commander.overrides_failsafes:
            self._delayed = None
        if self._delayed is not None and now_us >= self._delayed[1]:
            action, self._delayed = self._delayed[0], None
            self._act(action, now_us)
        if not commander.armed:
            return
        if (self.cause is FailsafeCause.OFFBOARD_LOSS and self.action in _MODE_OF and commander.mode is self._mode
                and commander.offboard.streaming(now_us)):
            # PX4's mode fallback ends with its condition: back in the OFFBOARD the user chose.
            self._on.discard(FailsafeCause.OFFBOARD_LOSS)
            self._clear()
            nav.emit(EventKind.INFO, Severity.INFO, "Offboard setpoints regained: back to Offboard")
            commander.set_mode(FlightMode.OFFBOARD)
        for cause, holds, action in self._conditions(now_us):
            if holds and cause not in self._on:
                self._on.add(cause)
                self._start(cause, action, now_us)
            elif not holds:
                self._on.discard(cause)

    def write_state(self) -> None:
        self._cause_code[0], self._action_code[0] = _CAUSE_CODE[self.cause], int(self.action)

    # ----------------------------------------------------------------- internals

    def _conditions(self, now_us: int):
        """(cause, whether it holds, its action) of every trigger not ignored now. As PX4's
        CHECK_FAILSAFE, an ignored one (its action off, its mode excepted) is not looked at: it
        neither starts nor ends, so that one already acted on does not act again when it stops
        being ignored."""
        nav, p = self._nav, self._nav.params
        mode = nav.commander.mode
        if mode is FlightMode.OFFBOARD:
            action = _OFFBOARD_LOSS_ACTION[int(p["COM_OBL_RC_ACT"])]
            if action in (A.POSITION, A.ALTITUDE) and nav.manual.sticks(now_us) is None:
                action = A.HOLD
            yield FailsafeCause.OFFBOARD_LOSS, not nav.commander.offboard.streaming(now_us), action
        excepted = _EXCEPT_BIT.get(mode, 0)
        if p["NAV_DLL_ACT"] > 0 and not int(p["COM_DLL_EXCEPT"]) & excepted and mode is not FlightMode.LAND:
            yield (FailsafeCause.GCS_LOSS, self.gcs_lost and self._gcs_heartbeat_us is not None,
                   _LINK_LOSS_ACTION.get(int(p["NAV_DLL_ACT"]), A.NONE))
        manual_lost = self._manual_lost(now_us)
        if self._manual_since_arming and p["COM_RC_IN_MODE"] != 4 and not int(p["COM_RCL_EXCEPT"]) & excepted:
            yield FailsafeCause.MANUAL_CONTROL_LOSS, manual_lost, _LINK_LOSS_ACTION.get(int(p["NAV_RCL_ACT"]), A.NONE)
        if nav.flying and p["GF_ACTION"] > 0:
            breached = not nav.geofence.is_empty and nav.breach(self._checked_position()) is not Breach.NONE
            yield FailsafeCause.GEOFENCE, breached, _GEOFENCE_ACTION[int(p["GF_ACTION"])]
        warning = self._battery_warning.item()
        critical, emergency = _BATTERY_ACTION[int(p["COM_LOW_BAT_ACT"])]
        for level, action in ((WARNING_LOW, A.WARN), (WARNING_CRITICAL, critical), (WARNING_EMERGENCY, emergency)):
            yield _BATTERY_CAUSE[level], warning >= level > self._battery_at_arming, action

    def _checked_position(self):
        """Where the fence is checked: the estimate, or with GF_PREDICT where braking now would stop;
        with GF_SOURCE 1 the GPS receiver's last fix (the estimate while it has none)."""
        nav = self._nav
        if nav.params["GF_SOURCE"] == 1:
            gps = nav.state["sensors"]["gps"]
            if gps["fix_type"] >= GPS_FIX_3D:
                return gps["p_W_m"].copy()
        if not nav.params["GF_PREDICT"]:
            return nav.position_W_m
        return nav.commander.reference.stop_point(nav.now_us * 1e-6)

    def _manual_lost(self, now_us: int) -> bool:
        """Manual control lost, having been there since arming (PX4: _manual_control_lost_at_arming);
        says when it is lost and regained."""
        nav = self._nav
        present = nav.manual.sticks(now_us) is not None
        if present:
            self._manual_since_arming = True
            if self._manual_lost_us is not None:
                lost_s = (now_us - self._manual_lost_us) * 1e-6
                nav.emit(EventKind.INFO, Severity.INFO, f"Manual control regained after {lost_s:.1f} s")
                self._manual_lost_us = None
            return False
        if self._manual_since_arming and self._manual_lost_us is None:
            self._manual_lost_us = now_us
            nav.emit(EventKind.FAILSAFE, Severity.WARNING, "Manual control lost")
        return self._manual_since_arming

    def _watch_gcs(self, now_us: int) -> None:
        if self.gcs_lost or self._gcs_heartbeat_us is None:
            return
        if now_us - self._gcs_heartbeat_us > GCS_PRESENT_US + self._nav.params["COM_DL_LOSS_T"] * 1e6:
            self.gcs_lost = True
            self._nav.emit(EventKind.INFO, Severity.INFO, "Connection to ground station lost")

    def _start(self, cause: FailsafeCause, action: A, now_us: int) -> None:
        """A trigger started: say so, and act if it asks more than what acts now."""
        nav = self._nav
        if cause is FailsafeCause.GEOFENCE:
            nav.emit(EventKind.FAILSAFE, Severity.CRITICAL, nav.breach(self._checked_position()).value)
        elif cause in _LEVEL_OF:
            text, severity = _BATTERY_TEXT[_LEVEL_OF[cause]]
            nav.emit(EventKind.FAILSAFE, severity, text)
        if action <= self.action or action is A.NONE:
            return
        mode = nav.commander.mode
        if nav.commander.overrides_failsafes and action is not A.WARN:
            nav.emit(EventKind.FAILSAFE, Severity.WARNING, f"{cause.value}: no {_NAME_OF[action]}, the vehicle's "
                                                           "failure decides")
            return
        if action is A.WARN or (action is A.RTL and mode is FlightMode.RTL) or (
                action in (A.RTL, A.LAND) and (mode is FlightMode.LAND or nav.landing)):
            if action is not A.WARN:
                nav.emit(EventKind.FAILSAFE, Severity.WARNING, f"{cause.value}: already {_NAME_OF[action]}")
            return
        self.cause = cause
        if action is not A.TERMINATE:
            nav.count("failsafes")                        # the commander's terminate counts its own
        delay_s = nav.params["COM_FAIL_ACT_T"]
        if self._delayed is not None and action in (A.RTL, A.LAND):
            # Worse while holding: the same delay ends in the worse action.
            self._delayed = (action, self._delayed[1])
            nav.emit(EventKind.FAILSAFE, Severity.CRITICAL, f"Failsafe: {cause.value}: then {_NAME_OF[action]}")
        elif cause is FailsafeCause.OFFBOARD_LOSS:
            nav.emit(EventKind.FAILSAFE, Severity.CRITICAL, f"Offboard setpoints lost for "
                     f"{nav.params['COM_OF_LOSS_T']:g} s: {_OFFBOARD_TEXT[action]}")
            self._act(action, now_us)
        elif action in (A.RTL, A.LAND) and delay_s > 0.0 and nav.flying:
            nav.emit(EventKind.FAILSAFE, Severity.CRITICAL, f"Failsafe activated: entering Hold for {delay_s:g} "
                     f"seconds ({cause.value}: then {_NAME_OF[action]})")
            self._act(A.HOLD, now_us)
            self._delayed = (action, now_us + round(delay_s * 1e6))
        else:
            nav.emit(EventKind.FAILSAFE, Severity.CRITICAL,
                     f"Failsafe activated ({cause.value}: switching to {_NAME_OF[action]})")
            self._act(action, now_us)

    def _act(self, action: A, now_us: int) -> None:
        nav = self._nav
        commander = nav.commander
        self.action = action
        if action is A.TERMINATE:
            commander.terminate(self.cause.value)
        elif action is A.DISARM:
            commander.disarm(force=True)
        if action in (A.DISARM, A.TERMINATE):
            self._mode = commander.mode
            return
        mode = _MODE_OF[action]
        if mode in (FlightMode.POSITION, FlightMode.ALTITUDE) and nav.manual.sticks(now_us) is None:
            mode = FlightMode.HOLD
        if commander.mode is not mode:
            commander.set_mode(mode)
        self._mode = commander.mode

    def _clear(self) -> None:
        self.cause, self.action, self._mode, self._delayed = FailsafeCause.NONE, A.NONE, None, None
