"""Offline generator of the shipped baseline calibration (``plant/ecu/baseline_<preset>.json``).

Run ``python -m plant.tools.baseline_gen`` to regenerate the files. :func:`generate` derives the
tables from the engine model's steady state (:mod:`plant.models.steady`) with these rules, per
preset, on a speed x torque-demand grid:

full load
    per speed: the preset's full-load (injector) fuel, reduced where needed so that lambda stays
    at least ``lambda_min + 0.05`` and the exhaust temperature 20 K under its limit; the VGT set
    for the full-load boost target and opened further if the turbo speed or peak cylinder
    pressure would exceed their limits (10 krpm and 8 bar margins); EGR closed.
``soi_deg``
    1.5 degCA retarded from the model's MBT timing at that point (a little NOx margin), further
    retarded where the peak cylinder pressure would come within 8 bar of its limit.
``rail_bar``
    rising with speed and load, ``rail_lo + rail_n n/1000 + rail_load L`` (L = torque demand /
    full-load torque), clipped to the preset's rail limits.
``egr_pct``
    valve open at low and part load up to mid speed (``egr_max (1 - L/0.7) (1 - (n - n_egr)/1000)``
    clipped to 0..egr_max), closed above; reduced where lambda would fall below 1.45; where the
    valve is open but the EGR rate stays below 0.4 x the valve position (no pressure drop to
    drive it) the VGT is closed further (boost target raised) while lambda stays above 1.6.
``vgt_pct``
    set for a boost target ``1.03 + (p_fl(n) - 1.03) L^1.3`` (``p_fl`` the full-load boost curve),
    limited to ``vgt_min_pl`` .. 100 % (20 = closed).
``fuel_mg``
    the torque-to-fuel table: the fuel that gives the demanded brake torque with the settings
    above (steady state of the model); demands above full load get the full-load fuel.

Units: speeds rpm, torques Nm (brake torque demand), fuel mg/cycle/cylinder, soi degCA before
TDC, rail bar, egr % (0 closed), vgt % (20 closed, 100 open), lambda -.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant.ecu import baseline
from plant.ecu.baseline import PRESETS, _json_name, baseline_tables
from plant.errors import OperatingPointError, UnknownNameError
from plant.fileio import atomic_write_text
from plant.models import combustion
from plant.models.presets import (
    P_LAMBDA_MIN,
    P_PCP_MAX,
    P_RAIL_MAX,
    P_RAIL_MIN,
    P_T_EXH_MAX_C,
    P_TURBO_KRPM_MAX,
    fuel_max_mg,
)
from plant.models.steady import _steady, params

logger = logging.getLogger(__name__)

#: Where the shipped tables live (the package of :mod:`plant.ecu.baseline`).
OUT_DIR = Path(baseline.__file__).parent

#: generation rules per preset (see the module docstring)
_RULES: dict[str, dict[str, Any]] = {
    "pc-2.0": {
        "speeds": [
            600,
            800,
            1000,
            1250,
            1500,
            1750,
            2000,
            2250,
            2500,
            3000,
            3500,
            4000,
            4500,
            4800,
        ],
        "torques": [0, 20, 40, 60, 80, 100, 130, 160, 200, 240, 280, 320, 360, 400],
        "boost_fl": (
            [600, 1000, 1250, 1500, 1750, 2000, 3500, 4000, 4800],
            [1.25, 1.5, 1.9, 2.25, 2.45, 2.5, 2.5, 2.45, 2.3],
        ),
        "rail_lo": 300.0,
        "rail_n": 200.0,
        "rail_load": 1100.0,
        "egr_max": 60.0,
        "n_egr": 2500.0,
        "vgt_min_pl": 25.0,
        "idle_rpm": 800.0,
    },
    "hd-12.7": {
        "speeds": [500, 600, 800, 1000, 1200, 1400, 1600, 1800, 2000],
        "torques": [0, 200, 400, 600, 800, 1000, 1200, 1400, 1600, 1800, 2000, 2200, 2400],
        "boost_fl": ([500, 800, 1000, 1200, 1500, 2200], [1.3, 1.8, 2.3, 2.7, 2.9, 2.9]),
        "rail_lo": 500.0,
        "rail_n": 300.0,
        "rail_load": 1000.0,
        "egr_max": 50.0,
        "n_egr": 1600.0,
        "vgt_min_pl": 25.0,
        "idle_rpm": 600.0,
    },
}


# ---------------------------------------------------------------------------------------------
# generation (offline)
# ---------------------------------------------------------------------------------------------
def _eval(
    model: str,
    n: float,
    *,
    torque: float | None = None,
    fuel: float | None = None,
    soi: float,
    rail: float,
    egr: float,
    vgt: float,
) -> dict[str, Any]:
    return _steady(
        model, n, torque, fuel, soi, rail, egr, vgt, False, None, defaults=None, fuel_guess=None
    )


def _mbt(model: str, n: float, r: dict[str, Any]) -> float:
    """MBT timing of the model at the point of result ``r``."""
    p = params(model)
    return float(combustion.soi_mbt(p, n, r["fuel_mg"], r["egr_rate_pct"] / 100.0, r["rail_bar"]))


def _vgt_for_boost(
    model: str,
    n: float,
    target: float,
    lo: float,
    *,
    torque: float | None,
    fuel: float | None,
    soi: float,
    rail: float,
    egr: float,
) -> tuple[float, dict[str, Any] | None]:
    """Bisection on the VGT position for a boost target (boost falls as the VGT opens)."""

    def boost(v: float) -> dict[str, Any] | None:
        try:
            return _eval(model, n, torque=torque, fuel=fuel, soi=soi, rail=rail, egr=egr, vgt=v)
        except OperatingPointError:
            return None

    r_open = boost(100.0)
    if r_open is not None and r_open["p_boost_bar"] >= target:
        return 100.0, r_open
    a, b = lo, 100.0
    r_a = boost(a)
    while r_a is None and a < 95.0:  # torque not reachable that closed: open until it is
        a += 5.0
        r_a = boost(a)
    if r_a is None or r_a["p_boost_bar"] <= target:
        return a, r_a
    for _ in range(14):
        m = 0.5 * (a + b)
        r_m = boost(m)
        if r_m is not None and r_m["p_boost_bar"] > target:
            a = m
        else:
            b = m
    v = 0.5 * (a + b)
    r_v = boost(v)
    if r_v is None:  # torque not reachable there: the reachable position closest to the target
        cands = [
            (abs(r["p_boost_bar"] - target), vv, r)
            for vv in np.linspace(lo, 100.0, 17)
            if (r := boost(float(vv))) is not None
        ]
        if not cands:
            return v, None
        _d, v, r_v = min(cands, key=lambda c: c[0])
    return float(v), r_v


@dataclass(frozen=True)
class _Limits:
    """The margins the generator keeps to the preset's limits."""

    lam_min: float
    pcp_lim: float
    turbo_lim: float
    texh_lim: float


