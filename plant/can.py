"""The plant's CAN database and the pure CAN codec (no bus, no sockets).

Layout
------
Every message is a classic CAN data frame of 8 bytes with an 11-bit identifier, protected in the
AUTOSAR E2E profile 1 style:

* byte 0 -- ``e2e_crc``: CRC-8/SAE-J1850 (polynomial 0x1D, init 0xFF, final XOR 0xFF) over the
  16-bit *data id* (low byte, then high byte; data id = the frame id) followed by bytes 1..7;
* bits 8..11 -- ``e2e_counter``: the 4-bit alive counter, 0..14 then wrapping to 0 (15 is
  invalid, as in profile 1);
* bits 12..15 -- ``txn``: set-point transaction number (set-point frames only, otherwise the
  first signal starts there);
* then the message's fields, little-endian (Intel), packed without gaps in table order.

Measurement messages are derived from :mod:`plant.signals`: the signals of one ``can_message``
are packed in table order, each with the dictionary's range as offset and its resolution as
factor (``raw = round((value - low) / resolution)``, :attr:`plant.signals.Signal.can_bits`
bits). When they do not fit into the 52 bits behind the E2E header the message is split into
``<NAME>_1``, ``<NAME>_2`` ... The raw value with all bits set means "not available" (the value
is omitted when decoding). Classic CAN (not CAN FD) was chosen so that the database works on any
python-can interface and with classic-only ECUs and loggers.

Command messages (sender ``BENCH``) carry heartbeats, commands (arm, disarm, reset, lockstep
step, status request, apply set-point) and set-point frames; set-point frames are staged by the
plant and applied atomically by a ``BENCH_COMMAND`` ``set`` whose ``arg`` is the mask of staged
frames and whose ``request`` modulo 16 equals their ``txn`` (see :func:`setpoint_frames`). The
plant answers each command with ``PLANT_REPLY`` (``PLANT_INFO`` before the reply to ``hello``)
and closes every stream cycle with ``PLANT_CYCLE`` (step, input revision) and ``PLANT_TIME``
(sim time, state). Cycle times are the ``GenMsgCycleTime`` attribute of the DBC. The full
message table is in ``plant/PROTOCOL.md``, section CAN.

The DBC file ``plant/plant.dbc`` is generated from this module
(``python -m plant.can --write-dbc plant/plant.dbc``) and a test checks that it is current.

Receiving
---------
:class:`E2EReceiver` checks every frame before any field is read: known id, direction, DLC,
CRC, counter value, then the counter sequence per message (profile 1 style: delta 1 is OK,
``2..max_delta`` is OK with frames lost, 0 is a repetition and more is a wrong sequence; both
are rejected). Rejections are counted by reason and never change the receiver's accepted
state; after a wrong sequence the receiver resynchronises on the next consecutive frame.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cantools
import crc
from cantools.database.can import Database, Message, Node
from cantools.database.can import Signal as CanSignal
from cantools.database.conversion import BaseConversion

from plant import signals as sigdict
from plant.errors import ConfigError, FrameError, SignalError
from plant.fileio import atomic_write_text
from plant.protocol import Code, State

log = logging.getLogger(__name__)

#: Data length of every frame (classic CAN).
DLC = 8
#: Alive counter modulo (profile 1: values 0..14, 15 is invalid).
COUNTER_MODULO = 15
#: First bit after the E2E header (CRC byte and counter nibble).
HEADER_BITS = 12
#: Bit length of the set-point transaction number.
TXN_BITS = 4
#: Fast and slow cycle times in milliseconds.
FAST_MS = 10
SLOW_MS = 100
#: Default cycle time of measurement messages with a cycle other than :data:`FAST_MS`.
SLOW_MEASUREMENTS = frozenset({"PLANT_THERMAL"})

Sender = Literal["PLANT", "BENCH"]
Kind = Literal[
    "measurement", "cycle", "time", "status", "info", "reply", "heartbeat", "command", "setpoint"
]

#: Codes of ``BENCH_COMMAND.command``; ``arg`` is: ``reset`` 1 = also reset the simulation,
#: ``step`` the number of steps, ``set`` the mask of staged frames, ``subscribe`` 1 = on.
COMMANDS: Mapping[str, int] = {
    "hello": 1,
    "arm": 2,
    "disarm": 3,
    "reset": 4,
    "step": 5,
    "status": 6,
    "set": 7,
    "subscribe": 8,
}
COMMAND_NAMES: Mapping[int, str] = {v: k for k, v in COMMANDS.items()}

#: Codes of ``BENCH_DYNO.dyno_mode`` (0 = keep the current mode).
DYNO_MODES: Mapping[str, int] = {"keep": 0, "off": 1, "speed": 2, "torque": 3, "vehicle": 4}
DYNO_MODE_NAMES: Mapping[int, str] = {v: k for k, v in DYNO_MODES.items()}

#: Codes of ``PLANT_INFO.clock`` and ``PLANT_INFO.part``.
CLOCKS: tuple[str, ...] = ("realtime", "fast", "lockstep")
PARTS: tuple[str, ...] = ("both", "engine", "vehicle")

#: Codes of ``state`` fields (those of :class:`plant.protocol.State`).
STATE_NAMES: Mapping[int, str] = {int(s): s.name.lower() for s in State}

#: Codes of ``PLANT_REPLY.code`` (those of :class:`plant.protocol.Code`).
REPLY_NAMES: Mapping[int, str] = {int(c): c.name.lower() for c in Code}


@dataclass(frozen=True, slots=True)
class FieldDef:
    """One field (DBC signal) of a message.

    Attributes
    ----------
    name : str
        Field name; for dictionary signals the signal name itself.
    start : int
        Start bit (little-endian numbering).
    length : int
        Bit length.
    scale, offset : float
        ``value = raw * scale + offset``.
    minimum, maximum : float
        Physical range.
    unit : str
        Unit.
    comment : str
        Description (DBC comment).
    signal : str or None
        The :mod:`plant.signals` name when the field carries a dictionary signal.
    choices : mapping of int to str, optional
        Value table for enumerations.
    nullable : bool
        Whether the all-ones raw value means "not available".
    """

    name: str
    start: int
    length: int
    scale: float = 1.0
    offset: float = 0.0
    minimum: float = 0.0
    maximum: float = 1.0
    unit: str = ""
    comment: str = ""
    signal: str | None = None
    choices: Mapping[int, str] | None = None
    nullable: bool = False

    @property
    def raw_max(self) -> int:
        """Largest raw value of the field's bit length."""
        return (1 << self.length) - 1


