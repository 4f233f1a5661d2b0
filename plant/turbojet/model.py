"""Single-spool turbojet: the five-state model of Montazeri-Gh et al. (2012) plus its FCU.

Reference: ``shared/reference/turbojet_001.md`` (equations §1.2-1.4, design point §1.5, FCU
§2, integration §3). Everything that runs per step is numba ``@njit(cache=True)`` code on
``float64`` arrays, like the car diesel's kernel (:mod:`plant.models.engine`).

State vector ``x`` (length :data:`N_X`)
    ====  ==============================================================
    0     T_b, combustion chamber temperature (K)
    1     P_b, combustion chamber pressure (Pa), = compressor delivery
    2     T_n, nozzle volume temperature (K)
    3     P_n, nozzle volume pressure (Pa)
    4     N, shaft speed (rpm)
    5     theta, FCU servo angle (normalised, theta0 .. 1)
    6     integral state of the pump-motor emulator's PI loop
    7, 8  motor second-order mode w, dw/dt (normalised pump speed)
    9     pump speed (normalised: 1 = r_g N_d)
    ====  ==============================================================

Inputs ``u`` (length :data:`N_U`): fuel_cmd_kg_s (ECU command to the FCU servo), altitude_m,
mach, dt_isa_k (ISA temperature offset), fuel_ext_kg_s (measured flow of an external FCU;
negative = use the modelled FCU), pump_const (1 = pump at r_g N_d instead of the emulated
shaft-speed copy, the paper's Fig. 19 comparison).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plant import turbine_common as tc
from plant.errors import ConfigError
from plant.turbine_common import FAST, P_STD, R_GAS, T_STD, map_flow, states_bad

# --- constants (reference §1.1; R_GAS, T_STD, P_STD from plant.turbine_common) ---------------
GAMMA_C = 1.4
CP_C = 1004.5
GAMMA_H = 1.33
CP_H = GAMMA_H * R_GAS / (GAMMA_H - 1.0)
CV_H = CP_H - R_GAS
KAPPA_C = (GAMMA_C - 1.0) / GAMMA_C
KAPPA_H = (GAMMA_H - 1.0) / GAMMA_H
PI_CRIT = ((GAMMA_H + 1.0) / 2.0) ** (GAMMA_H / (GAMMA_H - 1.0))
CHOKE_K = (2.0 / (GAMMA_H + 1.0)) ** ((GAMMA_H + 1.0) / (2.0 * (GAMMA_H - 1.0)))

# --- parameter vector layout -----------------------------------------------------------------
_NAMES = (
    "h_f",
    "eta_b",
    "sigma_b",
    "eta_m",
    "v_b",
    "v_n",
    "j",
    "eta_d",
    "n_d",
    "pi_d",
    "mdot_d",
    "eta_cd",
    "eta_td",
    "phi_c",
    "b_map",
    "a_map",
    "p_exp",
    "c1",
    "c2",
    "k_t",
    "a_e",
    "cis_d",
    "mf_in_mass",
    "tau_servo",
    "theta0",
    "mf_max",
    "k_droop",
    "pump_margin",
    "r_g",
    "mot_k",
    "mot_tw",
    "mot_xi",
    "mot_tp",
    "mot_kp",
    "mot_ki",
    "eta_t_c",
)
PARAM_INDEX = {n: i for i, n in enumerate(_NAMES)}
N_P = len(_NAMES)
(
    P_HF,
    P_ETAB,
    P_SIGB,
    P_ETAM,
    P_VB,
    P_VN,
    P_J,
    P_ETAD,
    P_ND,
    P_PID,
    P_MD,
    P_ETACD,
    P_ETATD,
    P_PHIC,
    P_B,
    P_A,
    P_PEXP,
    P_C1,
    P_C2,
    P_KT,
    P_AE,
    P_CISD,
    P_MFMASS,
    P_TAUS,
    P_TH0,
    P_MFMAX,
    P_KD,
    P_PUMPM,
    P_RG,
    P_MK,
    P_MTW,
    P_MXI,
    P_MTP,
    P_MKP,
    P_MKI,
    P_ETATC,
) = range(N_P)

N_X = 10
#: States that must stay finite and positive (gas states and shaft speed).
N_POSITIVE = 5
N_U = 6
U_FUEL_CMD, U_ALT, U_MACH, U_DTISA, U_FUEL_EXT, U_PUMP_CONST = range(N_U)

#: Output vector layout (kernel order).
OUTPUTS = (
    "n_rpm",
    "n_pct",
    "ndot_pct_s",
    "cpr",
    "p2_bar",
    "t2_c",
    "p3_bar",
    "t3_c",
    "tit_c",
    "p_noz_bar",
    "t_noz_c",
    "airflow_kg_s",
    "thrust_kn",
    "thrust_gross_kn",
    "surge_flag",
    "fuel_kg_s",
    "pump_rpm_cmd",
    "pump_rpm",
    "servo_cmd_pct",
    "servo_pct",
    "p_amb_bar",
    "t_amb_c",
)
OUT_INDEX = {n: i for i, n in enumerate(OUTPUTS)}
N_Y = len(OUTPUTS)


@dataclass(frozen=True)
class Design:
    """Design-point closure (reference §1.5), SLS ISA, M = 0."""

    mdot_air: float
    mdot_fuel: float
    t3: float
    p3: float
    t5: float
    pi_t: float
    p_n: float
    a_e: float
    k_t: float
    cis_d: float
    thrust_n: float
    v_e: float


def design_closure(
    *,
    mdot_d: float = 5.6,
    pi_d: float = 4.0,
    tit: float = 1200.0,
    eta_cd: float = 0.80,
    eta_td: float = 0.85,
    h_f: float = 43.0e6,
    eta_b: float = 0.98,
    sigma_b: float = 0.95,
    eta_m: float = 0.98,
) -> Design:
    """Sequential closure of the design point (no iteration)."""
    t2, p2 = T_STD, P_STD
    t3 = t2 * (1.0 + (pi_d**KAPPA_C - 1.0) / eta_cd)
    p3 = pi_d * p2
    mf = mdot_d * (CP_H * tit - CP_C * t3) / (eta_b * h_f - CP_H * tit)
    m4 = mdot_d + mf
    w_c = mdot_d * CP_C * (t3 - t2)
    t5 = tit - w_c / (eta_m * m4 * CP_H)
    # T5 = T4 (1 - eta_t (1 - pi_t^-kappa))
    pi_t = (1.0 - (1.0 - t5 / tit) / eta_td) ** (-1.0 / KAPPA_H)
    p4 = sigma_b * p3
    p_n = p4 / pi_t
    t_n = t5
    if p_n / P_STD < PI_CRIT:
        raise ConfigError("turbojet design point: nozzle not choked", key="pi_d")
    a_e = m4 / (CHOKE_K * p_n * math.sqrt(GAMMA_H / (R_GAS * t_n)))
    v_e = math.sqrt(2.0 * GAMMA_H * R_GAS * t_n / (GAMMA_H + 1.0))
    p_e = p_n / PI_CRIT
    thrust = m4 * v_e + a_e * (p_e - P_STD)
    k_t = m4 * math.sqrt(tit) / (p4 * math.sqrt(1.0 - pi_t**-2))
    cis_d = math.sqrt(2.0 * CP_H * tit * (1.0 - pi_t**-KAPPA_H))
    return Design(mdot_d, mf, t3, p3, t5, pi_t, p_n, a_e, k_t, cis_d, thrust, v_e)


DEFAULTS: dict[str, float] = {
    "h_f": 43.0e6,
    "eta_b": 0.98,
    "sigma_b": 0.95,
    "eta_m": 0.98,
    "v_b": 0.010,
    "v_n": 0.015,
    "j": 0.05,
    "eta_d": 0.90,
    "n_d": 30000.0,
    "pi_d": 4.0,
    "mdot_d": 5.6,
    "eta_cd": 0.80,
    "eta_td": 0.85,
    "phi_c": 0.92,
    "b_map": 0.13,
    "a_map": 0.0,  # derived
    "p_exp": 1.4,
    "c1": 1.5,
    "c2": 0.25,
    "k_t": 0.0,  # derived
    "a_e": 0.0,  # derived
    "cis_d": 0.0,  # derived
    "mf_in_mass": 1.0,
    "tau_servo": 0.05,
    "theta0": 0.25,
    "mf_max": 0.16,
    "k_droop": 0.05,
    "pump_margin": 1.3,
    "r_g": 0.22,
    "mot_k": 1.0,
    "mot_tw": 0.05,
    "mot_xi": 0.7,
    "mot_tp": 0.4,
    "mot_kp": 2.0,
    "mot_ki": 5.0,
    "eta_t_c": 0.4,
}
TIT_DESIGN = 1200.0


def make_params(**overrides: float) -> np.ndarray:
    """Parameter vector: :data:`DEFAULTS` with ``overrides``, derived entries closed.

    Raises
    ------
    ConfigError
        An unknown parameter name or a non-positive physical value.
    """
    tc.refresh_caches(__name__)
    positive = ("v_b", "v_n", "j", "n_d", "mdot_d", "tau_servo", "mf_max")
    d = tc.parameter_dict("turbojet", _NAMES, DEFAULTS, overrides, positive)
    des = design_closure(
        mdot_d=d["mdot_d"],
        pi_d=d["pi_d"],
        eta_cd=d["eta_cd"],
        eta_td=d["eta_td"],
        h_f=d["h_f"],
        eta_b=d["eta_b"],
        sigma_b=d["sigma_b"],
        eta_m=d["eta_m"],
    )
    d["a_map"] = tc.map_ellipse_a(d["phi_c"], d["b_map"])
    d["k_t"], d["a_e"], d["cis_d"] = des.k_t, des.a_e, des.cis_d
    return tc.parameter_vector(d, _NAMES)


# --- kernel ----------------------------------------------------------------------------------
@njit(cache=True, fastmath=FAST)
def _pow(x, e):
    """``x ** e`` with the common exponents 1 and 2 as products."""
    if e == 2.0:
        return x * x
    if e == 1.0:
        return x
    return x**e


@njit(cache=True, fastmath=FAST)
def isa(alt_m, dt_isa):
    """ISA troposphere (h <= 11 km): ambient temperature (K) and pressure (Pa)."""
    h = min(max(alt_m, -500.0), 11000.0)
    t_isa = T_STD - 0.0065 * h
    p0 = P_STD * (t_isa / T_STD) ** 5.2559
    return t_isa + dt_isa, p0


@njit(cache=True, fastmath=FAST)
def _intake(p, alt, mach, dt_isa):
    t0, p0 = isa(alt, dt_isa)
    m2 = 0.2 * mach * mach
    t2 = t0 * (1.0 + m2)
    p2 = p0 * (1.0 + p[P_ETAD] * m2) ** 3.5
    v0 = mach * math.sqrt(GAMMA_C * R_GAS * t0)
    return t0, p0, t2, p2, v0


@njit(cache=True, fastmath=FAST)
def _compressor(p, n_rpm, pi_c, t2, p2):
    """Mass flow (kg/s), exit temperature (K), surge flag."""
    th = t2 / T_STD
    n = max(n_rpm / (p[P_ND] * math.sqrt(th)), 1e-3)
    pr = max(pi_c, 1e-6) ** KAPPA_C - 1.0
    psi = pr / ((p[P_PID] ** KAPPA_C - 1.0) * n * n)
    phi, surge = map_flow(p[P_PHIC], p[P_B], p[P_A], psi)
    mdot = p[P_MD] * _pow(n, p[P_PEXP]) * phi * (p2 / P_STD) / math.sqrt(th)
    eta = p[P_ETACD] - p[P_C1] * (phi - 1.0) ** 2 - p[P_C2] * (n - 1.0) ** 2
    eta = min(max(eta, 0.3), p[P_ETACD])
    t3 = t2 * (1.0 + pr / eta)
    return mdot, t3, surge


@njit(cache=True, fastmath=FAST)
def _turbine(p, n_rpm, p4, t4, p_n):
    """Mass flow (kg/s) and exit temperature (K) of the turbine."""
    pi_t = p4 / p_n
    if pi_t <= 1.0:
        return 0.0, t4
    mdot = p[P_KT] * p4 / math.sqrt(t4) * math.sqrt(1.0 - 1.0 / (pi_t * pi_t))
    dh = 1.0 - pi_t**-KAPPA_H
    cis = math.sqrt(2.0 * CP_H * t4 * dh)
    x = (n_rpm / p[P_ND]) * p[P_CISD] / max(cis, 1e-6)
    eta = min(max(p[P_ETATD] - p[P_ETATC] * (x - 1.0) ** 2, 0.3), p[P_ETATD])
    return mdot, t4 * (1.0 - eta * dh)


@njit(cache=True, fastmath=FAST)
def _nozzle(p, p_n, t_n, p0):
    """Mass flow, exit velocity, exit pressure of the convergent nozzle."""
    a_e = p[P_AE]
    if p_n / p0 >= PI_CRIT:
        mdot = CHOKE_K * a_e * p_n * math.sqrt(GAMMA_H / (R_GAS * t_n))
        v_e = math.sqrt(2.0 * GAMMA_H * R_GAS * t_n / (GAMMA_H + 1.0))
        return mdot, v_e, p_n / PI_CRIT
    if p_n <= p0:
        return 0.0, 0.0, p0
    r = p0 / p_n
    g = GAMMA_H
    arg = 2.0 * g / (g - 1.0) * (r ** (2.0 / g) - r ** ((g + 1.0) / g))
    mdot = a_e * p_n / math.sqrt(R_GAS * t_n) * math.sqrt(max(arg, 0.0))
    v_e = math.sqrt(2.0 * CP_H * t_n * max(1.0 - r**KAPPA_H, 0.0))
    return mdot, v_e, p0


@njit(cache=True, fastmath=FAST)
def _metered_fuel(p, theta, pump):
    """FCU metered flow (kg/s) from the servo angle and the normalised pump speed."""
    th0 = p[P_TH0]
    nom = p[P_MFMAX] * max(theta - th0, 0.0) / (1.0 - th0)
    q_m = nom / (p[P_PUMPM] * p[P_MFMAX])
    mf = nom * math.sqrt(max(1.0 + p[P_KD] * (pump - q_m), 0.0))
    return min(mf, p[P_PUMPM] * p[P_MFMAX] * max(pump, 0.0))


@njit(cache=True, fastmath=FAST)
def _rhs(x, u, p, dx, amb):
    """Time derivatives of the full state; returns the fuel flow entering the combustor.

    ``amb`` = (p0, t2, p2): ambient pressure and compressor-face conditions (constant over a
    call of :func:`advance`, computed once there).
    """
    tb, pb, tn, pn, n_rpm = x[0], x[1], x[2], x[3], x[4]
    p0, t2, p2 = amb[0], amb[1], amb[2]
    # FCU: servo lag, pump-motor emulator (PI on a 2nd x 1st order drive), metering
    th_cmd = p[P_TH0] + (1.0 - p[P_TH0]) * min(max(u[U_FUEL_CMD], 0.0), p[P_MFMAX]) / p[P_MFMAX]
    dx[5] = (th_cmd - x[5]) / p[P_TAUS]
    ref = 1.0 if u[U_PUMP_CONST] > 0.5 else n_rpm / p[P_ND]
    e = ref - x[9]
    dx[6] = e
    v = p[P_MKP] * e + p[P_MKI] * x[6]
    tw = p[P_MTW]
    dx[7] = x[8]
    dx[8] = (p[P_MK] * v - x[7] - 2.0 * p[P_MXI] * tw * x[8]) / (tw * tw)
    dx[9] = (x[7] - x[9]) / p[P_MTP]
    mf = u[U_FUEL_EXT] if u[U_FUEL_EXT] >= 0.0 else _metered_fuel(p, x[5], x[9])
    # gas path
    m3, t3, _ = _compressor(p, n_rpm, pb / p2, t2, p2)
    p4 = p[P_SIGB] * pb
    m4, t5 = _turbine(p, n_rpm, p4, tb, pn)
    me, _, _ = _nozzle(p, pn, tn, p0)
    mb = pb * p[P_VB] / (R_GAS * tb)
    mn = pn * p[P_VN] / (R_GAS * tn)
    mfm = mf * p[P_MFMASS]
    dmb = m3 + mfm - m4
    dtb = (m3 * CP_C * t3 - m4 * CP_H * tb + mf * p[P_ETAB] * p[P_HF] - CV_H * tb * dmb) / (
        mb * CV_H
    )
    dx[0] = dtb
    dx[1] = R_GAS * tb / p[P_VB] * dmb + pb / tb * dtb
    dtn = (m4 * (GAMMA_H * t5 - tn) + me * (tn - GAMMA_H * tn)) / mn
    dx[2] = dtn
    dx[3] = R_GAS * tn / p[P_VN] * (m4 - me) + pn / tn * dtn
    w = max(n_rpm, 100.0) * math.pi / 30.0
    dw = (p[P_ETAM] * m4 * CP_H * (tb - t5) - m3 * CP_C * (t3 - t2)) / (p[P_J] * w)
    dx[4] = dw * 30.0 / math.pi
    return mf


@njit(cache=True, fastmath=FAST)
def advance(x, u, p, h, nsub):
    """``nsub`` RK4 steps of ``h`` seconds; returns 0, or the 1-based substep that went bad."""
    k1, k2, k3, k4, xt = tc.rk4_buffers(N_X)
    _, p0, t2, p2, _ = _intake(p, u[U_ALT], u[U_MACH], u[U_DTISA])
    amb = np.array([p0, t2, p2])
    for s in range(nsub):
        _rhs(x, u, p, k1, amb)
        tc.rk4_stage(xt, x, 0.5 * h, k1)
        if states_bad(xt, N_POSITIVE):
            return s + 1
        _rhs(xt, u, p, k2, amb)
        tc.rk4_stage(xt, x, 0.5 * h, k2)
        if states_bad(xt, N_POSITIVE):
            return s + 1
        _rhs(xt, u, p, k3, amb)
        tc.rk4_stage(xt, x, h, k3)
        if states_bad(xt, N_POSITIVE):
            return s + 1
        _rhs(xt, u, p, k4, amb)
        tc.rk4_update(x, h, k1, k2, k3, k4)
        if states_bad(x, N_POSITIVE):
            return s + 1
    return 0


@njit(cache=True, fastmath=FAST)
def outputs(x, u, p, y):
    """Fill ``y`` (layout :data:`OUTPUTS`) from state and inputs (``ndot_pct_s`` untouched)."""
    tb, pb, tn, pn, n_rpm = x[0], x[1], x[2], x[3], x[4]
    t0, p0, t2, p2, v0 = _intake(p, u[U_ALT], u[U_MACH], u[U_DTISA])
    m3, t3, surge = _compressor(p, n_rpm, pb / p2, t2, p2)
    me, v_e, p_e = _nozzle(p, pn, tn, p0)
    gross = me * v_e + p[P_AE] * (p_e - p0)
    mf = u[U_FUEL_EXT] if u[U_FUEL_EXT] >= 0.0 else _metered_fuel(p, x[5], x[9])
    th_cmd = p[P_TH0] + (1.0 - p[P_TH0]) * min(max(u[U_FUEL_CMD], 0.0), p[P_MFMAX]) / p[P_MFMAX]
    pump_d = p[P_RG] * p[P_ND]
    ref = 1.0 if u[U_PUMP_CONST] > 0.5 else n_rpm / p[P_ND]
    y[0] = n_rpm
    y[1] = 100.0 * n_rpm / p[P_ND]
    y[3] = pb / p2
    y[4] = p2 * 1e-5
    y[5] = t2 - 273.15
    y[6] = pb * 1e-5
    y[7] = t3 - 273.15
    y[8] = tb - 273.15
    y[9] = pn * 1e-5
    y[10] = tn - 273.15
    y[11] = m3
    y[12] = (gross - m3 * v0) * 1e-3
    y[13] = gross * 1e-3
    y[14] = surge
    y[15] = mf
    y[16] = ref * pump_d
    y[17] = x[9] * pump_d
    y[18] = 100.0 * th_cmd
    y[19] = 100.0 * x[5]
    y[20] = p0 * 1e-5
    y[21] = t0 - 273.15


@njit(cache=True, fastmath=FAST)
def gas_residual(z, n_rpm, mf, alt, mach, dt_isa, p):
    """Scaled steady residual of the gas states and the shaft for a given fuel flow."""
    x = np.empty(N_X)
    x[0], x[1], x[2], x[3], x[4] = z[0], z[1], z[2], z[3], n_rpm
    x[5:] = 0.0
    u = np.zeros(N_U)
    u[U_ALT], u[U_MACH], u[U_DTISA], u[U_FUEL_EXT] = alt, mach, dt_isa, mf
    dx = np.empty(N_X)
    _, p0, t2, p2, _ = _intake(p, alt, mach, dt_isa)
    _rhs(x, u, p, dx, np.array([p0, t2, p2]))
    return dx


def check_step_error(bad: int, time_s: float, h: float) -> None:
    """Raise :class:`PlantError` when :func:`advance` reported a non-finite or negative state."""
    tc.check_step_error(
        "turbojet",
        bad,
        time_s,
        h,
        "a gas state became non-finite or negative; use a smaller step (the physical volumes "
        "need h <= 1-2 ms) or paper_step mode",
    )
