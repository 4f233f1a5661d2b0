"""The plant's UDP protocol: a pure codec (no sockets, no clocks).

Every datagram is one frame::

    offset  size  field
    0       2     data id (u16, big endian): the message type
    2       1     protocol version (1)
    3       1     flags (bit 0: authenticated)
    4       4     counter (u32): per sender and destination, +1 per datagram
    8       2     length (u16): number of body bytes that follow
    10      n     body (payload, then session (8) + HMAC-SHA256 (32) when authenticated)
    10+n    4     CRC-32 (zlib.crc32) over bytes 0 .. 10+n-1

:func:`decode_frame` checks size, length and CRC *before* any field is interpreted, then the
version and the data id; :func:`decode_message` parses the payload of a checked frame. Every
problem raises :class:`plant.errors.FrameError` whose ``reason`` is the counter key
(``truncated``, ``oversize``, ``length``, ``crc``, ``version``, ``data_id``, ``payload``,
``signal``, ``layout``). The full byte layout of every payload is in ``plant/link/PROTOCOL.md``.

:class:`SequenceChecker` classifies received counters the AUTOSAR E2E way (OK / lost some /
repeated / wrong sequence) and counts them.

Examples
--------
>>> frame = encode(Heartbeat(), counter=7)
>>> decode(frame)[1]
Heartbeat(no_reply=False)
"""

from __future__ import annotations

import enum
import json
import math
import struct
import zlib
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from plant import signals as _signals
from plant.errors import FrameError

VERSION = 1
FLAG_AUTH = 0x01
HEADER = struct.Struct("!HBBIH")
HEADER_SIZE = HEADER.size  # 10
CRC_SIZE = 4
SESSION_SIZE = 8
MAC_SIZE = 32
AUTH_SIZE = SESSION_SIZE + MAC_SIZE
#: Largest datagram accepted or produced (bytes).
MAX_FRAME = 8192
MAX_STEPS = 10_000_000

#: Signals carried by a measurement frame, in wire order (the whole signal dictionary).
STREAM_SIGNALS: tuple[str, ...] = tuple(s.name for s in _signals.SIGNALS)
#: CRC-32 of the comma-joined stream signal names; a receiver with a different dictionary
#: refuses the frame (reason ``layout``) instead of mislabelling values.
LAYOUT_ID: int = zlib.crc32(",".join(STREAM_SIGNALS).encode())


@dataclass(frozen=True, slots=True)
class StreamLayout:
    """The signals of a measurement frame, in wire order, and their layout id (CRC-32 of the
    comma-joined names). The car diesel's layout is :data:`STREAM_SIGNALS`; another plant of
    the family streams its own outputs (:func:`register_layout`)."""

    signals: tuple[str, ...]
    layout_id: int
    packer: struct.Struct


_LAYOUTS: dict[int, StreamLayout] = {}


def register_layout(signals: Sequence[str]) -> StreamLayout:
    """The :class:`StreamLayout` of ``signals`` (wire order), known from now on to
    :func:`decode_measurement_payload`. The server registers its plant's layout; the client
    registers the one the server's HELLO reply names (``signals``)."""
    names = tuple(str(n) for n in signals)
    if not names or len(set(names)) != len(names):
        raise FrameError("layout", "a stream layout needs distinct signal names")
    lid = zlib.crc32(",".join(names).encode())
    known = _LAYOUTS.get(lid)
    if known is not None and known.signals != names:  # pragma: no cover - CRC collision
        raise FrameError("layout", f"layout id 0x{lid:08x} is taken by other signals")
    if known is None:
        known = _LAYOUTS.setdefault(lid, StreamLayout(names, lid, struct.Struct(f"!{len(names)}d")))
    return known


def stream_layout(layout_id: int) -> StreamLayout | None:
    """The registered layout with id ``layout_id`` (None when unknown)."""
    return _LAYOUTS.get(layout_id)


#: Wire id of each signal (its index in :data:`plant.signals.SIGNALS`).
SIGNAL_ID: Mapping[str, int] = {name: i for i, name in enumerate(STREAM_SIGNALS)}
NAME_ID = 0xFFFF  # signal id meaning "the name follows as text"


