"""CAN database of any plant of the family, generated from its signals.

The link messages (heartbeat, command, reply, status, server info, cycle and time frames) are
those of every plant; the measurement messages carry the plant's outputs and the set-point
frames its inputs, each packed from the :class:`plant.family.PlantSignal` range and
resolution (``raw = round((value - min) / resolution)``, all ones = not available), in
declaration order, split into ``<PLANT>_MEAS_1``, ``_2`` ... / ``<PLANT>_SET_1`` ... where
a frame is full. Each set-point field has a ``<name>_valid`` flag. The car diesel keeps its
hand-made database (:func:`plant.link.can.layout.layout`, the shipped ``plant.dbc``).

``layout_hash(plant)`` (CRC-32 of the DBC text) identifies the layout on both sides.
``python -m plant.link.can --model NAME --write-dbc FILE`` writes a plant's DBC.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Iterable, Mapping
from functools import cached_property
from typing import Any

from cantools.database.can import Database, Node

from plant.errors import ConfigError, SignalError
from plant.family import PlantModel, PlantSignal
from plant.link.can.codec import Frame, decode_message, encode_message
from plant.link.can.dbc import _can_message
from plant.link.can.e2e import AliveCounters, check_frame
from plant.link.can.layout import (
    CLOCKS,
    COMMAND_NAMES,
    COMMANDS,
    COUNTER_MODULO,
    DLC,
    FAST_MS,
    HEADER_BITS,
    PARTS,
    REPLY_NAMES,
    SLOW_MS,
    STATE_NAMES,
    TXN_BITS,
    FieldDef,
    MessageDef,
    _flag,
    _link_commands,
    _link_cycle,
    _link_replies,
)
from plant.link.can.receiver import E2EReceiver

#: First frame id of the measurement messages / the set-point frames of a family plant.
MEAS_BASE_ID = 0x200
SET_BASE_ID = 0x120


def _bits(sig: PlantSignal) -> int:
    steps = round((sig.max - sig.min) / sig.resolution)
    return max(1, (steps + 1).bit_length())  # codes 0..steps, all ones = "not available"


def _field(sig: PlantSignal, start: int) -> FieldDef:
    return FieldDef(
        name=sig.name,
        start=start,
        length=_bits(sig),
        scale=sig.resolution,
        offset=sig.min,
        minimum=sig.min,
        maximum=sig.max,
        unit=sig.unit,
        comment=sig.description,
        signal=sig.name,
        choices=dict(enumerate(sig.values)) or None,
        nullable=True,
    )


def _pack(sigs: list[PlantSignal], first: int, valid_flags: bool) -> list[list[FieldDef]]:
    """Fields of ``sigs`` packed into frames (a new frame when one is full)."""
    frames: list[list[FieldDef]] = [[]]
    pos = first
    for s in sigs:
        need = _bits(s) + (1 if valid_flags else 0)
        if need > DLC * 8 - first:
            raise ConfigError(
                f"signal {s.name!r} needs {need} bits at resolution {s.resolution:g}, more "
                "than a classic CAN frame holds; coarsen its resolution",
                key=s.name,
            )
        if pos + need > DLC * 8:
            frames.append([])
            pos = first
        if valid_flags:
            frames[-1].append(_flag(f"{s.name}_valid", pos, f"{s.name} is given"))
            pos += 1
        frames[-1].append(_field(s, pos))
        pos += _bits(s)
    return [f for f in frames if f]


def _prefix(plant: PlantModel) -> str:
    return re.sub(r"[^A-Z0-9]+", "_", plant.name.upper()).strip("_") or "PLANT"


def plant_layout(plant: PlantModel) -> tuple[MessageDef, ...]:
    """Every message of ``plant``'s CAN database, in frame-id order."""
    pre = _prefix(plant)
    outs = list(plant.outputs())
    ins = list(plant.inputs())
    meas = _pack(outs, HEADER_BITS, valid_flags=False)
    sets = _pack(ins, HEADER_BITS + TXN_BITS, valid_flags=True)
    if len(sets) > 5:
        raise ConfigError(
            f"plant {plant.name!r}: its inputs need {len(sets)} set-point frames, the command "
            "mask holds 5",
            key=plant.name,
        )
    msgs = [*_link_commands(), *_link_replies(), *_link_cycle()]
    msgs = [m for m in msgs if m.name != "PLANT_STATUS_2"]  # its limit flags are the diesel's
    for k, fields in enumerate(sets):
        msgs.append(
            MessageDef(
                f"{pre}_SET_{k + 1}",
                SET_BASE_ID + k,
                "BENCH",
                "setpoint",
                None,
                tuple(fields),
                f"Set-point frame {k + 1} of {plant.name}",
            )
        )
    for k, fields in enumerate(meas):
        msgs.append(
            MessageDef(
                f"{pre}_MEAS_{k + 1}",
                MEAS_BASE_ID + k,
                "PLANT",
                "measurement",
                FAST_MS,
                tuple(fields),
                f"Measurements {k + 1} of {plant.name}",
                group=f"{pre}_MEAS",
            )
        )
    return tuple(sorted(msgs, key=lambda m: m.frame_id))


def plant_database(plant: PlantModel) -> Database:
    """The cantools database of ``plant`` (nodes PLANT and BENCH)."""
    return Database(
        messages=[_can_message(m) for m in plant_layout(plant)],
        nodes=[
            Node("PLANT", comment=f"HIL plant server: {plant.name}"),
            Node("BENCH", comment="Automation system / PlantClient"),
        ],
        version=f"{plant.name} {len(plant.signals())} signals",
    )


