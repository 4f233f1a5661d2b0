"""Steady-state (MIL) evaluation of the engine: the noise-free equilibrium of the air path.

The equilibrium is solved algebraically, not by simulating seconds: pseudo-transient
continuation (implicit-Euler steps whose length grows as the residual falls, ending in plain
Newton) on the three flow-coupled states ``p_im``, ``p_em``, ``w_t`` in numba; the oxygen
fractions then follow from the steady mixing balance in closed form. With a torque demand the
fuel is found by a secant iteration on the brake torque (held to 1e-4 Nm).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from plant import signals
from plant.ecu import baseline as _baseline
from plant.errors import OperatingPointError, SignalError
from plant.models import engine as eng
from plant.models.airpath import (
    _W_REF,
    _guess,
    _oxygen,
    _solve,
    _solve_torque,
    _torque_at,
)
from plant.models.presets import (
    DEFAULT_PRESET,
    P_N_MAX,
    P_N_MIN,
    P_P_AMB,
    P_RAIL_MAX,
    P_RAIL_MIN,
    P_SOI_MAX,
    P_SOI_MIN,
    P_VGT_MAX,
    P_VGT_MIN,
    fuel_max_mg,
)
from plant.models.presets import preset as _preset

logger = logging.getLogger(__name__)

#: ``defaults(model, speed_rpm, torque_demand_nm)`` -> the four factor settings.
SettingsFn = Callable[[str, float, float], Mapping[str, float]]
#: ``fuel_guess(model, speed_rpm, torque_nm)`` -> a first fuel guess, mg.
FuelGuessFn = Callable[[str, float, float], float]

#: presets with shipped baseline tables (used for the first fuel guess)
_BASELINE_MODELS = ("hd-12.7", "pc-2.0")


#: result keys of :func:`steady_state` (every engine output signal plus the settings)
RESULT_SIGNALS: tuple[str, ...] = (
    "speed_rpm",
    "torque_nm",
    "fuel_mg",
    "fuel_kg_h",
    "bsfc_g_kwh",
    "power_kw",
    "nox_g_h",
    "nox_ppm",
    "soot_g_h",
    "soot_mg_m3",
    "t_exh_c",
    "pcp_bar",
    "turbo_krpm",
    "lambda",
    "egr_rate_pct",
    "p_boost_bar",
    "p_exh_bar",
    "soi_deg",
    "rail_bar",
    "egr_pct",
    "vgt_pct",
)


@functools.lru_cache(maxsize=8)
def _params(model: str) -> np.ndarray:
    p = _preset(model)
    p.setflags(write=False)
    return p


def params(model: str = DEFAULT_PRESET) -> np.ndarray:
    """Cached parameter vector of preset ``model`` (a fresh writable copy)."""
    return _params(model).copy()


def _finite(name: str, value: float | None) -> float | None:
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SignalError(
            f"steady_state: {name} = {value!r} is not a number", signal=name
        ) from None
    if not math.isfinite(v):
        raise SignalError(f"steady_state: {name} = {v} is not finite", signal=name)
    return v


def _clamp(name: str, value: float, lo: float, hi: float, clamped: list[str]) -> float:
    tol = 1e-9 * max(1.0, abs(lo), abs(hi))
    if value < lo - tol or value > hi + tol:
        new = min(max(value, lo), hi)
        if name not in clamped:  # once per call (the settings may be looked up repeatedly)
            logger.warning(
                "steady_state: %s = %g outside [%g, %g], clamped to %g", name, value, lo, hi, new
            )
            clamped.append(name)
        return new
    return min(max(value, lo), hi)


def steady_state(
    model: str = DEFAULT_PRESET,
    speed_rpm: float | None = None,
    torque_nm: float | None = None,
    fuel_mg: float | None = None,
    soi_deg: float | None = None,
    rail_bar: float | None = None,
    egr_pct: float | None = None,
    vgt_pct: float | None = None,
    noise: bool = False,
    seed: int | None = None,
    *,
    defaults: SettingsFn | None = _baseline.settings,
) -> dict[str, Any]:
    """Noise-free equilibrium of the engine at one operating point.

    Parameters
    ----------
    model : str
        Engine preset (``"pc-2.0"`` default, ``"hd-12.7"``).
    speed_rpm : float
        Engine speed; clamped to the preset's envelope ``[n_min, n_max]``.
    torque_nm, fuel_mg : float
        Exactly one: the brake torque to hold (fuel is solved for) or the injected fuel
        (mg/cycle/cylinder; clamped to ``[0, full-load fuel at that speed]``).
    soi_deg, rail_bar, egr_pct, vgt_pct : float, optional
        Calibration factors; those not given come from the baseline calibration
        (:func:`plant.ecu.baseline.settings`). Clamped to the actuator limits
        (EGR 0..100 %, VGT 20..100 %, SOI and rail to the preset's limits).
    noise : bool
        Add seeded measurement noise (:data:`plant.models.engine.NOISE_STD`) to the measured
        channels.
    seed : int, optional
        Seed of the noise generator.
    defaults : callable or None
        ``defaults(model, speed_rpm, torque_demand_nm)`` -> the factors not given (default
        :func:`plant.ecu.baseline.settings`); None requires all four factors.

    Returns
    -------
    dict
        Every engine output signal by its :mod:`plant.signals` name (see
        :data:`RESULT_SIGNALS`) plus ``"clamped"``: the list of input names that were clamped.

    Raises
    ------
    plant.errors.UnknownNameError
        Unknown preset (the message lists the valid ones).
    plant.errors.SignalError
        A NaN / infinite / non-numeric input (naming the signal), or neither / both of
        ``torque_nm`` and ``fuel_mg``.
    plant.errors.OperatingPointError
        The torque is not reachable at that speed (the message gives the reachable range).
    """
    return _steady(
        model,
        speed_rpm,
        torque_nm,
        fuel_mg,
        soi_deg,
        rail_bar,
        egr_pct,
        vgt_pct,
        noise,
        seed,
        defaults=defaults,
    )


def _factor_settings(
    model: str,
    p: np.ndarray,
    n: float,
    torque_demand: float,
    given: tuple[float | None, ...],
    defaults: SettingsFn | None,
    clamped: list[str],
) -> tuple[float, float, float, float]:
    """(soi, rail, egr, vgt): the given factors, the others from ``defaults``, clamped to the
    actuator limits (the clamped names appended to ``clamped``)."""
    if all(g is not None for g in given):
        s = given
    elif defaults is None:
        raise SignalError(
            "steady_state: without default settings give soi_deg, rail_bar, egr_pct and vgt_pct",
            signal="soi_deg",
        )
    else:
        b = defaults(model, n, torque_demand)
        s = tuple(
            b[k] if g is None else g
            for k, g in zip(("soi_deg", "rail_bar", "egr_pct", "vgt_pct"), given, strict=True)
        )
    soi = _clamp("soi_deg", s[0], p[P_SOI_MIN], p[P_SOI_MAX], clamped)
    rail = _clamp("rail_bar", s[1], p[P_RAIL_MIN], p[P_RAIL_MAX], clamped)
    egr = _clamp("egr_pct", s[2], 0.0, 100.0, clamped)
    vgt = _clamp("vgt_pct", s[3], p[P_VGT_MIN], p[P_VGT_MAX], clamped)
    return soi, rail, egr, vgt


def _steady(
    model: str,
    speed_rpm: float | None,
    torque_nm: float | None,
    fuel_mg: float | None,
    soi_deg: float | None,
    rail_bar: float | None,
    egr_pct: float | None,
    vgt_pct: float | None,
    noise: bool,
    seed: int | None,
    *,
    defaults: SettingsFn | None = _baseline.settings,
    fuel_guess: FuelGuessFn | None = _baseline.fuel_for_torque,
) -> dict[str, Any]:
    """:func:`steady_state` with its settings sources explicit.

    ``defaults(model, speed_rpm, torque_demand_nm) -> {soi_deg, rail_bar, egr_pct, vgt_pct}``
    fills the factors not given (None: all four must be given); ``fuel_guess(model,
    speed_rpm, torque_nm) -> fuel_mg`` starts the fuel search (None: 30 % of full-load fuel;
    the generator of the baseline tables uses None so that its output cannot depend on the
    previous tables)."""
    p = params(model)
    if speed_rpm is None:
        raise SignalError("steady_state: speed_rpm is required", signal="speed_rpm")
    values = {
        "speed_rpm": speed_rpm,
        "torque_nm": torque_nm,
        "fuel_mg": fuel_mg,
        "soi_deg": soi_deg,
        "rail_bar": rail_bar,
        "egr_pct": egr_pct,
        "vgt_pct": vgt_pct,
    }
    v = {k: _finite(k, val) for k, val in values.items()}
    if (v["torque_nm"] is None) == (v["fuel_mg"] is None):
        raise SignalError(
            "steady_state: give exactly one of torque_nm and fuel_mg", signal="torque_nm"
        )
    clamped: list[str] = []
    n = _clamp("speed_rpm", v["speed_rpm"], p[P_N_MIN], p[P_N_MAX], clamped)
    fmax = fuel_max_mg(p, n)

    def _settings(torque_demand: float) -> tuple[float, float, float, float]:
        given = (v["soi_deg"], v["rail_bar"], v["egr_pct"], v["vgt_pct"])
        return _factor_settings(model, p, n, torque_demand, given, defaults, clamped)

    y = _guess(p, n)
    if v["torque_nm"] is not None:
        target = v["torque_nm"]
        soi, rail, egr, vgt = _settings(target)
        if fuel_guess is not None and model in _BASELINE_MODELS:
            guess = fuel_guess(model, n, target)
        else:
            guess = 0.3 * fmax
        fuel, tq, res, status = _solve_torque(p, n, target, fmax, guess, soi, rail, egr, vgt, y)
        if status == 1:
            raise OperatingPointError(
                f"steady_state: torque {target:.1f} Nm is not reachable at {n:.0f} rpm with "
                f"{model}; the maximum there is {tq:.1f} Nm (full-load fuel {fmax:.1f} mg)"
            )
        if status == 2:
            raise OperatingPointError(
                f"steady_state: torque {target:.1f} Nm is below the motoring torque "
                f"{tq:.1f} Nm at {n:.0f} rpm with {model}"
            )
    else:
        fuel = _clamp("fuel_mg", v["fuel_mg"], 0.0, fmax, clamped)
        # settings depend on the torque demand: a short fixed point on the resulting torque
        tq_guess = 0.0
        for _ in range(3):
            soi, rail, egr, vgt = _settings(tq_guess)
            res = _solve(p, n, fuel, soi, rail, egr, vgt, y, tq_guess != 0.0)
            tq_new = _torque_at(p, n, fuel, soi, rail, egr, vgt, y)
            if abs(tq_new - tq_guess) < 0.05:
                break
            tq_guess = tq_new
            clamped = list(dict.fromkeys(clamped))
    clamped = list(dict.fromkeys(clamped))
    if not (math.isfinite(res) and res < 1e-6):
        raise OperatingPointError(
            f"steady_state: no air-path equilibrium found at {n:.0f} rpm, fuel {fuel:.2f} mg "
            f"(residual {res:.3g})"
        )
    result = _result(p, y, n, fuel, soi, rail, egr, vgt, noise, seed)
    result["clamped"] = clamped
    return result


def _result(
    p: np.ndarray,
    y: np.ndarray,
    n: float,
    fuel: float,
    soi: float,
    rail: float,
    egr: float,
    vgt: float,
    noise: bool,
    seed: int | None,
) -> dict[str, Any]:
    """The engine outputs at a solved air-path equilibrium ``y`` (plus the settings)."""
    xoim, xoem = _oxygen(p, y, n, fuel, soi, rail, egr, vgt)
    pamb = p[P_P_AMB]
    u = np.array([fuel, soi, rail, egr, vgt])
    x = eng.make_state(p, y[0] * pamb, y[1] * pamb, xoim, xoem, y[2] * _W_REF, egr, vgt, u, n)
    out = np.empty(eng.N_Y)
    eng.engine_outputs(x, u, n, p, out)
    result: dict[str, Any] = {
        name: float(out[eng.Y_INDEX[name]]) for name in eng.Y_NAMES if name in signals.BY_NAME
    }
    result.update(
        {
            "speed_rpm": n,
            "fuel_mg": fuel,
            "soi_deg": soi,
            "rail_bar": rail,
            "egr_pct": egr,
            "vgt_pct": vgt,
        }
    )
    result = {k: result[k] for k in RESULT_SIGNALS}
    if noise:
        rng = np.random.default_rng(seed)
        for name, (a, r) in eng.NOISE_STD.items():
            if name not in result:  # t_coolant_c: a dynamic (warm-up) channel
                continue
            val = result[name] + rng.normal(0.0, a + r * abs(result[name]))
            result[name] = signals.get(name).clamp(float(val))
    return result


def full_load(model: str = DEFAULT_PRESET, speed_rpm: float | None = None) -> dict[str, Any]:
    """Steady state at the baseline calibration's full-load fuel at ``speed_rpm``.

    The fuel is the baseline full-load curve (the injector limit reduced where the smoke,
    exhaust-temperature margins require), the factors those of the baseline maps at full
    load.

    Returns
    -------
    dict
        As :func:`steady_state`.
    """
    t = _baseline.baseline_tables(model)
    n = _finite("speed_rpm", speed_rpm)
    if n is None:
        raise SignalError("full_load: speed_rpm is required", signal="speed_rpm")
    fuel = float(np.interp(n, t.speed_rpm, t.full_load_fuel_mg))
    s = _baseline.settings(model, n, float(t.torque_nm[-1]))
    return steady_state(model, speed_rpm=n, fuel_mg=fuel, **s)