class MsgId(enum.IntEnum):
    """Data ids (message types)."""

    HELLO = 0x0101
    HEARTBEAT = 0x0102
    ARM = 0x0103
    DISARM = 0x0104
    RESET = 0x0105
    SETPOINT = 0x0110
    STEP = 0x0111
    STATUS = 0x0112
    SUBSCRIBE = 0x0113
    REPLY = 0x0201
    MEASUREMENT = 0x0202


class Code(enum.IntEnum):
    """Reply codes (0 is success)."""

    OK = 0
    BAD_REQUEST = 1
    NOT_ARMED = 2
    TRIPPED = 3
    UNKNOWN_SIGNAL = 4
    BAD_VALUE = 5
    WRONG_CLOCK = 6
    AUTH = 7
    PLANT_ERROR = 8
    UNSUPPORTED = 9


class State(enum.IntEnum):
    """Server state machine."""

    DISARMED = 0
    ARMED = 1
    TRIPPED = 2


DYNO_MODES: tuple[str, ...] = ("off", "speed", "torque", "vehicle")


# ---------------------------------------------------------------------------------------------
# messages
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Hello:
    """Open a session (resynchronises the server's counter check for this peer)."""

    nonce: bytes = b"\x00" * 8

    def __post_init__(self) -> None:
        if len(self.nonce) != 8:
            raise FrameError("payload", f"hello nonce must be 8 bytes, got {len(self.nonce)}")


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Feed the watchdog; ``no_reply`` asks the server not to answer."""

    no_reply: bool = False


@dataclass(frozen=True, slots=True)
class Arm:
    """Arm the plant (set-points are refused until armed)."""


@dataclass(frozen=True, slots=True)
class Disarm:
    """Disarm: the plant goes to its safe state (not latched)."""


@dataclass(frozen=True, slots=True)
class Reset:
    """Clear a latched watchdog trip; ``simulation`` also resets the plant's state."""

    simulation: bool = False


@dataclass(frozen=True, slots=True)
class StatusRequest:
    """Ask for the status (state machine, watchdog, limits, statistics)."""


@dataclass(frozen=True, slots=True)
class Subscribe:
    """Start (``on``) or stop receiving the measurement stream."""

    on: bool = True


@dataclass(frozen=True, slots=True)
class Step:
    """Lockstep: advance ``n`` base steps and answer with the measurement after them.

    ``setpoint`` (optional) is applied first, as if sent just before (one round trip for a
    co-simulation exchange).
    """

    n: int = 1
    setpoint: SetPoint | None = None

    def __post_init__(self) -> None:
        if not 1 <= int(self.n) <= MAX_STEPS:
            raise FrameError("payload", f"step n must be 1..{MAX_STEPS}, got {self.n}")


@dataclass(frozen=True, slots=True)
class SetPoint:
    """Set-points; ``None`` fields are left unchanged (same keywords as ``Plant.set_inputs``).

    ``overrides`` are (factor name, value) pairs; ``clear_overrides`` is ``True`` (all) or a
    tuple of factor names.
    """

    dyno_mode: str | None = None
    dyno_value: float | None = None
    torque_demand_nm: float | None = None
    pedal_pct: float | None = None
    vehicle_speed_demand_kmh: float | None = None
    engine_speed_rpm: float | None = None
    engine_torque_nm: float | None = None
    overrides: tuple[tuple[str, float], ...] = ()
    clear_overrides: bool | tuple[str, ...] = False

    def to_inputs(self) -> dict[str, Any]:
        """Keyword arguments for ``Plant.set_inputs`` (only the fields that are set)."""
        kw: dict[str, Any] = {
            k: getattr(self, k) for k in _SP_FIELDS if getattr(self, k) is not None
        }
        if self.dyno_mode is not None:
            kw["dyno_mode"] = self.dyno_mode
        if self.overrides:
            kw["overrides"] = dict(self.overrides)
        if self.clear_overrides:
            kw["clear_overrides"] = (
                True if self.clear_overrides is True else list(self.clear_overrides)
            )
        return kw


_SP_FIELDS = (
    "dyno_value",
    "torque_demand_nm",
    "pedal_pct",
    "vehicle_speed_demand_kmh",
    "engine_speed_rpm",
    "engine_torque_nm",
)


