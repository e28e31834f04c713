"""The UDP adapter: one non-blocking socket per link, polled from a task of the loop by a hub
that a fleet's bridges share (one poll syscall for all their sockets; a lone bridge has its own).

Everything received is handed to the core between ticks, so every input takes effect at a
tick boundary (and a lockstep run stays deterministic for a given arrival order). A lockstep
run polls less often than every tick (`UdpHub.attach`'s poll_hz): the ticks between polls then run
in one call of the compiled kernel, and telemetry is still made on the tick it is due. What the
bridges make goes out at the end of the loop's step (`UdpHub.flush`): after every tick in real
time, once per run of ticks in lockstep, a link's frames in as few datagrams as hold them. Work
per poll is bounded: a link handles at most `max_datagrams_per_poll` datagrams and
`max_frames_per_poll` frames in them (a frame costs tens of microseconds to parse and handle,
and one datagram can hold thousands), the rest of a datagram past that is dropped. What arrived
beyond that waits in the link's backlog, in order, for the next polls: a burst of up to
`max_backlog` datagrams (a ground station's connect, a script's salvo of commands) loses
nothing. A flood does not fill memory: a poll reads at most max_datagrams_per_poll +
max_backlog datagrams, and what finds the backlog full (max_backlog datagrams, or
BACKLOG_BYTES) is dropped; the rest wait in the kernel. Links are served in the order their
sockets were added, whichever has a backlog. What is dropped is counted as flood_dropped (a
datagram, or the rest of one, each once). The loop never blocks on the network.

In real time the pacer waits for the next tick with `wait`, which answers the first
datagrams that arrive meanwhile at once (a COMMAND_ACK need not wait for the next tick, as
PX4's receiver thread does not), and then sleeps. Close to the next tick it answers only
what asks something of the links (a message interval, a requested message, parameters,
TIMESYNC), and what acts on the vehicle waits for the poll after the tick, in order; the
per-tick bound holds, doubled.
"""

from __future__ import annotations

import logging
import select
import socket
import time
from collections import deque
from typing import Sequence

from gcs_bridge.codec import datagrams_of
from gcs_bridge.core import BridgeCore

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 65535
RECEIVE_BUFFER_BYTES = 1 << 20
#: A link's reads per poll: datagrams, and frames in them. Ground stations send a message a
#: datagram, and their bursts stay well below either: MAVSDK's connect, a parameter download
#: (one request, then the missing ones, MAVProxy ten at a time) or a mission upload (an item
#: per request).
MAX_DATAGRAMS_PER_POLL = 16
MAX_FRAMES_PER_POLL = 64
#: Datagrams a link keeps for the next polls, and their bytes at most: past them, a flood is dropped.
MAX_BACKLOG = 256
BACKLOG_BYTES = RECEIVE_BUFFER_BYTES
#: Datagrams that arrive between ticks are answered in full at once only with this much of the
#: wait left (the pacer's wait ends 0.2 ms before the next tick's slot) [s]; with less, only
#: what asks something of the links.
EARLY_ANSWER_MIN_S = 0.0005


