"""Calibration submodels on top of the mean-value air path (numba, cycle-averaged).

The published Wahlström & Eriksson model has no injection timing, rail pressure or emissions.
These smooth empirical correlations add them; each one reduces to the published model at the
preset's nominal timing ``soi_nom`` and rail pressure ``rail_nom`` (all multipliers exactly 1
there). Symbols: ``soi`` main injection timing (degCA before TDC, advance positive), ``rail``
(bar), ``load = u_d / fuel_ref`` (fraction of the preset's reference full-load fuel),
``x_egr`` EGR mass fraction of the intake, ``X_Oim`` intake oxygen mass fraction.

Indicated efficiency (timing)
    ``soi_mbt = soi_mbt0 + soi_mbt_n n/1000 + soi_mbt_load load + soi_mbt_egr x_egr
    + soi_mbt_rail (rail - rail_nom)/1000``;
    ``m(soi) = max(eta_soi_min, 1 - k_soi (soi - soi_mbt)^2)`` and the multiplier on the gross
    indicated work is ``m(soi) / m(soi_nom)``: an interior BSFC optimum at MBT, 1 at nominal.
Rail pump work (per cycle, J)
    ``(rail - rail_nom) 1e5 n_cyl (u_d 1e-6 / rho_fuel + v_leak) / eta_pump``: injected volume
    plus the pump's leakage/return volume, so the relative cost is largest at light load.
Exhaust temperature (timing)
    the Seliger-cycle heat factor ``eta_sc`` is multiplied by
    ``clip(1 + k_texh_soi (soi_nom - soi), 0.7, 1.5)``: retard raises T_exh, advance lowers it.
NOx (Zeldovich-like)
    flame temperature ``T_f = T_1 r_c^(gamma_a-1) + nox_dt_ad (X_Oim/X_Oc)^nox_a_o2
    + nox_k_soi (soi - soi_nom) + nox_k_rail (rail - rail_nom) + nox_k_load load``;
    emission index ``EI = nox_c exp(-nox_e / T_f) (X_Oim/X_Oc)^nox_b_o2
    (1000/n)^nox_n_exp`` g/kg fuel (NO2 equivalent). EGR lowers NOx strongly through the
    intake-O2 terms, advance raises it, rail raises it a little.
Soot
    ``EI = soot_c ((lambda - soot_lam0)^-soot_lamw + soot_base) (X_Oc/X_Oim)^soot_b_egr
    (rail_nom/rail)^soot_c_rail exp(-soot_k_soi (soi - soi_nom))`` g/kg fuel: steep as lambda
    falls towards 1.1-1.3, up with EGR, down with rail pressure and advance. Saturated softly
    at :data:`SOOT_EI_MAX` (``EI_max tanh(EI / EI_max)``; no change at ordinary levels) so that
    fuel-rich combustion cannot emit more soot than the fuel's carbon allows.
Peak cylinder pressure
    ``pcp = p_im r_c^gamma_c / 1e5 + pcp_c (u_d / V_cyl[L]) clip(1 + pcp_k_soi (soi - soi_nom),
    0.2, 2.5)`` bar.

Concentrations: NOx ppm (volume, NO2 molar mass 46 g/mol, exhaust 28.8 g/mol); soot mg/m3 at
standard conditions (273.15 K, 101325 Pa) of the exhaust.
"""

from __future__ import annotations

import math

from numba import njit