@dataclass(frozen=True, slots=True)
class Measurement:
    """One sample of the plant's stream.

    Attributes
    ----------
    time_s : float
        Simulation time of the sample.
    step : int
        Number of base steps since the start (or the last simulation reset).
    revision : int
        Input revision: incremented by the server for every applied set-point.
    state : State
        Server state when the sample was taken.
    safe : bool
        Plant in its safe state.
    values : dict
        Every signal of the layout (:data:`STREAM_SIGNALS` for the car diesel; NaN where the
        plant part does not model it).
    counter : int
        Frame counter it arrived with (0 when not from a frame).
    received_monotonic : float
        ``time.monotonic()`` at reception (0 when not received).
    """

    time_s: float
    step: int
    revision: int
    state: State
    safe: bool
    values: dict[str, float]
    counter: int = 0
    received_monotonic: float = 0.0
    #: Stream layout id (:class:`StreamLayout`); the car diesel's :data:`LAYOUT_ID` by default.
    layout: int = LAYOUT_ID


@dataclass(frozen=True, slots=True)
class Reply:
    """Answer to a command: ``code`` (see :class:`Code`), a message, and data."""

    request_counter: int
    code: int = Code.OK
    message: str = ""
    body: dict[str, Any] | None = None
    measurement: Measurement | None = None

    @property
    def ok(self) -> bool:
        """True for :data:`Code.OK`."""
        return self.code == Code.OK


Message = (
    Hello
    | Heartbeat
    | Arm
    | Disarm
    | Reset
    | StatusRequest
    | Subscribe
    | Step
    | SetPoint
    | Reply
    | Measurement
)

COMMANDS: tuple[type, ...] = (
    Hello,
    Heartbeat,
    Arm,
    Disarm,
    Reset,
    StatusRequest,
    Subscribe,
    Step,
    SetPoint,
)

_TYPE_ID: dict[type, MsgId] = {
    Hello: MsgId.HELLO,
    Heartbeat: MsgId.HEARTBEAT,
    Arm: MsgId.ARM,
    Disarm: MsgId.DISARM,
    Reset: MsgId.RESET,
    StatusRequest: MsgId.STATUS,
    Subscribe: MsgId.SUBSCRIBE,
    Step: MsgId.STEP,
    SetPoint: MsgId.SETPOINT,
    Reply: MsgId.REPLY,
    Measurement: MsgId.MEASUREMENT,
}


def msg_id(message: Message) -> MsgId:
    """Data id of ``message``."""
    return _TYPE_ID[type(message)]


# ---------------------------------------------------------------------------------------------
# frames
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Frame:
    """A datagram whose size, length, CRC, version and data id have been checked."""

    data_id: MsgId
    flags: int
    counter: int
    payload: bytes
    session: bytes | None = None
    mac: bytes | None = None

    @property
    def authenticated(self) -> bool:
        """The frame carries a session and a MAC (not yet verified)."""
        return self.mac is not None


def mac_input(session: bytes, counter: int, data_id: int, payload: bytes) -> bytes:
    """Bytes covered by the HMAC: session (8) | counter (u32) | data id (u16) | payload."""
    return struct.pack("!8sIH", session, counter & 0xFFFFFFFF, data_id) + payload


def encode_frame(
    data_id: int,
    payload: bytes,
    counter: int,
    *,
    session: bytes | None = None,
    mac: bytes | None = None,
) -> bytes:
    """Frame ``payload`` (optionally with a session and MAC) into a datagram.

    Raises
    ------
    FrameError
        ``oversize`` when the datagram would exceed :data:`MAX_FRAME`.
    """
    flags = 0
    body = payload
    if mac is not None:
        if session is None or len(session) != SESSION_SIZE or len(mac) != MAC_SIZE:
            raise FrameError("auth", "authenticated frame needs an 8-byte session and 32-byte MAC")
        flags |= FLAG_AUTH
        body = payload + session + mac
    size = HEADER_SIZE + len(body) + CRC_SIZE
    if size > MAX_FRAME:
        raise FrameError("oversize", f"frame of {size} bytes exceeds {MAX_FRAME}")
    head = HEADER.pack(data_id, VERSION, flags, counter & 0xFFFFFFFF, len(body))
    raw = head + body
    return raw + struct.pack("!I", zlib.crc32(raw))


