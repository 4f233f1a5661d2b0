"""The shipped baseline calibration values: an engineer's reasonable first calibration.

The tables live in ``baseline_<preset>.json`` next to this module; they were generated offline
from the engine model by :func:`generate` (run ``python -m plant.ecu.baseline`` to regenerate
them) with these rules, per preset, on a speed x torque-demand grid:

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
import functools
import json
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import FormatError, OperatingPointError, SignalError, UnknownNameError
from plant.fileio import atomic_write_text

logger = logging.getLogger(__name__)

PRESETS: tuple[str, ...] = ("hd-12.7", "pc-2.0")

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
    from plant.models.steady import _steady

    return _steady(model, n, torque, fuel, soi, rail, egr, vgt, False, None, baseline_guess=False)


def _mbt(model: str, n: float, r: dict[str, Any]) -> float:
    """MBT timing of the model at the point of result ``r``."""
    from plant.models import combustion
    from plant.models.steady import params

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


def generate(model: str) -> dict[str, Any]:
    """Generate the baseline tables of ``model`` from the engine model (a few seconds).

    Returns the JSON-ready dictionary (see :func:`tables_from_dict`).
    """
    from plant.models.presets import (
        P_LAMBDA_MIN,
        P_PCP_MAX,
        P_RAIL_MAX,
        P_RAIL_MIN,
        P_T_EXH_MAX_C,
        P_TURBO_KRPM_MAX,
        fuel_max_mg,
    )
    from plant.models.steady import params

    if model not in _RULES:
        raise UnknownNameError("engine model preset", model, _RULES)
    rules = _RULES[model]
    p = params(model)
    lam_min = float(p[P_LAMBDA_MIN])
    pcp_lim = float(p[P_PCP_MAX]) - 8.0
    turbo_lim = float(p[P_TURBO_KRPM_MAX]) - 10.0
    texh_lim = float(p[P_T_EXH_MAX_C]) - 20.0
    speeds = np.array(rules["speeds"], dtype=float)
    torques = np.array(rules["torques"], dtype=float)
    bfl_n, bfl_p = rules["boost_fl"]

    def rail_at(n: float, load: float) -> float:
        r = rules["rail_lo"] + rules["rail_n"] * n / 1000.0 + rules["rail_load"] * load
        return float(min(max(r, p[P_RAIL_MIN]), p[P_RAIL_MAX]))

    # --- full load per speed
    fl_fuel, fl_torque, fl_set = [], [], []
    for n in speeds:
        fuel = fuel_max_mg(p, n)
        rail = rail_at(n, 1.0)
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
            if r["pcp_bar"] > pcp_lim:
                soi -= (r["pcp_bar"] - pcp_lim) / 2.0 + 0.2
                changed = True
                r = _eval(model, n, fuel=fuel, soi=soi, rail=rail, egr=0.0, vgt=vgt)
            if r["turbo_krpm"] > turbo_lim:
                target -= 0.05
                changed = True
            if r["lambda"] < lam_min + 0.05 or r["t_exh_c"] > texh_lim:
                fuel *= 0.98
                changed = True
            if not changed:
                break
        fl_fuel.append(fuel)
        fl_torque.append(r["torque_nm"])
        fl_set.append((soi, rail, 0.0, vgt))
        logger.info(
            "full load %s rpm: fuel %.1f mg torque %.1f Nm vgt %.1f soi %.1f",
            n,
            fuel,
            r["torque_nm"],
            vgt,
            soi,
        )

    ns, nt = speeds.size, torques.size
    maps = {k: np.zeros((ns, nt)) for k in ("soi_deg", "rail_bar", "egr_pct", "vgt_pct", "fuel_mg")}
    for i, n in enumerate(speeds):
        tfl = fl_torque[i]
        target_fl = float(np.interp(n, bfl_n, bfl_p))
        for j, tq in enumerate(torques):
            if tq >= tfl:
                soi, rail, egr, vgt = fl_set[i]
                fuel = fl_fuel[i]
            else:
                load = max(tq, 0.0) / tfl
                rail = rail_at(n, load)
                egr = (
                    rules["egr_max"]
                    * (1.0 - load / 0.7)
                    * (1.0 - max(n - rules["n_egr"], 0.0) / 1000.0)
                )
                egr = float(min(max(egr, 0.0), rules["egr_max"]))
                if j > 0:  # never more EGR than at the lower torque (smooth, monotone map)
                    egr = min(egr, float(maps["egr_pct"][i, j - 1]))
                target = 1.03 + (target_fl - 1.03) * load**1.3
                soi = fl_set[i][0] + 2.0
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
                        r["lambda"] < lam_min + 0.1 or r["t_exh_c"] > texh_lim
                    ) and vgt > vgt_lo + 0.5:
                        target += 0.1  # more boost for smoke / exhaust temperature margin
                        changed = True
                    elif (
                        egr > 0.0
                        and r["egr_rate_pct"] < 0.4 * egr
                        and r["lambda"] > 1.6
                        and vgt > 20.5
                    ):
                        target += 0.05  # close the VGT a little: back-pressure drives EGR
                        changed = True
                    if r["pcp_bar"] > pcp_lim:
                        soi -= (r["pcp_bar"] - pcp_lim) / 2.0 + 0.2
                        changed = True
                    if not changed:
                        break
                if r is None:
                    soi, rail, egr, vgt = fl_set[i]
                    fuel = fl_fuel[i]
                else:
                    r = _eval(model, n, torque=tq, soi=soi, rail=rail, egr=egr, vgt=vgt)
                    fuel = r["fuel_mg"]
            maps["soi_deg"][i, j] = soi
            maps["rail_bar"][i, j] = rail
            maps["egr_pct"][i, j] = egr
            maps["vgt_pct"][i, j] = vgt
            maps["fuel_mg"][i, j] = fuel
    out: dict[str, Any] = {
        "model": model,
        "generator": "plant.ecu.baseline.generate",
        "speed_rpm": speeds.tolist(),
        "torque_nm": torques.tolist(),
        "full_load_fuel_mg": [round(v, 4) for v in fl_fuel],
        "full_load_torque_nm": [round(v, 3) for v in fl_torque],
        "lambda_min": lam_min,
        "idle_rpm": float(rules["idle_rpm"]),
    }
    for k, m in maps.items():
        out[k] = np.round(m, 4).tolist()
    return out


def write_json(data: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write ``data`` to ``path`` atomically (temp file + ``os.replace``)."""
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """Regenerate the shipped baseline JSON files (``python -m plant.ecu.baseline``)."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("models", nargs="*", default=list(PRESETS))
    ap.add_argument("--out-dir", default=str(Path(__file__).parent))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for model in args.models:
        data = generate(model)
        write_json(data, Path(args.out_dir) / _json_name(model))
        baseline_tables.cache_clear()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