class UdpHub:
    """One poller over the sockets of any number of bridges (a fleet's, or one bridge's own).

    `attach(loop)` polls them from one task of the loop (a Vehicle, or a Fleet of them): one
    poll syscall for every socket, then the tick of each bridge that received something; and
    each bridge's vehicle wakes its bridge on the ticks it has something due (telemetry, the
    mission protocol's look, events). `wait` is the pacer's sleep, over every socket (select(),
    for its microseconds: descriptors below FD_SETSIZE, 1024, so fleets of a few hundred).
    """

    def __init__(self) -> None:
        self.bridges: list[UdpBridge] = []
        self._poller = select.poll()      # one cheap syscall per tick tells which sockets have data
        self._owner_of_fd: dict[int, tuple[UdpBridge, int]] = {}
        self._sockets: list[socket.socket] = []
        self._answered_early = False
        self._deferring: set[UdpBridge] = set()
        self._backlogged: set[tuple[UdpBridge, int]] = set()        # links with datagrams waiting
        self._rank: dict[tuple[UdpBridge, int], int] = {}           # a link's place in every poll's order
        self._next_rank = 0

    def add(self, bridge: UdpBridge) -> None:
        """Poll a bridge's sockets from now on (UdpBridge does it when made)."""
        self.bridges.append(bridge)
        for index, sock in enumerate(bridge.sockets):
            self._rank[(bridge, index)] = self._next_rank
            self._next_rank += 1
            self._poller.register(sock, select.POLLIN)
            self._owner_of_fd[sock.fileno()] = (bridge, index)
            self._sockets.append(sock)

    def remove(self, bridge: UdpBridge) -> None:
        """Stop polling a bridge's sockets (before they are closed)."""
        if bridge not in self.bridges:
            return
        self.bridges.remove(bridge)
        self._deferring.discard(bridge)
        self._backlogged = {(b, i) for b, i in self._backlogged if b is not bridge}
        self._rank = {link: rank for link, rank in self._rank.items() if link[0] is not bridge}
        for sock in bridge.sockets:
            self._poller.unregister(sock)
            del self._owner_of_fd[sock.fileno()]
            self._sockets.remove(sock)

    def attach(self, loop, poll_hz: int | None = None) -> None:
        """Poll poll_hz times a (simulated) second from a task of `loop` (a Vehicle or a Fleet),
        by default after every tick; each bridge also runs its tick after every tick on which its
        core has something to send (telemetry, events, parameters)."""
        loop.add_task(poll_hz or loop.tick_hz, self.poll)
        for bridge in self.bridges:
            bridge.core.vehicle.add_wakeup(bridge.core.next_due_us, bridge.service)
        loop.add_step_end(self.flush)

    def flush(self) -> None:
        """Send what every bridge queued (at the end of each step of the loop)."""
        for bridge in self.bridges:
            bridge.flush()

    def poll(self, time_us: int) -> None:
        """What waited since the last poll, then what has arrived; then the tick of each bridge
        that received something (the others' vehicles wake them when they have something due)."""
        self._answered_early = False
        touched = list(self._deferring)
        for bridge in touched:
            bridge.handle_deferred()
        self._deferring.clear()
        ready = [self._owner_of_fd[fd] for fd, _events in self._poller.poll(0)]     # in the order added
        if self._backlogged:
            ready = sorted(self._backlogged.union(ready), key=self._rank.__getitem__)
        for bridge, index in ready:
            self._receive(bridge, index)
            touched.append(bridge)
        for bridge in dict.fromkeys(touched):
            bridge.service(time_us)

    def wait(self, timeout_s: float) -> None:
        """Sleep up to timeout_s between ticks; if datagrams arrive (the first time since the
        last poll), receive and answer them at once and return early: all of them with
        EARLY_ANSWER_MIN_S or more of the wait left, with less only what asks something of the
        links (the rest waits for the next poll, in order), none once the wait is over. A
        setpoint that moves the reference costs a few hundred microseconds, and must not
        delay the next tick; a COMMAND_ACK for a message interval or a TIMESYNC costs tens."""
        if self._answered_early or not self._sockets:
            time.sleep(max(timeout_s, 0.0))
            return
        deadline_s = time.monotonic() + timeout_s
        readable, _, _ = select.select(self._sockets, [], [], max(timeout_s, 0.0))   # us resolution
        if not readable:
            return
        left_s = deadline_s - time.monotonic()
        if left_s < 0.0:            # the pacer's final busy-wait: the next poll answers
            return
        self._answered_early = True
        answered = []
        for sock in readable:
            bridge, index = self._owner_of_fd[sock.fileno()]
            self._receive(bridge, index, None if left_s >= EARLY_ANSWER_MIN_S else deadline_s, early=True)
            if bridge.core.deferring:
                self._deferring.add(bridge)
            answered.append(bridge)
        for bridge in dict.fromkeys(answered):
            bridge.flush()


    def _receive(self, bridge: UdpBridge, index: int, asks_until_s: float | None = None, early: bool = False) -> None:
        """bridge.receive(...), keeping the set of links with a backlog."""
        if bridge.receive(index, asks_until_s, early):
            self._backlogged.add((bridge, index))
        else:
            self._backlogged.discard((bridge, index))