@dataclass(frozen=True, slots=True)
class MessageDef:
    """One CAN message of the plant database.

    Attributes
    ----------
    name : str
        Message name (``PLANT_AIR_1``).
    frame_id : int
        11-bit identifier, also the E2E data id.
    sender : {"PLANT", "BENCH"}
        Node that transmits it.
    kind : str
        ``measurement``, ``cycle``, ``time``, ``status``, ``info``, ``reply`` (plant to
        bench), ``heartbeat``, ``command`` or ``setpoint`` (bench to plant).
    cycle_ms : int or None
        Cycle time (``GenMsgCycleTime``); ``None`` for event messages.
    fields : tuple of FieldDef
        The payload fields (E2E header excluded).
    comment : str
        Description.
    group : str
        The dictionary ``can_message`` a split message came from.
    """

    name: str
    frame_id: int
    sender: Sender
    kind: Kind
    cycle_ms: int | None
    fields: tuple[FieldDef, ...]
    comment: str = ""
    group: str = ""
    field_index: Mapping[str, FieldDef] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "field_index", {f.name: f for f in self.fields})

    @property
    def has_txn(self) -> bool:
        """Whether bits 12..15 hold a set-point transaction number."""
        return self.kind == "setpoint"


@dataclass(frozen=True, slots=True)
class Frame:
    """A decoded, checked frame.

    Attributes
    ----------
    name : str
        Message name.
    frame_id : int
        Identifier.
    counter : int
        Alive counter.
    txn : int
        Transaction number (0 for messages without one).
    values : dict
        Field name to physical value; nullable fields that are "not available" are absent.
    lost : int
        Frames of this message lost just before this one (receiver's counter check).
    """

    name: str
    frame_id: int
    counter: int
    txn: int
    values: dict[str, float]
    lost: int = 0


# ---------------------------------------------------------------------------------------
# Layout derivation
# ---------------------------------------------------------------------------------------


def _dict_field(sig: sigdict.Signal, start: int) -> FieldDef:
    return FieldDef(
        name=sig.name,
        start=start,
        length=sig.can_bits,
        scale=sig.resolution,
        offset=sig.low,
        minimum=sig.low,
        maximum=sig.high,
        unit=sig.unit,
        comment=sig.description,
        signal=sig.name,
        nullable=True,
    )


def _like(name: str, start: int, sig_name: str, comment: str) -> FieldDef:
    """A non-dictionary field with the scaling of a dictionary signal."""
    s = sigdict.get(sig_name)
    return FieldDef(
        name=name,
        start=start,
        length=s.can_bits,
        scale=s.resolution,
        offset=s.low,
        minimum=s.low,
        maximum=s.high,
        unit=s.unit,
        comment=comment,
    )


def _flag(name: str, start: int, comment: str) -> FieldDef:
    return FieldDef(name=name, start=start, length=1, comment=comment)


def _uint(
    name: str,
    start: int,
    length: int,
    comment: str,
    *,
    scale: float = 1.0,
    unit: str = "",
    choices: Mapping[int, str] | None = None,
    nullable: bool = False,
) -> FieldDef:
    raw_max = (1 << length) - 1 - (1 if nullable else 0)
    return FieldDef(
        name=name,
        start=start,
        length=length,
        scale=scale,
        maximum=raw_max * scale,
        unit=unit,
        comment=comment,
        choices=choices,
        nullable=nullable,
    )


class _Packer:
    """Sequential bit allocator behind the E2E header."""

    def __init__(self, first: int = HEADER_BITS) -> None:
        self.pos = first
        self.fields: list[FieldDef] = []

    def room(self) -> int:
        return DLC * 8 - self.pos

    def add(self, make: Any, *args: Any, **kw: Any) -> None:
        f = make(*args[:1], self.pos, *args[1:], **kw)
        if f.length > self.room():
            raise ConfigError(
                f"CAN layout: field {f.name!r} does not fit into the message", key=f.name
            )
        self.fields.append(f)
        self.pos += f.length


def _measurement_groups() -> list[tuple[str, list[sigdict.Signal]]]:
    groups: dict[str, list[sigdict.Signal]] = {}
    for s in sigdict.SIGNALS:
        groups.setdefault(s.can_message, []).append(s)
    # a message whose signals are all set-point only is a command message (bench -> plant)
    return [(g, ss) for g, ss in groups.items() if any(s.kind != "setpoint" for s in ss)]


