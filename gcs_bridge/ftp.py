"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) for a vehicle without files: a prompt NAK.

Clients probe FTP on connect (MAVProxy asks for the parameter file "@PARAM/param.pck"
before falling back to PARAM_REQUEST_LIST); answering at once saves them a timeout.
"""

from __future__ import annotations

import struct

# FTP payload header: seq u16, session u8, opcode u8, size u8, req_opcode u8,
# burst_complete u8, padding u8, offset u32; then data.
_HEADER = struct.Struct("<HBBBBBBI")
PAYLOAD_BYTES = 251
OP_TERMINATE_SESSION = 1
OP_RESET_SESSIONS = 2
OP_ACK = 128
OP_NAK = 129
ERR_FILE_NOT_FOUND = 10


def reply_payload(request: bytes | list[int]) -> list[int] | None:
    """The payload of the answer to an FTP request payload; None if it is too short to parse.

    Ending sessions is acknowledged (there are none to end, so the request has its effect);
    everything else is refused with FileNotFound.
    """
    data = bytes(request)
    if len(data) < _HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, offset = _HEADER.unpack_from(data)
    if opcode in (OP_TERMINATE_SESSION, OP_RESET_SESSIONS):
        header = _HEADER.pack((seq + 1) & 0xFFFF, session, OP_ACK, 0, opcode, 0, 0, offset)
        body = b""
    else:
        header = _HEADER.pack((seq + 1) & 0xFFFF, session, OP_NAK, 1, opcode, 0, 0, offset)
        body = bytes([ERR_FILE_NOT_FOUND])
    return list((header + body).ljust(PAYLOAD_BYTES, b"\0"))
