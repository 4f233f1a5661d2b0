"""The pure CAN codec: physical values <-> the 8 data bytes of one frame, and measurement /
set-point dicts <-> lists of frames (no bus, no sockets)."""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from cantools.database.can import Message

from plant import signals as sigdict
from plant.errors import FrameError, SignalError
from plant.link.can.dbc import database
from plant.link.can.e2e import check_frame, e2e_crc
from plant.link.can.layout import (
    COUNTER_MODULO,
    DYNO_MODE_NAMES,
    DYNO_MODES,
    FAST_MS,
    SETPOINT_MESSAGES,
    FieldDef,
    MessageDef,
    measurement_messages,
    message,
)

log = logging.getLogger(__name__)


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
    return encode_message(m, cmsg, values, counter=counter, txn=txn)


def encode_message(
    m: MessageDef, cmsg: Message, values: Mapping[str, float], *, counter: int, txn: int = 0
) -> bytes:
    """:func:`encode` for an explicit message (``MessageDef`` and its cantools message)."""
    name = m.name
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
    return decode_message(m, database().get_message_by_frame_id(frame_id), frame_id, data)


def decode_message(m: MessageDef, cmsg: Message, frame_id: int, data: bytes) -> Frame:
    """Read the fields of a checked frame of message ``m`` (its cantools message ``cmsg``)."""
    raw = cmsg.decode(bytes(data), decode_choices=False, scaling=False)
    values: dict[str, float] = {}
    for f in m.fields:
        r = int(raw[f.name])
        if f.nullable and r == f.raw_max:
            continue
        values[f.name] = r * f.scale + f.offset
    return Frame(m.name, frame_id, int(raw["e2e_counter"]), int(raw.get("txn", 0)), values)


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
