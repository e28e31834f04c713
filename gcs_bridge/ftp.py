"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) on one link, as PX4's mavlink_ftp.cpp serves it: the
vehicle's files are a directory on the host (PX4 SITL's rootfs: `tiltquad sim --ftp-root`).

Sans I/O: `handle` takes a request's 251-byte payload and returns the replies' payloads. The
payload starts with PX4's 12-byte header (seq, session, opcode, size, req_opcode,
burst_complete, padding, offset) and carries up to MAX_DATA bytes. As on PX4: one session (an
open file) at a time, closed by the first request after SESSION_IDLE_US without one; a repeated
request (its seq the last reply's less one) gets the last reply again when that was a short one
(no data but a size or an error), which PX4 keeps because resending it has no side effect; a
burst read streams the file from the offset, BURST_BYTES a burst (the last packet says
burst_complete), then a NAK EOF at the end of the file; a listing is in readdir's order, a
symlink a skip; CRC32 is MAVLink's (crc32part from 0, no final xor). Paths are bytes (a name
that is not UTF-8 is read and written as listed).
Unlike PX4 on Linux, a path cannot leave the root ("../..", a symlink out): FailFileProtected;
the root itself is not removed or renamed (EBUSY). And, since the server runs in the 1 kHz
loop where PX4's runs in its MAVLink receiver thread, a request's work is bounded: a burst is
BURST_BYTES, a file at most MAX_FILE_BYTES (larger: EFBIG), a CRC32 over at most MAX_CRC_BYTES.
And a session is known by the id its open request carried (PX4 answers 0 whatever it was, and
takes only 0): PX4's clients send 0 and read the reply's, the same; MAVProxy 1.8, which keeps
several sessions and routes the replies by their id, works too.
"""

from __future__ import annotations

import errno
import itertools
import os
import stat
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

#: The payload's header (PX4's PayloadHeader, packed) and its data [bytes].
HEADER = struct.Struct("<HBBBBBBI")
PAYLOAD_BYTES = 251
MAX_DATA = PAYLOAD_BYTES - HEADER.size
#: A session without a request for this long is closed (PX4: 10 s) [us].
SESSION_IDLE_US = 10_000_000
#: A burst read sends at most this much before it says burst_complete (PX4's chunks are 35 kB: in the
#: loop, a request's reads and frames cost about 25 us a packet) [bytes].
BURST_BYTES = 8192
#: The largest file served (MAVLink FTP's offsets and sizes are 32 bits) [bytes].
MAX_FILE_BYTES = 0xFFFFFFFF
#: The largest file CalcFileCRC32 reads (about 3 ms of the loop's time) [bytes].
MAX_CRC_BYTES = 1 << 20

# Opcodes (PX4's MavlinkFTP::Opcode)
NONE, TERMINATE_SESSION, RESET_SESSIONS, LIST_DIRECTORY, OPEN_FILE_RO, READ_FILE, CREATE_FILE = range(7)
WRITE_FILE, REMOVE_FILE, CREATE_DIRECTORY, REMOVE_DIRECTORY, OPEN_FILE_WO, TRUNCATE_FILE, RENAME = range(7, 14)
CALC_FILE_CRC32, BURST_READ_FILE = 14, 15
ACK, NAK = 128, 129
# Error codes (MavlinkFTP::ErrorCode), in a NAK's data[0]; FAIL_ERRNO carries errno in data[1].
(ERR_NONE, ERR_FAIL, ERR_FAIL_ERRNO, ERR_INVALID_DATA_SIZE, ERR_INVALID_SESSION, ERR_NO_SESSIONS_AVAILABLE,
 ERR_EOF, ERR_UNKNOWN_COMMAND, ERR_FAIL_FILE_EXISTS, ERR_FAIL_FILE_PROTECTED, ERR_FILE_NOT_FOUND) = range(11)


class FtpError(Exception):
    """A request that fails: its error code, and errno for ERR_FAIL_ERRNO."""

    def __init__(self, code: int, errno_value: int = 0) -> None:
        super().__init__(code, errno_value)
        self.code, self.errno_value = code, errno_value

    @staticmethod
    def of(exc: OSError) -> FtpError:
        """PX4's reading of an errno: EEXIST and ENOENT have codes of their own."""
        if exc.errno == errno.EEXIST:
            return FtpError(ERR_FAIL_FILE_EXISTS)
        if exc.errno == errno.ENOENT:
            return FtpError(ERR_FILE_NOT_FOUND)
        return FtpError(ERR_FAIL_ERRNO, (exc.errno or 0) & 0xFF)


