"""The two-shaft gas turbine as a plant: ``reset(state)`` / ``step(dt, inputs) -> outputs``.

Gas path, both spools, the fuel valve and the VIGV actuator integrate together in the
compiled kernel at the fixed RK4 step of 1 ms (the largest whole-ms step dividing the ECU
periods 53, 75 and 102 ms). The controller is a separate object
(:mod:`plant.gasturbine.controller`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from plant.errors import ConfigError, SignalError
from plant.gasturbine import model as m
from plant.gasturbine.steady import Trim, trim

#: Input signals: name -> (unit, low, high, default).
INPUTS: dict[str, tuple[str, float, float, float]] = {
    "fuel_cmd_kg_s": ("kg/s", 0.0, 2.0, 0.893),
    "vigv_cmd_deg": ("deg", -35.0, 0.0, 0.0),
    "load_mw": ("MW", 0.0, 30.0, 12.385),
    "n_grid_rpm": ("rpm", 6000.0, 8500.0, 7700.0),
    "t_amb_c": ("degC", -40.0, 50.0, 15.0),
    "p_amb_bar": ("bar", 0.7, 1.1, 1.01325),
    "grid": ("-", 0.0, 1.0, 0.0),
}
OUTPUT_UNITS: dict[str, str] = {
    "n_gg_rpm": "rpm",
    "n_pt_rpm": "rpm",
    "ndot_gg_pct_s": "%/s",
    "power_mw": "MW",
    "fuel_kg_s": "kg/s",
    "vigv_deg": "deg",
    "tit_c": "degC",
    "p2_bar": "bar",
    "t2_c": "degC",
    "cpr": "-",
    "p_cc_bar": "bar",
    "p_it_bar": "bar",
    "t_it_c": "degC",
    "egt_c": "degC",
    "airflow_kg_s": "kg/s",
    "exhaust_kg_s": "kg/s",
    "far": "-",
    "surge_flag": "-",
    "eta_th_pct": "%",
    "load_abs_mw": "MW",
}


@dataclass(frozen=True)
class GasTurbineConfig:
    """Plant configuration: integration step and parameter overrides."""

    step_s: float = 0.001
    overrides: tuple[tuple[str, float], ...] = ()

    def params(self) -> np.ndarray:
        """Parameter vector of this configuration."""
        return m.make_params(**dict(self.overrides))


class GasTurbinePlant:
    """Two-shaft gas turbine with VIGV and load. Inputs and outputs by name."""

    name = "gt-2shaft"

    def __init__(self, config: GasTurbineConfig | None = None) -> None:
        self.config = config or GasTurbineConfig()
        if not 1e-5 <= self.config.step_s <= 0.05:
            raise ConfigError(f"gas-turbine step must be 0.01 .. 50 ms, got {self.config.step_s}")
        self.p = self.config.params()
        self.x = np.zeros(m.N_X)
        self.u = np.zeros(m.N_U)
        self.y = np.zeros(m.N_Y)
        self.time_s = 0.0
        self.inputs: dict[str, float] = {k: v[3] for k, v in INPUTS.items()}
        self._carry = 0.0

    def trim(self, load_mw: float, **kw: float) -> Trim:
        """Steady state (see :func:`plant.gasturbine.steady.trim`)."""
        return trim(self.p, load_mw, **kw)

    def reset(self, state: Trim | None = None) -> dict[str, float]:
        """Start from a trimmed steady state (default: 50 % load at 7700 rpm)."""
        st = state if state is not None else self.trim(0.5 * self.p[m.P_PLOADD] * 1e-6)
        self.x[:] = st.x
        self.time_s = 0.0
        self._carry = 0.0
        self.inputs = {k: v[3] for k, v in INPUTS.items()}
        self.inputs.update(
            fuel_cmd_kg_s=float(st.x[6]),
            vigv_cmd_deg=float(st.x[7]),
            load_mw=st.load_mw,
            n_grid_rpm=st.n_pt_rpm,
            t_amb_c=float(st.u[m.U_TAMB]) - 273.15,
            p_amb_bar=float(st.u[m.U_PAMB]) * 1e-5,
        )
        self._apply()
        m.outputs(self.x, self.u, self.p, self.y)
        self.y[m.OUT_INDEX["ndot_gg_pct_s"]] = 0.0
        return self.outputs()

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name (unknown names raise, values are clamped to their range)."""
        for k, v in values.items():
            if k not in INPUTS:
                raise SignalError(
                    f"gas turbine has no input {k!r}; inputs: {', '.join(INPUTS)}", signal=k
                )
            v = float(v)
            if not math.isfinite(v):
                raise SignalError(f"gas-turbine input {k} must be finite, got {v}", signal=k)
            self.inputs[k] = min(max(v, INPUTS[k][1]), INPUTS[k][2])
        self._apply()

    def _apply(self) -> None:
        i = self.inputs
        u = self.u
        u[m.U_FUEL], u[m.U_VIGV], u[m.U_LOAD] = i["fuel_cmd_kg_s"], i["vigv_cmd_deg"], i["load_mw"]
        u[m.U_TAMB], u[m.U_PAMB] = i["t_amb_c"] + 273.15, i["p_amb_bar"] * 1e5
        u[m.U_GRID] = 1.0 if i["grid"] > 0.5 else 0.0
        u[m.U_NGRID] = i["n_grid_rpm"]

    def step(self, dt: float, inputs: Mapping[str, float] | None = None) -> dict[str, float]:
        """Advance ``dt`` seconds (whole RK4 steps; a remainder carries over)."""
        if inputs:
            self.set_inputs(inputs)
        h = self.config.step_s
        total = dt + self._carry
        nsub = int(total / h + 1e-9)
        self._carry = total - nsub * h
        n0 = self.x[4]
        bad = m.advance(self.x, self.u, self.p, h, nsub)
        m.check_step_error(bad, self.time_s, h)
        self.time_s += nsub * h
        m.outputs(self.x, self.u, self.p, self.y)
        if nsub:
            self.y[m.OUT_INDEX["ndot_gg_pct_s"]] = (
                100.0 * (self.x[4] - n0) / self.p[m.P_NGGD] / (nsub * h)
            )
        return self.outputs()

    def outputs(self) -> dict[str, float]:
        """Current outputs by name."""
        return dict(zip(m.OUTPUTS, self.y.tolist(), strict=True))
