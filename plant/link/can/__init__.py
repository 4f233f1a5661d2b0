"""The plant's CAN database and the pure CAN codec (no bus, no sockets).

Modules: :mod:`~plant.link.can.layout` (messages and fields), :mod:`~plant.link.can.dbc`
(cantools database, DBC file), :mod:`~plant.link.can.e2e` (CRC-8, alive counter, frame check),
:mod:`~plant.link.can.codec` (encode / decode, measurement and set-point frames),
:mod:`~plant.link.can.receiver` (sequence checks). This package re-exports their public API.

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
``<NAME>_1``, ``<NAME>_2`` ... The raw value with all bits set means "not available" (the DBC
declares it in a value table, ``VAL_ ... "not_available"``, so a DBC reader shows it as such;
:func:`physical` turns cantools' decoded values into floats with NaN for it; :func:`decode`
omits the field and ``PlantClient`` reports NaN). Classic CAN (not CAN FD) was chosen so that
the database works on any python-can interface and with classic-only ECUs and loggers.

Command messages (sender ``BENCH``) carry heartbeats, commands (arm, disarm, reset, lockstep
step, status request, apply set-point) and set-point frames; set-point frames are staged by the
plant and applied atomically by a ``BENCH_COMMAND`` ``set`` whose ``arg`` is the mask of staged
frames and whose ``request`` modulo 16 equals their ``txn`` (see :func:`setpoint_frames`). The
plant answers each command with ``PLANT_REPLY`` (``PLANT_INFO`` before the reply to ``hello``)
and closes every stream cycle with ``PLANT_CYCLE`` (step, input revision) and ``PLANT_TIME``
(sim time, state). Cycle times are the ``GenMsgCycleTime`` attribute of the DBC. The full
message table is in ``plant/link/PROTOCOL.md``, section CAN.

The DBC file ``plant/link/plant.dbc`` is generated from this module
(``python -m plant.link.can --write-dbc plant/link/plant.dbc``); a test checks that it is
current.

Receiving
---------
:class:`E2EReceiver` checks every frame before any field is read: known id, direction, DLC,
CRC, counter value, then the counter sequence per message (profile 1 style: delta 1 is OK,
``2..max_delta`` is OK with frames lost, 0 is a repetition and more is a wrong sequence; both
are rejected). Rejections are counted by reason and never change the receiver's accepted
state; after a wrong sequence the receiver resynchronises on the next consecutive frame.
"""

from __future__ import annotations

from plant.link.can.cli import main
from plant.link.can.codec import (
    SETPOINT_KEYWORDS,
    Frame,
    decode,
    encode,
    measurement_frames,
    setpoint_frames,
    setpoint_from_frames,
)
from plant.link.can.dbc import (
    NOT_AVAILABLE,
    database,
    dbc_string,
    default_dbc_path,
    load_dbc,
    physical,
    write_dbc,
)
from plant.link.can.e2e import (
    AliveCounters,
    check_frame,
    e2e_crc,
)
from plant.link.can.layout import (
    CLOCKS,
    COMMAND_NAMES,
    COMMANDS,
    COUNTER_MODULO,
    DLC,
    DYNO_MODE_NAMES,
    DYNO_MODES,
    FAST_MS,
    HEADER_BITS,
    MEASURED_ON_CAN,
    PARTS,
    REPLY_NAMES,
    SETPOINT_MESSAGES,
    SLOW_MEASUREMENTS,
    SLOW_MS,
    STATE_NAMES,
    TXN_BITS,
    FieldDef,
    Kind,
    MessageDef,
    Sender,
    layout,
    measurement_messages,
    message,
    message_by_id,
    signal_location,
)
from plant.link.can.receiver import (
    E2EReceiver,
)

__all__ = [
    "CLOCKS",
    "COMMANDS",
    "COMMAND_NAMES",
    "COUNTER_MODULO",
    "DLC",
    "DYNO_MODES",
    "DYNO_MODE_NAMES",
    "FAST_MS",
    "HEADER_BITS",
    "MEASURED_ON_CAN",
    "NOT_AVAILABLE",
    "PARTS",
    "REPLY_NAMES",
    "SETPOINT_KEYWORDS",
    "SETPOINT_MESSAGES",
    "SLOW_MEASUREMENTS",
    "SLOW_MS",
    "STATE_NAMES",
    "TXN_BITS",
    "AliveCounters",
    "E2EReceiver",
    "FieldDef",
    "Frame",
    "Kind",
    "MessageDef",
    "Sender",
    "check_frame",
    "database",
    "dbc_string",
    "decode",
    "default_dbc_path",
    "e2e_crc",
    "encode",
    "layout",
    "load_dbc",
    "main",
    "measurement_frames",
    "measurement_messages",
    "message",
    "message_by_id",
    "physical",
    "setpoint_frames",
    "setpoint_from_frames",
    "signal_location",
    "write_dbc",
]
