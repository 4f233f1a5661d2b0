"""The shipped baseline calibration values: an engineer's reasonable first calibration.

The tables live in ``baseline_<preset>.json`` next to this module; they were generated offline
from the engine model by :mod:`plant.tools.baseline_gen` (``python -m plant.tools.baseline_gen``
regenerates them; its docstring states the rules). This module only loads and interpolates
them and imports nothing of the models, so the steady state can use it without a circle.

Units: speeds rpm, torques Nm (brake torque demand), fuel mg/cycle/cylinder, soi degCA before
TDC, rail bar, egr % (0 closed), vgt % (20 closed, 100 open), lambda -.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from plant.errors import FormatError, SignalError, UnknownNameError

logger = logging.getLogger(__name__)

PRESETS: tuple[str, ...] = ("hd-12.7", "pc-2.0")


@dataclass(frozen=True)
class BaselineTables:
    """The baseline calibration of one preset (read-only numpy arrays).

    Attributes
    ----------
    model : str
        Preset name.
    speed_rpm : numpy.ndarray
        Speed breakpoints (rpm), ascending, shape ``(ns,)``.
    torque_nm : numpy.ndarray
        Torque-demand breakpoints (Nm), ascending, shape ``(nt,)``.
    soi_deg, rail_bar, egr_pct, vgt_pct : numpy.ndarray
        Factor maps (degCA BTDC, bar, %, %), shape ``(ns, nt)``.
    fuel_mg : numpy.ndarray
        Torque-to-fuel table (mg/cycle/cylinder), shape ``(ns, nt)``.
    full_load_fuel_mg : numpy.ndarray
        Full-load maximum fuel over ``speed_rpm`` (mg/cycle/cylinder), shape ``(ns,)``.
    full_load_torque_nm : numpy.ndarray
        Brake torque at full load with the baseline settings (Nm), shape ``(ns,)``.
    lambda_min : float
        Smoke limit: minimum lambda for the smoke limiter.
    idle_rpm : float
        Idle speed set-point (rpm).
    """

    model: str
    speed_rpm: np.ndarray
    torque_nm: np.ndarray
    soi_deg: np.ndarray
    rail_bar: np.ndarray
    egr_pct: np.ndarray
    vgt_pct: np.ndarray
    fuel_mg: np.ndarray
    full_load_fuel_mg: np.ndarray
    full_load_torque_nm: np.ndarray
    lambda_min: float
    idle_rpm: float

    #: names of the 2-D factor maps
    MAPS = ("soi_deg", "rail_bar", "egr_pct", "vgt_pct")


def _json_name(model: str) -> str:
    return f"baseline_{model}.json"


def _ro(a: Any, shape: tuple[int, ...] | None = None, where: str = "") -> np.ndarray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise FormatError(f"{where}: not a rectangular array of numbers") from None
    if shape is not None and arr.shape != shape:
        raise FormatError(f"{where}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{where}: non-finite values")
    arr.setflags(write=False)
    return arr


def tables_from_dict(d: dict[str, Any], path: str = "<dict>") -> BaselineTables:
    """Build :class:`BaselineTables` from the JSON structure (validated)."""
    try:
        sp = _ro(d["speed_rpm"], where=f"{path}: speed_rpm")
        tq = _ro(d["torque_nm"], where=f"{path}: torque_nm")
        shape = (sp.size, tq.size)
        kw = {
            k: _ro(d[k], shape, f"{path}: {k}")
            for k in ("soi_deg", "rail_bar", "egr_pct", "vgt_pct", "fuel_mg")
        }
        return BaselineTables(
            model=str(d["model"]),
            speed_rpm=sp,
            torque_nm=tq,
            full_load_fuel_mg=_ro(d["full_load_fuel_mg"], (sp.size,), f"{path}: full_load_fuel_mg"),
            full_load_torque_nm=_ro(
                d["full_load_torque_nm"], (sp.size,), f"{path}: full_load_torque_nm"
            ),
            lambda_min=float(d["lambda_min"]),
            idle_rpm=float(d["idle_rpm"]),
            **kw,
        )
    except KeyError as e:
        raise FormatError(f"missing key {e.args[0]!r}", path=path) from None


@functools.lru_cache(maxsize=4)
def baseline_tables(model: str = "pc-2.0") -> BaselineTables:
    """The shipped baseline calibration of preset ``model`` (cached).

    Raises
    ------
    UnknownNameError
        If ``model`` is not a preset.
    """
    if model not in PRESETS:
        raise UnknownNameError("engine model preset", model, PRESETS)
    ref = resources.files("plant.ecu").joinpath(_json_name(model))
    text = ref.read_text(encoding="utf-8")
    return tables_from_dict(json.loads(text), path=str(ref))


def _interp2(t: BaselineTables, table: np.ndarray, n: float, tq: float) -> float:
    sp, tb = t.speed_rpm, t.torque_nm
    n = min(max(n, sp[0]), sp[-1])
    tq = min(max(tq, tb[0]), tb[-1])
    i = int(np.clip(np.searchsorted(sp, n) - 1, 0, sp.size - 2))
    j = int(np.clip(np.searchsorted(tb, tq) - 1, 0, tb.size - 2))
    fx = (n - sp[i]) / (sp[i + 1] - sp[i])
    fy = (tq - tb[j]) / (tb[j + 1] - tb[j])
    return float(
        (1 - fx) * (1 - fy) * table[i, j]
        + fx * (1 - fy) * table[i + 1, j]
        + (1 - fx) * fy * table[i, j + 1]
        + fx * fy * table[i + 1, j + 1]
    )


def settings(model: str, speed_rpm: float, torque_nm: float) -> dict[str, float]:
    """Baseline factor settings at one operating point.

    Bilinear interpolation in the baseline maps, clamped to the breakpoints.

    Parameters
    ----------
    model : str
        Preset name.
    speed_rpm : float
        Engine speed (rpm).
    torque_nm : float
        Torque demand (Nm).

    Returns
    -------
    dict
        ``soi_deg``, ``rail_bar``, ``egr_pct``, ``vgt_pct``.

    Raises
    ------
    SignalError
        For NaN / infinite inputs.
    UnknownNameError
        For an unknown preset.
    """
    for name, v in (("speed_rpm", speed_rpm), ("torque_nm", torque_nm)):
        if not math.isfinite(float(v)):
            raise SignalError(f"baseline settings: {name} = {v} is not finite", signal=name)
    t = baseline_tables(model)
    return {
        k: _interp2(t, getattr(t, k), float(speed_rpm), float(torque_nm))
        for k in BaselineTables.MAPS
    }


def fuel_for_torque(model: str, speed_rpm: float, torque_nm: float) -> float:
    """Baseline torque-to-fuel table lookup (mg/cycle/cylinder), clamped to the breakpoints."""
    t = baseline_tables(model)
    return _interp2(t, t.fuel_mg, float(speed_rpm), float(torque_nm))