def decode_frame(data: bytes) -> Frame:
    """Check a datagram and split it into header fields and payload.

    Checks, in this order, before interpreting any field: size (``truncated``,
    ``oversize``), the length field against the size (``length``), the CRC-32 (``crc``); then
    the version (``version``), the data id (``data_id``) and the authentication trailer size
    (``length``).

    Raises
    ------
    FrameError
        With the reason of the first failed check.
    """
    n = len(data)
    if n < HEADER_SIZE + CRC_SIZE:
        raise FrameError(
            "truncated",
            f"datagram of {n} bytes is shorter than {HEADER_SIZE + CRC_SIZE}",
            frame=bytes(data),
        )
    if n > MAX_FRAME:
        raise FrameError(
            "oversize", f"datagram of {n} bytes exceeds {MAX_FRAME}", frame=bytes(data[:64])
        )
    (length,) = struct.unpack_from("!H", data, 8)
    if HEADER_SIZE + length + CRC_SIZE != n:
        raise FrameError(
            "length",
            f"length field {length} does not match the datagram size {n}",
            frame=bytes(data),
        )
    (crc,) = struct.unpack_from("!I", data, n - CRC_SIZE)
    if zlib.crc32(memoryview(data)[: n - CRC_SIZE]) != crc:
        raise FrameError("crc", "CRC-32 mismatch", frame=bytes(data))
    data_id, version, flags, counter, _ = HEADER.unpack_from(data, 0)
    if version != VERSION:
        raise FrameError(
            "version", f"protocol version {version}, expected {VERSION}", frame=bytes(data)
        )
    try:
        mid = MsgId(data_id)
    except ValueError:
        raise FrameError("data_id", f"unknown data id 0x{data_id:04x}", frame=bytes(data)) from None
    body = bytes(data[HEADER_SIZE : n - CRC_SIZE])
    if flags & FLAG_AUTH:
        if len(body) < AUTH_SIZE:
            raise FrameError(
                "length", "authenticated frame too short for session and MAC", frame=bytes(data)
            )
        return Frame(
            mid, flags, counter, body[:-AUTH_SIZE], body[-AUTH_SIZE:-MAC_SIZE], body[-MAC_SIZE:]
        )
    return Frame(mid, flags, counter, body)


# ---------------------------------------------------------------------------------------------
# payloads
# ---------------------------------------------------------------------------------------------
_SP_HEAD = struct.Struct("!HB6d")
_MEAS_HEAD = struct.Struct("!dQIBBIH")
_REPLY_HEAD = struct.Struct("!IHBH")
_F64 = struct.Struct("!d")
_PRESENT_MODE = 1 << 0
_PRESENT_BITS = {name: 1 << (i + 1) for i, name in enumerate(_SP_FIELDS)}
_CLEAR_ALL = 1 << 7
_KIND_NONE, _KIND_JSON, _KIND_MEAS = 0, 1, 2


def _enc_name(name: str) -> bytes:
    sid = SIGNAL_ID.get(name)
    if sid is not None:
        return struct.pack("!H", sid)
    raw = name.encode("utf-8")
    if not 0 < len(raw) <= 255:
        raise FrameError("payload", f"signal name {name!r} must be 1..255 bytes")
    return struct.pack("!HB", NAME_ID, len(raw)) + raw


def _dec_name(buf: bytes, pos: int) -> tuple[str, int]:
    (sid,) = struct.unpack_from("!H", buf, pos)
    pos += 2
    if sid == NAME_ID:
        ln = buf[pos]
        pos += 1
        raw = buf[pos : pos + ln]
        if len(raw) != ln:
            raise FrameError("payload", "signal name runs past the end of the payload")
        try:
            return raw.decode("utf-8"), pos + ln
        except UnicodeDecodeError:
            raise FrameError("payload", "signal name is not UTF-8") from None
    if sid >= len(STREAM_SIGNALS):
        raise FrameError("signal", f"unknown signal id {sid} (valid 0..{len(STREAM_SIGNALS) - 1})")
    return STREAM_SIGNALS[sid], pos


