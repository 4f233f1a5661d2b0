"""Two-shaft industrial gas turbine (SGT-600 class) with VIGV: Montazeri-Gh et al. (2018).

Reference: ``shared/reference/gas_turbine_003.md`` (equations §1.2, maps §1.3, design point
§1.4). Per-step code is numba ``@njit(cache=True)`` on ``float64`` arrays, like the car
diesel's kernel.

State vector ``x`` (length :data:`N_X`)
    ====  ==============================================================
    0     T_cc, combustor volume temperature (K)
    1     P_cc, combustor volume pressure (Pa) = compressor delivery
    2     T_p, inter-turbine plenum temperature (K)
    3     P_p, plenum pressure (Pa)
    4     N_GG, gas-generator speed (rpm)
    5     N_PT, power-turbine speed (rpm)
    6     fuel flow after the valve (kg/s), first-order lag
    7     VIGV angle (deg, 0 open, negative closed), lag + rate limit
    ====  ==============================================================

Inputs ``u`` (length :data:`N_U`): fuel_cmd_kg_s, vigv_cmd_deg, load_mw (demand at rated PT
speed; absorbed power goes as N_PT^2), t_amb_k, p_amb_pa, grid (1 = generator on an infinite
grid: N_PT held at ``n_grid_rpm``; 0 = island, N_PT free), n_grid_rpm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import brentq

from plant import turbine_common as tc
from plant.turbine_common import FAST, P_STD, R_GAS, T_STD, map_flow, states_bad

# R_GAS, T_STD, P_STD from plant.turbine_common
CP_A = 1004.5
KAPPA_A = 0.4 / 1.4
CP_G = 1060.8
GAMMA_G = 1.371
CV_G = CP_G / GAMMA_G
KAPPA_G = (GAMMA_G - 1.0) / GAMMA_G

_NAMES = (
    "lhv",
    "eta_cc",
    "eta_mech_gg",
    "eta_mech_pt",
    "dp_cc",
    "dp_in",
    "dp_ex",
    "v_cc",
    "v_p",
    "i_gg",
    "i_pt",
    "n_gg_d",
    "n_pt_d",
    "pi_d",
    "gamma_d",
    "eta_c_d",
    "phi_c",
    "b_map",
    "a_map",
    "p_exp",
    "c1",
    "c2",
    "c_vm",
    "c_vp",
    "c_ve",
    "k_ggt",
    "k_pt",
    "eta_ggt_d",
    "eta_pt_d",
    "cis_ggt_d",
    "cis_pt_d",
    "p_load_d",
    "tau_fuel",
    "tau_vigv",
    "rate_vigv",
)
PARAM_INDEX = {n: i for i, n in enumerate(_NAMES)}
N_P = len(_NAMES)
(
    P_LHV,
    P_ETACC,
    P_EMGG,
    P_EMPT,
    P_DPCC,
    P_DPIN,
    P_DPEX,
    P_VCC,
    P_VP,
    P_IGG,
    P_IPT,
    P_NGGD,
    P_NPTD,
    P_PID,
    P_GAMD,
    P_ETACD,
    P_PHIC,
    P_B,
    P_A,
    P_PEXP,
    P_C1,
    P_C2,
    P_CVM,
    P_CVP,
    P_CVE,
    P_KGGT,
    P_KPT,
    P_ETAGD,
    P_ETAPD,
    P_CISG,
    P_CISP,
    P_PLOADD,
    P_TAUF,
    P_TAUV,
    P_RATEV,
) = range(N_P)

N_X = 8
#: States that must stay finite and positive (gas states and both spool speeds).
N_POSITIVE = 6
N_U = 7
U_FUEL, U_VIGV, U_LOAD, U_TAMB, U_PAMB, U_GRID, U_NGRID = range(N_U)

OUTPUTS = (
    "n_gg_rpm",
    "n_pt_rpm",
    "ndot_gg_pct_s",
    "power_mw",
    "fuel_kg_s",
    "vigv_deg",
    "tit_c",
    "p2_bar",
    "t2_c",
    "cpr",
    "p_cc_bar",
    "p_it_bar",
    "t_it_c",
    "egt_c",
    "airflow_kg_s",
    "exhaust_kg_s",
    "far",
    "surge_flag",
    "eta_th_pct",
    "load_abs_mw",
)
OUT_INDEX = {n: i for i, n in enumerate(OUTPUTS)}
N_Y = len(OUTPUTS)

DEFAULTS: dict[str, float] = {
    "lhv": 50.0e6,
    "eta_cc": 0.995,
    "eta_mech_gg": 0.99,
    "eta_mech_pt": 0.99,
    "dp_cc": 0.04,
    "dp_in": 1000.0,
    "dp_ex": 2500.0,
    "v_cc": 0.6,
    "v_p": 1.5,
    "i_gg": 60.0,
    "i_pt": 150.0,
    "n_gg_d": 9705.0,
    "n_pt_d": 7700.0,
    "pi_d": 14.0,
    "gamma_d": 0.0,  # derived
    "eta_c_d": 0.86,
    "phi_c": 0.92,
    "b_map": 0.13,
    "a_map": 0.0,  # derived
    "p_exp": 2.0,
    "c1": 1.5,
    "c2": 0.4,
    "c_vm": 0.010,
    "c_vp": 0.004,
    "c_ve": 4.0e-5,
    "k_ggt": 0.0,  # derived
    "k_pt": 0.0,  # derived
    "eta_ggt_d": 0.88,
    "eta_pt_d": 0.851,
    "cis_ggt_d": 0.0,  # derived
    "cis_pt_d": 0.0,  # derived
    "p_load_d": 24.77e6,
    "tau_fuel": 0.10,
    "tau_vigv": 0.5,
    "rate_vigv": 10.0,
}
EXHAUST_D = 80.4


@dataclass(frozen=True)
class Design:
    """Design-point closure (reference §1.4), ISO ambient."""

    mdot_air: float
    mdot_fuel: float
    t2: float
    p2: float
    tit: float
    t4: float
    p4: float
    egt: float
    k_ggt: float
    k_pt: float
    cis_ggt: float
    cis_pt: float
    gamma_d: float


def design_closure(d: dict[str, float]) -> Design:
    """Close the design point: fuel such that the PT delivers ``p_load_d`` at 80.4 kg/s."""
    t_in, p_in = T_STD, P_STD - d["dp_in"]
    t2 = t_in * (1.0 + (d["pi_d"] ** KAPPA_A - 1.0) / d["eta_c_d"])
    p2 = d["pi_d"] * p_in
    p_ex = P_STD + d["dp_ex"]

    def cycle(mf: float):
        ma = EXHAUST_D - mf
        m = ma + mf
        tit = (ma * CP_A * t2 + mf * d["lhv"] * d["eta_cc"]) / (m * CP_G)
        t4 = tit - ma * CP_A * (t2 - t_in) / (d["eta_mech_gg"] * m * CP_G)
        pi_g = (1.0 - (1.0 - t4 / tit) / d["eta_ggt_d"]) ** (-1.0 / KAPPA_G)
        p4 = (1.0 - d["dp_cc"]) * p2 / pi_g
        pi_p = p4 / p_ex
        egt = t4 * (1.0 - d["eta_pt_d"] * (1.0 - pi_p**-KAPPA_G))
        return ma, m, tit, t4, pi_g, p4, pi_p, egt, d["eta_mech_pt"] * m * CP_G * (t4 - egt)

    mf = brentq(lambda f: cycle(f)[-1] - d["p_load_d"], 0.3, 3.0, xtol=1e-12)
    ma, m, tit, t4, pi_g, p4, pi_p, egt, _ = cycle(mf)
    pu = (1.0 - d["dp_cc"]) * p2
    k_ggt = m * math.sqrt(tit / T_STD) / (pu / P_STD) / math.sqrt(1.0 - pi_g**-2)
    k_pt = m * math.sqrt(t4 / T_STD) / (p4 / P_STD) / math.sqrt(1.0 - pi_p**-2)
    cis_g = math.sqrt(2.0 * CP_G * tit * (1.0 - pi_g**-KAPPA_G))
    cis_p = math.sqrt(2.0 * CP_G * t4 * (1.0 - pi_p**-KAPPA_G))
    gam = ma / (p_in / P_STD)
    return Design(ma, mf, t2, p2, tit, t4, p4, egt, k_ggt, k_pt, cis_g, cis_p, gam)


def make_params(**overrides: float) -> np.ndarray:
    """Parameter vector: :data:`DEFAULTS` with ``overrides``, derived entries closed."""
    tc.refresh_caches(__name__)
    positive = ("v_cc", "v_p", "i_gg", "i_pt", "tau_fuel", "tau_vigv", "rate_vigv")
    d = tc.parameter_dict("gas-turbine", _NAMES, DEFAULTS, overrides, positive)
    des = design_closure(d)
    d["a_map"] = tc.map_ellipse_a(d["phi_c"], d["b_map"])
    d["gamma_d"], d["k_ggt"], d["k_pt"] = des.gamma_d, des.k_ggt, des.k_pt
    d["cis_ggt_d"], d["cis_pt_d"] = des.cis_ggt, des.cis_pt
    return tc.parameter_vector(d, _NAMES)


@njit(cache=True, fastmath=FAST)
def _compressor(p, n_gg, pi_c, vigv, t_in, p_in):
    """Air flow (kg/s), exit temperature (K), surge flag."""
    th = t_in / T_STD
    n = max(n_gg / math.sqrt(th) / p[P_NGGD], 1e-3)
    pr = max(pi_c, 1e-6) ** KAPPA_A - 1.0
    psi = pr / ((p[P_PID] ** KAPPA_A - 1.0) * n * n * (1.0 + p[P_CVP] * vigv))
    phi, surge = map_flow(p[P_PHIC], p[P_B], p[P_A], psi)
    e = p[P_PEXP]
    gam = p[P_GAMD] * (n * n if e == 2.0 else n**e) * phi * (1.0 + p[P_CVM] * vigv)
    mdot = gam * (p_in / P_STD) / math.sqrt(th)
    eta = p[P_ETACD] - p[P_C1] * (phi - 1.0) ** 2 - p[P_C2] * (n - 1.0) ** 2
    eta = min(max(eta - p[P_CVE] * vigv * vigv, 0.4), p[P_ETACD])
    return mdot, t_in * (1.0 + pr / eta), surge


@njit(cache=True, fastmath=FAST)
def _turbine(k_t, eta_d, cis_d, n_rel, p_u, t_u, p_d):
    """Mass flow (kg/s), exit temperature (K), shaft power (W) of a turbine."""
    pi_t = p_u / p_d
    if pi_t <= 1.0:
        return 0.0, t_u, 0.0
    mdot = k_t * math.sqrt(1.0 - 1.0 / (pi_t * pi_t)) * (p_u / P_STD) / math.sqrt(t_u / T_STD)
    dh = 1.0 - pi_t**-KAPPA_G
    cis = math.sqrt(2.0 * CP_G * t_u * dh)
    x = n_rel * cis_d / max(cis, 1e-6)
    eta = eta_d * max(2.0 * x - x * x, 0.05)
    t_out = t_u * (1.0 - eta * dh)
    return mdot, t_out, mdot * CP_G * (t_u - t_out)


@njit(cache=True, fastmath=FAST)
def _core(x, u, p):
    """Algebraic part: flows, temperatures, powers at state ``x``."""
    tcc, pcc, tp, pp, ngg, npt, mf, vigv = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    t_in = u[U_TAMB]
    p_in = u[U_PAMB] - p[P_DPIN]
    mc, t2, surge = _compressor(p, ngg, pcc / p_in, vigv, t_in, p_in)
    mg, t4, pw_g = _turbine(
        p[P_KGGT], p[P_ETAGD], p[P_CISG], ngg / p[P_NGGD], (1.0 - p[P_DPCC]) * pcc, tcc, pp
    )
    mp, t5, pw_p = _turbine(
        p[P_KPT], p[P_ETAPD], p[P_CISP], npt / p[P_NPTD], pp, tp, u[U_PAMB] + p[P_DPEX]
    )
    return mc, t2, surge, mg, t4, pw_g, mp, t5, pw_p, max(mf, 0.0)


@njit(cache=True, fastmath=FAST)
def _load_torque(p, u, npt):
    w_d = p[P_NPTD] * math.pi / 30.0
    return u[U_LOAD] * 1e6 / w_d * (npt / p[P_NPTD])


@njit(cache=True, fastmath=FAST)
def _rhs(x, u, p, dx):
    tcc, pcc, tp, pp, ngg, npt = x[0], x[1], x[2], x[3], x[4], x[5]
    mc, t2, _, mg, t4, pw_g, mp, _, pw_p, mf = _core(x, u, p)
    m_cc = pcc * p[P_VCC] / (R_GAS * tcc)
    dm = mc - mg + mf
    dtcc = (mc * CP_A * t2 - mg * CP_G * tcc + mf * p[P_LHV] * p[P_ETACC] - CV_G * tcc * dm) / (
        CV_G * m_cc
    )
    dx[0] = dtcc
    dx[1] = pcc / m_cc * dm + pcc / tcc * dtcc
    rho = pp / (R_GAS * tp)
    v = p[P_VP]
    dtp = GAMMA_G / (rho * CP_G * v) * (CP_G * t4 * mg - CP_G * tp * mp) + tp / (rho * v) * (
        mp - mg
    )
    dx[2] = dtp
    dx[3] = R_GAS * tp / v * (mg - mp) + pp / tp * dtp
    w_gg = max(ngg, 50.0) * math.pi / 30.0
    m_ggt = pw_g / w_gg
    m_c = mc * CP_A * (t2 - u[U_TAMB]) / w_gg
    dx[4] = 30.0 / (math.pi * p[P_IGG]) * (p[P_EMGG] * m_ggt - m_c)
    if u[U_GRID] > 0.5:
        dx[5] = 0.0
    else:
        w_pt = max(npt, 50.0) * math.pi / 30.0
        m_pt = pw_p / w_pt
        dx[5] = 30.0 / (math.pi * p[P_IPT]) * (p[P_EMPT] * m_pt - _load_torque(p, u, npt))
    dx[6] = (max(u[U_FUEL], 0.0) - x[6]) / p[P_TAUF]
    rate = (u[U_VIGV] - x[7]) / p[P_TAUV]
    dx[7] = min(max(rate, -p[P_RATEV]), p[P_RATEV])


@njit(cache=True, fastmath=FAST)
def advance(x, u, p, h, nsub):
    """``nsub`` RK4 steps of ``h`` seconds; returns 0, or the 1-based substep that went bad."""
    k1, k2, k3, k4, xt = tc.rk4_buffers(N_X)
    if u[U_GRID] > 0.5:
        x[5] = u[U_NGRID]
    for s in range(nsub):
        _rhs(x, u, p, k1)
        tc.rk4_stage(xt, x, 0.5 * h, k1)
        _rhs(xt, u, p, k2)
        tc.rk4_stage(xt, x, 0.5 * h, k2)
        _rhs(xt, u, p, k3)
        tc.rk4_stage(xt, x, h, k3)
        _rhs(xt, u, p, k4)
        tc.rk4_update(x, h, k1, k2, k3, k4)
        if states_bad(x, N_POSITIVE):
            return s + 1
    return 0


@njit(cache=True, fastmath=FAST)
def outputs(x, u, p, y):
    """Fill ``y`` (layout :data:`OUTPUTS`; ``ndot_gg_pct_s`` left to the caller)."""
    mc, t2, surge, _mg, _t4, _pw_g, mp, t5, pw_p, mf = _core(x, u, p)
    power = p[P_EMPT] * pw_p
    y[0] = x[4]
    y[1] = x[5]
    y[3] = power * 1e-6
    y[4] = mf
    y[5] = x[7]
    y[6] = x[0] - 273.15
    y[7] = x[1] * 1e-5
    y[8] = t2 - 273.15
    y[9] = x[1] / (u[U_PAMB] - p[P_DPIN])
    y[10] = x[1] * 1e-5
    y[11] = x[3] * 1e-5
    y[12] = x[2] - 273.15
    y[13] = t5 - 273.15
    y[14] = mc
    y[15] = mp
    y[16] = mf / max(mc, 1e-6)
    y[17] = surge
    y[18] = 100.0 * power / (mf * p[P_LHV]) if mf > 1e-6 else 0.0
    y[19] = _load_torque(p, u, x[5]) * x[5] * math.pi / 30.0 * 1e-6


@njit(cache=True, fastmath=FAST)
def residual(x, u, p):
    """Time derivatives at ``x`` (for the trim)."""
    dx = np.empty(N_X)
    _rhs(x, u, p, dx)
    return dx


def check_step_error(bad: int, time_s: float, h: float) -> None:
    """Raise :class:`PlantError` when :func:`advance` reported a non-finite or negative state."""
    tc.check_step_error("gas-turbine", bad, time_s, h, "a state became non-finite or negative")