from plant.models.presets import (
    P_ETA_PUMP,
    P_ETA_SOI_MIN,
    P_FUEL_REF,
    P_GAMMA_A,
    P_GAMMA_C,
    P_K_SOI,
    P_K_TEXH_SOI,
    P_N_CYL,
    P_NOX_A_O2,
    P_NOX_B_O2,
    P_NOX_C,
    P_NOX_DT_AD,
    P_NOX_E,
    P_NOX_K_LOAD,
    P_NOX_K_RAIL,
    P_NOX_K_SOI,
    P_NOX_N_EXP,
    P_PCP_C,
    P_PCP_K_SOI,
    P_R_C,
    P_R_E,
    P_RAIL_NOM,
    P_RHO_FUEL,
    P_SOI_MBT0,
    P_SOI_MBT_EGR,
    P_SOI_MBT_LOAD,
    P_SOI_MBT_N,
    P_SOI_MBT_RAIL,
    P_SOI_NOM,
    P_SOOT_B_EGR,
    P_SOOT_BASE,
    P_SOOT_C,
    P_SOOT_C_RAIL,
    P_SOOT_K_SOI,
    P_SOOT_LAM0,
    P_SOOT_LAMW,
    P_V_D,
    P_V_LEAK,
    P_X_OC,
)

#: molar masses (g/mol) for concentrations
M_NO2 = 46.0
M_EXH = 28.8
#: standard conditions for mg/m3
T_STD = 273.15
P_STD = 101325.0


@njit(cache=True)
def soi_mbt(p, speed_rpm, u_d, x_egr, rail):
    """Timing of best efficiency (degCA BTDC).

    Parameters
    ----------
    p : numpy.ndarray
        Engine parameter vector.
    speed_rpm, u_d, x_egr, rail : float
        Speed (rpm), fuel (mg/cycle/cylinder), EGR mass fraction (-), rail pressure (bar).
    """
    load = u_d / p[P_FUEL_REF]
    return (
        p[P_SOI_MBT0]
        + p[P_SOI_MBT_N] * speed_rpm * 1e-3
        + p[P_SOI_MBT_LOAD] * load
        + p[P_SOI_MBT_EGR] * x_egr
        + p[P_SOI_MBT_RAIL] * (rail - p[P_RAIL_NOM]) * 1e-3
    )


@njit(cache=True)
def eta_soi(p, soi, speed_rpm, u_d, x_egr, rail):
    """Multiplier on the gross indicated work for timing ``soi``.

    Exactly 1 at ``soi_nom``, largest at :func:`soi_mbt`, never below
    ``eta_soi_min / m(soi_nom)``.
    """
    mbt = soi_mbt(p, speed_rpm, u_d, x_egr, rail)
    k = p[P_K_SOI]
    lo = p[P_ETA_SOI_MIN]
    d = soi - mbt
    d0 = p[P_SOI_NOM] - mbt
    return max(lo, 1.0 - k * d * d) / max(lo, 1.0 - k * d0 * d0)


@njit(cache=True)
def rail_work(p, rail, u_d):
    """Extra high-pressure pump work per cycle (J) relative to ``rail_nom`` (may be < 0)."""
    vol = p[P_N_CYL] * (u_d * 1e-6 / p[P_RHO_FUEL] + p[P_V_LEAK])
    return (rail - p[P_RAIL_NOM]) * 1e5 * vol / p[P_ETA_PUMP]


@njit(cache=True)
def texh_factor(p, soi):
    """Multiplier on the Seliger heat factor eta_sc for timing ``soi`` (1 at nominal)."""
    f = 1.0 + p[P_K_TEXH_SOI] * (p[P_SOI_NOM] - soi)
    return min(1.5, max(0.7, f))