def _split(group: str, sigs: Sequence[sigdict.Signal]) -> list[tuple[str, list[FieldDef]]]:
    parts: list[list[FieldDef]] = []
    cur: list[FieldDef] = []
    pos = HEADER_BITS
    for s in sigs:
        if s.can_bits > DLC * 8 - HEADER_BITS:
            raise ConfigError(
                f"signal {s.name!r} needs {s.can_bits} bits, more than a frame", key=s.name
            )
        if pos + s.can_bits > DLC * 8:
            parts.append(cur)
            cur, pos = [], HEADER_BITS
        cur.append(_dict_field(s, pos))
        pos += s.can_bits
    parts.append(cur)
    if len(parts) == 1:
        return [(group, parts[0])]
    return [(f"{group}_{i + 1}", p) for i, p in enumerate(parts)]


#: Set-point staging messages in mask-bit order.
SETPOINT_MESSAGES: tuple[str, ...] = (
    "BENCH_DYNO",
    "PLANT_DEMAND",
    "BENCH_OVERRIDE_1",
    "BENCH_OVERRIDE_2",
    "BENCH_COUPLING",
)


def _command_messages() -> list[MessageDef]:
    msgs: list[MessageDef] = []
    p = _Packer()
    p = _Packer(16)
    p.add(_uint, "request", 8, "Request number; 0 = no reply wanted")
    msgs.append(
        MessageDef(
            "BENCH_HEARTBEAT",
            0x100,
            "BENCH",
            "heartbeat",
            50,
            tuple(p.fields),
            "Heartbeat of the automation system (feeds the plant's watchdog)",
        )
    )
    p = _Packer(16)
    p.add(_uint, "command", 8, "Command code", choices=COMMAND_NAMES)
    p.add(_uint, "request", 8, "Request number, echoed in PLANT_REPLY; txn for 'set'")
    p.add(
        _uint,
        "arg",
        32,
        "Argument: 'step': steps (bits 0..23) and mask of staged "
        "set-point frames (bits 24..28); 'set': mask of staged frames",
    )
    msgs.append(
        MessageDef(
            "BENCH_COMMAND",
            0x101,
            "BENCH",
            "command",
            None,
            tuple(p.fields),
            "Command to the plant: arm, disarm, reset, step, status, set",
        )
    )

    first = HEADER_BITS + TXN_BITS
    p = _Packer(first)
    p.add(_uint, "dyno_mode", 3, "Dyno mode (0 keeps the current one)", choices=DYNO_MODE_NAMES)
    p.add(_flag, "dyno_value_valid", "dyno_value is given")
    p.add(
        FieldDef,
        "dyno_value",
        17,
        scale=0.1,
        offset=-1000.0,
        minimum=-1000.0,
        maximum=8000.0,
        unit="rpm/Nm",
        comment="Dyno set-point: speed in rpm (speed mode) or load torque in Nm (torque mode)",
    )
    msgs.append(
        MessageDef(
            "BENCH_DYNO",
            0x110,
            "BENCH",
            "setpoint",
            None,
            tuple(p.fields),
            "Set-point frame: dyno mode and value",
        )
    )

    p = _Packer(first)
    p.add(_flag, "pedal_pct_valid", "pedal_pct is given")
    pedal = sigdict.get("pedal_pct")
    p.fields.append(_dict_field(pedal, p.pos))
    p.pos += pedal.can_bits
    p.add(_flag, "torque_demand_nm_valid", "torque_demand_nm is given")
    p.add(_like, "torque_demand_nm", "torque_nm", "Engine torque demand to the ECU")
    p.add(_flag, "vehicle_speed_demand_kmh_valid", "vehicle_speed_demand_kmh is given")
    p.add(_like, "vehicle_speed_demand_kmh", "vehicle_kmh", "Vehicle speed demand (driver)")
    msgs.append(
        MessageDef(
            "PLANT_DEMAND",
            0x111,
            "BENCH",
            "setpoint",
            None,
            tuple(p.fields),
            "Set-point frame: pedal, torque and vehicle speed demands",
            group="PLANT_DEMAND",
        )
    )

    for name, fid, factors, clear in (
        ("BENCH_OVERRIDE_1", 0x112, ("fuel_mg", "soi_deg", "rail_bar"), False),
        ("BENCH_OVERRIDE_2", 0x113, ("egr_pct", "vgt_pct"), True),
    ):
        p = _Packer(first)
        for fac in factors:
            p.add(_flag, f"{fac}_valid", f"override {fac}")
            p.add(_like, fac, fac, f"Calibration override: {sigdict.get(fac).description}")
        if clear:
            for fac in sigdict.FACTORS:
                p.add(_flag, f"clear_{fac}", f"release the override of {fac}")
        msgs.append(
            MessageDef(
                name,
                fid,
                "BENCH",
                "setpoint",
                None,
                tuple(p.fields),
                "Set-point frame: ECU calibration factor overrides",
            )
        )

    p = _Packer(first)
    p.add(_flag, "engine_speed_rpm_valid", "engine_speed_rpm is given")
    p.add(_like, "engine_speed_rpm", "speed_rpm", "Coupled engine speed (split operation)")
    p.add(_flag, "engine_torque_nm_valid", "engine_torque_nm is given")
    p.add(_like, "engine_torque_nm", "torque_nm", "Coupled engine torque (split operation)")
    msgs.append(
        MessageDef(
            "BENCH_COUPLING",
            0x114,
            "BENCH",
            "setpoint",
            None,
            tuple(p.fields),
            "Set-point frame: engine speed and torque of a coupled engine",
        )
    )
    return msgs


