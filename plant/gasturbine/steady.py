"""Trim of the two-shaft gas turbine (reference §1.4): rhs = 0 at a given load.

With N_PT held at the speed reference and the VIGV on its schedule, ``scipy.optimize.root``
(``hybr``, scaled) solves for T_cc, P_cc, T_p, P_p, N_GG and the fuel flow, continuing from the
design point in load steps of at most 10 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import root

from plant.errors import OperatingPointError
from plant.gasturbine import model as m
from plant.gasturbine.schedule import vigv_schedule

_SCALE = np.array([1000.0, 1.0e6, 1000.0, 4.0e5, 1.0e4, 1.0])
_DSCALE = np.array([1e3, 1e6, 1e3, 1e5, 1e3])


@dataclass(frozen=True)
class Trim:
    """A trimmed steady state with its inputs and outputs."""

    x: np.ndarray
    u: np.ndarray
    outputs: dict[str, float]
    load_mw: float
    n_pt_rpm: float


def make_inputs(
    fuel: float,
    vigv: float,
    load_mw: float,
    t_amb_k: float = m.T_STD,
    p_amb_pa: float = m.P_STD,
    *,
    grid: bool = False,
    n_grid_rpm: float = 7700.0,
) -> np.ndarray:
    """Kernel input vector."""
    u = np.zeros(m.N_U)
    u[m.U_FUEL], u[m.U_VIGV], u[m.U_LOAD] = fuel, vigv, load_mw
    u[m.U_TAMB], u[m.U_PAMB] = t_amb_k, p_amb_pa
    u[m.U_GRID] = 1.0 if grid else 0.0
    u[m.U_NGRID] = n_grid_rpm
    return u


def _state(z: np.ndarray, n_pt: float, vigv: float) -> np.ndarray:
    x = np.empty(m.N_X)
    x[:5] = z[:5]
    x[5] = n_pt
    x[6] = z[5]
    x[7] = vigv
    return x


def _solve(p, load_mw, n_pt, t_amb, p_amb, z0):
    th = math.sqrt(t_amb / m.T_STD)

    def f(zs):
        z = zs * _SCALE
        if np.any(z[:5] <= 0.0) or z[5] <= 0.0:
            return np.full(6, 1e3)
        vigv = vigv_schedule(z[4] / th / p[m.P_NGGD])
        x = _state(z, n_pt, vigv)
        u = make_inputs(z[5], vigv, load_mw, t_amb, p_amb)
        dx = m.residual(x, u, p)
        return np.concatenate((dx[:5] / _DSCALE, [dx[5] / 1e2]))

    sol = root(f, z0 / _SCALE, method="hybr", options={"xtol": 1e-12})
    # a start at the solution makes hybr report no progress: judge by the residual
    if not np.max(np.abs(f(sol.x))) < 1e-6:
        raise OperatingPointError(
            f"gas-turbine trim did not converge at load {load_mw:.2f} MW, N_PT {n_pt:.0f} rpm: "
            f"{sol.message}"
        )
    return sol.x * _SCALE


def trim(
    p: np.ndarray,
    load_mw: float,
    *,
    n_pt_rpm: float = 7700.0,
    t_amb_c: float = 15.0,
    p_amb_bar: float = 1.01325,
) -> Trim:
    """Steady state at ``load_mw`` (demand at rated PT speed) and PT speed ``n_pt_rpm``.

    Raises
    ------
    OperatingPointError
        No steady state (load out of the engine's range).
    """
    t_amb, p_amb = t_amb_c + 273.15, p_amb_bar * 1e5
    d = m.design_closure({n: float(p[i]) for n, i in m.PARAM_INDEX.items()})
    z = np.array([d.tit, d.p2, d.t4, d.p4, p[m.P_NGGD], d.mdot_fuel])
    pd_mw = p[m.P_PLOADD] * 1e-6
    if not 0.05 * pd_mw <= load_mw <= 1.15 * pd_mw:
        raise OperatingPointError(
            f"gas-turbine trim: load {load_mw} MW outside 5 .. 115 % of {pd_mw:.2f} MW"
        )
    start = (pd_mw, p[m.P_NPTD], m.T_STD, m.P_STD)
    target = (load_mw, n_pt_rpm, t_amb, p_amb)
    steps = max(1, math.ceil(abs(load_mw - pd_mw) / (0.1 * pd_mw)))
    steps = max(steps, 1 if abs(t_amb - m.T_STD) < 5 and abs(n_pt_rpm - start[1]) < 300 else 4)
    for k in range(1, steps + 1):
        a = k / steps
        args = [s + a * (t - s) for s, t in zip(start, target, strict=True)]
        z = _solve(p, args[0], args[1], args[2], args[3], z)
    vigv = vigv_schedule(z[4] / math.sqrt(t_amb / m.T_STD) / p[m.P_NGGD])
    x = _state(z, n_pt_rpm, vigv)
    u = make_inputs(z[5], vigv, load_mw, t_amb, p_amb, n_grid_rpm=n_pt_rpm)
    y = np.zeros(m.N_Y)
    m.outputs(x, u, p, y)
    return Trim(x, u, dict(zip(m.OUTPUTS, map(float, y), strict=True)), load_mw, n_pt_rpm)
