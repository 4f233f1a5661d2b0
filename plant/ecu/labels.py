"""The ECU's calibration labels: names, kinds, units, and the calibration container.

Every quantity the plant's ECU (:mod:`plant.ecu.ecu`) is calibrated with is a *label* with a
stable A2L-style name, as a calibration tool (INCA, CANape) would see it. :data:`LABELS` is the
specification (kind, unit, axes, description, owning function); :class:`EcuCalibration` is the
calibration itself, a frozen dataclass of numpy arrays with one attribute per label;
:func:`to_caldata` / :func:`from_caldata` convert to and from
:class:`plant.ecu.caldata.CalibrationData`, the model every file format reads and writes.

Conventions (those of :mod:`plant.ecu.caldata`): a map's ``z`` has shape ``(len(y), len(x))``,
one row per y breakpoint; maps are looked up by bilinear interpolation, clamped at the ends of
the axes (no extrapolation), curves linearly.

========================  =====  ===========  ============  ===============================
label                     kind   unit         axes (x, y)   meaning
========================  =====  ===========  ============  ===============================
SOI_Main_KF               map    degCA        rpm, Nm       main injection timing (bTDC)
RailP_Set_KF              map    bar          rpm, Nm       rail pressure set-point
EGR_Pos_KF                map    %            rpm, Nm       EGR valve position
VGT_Pos_KF                map    %            rpm, Nm       VGT position (20 = closed)
TrqToFuel_KF              map    mg           rpm, Nm       fuel per cycle/cylinder for a torque
PedalToTrq_KF             map    Nm           rpm, %        driver's torque demand from pedal
FuelMax_KL                curve  mg           rpm           full-load (injector) fuel limit
SmokeLim_Lambda           value  -                          minimum lambda of the smoke limiter
IdleSpd_Set               value  rpm                        idle speed set-point
IdleSpd_Kp                value  Nm/rpm                     idle PID proportional gain
IdleSpd_Ki                value  Nm/(rpm s)                 idle PID integral gain
IdleSpd_Kd                value  Nm s/rpm                   idle PID derivative gain
IdleTrq_Max               value  Nm                         idle PID output (and integrator) limit
IdleSpd_Band              value  rpm                        idle PID active below set-point + band
SpdLim_Max                value  rpm                        speed governor: torque cut starts
SpdLim_Droop              value  rpm                        ... and reaches zero this much higher
Start_Fuel                value  mg                         fuel while cranking
Start_SpdMin              value  rpm                        injection released above this speed
Start_SpdOff              value  rpm                        starter disengaged above this speed
========================  =====  ===========  ============  ===============================
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Literal

import numpy as np

from plant.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from plant.ecu.caldata import CalibrationData, Label

log = logging.getLogger(__name__)

LabelKind = Literal["map", "curve", "value"]


@dataclass(frozen=True, slots=True)
class LabelSpec:
    """Specification of one ECU label.

    Attributes
    ----------
    name : str
        A2L-style label name.
    kind : {"map", "curve", "value"}
        Label kind.
    unit : str
        Unit of the values.
    x_unit, y_unit : str
        Units of the x / y breakpoints ("" when the kind has no such axis).
    function : str
        ECU function the label belongs to.
    long_name : str
        One-line description.
    """

    name: str
    kind: LabelKind
    unit: str
    x_unit: str
    y_unit: str
    function: str
    long_name: str


_L = LabelSpec
#: Every label the ECU needs, in a stable order.
LABELS: tuple[LabelSpec, ...] = (
    _L(
        "SOI_Main_KF",
        "map",
        "degCA",
        "rpm",
        "Nm",
        "InjCtl",
        "Main injection timing set-point over engine speed and torque demand",
    ),
    _L(
        "RailP_Set_KF",
        "map",
        "bar",
        "rpm",
        "Nm",
        "RailCtl",
        "Rail pressure set-point over engine speed and torque demand",
    ),
    _L(
        "EGR_Pos_KF",
        "map",
        "%",
        "rpm",
        "Nm",
        "AirCtl",
        "EGR valve position over engine speed and torque demand",
    ),
    _L(
        "VGT_Pos_KF",
        "map",
        "%",
        "rpm",
        "Nm",
        "AirCtl",
        "VGT position (20 closed .. 100 open) over engine speed and torque demand",
    ),
    _L(
        "TrqToFuel_KF",
        "map",
        "mg",
        "rpm",
        "Nm",
        "TrqStruct",
        "Injected fuel per cycle and cylinder for a brake torque demand",
    ),
    _L(
        "PedalToTrq_KF",
        "map",
        "Nm",
        "rpm",
        "%",
        "TrqStruct",
        "Driver's torque demand over engine speed and accelerator pedal",
    ),
    _L("FuelMax_KL", "curve", "mg", "rpm", "", "FuelLim", "Full-load fuel limit over engine speed"),
    _L(
        "SmokeLim_Lambda",
        "value",
        "-",
        "",
        "",
        "FuelLim",
        "Minimum lambda of the smoke limiter (max fuel from the measured charge air)",
    ),
    _L("IdleSpd_Set", "value", "rpm", "", "", "IdleCtl", "Idle speed set-point"),
    _L("IdleSpd_Kp", "value", "Nm/rpm", "", "", "IdleCtl", "Idle speed PID proportional gain"),
    _L("IdleSpd_Ki", "value", "Nm/(rpm s)", "", "", "IdleCtl", "Idle speed PID integral gain"),
    _L("IdleSpd_Kd", "value", "Nm s/rpm", "", "", "IdleCtl", "Idle speed PID derivative gain"),
    _L(
        "IdleTrq_Max",
        "value",
        "Nm",
        "",
        "",
        "IdleCtl",
        "Idle speed PID output and integrator limit (anti-windup)",
    ),
    _L(
        "IdleSpd_Band",
        "value",
        "rpm",
        "",
        "",
        "IdleCtl",
        "Idle speed PID is active below set-point plus this band",
    ),
    _L(
        "SpdLim_Max",
        "value",
        "rpm",
        "",
        "",
        "SpdLim",
        "Engine speed governor: torque reduction starts here",
    ),
    _L(
        "SpdLim_Droop",
        "value",
        "rpm",
        "",
        "",
        "SpdLim",
        "Engine speed governor: torque is zero this much above SpdLim_Max",
    ),
    _L("Start_Fuel", "value", "mg", "", "", "StartCtl", "Fuel per cycle while cranking"),
    _L(
        "Start_SpdMin",
        "value",
        "rpm",
        "",
        "",
        "StartCtl",
        "Injection is released above this cranking speed",
    ),
    _L(
        "Start_SpdOff",
        "value",
        "rpm",
        "",
        "",
        "StartCtl",
        "Starter motor is disengaged above this engine speed",
    ),
)

SPEC: dict[str, LabelSpec] = {s.name: s for s in LABELS}
MAP_LABELS: tuple[str, ...] = tuple(s.name for s in LABELS if s.kind == "map")
CURVE_LABELS: tuple[str, ...] = tuple(s.name for s in LABELS if s.kind == "curve")
VALUE_LABELS: tuple[str, ...] = tuple(s.name for s in LABELS if s.kind == "value")
#: Label of the map that sets each calibration factor.
FACTOR_MAPS: dict[str, str] = {
    "soi_deg": "SOI_Main_KF",
    "rail_bar": "RailP_Set_KF",
    "egr_pct": "EGR_Pos_KF",
    "vgt_pct": "VGT_Pos_KF",
    "fuel_mg": "TrqToFuel_KF",
}


#: Physical limits of labels whose range is not that of the signal they set (as an A2L
#: gives them: ``LOWER_LIMIT`` / ``UPPER_LIMIT``).
LIMITS: dict[str, tuple[float, float]] = {
    "SmokeLim_Lambda": (0.5, 5.0),
    "IdleSpd_Kp": (0.0, 100.0),
    "IdleSpd_Ki": (0.0, 100.0),
    "IdleSpd_Kd": (0.0, 10.0),
    "IdleTrq_Max": (0.0, 2000.0),
    "IdleSpd_Band": (0.0, 2000.0),
    "SpdLim_Droop": (1.0, 2000.0),
}
#: Signal whose range bounds a label or axis of this unit.
UNIT_SIGNAL: dict[str, str] = {
    "rpm": "speed_rpm",
    "Nm": "torque_nm",
    "%": "pedal_pct",
    "mg": "fuel_mg",
    "degCA": "soi_deg",
    "bar": "rail_bar",
}
#: Signal whose range bounds a map's values (where its unit alone would not say).
FACTOR_SIGNAL: dict[str, str] = {
    "EGR_Pos_KF": "egr_pct",
    "VGT_Pos_KF": "vgt_pct",
    "SOI_Main_KF": "soi_deg",
}


def label_limits(name: str, unit: str) -> tuple[float, float]:
    """The physical limits of label or axis ``name`` with values in ``unit`` (those the A2L
    file gives and the ECU accepts): :data:`LIMITS`, else the range of the signal it sets
    (:data:`FACTOR_SIGNAL`, :data:`UNIT_SIGNAL`), else +/-1e6."""
    from plant import signals

    if name in LIMITS:
        return LIMITS[name]
    sig = FACTOR_SIGNAL.get(name) or UNIT_SIGNAL.get(unit)
    if sig is not None:
        s = signals.BY_NAME[sig]
        return s.low, s.high
    return -1e6, 1e6


def _cell(spec: LabelSpec, lab: Label, index: tuple[int, ...]) -> str:
    """Where a value sits: ``[row, col]`` with the breakpoints it belongs to."""
    if spec.kind == "value" or not index:
        return ""
    if spec.kind == "curve":
        (i,) = index
        return f"[{i}] (at {float(lab.x.values[i]):g} {spec.x_unit})"
    j, i = index
    return (
        f"[{j}, {i}] (at {float(lab.x.values[i]):g} {spec.x_unit}, "
        f"{float(lab.y.values[j]):g} {spec.y_unit})"
    )


def _outside(data: CalibrationData) -> list[tuple[str, str, tuple[int, ...], float, float, float]]:
    """Every ECU value or breakpoint of ``data`` outside its label's limits: (label, what,
    index, value, low, high); ``what`` is "value", "x axis" or "y axis"."""
    out = []
    for spec in LABELS:
        lab = data.get(spec.name)
        if lab is None or lab.is_text or lab.kind != spec.kind:
            continue  # named by from_caldata's own checks
        parts = [("value", np.asarray(lab.value, dtype=float), spec.unit, spec.name)]
        for attr, unit in (("x", spec.x_unit), ("y", spec.y_unit)):
            ax = getattr(lab, attr)
            if ax is not None and not ax.is_text:
                parts.append((f"{attr} axis", np.asarray(ax.values, dtype=float), unit, ""))
        for what, arr, unit, name in parts:
            lo, hi = label_limits(name or f"axis:{unit}", unit)
            bad = ~((arr >= lo) & (arr <= hi))  # NaN counts as outside
            for index in zip(*np.nonzero(np.atleast_1d(bad)), strict=True):
                idx = tuple(int(k) for k in index) if arr.ndim else ()
                out.append((spec.name, what, idx, float(np.atleast_1d(arr)[idx or 0]), lo, hi))
    return out


def _describe(data: CalibrationData, item: tuple) -> str:
    name, what, idx, value, lo, hi = item
    spec = SPEC[name]
    unit = spec.unit if what == "value" else (spec.x_unit if what == "x axis" else spec.y_unit)
    where = _cell(spec, data[name], idx) if what == "value" else f"{what} breakpoint {idx[0]}"
    where = f" {where}" if where else ""
    return f"label {name!r}{where}: {value:g} is outside its limits {lo:g}..{hi:g} {unit}"


def check_limits(data: CalibrationData) -> list[str]:
    """One line per ECU value or breakpoint of ``data`` outside its label's physical limits
    (:func:`label_limits`), naming label, cell and limit; empty when all are inside."""
    return [_describe(data, item) for item in _outside(data)]


def clamp_to_limits(data: CalibrationData) -> tuple[CalibrationData, list[str]]:
    """A copy of ``data`` with every ECU value outside its label's limits clamped to them,
    and the report (one line per clamped cell). Breakpoints outside the limits are not
    clamped (that could make an axis non-increasing): they stay refused."""
    import copy

    items = _outside(data)
    axes = [i for i in items if i[1] != "value"]
    if axes:
        lines = [_describe(data, i) for i in axes]
        raise ConfigError(
            f"{lines[0]} (breakpoints are not clamped)", problems=lines, key=axes[0][0]
        )
    if not items:
        return data, []
    report = [f"{_describe(data, i)}; clamped to {min(max(i[3], i[4]), i[5]):g}" for i in items]
    out = copy.copy(data)
    out._labels = dict(data._labels)  # type: ignore[attr-defined]
    for name in dict.fromkeys(i[0] for i in items):
        lab = data[name]
        lo, hi = label_limits(name, SPEC[name].unit)
        arr = np.clip(np.nan_to_num(np.asarray(lab.value, dtype=float), nan=lo), lo, hi)
        value = float(arr) if arr.ndim == 0 else arr
        out._labels[name] = dataclasses.replace(lab, value=value)  # type: ignore[attr-defined]
    return out, report


def _axis(name: str, what: str, values: object) -> np.ndarray:
    try:
        arr = np.array(values, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"label {name!r}: {what} breakpoints are not numbers", key=name) from None
    if arr.ndim != 1 or arr.size < 2:
        raise ConfigError(
            f"label {name!r}: {what} axis needs at least 2 breakpoints in a 1-D "
            f"array, got shape {arr.shape}",
            key=name,
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"label {name!r}: {what} axis has a non-finite breakpoint", key=name)
    if np.any(np.diff(arr) <= 0):
        raise ConfigError(
            f"label {name!r}: {what} axis is not strictly increasing ({arr.tolist()})", key=name
        )
    arr.flags.writeable = False
    return arr


def _values(name: str, values: object, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(values, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"label {name!r}: values are not numbers", key=name) from None
    if arr.shape != shape:
        raise ConfigError(
            f"label {name!r}: values must have shape {shape}, got {arr.shape}", key=name
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"label {name!r}: a value is not finite", key=name)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Map:
    """A 2-D map ``z[j, i]`` at ``(x[i], y[j])`` (rows per y breakpoint).

    Raises
    ------
    ConfigError
        Axes not strictly increasing, fewer than 2 breakpoints, wrong shape or NaN values.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    name: str = "map"

    def __post_init__(self) -> None:
        x = _axis(self.name, "x", self.x)
        y = _axis(self.name, "y", self.y)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "z", _values(self.name, self.z, (y.size, x.size)))

    def __call__(self, x: float, y: float) -> float:
        """Bilinear lookup, clamped to the axes."""
        return _bilinear(self.x, self.y, self.z, float(x), float(y))


