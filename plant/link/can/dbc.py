"""The plant's CAN database as cantools objects and as a DBC file (built from the layout)."""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Node
from cantools.database.can import Signal as CanSignal
from cantools.database.conversion import BaseConversion

from plant.fileio import atomic_write_text
from plant.link.can.layout import DLC, TXN_BITS, FieldDef, MessageDef, layout

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------
# DBC
# ---------------------------------------------------------------------------------------


#: Value-table name of the all-ones raw value of a nullable field (DBC ``VAL_``).
NOT_AVAILABLE = "not_available"


def _can_signal(f: FieldDef) -> CanSignal:
    is_int = float(f.scale).is_integer() and float(f.offset).is_integer()
    scale: float = int(f.scale) if is_int else f.scale
    offset: float = int(f.offset) if is_int else f.offset
    choices = dict(f.choices) if f.choices else {}
    if f.nullable:  # a DBC reader shows "not_available", not raw * scale + offset
        choices[f.raw_max] = NOT_AVAILABLE
    conv = BaseConversion.factory(scale=scale, offset=offset, choices=choices or None)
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


def physical(decoded: dict[str, object]) -> dict[str, float]:
    """Values of ``cantools`` ``Message.decode`` (choices decoded) as floats, NaN for
    "not available" and the raw code for other named values."""
    out: dict[str, float] = {}
    for k, v in decoded.items():
        name = getattr(v, "name", None)
        if name is not None:
            out[k] = float("nan") if name == NOT_AVAILABLE else float(v.value)  # type: ignore[attr-defined]
        else:
            out[k] = float(v)  # type: ignore[arg-type]
    return out


def load_dbc(path: str | os.PathLike[str]) -> Database:
    """Load a DBC file with cantools."""
    return cantools.database.load_file(str(path), database_format="dbc")


def default_dbc_path() -> Path:
    """Path of the shipped ``plant.dbc``."""
    return Path(__file__).resolve().parent.parent / "plant.dbc"