@dataclass
class Request:
    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    burst_complete: int
    offset: int
    data: bytes

    @staticmethod
    def parse(payload: bytes) -> Request:
        payload = bytes(payload).ljust(PAYLOAD_BYTES, b"\0")
        seq, session, opcode, size, req_opcode, burst, _pad, offset = HEADER.unpack_from(payload)
        return Request(seq, session, opcode, size, req_opcode, burst, offset, payload[HEADER.size:])

    def path(self, start: int = 0) -> bytes:
        """A NUL-terminated string of the data from `start` (within size, as PX4 terminates it)."""
        return self.data[start:min(self.size, MAX_DATA - 1)].split(b"\0", 1)[0]


def reply(seq: int, session: int, opcode: int, req_opcode: int, offset: int, data: bytes = b"",
          burst_complete: int = 0) -> bytes:
    return HEADER.pack(seq & 0xFFFF, session, opcode, len(data), req_opcode, burst_complete, 0, offset) + \
        data.ljust(MAX_DATA, b"\0")


def crc32(data: bytes, crc: int = 0) -> int:
    """MAVLink's CRC32 (PX4's crc32part, MAVSDK's Crc32): zlib's polynomial, from `crc` without
    zlib's inversions."""
    return zlib.crc32(data, crc ^ 0xFFFFFFFF) ^ 0xFFFFFFFF


@dataclass
class _Session:
    id: int
    fd: int
    file_size: int
    writable: bool


