"""The links of a bridge: one MAVLink channel each, its peers, and how frames share datagrams.

A link has its own sequence numbers and signing (its Codec), stream schedule and peers. Every
address that sends a valid message (with signing on, a signed one) becomes a peer: telemetry goes
to the link's default remote and all its peers, replies to the sender only. A ground station
(a system id) that has sent GCS heartbeats and stops, from every address it used, is reported
lost; a peer silent for PEER_TIMEOUT_US is dropped; at most MAX_PEERS_PER_LINK are kept, and
what was still queued for a peer goes with it. Parameter lists are sent one requester after
another, a value each, so that no list waits behind the others.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Hashable, Mapping

from gcs_bridge.codec import Codec
from gcs_bridge.telemetry import StreamScheduler

Address = Hashable

#: No GCS heartbeat from a peer that sent them for this long: the GCS is gone (logged).
GCS_HEARTBEAT_LOSS_US = 5_000_000
#: A peer silent this long gets no more telemetry (the default remote always does).
PEER_TIMEOUT_US = 60_000_000
#: At most this many peers per link; a new one evicts the longest silent.
MAX_PEERS_PER_LINK = 8


@dataclass(frozen=True)
class LinkConfig:
    """One MAVLink channel: its name, default stream rates [Hz], default remote, and the phase of
    its streams [us] (see StreamScheduler)."""

    name: str
    rates_hz: Mapping[int, float]
    default_remote: Address | None = None
    phase_us: int = 0


@dataclass
class Peer:
    address: Address
    last_rx_us: int                     # on the link clock
    system_id: int = 0
    component_id: int = 0
    heartbeat_us: int | None = None     # the last GCS heartbeat
    lost: bool = False


class Link:
    """State of one channel: codec, stream schedule, peers and pending parameter values."""

    def __init__(self, index: int, config: LinkConfig, system_id: int, tick_us: int) -> None:
        self.index = index
        self.name = config.name
        self.codec = Codec(system_id)
        self.scheduler = StreamScheduler(config.rates_hz, tick_us, config.phase_us)
        self.default_remote = config.default_remote
        self.peers: dict[Address, Peer] = {}
        self.param_queues: dict[Address, deque[int]] = {}   # to -> the parameter indices still to send

    def destinations(self) -> list[Address]:
        out = [] if self.default_remote is None else [self.default_remote]
        out += [a for a in self.peers if a != self.default_remote]
        return out

    def touch(self, address: Address, system_id: int, component_id: int, now_us: int) -> tuple[bool, bool]:
        """A message from `address`: (it is a new peer, which evicted the longest silent)."""
        peer = self.peers.get(address)
        new, evicted = peer is None, False
        if new:
            if len(self.peers) >= MAX_PEERS_PER_LINK:
                oldest = min(self.peers.values(), key=lambda p: p.last_rx_us)
                del self.peers[oldest.address]
                self.forget_params_for(oldest.address)
                evicted = True
            peer = self.peers[address] = Peer(address, now_us)
        peer.last_rx_us = now_us
        peer.system_id, peer.component_id = system_id, component_id
        return new, evicted

    def heard_gcs(self, peer: Peer, now_us: int) -> bool:
        """A GCS heartbeat from `peer`; whether its ground station had been reported lost."""
        peer.heartbeat_us = now_us
        was_lost = False
        for other in self.peers.values():
            if other.system_id == peer.system_id and other.heartbeat_us is not None:
                was_lost, other.lost = was_lost or other.lost, False
        return was_lost

    def check_liveness(self, now_us: int) -> tuple[list[Peer], list[Peer]]:
        """(a peer of each ground station whose GCS heartbeats stopped, from every address it used;
        peers silent too long, now dropped)."""
        newest_us: dict[int, int] = {}          # system id -> its newest GCS heartbeat, from any address
        for peer in self.peers.values():
            if peer.heartbeat_us is not None:
                newest_us[peer.system_id] = max(peer.heartbeat_us, newest_us.get(peer.system_id, peer.heartbeat_us))
        lost, dropped = [], []
        for peer in list(self.peers.values()):
            silent_us = None if peer.heartbeat_us is None else now_us - newest_us[peer.system_id]
            if silent_us is not None and not peer.lost and silent_us > GCS_HEARTBEAT_LOSS_US:
                if not any(p.lost for p in self.peers.values() if p.system_id == peer.system_id):
                    lost.append(peer)           # once a ground station, whichever addresses it used
                peer.lost = True
            if now_us - peer.last_rx_us > PEER_TIMEOUT_US:
                del self.peers[peer.address]
                self.forget_params_for(peer.address)
                dropped.append(peer)
        return lost, dropped

    def queue_params(self, address: Address, count: int) -> None:
        """The whole table (indices 0..count-1) to `address`, from the start. At most
        MAX_PEERS_PER_LINK lists wait: past that, one to an address that is no peer goes first (an
        unsigned request, answered with signing on), else the next to be served; a request of no
        peer's, when every list waiting is a peer's, is not taken."""
        queues = self.param_queues
        queues.pop(address, None)
        if len(queues) >= MAX_PEERS_PER_LINK:
            stranger = next((a for a in queues if a not in self.peers), None)
            if stranger is None and address not in self.peers:
                return                                  # the lists waiting are all peers': not one of theirs
            del queues[stranger if stranger is not None else next(iter(queues))]
        queues[address] = deque(range(count))

    def take_params(self, n: int) -> list[tuple[Address, int]]:
        """Up to n (to, parameter index), one requester after another."""
        out: list[tuple[Address, int]] = []
        queues = self.param_queues
        while len(out) < n and queues:
            address = next(iter(queues))
            queue = queues.pop(address)
            out.append((address, queue.popleft()))
            if queue:
                queues[address] = queue             # to the back of the line
        return out

    def forget_params_for(self, address: Address) -> None:
        """Drop the parameter values still queued for `address`."""
        self.param_queues.pop(address, None)

