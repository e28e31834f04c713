"""tools.ports: blocks of their own per pytest-xdist worker, below the OS's ephemeral ports, each
port checked free when handed out, none handed out twice until the block goes round."""

import socket
from pathlib import Path

import pytest

from tools.ports import PORT_RANGE, PortAllocator, free_port_run, free_ports

LOOPBACK = "127.0.0.1"


def worker_block(monkeypatch, worker, count, run_uid="run-1"):
    monkeypatch.setenv("PYTEST_XDIST_WORKER", worker)
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", str(count))
    monkeypatch.setenv("PYTEST_XDIST_TESTRUNUID", run_uid)
    return PortAllocator.for_this_process()


def test_the_workers_of_a_run_have_disjoint_blocks_within_the_range(monkeypatch):
    blocks = [worker_block(monkeypatch, f"gw{k}", 4) for k in range(4)]
    spans = [(b.first, b.end) for b in blocks]
    assert spans[0][0] == PORT_RANGE[0] and spans[-1][1] <= PORT_RANGE[1]
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))
    # Another run's gw0 has the same block but starts elsewhere in it.
    other = worker_block(monkeypatch, "gw0", 4, "run-2")
    assert (other.first, other.end) == spans[0] and other.take(1) != blocks[0].take(1)


def test_the_range_lies_below_the_ephemeral_ports_the_os_hands_out():
    path = Path("/proc/sys/net/ipv4/ip_local_port_range")
    if not path.exists():
        pytest.skip("no Linux ephemeral port range to compare with")
    first_ephemeral = int(path.read_text().split()[0])
    assert PORT_RANGE[1] <= first_ephemeral


def test_ports_in_use_are_skipped_and_none_is_handed_out_twice_before_going_round():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind((LOOPBACK, 0))
        port = taken.getsockname()[1]
        allocator = PortAllocator(port - 2, port + 5, port - 2)
        assert allocator.take(2) == port - 2         # port - 2, port - 1
        assert allocator.take(2) == port + 2         # port, port + 1 hold one in use: skipped
        assert allocator.take(1, "tcp") == port + 4
        assert allocator.take(1) == port - 2         # round again
    with pytest.raises(ValueError, match="do not fit"):
        allocator.take(8)


def test_free_ports_are_distinct_and_runs_consecutive():
    ports = free_ports(5) + free_ports(3, "tcp")
    assert len(set(ports)) == 8 and all(PORT_RANGE[0] <= p < PORT_RANGE[1] for p in ports)
    first = free_port_run(10)
    for port in range(first, first + 10):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((LOOPBACK, port))