def _plant_messages() -> list[MessageDef]:
    msgs: list[MessageDef] = []
    p = _Packer()
    p.add(_uint, "request", 8, "Request number of the command answered")
    p.add(_uint, "command", 8, "Command code answered", choices=COMMAND_NAMES)
    p.add(_uint, "code", 8, "Result code (0 = ok)", choices=REPLY_NAMES)
    p.add(
        _uint,
        "state",
        2,
        "State after the command (3 = not given)",
        choices={**STATE_NAMES, 3: "not_given"},
    )
    p.add(
        _uint,
        "detail",
        26,
        "Detail: revision after 'set'; missing staged frames mask when "
        "'set' is incomplete (code bad_request); step number after 'step'",
    )
    msgs.append(
        MessageDef(
            "PLANT_REPLY",
            0x180,
            "PLANT",
            "reply",
            None,
            tuple(p.fields),
            "Answer to a BENCH_COMMAND",
        )
    )
    p = _Packer()
    p.add(_uint, "state", 2, "State machine", choices=STATE_NAMES)
    p.add(_flag, "safe", "plant in its safe state")
    p.add(_flag, "watchdog_armed", "watchdog armed")
    p.add(_flag, "watchdog_tripped", "watchdog tripped (latched until reset)")
    p.add(_uint, "watchdog_trips", 8, "Watchdog trips since start (saturating)", nullable=True)
    p.add(_uint, "revision", 16, "Input revision (wraps)")
    p.add(_uint, "overruns", 16, "Real-time overruns (saturating)", nullable=True)
    msgs.append(
        MessageDef(
            "PLANT_STATUS_1",
            0x181,
            "PLANT",
            "status",
            SLOW_MS,
            tuple(p.fields),
            "Plant status: state machine, watchdog, pacing",
        )
    )
    p = _Packer()
    for s in sigdict.SIGNALS:
        p.add(_flag, f"limit_{s.name}", f"{s.name} outside its range in the last sample")
    p.add(
        _uint, "lateness_p99_us", 16, "Pacing lateness p99 (saturating)", unit="us", nullable=True
    )
    msgs.append(
        MessageDef(
            "PLANT_STATUS_2",
            0x182,
            "PLANT",
            "status",
            SLOW_MS,
            tuple(p.fields),
            "Plant status: limit flags, pacing lateness",
        )
    )
    p = _Packer()
    p.add(_uint, "clock", 2, "Clock mode", choices=dict(enumerate(CLOCKS)))
    p.add(_uint, "part", 2, "Plant part served", choices=dict(enumerate(PARTS)))
    p.add(_uint, "dt_us", 16, "Base step", unit="us")
    p.add(_uint, "stream_hz", 14, "Stream rate", scale=0.1, unit="Hz")
    p.add(_uint, "watchdog_ms", 9, "Watchdog timeout", scale=10.0, unit="ms")
    p.add(_uint, "max_speedup", 9, "Fast clock: speed-up cap (0 = none)", scale=0.5)
    msgs.append(
        MessageDef(
            "PLANT_INFO",
            0x183,
            "PLANT",
            "info",
            None,
            tuple(p.fields),
            "Server description, sent before the reply to 'hello'",
        )
    )
    fid = 0x200
    for group, sigs in _measurement_groups():
        cycle = SLOW_MS if group in SLOW_MEASUREMENTS else FAST_MS
        for name, fields in _split(group, sigs):
            msgs.append(
                MessageDef(
                    name,
                    fid,
                    "PLANT",
                    "measurement",
                    cycle,
                    tuple(fields),
                    f"Measurements ({group})",
                    group=group,
                )
            )
            fid += 1
    p = _Packer()
    p.add(_uint, "step", 32, "Base steps since the start or the last simulation reset (wraps)")
    p.add(_uint, "revision", 16, "Input revision: +1 per applied set-point (wraps)")
    msgs.append(
        MessageDef(
            "PLANT_CYCLE",
            0x2F0,
            "PLANT",
            "cycle",
            FAST_MS,
            tuple(p.fields),
            "Step and input revision of the stream cycle (sent before PLANT_TIME)",
        )
    )
    p = _Packer()
    p.add(_uint, "time_s", 40, "Simulation time", scale=1e-6, unit="s")
    p.add(_uint, "state", 2, "State machine", choices=STATE_NAMES)
    p.add(_flag, "safe", "plant in its safe state")
    msgs.append(
        MessageDef(
            "PLANT_TIME",
            0x2F1,
            "PLANT",
            "time",
            FAST_MS,
            tuple(p.fields),
            "Closes a stream cycle: the frames before it belong to this time",
        )
    )
    return msgs


@functools.cache
def layout() -> tuple[MessageDef, ...]:
    """All messages of the plant database, derived from :mod:`plant.signals`."""
    msgs = tuple(_command_messages() + _plant_messages())
    ids = [m.frame_id for m in msgs]
    if len(set(ids)) != len(ids):
        raise ConfigError("CAN layout: duplicate frame ids")
    return msgs


@functools.cache
def _by_name() -> dict[str, MessageDef]:
    return {m.name: m for m in layout()}


@functools.cache
def _by_id() -> dict[int, MessageDef]:
    return {m.frame_id: m for m in layout()}