def _encode_setpoint(m: SetPoint) -> bytes:
    present = 0
    mode = 0
    if m.dyno_mode is not None:
        if m.dyno_mode not in DYNO_MODES:
            raise FrameError(
                "payload", f"dyno_mode {m.dyno_mode!r} is not one of {', '.join(DYNO_MODES)}"
            )
        present |= _PRESENT_MODE
        mode = DYNO_MODES.index(m.dyno_mode)
    vals = []
    for name in _SP_FIELDS:
        v = getattr(m, name)
        if v is not None:
            present |= _PRESENT_BITS[name]
            vals.append(float(v))
        else:
            vals.append(0.0)
    if m.clear_overrides is True:
        present |= _CLEAR_ALL
    out = [_SP_HEAD.pack(present, mode, *vals)]
    if len(m.overrides) > 255:
        raise FrameError("payload", "at most 255 overrides per set-point")
    out.append(bytes([len(m.overrides)]))
    for name, value in m.overrides:
        out.append(_enc_name(name) + _F64.pack(float(value)))
    clear = () if isinstance(m.clear_overrides, bool) else tuple(m.clear_overrides)
    if len(clear) > 255:
        raise FrameError("payload", "at most 255 names in clear_overrides")
    out.append(bytes([len(clear)]))
    out.extend(_enc_name(name) for name in clear)
    return b"".join(out)


def _decode_setpoint(p: bytes) -> SetPoint:
    present, mode, *vals = _SP_HEAD.unpack_from(p, 0)
    if present & ~0xFF:
        raise FrameError("payload", f"unknown set-point presence bits 0x{present:04x}")
    pos = _SP_HEAD.size
    kw: dict[str, Any] = {}
    if present & _PRESENT_MODE:
        if mode >= len(DYNO_MODES):
            raise FrameError("payload", f"unknown dyno mode code {mode}")
        kw["dyno_mode"] = DYNO_MODES[mode]
    for name, v in zip(_SP_FIELDS, vals, strict=True):
        if present & _PRESENT_BITS[name]:
            kw[name] = v
    n = p[pos]
    pos += 1
    ov = []
    for _ in range(n):
        name, pos = _dec_name(p, pos)
        (v,) = _F64.unpack_from(p, pos)
        pos += 8
        ov.append((name, v))
    n = p[pos]
    pos += 1
    clear = []
    for _ in range(n):
        name, pos = _dec_name(p, pos)
        clear.append(name)
    if pos != len(p):
        raise FrameError("payload", f"{len(p) - pos} trailing bytes after the set-point")
    if present & _CLEAR_ALL:
        if clear:
            raise FrameError("payload", "clear-all flag together with a list of names")
        kw["clear_overrides"] = True
    elif clear:
        kw["clear_overrides"] = tuple(clear)
    return SetPoint(overrides=tuple(ov), **kw)


DEFAULT_LAYOUT = register_layout(STREAM_SIGNALS)
_NAN = math.nan


def encode_measurement_payload(m: Measurement) -> bytes:
    """Payload bytes of a measurement (also embedded in step/set-point replies)."""
    lay = DEFAULT_LAYOUT if m.layout == LAYOUT_ID else _LAYOUTS.get(m.layout)
    if lay is None:
        raise FrameError("layout", f"measurement layout 0x{m.layout:08x} is not registered")
    get = m.values.get
    vals = [get(name, _NAN) for name in lay.signals]
    try:
        body = lay.packer.pack(*vals)
    except (struct.error, TypeError):
        body = lay.packer.pack(*(_as_float(v) for v in vals))
    head = _MEAS_HEAD.pack(
        float(m.time_s),
        int(m.step),
        int(m.revision) & 0xFFFFFFFF,
        int(m.state),
        1 if m.safe else 0,
        lay.layout_id,
        len(vals),
    )
    return head + body


def _as_float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return _NAN


def decode_measurement_payload(
    p: bytes, *, counter: int = 0, received_monotonic: float = 0.0
) -> Measurement:
    """Parse a measurement payload (inverse of :func:`encode_measurement_payload`)."""
    if len(p) < _MEAS_HEAD.size:
        raise FrameError("payload", "measurement payload shorter than its header")
    t, step, rev, state, flags, layout, n = _MEAS_HEAD.unpack_from(p, 0)
    lay = _LAYOUTS.get(layout)
    if lay is None or n != len(lay.signals):
        raise FrameError(
            "layout",
            f"measurement layout 0x{layout:08x} with {n} signals does not "
            f"match this dictionary (0x{LAYOUT_ID:08x}, {len(STREAM_SIGNALS)}) nor a layout "
            "announced by the server",
        )
    if len(p) != _MEAS_HEAD.size + 8 * n:
        raise FrameError(
            "payload", f"measurement payload of {len(p)} bytes, expected {_MEAS_HEAD.size + 8 * n}"
        )
    try:
        st = State(state)
    except ValueError:
        raise FrameError("payload", f"unknown state code {state}") from None
    if flags & ~1:
        raise FrameError("payload", f"unknown measurement flags 0x{flags:02x}")
    vals = lay.packer.unpack_from(p, _MEAS_HEAD.size)
    return Measurement(
        t,
        step,
        rev,
        st,
        bool(flags & 1),
        dict(zip(lay.signals, vals, strict=True)),
        counter,
        received_monotonic,
        lay.layout_id,
    )


