"""A2L (ASAM MCD-2 MC / ASAP2 1.7) description of the plant's ECU.

Generated from the label dictionary (:data:`plant.ecu.labels.LABELS`), the signal dictionary
(:data:`plant.signals.SIGNALS`), the ECU memory layout (:mod:`plant.ecu.memory`) and the XCP
slave's parameters (:class:`plant.link.xcp.codec.SlaveParams`), so the addresses, data types
and limits in the file are the ones the XCP slave serves. The output is deterministic (no
dates): the same calibration structure and parameters always give the same bytes.

Contents: ``MODULE`` with the XCP ``A2ML``, ``MOD_PAR`` (EPK, one calibration memory segment
with a working and a reference page, the measurement RAM), ``MOD_COMMON`` (little endian,
alignments), ``IF_DATA XCP`` (protocol layer, dynamic DAQ with events 1 / 10 / 100 ms,
``XCP_ON_UDP_IP`` and ``XCP_ON_TCP_IP``), one ``COMPU_METHOD`` per unit, ``RECORD_LAYOUT`` for
values, axes, curves and maps, the shared axes as ``AXIS_PTS``, every label as a
``CHARACTERISTIC`` (``VALUE``, ``CURVE`` / ``MAP`` with ``COM_AXIS``) and every signal as a
``MEASUREMENT``, grouped by ECU function.
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

from plant import signals
from plant.ecu.labels import LABELS, SPEC, EcuCalibration, label_limits
from plant.ecu.memory import (
    CAL_BASE,
    EPK_ADDRESS,
    MEAS_BASE,
    MEAS_DTYPE,
    ONLINE_LABELS,
    OVERRIDE_ENABLE,
    OVERRIDE_VALUES,
    EcuMemory,
    Item,
    MemoryLayout,
)
from plant.link.xcp.codec import TIME_UNIT_1MS, SlaveParams


def _q(text: str) -> str:
    """An A2L string literal."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _cm(unit: str) -> str:
    """COMPU_METHOD name of a unit."""
    return "CM_" + (re.sub(r"[^A-Za-z0-9]+", "_", unit).strip("_") or "none")


def _fmt(v: float) -> str:
    return repr(float(v))


#: Physical limits of a label or axis (one table for the A2L and the ECU's load check).
_limits = label_limits


def _axis_unit(layout: MemoryLayout, axis: str) -> str:
    for item in layout.cal_items:
        spec = SPEC.get(item.name)
        if spec is not None and item.x_axis == axis:
            return spec.x_unit
        if spec is not None and item.y_axis == axis:
            return spec.y_unit
    return ""


def _if_data(p: SlaveParams, host: str, port: int) -> list[str]:
    ev = []
    for k, e in enumerate(p.events):
        ev += [
            "      /begin EVENT",
            f"        {_q(e.name)} {_q(e.short_name)} {k} DAQ 0xFF {e.cycle_ms} {TIME_UNIT_1MS} 0",
            "        CONSISTENCY DAQ",
            "      /end EVENT",
        ]
    trans = []
    for kind in ("UDP", "TCP"):
        trans += [
            f"    /begin XCP_ON_{kind}_IP",
            f"      0x0100 {port} ADDRESS {_q(host)}",
            f"    /end XCP_ON_{kind}_IP",
        ]
    return [
        "  /begin IF_DATA XCP",
        "    /begin PROTOCOL_LAYER",
        f"      0x{p.protocol_version:04X} 2000 2000 2000 2000 2000 2000 2000 {p.max_cto} "
        f"{p.max_dto} BYTE_ORDER_MSB_LAST ADDRESS_GRANULARITY_BYTE",
        *(
            f"      OPTIONAL_CMD {c}"
            for c in (
                "GET_COMM_MODE_INFO",
                "GET_ID",
                "SHORT_UPLOAD",
                "BUILD_CHECKSUM",
                "DOWNLOAD_NEXT",
                "SET_CAL_PAGE",
                "GET_CAL_PAGE",
                "GET_PAG_PROCESSOR_INFO",
                "COPY_CAL_PAGE",
                "GET_DAQ_CLOCK",
                "GET_DAQ_PROCESSOR_INFO",
                "GET_DAQ_RESOLUTION_INFO",
                "GET_DAQ_EVENT_INFO",
                "FREE_DAQ",
                "ALLOC_DAQ",
                "ALLOC_ODT",
                "ALLOC_ODT_ENTRY",
            )
        ),
        f"      COMMUNICATION_MODE_SUPPORTED BLOCK MASTER {p.max_bs} 0",
        "    /end PROTOCOL_LAYER",
        "    /begin DAQ",
        f"      DYNAMIC {p.max_daq} {len(p.events)} 0 OPTIMISATION_TYPE_DEFAULT "
        "ADDRESS_EXTENSION_FREE IDENTIFICATION_FIELD_TYPE_ABSOLUTE "
        f"GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE {p.max_odt_entry_size} NO_OVERLOAD_INDICATION",
        "      PRESCALER_SUPPORTED",
        "      /begin TIMESTAMP_SUPPORTED",
        "        1 SIZE_DWORD UNIT_1US TIMESTAMP_FIXED",
        "      /end TIMESTAMP_SUPPORTED",
        *ev,
        "    /end DAQ",
        "    /begin PAG",
        "      1 FREEZE_SUPPORTED",
        "    /end PAG",
        *trans,
        "  /end IF_DATA",
    ]


