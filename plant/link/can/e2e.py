"""E2E protection of the plant's CAN frames (AUTOSAR profile 1 style, pure functions).

Byte 0 is CRC-8/SAE-J1850 over the 16-bit data id (the frame id, low byte then high byte)
followed by bytes 1..7; bits 8..11 are the alive counter 0..14 (15 invalid). :func:`check_frame`
checks id, DLC, CRC and counter value before any field is read; :class:`AliveCounters` numbers
the transmitted frames. The sequence check per message is
:class:`plant.link.can.receiver.E2EReceiver`.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping

import crc

from plant.errors import FrameError
from plant.link.can.layout import COUNTER_MODULO, DLC, MessageDef, _by_id

log = logging.getLogger(__name__)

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


def check_frame(
    frame_id: int, data: bytes, by_id: Mapping[int, MessageDef] | None = None
) -> MessageDef:
    """Check id, DLC, CRC and counter value of a frame without reading any field.

    ``by_id``: the database's messages by frame id (default the car diesel's layout).

    Raises
    ------
    FrameError
        Reason ``unknown_id``, ``dlc``, ``crc`` or ``counter``.
    """
    m = (_by_id() if by_id is None else by_id).get(frame_id)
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


class AliveCounters:
    """Transmit-side alive counters, one per message."""

    def __init__(self) -> None:
        self._next: dict[str, int] = {}

    def next(self, name: str) -> int:
        """Counter for the next frame of ``name`` (0..14, wrapping)."""
        c = self._next.get(name, 0)
        self._next[name] = (c + 1) % COUNTER_MODULO
        return c
