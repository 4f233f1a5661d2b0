"""Pure XCP codec: packet framing on Ethernet, command and response layouts (no sockets).

XCP on Ethernet (ASAM MCD-1 XCP, transport layer part): every XCP packet is preceded by a
4-byte header ``LEN`` (uint16, bytes of the packet) and ``CTR`` (uint16, sender's counter),
little endian; one UDP datagram may carry several packets. Byte order of the protocol layer is
Intel (little endian), address granularity byte.

A command packet (CTO) starts with its command code (``0xC0``..``0xFF``); a response starts
with ``0xFF`` (positive), ``0xFE`` (error, followed by the error code), ``0xFD`` (event) or
``0xFC`` (service request). DAQ packets (DTO) start with the PID (absolute ODT number).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

# -- command codes ------------------------------------------------------------------------------
CONNECT = 0xFF
DISCONNECT = 0xFE
GET_STATUS = 0xFD
SYNCH = 0xFC
GET_COMM_MODE_INFO = 0xFB
GET_ID = 0xFA
SET_MTA = 0xF6
UPLOAD = 0xF5
SHORT_UPLOAD = 0xF4
BUILD_CHECKSUM = 0xF3
DOWNLOAD = 0xF0
DOWNLOAD_NEXT = 0xEF
SET_CAL_PAGE = 0xEB
GET_CAL_PAGE = 0xEA
GET_PAG_PROCESSOR_INFO = 0xE9
COPY_CAL_PAGE = 0xE4
SET_DAQ_PTR = 0xE2
WRITE_DAQ = 0xE1
SET_DAQ_LIST_MODE = 0xE0
GET_DAQ_LIST_MODE = 0xDF
START_STOP_DAQ_LIST = 0xDE
START_STOP_SYNCH = 0xDD
GET_DAQ_CLOCK = 0xDC
GET_DAQ_PROCESSOR_INFO = 0xDA
GET_DAQ_RESOLUTION_INFO = 0xD9
GET_DAQ_EVENT_INFO = 0xD7
FREE_DAQ = 0xD6
ALLOC_DAQ = 0xD5
ALLOC_ODT = 0xD4
ALLOC_ODT_ENTRY = 0xD3

COMMAND_NAMES: dict[int, str] = {
    v: k for k, v in dict(globals()).items() if k.isupper() and isinstance(v, int) and v >= 0xC0
}

# -- packet identifiers of responses --------------------------------------------------------------
PID_RES, PID_ERR, PID_EV, PID_SERV = 0xFF, 0xFE, 0xFD, 0xFC

# -- error codes ---------------------------------------------------------------------------
ERR_CMD_SYNCH = 0x00
ERR_CMD_BUSY = 0x10
ERR_DAQ_ACTIVE = 0x11
ERR_CMD_UNKNOWN = 0x20
ERR_CMD_SYNTAX = 0x21
ERR_OUT_OF_RANGE = 0x22
ERR_WRITE_PROTECTED = 0x23
ERR_ACCESS_DENIED = 0x24
ERR_ACCESS_LOCKED = 0x25
ERR_PAGE_NOT_VALID = 0x26
ERR_MODE_NOT_VALID = 0x27
ERR_SEGMENT_NOT_VALID = 0x28
ERR_SEQUENCE = 0x29
ERR_DAQ_CONFIG = 0x2A
ERR_MEMORY_OVERFLOW = 0x30
ERR_GENERIC = 0x31

# -- resource and mode bits -------------------------------------------------------------------
RES_CAL_PAG, RES_DAQ = 0x01, 0x04
COMM_MODE_OPTIONAL = 0x80  # GET_COMM_MODE_INFO available
MASTER_BLOCK_MODE = 0x01
SESSION_DAQ_RUNNING = 0x40
CAL_PAGE_ECU, CAL_PAGE_XCP, CAL_PAGE_ALL = 0x01, 0x02, 0x80
DAQ_MODE_DTO_CTR, DAQ_MODE_DIRECTION, DAQ_MODE_TIMESTAMP, DAQ_MODE_PID_OFF = 0x08, 0x02, 0x10, 0x20
DAQ_MODE_SELECTED, DAQ_MODE_RUNNING = 0x01, 0x40  # in GET_DAQ_LIST_MODE
CHECKSUM_CRC_32 = 0x09
TIMESTAMP_UNIT_1US = 3
TIME_UNIT_1MS = 6

HEADER = struct.Struct("<HH")


class CodecError(ValueError):
    """A packet that cannot be decoded (wrong framing or length)."""


@dataclass(frozen=True)
class Event:
    """A DAQ event channel (number = index in :attr:`SlaveParams.events`)."""

    name: str
    short_name: str
    cycle_ms: int


@dataclass(frozen=True)
class SlaveParams:
    """What the slave offers; the A2L's ``IF_DATA XCP`` is written from the same values."""

    max_cto: int = 255
    max_dto: int = 1400
    max_bs: int = 255  # master block mode: DOWNLOAD_NEXT packets per block
    max_daq: int = 16
    max_odt_per_daq: int = 64
    max_entries_per_odt: int = 64
    max_odt_entry_size: int = 8
    timestamp_size: int = 4
    protocol_version: int = 1
    transport_version: int = 1
    port: int = 5555
    events: tuple[Event, ...] = (
        Event("Task 1 ms", "T1ms", 1),
        Event("Task 10 ms", "T10ms", 10),
        Event("Task 100 ms", "T100ms", 100),
    )


