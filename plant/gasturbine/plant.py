"""The two-shaft gas turbine as a plant: ``reset(state)`` / ``step(dt, inputs) -> outputs``.

Gas path, both spools, the fuel valve and the VIGV actuator integrate together in the
compiled kernel at the fixed RK4 step of 1 ms (the largest whole-ms step dividing the ECU
periods 53, 75 and 102 ms). The controller is a separate object
(:mod:`plant.gasturbine.controller`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.gasturbine import model as m
from plant.gasturbine.steady import Trim, trim
from plant.turbine_common import TurbinePlant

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

    @property
    def h(self) -> float:
        """Integration step (s)."""
        return self.step_s


class GasTurbinePlant(TurbinePlant):
    """Two-shaft gas turbine with VIGV and load. Inputs and outputs by name."""

    name = "gt-2shaft"
    label = "gas-turbine"
    noun = "gas turbine"
    INPUTS = INPUTS
    kernel = m
    NDOT_OUT = m.OUT_INDEX["ndot_gg_pct_s"]
    SPEED_DESIGN = m.P_NGGD
    MAX_STEP_S = 0.05

    def __init__(self, config: GasTurbineConfig | None = None) -> None:
        super().__init__(config or GasTurbineConfig(), np.zeros(m.N_U))

    def trim(self, load_mw: float, **kw: float) -> Trim:
        """Steady state (see :func:`plant.gasturbine.steady.trim`)."""
        return trim(self.p, load_mw, **kw)

    def reset(self, state: Trim | None = None) -> dict[str, float]:
        """Start from a trimmed steady state (default: 50 % load at 7700 rpm)."""
        st = state if state is not None else self.trim(0.5 * self.p[m.P_PLOADD] * 1e-6)
        self._restart(st.x)
        self.inputs.update(
            fuel_cmd_kg_s=float(st.x[6]),
            vigv_cmd_deg=float(st.x[7]),
            load_mw=st.load_mw,
            n_grid_rpm=st.n_pt_rpm,
            t_amb_c=float(st.u[m.U_TAMB]) - 273.15,
            p_amb_bar=float(st.u[m.U_PAMB]) * 1e-5,
        )
        return self._started()

    def _apply(self) -> None:
        i = self.inputs
        u = self.u
        u[m.U_FUEL], u[m.U_VIGV], u[m.U_LOAD] = i["fuel_cmd_kg_s"], i["vigv_cmd_deg"], i["load_mw"]
        u[m.U_TAMB], u[m.U_PAMB] = i["t_amb_c"] + 273.15, i["p_amb_bar"] * 1e5
        u[m.U_GRID] = 1.0 if i["grid"] > 0.5 else 0.0
        u[m.U_NGRID] = i["n_grid_rpm"]