def message(name_or_id: str | int) -> MessageDef:
    """Return the message called ``name_or_id`` (or with that frame id).

    Raises
    ------
    ConfigError
        If there is no such message; the message lists the valid names.
    """
    table: Mapping[Any, MessageDef] = _by_id() if isinstance(name_or_id, int) else _by_name()
    try:
        return table[name_or_id]
    except KeyError:
        raise ConfigError(
            f"unknown CAN message {name_or_id!r}; valid: {', '.join(_by_name())}",
            key=str(name_or_id),
        ) from None


def measurement_messages() -> tuple[MessageDef, ...]:
    """The measurement messages, in frame-id order."""
    return tuple(m for m in layout() if m.kind == "measurement")


def signal_location(name: str) -> tuple[MessageDef, FieldDef]:
    """Message and field carrying measured dictionary signal ``name``."""
    for m in measurement_messages():
        f = m.field_index.get(name)
        if f is not None:
            return m, f
    raise SignalError(
        f"signal {name!r} is not carried by a CAN measurement message",
        signal=name,
        valid=MEASURED_ON_CAN,
    )


MEASURED_ON_CAN: tuple[str, ...] = tuple(s.name for s in sigdict.SIGNALS if s.kind != "setpoint")


# ---------------------------------------------------------------------------------------
# DBC
# ---------------------------------------------------------------------------------------


def _can_signal(f: FieldDef) -> CanSignal:
    is_int = float(f.scale).is_integer() and float(f.offset).is_integer()
    scale: float = int(f.scale) if is_int else f.scale
    offset: float = int(f.offset) if is_int else f.offset
    conv = BaseConversion.factory(
        scale=scale, offset=offset, choices=dict(f.choices) if f.choices else None
    )
    comment = f.comment
    if f.nullable:
        comment += f" (raw {f.raw_max} = not available)"
    return CanSignal(
        name=f.name,
        start=f.start,
        length=f.length,
        byte_order="little_endian",
        is_signed=False,
        conversion=conv,
        minimum=f.minimum,
        maximum=f.maximum,
        unit=f.unit or None,
        comment=comment,
        receivers=["BENCH"] if f.signal else None,
    )


def _header(m: MessageDef) -> list[CanSignal]:
    out = [
        CanSignal(
            "e2e_crc",
            0,
            8,
            comment="CRC-8/SAE-J1850 over data id (= frame id, low "
            "byte then high byte) and bytes 1..7",
            minimum=0,
            maximum=255,
        ),
        CanSignal(
            "e2e_counter", 8, 4, comment="Alive counter 0..14 (15 invalid)", minimum=0, maximum=14
        ),
    ]
    if m.has_txn:
        out.append(
            CanSignal(
                "txn", 12, TXN_BITS, comment="Set-point transaction number", minimum=0, maximum=15
            )
        )
    return out


def _can_message(m: MessageDef) -> Message:
    receiver = "BENCH" if m.sender == "PLANT" else "PLANT"
    sigs = _header(m) + [_can_signal(f) for f in m.fields]
    for s in sigs:
        s.receivers = [receiver]
    return Message(
        frame_id=m.frame_id,
        name=m.name,
        length=DLC,
        signals=sigs,
        senders=[m.sender],
        cycle_time=m.cycle_ms,
        comment=m.comment,
        strict=True,
    )


@functools.cache
def database() -> Database:
    """The cantools database of every plant message (built from :func:`layout`)."""
    return Database(
        messages=[_can_message(m) for m in layout()],
        nodes=[
            Node("PLANT", comment="HIL plant server"),
            Node("BENCH", comment="Automation system / PlantClient"),
        ],
        version="hil-calibrate plant 1",
    )


def dbc_string() -> str:
    """The DBC text of :func:`database` (LF line ends)."""
    return database().as_dbc_string().replace("\r\n", "\n")


def write_dbc(path: str | os.PathLike[str]) -> Path:
    """Write the DBC file atomically (temporary file then rename); return its path."""
    target = Path(path)
    text = dbc_string()
    return atomic_write_text(target, text)


def load_dbc(path: str | os.PathLike[str]) -> Database:
    """Load a DBC file with cantools."""
    return cantools.database.load_file(str(path), database_format="dbc")


def default_dbc_path() -> Path:
    """Path of the shipped ``plant.dbc``."""
    return Path(__file__).with_name("plant.dbc")


# ---------------------------------------------------------------------------------------
# E2E and codec
# ---------------------------------------------------------------------------------------


@functools.cache
def _crc_table() -> tuple[int, int, tuple[int, ...]]:
    """(init, final XOR, 256-entry table) of CRC-8/SAE-J1850, from the ``crc`` package.

    The table is the package's CRC of each single byte with the same polynomial and a zero
    init / XOR; a pure table lookup is both faster than ``crc.Calculator`` and thread-safe
    (the calculator keeps its register in the object).
    """
    cfg = crc.Crc8.SAEJ1850.value
    bare = crc.Calculator(
        crc.Configuration(
            width=8,
            polynomial=cfg.polynomial,
            init_value=0,
            final_xor_value=0,
            reverse_input=False,
            reverse_output=False,
        )
    )
    table = tuple(int(bare.checksum(bytes([i]))) for i in range(256))
    return int(cfg.init_value), int(cfg.final_xor_value), table