def _mod_par(layout: MemoryLayout, model: str) -> list[str]:
    n_meas = len(signals.SIGNALS) * MEAS_DTYPE.itemsize
    return [
        f"  /begin MOD_PAR {_q(f'plant ECU, engine model {model}')}",
        f"    VERSION {_q('1.0')}",
        f"    ADDR_EPK 0x{EPK_ADDRESS:08X}",
        f"    EPK {_q(layout.epk)}",
        f"    SUPPLIER {_q('hil-calibrate')}",
        f"    CUSTOMER_NO {_q(model)}",
        f"    ECU {_q('plant ECU (100 Hz task)')}",
        "    NO_OF_INTERFACES 1",
        "    /begin MEMORY_SEGMENT Cal",
        f"      {_q('calibration data: page 0 working (RAM), page 1 reference (flash)')}",
        f"      DATA RAM INTERN 0x{CAL_BASE:08X} 0x{layout.cal_size:X} -1 -1 -1 -1 -1",
        "      /begin IF_DATA XCP",
        "        /begin SEGMENT 0 2 0 0 0",
        "          /begin CHECKSUM XCP_CRC_32 MAX_BLOCK_SIZE 0xFFFF /end CHECKSUM",
        "          /begin PAGE 0 ECU_ACCESS_WITH_XCP_ONLY XCP_READ_ACCESS_WITH_ECU_ONLY "
        "XCP_WRITE_ACCESS_WITH_ECU_ONLY /end PAGE",
        "          /begin PAGE 1 ECU_ACCESS_WITH_XCP_ONLY XCP_READ_ACCESS_WITH_ECU_ONLY "
        "XCP_WRITE_ACCESS_NOT_ALLOWED /end PAGE",
        "        /end SEGMENT",
        "      /end IF_DATA",
        "    /end MEMORY_SEGMENT",
        "    /begin MEMORY_SEGMENT Meas",
        f"      {_q('measurement RAM (float32 per signal)')}",
        f"      VARIABLES RAM INTERN 0x{MEAS_BASE:08X} 0x{n_meas:X} -1 -1 -1 -1 -1",
        "    /end MEMORY_SEGMENT",
        "  /end MOD_PAR",
    ]


_RECORD_LAYOUTS = [
    "  /begin RECORD_LAYOUT RL_Value_F64",
    "    FNC_VALUES 1 FLOAT64_IEEE COLUMN_DIR DIRECT",
    "  /end RECORD_LAYOUT",
    "  /begin RECORD_LAYOUT RL_Axis_F64",
    "    AXIS_PTS_X 1 FLOAT64_IEEE INDEX_INCR DIRECT",
    "  /end RECORD_LAYOUT",
    "  /begin RECORD_LAYOUT RL_Curve_F64",
    "    FNC_VALUES 1 FLOAT64_IEEE COLUMN_DIR DIRECT",
    "  /end RECORD_LAYOUT",
    "  /begin RECORD_LAYOUT RL_Map_F64",
    "    FNC_VALUES 1 FLOAT64_IEEE COLUMN_DIR DIRECT",
    "  /end RECORD_LAYOUT",
]


