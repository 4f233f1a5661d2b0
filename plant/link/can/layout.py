"""The plant's CAN message layout (pure data: no bus, no bytes).

Every message is a classic CAN data frame of 8 bytes with an 11-bit identifier: the E2E header
(CRC byte, alive-counter nibble, see :mod:`plant.link.can.e2e`), then the message's fields,
little-endian (Intel), packed without gaps in table order. Measurement messages are derived
from :mod:`plant.signals` (range as offset, resolution as factor, split into ``<NAME>_1``,
``<NAME>_2`` ... when they do not fit); command, set-point and status messages are declared
here. See the package docstring for the full description.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from plant import signals as sigdict
from plant.errors import ConfigError, SignalError
from plant.link.protocol import Code, State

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

#: Codes of ``state`` fields (those of :class:`plant.link.protocol.State`).
STATE_NAMES: Mapping[int, str] = {int(s): s.name.lower() for s in State}

#: Codes of ``PLANT_REPLY.code`` (those of :class:`plant.link.protocol.Code`).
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


def _link_commands() -> list[MessageDef]:
    """Heartbeat and command (bench -> plant): the same for every plant."""
    msgs: list[MessageDef] = []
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
    return msgs


def _setpoint_messages() -> list[MessageDef]:
    """The car diesel's set-point staging frames (bench -> plant)."""
    msgs: list[MessageDef] = []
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


def _command_messages() -> list[MessageDef]:
    return _link_commands() + _setpoint_messages()


def _link_replies() -> list[MessageDef]:
    """Reply, status and server info (plant -> bench)."""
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
    return msgs


def _measurements() -> list[MessageDef]:
    """Measurement messages from the signal dictionary (plant -> bench)."""
    msgs: list[MessageDef] = []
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
    return msgs


def _link_cycle() -> list[MessageDef]:
    """Cycle and time frames closing each stream cycle (plant -> bench)."""
    msgs: list[MessageDef] = []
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


def _plant_messages() -> list[MessageDef]:
    return _link_replies() + _measurements() + _link_cycle()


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


def message_by_id(frame_id: int) -> MessageDef | None:
    """The message with identifier ``frame_id``, or None when the database has none."""
    return _by_id().get(frame_id)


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