def e2e_crc(data_id: int, body: bytes) -> int:
    """CRC-8/SAE-J1850 over ``data_id`` (low, high byte) and ``body`` (frame bytes 1..7)."""
    reg, xor_out, table = _crc_table()
    reg = table[reg ^ (data_id & 0xFF)]
    reg = table[reg ^ ((data_id >> 8) & 0xFF)]
    for byte in body:
        reg = table[reg ^ byte]
    return reg ^ xor_out


def _bad_value(msg: str, f: FieldDef, value: Any) -> SignalError:
    return SignalError(f"CAN {msg}.{f.name}: value {value!r} is not a number", signal=f.name)


@functools.cache
def _plan(name: str) -> tuple[MessageDef, Message]:
    m = message(name)
    return m, database().get_message_by_frame_id(m.frame_id)


def encode(name: str, values: Mapping[str, float], *, counter: int, txn: int = 0) -> bytes:
    """Encode message ``name`` with its E2E header.

    Parameters
    ----------
    name : str
        Message name.
    values : mapping
        Field name to physical value; values are clamped to the field's range. Missing
        nullable fields (dictionary signals) are sent as "not available"; other missing fields
        as zero. NaN means "not available" for nullable fields.
    counter : int
        Alive counter, taken modulo :data:`COUNTER_MODULO`.
    txn : int
        Transaction number of set-point frames (0..15).

    Returns
    -------
    bytes
        The 8 data bytes.

    Raises
    ------
    SignalError
        For a field the message does not have (naming it) or a value that is not a number.
    """
    m, cmsg = _plan(name)
    index = m.field_index
    for key in values:
        if key not in index:
            raise SignalError(
                f"CAN message {name} has no field {key!r}; valid: {', '.join(index)}",
                signal=key,
                valid=index,
            )
    raw: dict[str, int] = {"e2e_crc": 0, "e2e_counter": int(counter) % COUNTER_MODULO}
    if m.has_txn:
        raw["txn"] = int(txn) & 0xF
    for f in m.fields:
        value = values.get(f.name)
        if value is None:
            raw[f.name] = f.raw_max if f.nullable else 0
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise _bad_value(name, f, value) from None
        if v != v:  # NaN
            if not f.nullable:
                raise SignalError(f"CAN {name}.{f.name}: value is NaN", signal=f.name)
            raw[f.name] = f.raw_max
            continue
        v = f.minimum if v < f.minimum else (f.maximum if v > f.maximum else v)
        r = round((v - f.offset) / f.scale)
        top = f.raw_max - 1 if f.nullable else f.raw_max
        raw[f.name] = 0 if r < 0 else (top if r > top else r)
    data = bytearray(cmsg.encode(raw, scaling=False, padding=False, strict=False))
    data[0] = e2e_crc(m.frame_id, bytes(data[1:]))
    return bytes(data)


def check_frame(frame_id: int, data: bytes) -> MessageDef:
    """Check id, DLC, CRC and counter value of a frame without reading any field.

    Raises
    ------
    FrameError
        Reason ``unknown_id``, ``dlc``, ``crc`` or ``counter``.
    """
    m = _by_id().get(frame_id)
    if m is None:
        raise FrameError(
            "unknown_id",
            f"CAN frame id 0x{frame_id:X} is not in the plant database",
            frame=bytes(data),
        )
    if len(data) != DLC:
        raise FrameError("dlc", f"CAN {m.name}: DLC {len(data)}, expected {DLC}", frame=bytes(data))
    want = e2e_crc(frame_id, bytes(data[1:]))
    if data[0] != want:
        raise FrameError(
            "crc", f"CAN {m.name}: CRC 0x{data[0]:02X}, expected 0x{want:02X}", frame=bytes(data)
        )
    if data[1] & 0x0F == 0x0F:
        raise FrameError("counter", f"CAN {m.name}: alive counter 15 is invalid", frame=bytes(data))
    return m


def decode(frame_id: int, data: bytes) -> Frame:
    """Check (:func:`check_frame`) and decode one frame.

    Returns
    -------
    Frame
        Physical values by field name; "not available" fields are left out.

    Raises
    ------
    FrameError
        If a check fails (no field is read then).
    """
    m = check_frame(frame_id, data)
    cmsg = database().get_message_by_frame_id(frame_id)
    raw = cmsg.decode(bytes(data), decode_choices=False, scaling=False)
    values: dict[str, float] = {}
    for f in m.fields:
        r = int(raw[f.name])
        if f.nullable and r == f.raw_max:
            continue
        values[f.name] = r * f.scale + f.offset
    return Frame(m.name, frame_id, int(raw["e2e_counter"]), int(raw.get("txn", 0)), values)


# ---------------------------------------------------------------------------------------
# Receiver: sequence checks and counts
# ---------------------------------------------------------------------------------------


