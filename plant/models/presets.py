"""Engine parameter presets and the layout of the engine parameter vector.

The engine kernel (:mod:`plant.models.engine`) takes one flat ``float64`` parameter vector so
that it can run inside numba code. This module defines its layout (``P_*`` index constants and
:data:`PARAM_INDEX`) and the two presets.

``hd-12.7``
    The published Wahlström & Eriksson (2011) parameter set of the 12.7 L six-cylinder Scania
    engine, unchanged. The calibration submodels added on top (timing, rail pressure, NOx,
    soot, peak pressure, sensors) have their nominal point at ``soi_nom = 4 degCA BTDC`` and
    ``rail_nom = 1500 bar``; there every multiplier is exactly 1 and the air path and torque
    are those of the published model.

``pc-2.0`` (default)
    A 2.0 L four-cylinder passenger-car diesel derived from ``hd-12.7`` by the documented
    scaling below. Nominal point ``soi_nom = 4 degCA``, ``rail_nom = 1400 bar``.

Scaling of ``pc-2.0`` from ``hd-12.7``
---------------------------------------
Scale factors: displacement ``s_V = 2.0/12.7 = 0.1575``; mass flow ``s_W = 0.36`` (HD 0.59 kg/s
at 1900 rpm -> car ~0.17 kg/s at 4000 rpm plus margin: displacement x rated-speed ratio x
specific output); wheel radius ``s_R = sqrt(s_W) = 0.6`` (same tip speed per pressure ratio).

==================  ====================  ===============================================
quantity            rule                  hd-12.7 -> pc-2.0
==================  ====================  ===============================================
V_d, n_cyl          given                 0.0127 m3, 6 -> 0.0020 m3, 4
r_c                 car practice          17 -> 16
V_im, V_em          x s_V                 0.0220, 0.0200 -> 0.00346, 0.00315 m3
A_vgtmax            x 1.5 s_W             8.4558e-4 -> 4.566e-4 m2 (car VNT sized for
                                          rated flow: 2.5 bar with the vanes ~60 % open)
A_egrmax            x 3 s_W               4.0e-4 -> 4.32e-4 m2 (car EGR systems run 30-50 %
                                          EGR at part load; the Scania unit is low-EGR)
R_c, R_t            x s_R                 0.04 -> 0.024 m
compressor map      w_t / s_R             c_wpsi, c_wphi rescaled so the map is the same
                                          in tip speed; W_copt x s_W, Q_c rescaled with it
J_t                 x s_R^5               2.0e-4 -> 1.56e-5 kg m2 (mass R^3, radius R^2)
friction            per displacement      HD quadratic gives 13 bar at 4000 rpm; car FMEP
                    (mep), retuned        1.06 / 1.39 / 2.41 bar at 1 / 2 / 4 krpm
T_im                car intercooler       300.6 -> 313 K
VGT area law        retuned               c_f1, c_f2 1.948, -0.7763 -> 2.743, -1.564:
                                          effective-area range 6:1 (small car VNT nearly
                                          closed) instead of 2.4:1, same open area
turbine efficiency  retuned               eta_tmmax 0.818 -> 0.64 (small VNT turbine incl.
                                          bearing and vane leakage losses; with 0.68 the
                                          exhaust manifold sat at or below boost at mid
                                          load, so the EGR valve had no drive);
                                          c_m1 halved (a VNT keeps its efficiency over a
                                          wider blade-speed ratio)
c_m threshold c_m2  retuned               2769 -> 1000 rad/s. Scaled by 1/s_R it would
                                          sit at 44 krpm, inside the car's part-load
                                          range, where the step-like c_m(w_t) (exponent
                                          0.01) makes a spurious second equilibrium
eta_c_min           retuned               0.2 -> 0.5: the efficiency law falls steeply as
                                          the pressure ratio goes to 1; a low floor makes
                                          a second, low-turbo equilibrium at light load
k_at                added (hd: 0)         turbine outlet p_amb + k_at W_t^2 (DOC + DPF),
                                          ~120 mbar at rated flow
eta_lam_k           added (hd: 0)         indicated efficiency x (1 - 0.5 (1.6 - lambda)^2)
                                          below lambda 1.6: slower, less complete
                                          combustion near the smoke limit (puts the BSFC
                                          optimum at 60-80 % load, not at full load)
exhaust pipe        car manifold          d_pipe 0.1 -> 0.045 m, n_pipe 2 -> 1, l_pipe
                                          1 -> 1.2 m (cast manifold + pipe to the
                                          turbine: ~60 K heat loss at rated power,
                                          90-150 K at part and mid load)
eta_igch            retuned               0.6894 -> 0.70 (car combustion system; holds
                                          the BSFC optimum with the VNT's higher pumping
                                          work)
actuator dynamics   kept                  same dead times and lags
J_e                 car flywheel + crank  3.5 -> 0.18 kg m2
==================  ====================  ===============================================

Nominal point and envelope
--------------------------
=====================  ==========  ==========
quantity               hd-12.7     pc-2.0
=====================  ==========  ==========
soi_nom (degCA BTDC)   4           4
rail_nom (bar)         1500        1400
idle / n_min / n_max   600/500/    800/600/
(rpm)                  2000        4800
max fuel (mg)          250         64
lambda_min (smoke)     1.2         1.2
pcp_max (bar)          240         190
turbo_krpm_max         140         230
t_exh_max_c            760         820
soi limits (degCA)     -10..20     -10..20
rail limits (bar)      300..2200   250..2000
=====================  ==========  ==========

Calibration-submodel constants (both presets; see :mod:`plant.models.combustion`) were tuned
so the reference's trend table and the pc-2.0 plausibility table hold.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from plant.errors import UnknownNameError

_counter = itertools.count()


def _n() -> int:
    return next(_counter)


# --- geometry and gas ----------------------------------------------------------------------
P_V_D = _n()
P_N_CYL = _n()
P_R_C = _n()
P_V_IM = _n()
P_V_EM = _n()
P_R_A = _n()
P_R_E = _n()
P_C_PA = _n()
P_C_PE = _n()
P_C_VA = _n()
P_C_VE = _n()
P_GAMMA_A = _n()
P_GAMMA_E = _n()
P_GAMMA_C = _n()
P_T_AMB = _n()
P_P_AMB = _n()
P_T_IM = _n()
P_Q_HV = _n()
P_AFS = _n()
P_X_OC = _n()
# --- exhaust pipe heat loss ----------------------------------------------------------------
P_T_W = _n()
P_D_PIPE = _n()
P_L_PIPE = _n()
P_N_PIPE = _n()
P_H_TOT = _n()
# --- cylinder --------------------------------------------------------------------------------
P_C_VOL1 = _n()
P_C_VOL2 = _n()
P_C_VOL3 = _n()
P_ETA_SC = _n()
P_X_CV = _n()
P_ETA_IGCH = _n()
P_C_FR1 = _n()
P_C_FR2 = _n()
P_C_FR3 = _n()
# --- EGR valve and actuator ------------------------------------------------------------------
P_A_EGRMAX = _n()
P_PI_EGROPT = _n()
P_C_EGR1 = _n()
P_C_EGR2 = _n()
P_C_EGR3 = _n()
P_TAU_DEGR = _n()
P_TAU_EGR1 = _n()
P_TAU_EGR2 = _n()
P_K_EGR = _n()
# --- turbine and VGT actuator ----------------------------------------------------------------
P_A_VGTMAX = _n()
P_R_T = _n()
P_K_T = _n()
P_C_F1 = _n()
P_C_F2 = _n()
P_C_VGT1 = _n()
P_C_VGT2 = _n()
P_BSR_OPT = _n()
P_ETA_TMMAX = _n()
P_C_M1 = _n()
P_C_M2 = _n()
P_C_M3 = _n()
P_W_TLIN = _n()
P_C_MLIN = _n()
P_TAU_VGT = _n()
P_TAU_DVGT = _n()
P_J_T = _n()
# --- compressor ------------------------------------------------------------------------------
P_R_COMP = _n()
P_C_WPSI1 = _n()
P_C_WPSI2 = _n()
P_C_WPSI3 = _n()
P_C_WPHI1 = _n()
P_C_WPHI2 = _n()
P_C_WPHI3 = _n()
P_C_PSI2 = _n()
P_C_PHI2 = _n()
P_ETA_CMAX = _n()
P_W_COPT = _n()
P_PI_COPT = _n()
P_C_PI = _n()
P_Q_C11 = _n()
P_Q_C12 = _n()
P_Q_C22 = _n()
# --- saturations of the published model ------------------------------------------------------
P_PI_T_MAX = _n()
P_T_E_MAX = _n()
P_T_1_MIN = _n()
P_ETA_C_MIN = _n()
P_ETA_TM_MIN = _n()
P_W_T_MIN = _n()
P_VGT_MIN = _n()
P_VGT_MAX = _n()
#: aftertreatment (DOC/DPF) back-pressure below the turbine: p_to = p_amb + k_at W^2 (Pa s2/kg2)
P_K_AT = _n()
# --- calibration submodels: nominal point and efficiency -------------------------------------
P_SOI_NOM = _n()
P_RAIL_NOM = _n()
P_FUEL_REF = _n()
P_SOI_MBT0 = _n()
P_SOI_MBT_N = _n()
P_SOI_MBT_LOAD = _n()
P_SOI_MBT_EGR = _n()
P_SOI_MBT_RAIL = _n()
P_K_SOI = _n()
P_ETA_SOI_MIN = _n()
P_K_TEXH_SOI = _n()
P_RHO_FUEL = _n()
P_ETA_PUMP = _n()
P_V_LEAK = _n()
# --- NOx ---------------------------------------------------------------------------------------
P_NOX_C = _n()
P_NOX_E = _n()
P_NOX_DT_AD = _n()
P_NOX_A_O2 = _n()
P_NOX_B_O2 = _n()
P_NOX_K_SOI = _n()
P_NOX_K_RAIL = _n()
P_NOX_K_LOAD = _n()
P_NOX_N_EXP = _n()
# --- soot --------------------------------------------------------------------------------------
P_SOOT_C = _n()
P_SOOT_LAM0 = _n()
P_SOOT_LAMW = _n()
P_SOOT_BASE = _n()
P_SOOT_B_EGR = _n()
P_SOOT_C_RAIL = _n()
P_SOOT_K_SOI = _n()
# --- peak cylinder pressure --------------------------------------------------------------------
P_PCP_C = _n()
P_PCP_K_SOI = _n()
# --- sensors (first-order lag time constants, s) -----------------------------------------------
P_TAU_S_TEXH = _n()
P_TAU_S_NOX = _n()
P_TAU_S_SOOT = _n()
P_TAU_S_LAMBDA = _n()
P_TAU_S_P = _n()
# --- operating envelope ------------------------------------------------------------------------
P_J_E = _n()
P_IDLE_RPM = _n()
P_N_MIN = _n()
P_N_MAX = _n()
P_LAMBDA_MIN = _n()
P_PCP_MAX = _n()
P_TURBO_KRPM_MAX = _n()
P_T_EXH_MAX_C = _n()
P_SOI_MIN = _n()
P_SOI_MAX = _n()
P_RAIL_MIN = _n()
P_RAIL_MAX = _n()
#: number of points of the full-load (max fuel per cycle) curve over speed
N_FMAX = 10
P_FMAX_N = _n()  # first of N_FMAX speed breakpoints (rpm)
for _ in range(N_FMAX - 1):
    _n()
P_FMAX_Q = _n()  # first of N_FMAX max-fuel values (mg/cycle/cylinder)
for _ in range(N_FMAX - 1):
    _n()

# --- appended later (after the curves, so earlier indices stay put) --------------------------
#: combustion quality near the smoke limit: multiplier 1 - eta_lam_k max(0, eta_lam_ref - lambda)^2
P_ETA_LAM_K = _n()
P_ETA_LAM_REF = _n()

N_P = _n()

#: parameter name (lower case, without the ``P_`` prefix) -> index into the parameter vector
PARAM_INDEX: dict[str, int] = {
    name[2:].lower(): value
    for name, value in sorted(
        ((k, v) for k, v in globals().items() if k.startswith("P_") and isinstance(v, int)),
        key=lambda kv: kv[1],
    )
}

PRESET_NAMES: tuple[str, ...] = ("hd-12.7", "pc-2.0")
DEFAULT_PRESET = "pc-2.0"

# The published hd-12.7 values (Wahlström & Eriksson 2011).
_HD: dict[str, float] = {
    "v_d": 0.0127,
    "n_cyl": 6.0,
    "r_c": 17.0,
    "v_im": 0.0220,
    "v_em": 0.0200,
    "r_a": 287.0,
    "r_e": 286.0,
    "c_pa": 1011.0,
    "c_pe": 1332.0,
    "c_va": 724.0,
    "c_ve": 1046.0,
    "gamma_a": 1.3964,
    "gamma_e": 1.2734,
    "gamma_c": 1.35,
    "t_amb": 298.4636,
    "p_amb": 1.0111e5,
    "t_im": 300.6186,
    "q_hv": 42.9e6,
    "afs": 14.57,
    "x_oc": 0.2314,
    "t_w": 298.4636,
    "d_pipe": 0.1,
    "l_pipe": 1.0,
    "n_pipe": 2.0,
    "h_tot": 96.2755,
    "c_vol1": -2.08166198432250e-4,
    "c_vol2": -3.44651580527006e-3,
    "c_vol3": 1.14970210210591,
    "eta_sc": 1.1015,
    "x_cv": 2.3371e-14,
    "eta_igch": 0.6894,
    "c_fr1": 0.972722756898463,
    "c_fr2": -0.676883030256722,
    "c_fr3": 0.598189125972120,
    "a_egrmax": 4.0e-4,
    "pi_egropt": 0.65,
    "c_egr1": -1.11042379923460e-4,
    "c_egr2": 1.77806122860778e-2,
    "c_egr3": 0.0,
    "tau_degr": 0.065,
    "tau_egr1": 0.05,
    "tau_egr2": 0.13,
    "k_egr": 1.8,
    "a_vgtmax": 8.4558e-4,
    "r_t": 0.04,
    "k_t": 2.8902,
    "c_f1": 1.948,
    "c_f2": -0.7763,
    "c_vgt1": 126.8719,
    "c_vgt2": 117.1447,
    "bsr_opt": 0.9755,
    "eta_tmmax": 0.818,
    "c_m1": 1.3563,
    "c_m2": 2769.2,
    "c_m3": 0.01,
    "w_tlin": 2796.9,
    "c_mlin": 1.4021,
    "tau_vgt": 0.025,
    "tau_dvgt": 0.04,
    "j_t": 2.0e-4,
    "r_comp": 0.04,
    "c_wpsi1": 1.0882e-8,
    "c_wpsi2": -1.7320e-4,
    "c_wpsi3": 1.0286,
    "c_wphi1": -1.4298e-8,
    "c_wphi2": -0.0015,
    "c_wphi3": 29.6462,
    "c_psi2": 0.0,
    "c_phi2": 0.0,
    "eta_cmax": 0.7364,
    "w_copt": 0.2753,
    "pi_copt": 1.0455,
    "c_pi": 0.2708,
    "q_c11": 3.09189776853185,
    "q_c12": -2.48232013831700,
    "q_c22": 2.14785596204381,
    # saturations (reference: "Saturations that must be kept")
    "pi_t_max": 0.9999,
    "t_e_max": 1500.0,
    "t_1_min": 273.0,
    "eta_c_min": 0.2,
    "eta_tm_min": 0.2,
    "w_t_min": 100.0,
    "vgt_min": 20.0,
    "vgt_max": 100.0,
    "k_at": 0.0,  # the published model has the turbine outlet at ambient
    "eta_lam_k": 0.0,
    "eta_lam_ref": 1.55,  # published: no lambda effect on efficiency
    # calibration submodels
    "soi_nom": 4.0,
    "rail_nom": 1500.0,
    "fuel_ref": 250.0,
    "soi_mbt0": 1.5,
    "soi_mbt_n": 2.5,
    "soi_mbt_load": -2.0,
    "soi_mbt_egr": 8.0,
    "soi_mbt_rail": -1.0,
    "k_soi": 0.6e-3,
    "eta_soi_min": 0.6,
    "k_texh_soi": 0.012,
    "rho_fuel": 830.0,
    "eta_pump": 0.5,
    "v_leak": 40.0e-9,
    "nox_c": 4.6e7,
    "nox_e": 38370.0,
    "nox_dt_ad": 1850.0,
    "nox_a_o2": 1.0,
    "nox_b_o2": 1.0,
    "nox_k_soi": 20.0,
    "nox_k_rail": 0.012,
    "nox_k_load": 120.0,
    "nox_n_exp": 0.3,
    "soot_c": 0.15,
    "soot_lam0": 0.95,
    "soot_lamw": 2.0,
    "soot_base": 0.01,
    "soot_b_egr": 3.0,
    "soot_c_rail": 1.5,
    "soot_k_soi": 0.18,
    "pcp_c": 0.55,
    "pcp_k_soi": 0.08,
    "tau_s_texh": 4.0,
    "tau_s_nox": 0.25,
    "tau_s_soot": 0.5,
    "tau_s_lambda": 0.1,
    "tau_s_p": 0.01,
    # envelope (published model valid 500-2000 rpm, 1-250 mg)
    "j_e": 3.5,
    "idle_rpm": 600.0,
    "n_min": 500.0,
    "n_max": 2000.0,
    "lambda_min": 1.2,
    "pcp_max": 240.0,
    "turbo_krpm_max": 140.0,
    "t_exh_max_c": 760.0,
    "soi_min": -10.0,
    "soi_max": 20.0,
    "rail_min": 300.0,
    "rail_max": 2200.0,
}
_HD_FMAX_N = (500.0, 650.0, 800.0, 950.0, 1100.0, 1250.0, 1400.0, 1600.0, 1800.0, 2000.0)
_HD_FMAX_Q = (90.0, 130.0, 165.0, 200.0, 230.0, 245.0, 250.0, 247.0, 240.0, 225.0)


def _pc_values() -> tuple[dict[str, float], tuple[float, ...], tuple[float, ...]]:
    """Derive the pc-2.0 values from hd-12.7 by the scaling documented in the module."""
    hd = _HD
    v = dict(hd)
    s_v = 0.0020 / hd["v_d"]
    s_w = 0.36
    s_turb = 1.5
    s_egr = 3.0
    s_r = math.sqrt(s_w)
    v.update(
        {
            "v_d": 0.0020,
            "n_cyl": 4.0,
            "r_c": 16.0,
            "v_im": hd["v_im"] * s_v,
            "v_em": hd["v_em"] * s_v,
            "t_im": 313.0,
            "a_egrmax": hd["a_egrmax"] * s_w * s_egr,
            "a_vgtmax": hd["a_vgtmax"] * s_w * s_turb,
            # car VNT: wider effective-area range (f_vgt(20)/f_vgt(100) 0.17 instead of 0.41, same
            # open area) and a flatter efficiency over blade-speed ratio (c_m1 halved)
            "c_f1": 2.743,
            "c_f2": -1.564,
            "eta_tmmax": 0.64,
            "r_t": hd["r_t"] * s_r,
            "r_comp": hd["r_comp"] * s_r,
            "j_t": hd["j_t"] * s_r**5,
            # the maps are functions of wheel speed: same tip speed => w_pc = w_hd / s_r, except the
            # c_m(w_t) threshold c_m2 (see the table): moved below the car turbo's idle speed
            "c_m2": 1000.0,
            "w_tlin": 1000.0 + (hd["w_tlin"] - hd["c_m2"]),
            "c_m1": 0.5 * hd["c_m1"],
            "c_mlin": 0.5 * hd["c_m1"] * (hd["w_tlin"] - hd["c_m2"]) ** hd["c_m3"],
            "c_wpsi1": hd["c_wpsi1"] * s_r**2,
            "c_wpsi2": hd["c_wpsi2"] * s_r,
            "c_wphi1": hd["c_wphi1"] * s_r**2,
            "c_wphi2": hd["c_wphi2"] * s_r,
            "w_copt": hd["w_copt"] * s_w,
            "q_c11": hd["q_c11"] / s_w**2,
            "q_c12": hd["q_c12"] / s_w,
            "w_t_min": hd["w_t_min"] / s_r,
            # compressor efficiency floor (see the table)
            "eta_c_min": 0.5,
            # DOC + DPF below the turbine: ~120 mbar at rated flow (0.17 kg/s)
            "k_at": 4.0e5,
            # slower, less complete combustion near the smoke limit (see the table)
            "eta_lam_k": 0.35,
            # pipe: same heat-transfer law, car-sized pipe
            "d_pipe": 0.045,
            "l_pipe": 1.2,
            "n_pipe": 1.0,
            # friction mean effective pressure (bar) over speed (krpm): 1.06 / 1.39 / 2.41
            "c_fr1": 0.06,
            "c_fr2": 0.15,
            "c_fr3": 0.85,
            "eta_igch": 0.70,
            # calibration submodels
            "soi_nom": 4.0,
            "rail_nom": 1400.0,
            "fuel_ref": 65.0,
            "soi_mbt0": 0.5,
            "soi_mbt_n": 2.0,
            "soi_mbt_load": -1.5,
            "soi_mbt_egr": 8.0,
            "soi_mbt_rail": -1.0,
            "v_leak": 6.0e-9,
            "nox_c": 4.6e7,
            "pcp_c": 0.55,
            "tau_s_texh": 4.0,
            "j_e": 0.18,
            "idle_rpm": 800.0,
            "n_min": 600.0,
            "n_max": 4800.0,
            "lambda_min": 1.2,
            "pcp_max": 190.0,
            "turbo_krpm_max": 230.0,
            "t_exh_max_c": 820.0,
            "soi_min": -10.0,
            "soi_max": 20.0,
            "rail_min": 250.0,
            "rail_max": 2000.0,
        }
    )
    fmax_n = (600.0, 1000.0, 1250.0, 1500.0, 1750.0, 2000.0, 2750.0, 3500.0, 4000.0, 4800.0)
    fmax_q = (22.0, 45.0, 52.0, 58.0, 62.0, 64.0, 64.0, 61.0, 58.0, 40.0)
    return v, fmax_n, fmax_q


def _build(
    values: dict[str, float], fmax_n: tuple[float, ...], fmax_q: tuple[float, ...]
) -> np.ndarray:
    p = np.full(N_P, np.nan)
    for name, value in values.items():
        p[PARAM_INDEX[name]] = value
    p[P_FMAX_N : P_FMAX_N + N_FMAX] = fmax_n
    p[P_FMAX_Q : P_FMAX_Q + N_FMAX] = fmax_q
    missing = [
        n
        for n, i in PARAM_INDEX.items()
        if not P_FMAX_N <= i < P_FMAX_Q + N_FMAX and math.isnan(p[i])
    ]
    if missing:  # a programming error in this module, not bad user input
        raise RuntimeError(f"preset is missing parameters: {', '.join(missing)}")
    return p


def preset(name: str) -> np.ndarray:
    """Return the parameter vector of preset ``name`` (a fresh copy).

    Parameters
    ----------
    name : str
        One of :data:`PRESET_NAMES`.

    Returns
    -------
    numpy.ndarray
        ``float64`` vector of length :data:`N_P`, laid out as :data:`PARAM_INDEX`.

    Raises
    ------
    UnknownNameError
        If ``name`` is not a preset; the message lists the valid names.
    """
    if name == "hd-12.7":
        return _build(_HD, _HD_FMAX_N, _HD_FMAX_Q)
    if name == "pc-2.0":
        return _build(*_pc_values())
    raise UnknownNameError("engine model preset", name, PRESET_NAMES)


def fuel_max_mg(p: np.ndarray, speed_rpm: float) -> float:
    """Full-load fuel limit (mg/cycle/cylinder) of parameter vector ``p`` at ``speed_rpm``."""
    return float(
        np.interp(speed_rpm, p[P_FMAX_N : P_FMAX_N + N_FMAX], p[P_FMAX_Q : P_FMAX_Q + N_FMAX])
    )
