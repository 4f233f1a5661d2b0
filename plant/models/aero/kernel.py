"""The aviation diesel's physics step (numba): fuel pump and batch injection, six cylinders,
turbocharger, crankshaft with starter, elastic shaft, constant-speed propeller with its
governor, oil, fuel and cylinder-head temperatures.

One call of :func:`engine_step` advances the state ``x`` by ``h`` (1 ms) after
``shared/reference/aero_diesel_000.md`` section 7:

1. starter engage / disengage (``engine_on`` edge at rest, 300 rpm, switch off);
2. fuel pump lag ``dq_p/dt = (q_ss(rack, n) - q_p)/tau`` (30 ms rising, 15 ms falling); each
   cylinder latches ``q_j := q_p`` when the crank angle crossed its injection slot
   (``120 j`` degCA in a 720 degCA cycle) during the last step (batch injection);
3. torques: ``k_amb * sum_j T_cyl(n, q_j)`` (table), friction and an accessory load
   (alternator, pumps: input ``U_LOAD``), starter (mode B), shaft
   ``k_s dphi + c_s (w_e - w_p)``, propeller ``C_P(beta) rho n_p^2 D^5 / (2 pi)``;
4. semi-implicit Euler: ``w_e``, ``w_p`` first (both clamped at 0: friction cannot reverse the
   engine), the starter's overrunning clutch ``w_e := max(w_e, w_st)`` (mode A), then the
   shaft twist and the crank angle from the new speeds (the explicit method is unstable for
   the 95 Hz shaft mode at 1 ms); with ``rigid`` one mass ``J_e + J_p``;
5. the governor (PI on the propeller speed, pitch slew-limited) and the slow states
   (turbocharger speed, head, oil and fuel temperatures) by explicit Euler.

The atmosphere (:func:`update_ambient`) is evaluated at the 100 Hz task, not per step.
:func:`outputs` derives every output signal from the state (vector ``y``, names
:data:`Y_NAMES`) and is not needed for stepping.

Temperatures are kept in K inside, speeds in rad/s, angles in degrees.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.models.aero import atmosphere as atm
from plant.models.aero.params import (
    N_CYL,
    P_BETA_FINE,
    P_BETA_MAX,
    P_C_HEAD,
    P_C_OIL,
    P_C_S,
    P_COMP_GAIN,
    P_CP0,
    P_CP_SLOPE,
    P_CT_FACTOR,
    P_DPHI0,
    P_ETA_COMP,
    P_EXH_BOOST,
    P_EXH_DT0,
    P_EXH_DT1,
    P_EXH_EXP,
    P_EXH_SPEED,
    P_FR0,
    P_FR1,
    P_FR2,
    P_FUEL_OIL,
    P_GOV_KI,
    P_GOV_KP,
    P_GOV_SLEW,
    P_H_U,
    P_HEAD_EXP,
    P_HEAD_G0,
    P_HEAD_G1,
    P_HEAD_SHARE,
    P_IC_KEEP,
    P_J_E,
    P_J_P,
    P_K_S,
    P_KAMB_EP,
    P_KAMB_ET,
    P_KAMB_P,
    P_KAMB_T,
    P_N_RATED,
    P_OIL_G0,
    P_OIL_G1,
    P_OIL_SHARE,
    P_PROP_D,
    P_Q_MAX,
    P_RIGID,
    P_SLIP,
    P_ST_ENGAGE,
    P_ST_FREE,
    P_ST_MODE,
    P_ST_OFF,
    P_ST_RPM,
    P_ST_STALL,
    P_TAU_FALL,
    P_TAU_FUEL_T,
    P_TAU_RISE,
    P_TAU_ST,
    P_TAU_TC,
    P_TC_MAX,
    P_TC_XMAX,
    P_TH_BAND,
    P_TH_MIN,
    P_TH_OPEN,
    P_WG_BASE,
    P_WG_GAIN,
    T_FUEL,
    T_OIL,
    T_TORQUE,
)
from plant.models.aero.tables import lookup

RPM = math.pi / 30.0
RAD2DEG = 180.0 / math.pi
KELVIN = 273.15
SLOT_DEG = 720.0 / N_CYL

# --- inputs u -------------------------------------------------------------------------------
(
    U_ENGINE_ON,
    U_FUEL_CMD,
    U_PROP_SET,
    U_ALT,
    U_TBASE_C,
    U_AIRSPEED,
    U_RACK_EXT,
    U_ECU_EXT,
    U_FUEL_CUTOFF,
    U_SAFE,
    U_LOAD,  # accessory load torque on the crankshaft, N m
) = range(11)
N_U = 11

# --- state x --------------------------------------------------------------------------------
(
    X_WE,  # engine speed, rad/s
    X_WP,  # propeller speed, rad/s
    X_DPHI,  # shaft twist, rad
    X_THETA,  # crank angle 0..720 deg
    X_THETA_PREV,  # crank angle before the last step
    X_QP,  # pump delivery after the pressure lag, mg
    X_NTC,  # turbocharger speed, krpm
    X_BETA_I,  # governor integrator, deg
    X_BETA,  # propeller pitch, deg
    X_WST,  # starter speed (mode A), rad/s
    X_TOIL,  # oil temperature, K
    X_TF,  # fuel temperature, K
) = range(12)
X_TH = 12  # six head temperatures, K
X_Q = X_TH + N_CYL  # six latched fuel quantities, mg
X_ST_ON = X_Q + N_CYL  # starter engaged (0/1)
X_ON_PREV = X_ST_ON + 1  # engine_on at the last step (edge detection)
X_RACK = X_ON_PREV + 1  # rack applied to the pump, %
X_TST = X_RACK + 1  # starter torque of the last step, N m
X_TFR = X_TST + 1  # friction torque of the last step, N m
X_TSH = X_TFR + 1  # shaft torque of the last step, N m
X_QPROP = X_TSH + 1  # propeller torque of the last step, N m
X_TIND = X_QPROP + 1  # corrected cylinder torque sum of the last step, N m
X_PS = X_TIND + 1  # ambient: static pressure Pa, static temperature K, density,
X_TS = X_PS + 1
X_RHO = X_TS + 1
X_PT = X_RHO + 1  # total pressure Pa, total temperature K, ambient correction
X_TT = X_PT + 1
X_KAMB = X_TT + 1
N_X = X_KAMB + 1

#: Output vector names (signal names of the plant), in ``y`` order.
Y_NAMES: tuple[str, ...] = (
    "speed_rpm",
    "prop_speed_rpm",
    "crank_deg",
    "torque_nm",
    "shaft_torque_nm",
    "power_kw",
    "fuel_mg",
    "fuel_kg_h",
    "rack_pct",
    "t_fuel_c",
    "p_amb_bar",
    "t_amb_c",
    "rho_kg_m3",
    "k_amb",
    "p_boost_bar",
    "t_int_c",
    "p_exh_bar",
    "t_exh_c",
    "turbo_krpm",
    "cht1_c",
    "cht2_c",
    "cht3_c",
    "cht4_c",
    "cht5_c",
    "cht6_c",
    "oil_p_bar",
    "oil_t_c",
    "prop_pitch_deg",
    "thrust_n",
    "prop_torque_nm",
    "starter_on",
    "starter_torque_nm",
)
Y_INDEX = {n: k for k, n in enumerate(Y_NAMES)}
N_Y = len(Y_NAMES)


@njit(cache=True)
def update_ambient(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> None:
    """ISA at the input altitude, ram air at the input airspeed, the ambient correction."""
    h = u[U_ALT]
    ps = atm.static_p(h)
    ts = atm.static_t(h, u[U_TBASE_C] + KELVIN)
    tt = atm.total_t(ts, u[U_AIRSPEED])
    pt = atm.total_p(ps, ts, tt)
    x[X_PS] = ps
    x[X_TS] = ts
    x[X_RHO] = ps / (atm.R_AIR * ts)
    x[X_PT] = pt
    x[X_TT] = tt
    k = (pt / p[P_KAMB_P]) ** p[P_KAMB_EP] * (p[P_KAMB_T] / tt) ** p[P_KAMB_ET]
    x[X_KAMB] = min(1.0, k)


@njit(cache=True)
def friction_nm(p: np.ndarray, n: float) -> float:
    """Friction torque (N m) at ``n`` rpm while turning."""
    return p[P_FR0] + p[P_FR1] * n + p[P_FR2] * n * n


@njit(cache=True)
def prop_cp(p: np.ndarray, beta: float) -> float:
    """Power coefficient at pitch ``beta`` (deg)."""
    return p[P_CP0] + p[P_CP_SLOPE] * (beta - p[P_BETA_FINE])


@njit(cache=True)
def prop_torque_nm(p: np.ndarray, rho: float, w: float, beta: float) -> float:
    """Propeller torque ``C_P rho n^2 D^5 / (2 pi)`` at ``w`` rad/s (sign of ``w``)."""
    n = w / (2.0 * math.pi)
    d = p[P_PROP_D]
    return prop_cp(p, beta) * rho * n * abs(n) * d**5 / (2.0 * math.pi)


@njit(cache=True)
def _latch(x: np.ndarray) -> None:
    """Latch ``q_j := q_p`` for every injection slot crossed by the crank since the last step."""
    a0 = x[X_THETA_PREV]
    a1 = x[X_THETA]
    if a1 == a0:
        return
    wrapped = a1 < a0
    for j in range(N_CYL):
        a = SLOT_DEG * j
        if (not wrapped and a0 < a <= a1) or (wrapped and (a > a0 or a <= a1)):
            x[X_Q + j] = x[X_QP]


@njit(cache=True)
def _fuel(x: np.ndarray, u: np.ndarray, p: np.ndarray, flat, index, n: float, h: float) -> None:
    cut = u[U_FUEL_CUTOFF] > 0.5 or u[U_SAFE] > 0.5
    q_ss = 0.0 if cut else lookup(flat, index, T_FUEL, n, x[X_RACK])
    tau = p[P_TAU_RISE] if q_ss > x[X_QP] else p[P_TAU_FALL]
    x[X_QP] += h * (q_ss - x[X_QP]) / tau
    _latch(x)


@njit(cache=True)
def _starter_switch(x: np.ndarray, u: np.ndarray, p: np.ndarray, n: float) -> None:
    on = u[U_ENGINE_ON] > 0.5
    if on and x[X_ON_PREV] < 0.5 and x[X_WE] < p[P_ST_ENGAGE] and x[X_ST_ON] < 0.5:
        x[X_ST_ON] = 1.0
        x[X_WST] = x[X_WE]
    x[X_ON_PREV] = 1.0 if on else 0.0
    if x[X_ST_ON] > 0.5 and (not on or n > p[P_ST_OFF] or u[U_SAFE] > 0.5):
        x[X_ST_ON] = 0.0
        x[X_WST] = 0.0


@njit(cache=True)
def _mechanics(
    x: np.ndarray, p: np.ndarray, t_ind: float, t_load: float, n: float, h: float
) -> None:
    """Semi-implicit Euler of crankshaft, shaft and propeller; starter; crank angle.

    ``t_load`` (an accessory load, N m) brakes the crankshaft like friction: it cannot turn
    it backwards."""
    we = x[X_WE]
    wp = x[X_WP]
    t_fr = friction_nm(p, n)
    t_brk = t_fr + t_load
    t_st = 0.0
    starter = x[X_ST_ON] > 0.5
    mode_a = p[P_ST_MODE] < 0.5
    if starter and not mode_a and n < p[P_ST_FREE]:
        t_st = p[P_ST_STALL] * (1.0 - n / p[P_ST_FREE])
    q_p = prop_torque_nm(p, x[X_RHO], wp, x[X_BETA])
    je = p[P_J_E]
    if p[P_RIGID] > 0.5:
        jt = je + p[P_J_P]
        we1 = max(0.0, we + h * (t_ind + t_st - t_brk - q_p) / jt)
        if starter and mode_a:
            x[X_WST] += h * (p[P_ST_RPM] * RPM - x[X_WST]) / p[P_TAU_ST]
            if we1 < x[X_WST]:
                t_st = jt * (x[X_WST] - we1) / h
                we1 = x[X_WST]
        wp1 = we1
        t_sh = q_p + p[P_J_P] * (wp1 - wp) / h
        x[X_DPHI] = 0.0
    else:
        t_sh = p[P_K_S] * x[X_DPHI] + p[P_C_S] * (we - wp)
        we1 = max(0.0, we + h * (t_ind + t_st - t_brk - t_sh) / je)
        wp1 = max(0.0, wp + h * (t_sh - q_p) / p[P_J_P])
        if starter and mode_a:
            x[X_WST] += h * (p[P_ST_RPM] * RPM - x[X_WST]) / p[P_TAU_ST]
            if we1 < x[X_WST]:
                t_st = je * (x[X_WST] - we1) / h
                we1 = x[X_WST]
        x[X_DPHI] += h * (we1 - wp1)
    x[X_WE] = we1
    x[X_WP] = wp1
    x[X_TST] = t_st
    x[X_TFR] = t_fr if we1 > 0.0 else 0.0
    x[X_TSH] = t_sh
    x[X_QPROP] = q_p
    x[X_THETA_PREV] = x[X_THETA]
    th = x[X_THETA] + h * we1 * RAD2DEG
    while th >= 720.0:
        th -= 720.0
    x[X_THETA] = th


@njit(cache=True)
def _governor(x: np.ndarray, u: np.ndarray, p: np.ndarray, h: float) -> None:
    """PI governor on the propeller speed (flyweights + pilot valve), slew-limited pitch."""
    lo = p[P_BETA_FINE]
    hi = p[P_BETA_MAX]
    if u[U_SAFE] > 0.5:  # safe state: to the fine stop
        x[X_BETA_I] = lo
        cmd = lo
    else:
        e = x[X_WP] / RPM - u[U_PROP_SET]
        x[X_BETA_I] = min(max(x[X_BETA_I] + p[P_GOV_KI] * e * h, lo), hi)
        cmd = min(max(x[X_BETA_I] + p[P_GOV_KP] * e, lo), hi)
    step = p[P_GOV_SLEW] * h
    x[X_BETA] += min(max(cmd - x[X_BETA], -step), step)


@njit(cache=True)
def _thermal(x: np.ndarray, u: np.ndarray, p: np.ndarray, n: float, h: float) -> None:
    """Turbocharger speed, head, oil and fuel temperatures (explicit Euler)."""
    qbar = 0.0
    for j in range(N_CYL):
        qbar += x[X_Q + j]
    qbar /= N_CYL
    r = min(max((n / p[P_N_RATED]) * (qbar / p[P_Q_MAX]), 0.0), p[P_TC_XMAX])
    x[X_NTC] += h * (p[P_TC_MAX] * math.sqrt(r) - x[X_NTC]) / p[P_TAU_TC]
    tt = x[X_TT]
    v_c = u[U_AIRSPEED] + p[P_SLIP] * n
    g_h = p[P_HEAD_G0] + p[P_HEAD_G1] * v_c ** p[P_HEAD_EXP]
    pf_tot = 0.0
    for j in range(N_CYL):
        pf = x[X_Q + j] * 1e-6 * p[P_H_U] * n / 120.0
        pf_tot += pf
        x[X_TH + j] += h * (p[P_HEAD_SHARE] * pf - g_h * (x[X_TH + j] - tt)) / p[P_C_HEAD]
    toil = x[X_TOIL]
    s_th = min(max((toil - KELVIN - p[P_TH_OPEN]) / p[P_TH_BAND], p[P_TH_MIN]), 1.0)
    heat = p[P_OIL_SHARE] * pf_tot + x[X_TFR] * x[X_WE]
    cool = s_th * (p[P_OIL_G0] + p[P_OIL_G1] * v_c) * (toil - tt)
    x[X_TOIL] += h * (heat - cool) / p[P_C_OIL]
    x[X_TF] += h * (tt + p[P_FUEL_OIL] * (toil - tt) - x[X_TF]) / p[P_TAU_FUEL_T]


@njit(cache=True)
def engine_step(x: np.ndarray, u: np.ndarray, p: np.ndarray, flat, index, h: float) -> None:
    """Advance the plant state by ``h`` seconds (the rack ``x[X_RACK]`` is held)."""
    n = x[X_WE] / RPM
    _starter_switch(x, u, p, n)
    _fuel(x, u, p, flat, index, n, h)
    t_sum = 0.0
    for j in range(N_CYL):
        t_sum += lookup(flat, index, T_TORQUE, n, x[X_Q + j])
    t_ind = x[X_KAMB] * t_sum
    x[X_TIND] = t_ind
    _mechanics(x, p, t_ind, max(u[U_LOAD], 0.0), n, h)
    _governor(x, u, p, h)
    _thermal(x, u, p, x[X_WE] / RPM, h)


@njit(cache=True)
def boost_pa(x: np.ndarray, p: np.ndarray) -> float:
    """Boost pressure (Pa abs): wastegate target, compressor capability, at least ambient."""
    r = x[X_NTC] / p[P_TC_MAX]
    p_tgt = (p[P_WG_BASE] + p[P_WG_GAIN] * r * r) * 1e5
    p_cap = x[X_PT] * (1.0 + p[P_COMP_GAIN] * r * r)
    return max(x[X_PT], min(p_tgt, p_cap))


@njit(cache=True)
def outputs(x: np.ndarray, u: np.ndarray, p: np.ndarray, flat, index, y: np.ndarray) -> None:
    """Every output signal (:data:`Y_NAMES`) from the state."""
    n = x[X_WE] / RPM
    n_p = x[X_WP] / RPM
    qbar = 0.0
    for j in range(N_CYL):
        qbar += x[X_Q + j]
    qbar /= N_CYL
    torque = x[X_TIND] - x[X_TFR]
    tt = x[X_TT]
    pb = boost_pa(x, p)
    pr = pb / x[X_PT]
    t_comp = tt * (1.0 + (pr**0.2857 - 1.0) / p[P_ETA_COMP])
    t_int = tt + p[P_IC_KEEP] * (t_comp - tt)
    # exhaust temperature rise: fades out below idle-like speeds (no gas flow at rest)
    run = min(1.0, n / 800.0)
    dt_exh = p[P_EXH_DT0] + p[P_EXH_DT1] * (qbar / p[P_Q_MAX]) ** p[P_EXH_EXP]
    rn = n / p[P_N_RATED]
    p_exh = x[X_PT] + p[P_EXH_BOOST] * (pb - x[X_PT]) + p[P_EXH_SPEED] * 1e5 * rn * rn
    nps = x[X_WP] / (2.0 * math.pi)
    d = p[P_PROP_D]
    y[0] = n
    y[1] = n_p
    y[2] = x[X_THETA]
    y[3] = torque
    y[4] = x[X_TSH]
    y[5] = torque * x[X_WE] / 1000.0
    y[6] = qbar
    y[7] = qbar * N_CYL * n / 120.0 * 3600.0 * 1e-6
    y[8] = x[X_RACK]
    y[9] = x[X_TF] - KELVIN
    y[10] = x[X_PS] / 1e5
    y[11] = x[X_TS] - KELVIN
    y[12] = x[X_RHO]
    y[13] = x[X_KAMB]
    y[14] = pb / 1e5
    y[15] = t_int - KELVIN
    y[16] = p_exh / 1e5
    y[17] = t_int - KELVIN + run * dt_exh
    y[18] = x[X_NTC]
    for j in range(N_CYL):
        y[19 + j] = x[X_TH + j] - KELVIN
    y[25] = lookup(flat, index, T_OIL, x[X_TOIL] - KELVIN, n)
    y[26] = x[X_TOIL] - KELVIN
    y[27] = x[X_BETA]
    y[28] = p[P_CT_FACTOR] * prop_cp(p, x[X_BETA]) * x[X_RHO] * nps * abs(nps) * d**4
    y[29] = x[X_QPROP]
    y[30] = x[X_ST_ON]
    y[31] = x[X_TST]


def new_state(p: np.ndarray, u: np.ndarray, t_start_c: float | None = None) -> np.ndarray:
    """Engine at rest, every temperature at ``t_start_c`` (default: the ambient total)."""
    x = np.zeros(N_X)
    update_ambient(x, u, p)
    t = x[X_TT] if t_start_c is None else t_start_c + KELVIN
    x[X_TOIL] = t
    x[X_TF] = t
    x[X_TH : X_TH + N_CYL] = t
    x[X_BETA_I] = p[P_BETA_FINE]
    x[X_BETA] = p[P_BETA_FINE]
    x[X_DPHI] = p[P_DPHI0]
    return x
