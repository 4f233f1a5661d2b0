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
from typing import Any

import numpy as np
from numba import njit

from plant import signals
from plant.errors import OperatingPointError, SignalError
from plant.models import engine as eng
from plant.models.presets import (
    DEFAULT_PRESET,
    P_AFS,
    P_N_MAX,
    P_N_MIN,
    P_P_AMB,
    P_RAIL_MAX,
    P_RAIL_MIN,
    P_SOI_MAX,
    P_SOI_MIN,
    P_VGT_MAX,
    P_VGT_MIN,
    P_W_T_MIN,
    P_X_OC,
    fuel_max_mg,
)
from plant.models.presets import preset as _preset

logger = logging.getLogger(__name__)

#: presets with shipped baseline tables (used for the first fuel guess)
_BASELINE_MODELS = ("hd-12.7", "pc-2.0")

#: reference turbo speed used to scale the w_t residual (rad/s)
_W_REF = 1.0e4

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


@njit(cache=True)
def _resid(p, y, n, fuel, soi, rail, egr, vgt, out):
    pamb = p[P_P_AMB]
    xoc = p[P_X_OC]
    r = eng._rates(
        p,
        y[0] * pamb,
        y[1] * pamb,
        xoc,
        xoc,
        y[2] * _W_REF,
        egr,
        egr,
        vgt,
        n,
        fuel,
        soi,
        rail,
        egr,
        vgt,
    )
    out[0] = r[0] / pamb
    out[1] = r[1] / pamb
    out[2] = r[4] / _W_REF
    return math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])


@njit(cache=True)
def _solve3(a, b):
    """Solve the 3x3 system a x = b in place (Gaussian elimination, partial pivoting)."""
    for k in range(3):
        piv = k
        for i in range(k + 1, 3):
            if abs(a[i, k]) > abs(a[piv, k]):
                piv = i
        if piv != k:
            for j in range(3):
                a[k, j], a[piv, j] = a[piv, j], a[k, j]
            b[k], b[piv] = b[piv], b[k]
        if a[k, k] == 0.0:
            return False
        for i in range(k + 1, 3):
            f = a[i, k] / a[k, k]
            for j in range(k, 3):
                a[i, j] -= f * a[k, j]
            b[i] -= f * b[k]
    for k in range(2, -1, -1):
        s = b[k]
        for j in range(k + 1, 3):
            s -= a[k, j] * b[j]
        b[k] = s / a[k, k]
    return True


@njit(cache=True)
def _clip_y(p, y):
    y[0] = min(max(y[0], 0.3), 20.0)
    y[1] = min(max(y[1], 0.3), 30.0)
    y[2] = min(max(y[2], p[P_W_T_MIN] / _W_REF), 20.0)


@njit(cache=True)
def _ptc(p, y, n, fuel, soi, rail, egr, vgt, tol, h0):
    """Pseudo-transient continuation from ``y`` (scaled p_im, p_em, w_t), in place.

    Implicit-Euler steps of growing length follow the physical transient (so the solution is
    the equilibrium the engine settles to) and end in plain Newton. Returns the final
    residual norm (normalised derivatives, 1/s).
    """
    f = np.empty(3)
    f2 = np.empty(3)
    yt = np.empty(3)
    yk = np.empty(3)
    jac = np.empty((3, 3))
    rhs = np.empty(3)
    fn = _resid(p, y, n, fuel, soi, rail, egr, vgt, f)
    h = h0
    for _ in range(200):
        if fn < tol:
            break
        for i in range(3):
            yk[i] = y[i]
        ok = False
        n_it = 0
        for n_it in range(10):  # noqa: B007 (n_it is used after the loop)
            # Newton on G(z) = z - y_k - h F(z); F and its FD Jacobian at the iterate y
            for j in range(3):
                for i in range(3):
                    yt[i] = y[i]
                dy = 1e-7 * max(abs(y[j]), 1e-3)
                yt[j] += dy
                _resid(p, yt, n, fuel, soi, rail, egr, vgt, f2)
                for i in range(3):
                    jac[i, j] = -h * (f2[i] - f[i]) / dy
            for i in range(3):
                jac[i, i] += 1.0
                rhs[i] = -(y[i] - yk[i] - h * f[i])
            if not _solve3(jac, rhs):
                break
            step = 0.0
            for i in range(3):
                y[i] += rhs[i]
                step = max(step, abs(rhs[i]) / max(abs(y[i]), 1e-2))
            _clip_y(p, y)
            fn = _resid(p, y, n, fuel, soi, rail, egr, vgt, f)
            if not math.isfinite(fn):
                break
            if step < 1e-12 or (h > 1e6 and fn < tol):
                ok = True
                break
        if ok:
            h = min(h * (4.0 if n_it <= 3 else 1.5), 1e12)
        else:
            for i in range(3):
                y[i] = yk[i]
            fn = _resid(p, y, n, fuel, soi, rail, egr, vgt, f)
            h *= 0.2
            if h < 1e-6:
                break
    return fn