def _rail_at(rules: dict[str, Any], p: np.ndarray, n: float, load: float) -> float:
    r = rules["rail_lo"] + rules["rail_n"] * n / 1000.0 + rules["rail_load"] * load
    return float(min(max(r, p[P_RAIL_MIN]), p[P_RAIL_MAX]))


def _full_load_point(
    model: str, n: float, rules: dict[str, Any], p: np.ndarray, lim: _Limits
) -> tuple[float, float, tuple[float, float, float, float]]:
    """(fuel, torque, (soi, rail, egr, vgt)) at full load and speed ``n``."""
    bfl_n, bfl_p = rules["boost_fl"]
    fuel = fuel_max_mg(p, n)
    rail = _rail_at(rules, p, n, 1.0)
    soi = 4.0
    target = float(np.interp(n, bfl_n, bfl_p))
    r: dict[str, Any] | None = None
    vgt = 100.0
    for _ in range(40):
        vgt, r = _vgt_for_boost(
            model, n, target, 20.0, torque=None, fuel=fuel, soi=soi, rail=rail, egr=0.0
        )
        if r is None:
            raise OperatingPointError(f"baseline: no full-load solution at {n} rpm")
        soi_new = _mbt(model, n, r) - 1.5
        changed = abs(soi_new - soi) > 2e-3
        soi = soi_new
        r = _eval(model, n, fuel=fuel, soi=soi, rail=rail, egr=0.0, vgt=vgt)
        if r["pcp_bar"] > lim.pcp_lim:
            soi -= (r["pcp_bar"] - lim.pcp_lim) / 2.0 + 0.2
            changed = True
            r = _eval(model, n, fuel=fuel, soi=soi, rail=rail, egr=0.0, vgt=vgt)
        if r["turbo_krpm"] > lim.turbo_lim:
            target -= 0.05
            changed = True
        if r["lambda"] < lim.lam_min + 0.05 or r["t_exh_c"] > lim.texh_lim:
            fuel *= 0.98
            changed = True
        if not changed:
            break
    assert r is not None  # the loop ran at least once
    logger.info(
        "full load %s rpm: fuel %.1f mg torque %.1f Nm vgt %.1f soi %.1f",
        n,
        fuel,
        r["torque_nm"],
        vgt,
        soi,
    )
    return fuel, r["torque_nm"], (soi, rail, 0.0, vgt)