@dataclass(frozen=True, eq=False)
class Curve:
    """A 1-D curve ``z[i]`` at ``x[i]``."""

    x: np.ndarray
    z: np.ndarray
    name: str = "curve"

    def __post_init__(self) -> None:
        x = _axis(self.name, "x", self.x)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "z", _values(self.name, self.z, (x.size,)))

    def __call__(self, x: float) -> float:
        """Linear lookup, clamped to the axis."""
        return float(np.interp(float(x), self.x, self.z))


def _bilinear(xa: np.ndarray, ya: np.ndarray, z: np.ndarray, x: float, y: float) -> float:
    i = int(np.clip(np.searchsorted(xa, x) - 1, 0, xa.size - 2))
    j = int(np.clip(np.searchsorted(ya, y) - 1, 0, ya.size - 2))
    tx = min(max((x - xa[i]) / (xa[i + 1] - xa[i]), 0.0), 1.0)
    ty = min(max((y - ya[j]) / (ya[j + 1] - ya[j]), 0.0), 1.0)
    return float(
        (1 - ty) * ((1 - tx) * z[j, i] + tx * z[j, i + 1])
        + ty * ((1 - tx) * z[j + 1, i] + tx * z[j + 1, i + 1])
    )


@dataclass(frozen=True, eq=False)
class EcuCalibration:
    """The complete calibration of the plant's ECU, one attribute per label (see module doc).

    Build one with :func:`plant.ecu.ecu.baseline_calibration` (the shipped baseline),
    :func:`from_caldata` (from a calibration file) or :meth:`replace`.
    """

    SOI_Main_KF: Map
    RailP_Set_KF: Map
    EGR_Pos_KF: Map
    VGT_Pos_KF: Map
    TrqToFuel_KF: Map
    PedalToTrq_KF: Map
    FuelMax_KL: Curve
    SmokeLim_Lambda: float
    IdleSpd_Set: float
    IdleSpd_Kp: float
    IdleSpd_Ki: float
    IdleSpd_Kd: float
    IdleTrq_Max: float
    IdleSpd_Band: float
    SpdLim_Max: float
    SpdLim_Droop: float
    Start_Fuel: float
    Start_SpdMin: float
    Start_SpdOff: float
    model: str = "pc-2.0"

    def __post_init__(self) -> None:
        for spec in LABELS:
            v = getattr(self, spec.name)
            if spec.kind == "map" and not isinstance(v, Map):
                raise ConfigError(f"label {spec.name!r} must be a Map", key=spec.name)
            if spec.kind == "curve" and not isinstance(v, Curve):
                raise ConfigError(f"label {spec.name!r} must be a Curve", key=spec.name)
            if spec.kind == "value":
                try:
                    f = float(v)
                except (TypeError, ValueError):
                    raise ConfigError(
                        f"label {spec.name!r} must be a number", key=spec.name
                    ) from None
                if not np.isfinite(f):
                    raise ConfigError(f"label {spec.name!r} is not finite", key=spec.name)
                object.__setattr__(self, spec.name, f)
        problems = []
        if not 0.5 <= self.SmokeLim_Lambda <= 5.0:
            problems.append(f"label 'SmokeLim_Lambda': {self.SmokeLim_Lambda} outside 0.5..5")
        if self.IdleSpd_Set <= 0:
            problems.append("label 'IdleSpd_Set': must be positive")
        for n in (
            "IdleSpd_Kp",
            "IdleSpd_Ki",
            "IdleSpd_Kd",
            "IdleTrq_Max",
            "IdleSpd_Band",
            "SpdLim_Droop",
            "Start_Fuel",
        ):
            if getattr(self, n) < 0:
                problems.append(f"label {n!r}: must not be negative")
        if self.SpdLim_Droop <= 0:
            problems.append("label 'SpdLim_Droop': must be positive")
        if problems:
            raise ConfigError(problems[0], problems=problems, key=problems[0].split("'")[1])

    def replace(self, **changes: object) -> EcuCalibration:
        """A copy with some labels replaced (``cal.replace(IdleSpd_Set=800.0)``)."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        unknown = sorted(set(changes) - set(kw))
        if unknown:
            raise ConfigError(
                f"unknown ECU label {unknown[0]!r}; valid: {', '.join(s.name for s in LABELS)}",
                key=unknown[0],
            )
        kw.update(changes)
        return EcuCalibration(**kw)  # type: ignore[arg-type]

    def label_names(self) -> tuple[str, ...]:
        """Names of every label, in :data:`LABELS` order."""
        return tuple(s.name for s in LABELS)


def to_caldata(cal: EcuCalibration) -> CalibrationData:
    """Convert an :class:`EcuCalibration` to :class:`~plant.ecu.caldata.CalibrationData`.

    Every label of :data:`LABELS` is written with its unit, axis units, long name and
    function; the model name goes into the provenance.
    """
    from plant import __version__
    from plant.ecu.caldata import CalibrationData

    out = CalibrationData(provenance={"tool": f"hil-calibrate {__version__}", "model": cal.model})
    for fn in dict.fromkeys(s.function for s in LABELS):
        out.add_function(fn, "1.0", f"plant ECU function {fn}")
    for s in LABELS:
        v = getattr(cal, s.name)
        common = {"unit": s.unit, "long_name": s.long_name, "function": s.function}
        if s.kind == "map":
            out.add(
                CalibrationData.map_label(
                    s.name, v.x, v.y, v.z, x_unit=s.x_unit, y_unit=s.y_unit, **common
                )
            )
        elif s.kind == "curve":
            out.add(CalibrationData.curve_label(s.name, v.x, v.z, x_unit=s.x_unit, **common))
        else:
            out.add(CalibrationData.value_label(s.name, float(v), **common))
    return out


def _check_usable(lab: Label) -> None:
    """The ECU interpolates numbers over increasing axes: say so for anything else."""
    if lab.is_text:
        raise ConfigError(
            f"label {lab.name!r} has text values; the ECU needs numbers", key=lab.name
        )
    for attr in ("x", "y"):
        ax = getattr(lab, attr)
        if ax is not None and ax.monotony != "increasing":
            kind = "a text axis" if ax.is_text else "a decreasing axis (MONOTONY STRICT_DECREASE)"
            raise ConfigError(
                f"label {lab.name!r}: its {attr} axis is {kind}; the ECU needs strictly "
                "increasing breakpoints (reverse the axis and its values to use it here)",
                key=lab.name,
            )


def from_caldata(
    data: CalibrationData, *, base: EcuCalibration | None = None, model: str | None = None
) -> EcuCalibration:
    """Build an :class:`EcuCalibration` from :class:`~plant.ecu.caldata.CalibrationData`.

    Parameters
    ----------
    data : CalibrationData
        The labels. Labels the ECU does not know are ignored (logged at debug level).
    base : EcuCalibration, optional
        Where labels missing from ``data`` are taken from (e.g. the baseline, so a file with
        only the optimised SOI/rail/EGR/VGT maps can be run). Without it every label of
        :data:`LABELS` must be present.
    model : str, optional
        Engine preset the calibration is for (default: ``base.model``, else the ``model``
        provenance entry, else ``"pc-2.0"``).

    Raises
    ------
    ConfigError
        A needed label is missing (and no ``base``), has the wrong kind, has axes that are
        not strictly increasing, or has a value or breakpoint outside its physical limits
        (:func:`check_limits`: label, cell and limit named, every one in ``problems``); the
        message and ``key`` name the label.
    """
    outside = check_limits(data)
    if outside:
        more = f" (and {len(outside) - 1} more)" if len(outside) > 1 else ""
        raise ConfigError(
            f"{outside[0]}{more}; the ECU refuses the calibration (fix the file; "
            "'plant serve' and 'plant simulate' clamp to the limits with --clamp-cal)",
            problems=outside,
            key=outside[0].split("'")[1],
        )
    missing = [s.name for s in LABELS if s.name not in data]
    if missing and base is None:
        raise ConfigError(
            f"calibration lacks label {missing[0]!r} needed by the ECU"
            + (
                f" (and {len(missing) - 1} more: {', '.join(missing[1:])})"
                if len(missing) > 1
                else ""
            ),
            problems=[f"missing label {m!r}" for m in missing],
            key=missing[0],
        )
    kw: dict[str, object] = {}
    for s in LABELS:
        if s.name not in data:
            kw[s.name] = getattr(base, s.name)
            continue
        lab = data[s.name]
        if lab.kind != s.kind:
            raise ConfigError(f"label {s.name!r} must be a {s.kind}, got a {lab.kind}", key=s.name)
        _check_usable(lab)
        if s.kind == "map":
            kw[s.name] = Map(
                np.asarray(lab.x.values),
                np.asarray(lab.y.values),
                np.asarray(lab.value),
                name=s.name,
            )
        elif s.kind == "curve":
            kw[s.name] = Curve(np.asarray(lab.x.values), np.asarray(lab.value), name=s.name)
        else:
            kw[s.name] = float(lab.value)
    extra = [n for n in data.names() if n not in SPEC]
    if extra:
        log.debug("ignoring %d labels the ECU does not use: %s", len(extra), extra[:10])
    if model is None:
        model = base.model if base is not None else data.provenance.get("model", "pc-2.0")
    kw["model"] = model
    return EcuCalibration(**kw)  # type: ignore[arg-type]