# -- framing ----------------------------------------------------------------------------------
def frame(ctr: int, packet: bytes) -> bytes:
    """One XCP-on-Ethernet frame: LEN, CTR, packet."""
    return HEADER.pack(len(packet), ctr & 0xFFFF) + packet


def unframe(datagram: bytes) -> list[tuple[int, bytes]]:
    """Split a datagram into ``(ctr, packet)``; CodecError for a malformed one (nothing
    of it is to be used)."""
    out: list[tuple[int, bytes]] = []
    pos = 0
    n = len(datagram)
    if n < HEADER.size + 1:
        raise CodecError(f"datagram of {n} bytes is shorter than a header and a command")
    while pos < n:
        if n - pos < HEADER.size:
            raise CodecError(f"{n - pos} trailing bytes after packet {len(out)}")
        length, ctr = HEADER.unpack_from(datagram, pos)
        pos += HEADER.size
        if length == 0 or pos + length > n:
            raise CodecError(f"packet length {length} does not fit the {n}-byte datagram")
        out.append((ctr, bytes(datagram[pos : pos + length])))
        pos += length
    return out


# -- responses --------------------------------------------------------------------------------
def error(code: int, *extra: int) -> bytes:
    """Error response ``FE code [extra...]``."""
    return bytes((PID_ERR, code, *extra))


def ok(payload: bytes = b"") -> bytes:
    """Positive response ``FF payload``."""
    return bytes((PID_RES,)) + payload


def connect_response(p: SlaveParams, *, block_mode: bool = True) -> bytes:
    """``FF RESOURCE COMM_MODE_BASIC MAX_CTO MAX_DTO(2) PROTO TRANSPORT``."""
    comm = COMM_MODE_OPTIONAL  # Intel byte order, byte granularity, no slave block mode
    return ok(
        struct.pack(
            "<BBBHBB",
            RES_CAL_PAG | RES_DAQ,
            comm,
            p.max_cto,
            p.max_dto,
            p.protocol_version,
            p.transport_version,
        )
    )


def status_response(session: int, config_id: int = 0) -> bytes:
    """``FF SESSION_STATUS PROTECTION STATE CONFIG_ID(2)`` (nothing protected)."""
    return ok(struct.pack("<BBBH", session, 0, 0, config_id))


def comm_mode_info_response(p: SlaveParams) -> bytes:
    """``FF res OPTIONAL res MAX_BS MIN_ST QUEUE_SIZE DRIVER_VERSION`` (master block mode)."""
    return ok(struct.pack("<BBBBBBB", 0, MASTER_BLOCK_MODE, 0, p.max_bs, 0, 0, 0x10))


def daq_processor_info_response(p: SlaveParams) -> bytes:
    """Dynamic DAQ, prescaler and timestamps supported; PID = absolute ODT number."""
    props = 0x01 | 0x02 | 0x10  # DAQ_CONFIG_TYPE dynamic, PRESCALER, TIMESTAMP_SUPPORTED
    return ok(struct.pack("<BHHBB", props, p.max_daq, len(p.events), 0, 0x00))


def daq_resolution_info_response(p: SlaveParams) -> bytes:
    """Byte granularity; 4-byte timestamps in 1 us, one tick each."""
    mode = {1: 1, 2: 2, 4: 4}[p.timestamp_size] | (TIMESTAMP_UNIT_1US << 4)
    return ok(struct.pack("<BBBBBH", 1, p.max_odt_entry_size, 1, 0, mode, 1))


# -- command decoding -------------------------------------------------------------------------
#: Exact request lengths (command code included); DOWNLOAD(_NEXT) and UPLOAD are checked apart.
LENGTHS: dict[int, int] = {
    CONNECT: 2,
    DISCONNECT: 1,
    GET_STATUS: 1,
    SYNCH: 1,
    GET_COMM_MODE_INFO: 1,
    GET_ID: 2,
    SET_MTA: 8,
    UPLOAD: 2,
    SHORT_UPLOAD: 8,
    BUILD_CHECKSUM: 8,
    SET_CAL_PAGE: 4,
    GET_CAL_PAGE: 3,
    GET_PAG_PROCESSOR_INFO: 1,
    COPY_CAL_PAGE: 5,
    SET_DAQ_PTR: 6,
    WRITE_DAQ: 8,
    SET_DAQ_LIST_MODE: 8,
    GET_DAQ_LIST_MODE: 4,
    START_STOP_DAQ_LIST: 4,
    START_STOP_SYNCH: 2,
    GET_DAQ_CLOCK: 1,
    GET_DAQ_PROCESSOR_INFO: 1,
    GET_DAQ_RESOLUTION_INFO: 1,
    GET_DAQ_EVENT_INFO: 4,
    FREE_DAQ: 1,
    ALLOC_DAQ: 4,
    ALLOC_ODT: 5,
    ALLOC_ODT_ENTRY: 6,
}


def check_length(cmd: bytes) -> bool:
    """Whether ``cmd`` has the length its command code needs (at least; masters may pad
    a CTO, so longer packets are accepted where the layout is fixed)."""
    code = cmd[0]
    if code in (DOWNLOAD, DOWNLOAD_NEXT):
        return len(cmd) >= 2 and len(cmd) >= 2 + min(cmd[1], 253)
    need = LENGTHS.get(code)
    return need is not None and len(cmd) >= need


def u16(cmd: bytes, pos: int) -> int:
    """Little-endian uint16 at ``pos``."""
    return int.from_bytes(cmd[pos : pos + 2], "little")


def u32(cmd: bytes, pos: int) -> int:
    """Little-endian uint32 at ``pos``."""
    return int.from_bytes(cmd[pos : pos + 4], "little")