class E2EReceiver:
    """Check frames from one sender and count results by reason.

    Parameters
    ----------
    sender : {"PLANT", "BENCH"}
        Accept only messages this node sends; frames of the other direction (for instance
        one's own frames echoed by the bus) are ignored and counted as ``other_direction``.
    max_delta : int
        Largest counter step accepted (1 accepts only consecutive frames; 2, the default,
        tolerates one lost frame, which is counted in ``lost``).

    Attributes
    ----------
    counts : collections.Counter
        ``ok``, ``initial``, ``resync``, ``lost`` (frames missing, from counter gaps),
        and the rejections ``unknown_id``, ``dlc``, ``crc``, ``counter``, ``repeated``,
        ``wrong_sequence``; ``other_direction`` for ignored frames.
    """

    REJECTIONS = ("unknown_id", "dlc", "crc", "counter", "repeated", "wrong_sequence")

    def __init__(self, sender: Sender, *, max_delta: int = 2) -> None:
        if not 1 <= max_delta <= COUNTER_MODULO - 1:
            raise ConfigError(
                f"max_delta must be 1..{COUNTER_MODULO - 1}, got {max_delta}", key="max_delta"
            )
        self.sender = sender
        self.max_delta = max_delta
        self.counts: Counter[str] = Counter()
        self._last: dict[int, int] = {}
        self._candidate: dict[int, int] = {}

    @property
    def rejected(self) -> int:
        """Total rejected frames."""
        return sum(self.counts[r] for r in self.REJECTIONS)

    def reset(self) -> None:
        """Forget the counter history (counts are kept)."""
        self._last.clear()
        self._candidate.clear()

    def forget(self, frame_id: int) -> None:
        """Forget the counter history of one message (its sender restarted)."""
        self._last.pop(frame_id, None)
        self._candidate.pop(frame_id, None)

    def accept(self, frame_id: int, data: bytes) -> Frame | None:
        """Check one frame; return it decoded, or ``None`` when rejected or ignored."""
        try:
            return self.check(frame_id, data)
        except FrameError as exc:
            log.debug("rejected CAN frame: %s", exc)
            return None

    def check(self, frame_id: int, data: bytes) -> Frame | None:
        """Check one frame; return it decoded, ``None`` for the other direction.

        Raises
        ------
        FrameError
            When rejected; ``reason`` is the count key.
        """
        m = _by_id().get(frame_id)
        if m is not None and m.sender != self.sender:
            self.counts["other_direction"] += 1
            return None
        try:
            m = check_frame(frame_id, data)
        except FrameError as exc:
            self.counts[exc.reason] += 1
            raise
        counter = data[1] & 0x0F
        last = self._last.get(frame_id)
        lost = 0
        if last is None:
            self.counts["initial"] += 1
        else:
            delta = (counter - last) % COUNTER_MODULO
            if delta == 0:
                self.counts["repeated"] += 1
                raise FrameError("repeated", f"CAN {m.name}: counter {counter} repeated")
            if delta > self.max_delta:
                cand = self._candidate.get(frame_id)
                if cand is not None and (counter - cand) % COUNTER_MODULO == 1:
                    self.counts["resync"] += 1
                    self._candidate.pop(frame_id, None)
                else:
                    self.counts["wrong_sequence"] += 1
                    self._candidate[frame_id] = counter
                    raise FrameError(
                        "wrong_sequence", f"CAN {m.name}: counter {counter} after {last}"
                    )
            else:
                lost = delta - 1
                self.counts["ok"] += 1
                self.counts["lost"] += lost
        frame = decode(frame_id, data)
        self._last[frame_id] = counter
        self._candidate.pop(frame_id, None)
        if lost:
            frame = Frame(frame.name, frame.frame_id, frame.counter, frame.txn, frame.values, lost)
        return frame


class AliveCounters:
    """Transmit-side alive counters, one per message."""

    def __init__(self) -> None:
        self._next: dict[str, int] = {}

    def next(self, name: str) -> int:
        """Counter for the next frame of ``name`` (0..14, wrapping)."""
        c = self._next.get(name, 0)
        self._next[name] = (c + 1) % COUNTER_MODULO
        return c


# ---------------------------------------------------------------------------------------
# Measurements and set-points <-> frames
# ---------------------------------------------------------------------------------------


def measurement_frames(
    values: Mapping[str, float], *, include_slow: bool = True
) -> list[tuple[str, dict[str, float]]]:
    """Split a measurement dict into (message, field values) pairs.

    Names not on CAN (``time_s`` and friends) are ignored; signals missing from ``values`` are
    sent as "not available". Slow messages are left out when ``include_slow`` is false.
    """
    out = []
    for m in measurement_messages():
        if not include_slow and (m.cycle_ms or FAST_MS) > FAST_MS:
            continue
        out.append((m.name, {f.name: values[f.name] for f in m.fields if f.name in values}))
    return out


_PLAIN_SETPOINTS = {
    "pedal_pct": "PLANT_DEMAND",
    "torque_demand_nm": "PLANT_DEMAND",
    "vehicle_speed_demand_kmh": "PLANT_DEMAND",
    "engine_speed_rpm": "BENCH_COUPLING",
    "engine_torque_nm": "BENCH_COUPLING",
}
#: Keywords of :func:`setpoint_frames` (those of ``Plant.set_inputs``).
SETPOINT_KEYWORDS: tuple[str, ...] = (
    "dyno_mode",
    "dyno_value",
    *_PLAIN_SETPOINTS,
    "overrides",
    "clear_overrides",
)


def _override_message(factor: str) -> str:
    for name in ("BENCH_OVERRIDE_1", "BENCH_OVERRIDE_2"):
        if factor in message(name).field_index:
            return name
    raise SignalError(f"{factor!r} is not a calibration factor", signal=factor)  # pragma: no cover


