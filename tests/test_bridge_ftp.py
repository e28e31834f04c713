"""gcs_bridge.ftp: MAVLink FTP requests and replies as PX4's mavlink_ftp.cpp makes them, on real files."""

import errno
import os
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs_bridge import ftp
from gcs_bridge.ftp import HEADER, MAX_DATA, FtpServer


class Client:
    """Requests with rising sequence numbers; replies parsed."""

    def __init__(self, server: FtpServer) -> None:
        self.server, self.seq, self.now_us = server, 0, 0

    def ask(self, opcode, data=b"", offset=0, session=0, size=None, seq=None):
        seq = self.seq if seq is None else seq
        self.seq = seq + 1
        payload = HEADER.pack(seq, session, opcode, len(data) if size is None else size, 0, 0, 0, offset) + data
        return [ftp.Request.parse(r) for r in self.server.handle(payload.ljust(251, b"\0"), self.now_us)]

    def one(self, opcode, data=b"", **kw):
        (r,) = self.ask(opcode, data, **kw)
        return r


def path(text: str) -> bytes:
    return text.encode() + b"\0"


def payload_of(reply):
    return reply.data[:reply.size]


@pytest.fixture
def client(tmp_path):
    (tmp_path / "logs").mkdir()
    (tmp_path / "params.txt").write_bytes(b"MPC_XY_CRUISE 5\n")
    server = FtpServer(tmp_path)
    yield Client(server)
    server.close()


def test_a_directory_lists_as_px4_lists_it(client):
    r = client.one(ftp.LIST_DIRECTORY, path("/"))
    assert (r.opcode, r.req_opcode, r.seq) == (ftp.ACK, ftp.LIST_DIRECTORY, 1)
    # readdir's "." and ".." come as skips, then the entries in readdir's order: D<name>, F<name>\t<size>.
    entries = payload_of(r).split(b"\0")[:-1]
    assert entries[:2] == [b"S", b"S"] and sorted(entries[2:]) == [b"Dlogs", b"Fparams.txt\t16"]
    assert client.one(ftp.LIST_DIRECTORY, path("/"), offset=3).data[:entries[3].__len__()] == entries[3]
    r = client.one(ftp.LIST_DIRECTORY, path("/"), offset=4)                  # past the last: EOF
    assert (r.opcode, payload_of(r)) == (ftp.NAK, bytes((ftp.ERR_EOF,)))
    r = client.one(ftp.LIST_DIRECTORY, path("/nowhere"))
    assert (r.opcode, payload_of(r)) == (ftp.NAK, bytes((ftp.ERR_FILE_NOT_FOUND,)))


def test_a_file_is_read_in_one_session(client):
    r = client.one(ftp.OPEN_FILE_RO, path("params.txt"))
    assert r.opcode == ftp.ACK and struct.unpack("<I", payload_of(r)) == (16,)
    assert client.one(ftp.OPEN_FILE_RO, path("params.txt")).data[0] == ftp.ERR_NO_SESSIONS_AVAILABLE
    r = client.one(ftp.READ_FILE, offset=4, size=7)
    assert (r.opcode, payload_of(r), r.offset) == (ftp.ACK, b"XY_CRUI", 4)
    assert client.one(ftp.READ_FILE, offset=16, size=7).data[0] == ftp.ERR_EOF
    assert client.one(ftp.READ_FILE, session=1, size=7).data[0] == ftp.ERR_INVALID_SESSION
    assert client.one(ftp.TERMINATE_SESSION).opcode == ftp.ACK
    assert client.one(ftp.READ_FILE, size=7).data[0] == ftp.ERR_INVALID_SESSION
    r = client.one(ftp.OPEN_FILE_RO, path("missing"))
    assert (r.opcode, r.data[0]) == (ftp.NAK, ftp.ERR_FILE_NOT_FOUND)


def test_a_session_is_known_by_the_id_its_open_carried(client):
    """PX4's clients open with 0 and read the reply's (0); MAVProxy 1.8 keeps several sessions
    and routes replies by their id: the reply and the later requests carry the open's."""
    r = client.one(ftp.OPEN_FILE_RO, path("params.txt"), session=48)
    assert (r.opcode, r.session) == (ftp.ACK, 48)
    assert client.one(ftp.READ_FILE, session=0, size=4).data[0] == ftp.ERR_INVALID_SESSION
    r = client.one(ftp.READ_FILE, session=48, size=4)
    assert (r.session, payload_of(r)) == (48, b"MPC_")
    assert {r.session for r in client.ask(ftp.BURST_READ_FILE, session=48)} == {48}
    assert client.one(ftp.TERMINATE_SESSION, session=0).data[0] == ftp.ERR_INVALID_SESSION
    assert client.one(ftp.TERMINATE_SESSION, session=48).opcode == ftp.ACK


