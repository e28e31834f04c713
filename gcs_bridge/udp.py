"""The UDP adapter: one non-blocking socket per link, polled from a vehicle task.

Everything received is handed to the core between ticks, so every input takes effect at a
tick boundary (and a lockstep run stays deterministic for a given arrival order). A lockstep
run polls less often than every tick (`attach`'s poll_hz): the ticks between polls then run
in one call of the compiled kernel, and telemetry still goes out on the tick it is due. Work
per poll is bounded: after `max_datagrams_per_poll` datagrams on a link, up to
`max_drain_per_poll` more are read and dropped (counted as flood_dropped); the rest wait
in the kernel. The loop never blocks on the network.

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
from typing import Sequence

from gcs_bridge.core import BridgeCore

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 65535
RECEIVE_BUFFER_BYTES = 1 << 20
#: Datagrams that arrive between ticks are answered in full at once only with this much of the
#: wait left (the pacer's wait ends 0.2 ms before the next tick's slot) [s]; with less, only
#: what asks something of the links.
EARLY_ANSWER_MIN_S = 0.0005


class UdpBridge:
    """Sockets bound to `binds[i]` (host, port) for link i of `core`; port 0 picks a free port."""

    def __init__(self, core: BridgeCore, binds: Sequence[tuple[str, int]], *, max_datagrams_per_poll: int = 16,
                 max_drain_per_poll: int = 256) -> None:
        if len(binds) != len(core.links):
            raise ValueError(f"{len(core.links)} links need {len(core.links)} addresses, got {len(binds)}")
        self.core = core
        self._max_datagrams = max_datagrams_per_poll
        self._max_drain = max_drain_per_poll
        self._sockets: list[socket.socket] = []
        self._poller = select.poll()      # one cheap syscall per tick tells which sockets have data
        self._index_of_fd: dict[int, int] = {}
        self._answered_early = False
        try:
            for host, port in binds:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
                sock.setblocking(False)
                self._sockets.append(sock)
                sock.bind((host, port))
                self._poller.register(sock, select.POLLIN)
                self._index_of_fd[sock.fileno()] = len(self._sockets) - 1
        except OSError:
            self.close()
            raise

    @property
    def stats(self) -> dict[str, int]:
        """The link statistics (see BridgeCore.stats)."""
        return self.core.stats

    @property
    def local_addresses(self) -> list[tuple[str, int]]:
        """(host, port) each link listens and sends on."""
        return [s.getsockname()[:2] for s in self._sockets]

    def attach(self, vehicle, poll_hz: int | None = None) -> None:
        """Poll poll_hz times a (simulated) second, by default after every tick, and after
        every tick on which the core has something to send (telemetry, events, parameters)."""
        vehicle.add_task(poll_hz or vehicle.tick_hz, self.poll)
        vehicle.add_wakeup(self.core.next_due_us, self.poll)

    def poll(self, time_us: int) -> None:
        """Receive what has arrived, let the core run its tick, send what it produced."""
        self._answered_early = False
        try:
            self.core.handle_deferred()
        except Exception:       # a bug must not stop the vehicle: log it, count it, fly on
            log.exception("bridge failed on a message kept back from the wait")
            self.core.count("internal_errors")
        for fd, _events in self._poller.poll(0):
            index = self._index_of_fd[fd]
            self._receive(index, self._sockets[index])
        try:
            self.core.tick(time_us)
        except Exception:
            log.exception("bridge tick failed")
            self.core.count("internal_errors")
        self.flush()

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
        for sock in readable:
            self._receive(self._index_of_fd[sock.fileno()], sock,
                          None if left_s >= EARLY_ANSWER_MIN_S else deadline_s)
        self.flush()

    def flush(self) -> None:
        for index, destinations, datagrams in self.core.take_outgoing():
            sock = self._sockets[index]
            for address in destinations:
                for datagram in datagrams:
                    try:
                        sock.sendto(datagram, address)
                    except OSError:     # full buffer, unreachable host, refused port: drop, count
                        self.core.count("tx_errors")

    def close(self) -> None:
        for sock in self._sockets:
            if sock.fileno() in self._index_of_fd:
                self._poller.unregister(sock)
            sock.close()
        self._sockets = []
        self._index_of_fd = {}

    def __enter__(self) -> "UdpBridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _receive(self, index: int, sock: socket.socket, asks_until_s: float | None = None) -> None:
        """Read and hand to the core up to max_datagrams, then drain a flood. asks_until_s [s,
        time.monotonic]: only what asks something of the links is answered, and no datagram is
        read after that time or once the core keeps one back; no drain (the poll's)."""
        for _ in range(self._max_datagrams):
            if asks_until_s is not None and (self.core.deferring or time.monotonic() >= asks_until_s):
                return
            try:
                data, address = sock.recvfrom(MAX_DATAGRAM_BYTES)
            except BlockingIOError:
                return
            except OSError:     # e.g. an ICMP error reported on the socket
                continue
            try:
                self.core.receive(index, data, address[:2], asks_until_s is not None)
            except Exception:
                log.exception("bridge failed on a datagram from %s", address)
                self.core.count("internal_errors")
        if asks_until_s is not None:
            return
        dropped = 0
        for _ in range(self._max_drain):
            try:
                sock.recvfrom(MAX_DATAGRAM_BYTES)
            except BlockingIOError:
                break
            except OSError:
                continue
            dropped += 1
        if dropped:
            self.core.count("flood_dropped", dropped)
            self.core.notice(f"{self.core.links[index].name} link flooded: dropping datagrams")
