"""The calibration a campaign starts from: its settings, its trust region, its cycle figures.

A cycle calibration improves on a working calibration (the ECU's shipped baseline, or the file
in ``[plant] cal``); it is not a blank-sheet design. This module answers three questions about
that start calibration:

- :func:`start_settings`: the factor settings the start calibration's maps give at each
  operating point (the centre point of the local design);
- :func:`trust_bounds`: the factor range at a point, ``[factors]`` low..high intersected with
  start +/- ``[design] trust_region`` (snapped inwards to a factor's step);
- :func:`start_maps`: the start calibration's maps of the factors on their own breakpoints (the
  prior the exported maps are a correction of).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import numpy as np
import pandas as pd

from plant.errors import ConfigError

#: factor -> ECU map label of the plant's ECU (the maps the bench's overrides replace)
FACTOR_LABELS: dict[str, str] = {
    "soi_deg": "SOI_Main_KF",
    "rail_bar": "RailP_Set_KF",
    "egr_pct": "EGR_Pos_KF",
    "vgt_pct": "VGT_Pos_KF",
}


@lru_cache(maxsize=8)
def _calibration(model: str, cal: str | None) -> Any:
    from plant.ecu.ecu import baseline_calibration

    if cal is None:
        return baseline_calibration(model)
    from plant.executive import Plant

    # the plant resolves a (partial) calibration file over its baseline, as it will run it
    return Plant(model=model, calibration=cal).calibration


def start_calibration(campaign: Any) -> Any:
    """The :class:`~plant.ecu.ecu.EcuCalibration` the campaign starts from."""
    return _calibration(campaign.plant.model, campaign.plant.cal)


def _label_map(campaign: Any, factor: str) -> Any:
    label = FACTOR_LABELS.get(factor)
    if label is None:
        raise ConfigError(
            f"factor {factor!r} has no map in the plant's ECU, so the start calibration "
            f"gives no setting for it (maps: {', '.join(FACTOR_LABELS)})",
            key=f"factors.{factor}",
        )
    return getattr(start_calibration(campaign), label)


def start_value(campaign: Any, factor: str, speed_rpm: float, torque_nm: float) -> float:
    """The start calibration's setting of ``factor`` at one operating point."""
    return float(_label_map(campaign, factor)(float(speed_rpm), float(torque_nm)))


def start_settings(campaign: Any, ops: pd.DataFrame) -> pd.DataFrame:
    """``op_id`` plus one column per factor: the start calibration's settings at ``ops``.

    Values are snapped to a factor's step and kept within its ``[factors]`` range.
    """
    rows = []
    for r in ops.itertuples(index=False):
        row: dict[str, Any] = {"op_id": int(r.op_id)}
        for f, spec in campaign.factors.items():
            v = start_value(campaign, f, r.speed_rpm, r.torque_nm)
            row[f] = _snap(min(max(v, spec.low), spec.high), spec)
        rows.append(row)
    return pd.DataFrame(rows)


def _snap(v: float, spec: Any) -> float:
    if spec.step:
        return float(spec.low + round((v - spec.low) / spec.step) * spec.step)
    if spec.levels:
        return float(min(spec.levels, key=lambda lv: abs(lv - v)))
    return float(v)


def trust_bounds(
    campaign: Any, speed_rpm: float, torque_nm: float
) -> dict[str, tuple[float, float]]:
    """Per factor with a trust region: its range at this operating point.

    Raises
    ------
    ConfigError
        The trust region lies wholly outside a factor's ``[factors]`` range there.
    """
    out: dict[str, tuple[float, float]] = {}
    for f, half in campaign.design.trust_region.items():
        spec = campaign.factors[f]
        c = start_value(campaign, f, speed_rpm, torque_nm)
        lo, hi = max(spec.low, c - half), min(spec.high, c + half)
        if spec.step:
            lo = spec.low + math.ceil((lo - spec.low) / spec.step - 1e-9) * spec.step
            hi = spec.low + math.floor((hi - spec.low) / spec.step + 1e-9) * spec.step
        if not lo < hi:
            raise ConfigError(
                f"design.trust_region.{f}: at {speed_rpm:g} rpm / {torque_nm:g} Nm the start "
                f"calibration's {f} = {c:g} +/- {half:g} leaves nothing of the factor range "
                f"{spec.low:g}..{spec.high:g}",
                key=f"design.trust_region.{f}",
            )
        out[f] = (float(lo), float(hi))
    return out


def start_maps(campaign: Any, factors: Mapping[str, Any] | list[str]) -> dict[str, Any]:
    """factor -> the start calibration's map (``.x`` speed, ``.y`` torque, ``.z``)."""
    return {f: _label_map(campaign, f) for f in factors}


def map_grid(m: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x, y, Z)`` of a start map with ``Z[iy, ix]`` (rows torque, columns speed)."""
    x = np.asarray(m.x, dtype=float)
    y = np.asarray(m.y, dtype=float)
    z = np.array([[m(xv, yv) for xv in x] for yv in y], dtype=float)
    return x, y, z