def test_a_burst_streams_the_file_in_bursts_then_eof(client, tmp_path):
    content = os.urandom(100_000)
    (tmp_path / "logs" / "flight.ulg").write_bytes(content)
    assert client.one(ftp.OPEN_FILE_RO, path("logs/flight.ulg")).opcode == ftp.ACK
    got, offset, bursts = b"", 0, 0
    while True:
        replies = client.ask(ftp.BURST_READ_FILE, offset=offset)
        bursts += 1
        data = [r for r in replies if r.opcode == ftp.ACK]
        assert [r.offset for r in data] == list(range(offset, offset + MAX_DATA * len(data), MAX_DATA))
        got += b"".join(payload_of(r) for r in data)
        offset = len(got)
        if replies[-1].opcode == ftp.NAK:
            assert replies[-1].data[0] == ftp.ERR_EOF and not any(r.burst_complete for r in data)
            break
        assert replies[-1].burst_complete and ftp.BURST_BYTES <= sum(r.size for r in data) < ftp.BURST_BYTES + MAX_DATA
    per_burst = -(-ftp.BURST_BYTES // MAX_DATA) * MAX_DATA              # whole packets past BURST_BYTES
    assert got == content and bursts == -(-len(content) // per_burst)


def test_files_and_directories_are_made_written_and_removed(client, tmp_path):
    assert client.one(ftp.CREATE_DIRECTORY, path("/missions")).opcode == ftp.ACK
    assert client.one(ftp.CREATE_DIRECTORY, path("/missions")).data[0] == ftp.ERR_FAIL_FILE_EXISTS
    assert client.one(ftp.CREATE_FILE, path("/missions/square.plan")).opcode == ftp.ACK
    r = client.one(ftp.WRITE_FILE, b"hello ", offset=0)
    assert struct.unpack("<I", payload_of(r)) == (6,)
    client.one(ftp.WRITE_FILE, b"world", offset=6)
    assert client.one(ftp.TERMINATE_SESSION).opcode == ftp.ACK
    assert (tmp_path / "missions" / "square.plan").read_bytes() == b"hello world"
    r = client.one(ftp.CALC_FILE_CRC32, path("/missions/square.plan"))
    assert struct.unpack("<I", payload_of(r)) == (reference_crc32(b"hello world"),)
    r = client.ask(ftp.TRUNCATE_FILE, path("/missions/square.plan"), offset=5)[0]
    assert r.opcode == ftp.ACK and (tmp_path / "missions" / "square.plan").read_bytes() == b"hello"
    assert client.one(ftp.RENAME, path("/missions/square.plan") + path("/missions/old.plan")).opcode == ftp.ACK
    assert client.one(ftp.REMOVE_DIRECTORY, path("/missions")).data[0] == ftp.ERR_FAIL_ERRNO     # not empty
    assert client.one(ftp.REMOVE_FILE, path("/missions/old.plan")).opcode == ftp.ACK
    assert client.one(ftp.REMOVE_DIRECTORY, path("/missions")).opcode == ftp.ACK
    assert not (tmp_path / "missions").exists()
    assert client.one(42).data[0] == ftp.ERR_UNKNOWN_COMMAND
    assert client.one(ftp.WRITE_FILE, b"x").data[0] == ftp.ERR_INVALID_SESSION


def test_a_path_cannot_leave_the_root(client, tmp_path):
    outside = tmp_path.parent / "outside.txt"
    outside.write_bytes(b"secret")
    (tmp_path / "link").symlink_to(outside)
    listed = payload_of(client.one(ftp.LIST_DIRECTORY, path("/"))).split(b"\0")
    assert not any(b"link" in e for e in listed) and listed.count(b"S") == 3      # a symlink: a skip, as PX4
    for request in ((ftp.OPEN_FILE_RO, path("../outside.txt")), (ftp.OPEN_FILE_RO, path("/link")),
                    (ftp.REMOVE_FILE, path("../../etc/passwd")), (ftp.LIST_DIRECTORY, path("/..")),
                    (ftp.RENAME, path("params.txt") + path("../stolen.txt"))):
        r = client.one(*request)
        assert (r.opcode, r.data[0]) == (ftp.NAK, ftp.ERR_FAIL_FILE_PROTECTED), request
    assert outside.read_bytes() == b"secret" and (tmp_path / "params.txt").exists()
    for request in ((ftp.REMOVE_DIRECTORY, path("/")), (ftp.RENAME, path(".") + path("elsewhere"))):
        r = client.one(*request)                                 # the root itself stays
        assert (r.opcode, payload_of(r)) == (ftp.NAK, bytes((ftp.ERR_FAIL_ERRNO, errno.EBUSY))), request
    assert tmp_path.is_dir()


def test_a_request_is_bounded_work_for_the_loop(client, tmp_path):
    """The server runs in the 1 kHz loop: a file that shrank under a burst ends it, a CRC32 reads
    at most MAX_CRC_BYTES, no file grows past MAVLink FTP's 32 bits."""
    (tmp_path / "log.bin").write_bytes(os.urandom(5000))
    assert client.one(ftp.OPEN_FILE_RO, path("log.bin")).opcode == ftp.ACK
    os.truncate(tmp_path / "log.bin", 1000)                       # shrunk since it was opened
    replies = client.ask(ftp.BURST_READ_FILE)
    assert sum(r.size for r in replies if r.opcode == ftp.ACK) == 1000 and replies[-1].data[0] == ftp.ERR_EOF
    client.one(ftp.TERMINATE_SESSION)
    os.truncate(tmp_path / "log.bin", ftp.MAX_CRC_BYTES + 1)
    r = client.one(ftp.CALC_FILE_CRC32, path("log.bin"))
    assert (r.opcode, payload_of(r)) == (ftp.NAK, bytes((ftp.ERR_FAIL_ERRNO, errno.EFBIG)))
    assert client.one(ftp.OPEN_FILE_WO, path("log.bin")).opcode == ftp.ACK
    r = client.one(ftp.WRITE_FILE, b"xy", offset=ftp.MAX_FILE_BYTES - 1)
    assert (r.opcode, payload_of(r)) == (ftp.NAK, bytes((ftp.ERR_FAIL_ERRNO, errno.EFBIG)))


def test_a_name_that_is_not_utf8_is_served_as_listed(client, tmp_path):
    name = b"caf\xe9.txt"                                        # Latin-1, not UTF-8
    with open(os.path.join(os.fsencode(tmp_path), name), "wb") as f:
        f.write(b"12345")
    assert b"F" + name + b"\t5" in payload_of(client.one(ftp.LIST_DIRECTORY, path("/"))).split(b"\0")
    r = client.one(ftp.OPEN_FILE_RO, b"/" + name + b"\0")
    assert r.opcode == ftp.ACK and struct.unpack("<I", payload_of(r)) == (5,)
    client.one(ftp.TERMINATE_SESSION)
    assert client.one(ftp.RENAME, b"/" + name + b"\0" + b"/" + name + b".old\0").opcode == ftp.ACK
    assert os.path.exists(os.path.join(os.fsencode(tmp_path), name + b".old"))


def test_a_repeated_request_gets_the_same_reply_and_an_idle_session_closes(client):
    first = client.one(ftp.OPEN_FILE_RO, path("params.txt"), seq=7)
    again = client.one(ftp.OPEN_FILE_RO, path("params.txt"), seq=7)        # our ACK was lost: the same ACK
    assert again == first and again.opcode == ftp.ACK
    client.now_us += ftp.SESSION_IDLE_US + 1
    assert client.one(ftp.READ_FILE, size=4).data[0] == ftp.ERR_INVALID_SESSION
    assert client.one(ftp.OPEN_FILE_RO, path("params.txt")).opcode == ftp.ACK


def test_an_oversized_request_is_refused(client):
    r = client.one(ftp.LIST_DIRECTORY, path("/"), size=MAX_DATA + 1)
    assert (r.opcode, r.data[0]) == (ftp.NAK, ftp.ERR_INVALID_DATA_SIZE)


def reference_crc32(data: bytes, crc: int = 0) -> int:
    """MAVLink's crc32 bit by bit (Gary Brown's, reflected 0xEDB88320, from 0, no final xor)."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc


@given(st.binary(max_size=600), st.integers(0, 2**32 - 1))
def test_crc32_is_mavlinks_for_any_bytes_and_start(data, start):
    assert ftp.crc32(data, start) == reference_crc32(data, start)
    assert ftp.crc32(data[len(data) // 2:], ftp.crc32(data[:len(data) // 2])) == reference_crc32(data)
