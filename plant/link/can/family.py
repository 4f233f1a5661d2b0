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

from cantools.database.can import Database, Node

from plant.errors import ConfigError
from plant.family import PlantModel, PlantSignal
from plant.link.can.dbc import _can_message
from plant.link.can.layout import (
    DLC,
    FAST_MS,
    HEADER_BITS,
    TXN_BITS,
    FieldDef,
    MessageDef,
    _flag,
    _link_commands,
    _link_cycle,
    _link_replies,
)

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