def setpoint_frames(setpoints: Mapping[str, Any]) -> tuple[list[tuple[str, dict[str, float]]], int]:
    """Turn ``Plant.set_inputs`` keywords into set-point frames.

    Parameters
    ----------
    setpoints : mapping
        Keywords of ``Plant.set_inputs``: ``dyno_mode``, ``dyno_value``, ``torque_demand_nm``,
        ``pedal_pct``, ``overrides`` (factor -> value), ``clear_overrides`` (``True`` or
        factor names), ``vehicle_speed_demand_kmh``, ``engine_speed_rpm``,
        ``engine_torque_nm``. ``None`` values are ignored.

    Returns
    -------
    frames : list of (message name, field values)
        In :data:`SETPOINT_MESSAGES` order.
    mask : int
        Bit ``i`` set when ``SETPOINT_MESSAGES[i]`` is among the frames (the ``arg`` of the
        ``set`` command).

    Raises
    ------
    SignalError
        For an unknown keyword, dyno mode or factor (naming it), or a non-finite value.
    """
    staged: dict[str, dict[str, float]] = {}
    for key, value in setpoints.items():
        if value is None or (key == "clear_overrides" and value is False):
            continue
        if key == "dyno_mode":
            if value not in DYNO_MODES or value == "keep":
                raise SignalError(
                    f"unknown dyno_mode {value!r}; valid: off, speed, torque, vehicle",
                    signal="dyno_mode",
                )
            staged.setdefault("BENCH_DYNO", {})["dyno_mode"] = DYNO_MODES[value]
        elif key == "dyno_value":
            _check_numbers({"dyno_value": value})
            staged.setdefault("BENCH_DYNO", {}).update(dyno_value=float(value), dyno_value_valid=1)
        elif key in _PLAIN_SETPOINTS:
            _check_numbers({key: value})
            staged.setdefault(_PLAIN_SETPOINTS[key], {}).update(
                {key: float(value), f"{key}_valid": 1}
            )
        elif key == "overrides":
            sigdict.check_values(value, allowed=sigdict.FACTORS)
            for fac, v in value.items():
                staged.setdefault(_override_message(fac), {}).update(
                    {fac: float(v), f"{fac}_valid": 1}
                )
        elif key == "clear_overrides":
            names = (
                sigdict.FACTORS
                if value is True
                else ([value] if isinstance(value, str) else list(value))
            )
            for fac in names:
                if fac not in sigdict.FACTORS:
                    raise SignalError(
                        f"unknown factor {fac!r} in clear_overrides; valid: "
                        f"{', '.join(sigdict.FACTORS)}",
                        signal=fac,
                        valid=sigdict.FACTORS,
                    )
                staged.setdefault("BENCH_OVERRIDE_2", {})[f"clear_{fac}"] = 1
        else:
            raise SignalError(
                f"unknown set-point {key!r}; valid: {', '.join(SETPOINT_KEYWORDS)}",
                signal=key,
                valid=SETPOINT_KEYWORDS,
            )
    frames = [(n, staged[n]) for n in SETPOINT_MESSAGES if n in staged]
    mask = sum(1 << i for i, n in enumerate(SETPOINT_MESSAGES) if n in staged)
    return frames, mask


def _check_numbers(values: Mapping[str, Any]) -> None:
    """Refuse non-numeric and non-finite values (names are the caller's business)."""
    sigdict.check_values(values, allowed=values.keys())


def setpoint_from_frames(frames: Iterable[Frame]) -> dict[str, Any]:
    """Inverse of :func:`setpoint_frames`: ``Plant.set_inputs`` keywords from decoded frames."""
    out: dict[str, Any] = {}
    overrides: dict[str, float] = {}
    clear: list[str] = []
    for fr in frames:
        v = fr.values
        if fr.name == "BENCH_DYNO":
            mode = int(v.get("dyno_mode", 0))
            if mode:
                if mode not in DYNO_MODE_NAMES:
                    raise FrameError("value", f"CAN BENCH_DYNO: unknown dyno mode {mode}")
                out["dyno_mode"] = DYNO_MODE_NAMES[mode]
            if v.get("dyno_value_valid"):
                out["dyno_value"] = v["dyno_value"]
        elif fr.name in ("PLANT_DEMAND", "BENCH_COUPLING"):
            for key, where in _PLAIN_SETPOINTS.items():
                if where == fr.name and v.get(f"{key}_valid") and key in v:
                    out[key] = v[key]
        elif fr.name in ("BENCH_OVERRIDE_1", "BENCH_OVERRIDE_2"):
            for fac in sigdict.FACTORS:
                if v.get(f"{fac}_valid") and fac in v:
                    overrides[fac] = v[fac]
                if v.get(f"clear_{fac}"):
                    clear.append(fac)
    if clear:
        out["clear_overrides"] = True if len(clear) == len(sigdict.FACTORS) else clear
    if overrides:
        out["overrides"] = overrides
    return out


# ---------------------------------------------------------------------------------------
# Script entry: python -m plant.can --write-dbc plant/plant.dbc
# ---------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Write or check the DBC file; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m plant.can", description="Generate or check the plant's DBC file."
    )
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write-dbc", metavar="PATH", help="write the DBC file")
    group.add_argument(
        "--check-dbc", metavar="PATH", help="exit 1 when PATH differs from the generated DBC"
    )
    args = parser.parse_args(argv)
    if args.write_dbc:
        path = write_dbc(args.write_dbc)
        sys.stdout.write(f"wrote {path} ({len(layout())} messages)\n")
        return 0
    current = Path(args.check_dbc).read_bytes().decode("utf-8")
    if current != dbc_string():
        sys.stderr.write(
            f"{args.check_dbc} is out of date; regenerate with "
            f"python -m plant.can --write-dbc {args.check_dbc}\n"
        )
        return 1
    sys.stdout.write(f"{args.check_dbc} is current\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