@njit(cache=True)
def nox(p, soi, rail, speed_rpm, u_d, t_1, x_oim, fuel_kg_h, w_eo):
    """Engine-out NOx (NO2 equivalent).

    Parameters
    ----------
    p : numpy.ndarray
        Engine parameter vector.
    soi, rail, speed_rpm, u_d : float
        Timing (degCA BTDC), rail (bar), speed (rpm), fuel (mg/cycle/cylinder).
    t_1 : float
        Cylinder temperature at intake valve closing (K, Seliger cycle).
    x_oim : float
        Intake oxygen mass fraction.
    fuel_kg_h, w_eo : float
        Fuel mass flow (kg/h) and cylinder-out mass flow (kg/s).

    Returns
    -------
    tuple of float
        ``(g/h, ppm)``; zeros when not fuelled.
    """
    if fuel_kg_h <= 0.0 or w_eo <= 1e-9:
        return 0.0, 0.0
    o2 = max(x_oim, 1e-4) / p[P_X_OC]
    load = u_d / p[P_FUEL_REF]
    t_f = (
        t_1 * p[P_R_C] ** (p[P_GAMMA_A] - 1.0)
        + p[P_NOX_DT_AD] * o2 ** p[P_NOX_A_O2]
        + p[P_NOX_K_SOI] * (soi - p[P_SOI_NOM])
        + p[P_NOX_K_RAIL] * (rail - p[P_RAIL_NOM])
        + p[P_NOX_K_LOAD] * load
    )
    t_f = max(t_f, 800.0)
    n = max(speed_rpm, 300.0)
    ei = (
        p[P_NOX_C]
        * math.exp(-p[P_NOX_E] / t_f)
        * o2 ** p[P_NOX_B_O2]
        * (1000.0 / n) ** p[P_NOX_N_EXP]
    )
    g_h = ei * fuel_kg_h
    ppm = 1e6 * (g_h / 3600.0 / M_NO2) / (w_eo * 1000.0 / M_EXH)
    return g_h, ppm


#: Saturation of the soot emission index, g soot per kg fuel (heavy black smoke; diesel fuel is
#: ~860 g carbon per kg, real engine-out soot rarely exceeds a few tens of g/kg).
SOOT_EI_MAX = 40.0


@njit(cache=True)
def soot(p, soi, rail, lam, x_oim, fuel_kg_h, w_eo):
    """Engine-out soot.

    Parameters
    ----------
    p : numpy.ndarray
        Engine parameter vector.
    soi, rail, lam, x_oim : float
        Timing (degCA BTDC), rail (bar), lambda (-), intake oxygen mass fraction.
    fuel_kg_h, w_eo : float
        Fuel mass flow (kg/h) and cylinder-out mass flow (kg/s).

    Returns
    -------
    tuple of float
        ``(g/h, mg/m3)`` (concentration at 273.15 K, 101325 Pa); zeros when not fuelled.
    """
    if fuel_kg_h <= 0.0 or w_eo <= 1e-9:
        return 0.0, 0.0
    o2 = max(x_oim / p[P_X_OC], 0.5)  # bounded: no runaway in fuel-rich transients
    lam_c = min(max(lam, p[P_SOOT_LAM0] + 0.05), 20.0)
    lam_term = (lam_c - p[P_SOOT_LAM0]) ** (-p[P_SOOT_LAMW]) + p[P_SOOT_BASE]
    ei = (
        p[P_SOOT_C]
        * lam_term
        * (1.0 / o2) ** p[P_SOOT_B_EGR]
        * (p[P_RAIL_NOM] / max(rail, 50.0)) ** p[P_SOOT_C_RAIL]
        * math.exp(-p[P_SOOT_K_SOI] * (soi - p[P_SOI_NOM]))
    )
    ei = SOOT_EI_MAX * math.tanh(ei / SOOT_EI_MAX)
    g_h = ei * fuel_kg_h
    rho_std = P_STD / (p[P_R_E] * T_STD)
    mg_m3 = (g_h / 3600.0 * 1000.0) / (w_eo / rho_std)
    return g_h, mg_m3


@njit(cache=True)
def pcp(p, soi, p_im, u_d):
    """Peak cylinder pressure (bar): compression plus a combustion rise."""
    v_cyl_l = p[P_V_D] / p[P_N_CYL] * 1000.0
    comp = p_im * p[P_R_C] ** p[P_GAMMA_C] * 1e-5
    phase = min(max(1.0 + p[P_PCP_K_SOI] * (soi - p[P_SOI_NOM]), 0.2), 2.5)
    rise = p[P_PCP_C] * max(u_d, 0.0) / v_cyl_l * phase
    return comp + rise