def _part_load_point(
    model: str,
    n: float,
    tq: float,
    load: float,
    egr_below: float | None,
    soi_fl: float,
    target_fl: float,
    rules: dict[str, Any],
    p: np.ndarray,
    lim: _Limits,
) -> tuple[float, float, float, float, float] | None:
    """(soi, rail, egr, vgt, fuel) at part load ``tq`` (``load`` = tq / full-load torque);
    None when no settings reach the torque. ``egr_below``: the EGR at the next lower torque
    (never exceeded, for a smooth monotone map)."""
    rail = _rail_at(rules, p, n, load)
    egr = rules["egr_max"] * (1.0 - load / 0.7) * (1.0 - max(n - rules["n_egr"], 0.0) / 1000.0)
    egr = float(min(max(egr, 0.0), rules["egr_max"]))
    if egr_below is not None:
        egr = min(egr, egr_below)
    target = 1.03 + (target_fl - 1.03) * load**1.3
    soi = soi_fl + 2.0
    vgt_lo = 20.0 if load > 0.75 else rules["vgt_min_pl"]
    r = None
    for _ in range(30):
        vgt, r = _vgt_for_boost(
            model, n, target, vgt_lo, torque=tq, fuel=None, soi=soi, rail=rail, egr=egr
        )
        if r is None:
            break
        changed = False
        soi_new = _mbt(model, n, r) - 1.5
        if abs(soi_new - soi) > 2e-3:
            soi = soi_new
            changed = True
        if r["lambda"] < 1.45 and egr > 0.0:
            egr = max(egr - 10.0, 0.0)
            changed = True
        elif (
            r["lambda"] < lim.lam_min + 0.1 or r["t_exh_c"] > lim.texh_lim
        ) and vgt > vgt_lo + 0.5:
            target += 0.1  # more boost for smoke / exhaust temperature margin
            changed = True
        elif egr > 0.0 and r["egr_rate_pct"] < 0.4 * egr and r["lambda"] > 1.6 and vgt > 20.5:
            target += 0.05  # close the VGT a little: back-pressure drives EGR
            changed = True
        if r["pcp_bar"] > lim.pcp_lim:
            soi -= (r["pcp_bar"] - lim.pcp_lim) / 2.0 + 0.2
            changed = True
        if not changed:
            break
    if r is None:
        return None
    r = _eval(model, n, torque=tq, soi=soi, rail=rail, egr=egr, vgt=vgt)
    return soi, rail, egr, vgt, r["fuel_mg"]


def generate(model: str) -> dict[str, Any]:
    """Generate the baseline tables of ``model`` from the engine model (a few seconds).

    Returns the JSON-ready dictionary (see :func:`plant.ecu.baseline.tables_from_dict`).
    """
    if model not in _RULES:
        raise UnknownNameError("engine model preset", model, _RULES)
    rules = _RULES[model]
    p = params(model)
    lim = _Limits(
        lam_min=float(p[P_LAMBDA_MIN]),
        pcp_lim=float(p[P_PCP_MAX]) - 8.0,
        turbo_lim=float(p[P_TURBO_KRPM_MAX]) - 10.0,
        texh_lim=float(p[P_T_EXH_MAX_C]) - 20.0,
    )
    speeds = np.array(rules["speeds"], dtype=float)
    torques = np.array(rules["torques"], dtype=float)
    bfl_n, bfl_p = rules["boost_fl"]
    full = [_full_load_point(model, n, rules, p, lim) for n in speeds]
    fl_fuel = [f[0] for f in full]
    fl_torque = [f[1] for f in full]
    fl_set = [f[2] for f in full]

    ns, nt = speeds.size, torques.size
    maps = {k: np.zeros((ns, nt)) for k in ("soi_deg", "rail_bar", "egr_pct", "vgt_pct", "fuel_mg")}
    for i, n in enumerate(speeds):
        tfl = fl_torque[i]
        target_fl = float(np.interp(n, bfl_n, bfl_p))
        for j, tq in enumerate(torques):
            point = None
            if tq < tfl:
                egr_below = float(maps["egr_pct"][i, j - 1]) if j > 0 else None
                load = max(tq, 0.0) / tfl
                point = _part_load_point(
                    model, n, tq, load, egr_below, fl_set[i][0], target_fl, rules, p, lim
                )
            if point is None:
                point = (*fl_set[i], fl_fuel[i])
            for k, v in zip(
                ("soi_deg", "rail_bar", "egr_pct", "vgt_pct", "fuel_mg"), point, strict=True
            ):
                maps[k][i, j] = v
    out: dict[str, Any] = {
        "model": model,
        "generator": "plant.tools.baseline_gen.generate",
        "speed_rpm": speeds.tolist(),
        "torque_nm": torques.tolist(),
        "full_load_fuel_mg": [round(v, 4) for v in fl_fuel],
        "full_load_torque_nm": [round(v, 3) for v in fl_torque],
        "lambda_min": lim.lam_min,
        "idle_rpm": float(rules["idle_rpm"]),
    }
    for k, m in maps.items():
        out[k] = np.round(m, 4).tolist()
    return out


def write_json(data: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write ``data`` to ``path`` atomically (temp file + ``os.replace``)."""
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """Regenerate the shipped baseline JSON files (``python -m plant.tools.baseline_gen``)."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("models", nargs="*", default=list(PRESETS))
    ap.add_argument("--out-dir", default=str(OUT_DIR))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for model in args.models:
        data = generate(model)
        write_json(data, Path(args.out_dir) / _json_name(model))
        baseline_tables.cache_clear()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
