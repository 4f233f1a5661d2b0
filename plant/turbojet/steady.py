"""Trim (steady state) of the turbojet: Newton-type solve of rhs = 0 (reference §1.5).

The gas states (T_b, P_b, T_n, P_n) and the fuel flow are solved for a fixed shaft speed with
``scipy.optimize.root`` (``hybr``, scaled), continuing from the design point in steps of at
most 0.1 in relative speed. A CPR target adds the speed as an unknown (solved by a bracketed
outer search on speed). The FCU states are set so that the metered flow equals the trimmed
fuel flow with the pump at its drive speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, root

from plant.errors import OperatingPointError
from plant.turbojet import model as m

_SCALE = np.array([1000.0, 4.0e5, 1000.0, 2.0e5, 0.1])


@dataclass(frozen=True)
class Trim:
    """A trimmed steady state: full state vector, the matching FCU command and outputs."""

    x: np.ndarray
    fuel_cmd_kg_s: float
    outputs: dict[str, float]
    altitude_m: float = 0.0
    mach: float = 0.0
    dt_isa_k: float = 0.0
    pump_const: bool = False


def _solve_gas(n_rpm: float, alt: float, mach: float, dt_isa: float, p: np.ndarray, z0):
    def f(zs):
        z = zs * _SCALE
        if z[0] <= 0 or z[1] <= 0 or z[2] <= 0 or z[3] <= 0 or z[4] <= 0:
            return np.full(5, 1e3)
        dx = m.gas_residual(z[:4], n_rpm, z[4], alt, mach, dt_isa, p)
        return np.array([dx[0] / 1e3, dx[1] / 1e5, dx[2] / 1e3, dx[3] / 1e5, dx[4] / 1e2])

    sol = root(f, z0 / _SCALE, method="hybr", options={"xtol": 1e-11})
    # a start at the solution makes hybr report no progress: judge by the residual
    if not np.max(np.abs(f(sol.x))) < 1e-6:
        raise OperatingPointError(
            f"turbojet trim did not converge at N = {n_rpm:.0f} rpm, altitude {alt:.0f} m, "
            f"M {mach:.3f}: {sol.message}"
        )
    return sol.x * _SCALE


def _design_guess(p: np.ndarray) -> np.ndarray:
    des = m.design_closure(
        mdot_d=p[m.P_MD],
        pi_d=p[m.P_PID],
        eta_cd=p[m.P_ETACD],
        eta_td=p[m.P_ETATD],
        h_f=p[m.P_HF],
        eta_b=p[m.P_ETAB],
        sigma_b=p[m.P_SIGB],
        eta_m=p[m.P_ETAM],
    )
    return np.array([m.TIT_DESIGN, des.p3, des.t5, des.p_n, des.mdot_fuel])


def gas_at_speed(n_rpm: float, alt: float, mach: float, dt_isa: float, p: np.ndarray) -> np.ndarray:
    """Steady (T_b, P_b, T_n, P_n, fuel) at shaft speed ``n_rpm``, by continuation."""
    z = _design_guess(p)
    t2 = m._intake(p, alt, mach, dt_isa)[2]
    n_start = p[m.P_ND] * math.sqrt(t2 / m.T_STD)
    # continuation in corrected speed from 1.0 (the design point) and in flight condition
    if alt != 0.0 or mach != 0.0 or dt_isa != 0.0:
        for f in (0.5, 1.0):
            ns = p[m.P_ND] + f * (n_start - p[m.P_ND])
            z = _solve_gas(ns, alt * f, mach * f, dt_isa * f, p, z)
    else:
        z = _solve_gas(n_start, alt, mach, dt_isa, p, z)
    steps = max(1, math.ceil(abs(n_rpm - n_start) / (0.1 * p[m.P_ND])))
    for k in range(1, steps + 1):
        z = _solve_gas(n_start + (n_rpm - n_start) * k / steps, alt, mach, dt_isa, p, z)
    return z


def _speed_for_cpr(p: np.ndarray, cpr: float, alt: float, ma: float, dt: float):
    """Walk down the operating line from corrected design speed to bracket ``cpr``, then
    solve on speed with warm starts."""
    p2 = m._intake(p, alt, ma, dt)[3]
    t2 = m._intake(p, alt, ma, dt)[2]
    nc = p[m.P_ND] * math.sqrt(t2 / m.T_STD)
    hi = 1.08 * nc
    z_hi = gas_at_speed(hi, alt, ma, dt, p)
    if z_hi[1] / p2 < cpr:
        raise OperatingPointError(f"turbojet trim: CPR {cpr} above the operating line")
    n_lo, z_lo = hi, z_hi
    while z_lo[1] / p2 > cpr:
        n_new = n_lo - 0.04 * nc
        if n_new < 0.4 * nc:
            raise OperatingPointError(
                f"turbojet trim: CPR {cpr} below the operating line at altitude {alt:.0f} m"
            )
        hi, z_hi = n_lo, z_lo
        n_lo, z_lo = n_new, _solve_gas(n_new, alt, ma, dt, p, z_lo)
    guess = [z_lo]

    def g(n: float) -> float:
        z = _solve_gas(n, alt, ma, dt, p, guess[0])
        guess[0] = z
        return z[1] / p2 - cpr

    n = brentq(g, n_lo, hi, xtol=1e-4)
    return n, _solve_gas(n, alt, ma, dt, p, guess[0])


def trim(
    p: np.ndarray,
    *,
    n_rpm: float | None = None,
    cpr: float | None = None,
    altitude_m: float = 0.0,
    mach: float = 0.0,
    dt_isa_k: float = 0.0,
    pump_const: bool = False,
) -> Trim:
    """Steady state at a shaft speed or at a compressor pressure ratio.

    Raises
    ------
    OperatingPointError
        Neither or both of ``n_rpm``/``cpr`` given, or no steady state there.
    """
    if (n_rpm is None) == (cpr is None):
        raise OperatingPointError("turbojet trim: give exactly one of n_rpm or cpr")
    alt, ma, dt = float(altitude_m), float(mach), float(dt_isa_k)
    if cpr is not None:
        n_rpm, z = _speed_for_cpr(p, float(cpr), alt, ma, dt)
    else:
        z = gas_at_speed(float(n_rpm), alt, ma, dt, p)
    x = np.zeros(m.N_X)
    x[:4] = z[:4]
    x[4] = n_rpm
    mf = float(z[4])
    pump = 1.0 if pump_const else float(n_rpm) / p[m.P_ND]
    x[7] = x[9] = pump
    x[6] = pump / (p[m.P_MK] * p[m.P_MKI])
    if not 0.0 < mf < p[m.P_MFMAX]:
        raise OperatingPointError(f"turbojet trim: fuel {mf:.4f} kg/s outside the FCU range")
    th0 = p[m.P_TH0]
    x[5] = brentq(lambda th: m._metered_fuel(p, th, pump) - mf, th0, 1.0, xtol=1e-12)
    cmd = p[m.P_MFMAX] * (x[5] - th0) / (1.0 - th0)
    u = make_inputs(cmd, alt, ma, dt, pump_const=pump_const)
    y = np.zeros(m.N_Y)
    m.outputs(x, u, p, y)
    return Trim(x, cmd, dict(zip(m.OUTPUTS, map(float, y), strict=True)), alt, ma, dt, pump_const)


def make_inputs(
    fuel_cmd: float,
    alt: float,
    mach: float,
    dt_isa: float,
    *,
    fuel_ext: float = -1.0,
    pump_const: bool = False,
) -> np.ndarray:
    """Kernel input vector."""
    u = np.zeros(m.N_U)
    u[m.U_FUEL_CMD], u[m.U_ALT], u[m.U_MACH], u[m.U_DTISA] = fuel_cmd, alt, mach, dt_isa
    u[m.U_FUEL_EXT] = fuel_ext
    u[m.U_PUMP_CONST] = 1.0 if pump_const else 0.0
    return u