def _online(item: Item) -> list[str]:
    if item.kind == "val_blk":
        names = ", ".join(f for _, _, f in OVERRIDE_VALUES)
        text = _q(f"factor override enable (1 = on): {names}")
        return [
            f"  /begin CHARACTERISTIC {item.name} {text}",
            f"    VAL_BLK 0x{item.address:08X} RL_Value_F64 0 {_cm('-')} 0.0 1.0",
            f"    MATRIX_DIM {item.count}",
            f"    FORMAT {_q('%3.0')}",
            "  /end CHARACTERISTIC",
        ]
    unit, sig = next((u, f) for n, u, f in OVERRIDE_VALUES if n == item.name)
    s = signals.BY_NAME[sig]
    text = _q(f"override value of {sig} (with {OVERRIDE_ENABLE})")
    return [
        f"  /begin CHARACTERISTIC {item.name} {text}",
        f"    VALUE 0x{item.address:08X} RL_Value_F64 0 {_cm(unit)} {_fmt(s.low)} {_fmt(s.high)}",
        f"    FORMAT {_q('%12.4')}",
        "  /end CHARACTERISTIC",
    ]


def _characteristic(layout: MemoryLayout, item: Item) -> list[str]:
    if item.name in ONLINE_LABELS:
        return _online(item)
    spec = SPEC[item.name]
    lo, hi = _limits(item.name, spec.unit)
    kind = {"value": "VALUE", "curve": "CURVE", "map": "MAP"}[item.kind]
    rl = {"value": "RL_Value_F64", "curve": "RL_Curve_F64", "map": "RL_Map_F64"}[item.kind]
    out = [
        f"  /begin CHARACTERISTIC {item.name} {_q(spec.long_name)}",
        f"    {kind} 0x{item.address:08X} {rl} 0 {_cm(spec.unit)} {_fmt(lo)} {_fmt(hi)}",
    ]
    axes = [(item.x_axis, spec.x_unit)] + ([(item.y_axis, spec.y_unit)] if item.y_axis else [])
    for axis, unit in axes:
        if not axis:
            continue
        alo, ahi = _limits(axis, unit)
        n = layout.by_name[axis].count
        out += [
            f"    /begin AXIS_DESCR COM_AXIS {_axis_input(unit)} {_cm(unit)} {n} "
            f"{_fmt(alo)} {_fmt(ahi)}",
            f"      AXIS_PTS_REF {axis}",
            "    /end AXIS_DESCR",
        ]
    out += [f"    FORMAT {_q('%12.4')}", "  /end CHARACTERISTIC"]
    return out


def _axis_input(unit: str) -> str:
    """The MEASUREMENT an axis of this unit is looked up with."""
    return {"rpm": "speed_rpm", "Nm": "torque_nm", "%": "pedal_pct"}.get(unit, "NO_INPUT_QUANTITY")


def _body(layout: MemoryLayout) -> list[str]:
    units = sorted(
        {s.unit for s in LABELS}
        | {s.x_unit for s in LABELS if s.x_unit}
        | {s.y_unit for s in LABELS if s.y_unit}
        | {s.unit for s in signals.SIGNALS}
    )
    out: list[str] = []
    for u in units:
        out += [
            f"  /begin COMPU_METHOD {_cm(u)} {_q(f'physical value in {u}')}",
            f"    IDENTICAL {_q('%12.4')} {_q(u)}",
            "  /end COMPU_METHOD",
        ]
    out += _RECORD_LAYOUTS
    for item in layout.cal_items:
        if item.kind != "axis":
            continue
        unit = _axis_unit(layout, item.name)
        lo, hi = _limits(item.name, unit)
        out += [
            f"  /begin AXIS_PTS {item.name} {_q(f'shared breakpoints ({unit})')}",
            f"    0x{item.address:08X} {_axis_input(unit)} RL_Axis_F64 0 {_cm(unit)} "
            f"{item.count} {_fmt(lo)} {_fmt(hi)}",
            f"    FORMAT {_q('%10.2')}",
            "  /end AXIS_PTS",
        ]
    for item in layout.cal_items:
        if item.kind != "axis":
            out += _characteristic(layout, item)
    for sig in signals.SIGNALS:
        item = layout.by_name[sig.name]
        out += [
            f"  /begin MEASUREMENT {sig.name} {_q(sig.description)}",
            f"    FLOAT32_IEEE {_cm(sig.unit)} 0 0 {_fmt(sig.low)} {_fmt(sig.high)}",
            f"    ECU_ADDRESS 0x{item.address:08X}",
            f"    FORMAT {_q('%12.4')}",
            "  /end MEASUREMENT",
        ]
    out += _functions(layout)
    return out