@njit(cache=True)
def _oxygen(p, y, n, fuel, soi, rail, egr, vgt):
    """Steady intake and exhaust oxygen fractions at the flow equilibrium ``y``."""
    pamb = p[P_P_AMB]
    xoc = p[P_X_OC]
    r = eng._core(
        p, y[0] * pamb, y[1] * pamb, xoc, xoc, y[2] * _W_REF, egr, egr, vgt, n, fuel, soi, rail
    )
    w_c = r[0]
    w_egr = r[1]
    w_ei = r[2]
    w_f = r[3]
    w_eo = r[4]
    afs = p[P_AFS]
    if w_eo <= 1e-12:
        return xoc, xoc
    a = w_egr * w_ei / w_eo
    b = -w_egr * w_f * afs * xoc / w_eo
    den = w_egr + w_c - a
    xoim = (b + xoc * w_c) / den if den > 1e-12 else xoc
    xoe = (w_ei * xoim - w_f * afs * xoc) / w_eo
    if xoe < 0.0:
        xoe = 0.0
        xoim = xoc * w_c / max(w_c + w_egr, 1e-12)
    return min(max(xoim, 0.0), xoc), min(xoe, xoc)


@njit(cache=True)
def _solve(p, n, fuel, soi, rail, egr, vgt, y, warm=False):
    """Equilibrium from the guess ``y`` (in place); returns the residual norm.

    A warm start (``y`` near an equilibrium) first tries long pseudo-time steps (nearly plain
    Newton) and falls back to the full continuation from the same start if that fails.
    """
    if warm:
        y0 = y.copy()
        fn = _ptc(p, y, n, fuel, soi, rail, egr, vgt, 1e-11, 100.0)
        if fn < 1e-11:
            return fn
        for i in range(3):
            y[i] = y0[i]
    return _ptc(p, y, n, fuel, soi, rail, egr, vgt, 1e-11, 0.01)


@njit(cache=True)
def _torque_at(p, n, fuel, soi, rail, egr, vgt, y):
    """Brake torque at the flow equilibrium ``y`` (with its steady oxygen fractions)."""
    pamb = p[P_P_AMB]
    xoim, xoem = _oxygen(p, y, n, fuel, soi, rail, egr, vgt)
    r = eng._core(
        p, y[0] * pamb, y[1] * pamb, xoim, xoem, y[2] * _W_REF, egr, egr, vgt, n, fuel, soi, rail
    )
    return r[10]


@njit(cache=True)
def _solve_torque(p, n, target, fuel_hi, fuel_guess, soi, rail, egr, vgt, y):
    """Fuel holding brake torque ``target``; returns ``(fuel, torque, residual, status)``.

    Secant iteration on the fuel from ``fuel_guess`` (torque is nearly linear in fuel), each
    air-path solve warm-started from the previous one. status: 0 ok, 1 above the maximum
    (the torque at ``fuel_hi`` is returned), 2 below the motoring torque (torque at 0 fuel).
    """
    f0 = min(max(fuel_guess, 0.0), fuel_hi)
    res = _solve(p, n, f0, soi, rail, egr, vgt, y, False)
    t0 = _torque_at(p, n, f0, soi, rail, egr, vgt, y)
    if abs(t0 - target) < 1e-5:
        return f0, t0, res, 0
    step = 0.03 * fuel_hi + 0.5
    f1 = f0 + step if f0 + step <= fuel_hi else f0 - step
    y1 = y.copy()
    res = _solve(p, n, f1, soi, rail, egr, vgt, y1, True)
    t1 = _torque_at(p, n, f1, soi, rail, egr, vgt, y1)
    fuel = f1
    tq = t1
    status = 0
    for _ in range(40):
        if abs(t1 - target) < 1e-5:
            break
        slope = (t1 - t0) / (f1 - f0) if f1 != f0 else 0.0
        if not slope > 1e-6:  # torque must rise with fuel; re-bracket crudely
            slope = 1.0
        fuel = f1 - (t1 - target) / slope
        at_hi = fuel >= fuel_hi
        at_lo = fuel <= 0.0
        fuel = min(max(fuel, 0.0), fuel_hi)
        yy = y1.copy()
        res = _solve(p, n, fuel, soi, rail, egr, vgt, yy, True)
        tq = _torque_at(p, n, fuel, soi, rail, egr, vgt, yy)
        if at_hi and f1 == fuel_hi and tq < target:
            status = 1
            y1 = yy
            break
        if at_lo and f1 == 0.0 and tq > target:
            status = 2
            y1 = yy
            break
        f0, t0 = f1, t1
        f1, t1 = fuel, tq
        y1 = yy
        if f0 == f1:  # clamped twice in a row at the same bound: decide there
            if fuel == fuel_hi and tq < target:
                status = 1
                break
            if fuel == 0.0 and tq > target:
                status = 2
                break
    for i in range(3):
        y[i] = y1[i]
    return fuel, tq, res, status