class UdpBridge:
    """Sockets bound to `binds[i]` (host, port) for link i of `core`; port 0 picks a free port.
    They are polled by `hub` (by default one of the bridge's own)."""

    def __init__(self, core: BridgeCore, binds: Sequence[tuple[str, int]], *, hub: UdpHub | None = None,
                 max_datagrams_per_poll: int = MAX_DATAGRAMS_PER_POLL, max_frames_per_poll: int = MAX_FRAMES_PER_POLL,
                 max_backlog: int = MAX_BACKLOG) -> None:
        if len(binds) != len(core.links):
            raise ValueError(f"{len(core.links)} links need {len(core.links)} addresses, got {len(binds)}")
        if max_backlog < max_datagrams_per_poll:
            raise ValueError(f"a backlog of {max_backlog} datagrams cannot hold a poll's {max_datagrams_per_poll}")
        self.core = core
        self.hub = UdpHub() if hub is None else hub
        self._max_datagrams = max_datagrams_per_poll
        self._max_frames = max_frames_per_poll
        self._max_backlog = max_backlog
        self.sockets: list[socket.socket] = []
        try:
            for host, port in binds:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
                sock.setblocking(False)
                self.sockets.append(sock)
                sock.bind((host, port))
        except OSError:
            self.close()
            raise
        self._backlogs: list[deque[tuple[bytes, tuple[str, int]]]] = [deque() for _ in self.sockets]
        self._backlog_bytes = [0] * len(self.sockets)
        self.hub.add(self)

    @property
    def stats(self) -> dict[str, int]:
        """The link statistics (see BridgeCore.stats)."""
        return self.core.stats

    @property
    def local_addresses(self) -> list[tuple[str, int]]:
        """(host, port) each link listens and sends on."""
        return [s.getsockname()[:2] for s in self.sockets]

    def attach(self, vehicle, poll_hz: int | None = None) -> None:
        """A bridge alone in its hub: poll it from `vehicle` (see UdpHub.attach)."""
        if self.hub.bridges != [self]:
            raise ValueError("this bridge shares its hub: attach the hub to the loop that ticks its vehicles")
        self.hub.attach(vehicle, poll_hz)

    def wait(self, timeout_s: float) -> None:
        """The hub's wait (UdpHub.wait): the pacer's sleep, answering what arrives meanwhile."""
        self.hub.wait(timeout_s)

    def handle_deferred(self) -> None:
        """What the core kept back from a wait, now (a bug must not stop the vehicle)."""
        try:
            self.core.handle_deferred()
        except Exception:       # a bug must not stop the vehicle: log it, count it, fly on
            log.exception("bridge failed on a message kept back from the wait")
            self.core.count("internal_errors")

    def service(self, time_us: int) -> None:
        """Let the core run its tick; what it produced goes out at the step's end (flush)."""
        try:
            self.core.tick(time_us)
        except Exception:
            log.exception("bridge tick failed")
            self.core.count("internal_errors")

    def flush(self) -> None:
        """Send what the core queued, each link's in its order. A link's consecutive batches to
        the same destinations share datagrams (whole frames, up to TX_DATAGRAM_BYTES each): in
        lockstep, a run of ticks' telemetry then takes a few system calls instead of one per tick."""
        runs: dict[int, list[tuple[list, list[bytes]]]] = {}      # link -> (destinations, datagrams)
        for index, destinations, datagrams in self.core.take_outgoing():
            link_runs = runs.setdefault(index, [])
            if link_runs and link_runs[-1][0] == destinations:
                link_runs[-1][1].extend(datagrams)
            else:
                link_runs.append((destinations, list(datagrams)))
        for index, link_runs in runs.items():
            sock = self.sockets[index]
            for destinations, datagrams in link_runs:
                datagrams = datagrams_of(datagrams)
                self.core.count("tx_datagrams", len(datagrams))
                self.core.count("tx_bytes", sum(map(len, datagrams)))
                for address in destinations:
                    for datagram in datagrams:
                        try:
                            sock.sendto(datagram, address)
                        except OSError:     # full buffer, unreachable host, refused port: drop, count
                            self.core.count("tx_errors")

    def close(self) -> None:
        self.hub.remove(self)
        for sock in self.sockets:
            sock.close()
        self.sockets = []
        self.core.close()

    def __enter__(self) -> "UdpBridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def receive(self, index: int, asks_until_s: float | None = None, early: bool = False) -> bool:
        """Read link `index`'s socket into its backlog, then hand the core up to max_datagrams of
        it holding up to max_frames; whether some still wait. early (the wait's answer between
        ticks): read no more than it hands over, the rest waits in the kernel. asks_until_s [s,
        time.monotonic]: only what asks something of the links is answered, and no datagram is
        read after that time or once the core keeps one back; nothing while a backlog waits (it
        goes first, at the poll)."""
        backlog = self._backlogs[index]
        if asks_until_s is not None:
            if not backlog:
                self._answer_asks(index, asks_until_s)
            return bool(backlog)
        self._read_backlog(index, self._max_datagrams if early else self._max_datagrams + self._max_backlog)
        frames_left = self._max_frames
        for _ in range(min(self._max_datagrams, len(backlog))):
            data, address = backlog.popleft()
            self._backlog_bytes[index] -= len(data)
            frames_left -= self._hand_over(index, data, address, False, frames_left)
            if frames_left <= 0:
                break
        return bool(backlog)

    def _read_backlog(self, index: int, most: int) -> None:
        """What the socket holds, up to `most` datagrams, onto the backlog; what finds it full is
        dropped (counted once a poll)."""
        sock, backlog = self.sockets[index], self._backlogs[index]
        dropped = 0
        for _ in range(most):
            try:
                data, address = sock.recvfrom(MAX_DATAGRAM_BYTES)
            except BlockingIOError:
                break
            except OSError:     # e.g. an ICMP error reported on the socket
                continue
            if len(backlog) >= self._max_backlog or self._backlog_bytes[index] + len(data) > BACKLOG_BYTES:
                dropped += 1
                continue
            backlog.append((data, address[:2]))
            self._backlog_bytes[index] += len(data)
        if dropped:
            self.core.flooded(index, dropped)

    def _answer_asks(self, index: int, asks_until_s: float) -> None:
        """Up to max_datagrams straight from the socket, answered while they only ask something
        of the links and there is time (receive's asks_until_s)."""
        sock = self.sockets[index]
        frames_left = self._max_frames
        for _ in range(self._max_datagrams):
            if self.core.deferring or time.monotonic() >= asks_until_s:
                return
            try:
                data, address = sock.recvfrom(MAX_DATAGRAM_BYTES)
            except BlockingIOError:
                return
            except OSError:
                continue
            frames_left -= self._hand_over(index, data, address[:2], True, frames_left)
            if frames_left <= 0:
                return

    def _hand_over(self, index: int, data: bytes, address: tuple[str, int], asks_only: bool, frames_left: int) -> int:
        """One datagram to the core (a bug must not stop the vehicle); the frames it took."""
        try:
            return self.core.receive(index, data, address, asks_only, frames_left)
        except Exception:
            log.exception("bridge failed on a datagram from %s", address)
            self.core.count("internal_errors")
            return 0