def plant_dbc(plant: PlantModel) -> str:
    """The DBC text of :func:`plant_database` (LF line ends)."""
    return plant_database(plant).as_dbc_string().replace("\r\n", "\n")


def layout_hash(plant: PlantModel) -> int:
    """CRC-32 of :func:`plant_dbc`: equal on both sides exactly when the layouts are."""
    return zlib.crc32(plant_dbc(plant).encode("utf-8"))


class FamilyCodec:
    """The codec of one family plant's CAN database, with the names the CAN transports use
    from the car diesel's :mod:`plant.link.can` (``message``, ``encode``, ``decode``,
    ``measurement_frames``, ``setpoint_frames`` ...). Set-points are the plant's inputs by
    name (``overrides`` of a SetPoint); measurements its outputs."""

    CLOCKS = CLOCKS
    PARTS = PARTS
    COMMANDS = COMMANDS
    COMMAND_NAMES = COMMAND_NAMES
    STATE_NAMES = STATE_NAMES
    REPLY_NAMES = REPLY_NAMES
    COUNTER_MODULO = COUNTER_MODULO
    FAST_MS = FAST_MS
    SLOW_MS = SLOW_MS
    Frame = Frame
    AliveCounters = AliveCounters

    def __init__(self, plant: PlantModel) -> None:
        self.plant_name = plant.name
        self._layout = plant_layout(plant)
        self._db = plant_database(plant)
        self._by_id = {m.frame_id: m for m in self._layout}
        self._by_name = {m.name: m for m in self._layout}
        #: Set-point frames in mask-bit order; the stream's signals in wire order.
        self.SETPOINT_MESSAGES = tuple(m.name for m in self._layout if m.kind == "setpoint")
        self.stream_signals = tuple(s.name for s in plant.outputs())
        self.input_names = tuple(s.name for s in plant.inputs())

    @cached_property
    def _where(self) -> dict[str, str]:
        """Input name -> its set-point message."""
        return {
            f.name: m.name
            for m in self._layout
            if m.kind == "setpoint"
            for f in m.fields
            if not f.name.endswith("_valid")
        }

    def E2EReceiver(self, sender: str, *, max_delta: int = 2) -> E2EReceiver:
        """A receiver checking frames against this database."""
        return E2EReceiver(sender, max_delta=max_delta, codec=self)  # type: ignore[arg-type]

    def layout(self) -> tuple[MessageDef, ...]:
        return self._layout

    def message(self, name_or_id: str | int) -> MessageDef:
        table: Mapping[Any, MessageDef] = (
            self._by_id if isinstance(name_or_id, int) else self._by_name
        )
        try:
            return table[name_or_id]
        except KeyError:
            raise ConfigError(
                f"unknown CAN message {name_or_id!r} of {self.plant_name}; valid: "
                f"{', '.join(self._by_name)}",
                key=str(name_or_id),
            ) from None

    def message_by_id(self, frame_id: int) -> MessageDef | None:
        return self._by_id.get(frame_id)

    def measurement_messages(self) -> tuple[MessageDef, ...]:
        return tuple(m for m in self._layout if m.kind == "measurement")

    def check_frame(self, frame_id: int, data: bytes) -> MessageDef:
        return check_frame(frame_id, data, self._by_id)

    def encode(
        self, name: str, values: Mapping[str, float], *, counter: int, txn: int = 0
    ) -> bytes:
        m = self.message(name)
        cmsg = self._db.get_message_by_frame_id(m.frame_id)
        return encode_message(m, cmsg, values, counter=counter, txn=txn)

    def decode(self, frame_id: int, data: bytes) -> Frame:
        m = self.check_frame(frame_id, data)
        return decode_message(m, self._db.get_message_by_frame_id(frame_id), frame_id, data)

    def measurement_frames(
        self, values: Mapping[str, float], *, include_slow: bool = True
    ) -> list[tuple[str, dict[str, float]]]:
        return [
            (m.name, {f.name: values[f.name] for f in m.fields if f.name in values})
            for m in self.measurement_messages()
        ]

    def setpoint_frames(
        self, setpoints: Mapping[str, Any]
    ) -> tuple[list[tuple[str, dict[str, float]]], int]:
        """Set-point frames of ``{"overrides": {input: value}}`` (SetPoint.to_inputs())."""
        staged: dict[str, dict[str, float]] = {}
        for key, value in setpoints.items():
            if key != "overrides":
                if value is None or value is False:
                    continue
                raise SignalError(
                    f"{self.plant_name} takes its inputs by name, not {key!r}", signal=key
                )
            for name, v in dict(value).items():
                where = self._where.get(name)
                if where is None:
                    raise SignalError(
                        f"{name!r} is not an input of {self.plant_name}; valid: "
                        f"{', '.join(self.input_names)}",
                        signal=name,
                        valid=self.input_names,
                    )
                staged.setdefault(where, {}).update({name: float(v), f"{name}_valid": 1})
        frames = [(n, staged[n]) for n in self.SETPOINT_MESSAGES if n in staged]
        mask = sum(1 << i for i, n in enumerate(self.SETPOINT_MESSAGES) if n in staged)
        return frames, mask

    def setpoint_from_frames(self, frames: Iterable[Frame]) -> dict[str, Any]:
        """Inverse of :meth:`setpoint_frames`."""
        values: dict[str, float] = {}
        for fr in frames:
            for name, v in fr.values.items():
                if not name.endswith("_valid") and fr.values.get(f"{name}_valid"):
                    values[name] = v
        return {"overrides": values} if values else {}
