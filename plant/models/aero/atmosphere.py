"""ISO 2533 standard atmosphere (ISA) with a base-temperature offset and ram-air recovery.

Numba functions (``@njit(cache=True)``) so the aviation diesel's kernel can inline them; the
Python wrapper :func:`isa` returns a dict for tests and tools.

* troposphere (h <= 11 km): ``T_s = T_base - 0.0065 h``,
  ``p_s = 101325 (1 - 0.0065 h / 288.15) ** 5.25588`` Pa;
* lower stratosphere (11-20 km): ``T_s = T_base - 71.5 K``,
  ``p_s = 22632.06 exp(-1.576883e-4 (h - 11000))`` Pa;
* ``rho = p_s / (287.053 T_s)``.

A base temperature other than 288.15 K (an ISA+dT day) changes temperature and density only,
not the pressure (the pressure altitude is what the barometric formula gives). Ram air with
full recovery: ``T_t = T_s + V**2 / 2009.4`` (``2 c_p`` of air), ``p_t = p_s (T_t / T_s) ** 3.5``.
Above 20 km the stratosphere formula is used as is (the signal range ends at 20 km).
"""

from __future__ import annotations

import math

from numba import njit

#: Sea-level standard temperature, K.
T0_K = 288.15
#: Sea-level standard pressure, Pa.
P0_PA = 101325.0
#: Specific gas constant of dry air, J/(kg K).
R_AIR = 287.053
#: Tropopause altitude, m.
H_TROPO_M = 11000.0
#: Pressure at the tropopause, Pa.
P_TROPO_PA = 22632.06
#: Temperature lapse rate in the troposphere, K/m.
LAPSE_K_M = 0.0065
#: ``2 c_p`` of air, J/(kg K): the ram temperature rise is ``V**2 / (2 c_p)``.
TWO_CP = 2009.4


@njit(cache=True)
def static_p(h: float) -> float:
    """Static pressure (Pa) at pressure altitude ``h`` (m)."""
    if h <= H_TROPO_M:
        return P0_PA * (1.0 - LAPSE_K_M * h / T0_K) ** 5.25588
    return P_TROPO_PA * math.exp(-1.576883e-4 * (h - H_TROPO_M))


@njit(cache=True)
def static_t(h: float, t_base_k: float) -> float:
    """Static temperature (K) at altitude ``h`` (m) for a sea-level temperature ``t_base_k``."""
    if h <= H_TROPO_M:
        return t_base_k - LAPSE_K_M * h
    return t_base_k - LAPSE_K_M * H_TROPO_M


@njit(cache=True)
def total_t(t_s: float, v: float) -> float:
    """Total (ram) temperature, K, at airspeed ``v`` (m/s), full recovery."""
    return t_s + v * v / TWO_CP


@njit(cache=True)
def total_p(p_s: float, t_s: float, t_t: float) -> float:
    """Total (ram) pressure, Pa (isentropic, ``gamma = 1.4``)."""
    return p_s * (t_t / t_s) ** 3.5


def isa(altitude_m: float, t_base_c: float = 15.0, airspeed_mps: float = 0.0) -> dict[str, float]:
    """Atmosphere at an altitude (Python wrapper of the kernel functions).

    Parameters
    ----------
    altitude_m : float
        Pressure altitude, m.
    t_base_c : float
        Sea-level temperature of the day, degC (15 = standard).
    airspeed_mps : float
        True airspeed, m/s (for the ram values).

    Returns
    -------
    dict
        ``p_pa``, ``t_k``, ``rho_kg_m3`` (static) and ``p_total_pa``, ``t_total_k``.
    """
    h = float(altitude_m)
    p = static_p(h)
    t = static_t(h, float(t_base_c) + 273.15)
    tt = total_t(t, float(airspeed_mps))
    return {
        "p_pa": p,
        "t_k": t,
        "rho_kg_m3": p / (R_AIR * t),
        "p_total_pa": total_p(p, t, tt),
        "t_total_k": tt,
    }