def _functions(layout: MemoryLayout) -> list[str]:
    out: list[str] = []
    out += [
        f"  /begin FUNCTION FacOvr {_q('online factor overrides of the calibration tool')}",
        f"    /begin DEF_CHARACTERISTIC {' '.join(ONLINE_LABELS)} /end DEF_CHARACTERISTIC",
        "  /end FUNCTION",
    ]
    for fn in dict.fromkeys(s.function for s in LABELS):
        names = " ".join(s.name for s in LABELS if s.function == fn)
        out += [
            f"  /begin FUNCTION {fn} {_q(f'ECU function {fn}')}",
            f"    /begin DEF_CHARACTERISTIC {names} /end DEF_CHARACTERISTIC",
            "  /end FUNCTION",
        ]
    meas = " ".join(s.name for s in signals.SIGNALS)
    axes = " ".join(i.name for i in layout.cal_items if i.kind == "axis")
    out += [
        f"  /begin GROUP Measurements {_q('every measured signal of the plant')} ROOT",
        f"    /begin REF_MEASUREMENT {meas} /end REF_MEASUREMENT",
        "  /end GROUP",
        f"  /begin GROUP Axes {_q('shared breakpoint axes')} ROOT",
        f"    /begin REF_CHARACTERISTIC {axes} /end REF_CHARACTERISTIC",
        "  /end GROUP",
    ]
    return out


def a2l_name(model: str) -> str:
    """The A2L file name (without extension) of ``model``: what ``GET_ID`` returns."""
    return f"plant_ecu_{model.replace('.', '_').replace('-', '_')}"


def dumps(
    calibration: EcuCalibration,
    *,
    params: SlaveParams | None = None,
    host: str = "127.0.0.1",
    port: int | None = None,
) -> str:
    """The A2L text for the ECU running ``calibration`` (its structure fixes the addresses).

    Parameters
    ----------
    calibration : EcuCalibration
        Gives the memory layout (axis sizes, shared axes) and the model name.
    params : SlaveParams, optional
        XCP slave parameters (default :class:`~plant.link.xcp.codec.SlaveParams`).
    host, port : str, int
        Address written into ``XCP_ON_UDP_IP`` / ``XCP_ON_TCP_IP``.
    """
    p = params or SlaveParams()
    layout = EcuMemory(calibration).layout
    aml = resources.files("plant.ecu").joinpath("data/xcp.aml").read_text(encoding="utf-8")
    name = a2l_name(calibration.model)
    lines = [
        "/* A2L of the hil-calibrate plant ECU, generated by plant.ecu.a2l (do not edit) */",
        "ASAP2_VERSION 1 71",
        f"/begin PROJECT {name} {_q('hil-calibrate plant ECU')}",
        "/begin HEADER " + _q("plant ECU for XCP on Ethernet"),
        f"  VERSION {_q('1.0')}",
        f"  PROJECT_NO {name}",
        "/end HEADER",
        f"/begin MODULE {name} {_q(f'plant ECU, engine model {calibration.model}')}",
        "  /begin A2ML",
        *("    " + line if line else "" for line in aml.splitlines()),
        "  /end A2ML",
        *_mod_par(layout, calibration.model),
        f"  /begin MOD_COMMON {_q('little endian, IEEE floats')}",
        "    BYTE_ORDER MSB_LAST",
        "    ALIGNMENT_BYTE 1",
        "    ALIGNMENT_WORD 2",
        "    ALIGNMENT_LONG 4",
        "    ALIGNMENT_FLOAT32_IEEE 4",
        "    ALIGNMENT_FLOAT64_IEEE 8",
        "  /end MOD_COMMON",
        *_if_data(p, host, p.port if port is None else port),
        *_body(layout),
        "/end MODULE",
        "/end PROJECT",
    ]
    return "\n".join(lines) + "\n"


def dump_file(path: str | Path, calibration: EcuCalibration, **kw: object) -> Path:
    """Write :func:`dumps` atomically to ``path``."""
    from plant.fileio import atomic_write_text

    out = Path(path)
    atomic_write_text(out, dumps(calibration, **kw))  # type: ignore[arg-type]
    return out
