"""The turbojet as a plant: ``reset(state)`` / ``step(dt, inputs) -> outputs`` (no I/O).

Engine (five states) and FCU (servo, metering, pump-motor emulator) integrate together in the
compiled kernel at the fixed RK4 step (1 ms; ``paper_step`` = the paper's 56 ms with the
volumes x 60, reference §3). The ECU is a separate object (:mod:`plant.turbojet.ecu`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.turbine_common import TurbinePlant
from plant.turbojet import model as m
from plant.turbojet.steady import Trim, make_inputs, trim

#: Input signals: name -> (unit, low, high, default).
INPUTS: dict[str, tuple[str, float, float, float]] = {
    "fuel_cmd_kg_s": ("kg/s", 0.0, 0.16, 0.029),
    "pla_deg": ("deg", 0.0, 70.0, 0.0),
    "altitude_m": ("m", -500.0, 11000.0, 0.0),
    "mach": ("-", 0.0, 0.95, 0.0),
    "t_amb_c": ("degC", -70.0, 60.0, math.nan),
    "fuel_kg_s": ("kg/s", -1.0, 0.3, -1.0),
    "pump_const": ("-", 0.0, 1.0, 0.0),
}
#: Output units.
OUTPUT_UNITS: dict[str, str] = {
    "n_rpm": "rpm",
    "n_pct": "%",
    "ndot_pct_s": "%/s",
    "cpr": "-",
    "p2_bar": "bar",
    "t2_c": "degC",
    "p3_bar": "bar",
    "t3_c": "degC",
    "tit_c": "degC",
    "p_noz_bar": "bar",
    "t_noz_c": "degC",
    "airflow_kg_s": "kg/s",
    "thrust_kn": "kN",
    "thrust_gross_kn": "kN",
    "surge_flag": "-",
    "fuel_kg_s": "kg/s",
    "pump_rpm_cmd": "rpm",
    "pump_rpm": "rpm",
    "servo_cmd_pct": "%",
    "servo_pct": "%",
    "p_amb_bar": "bar",
    "t_amb_c": "degC",
}
PAPER_STEP_S = 0.056
PAPER_VOLUME_FACTOR = 60.0


@dataclass(frozen=True)
class TurbojetConfig:
    """Plant configuration: integration step, paper-step mode, servo lag, parameter overrides."""

    step_s: float = 0.001
    paper_step: bool = False
    tau_servo_s: float = 0.05
    overrides: tuple[tuple[str, float], ...] = ()

    def params(self) -> np.ndarray:
        """Parameter vector of this configuration."""
        ov = dict(self.overrides)
        ov.setdefault("tau_servo", self.tau_servo_s)
        if self.paper_step:
            ov["v_b"] = ov.get("v_b", m.DEFAULTS["v_b"]) * PAPER_VOLUME_FACTOR
            ov["v_n"] = ov.get("v_n", m.DEFAULTS["v_n"]) * PAPER_VOLUME_FACTOR
        return m.make_params(**ov)

    @property
    def h(self) -> float:
        """Integration step (s)."""
        return PAPER_STEP_S if self.paper_step else self.step_s


class TurbojetPlant(TurbinePlant):
    """Turbojet engine + FCU. Inputs by name (:data:`INPUTS`), outputs by name."""

    name = "turbojet"
    label = noun = "turbojet"
    INPUTS = INPUTS
    NAN_INPUTS = frozenset({"t_amb_c"})
    kernel = m
    NDOT_OUT = m.OUT_INDEX["ndot_pct_s"]
    SPEED_DESIGN = m.P_ND
    MAX_STEP_S = 0.1

    def __init__(self, config: TurbojetConfig | None = None) -> None:
        super().__init__(config or TurbojetConfig(), make_inputs(0.0, 0.0, 0.0, 0.0))

    # --- lifecycle ----------------------------------------------------------------------------
    def trim(self, **kw: float) -> Trim:
        """Steady state (see :func:`plant.turbojet.steady.trim`) with this plant's parameters."""
        return trim(self.p, **kw)

    def reset(self, state: Trim | None = None) -> dict[str, float]:
        """Start from a trimmed steady state (default: SLS idle, CPR 1.6)."""
        st = state if state is not None else self.trim(cpr=1.6)
        self._restart(st.x)
        self.inputs["fuel_cmd_kg_s"] = st.fuel_cmd_kg_s
        self.inputs["altitude_m"] = st.altitude_m
        self.inputs["mach"] = st.mach
        self.inputs["pump_const"] = 1.0 if st.pump_const else 0.0
        if st.dt_isa_k:
            self.inputs["t_amb_c"] = m.isa(st.altitude_m, st.dt_isa_k)[0] - 273.15
        return self._started()

    def _apply(self) -> None:
        i = self.inputs
        alt = i["altitude_m"]
        dt_isa = 0.0
        if not math.isnan(i["t_amb_c"]):
            dt_isa = i["t_amb_c"] + 273.15 - m.isa(alt, 0.0)[0]
        self.u[:] = make_inputs(
            i["fuel_cmd_kg_s"],
            alt,
            i["mach"],
            dt_isa,
            fuel_ext=i["fuel_kg_s"],
            pump_const=i["pump_const"] > 0.5,
        )