def _regular_or_absent(path: bytes) -> None:
    """FailErrno EINVAL for a path that is neither a regular file nor missing: a device or a FIFO
    would block the loop, or read without end."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISREG(mode):
        raise FtpError(ERR_FAIL_ERRNO, errno.EINVAL)


class FtpServer:
    """The FTP server of one link over the files under `root` (made if missing)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._real_root = os.fsencode(os.path.realpath(self.root))
        self._session: _Session | None = None
        self._last_request_us = 0
        self._last_reply: bytes | None = None

    def close(self) -> None:
        self._close_session()

    def handle(self, payload: bytes, now_us: int) -> list[bytes]:
        """The replies to one request's payload [now_us: the link clock, for the idle session]."""
        req = Request.parse(payload)
        if self._session is not None and now_us - self._last_request_us > SESSION_IDLE_US:
            self._close_session()
            self._last_reply = None
        self._last_request_us = now_us
        last = self._last_reply
        if last is not None and (req.seq + 1) & 0xFFFF == HEADER.unpack_from(last)[0]:
            return [last]                          # our reply was lost: the same again
        if req.opcode == BURST_READ_FILE:
            self._last_reply = None
            try:
                return self._burst(req)
            except FtpError as exc:
                return [self._nak(req, exc)]
        try:
            session, data, offset = self._work(req)
            out = reply(req.seq + 1, session, ACK, req.opcode, offset, data)
        except FtpError as exc:
            out = self._nak(req, exc)
        _, _, opcode, size = HEADER.unpack_from(out)[:4]
        error = out[HEADER.size] if opcode == NAK else ERR_NONE
        self._last_reply = out if size <= 4 and error != ERR_NO_SESSIONS_AVAILABLE else None
        return [out]

    # ----------------------------------------------------------------- the requests

    def _work(self, req: Request) -> tuple[int, bytes, int]:
        """(session, data, offset) of an ACK to `req`; FtpError for a NAK."""
        if req.size > MAX_DATA:
            raise FtpError(ERR_INVALID_DATA_SIZE)
        op = req.opcode
        if op == NONE:
            return req.session, b"", req.offset
        if op in (TERMINATE_SESSION, RESET_SESSIONS):
            if op == TERMINATE_SESSION:
                self._open_session(req)
            self._close_session()
            return req.session, b"", req.offset
        if op == LIST_DIRECTORY:
            return req.session, self._list(req), req.offset
        if op in (OPEN_FILE_RO, CREATE_FILE, OPEN_FILE_WO):
            return req.session, self._open(req), req.offset
        if op == READ_FILE:
            return req.session, self._read(req, req.offset, req.size), req.offset
        if op == WRITE_FILE:
            return req.session, self._write(req), req.offset
        if op == CALC_FILE_CRC32:
            return req.session, struct.pack("<I", self._crc32(self._path(req.path()))), req.offset
        self._modify(req)
        return req.session, b"", req.offset

    def _list(self, req: Request) -> bytes:
        """Entries from the offset-th, in readdir's order as PX4 lists them ("." and ".." first,
        sent as skips, and so is anything but a file or a directory, a symlink too):
        F<name>\\t<size>, D<name>, each NUL-terminated, while they fit."""
        path = self._path(req.path())
        try:
            with os.scandir(path) as entries:
                out = b"S\0S\0"[2 * min(req.offset, 2):]
                for entry in itertools.islice(entries, max(req.offset - 2, 0), None):
                    if entry.is_dir(follow_symlinks=False):
                        text = b"D" + os.fsencode(entry.name)
                    elif entry.is_file(follow_symlinks=False):
                        text = b"F" + os.fsencode(entry.name) + b"\t" + str(entry.stat().st_size).encode()
                    else:
                        text = b"S"
                    if len(out) + len(text) + 1 > MAX_DATA:
                        break
                    out += text + b"\0"
        except OSError as exc:
            raise FtpError(ERR_FILE_NOT_FOUND) from exc
        if not out:
            raise FtpError(ERR_EOF)
        return out

    def _open(self, req: Request) -> bytes:
        if self._session is not None:
            raise FtpError(ERR_NO_SESSIONS_AVAILABLE)
        path = self._path(req.path())
        flags = {OPEN_FILE_RO: os.O_RDONLY, CREATE_FILE: os.O_CREAT | os.O_TRUNC | os.O_WRONLY,
                 OPEN_FILE_WO: os.O_CREAT | os.O_WRONLY}[req.opcode]
        try:
            size = os.stat(path).st_size if os.path.exists(path) else 0     # as PX4: before a truncation
            if size > MAX_FILE_BYTES:
                raise FtpError(ERR_FAIL_ERRNO, errno.EFBIG)
            _regular_or_absent(path)
            fd = os.open(path, flags | os.O_NONBLOCK, 0o666)
        except OSError as exc:
            raise FtpError.of(exc) from exc
        self._session = _Session(req.session, fd, size, req.opcode != OPEN_FILE_RO)
        return struct.pack("<I", size)

    def _open_session(self, req: Request) -> _Session:
        if self._session is None or req.session != self._session.id:
            raise FtpError(ERR_INVALID_SESSION)
        return self._session

    def _read(self, req: Request, offset: int, size: int) -> bytes:
        session = self._open_session(req)
        if offset >= session.file_size:
            raise FtpError(ERR_EOF)
        try:
            return os.pread(session.fd, min(size, MAX_DATA), offset)
        except OSError as exc:
            raise FtpError.of(exc) from exc

    def _burst(self, req: Request) -> list[bytes]:
        """Data packets from the offset, BURST_BYTES at most (the last with burst_complete), or
        to the end of the file and then a NAK EOF."""
        session = self._open_session(req)
        out, offset, seq = [], req.offset, req.seq + 1
        while offset < session.file_size:
            data = self._read(req, offset, MAX_DATA)
            if not data:                                # the file shrank since it was opened
                break
            sent = offset + len(data) - req.offset
            done = sent >= BURST_BYTES and offset + len(data) < session.file_size
            out.append(reply(seq, session.id, ACK, BURST_READ_FILE, offset, data, burst_complete=int(done)))
            seq, offset = seq + 1, offset + len(data)
            if done:
                return out
        out.append(reply(seq, session.id, NAK, BURST_READ_FILE, offset, bytes((ERR_EOF,))))
        return out

    def _write(self, req: Request) -> bytes:
        session = self._open_session(req)
        if not session.writable:
            raise FtpError(ERR_FAIL_ERRNO, errno.EBADF)
        if req.offset + req.size > MAX_FILE_BYTES:
            raise FtpError(ERR_FAIL_ERRNO, errno.EFBIG)
        try:
            written = os.pwrite(session.fd, req.data[:req.size], req.offset)
        except OSError as exc:
            raise FtpError.of(exc) from exc
        return struct.pack("<I", written)

    def _modify(self, req: Request) -> None:
        """Remove, make or remove a directory, truncate, rename; FtpError if the opcode is none of them."""
        op = req.opcode
        if op not in (REMOVE_FILE, CREATE_DIRECTORY, REMOVE_DIRECTORY, TRUNCATE_FILE, RENAME):
            raise FtpError(ERR_UNKNOWN_COMMAND)
        path = self._path(req.path())
        if path == self._real_root and op in (REMOVE_DIRECTORY, RENAME):
            raise FtpError(ERR_FAIL_ERRNO, errno.EBUSY)
        try:
            if op == REMOVE_FILE:
                os.unlink(path)
            elif op == CREATE_DIRECTORY:
                os.mkdir(path)
            elif op == REMOVE_DIRECTORY:
                os.rmdir(path)
            elif op == TRUNCATE_FILE:
                os.truncate(path, req.offset)       # at most 2**32 - 1: the offset is 32 bits
            else:
                first = req.path()
                if len(first) + 2 >= req.size:
                    raise FtpError(ERR_FAIL_ERRNO, errno.EINVAL)
                os.rename(path, self._path(req.path(len(first) + 1)))
        except OSError as exc:
            raise FtpError.of(exc) from exc

    def _crc32(self, path: bytes) -> int:
        try:
            if os.stat(path).st_size > MAX_CRC_BYTES:
                raise FtpError(ERR_FAIL_ERRNO, errno.EFBIG)
            _regular_or_absent(path)
            with open(path, "rb") as f:
                data = f.read(MAX_CRC_BYTES + 1)
            if len(data) > MAX_CRC_BYTES:
                raise FtpError(ERR_FAIL_ERRNO, errno.EFBIG)
            return crc32(data)
        except OSError as exc:
            raise FtpError.of(exc) from exc

    # ----------------------------------------------------------------- internals

    def _path(self, path: bytes) -> bytes:
        """The host path of a request's path, which may not leave the root."""
        full = os.path.realpath(os.path.join(self._real_root, path.lstrip(b"/")))
        if full != self._real_root and not full.startswith(self._real_root.rstrip(b"/") + b"/"):
            raise FtpError(ERR_FAIL_FILE_PROTECTED)
        return full

    def _nak(self, req: Request, exc: FtpError) -> bytes:
        data = bytes((exc.code, exc.errno_value)) if exc.code == ERR_FAIL_ERRNO else bytes((exc.code,))
        return reply(req.seq + 1, req.session, NAK, req.opcode, req.offset, data)

    def _close_session(self) -> None:
        if self._session is not None:
            os.close(self._session.fd)
            self._session = None
