"""Equilibria of the aviation diesel: governed speed, power and pitch over altitude and lever.

:func:`steady_state` solves the torque balance the loop settles to (no time stepping):

* the idle governor holds ``idle_rpm`` when the pilot's lever asks for less fuel than idle
  needs at fine pitch (the rack that balances fine-pitch propeller and friction at idle);
* above that, the lever's rack sets the fuel; on the fine stop the speed is where engine
  torque meets the fine-pitch propeller torque;
* if that speed is above the governor's set speed, the governor (integral action) holds the
  set speed exactly and the pitch absorbs the torque (up to the coarse stop, beyond which the
  speed rises again);
* the fuel limiter ``rack_max(n)`` caps the rack everywhere.

The thermal states are solved too (heads, oil with its thermostat, fuel), unless ``oil_t_c``
is given (then the oil is held at that temperature, e.g. the reference's 90 degC for the oil
pressure figure). The outputs are computed by the kernel's own output function from the
equilibrium state, so they carry the same names and formulas as a running plant.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from scipy.optimize import brentq

from plant.ecu import aero as ecu
from plant.errors import ConfigError
from plant.models.aero import kernel as K
from plant.models.aero import params as P
from plant.models.aero.tables import lookup

#: Inputs of :func:`steady_state` with their defaults.
STEADY_INPUTS = {
    "fuel_cmd_pct": 100.0,
    "prop_speed_set_rpm": 2200.0,
    "altitude_m": 0.0,
    "t_base_c": 15.0,
    "airspeed_mps": 0.0,
    "oil_t_c": math.nan,
}


class _Model:
    """The packed parameters and the torque functions of one ambient condition."""

    def __init__(self, vals: Mapping[str, float], params: P.AeroParams, cal: ecu.AeroEcuParams):
        self.p, self.flat, self.index = P.pack(params)
        self.c, self.eflat, self.eindex = ecu.pack(cal)
        self.u = np.zeros(K.N_U)
        self.u[K.U_ALT] = vals["altitude_m"]
        self.u[K.U_TBASE_C] = vals["t_base_c"]
        self.u[K.U_AIRSPEED] = vals["airspeed_mps"]
        self.u[K.U_PROP_SET] = vals["prop_speed_set_rpm"]
        self.u[K.U_FUEL_CMD] = vals["fuel_cmd_pct"]
        self.x = np.zeros(K.N_X)
        K.update_ambient(self.x, self.u, self.p)
        self.rho = float(self.x[K.X_RHO])
        self.kamb = float(self.x[K.X_KAMB])
        self.fine = float(self.p[P.P_BETA_FINE])
        self.coarse = float(self.p[P.P_BETA_MAX])

    def rack_max(self, n: float) -> float:
        return lookup(self.eflat, self.eindex, 0, n, 0.0)

    def fuel(self, n: float, rack: float) -> float:
        return lookup(self.flat, self.index, P.T_FUEL, n, rack)

    def t_ind(self, n: float, rack: float) -> float:
        q = self.fuel(n, rack)
        return self.kamb * P.N_CYL * lookup(self.flat, self.index, P.T_TORQUE, n, q)

    def t_brake(self, n: float, rack: float) -> float:
        return self.t_ind(n, rack) - K.friction_nm(self.p, n)

    def q_prop(self, n: float, beta: float) -> float:
        return K.prop_torque_nm(self.p, self.rho, n * K.RPM, beta)

    def beta_for(self, n: float, torque: float) -> float:
        """Pitch at which the propeller absorbs ``torque`` at ``n`` (unclipped)."""
        per_cp = self.q_prop(n, self.fine) / K.prop_cp(self.p, self.fine)
        cp = torque / per_cp
        return self.fine + (cp - self.p[P.P_CP0]) / self.p[P.P_CP_SLOPE]


def _speed_at_pitch(m: _Model, rack_cmd: float, beta: float) -> float:
    """Speed where brake torque (rack limited by rack_max) meets the propeller at ``beta``."""

    def f(n: float) -> float:
        return m.t_brake(n, min(rack_cmd, m.rack_max(n))) - m.q_prop(n, beta)

    lo, hi = 100.0, 4000.0
    if f(lo) <= 0.0:
        return math.nan  # not even self-sustaining
    if f(hi) > 0.0:
        return hi
    return float(brentq(f, lo, hi, xtol=1e-9))


def _operating_point(m: _Model, lever: float, n_set: float, idle: float) -> tuple:
    """(speed rpm, rack %, pitch deg, ECU mode) of the equilibrium."""
    need = m.q_prop(idle, m.fine)
    if m.t_brake(idle, 100.0) < need:
        raise ConfigError(
            f"no equilibrium: the engine cannot hold idle ({idle:g} rpm) at these ambient "
            "conditions",
            key="altitude_m",
        )
    rack_idle = float(brentq(lambda r: m.t_brake(idle, r) - need, 0.0, 100.0, xtol=1e-10))
    if lever <= rack_idle:
        return idle, rack_idle, m.fine, ecu.MODE_IDLE_PID
    n_fine = _speed_at_pitch(m, lever, m.fine)
    if n_fine <= n_set:
        return n_fine, min(lever, m.rack_max(n_fine)), m.fine, ecu.MODE_PILOT
    rack = min(lever, m.rack_max(n_set))
    beta = m.beta_for(n_set, m.t_brake(n_set, rack))
    if beta <= m.coarse:
        return n_set, rack, beta, ecu.MODE_PILOT
    n = _speed_at_pitch(m, lever, m.coarse)  # beyond the coarse stop: overspeed
    return n, min(lever, m.rack_max(n)), m.coarse, ecu.MODE_PILOT


def _thermal(m: _Model, x: np.ndarray, n: float, oil_t_c: float) -> None:
    p, tt = m.p, float(x[K.X_TT])
    q = float(x[K.X_Q])
    v_c = m.u[K.U_AIRSPEED] + p[P.P_SLIP] * n
    pf = q * 1e-6 * p[P.P_H_U] * n / 120.0
    g_h = p[P.P_HEAD_G0] + p[P.P_HEAD_G1] * v_c ** p[P.P_HEAD_EXP]
    x[K.X_TH : K.X_TH + P.N_CYL] = tt + p[P.P_HEAD_SHARE] * pf / g_h
    heat = p[P.P_OIL_SHARE] * pf * P.N_CYL + x[K.X_TFR] * n * K.RPM

    def balance(t_oil: float) -> float:
        s = (t_oil - K.KELVIN - p[P.P_TH_OPEN]) / p[P.P_TH_BAND]
        s = min(max(s, p[P.P_TH_MIN]), 1.0)
        return heat - s * (p[P.P_OIL_G0] + p[P.P_OIL_G1] * v_c) * (t_oil - tt)

    if math.isfinite(oil_t_c):
        t_oil = oil_t_c + K.KELVIN
    else:
        t_oil = float(brentq(balance, tt, tt + 1000.0, xtol=1e-9)) if heat > 0 else tt
    x[K.X_TOIL] = t_oil
    x[K.X_TF] = tt + p[P.P_FUEL_OIL] * (t_oil - tt)


def steady_state(
    inputs: Mapping[str, float] | None = None,
    params: P.AeroParams | None = None,
    ecu_params: ecu.AeroEcuParams | None = None,
) -> dict[str, float]:
    """The equilibrium of the running engine (see the module docstring).

    Parameters
    ----------
    inputs : mapping, optional
        Any of :data:`STEADY_INPUTS` (``fuel_cmd_pct``, ``prop_speed_set_rpm``,
        ``altitude_m``, ``t_base_c``, ``airspeed_mps``, ``oil_t_c``); the rest default.
    params, ecu_params : optional
        Plant parameters and ECU calibration (default the reference's).

    Returns
    -------
    dict
        Every output of the plant (``speed_rpm``, ``power_kw``, ``prop_pitch_deg``, ...),
        ``ecu_mode`` (index) and ``governed`` (1 when the governor holds the set speed).

    Raises
    ------
    ConfigError
        Unknown input, value not finite, or no equilibrium (the engine cannot run there).
    """
    vals = dict(STEADY_INPUTS)
    for k, v in (inputs or {}).items():
        if k not in STEADY_INPUTS:
            raise ConfigError(
                f"steady state: unknown input {k!r}; valid: {', '.join(STEADY_INPUTS)}", key=k
            )
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"steady state: {k}={v!r} is not a number", key=k) from None
        if not math.isfinite(f):
            raise ConfigError(f"steady state: {k}={v!r} is not finite", key=k)
        vals[k] = f
    params = params or P.AeroParams()
    cal = ecu_params or ecu.AeroEcuParams()
    m = _Model(vals, params, cal)
    lever = min(max(vals["fuel_cmd_pct"], 0.0), 100.0)
    n_set = vals["prop_speed_set_rpm"]
    n, rack, beta, mode = _operating_point(m, lever, n_set, cal.idle_rpm)
    x = m.x
    q = m.fuel(n, rack)
    x[K.X_WE] = x[K.X_WP] = n * K.RPM
    x[K.X_Q : K.X_Q + P.N_CYL] = q
    x[K.X_QP] = q
    x[K.X_RACK] = rack
    x[K.X_BETA] = x[K.X_BETA_I] = beta
    r = min(max((n / m.p[P.P_N_RATED]) * (q / m.p[P.P_Q_MAX]), 0.0), m.p[P.P_TC_XMAX])
    x[K.X_NTC] = m.p[P.P_TC_MAX] * math.sqrt(r)
    x[K.X_TIND] = m.t_ind(n, rack)
    x[K.X_TFR] = K.friction_nm(m.p, n)
    x[K.X_QPROP] = m.q_prop(n, beta)
    x[K.X_TSH] = x[K.X_QPROP]
    _thermal(m, x, n, vals["oil_t_c"])
    y = np.zeros(K.N_Y)
    K.outputs(x, m.u, m.p, m.flat, m.index, y)
    out = dict(zip(K.Y_NAMES, y.tolist(), strict=True))
    out["ecu_mode"] = float(mode)
    out["governed"] = 1.0 if abs(n - n_set) < 1e-6 and beta > m.fine else 0.0
    return out
