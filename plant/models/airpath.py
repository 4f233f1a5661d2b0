"""The air-path equilibrium of the engine model (numba): the solver behind the steady state
and the settled initial state of the executive.

Pseudo-transient continuation (implicit-Euler steps whose length grows as the residual falls,
ending in plain Newton) on the three flow-coupled states ``p_im``, ``p_em``, ``w_t``; the oxygen
fractions then follow from the steady mixing balance in closed form. :func:`init_state` builds
an engine state vector settled at that equilibrium (used by :class:`plant.executive.Plant`).
Depends on :mod:`plant.models.engine` only (the engine does not import it).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.models import engine as eng
from plant.models.engine import (
    P_RAIL_NOM,
    P_SOI_NOM,
    U_EGR,
    U_VGT,
    make_state,
)
from plant.models.presets import (
    P_AFS,
    P_N_MIN,
    P_P_AMB,
    P_VGT_MAX,
    P_VGT_MIN,
    P_W_T_MIN,
    P_X_OC,
)

#: reference turbo speed used to scale the w_t residual (rad/s)
_W_REF = 1.0e4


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


def init_state(
    p: np.ndarray,
    speed_rpm: float,
    fuel_mg: float = 0.0,
    egr_pct: float = 0.0,
    vgt_pct: float = 100.0,
) -> np.ndarray:
    """A start state at the air-path equilibrium of the given operating point.

    Timing and rail pressure are the preset's nominal values. If the equilibrium solve fails
    (e.g. at 0 rpm) the state falls back to ambient manifolds and a slow turbo.

    Parameters
    ----------
    p : numpy.ndarray
        Parameter vector.
    speed_rpm : float
        Engine speed.
    fuel_mg : float
        Injected fuel (mg/cycle/cylinder).
    egr_pct, vgt_pct : float
        Actuator positions (clamped to 0..100 and 20..100).

    Returns
    -------
    numpy.ndarray
        State vector of length :data:`N_X` with settled actuators, buffers and sensors.
    """
    u = np.array(
        [
            max(fuel_mg, 0.0),
            p[P_SOI_NOM],
            p[P_RAIL_NOM],
            min(max(egr_pct, 0.0), 100.0),
            min(max(vgt_pct, p[P_VGT_MIN]), p[P_VGT_MAX]),
        ]
    )
    sol = solve_air_path(p, float(speed_rpm), u)
    if sol is None:
        pamb = p[P_P_AMB]
        sol = (pamb, 1.01 * pamb, p[P_X_OC], p[P_X_OC], 10.0 * p[P_W_T_MIN])
    return make_state(p, *sol, egr_pct=u[U_EGR], vgt_pct=u[U_VGT], u=u, speed_rpm=float(speed_rpm))