def _encode_reply(m: Reply) -> bytes:
    msg = m.message.encode("utf-8")[:1024]
    if m.measurement is not None:
        kind, data = _KIND_MEAS, encode_measurement_payload(m.measurement)
        if m.body is not None:
            raise FrameError("payload", "a reply carries either a body or a measurement")
    elif m.body is not None:
        kind = _KIND_JSON
        data = json.dumps(
            m.body, separators=(",", ":"), allow_nan=False, default=_json_default
        ).encode()
    else:
        kind, data = _KIND_NONE, b""
    head = _REPLY_HEAD.pack(m.request_counter & 0xFFFFFFFF, int(m.code), kind, len(msg))
    return head + msg + data


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _decode_reply(p: bytes) -> Reply:
    rc, code, kind, ln = _REPLY_HEAD.unpack_from(p, 0)
    pos = _REPLY_HEAD.size
    raw = p[pos : pos + ln]
    if len(raw) != ln:
        raise FrameError("payload", "reply message runs past the end of the payload")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise FrameError("payload", "reply message is not UTF-8") from None
    data = p[pos + ln :]
    body = None
    meas = None
    if kind == _KIND_JSON:
        try:
            body = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise FrameError("payload", "reply body is not UTF-8 JSON") from None
        if not isinstance(body, dict):
            raise FrameError("payload", "reply body is not a JSON object")
    elif kind == _KIND_MEAS:
        meas = decode_measurement_payload(data)
    elif kind == _KIND_NONE:
        if data:
            raise FrameError("payload", f"{len(data)} trailing bytes after the reply")
    else:
        raise FrameError("payload", f"unknown reply body kind {kind}")
    return Reply(rc, code, text, body, meas)


def encode_payload(message: Message) -> bytes:
    """Payload bytes of ``message`` (see PROTOCOL.md)."""
    if isinstance(message, SetPoint):
        return _encode_setpoint(message)
    if isinstance(message, Measurement):
        return encode_measurement_payload(message)
    if isinstance(message, Reply):
        return _encode_reply(message)
    if isinstance(message, Hello):
        return bytes(message.nonce)
    if isinstance(message, Heartbeat):
        return bytes([1 if message.no_reply else 0])
    if isinstance(message, Reset):
        return bytes([1 if message.simulation else 0])
    if isinstance(message, Subscribe):
        return bytes([1 if message.on else 0])
    if isinstance(message, Step):
        head = struct.pack("!I", int(message.n))
        return head if message.setpoint is None else head + _encode_setpoint(message.setpoint)
    if isinstance(message, (Arm, Disarm, StatusRequest)):
        return b""
    raise FrameError("payload", f"cannot encode {type(message).__name__}")


def _flag_byte(p: bytes, what: str) -> bool:
    if len(p) != 1 or p[0] > 1:
        raise FrameError("payload", f"{what} payload must be one byte 0 or 1")
    return bool(p[0])


def decode_message(frame: Frame) -> Message:
    """Parse the payload of a checked :class:`Frame` into a message.

    Raises
    ------
    FrameError
        ``payload`` for a malformed payload, ``signal`` for an unknown signal id, ``layout``
        for a measurement of another signal dictionary.
    """
    p = frame.payload
    mid = frame.data_id
    try:
        if mid == MsgId.SETPOINT:
            return _decode_setpoint(p)
        if mid == MsgId.MEASUREMENT:
            return decode_measurement_payload(p, counter=frame.counter)
        if mid == MsgId.REPLY:
            return _decode_reply(p)
        if mid == MsgId.HELLO:
            if len(p) != 8:
                raise FrameError("payload", "hello payload must be 8 bytes")
            return Hello(p)
        if mid == MsgId.HEARTBEAT:
            return Heartbeat(_flag_byte(p, "heartbeat"))
        if mid == MsgId.RESET:
            return Reset(_flag_byte(p, "reset"))
        if mid == MsgId.SUBSCRIBE:
            return Subscribe(_flag_byte(p, "subscribe"))
        if mid == MsgId.STEP:
            if len(p) < 4:
                raise FrameError("payload", "step payload must be at least 4 bytes")
            sp = _decode_setpoint(p[4:]) if len(p) > 4 else None
            return Step(struct.unpack_from("!I", p)[0], sp)
        if mid in (MsgId.ARM, MsgId.DISARM, MsgId.STATUS):
            if p:
                raise FrameError("payload", f"{mid.name} takes no payload")
            return {MsgId.ARM: Arm, MsgId.DISARM: Disarm, MsgId.STATUS: StatusRequest}[mid]()
    except (struct.error, IndexError):
        raise FrameError(
            "payload", f"{mid.name} payload of {len(p)} bytes is truncated", frame=p
        ) from None
    raise FrameError("data_id", f"unhandled data id {mid!r}")  # pragma: no cover