def _guess(p: np.ndarray, n: float) -> np.ndarray:
    return np.array([1.05, 1.15, max(0.4, 3.0 * p[P_W_T_MIN] / _W_REF)])


def solve_air_path(
    p: np.ndarray, speed_rpm: float, u: np.ndarray, y0: np.ndarray | None = None
) -> tuple[float, float, float, float, float] | None:
    """Air-path equilibrium ``(p_im, p_em, X_Oim, X_Oem, w_t)`` for inputs ``u`` at speed.

    Parameters
    ----------
    p : numpy.ndarray
        Parameter vector.
    speed_rpm : float
        Engine speed (rpm).
    u : numpy.ndarray
        Inputs (``engine.U_*`` layout), assumed already inside the actuator limits.
    y0 : numpy.ndarray, optional
        Start guess ``(p_im/p_amb, p_em/p_amb, w_t/1e4)``.

    Returns
    -------
    tuple or None
        The equilibrium, or ``None`` if no equilibrium was found (e.g. engine stopped).
    """
    if speed_rpm < 0.5 * p[P_N_MIN]:
        return None
    y = _guess(p, speed_rpm) if y0 is None else np.array(y0, dtype=np.float64)
    fuel, soi, rail, egr, vgt = (float(v) for v in u)
    res = _solve(p, speed_rpm, fuel, soi, rail, egr, vgt, y, False)
    if not (math.isfinite(res) and res < 1e-6):
        return None
    xoim, xoem = _oxygen(p, y, speed_rpm, fuel, soi, rail, egr, vgt)
    pamb = p[P_P_AMB]
    return y[0] * pamb, y[1] * pamb, xoim, xoem, y[2] * _W_REF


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
        baseline_guess=True,
    )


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
    baseline_guess: bool,
) -> dict[str, Any]:
    """:func:`steady_state`; ``baseline_guess=False`` starts the fuel search without the
    baseline torque-to-fuel table (the generator of that table uses it, so its output cannot
    depend on the previous tables)."""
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
        if all(g is not None for g in given):
            s = given
        else:
            from plant.ecu.baseline import settings as base_settings

            b = base_settings(model, n, torque_demand)
            s = tuple(
                b[k] if g is None else g
                for k, g in zip(("soi_deg", "rail_bar", "egr_pct", "vgt_pct"), given, strict=True)
            )
        soi = _clamp("soi_deg", s[0], p[P_SOI_MIN], p[P_SOI_MAX], clamped)
        rail = _clamp("rail_bar", s[1], p[P_RAIL_MIN], p[P_RAIL_MAX], clamped)
        egr = _clamp("egr_pct", s[2], 0.0, 100.0, clamped)
        vgt = _clamp("vgt_pct", s[3], p[P_VGT_MIN], p[P_VGT_MAX], clamped)
        return soi, rail, egr, vgt

    y = _guess(p, n)
    if v["torque_nm"] is not None:
        target = v["torque_nm"]
        soi, rail, egr, vgt = _settings(target)
        from plant.ecu.baseline import fuel_for_torque

        if baseline_guess and model in _BASELINE_MODELS:
            guess = fuel_for_torque(model, n, target)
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
            val = result[name] + rng.normal(0.0, a + r * abs(result[name]))
            result[name] = signals.get(name).clamp(float(val))
    result["clamped"] = clamped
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
    from plant.ecu.baseline import baseline_tables, settings

    t = baseline_tables(model)
    n = _finite("speed_rpm", speed_rpm)
    if n is None:
        raise SignalError("full_load: speed_rpm is required", signal="speed_rpm")
    fuel = float(np.interp(n, t.speed_rpm, t.full_load_fuel_mg))
    s = settings(model, n, float(t.torque_nm[-1]))
    return steady_state(model, speed_rpm=n, fuel_mg=fuel, **s)
