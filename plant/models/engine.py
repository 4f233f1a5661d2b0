"""Mean-value diesel engine kernel (Wahlström & Eriksson 2011) with calibration submodels.

Everything that runs per step is numba ``@njit(cache=True)`` code on ``float64`` arrays, so the
kernel can be called from other numba code (the executive). Engine speed is an *input*; the
crankshaft dynamics ``J_e dw/dt = T_e - T_load`` belong to the caller (``J_e`` is in the
parameter vector, ``p[PARAM_INDEX["j_e"]]``).

State vector ``x`` (length :data:`N_X`)
    ====  =============================================================
    0     p_im, intake manifold pressure (Pa)
    1     p_em, exhaust manifold pressure (Pa)
    2     X_Oim, intake oxygen mass fraction (-)
    3     X_Oem, exhaust oxygen mass fraction (-)
    4     w_t, turbocharger speed (rad/s)
    5, 6  u~_egr1, u~_egr2, EGR actuator lag states (%)
    7     u~_vgt, VGT actuator lag state (%)
    8-13  sensor lag states: t_exh (degC), NOx (ppm), soot (mg/m3), lambda, p_im, p_em (bar)
    14    ring-buffer head index, 15 time accumulator of the buffers (s)
    16..  EGR dead-time ring buffer (:data:`N_BUF` slots), then the VGT one
    last  coolant, then oil temperature (degC; :data:`X_T_COOL`, :data:`X_T_OIL`), the
          warm-up model of :mod:`plant.models.thermal` (cold friction lowers the torque)
    ====  =============================================================

The actuator dead times are ring buffers sampled every :data:`DT_BUF` = 1 ms (a step of other
length pushes as many samples as 1 ms slots elapsed). Sensor lags are first-order, discretised
exactly (``y += (1 - exp(-dt/tau)) (truth - y)``) after the physical step, independent of the
integration method. Default sensor time constants: exhaust temperature 4 s, NOx analyser
0.25 s, soot 0.5 s, lambda 0.1 s, pressures 0.01 s; torque, fuel flow, PCP, turbo speed and
EGR rate are not lagged.

Inputs ``u`` (length :data:`N_U`): fuel_mg (mg/cycle/cylinder, >= 0), soi_deg (degCA BTDC),
rail_bar, egr_pct (0..100, 0 closed), vgt_pct (20..100, 20 closed). They are clamped to the
actuator limits inside the kernel (soi to [soi_min, soi_max], rail to [rail_min, rail_max]).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.models import combustion as cb
from plant.models import thermal as th
from plant.models.presets import (
    DEFAULT_PRESET,
    N_P,
    P_A_EGRMAX,
    P_A_VGTMAX,
    P_AFS,
    P_BSR_OPT,
    P_C_EGR1,
    P_C_EGR2,
    P_C_EGR3,
    P_C_F1,
    P_C_F2,
    P_C_FR1,
    P_C_FR2,
    P_C_FR3,
    P_C_M1,
    P_C_M2,
    P_C_M3,
    P_C_MLIN,
    P_C_PA,
    P_C_PE,
    P_C_PHI2,
    P_C_PI,
    P_C_PSI2,
    P_C_VA,
    P_C_VGT1,
    P_C_VGT2,
    P_C_VOL1,
    P_C_VOL2,
    P_C_VOL3,
    P_C_WPHI1,
    P_C_WPHI2,
    P_C_WPHI3,
    P_C_WPSI1,
    P_C_WPSI2,
    P_C_WPSI3,
    P_D_PIPE,
    P_ETA_C_MIN,
    P_ETA_CMAX,
    P_ETA_IGCH,
    P_ETA_LAM_K,
    P_ETA_LAM_REF,
    P_ETA_SC,
    P_ETA_TM_MIN,
    P_ETA_TMMAX,
    P_GAMMA_A,
    P_GAMMA_C,
    P_GAMMA_E,
    P_H_TOT,
    P_J_T,
    P_K_AT,
    P_K_EGR,
    P_K_T,
    P_L_PIPE,
    P_N_CYL,
    P_N_PIPE,
    P_P_AMB,
    P_PI_COPT,
    P_PI_EGROPT,
    P_PI_T_MAX,
    P_Q_C11,
    P_Q_C12,
    P_Q_C22,
    P_Q_HV,
    P_R_A,
    P_R_C,
    P_R_COMP,
    P_R_E,
    P_R_T,
    P_RAIL_MAX,
    P_RAIL_MIN,
    P_RAIL_NOM,
    P_SOI_MAX,
    P_SOI_MIN,
    P_SOI_NOM,
    P_T_1_MIN,
    P_T_AMB,
    P_T_E_MAX,
    P_T_IM,
    P_T_W,
    P_TAU_DEGR,
    P_TAU_DVGT,
    P_TAU_EGR1,
    P_TAU_EGR2,
    P_TAU_S_LAMBDA,
    P_TAU_S_NOX,
    P_TAU_S_P,
    P_TAU_S_SOOT,
    P_TAU_S_TEXH,
    P_TAU_VGT,
    P_V_D,
    P_V_EM,
    P_V_IM,
    P_VGT_MAX,
    P_VGT_MIN,
    P_W_COPT,
    P_W_T_MIN,
    P_W_TLIN,
    P_X_CV,
    P_X_OC,
    PARAM_INDEX,
    PRESET_NAMES,
)
from plant.models.presets import preset as _preset

__all__ = [
    "DEFAULT_PRESET",
    "NOISE_STD",
    "N_P",
    "N_U",
    "N_X",
    "N_Y",
    "PARAM_INDEX",
    "PRESET_NAMES",
    "U_EGR",
    "U_FUEL",
    "U_RAIL",
    "U_SOI",
    "U_VGT",
    "Y_INDEX",
    "Y_NAMES",
    "engine_outputs",
    "engine_step",
    "preset",
]

# --- inputs ---------------------------------------------------------------------------------
N_U = 5
U_FUEL, U_SOI, U_RAIL, U_EGR, U_VGT = 0, 1, 2, 3, 4

# --- state layout ---------------------------------------------------------------------------
X_PIM, X_PEM, X_XOIM, X_XOEM, X_WT, X_UEGR1, X_UEGR2, X_UVGT = 0, 1, 2, 3, 4, 5, 6, 7
X_S_TEXH, X_S_NOX, X_S_SOOT, X_S_LAMBDA, X_S_PIM, X_S_PEM = 8, 9, 10, 11, 12, 13
X_HEAD, X_ACC = 14, 15
#: slots per dead-time ring buffer (dead times up to (N_BUF - 1) * DT_BUF)
N_BUF = 256
#: sample period of the dead-time buffers (s)
DT_BUF = 1e-3
X_BUF_EGR = 16
X_BUF_VGT = X_BUF_EGR + N_BUF
X_T_COOL = X_BUF_VGT + N_BUF
X_T_OIL = X_T_COOL + 1
N_X = X_T_OIL + 1
#: number of physical (integrated) states
N_PHYS = 8

# --- outputs --------------------------------------------------------------------------------
Y_NAMES: tuple[str, ...] = (
    "torque_nm",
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
    # truth path and internals (not measured channels)
    "t_exh_true_c",
    "nox_true_g_h",
    "nox_true_ppm",
    "soot_true_g_h",
    "soot_true_mg_m3",
    "lambda_true",
    "p_boost_true_bar",
    "p_exh_true_bar",
    "egr_pos_pct",
    "vgt_pos_pct",
    "fuel_mg",
    "w_c_kg_s",
    "w_egr_kg_s",
    "w_ei_kg_s",
    "w_t_kg_s",
    "x_o_im",
    "x_o_em",
    "eta_c",
    "eta_tm",
    "torque_ind_nm",
    "soi_mbt_deg",
    "t_coolant_c",
    "t_oil_c",
)
N_Y = len(Y_NAMES)
Y_INDEX: dict[str, int] = {name: i for i, name in enumerate(Y_NAMES)}
(
    Y_TORQUE_NM,
    Y_FUEL_KG_H,
    Y_BSFC_G_KWH,
    Y_POWER_KW,
    Y_NOX_G_H,
    Y_NOX_PPM,
    Y_SOOT_G_H,
    Y_SOOT_MG_M3,
    Y_T_EXH_C,
    Y_PCP_BAR,
    Y_TURBO_KRPM,
    Y_LAMBDA,
    Y_EGR_RATE_PCT,
    Y_P_BOOST_BAR,
    Y_P_EXH_BAR,
    Y_T_EXH_TRUE_C,
    Y_NOX_TRUE_G_H,
    Y_NOX_TRUE_PPM,
    Y_SOOT_TRUE_G_H,
    Y_SOOT_TRUE_MG_M3,
    Y_LAMBDA_TRUE,
    Y_P_BOOST_TRUE_BAR,
    Y_P_EXH_TRUE_BAR,
    Y_EGR_POS_PCT,
    Y_VGT_POS_PCT,
    Y_FUEL_MG,
    Y_W_C_KG_S,
    Y_W_EGR_KG_S,
    Y_W_EI_KG_S,
    Y_W_T_KG_S,
    Y_X_O_IM,
    Y_X_O_EM,
    Y_ETA_C,
    Y_ETA_TM,
    Y_TORQUE_IND_NM,
    Y_SOI_MBT_DEG,
    Y_T_COOLANT_C,
    Y_T_OIL_C,
) = range(N_Y)

#: lambda reported when not fuelled (plant.signals: "20 when not fuelled")
LAMBDA_MAX = 20.0
#: BSFC reported when fuelled but brake power <= 0 (top of the signal range)
BSFC_MAX = 5000.0

#: measurement noise per measured channel: name -> (absolute std, relative std); the
#: executive adds ``N(0, abs + rel * |value|)`` with its own seeded generator.
NOISE_STD: dict[str, tuple[float, float]] = {
    "torque_nm": (0.3, 0.002),
    "fuel_kg_h": (0.002, 0.002),
    "bsfc_g_kwh": (0.0, 0.003),
    "power_kw": (0.05, 0.002),
    "nox_g_h": (0.05, 0.01),
    "nox_ppm": (1.0, 0.01),
    "soot_g_h": (0.0005, 0.03),
    "soot_mg_m3": (0.05, 0.03),
    "t_exh_c": (0.5, 0.0),
    "pcp_bar": (0.3, 0.005),
    "turbo_krpm": (0.1, 0.002),
    "lambda": (0.005, 0.005),
    "egr_rate_pct": (0.1, 0.01),
    "p_boost_bar": (0.002, 0.001),
    "p_exh_bar": (0.003, 0.001),
    "t_coolant_c": (0.1, 0.0),
}


def preset(name: str = DEFAULT_PRESET) -> np.ndarray:
    """Parameter vector of preset ``name`` (see :mod:`plant.models.presets`).

    Raises
    ------
    plant.errors.UnknownNameError
        For an unknown preset; the message lists :data:`PRESET_NAMES`.
    """
    return _preset(name)


# ---------------------------------------------------------------------------------------------
# physics
# ---------------------------------------------------------------------------------------------
@njit(cache=True)
def _clip(v, lo, hi):
    return min(max(v, lo), hi)


@njit(cache=True)
def _seliger(p, pim, pem, w_ei, w_f, eta_sc):
    """Seliger-cycle fixed point: returns ``(T_e, T_1, x_r)`` (K, K, -)."""
    ga = p[P_GAMMA_A]
    rc = p[P_R_C]
    c_pa = p[P_C_PA]
    c_va = p[P_C_VA]
    x_cv = p[P_X_CV]
    t_im = p[P_T_IM]
    pi_e = pem / pim
    pe_a = pi_e ** (1.0 - 1.0 / ga)
    pe_b = pi_e ** (1.0 / ga)
    rc_g = rc ** (ga - 1.0)
    q_fuel = w_f * p[P_Q_HV] / max(w_f + w_ei, 1e-9)
    x_r = 0.03
    t_1 = t_im
    t_e = t_im
    for _ in range(40):
        q_in = q_fuel * (1.0 - x_r)
        base = t_1 * rc_g
        d_p = q_in * x_cv / (c_va * base)  # x_p - 1 (tiny for the published x_cv ~ 1e-14)
        x_v = 1.0 + q_in * (1.0 - x_cv) / (c_pa * (q_in * x_cv / c_va + base))
        if d_p < 1e-9:  # first-order expansion of the powers, exact in double precision
            xp_a = 1.0 + (1.0 / ga - 1.0) * d_p
            xp_b = 1.0 - d_p / ga
        else:
            xp_a = (1.0 + d_p) ** (1.0 / ga - 1.0)
            xp_b = (1.0 + d_p) ** (-1.0 / ga)
        t_e = eta_sc * pe_a / rc_g * xp_a * (q_in * ((1.0 - x_cv) / c_pa + x_cv / c_va) + base)
        t_e = min(t_e, p[P_T_E_MAX])
        x_r = _clip(pe_b * xp_b / (rc * x_v), 0.0, 1.0)
        t_1n = max(x_r * t_e + (1.0 - x_r) * t_im, p[P_T_1_MIN])
        if abs(t_1n - t_1) < 1e-10 * t_1:
            t_1 = t_1n
            break
        t_1 = t_1n
    return t_e, t_1, x_r


@njit(cache=True)
def _core(p, pim, pem, xoim, xoem, wt_state, ue1, ue2, uv_state, n, u_d, soi, rail):
    """Flows, powers and torque of the air path at a state (all clamps of the reference).

    Returns a tuple ``(W_c, W_egr, W_ei, W_f, W_eo, W_t, T_em, P_t eta_m, P_c, X_Oe, M_e,
    eta_c, eta_tm, T_1, u_egr, u_vgt, x_egr, M_ind, soi_mbt)``.
    """
    n = max(n, 0.0)
    u_d = max(u_d, 0.0)
    pamb = p[P_P_AMB]
    tamb = p[P_T_AMB]
    ra = p[P_R_A]
    re = p[P_R_E]
    tim = p[P_T_IM]
    ga = p[P_GAMMA_A]
    ge = p[P_GAMMA_E]
    pim = max(pim, 0.2 * pamb)
    pem = max(pem, 0.2 * pamb)
    wt = max(wt_state, p[P_W_T_MIN])
    # --- cylinder flows
    eta_vol = p[P_C_VOL1] * math.sqrt(pim) + p[P_C_VOL2] * math.sqrt(n) + p[P_C_VOL3]
    w_ei = eta_vol * pim * n * p[P_V_D] / (120.0 * ra * tim)
    w_f = 1e-6 * u_d * n * p[P_N_CYL] / 120.0
    w_eo = w_ei + w_f
    # --- EGR valve position and flow (needs T_em: computed after the cylinder-out temperature)
    ue = _clip(p[P_K_EGR] * ue1 - (p[P_K_EGR] - 1.0) * ue2, 0.0, 100.0)
    c1 = p[P_C_EGR1]
    c2 = p[P_C_EGR2]
    c3 = p[P_C_EGR3]
    f_egr = c1 * ue * ue + c2 * ue + c3 if ue <= -c2 / (2.0 * c1) else c3 - c2 * c2 / (4.0 * c1)
    f_egr = _clip(f_egr, 0.0, 1.0)
    # --- exhaust temperature (Seliger) and pipe heat loss
    eta_sc = p[P_ETA_SC] * cb.texh_factor(p, soi)
    t_e, t_1, _x_r = _seliger(p, pim, pem, w_ei, w_f, eta_sc)
    hl = p[P_H_TOT] * math.pi * p[P_D_PIPE] * p[P_L_PIPE] * p[P_N_PIPE]
    t_em = p[P_T_W] + (t_e - p[P_T_W]) * math.exp(-hl / (max(w_eo, 1e-6) * p[P_C_PE]))
    sq_em = math.sqrt(t_em * re)
    pi_egr = _clip(pim / pem, p[P_PI_EGROPT], 1.0)
    a = (1.0 - pi_egr) / (1.0 - p[P_PI_EGROPT]) - 1.0
    psi_egr = 1.0 - a * a
    w_egr = p[P_A_EGRMAX] * f_egr * pem * psi_egr / sq_em if pim < pem else 0.0
    # --- turbine
    uv = _clip(uv_state, p[P_VGT_MIN], p[P_VGT_MAX])
    # turbine outlet: ambient plus the aftertreatment back-pressure of the turbine flow (the
    # flow is taken as W_eo - W_egr, exact at steady state; k_at = 0 in the published model)
    w_at = max(w_eo - w_egr, 0.0)
    p_to = pamb + p[P_K_AT] * w_at * w_at
    pi_t = min(p_to / pem, p[P_PI_T_MAX])
    f_pi = math.sqrt(1.0 - pi_t ** p[P_K_T])
    b = (uv - p[P_C_VGT2]) / p[P_C_VGT1]
    f_vgt = p[P_C_F2] + p[P_C_F1] * math.sqrt(max(0.0, 1.0 - b * b))
    w_t = p[P_A_VGTMAX] * pem * f_pi * f_vgt / sq_em
    dh_t = p[P_C_PE] * t_em * (1.0 - pi_t ** (1.0 - 1.0 / ge))
    bsr = p[P_R_T] * wt / math.sqrt(2.0 * dh_t)
    if wt >= p[P_W_TLIN]:
        c_m = p[P_C_M1] * (wt - p[P_C_M2]) ** p[P_C_M3]
    else:  # linear (continuous) below w_tlin, the power law has an infinite slope at c_m2
        c_m = p[P_C_MLIN] * max(0.0, wt - p[P_C_M2]) / (p[P_W_TLIN] - p[P_C_M2])
    d_bsr = bsr - p[P_BSR_OPT]
    eta_tm = _clip(p[P_ETA_TMMAX] - c_m * d_bsr * d_bsr, p[P_ETA_TM_MIN], p[P_ETA_TMMAX])
    pt_eta = eta_tm * w_t * dh_t
    # --- compressor
    pi_c = max(pim / pamb, 1.0)
    rcomp = p[P_R_COMP]
    dh_c = pi_c ** (1.0 - 1.0 / ga) - 1.0
    psi_c = 2.0 * p[P_C_PA] * tamb * dh_c / (rcomp * rcomp * wt * wt)
    c_psi1 = p[P_C_WPSI1] * wt * wt + p[P_C_WPSI2] * wt + p[P_C_WPSI3]
    c_phi1 = max(p[P_C_WPHI1] * wt * wt + p[P_C_WPHI2] * wt + p[P_C_WPHI3], 1e-3)
    d_psi = psi_c - p[P_C_PSI2]
    phi_c = math.sqrt(max(0.0, (1.0 - c_psi1 * d_psi * d_psi) / c_phi1)) + p[P_C_PHI2]
    phi_c = max(phi_c, 0.0)
    w_c = pamb * math.pi * rcomp**3 * wt * phi_c / (ra * tamb)
    chi1 = w_c - p[P_W_COPT]
    chi2 = (pi_c - 1.0) ** p[P_C_PI] - p[P_PI_COPT]
    eta_c = p[P_ETA_CMAX] - (
        p[P_Q_C11] * chi1 * chi1 + 2.0 * p[P_Q_C12] * chi1 * chi2 + p[P_Q_C22] * chi2 * chi2
    )
    eta_c = _clip(eta_c, p[P_ETA_C_MIN], p[P_ETA_CMAX])
    p_c = w_c * p[P_C_PA] * tamb * dh_c / eta_c
    # --- oxygen
    x_oc = p[P_X_OC]
    x_oe = max((w_ei * xoim - w_f * p[P_AFS] * x_oc) / w_eo, 0.0) if w_eo > 1e-09 else xoim
    x_egr = w_egr / (w_c + w_egr) if w_c + w_egr > 1e-9 else 0.0
    # --- torque
    mbt = cb.soi_mbt(p, n, u_d, x_egr, rail)
    m_soi = cb.eta_soi(p, soi, n, u_d, x_egr, rail)
    if w_f > 1e-12 and p[P_ETA_LAM_K] > 0.0:
        lam = w_ei * xoim / (w_f * p[P_AFS] * x_oc)
        d_lam = max(p[P_ETA_LAM_REF] - lam, 0.0)
        m_soi *= max(1.0 - p[P_ETA_LAM_K] * d_lam * d_lam, 0.5)
    w_ig = (
        p[P_ETA_IGCH]
        * (1.0 - p[P_R_C] ** (1.0 - p[P_GAMMA_C]))
        * u_d
        * 1e-6
        * p[P_Q_HV]
        * p[P_N_CYL]
        * m_soi
    )
    w_p = p[P_V_D] * (pem - pim)
    nk = n * 1e-3
    w_fric = p[P_V_D] * 1e5 * (p[P_C_FR1] * nk * nk + p[P_C_FR2] * nk + p[P_C_FR3])
    w_rail = cb.rail_work(p, rail, u_d)
    m_e = (w_ig - w_p - w_fric - w_rail) / (4.0 * math.pi)
    m_ind = w_ig / (4.0 * math.pi)
    return (
        w_c,
        w_egr,
        w_ei,
        w_f,
        w_eo,
        w_t,
        t_em,
        pt_eta,
        p_c,
        x_oe,
        m_e,
        eta_c,
        eta_tm,
        t_1,
        ue,
        uv,
        x_egr,
        m_ind,
        mbt,
    )


@njit(cache=True)
def _rates(p, pim, pem, xoim, xoem, wt, ue1, ue2, uv, n, u_d, soi, rail, egr_in, vgt_in):
    """Time derivatives of the 8 physical states."""
    r = _core(p, pim, pem, xoim, xoem, wt, ue1, ue2, uv, n, u_d, soi, rail)
    w_c, w_egr, w_ei, _w_f, w_eo, w_t, t_em, pt_eta, p_c, x_oe = r[:10]
    pim_c = max(pim, 0.2 * p[P_P_AMB])
    pem_c = max(pem, 0.2 * p[P_P_AMB])
    k_im = p[P_R_A] * p[P_T_IM] / p[P_V_IM]
    k_em = p[P_R_E] * t_em / p[P_V_EM]
    d_pim = k_im * (w_c + w_egr - w_ei)
    d_pem = k_em * (w_eo - w_t - w_egr)
    d_xoim = k_im / pim_c * ((xoem - xoim) * w_egr + (p[P_X_OC] - xoim) * w_c)
    d_xoem = k_em / pem_c * (x_oe - xoem) * w_eo
    wt_c = max(wt, p[P_W_T_MIN])
    d_wt = (pt_eta - p_c) / (p[P_J_T] * wt_c)
    d_ue1 = (egr_in - ue1) / p[P_TAU_EGR1]
    d_ue2 = (egr_in - ue2) / p[P_TAU_EGR2]
    d_uv = (vgt_in - uv) / p[P_TAU_VGT]
    return d_pim, d_pem, d_xoim, d_xoem, d_wt, d_ue1, d_ue2, d_uv


@njit(cache=True)
def _rates_at(p, s, c, k, n, u_d, soi, rail, egr_in, vgt_in):
    """:func:`_rates` at the RK4 trial state ``s + c k`` (``s``, ``k``: the 8 physical states
    and their rates as tuples of scalars, so no array is allocated per stage)."""
    return _rates(
        p,
        s[0] + c * k[0],
        s[1] + c * k[1],
        s[2] + c * k[2],
        s[3] + c * k[3],
        s[4] + c * k[4],
        s[5] + c * k[5],
        s[6] + c * k[6],
        s[7] + c * k[7],
        n,
        u_d,
        soi,
        rail,
        egr_in,
        vgt_in,
    )


@njit(cache=True)
def _inputs(p, u):
    """Clamp the inputs to the actuator limits: ``(fuel, soi, rail, egr, vgt)``."""
    fuel = u[U_FUEL]
    if not fuel > 0.0:  # also NaN -> 0 (callers validate; the kernel never propagates NaN)
        fuel = 0.0
    soi = u[U_SOI] if u[U_SOI] == u[U_SOI] else p[P_SOI_NOM]
    rail = u[U_RAIL] if u[U_RAIL] == u[U_RAIL] else p[P_RAIL_NOM]
    egr = u[U_EGR] if u[U_EGR] == u[U_EGR] else 0.0
    vgt = u[U_VGT] if u[U_VGT] == u[U_VGT] else 100.0
    return (
        fuel,
        _clip(soi, p[P_SOI_MIN], p[P_SOI_MAX]),
        _clip(rail, p[P_RAIL_MIN], p[P_RAIL_MAX]),
        _clip(egr, 0.0, 100.0),
        _clip(vgt, p[P_VGT_MIN], p[P_VGT_MAX]),
    )


@njit(cache=True)
def _truth(x, fuel, soi, rail, n, p):
    """Noise-free outputs at state ``x``: a tuple in the order of the truth block."""
    r = _core(
        p,
        x[X_PIM],
        x[X_PEM],
        x[X_XOIM],
        x[X_XOEM],
        x[X_WT],
        x[X_UEGR1],
        x[X_UEGR2],
        x[X_UVGT],
        n,
        fuel,
        soi,
        rail,
    )
    (
        w_c,
        w_egr,
        w_ei,
        w_f,
        w_eo,
        w_t,
        t_em,
        _pt,
        _pc,
        _xoe,
        m_e,
        eta_c,
        eta_tm,
        t_1,
        ue,
        uv,
        x_egr,
        m_ind,
        mbt,
    ) = r
    n = max(n, 0.0)
    xoim = x[X_XOIM]
    fuel_kg_h = w_f * 3600.0
    power_kw = m_e * n * math.pi / 30.0 * 1e-3
    if fuel_kg_h <= 0.0:
        bsfc = 0.0
    elif power_kw <= 1e-6:
        bsfc = BSFC_MAX
    else:
        bsfc = min(fuel_kg_h * 1000.0 / power_kw, BSFC_MAX)
    lam = min(w_ei * xoim / (w_f * p[P_AFS] * p[P_X_OC]), LAMBDA_MAX) if w_f > 1e-12 else LAMBDA_MAX
    nox_g_h, nox_ppm = cb.nox(p, soi, rail, n, fuel, t_1, xoim, fuel_kg_h, w_eo)
    soot_g_h, soot_mg = cb.soot(p, soi, rail, lam, xoim, fuel_kg_h, w_eo)
    pcp_bar = cb.pcp(p, soi, max(x[X_PIM], 0.0), fuel)
    turbo_krpm = max(x[X_WT], 0.0) * 30.0 / math.pi * 1e-3
    return (
        m_e,
        fuel_kg_h,
        bsfc,
        power_kw,
        nox_g_h,
        nox_ppm,
        soot_g_h,
        soot_mg,
        t_em - 273.15,
        pcp_bar,
        turbo_krpm,
        lam,
        x_egr * 100.0,
        x[X_PIM] * 1e-5,
        x[X_PEM] * 1e-5,
        ue,
        uv,
        fuel,
        w_c,
        w_egr,
        w_ei,
        w_t,
        xoim,
        x[X_XOEM],
        eta_c,
        eta_tm,
        m_ind,
        mbt,
    )


@njit(cache=True)
def _write_outputs(x, tr, y):
    (
        m_e,
        fuel_kg_h,
        bsfc,
        power_kw,
        nox_g_h,
        nox_ppm,
        soot_g_h,
        soot_mg,
        t_exh,
        pcp_bar,
        turbo_krpm,
        lam,
        egr_rate,
        pb,
        pe,
        ue,
        uv,
        fuel,
        w_c,
        w_egr,
        w_ei,
        w_t,
        xoim,
        xoem,
        eta_c,
        eta_tm,
        m_ind,
        mbt,
    ) = tr
    y[Y_TORQUE_NM] = m_e
    y[Y_FUEL_KG_H] = fuel_kg_h
    y[Y_BSFC_G_KWH] = bsfc
    y[Y_POWER_KW] = power_kw
    # measured concentrations are the lagged analyser values; mass flows follow from them
    s_nox = max(x[X_S_NOX], 0.0)
    s_soot = max(x[X_S_SOOT], 0.0)
    y[Y_NOX_PPM] = s_nox
    y[Y_NOX_G_H] = nox_g_h * s_nox / nox_ppm if nox_ppm > 1e-12 else 0.0
    y[Y_SOOT_MG_M3] = s_soot
    y[Y_SOOT_G_H] = soot_g_h * s_soot / soot_mg if soot_mg > 1e-12 else 0.0
    y[Y_T_EXH_C] = x[X_S_TEXH]
    y[Y_PCP_BAR] = pcp_bar
    y[Y_TURBO_KRPM] = turbo_krpm
    y[Y_LAMBDA] = x[X_S_LAMBDA]
    y[Y_EGR_RATE_PCT] = egr_rate
    y[Y_P_BOOST_BAR] = x[X_S_PIM]
    y[Y_P_EXH_BAR] = x[X_S_PEM]
    y[Y_T_EXH_TRUE_C] = t_exh
    y[Y_NOX_TRUE_G_H] = nox_g_h
    y[Y_NOX_TRUE_PPM] = nox_ppm
    y[Y_SOOT_TRUE_G_H] = soot_g_h
    y[Y_SOOT_TRUE_MG_M3] = soot_mg
    y[Y_LAMBDA_TRUE] = lam
    y[Y_P_BOOST_TRUE_BAR] = pb
    y[Y_P_EXH_TRUE_BAR] = pe
    y[Y_EGR_POS_PCT] = ue
    y[Y_VGT_POS_PCT] = uv
    y[Y_FUEL_MG] = fuel
    y[Y_W_C_KG_S] = w_c
    y[Y_W_EGR_KG_S] = w_egr
    y[Y_W_EI_KG_S] = w_ei
    y[Y_W_T_KG_S] = w_t
    y[Y_X_O_IM] = xoim
    y[Y_X_O_EM] = xoem
    y[Y_ETA_C] = eta_c
    y[Y_ETA_TM] = eta_tm
    y[Y_TORQUE_IND_NM] = m_ind
    y[Y_SOI_MBT_DEG] = mbt
    y[Y_T_COOLANT_C] = x[X_T_COOL]
    y[Y_T_OIL_C] = x[X_T_OIL]


@njit(cache=True)
def _cold_friction(x, p, n, y):
    """Take the extra friction of a cold engine off the brake torque (power, BSFC follow)."""
    f = th.friction_factor(x[X_T_OIL])
    if f <= 1.0:
        return
    nk = max(n, 0.0) * 1e-3
    w_fric = p[P_V_D] * 1e5 * (p[P_C_FR1] * nk * nk + p[P_C_FR2] * nk + p[P_C_FR3])
    m_e = y[Y_TORQUE_NM] - (f - 1.0) * w_fric / (4.0 * math.pi)
    power_kw = m_e * max(n, 0.0) * math.pi / 30.0 * 1e-3
    fuel_kg_h = y[Y_FUEL_KG_H]
    y[Y_TORQUE_NM] = m_e
    y[Y_POWER_KW] = power_kw
    if fuel_kg_h <= 0.0:
        y[Y_BSFC_G_KWH] = 0.0
    elif power_kw <= 1e-6:
        y[Y_BSFC_G_KWH] = BSFC_MAX
    else:
        y[Y_BSFC_G_KWH] = min(fuel_kg_h * 1000.0 / power_kw, BSFC_MAX)


@njit(cache=True)
def _thermal(x, p, fuel_kg_h, dt):
    t_amb = p[P_T_AMB] - 273.15 if p[P_T_AMB] > 200.0 else p[P_T_AMB]
    x[X_T_COOL], x[X_T_OIL] = th.thermal_step(
        x[X_T_COOL], x[X_T_OIL], fuel_kg_h, p[P_Q_HV], t_amb, p[P_V_D] * 1e3, dt
    )


@njit(cache=True)
def engine_outputs(x, u, speed_rpm, p, y):
    """Write the outputs of state ``x`` with inputs ``u`` at ``speed_rpm`` into ``y``.

    Parameters
    ----------
    x : numpy.ndarray
        State vector, length :data:`N_X`.
    u : numpy.ndarray
        Inputs, length :data:`N_U` (``U_FUEL``, ``U_SOI``, ``U_RAIL``, ``U_EGR``, ``U_VGT``).
    speed_rpm : float
        Engine speed.
    p : numpy.ndarray
        Parameter vector (:func:`preset`).
    y : numpy.ndarray
        Output vector, length :data:`N_Y`, laid out as :data:`Y_NAMES`; written in place.
    """
    fuel, soi, rail, _egr, _vgt = _inputs(p, u)
    tr = _truth(x, fuel, soi, rail, speed_rpm, p)
    _write_outputs(x, tr, y)
    _cold_friction(x, p, speed_rpm, y)


@njit(cache=True)
def _push_buffers(x, egr, vgt, dt):
    acc = x[X_ACC] + dt
    head = int(x[X_HEAD])
    while acc >= DT_BUF * (1.0 - 1e-9):
        head = (head + 1) % N_BUF
        x[X_BUF_EGR + head] = egr
        x[X_BUF_VGT + head] = vgt
        acc -= DT_BUF
    x[X_ACC] = max(acc, 0.0)
    x[X_HEAD] = head


@njit(cache=True)
def _delayed(x, first, head, tau):
    d = int(round(tau / DT_BUF))  # noqa: RUF046 (numba: explicit int)
    d = min(max(d, 0), N_BUF - 1)
    return x[first + (head - d) % N_BUF]


@njit(cache=True)
def engine_step(x, u, speed_rpm, p, dt, method, y):
    """Advance state ``x`` in place by ``dt`` and write the outputs into ``y``.

    Parameters
    ----------
    x : numpy.ndarray
        State vector (length :data:`N_X`), updated in place.
    u : numpy.ndarray
        Inputs (length :data:`N_U`), held constant over the step; clamped to actuator limits.
    speed_rpm : float
        Engine speed (an input; negative values are treated as 0).
    p : numpy.ndarray
        Parameter vector.
    dt : float
        Step (s), e.g. 1e-3.
    method : int
        0 = explicit Euler, 1 = classic RK4 (for the 8 physical states).
    y : numpy.ndarray
        Output vector (length :data:`N_Y`), written in place after the step.
    """
    fuel, soi, rail, egr_cmd, vgt_cmd = _inputs(p, u)
    n = max(speed_rpm, 0.0)
    _push_buffers(x, egr_cmd, vgt_cmd, dt)
    head = int(x[X_HEAD])
    egr_in = _delayed(x, X_BUF_EGR, head, p[P_TAU_DEGR])
    vgt_in = _delayed(x, X_BUF_VGT, head, p[P_TAU_DVGT])
    s0 = x[0]
    s1 = x[1]
    s2 = x[2]
    s3 = x[3]
    s4 = x[4]
    s5 = x[5]
    s6 = x[6]
    s7 = x[7]
    k1 = _rates(p, s0, s1, s2, s3, s4, s5, s6, s7, n, fuel, soi, rail, egr_in, vgt_in)
    if method == 1:
        h = 0.5 * dt
        s = (s0, s1, s2, s3, s4, s5, s6, s7)
        k2 = _rates_at(p, s, h, k1, n, fuel, soi, rail, egr_in, vgt_in)
        k3 = _rates_at(p, s, h, k2, n, fuel, soi, rail, egr_in, vgt_in)
        k4 = _rates_at(p, s, dt, k3, n, fuel, soi, rail, egr_in, vgt_in)
        c = dt / 6.0
        for i in range(N_PHYS):
            x[i] += c * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    else:
        for i in range(N_PHYS):
            x[i] += dt * k1[i]
    # state saturations (keep the published model's physical ranges)
    pamb = p[P_P_AMB]
    x[X_PIM] = max(x[X_PIM], 0.2 * pamb)
    x[X_PEM] = max(x[X_PEM], 0.2 * pamb)
    x[X_XOIM] = _clip(x[X_XOIM], 0.0, p[P_X_OC])
    x[X_XOEM] = _clip(x[X_XOEM], 0.0, p[P_X_OC])
    x[X_WT] = max(x[X_WT], p[P_W_T_MIN])
    # sensors: exact first-order lag discretisation
    tr = _truth(x, fuel, soi, rail, n, p)
    _lag(x, X_S_TEXH, tr[8], dt, p[P_TAU_S_TEXH])
    _lag(x, X_S_NOX, tr[5], dt, p[P_TAU_S_NOX])
    _lag(x, X_S_SOOT, tr[7], dt, p[P_TAU_S_SOOT])
    _lag(x, X_S_LAMBDA, tr[11], dt, p[P_TAU_S_LAMBDA])
    _lag(x, X_S_PIM, tr[13], dt, p[P_TAU_S_P])
    _lag(x, X_S_PEM, tr[14], dt, p[P_TAU_S_P])
    _thermal(x, p, tr[1], dt)
    _write_outputs(x, tr, y)
    _cold_friction(x, p, n, y)


@njit(cache=True)
def _lag(x, i, target, dt, tau):
    if tau <= 0.0:
        x[i] = target
    else:
        x[i] += (1.0 - math.exp(-dt / tau)) * (target - x[i])


@njit(cache=True)
def set_sensors_to_truth(x, u, speed_rpm, p):
    """Set the sensor lag states to the current truth values (a settled sensor)."""
    fuel, soi, rail, _egr, _vgt = _inputs(p, u)
    tr = _truth(x, fuel, soi, rail, speed_rpm, p)
    x[X_S_TEXH] = tr[8]
    x[X_S_NOX] = tr[5]
    x[X_S_SOOT] = tr[7]
    x[X_S_LAMBDA] = tr[11]
    x[X_S_PIM] = tr[13]
    x[X_S_PEM] = tr[14]


def make_state(
    p: np.ndarray,
    pim: float,
    pem: float,
    xoim: float,
    xoem: float,
    wt: float,
    egr_pct: float,
    vgt_pct: float,
    u: np.ndarray,
    speed_rpm: float,
) -> np.ndarray:
    """Build a full state vector from the physical states (actuators settled at the commands).

    Parameters
    ----------
    p : numpy.ndarray
        Parameter vector.
    pim, pem : float
        Manifold pressures (Pa).
    xoim, xoem : float
        Oxygen mass fractions.
    wt : float
        Turbo speed (rad/s).
    egr_pct, vgt_pct : float
        Settled actuator positions (also fill the dead-time buffers).
    u : numpy.ndarray
        Inputs used to settle the sensor states.
    speed_rpm : float
        Engine speed used to settle the sensor states.

    Returns
    -------
    numpy.ndarray
        State vector of length :data:`N_X`.
    """
    x = np.zeros(N_X)
    x[X_PIM], x[X_PEM], x[X_XOIM], x[X_XOEM], x[X_WT] = pim, pem, xoim, xoem, wt
    x[X_UEGR1] = x[X_UEGR2] = egr_pct
    x[X_UVGT] = vgt_pct
    x[X_BUF_EGR : X_BUF_EGR + N_BUF] = egr_pct
    x[X_BUF_VGT : X_BUF_VGT + N_BUF] = vgt_pct
    x[X_T_COOL] = x[X_T_OIL] = th.T_WARM  # a conditioned (warm) engine; see thermal.py
    set_sensors_to_truth(x, np.asarray(u, dtype=np.float64), float(speed_rpm), p)
    return x


def set_temperatures(x: np.ndarray, coolant_c: float, oil_c: float | None = None) -> None:
    """Set the coolant (and oil, default: the same) temperature of an engine state vector
    (e.g. ``PlantState.arrays["x"]`` before ``Plant.reset``) for a cold or hot start."""
    for v in (coolant_c, oil_c if oil_c is not None else coolant_c):
        if not (isinstance(v, int | float) and math.isfinite(v) and -50.0 <= v <= 150.0):
            from plant.errors import ConfigError

            raise ConfigError(f"engine temperature {v!r} degC outside -50..150", key="t_coolant_c")
    x[X_T_COOL] = float(coolant_c)
    x[X_T_OIL] = float(coolant_c if oil_c is None else oil_c)