def encode(message: Message, counter: int, *, signer: Any = None) -> bytes:
    """Encode ``message`` into one datagram.

    Parameters
    ----------
    message : Message
        Any message dataclass of this module.
    counter : int
        The sender's counter for this destination (taken modulo 2**32).
    signer : callable, optional
        ``signer(counter, data_id, payload) -> (session, mac)`` to authenticate the frame
        (see :class:`plant.link.auth.Signer`).
    """
    mid = msg_id(message)
    payload = encode_payload(message)
    if signer is None:
        return encode_frame(mid, payload, counter)
    session, mac = signer(counter & 0xFFFFFFFF, int(mid), payload)
    return encode_frame(mid, payload, counter, session=session, mac=mac)


def decode(data: bytes) -> tuple[Frame, Message]:
    """Check and parse one datagram: ``(frame, message)``."""
    frame = decode_frame(data)
    return frame, decode_message(frame)


# ---------------------------------------------------------------------------------------------
# counter classification (AUTOSAR E2E style)
# ---------------------------------------------------------------------------------------------
class Seq(enum.Enum):
    """Classification of a received counter."""

    INITIAL = "initial"
    OK = "ok"
    LOST_SOME = "lost_some"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"

    @property
    def accepted(self) -> bool:
        """Data of the frame may be applied."""
        return self in (Seq.INITIAL, Seq.OK, Seq.LOST_SOME)


@dataclass
class SequenceChecker:
    """Classify a stream of 32-bit counters from one sender.

    ``delta = (counter - last) mod 2**32``: 1 is OK, 2..``max_delta`` is LOST_SOME
    (``delta - 1`` frames lost, counted in ``lost``), 0 is REPEATED, anything else
    (an older frame, or a jump beyond ``max_delta``) is WRONG_SEQUENCE. Only accepted frames
    move the reference counter, except a forward jump beyond ``max_delta`` which resynchronises
    it (the sender restarted) while the frame itself is still rejected.

    Parameters
    ----------
    max_delta : int
        Largest accepted forward jump.
    """

    max_delta: int = 1 << 16
    last: int | None = None
    counts: Counter = field(default_factory=Counter)
    lost: int = 0

    def classify(self, counter: int) -> Seq:
        """Classify ``counter`` and update the state and the counts."""
        counter &= 0xFFFFFFFF
        if self.last is None:
            res = Seq.INITIAL
            self.last = counter
        else:
            delta = (counter - self.last) & 0xFFFFFFFF
            if delta == 0:
                res = Seq.REPEATED
            elif delta == 1:
                res = Seq.OK
                self.last = counter
            elif delta <= self.max_delta:
                res = Seq.LOST_SOME
                self.lost += delta - 1
                self.last = counter
            else:
                res = Seq.WRONG_SEQUENCE
                if delta < (1 << 31):
                    self.last = counter
        self.counts[res.value] += 1
        return res

    def reset(self) -> None:
        """Forget the reference counter (next frame is INITIAL); counts are kept."""
        self.last = None


def values_from(
    mapping: Mapping[str, float], names: Sequence[str] = STREAM_SIGNALS
) -> dict[str, float]:
    """Pick ``names`` from a plant dict as floats (NaN when missing or not numeric)."""
    get = mapping.get
    out = {n: get(n, _NAN) for n in names}
    for n, v in out.items():
        if type(v) is not float:
            out[n] = _as_float(v)
    return out
