"""The turbojet as a plant: ``reset(state)`` / ``step(dt, inputs) -> outputs`` (no I/O).

Engine (five states) and FCU (servo, metering, pump-motor emulator) integrate together in the
compiled kernel at the fixed RK4 step (1 ms; ``paper_step`` = the paper's 56 ms with the
volumes x 60, reference §3). The ECU is a separate object (:mod:`plant.turbojet.ecu`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from plant.errors import ConfigError, SignalError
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


class TurbojetPlant:
    """Turbojet engine + FCU. Inputs by name (:data:`INPUTS`), outputs by name."""

    name = "turbojet"

    def __init__(self, config: TurbojetConfig | None = None) -> None:
        self.config = config or TurbojetConfig()
        if not 1e-5 <= self.config.h <= 0.1:
            raise ConfigError(f"turbojet step must be 0.01 .. 100 ms, got {self.config.h}")
        self.p = self.config.params()
        self.x = np.zeros(m.N_X)
        self.u = make_inputs(0.0, 0.0, 0.0, 0.0)
        self.y = np.zeros(m.N_Y)
        self.time_s = 0.0
        self.inputs: dict[str, float] = {k: v[3] for k, v in INPUTS.items()}
        self._carry = 0.0

    # --- lifecycle ----------------------------------------------------------------------------
    def trim(self, **kw: float) -> Trim:
        """Steady state (see :func:`plant.turbojet.steady.trim`) with this plant's parameters."""
        return trim(self.p, **kw)

    def reset(self, state: Trim | None = None) -> dict[str, float]:
        """Start from a trimmed steady state (default: SLS idle, CPR 1.6)."""
        st = state if state is not None else self.trim(cpr=1.6)
        self.x[:] = st.x
        self.time_s = 0.0
        self._carry = 0.0
        self.inputs = {k: v[3] for k, v in INPUTS.items()}
        self.inputs["fuel_cmd_kg_s"] = st.fuel_cmd_kg_s
        self.inputs["altitude_m"] = st.altitude_m
        self.inputs["mach"] = st.mach
        self.inputs["pump_const"] = 1.0 if st.pump_const else 0.0
        if st.dt_isa_k:
            self.inputs["t_amb_c"] = m.isa(st.altitude_m, st.dt_isa_k)[0] - 273.15
        self._apply()
        m.outputs(self.x, self.u, self.p, self.y)
        self.y[m.OUT_INDEX["ndot_pct_s"]] = 0.0
        return self.outputs()

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name (unknown names raise, values are clamped to their range)."""
        for k, v in values.items():
            if k not in INPUTS:
                raise SignalError(
                    f"turbojet has no input {k!r}; inputs: {', '.join(INPUTS)}", signal=k
                )
            v = float(v)
            if k == "t_amb_c" and math.isnan(v):
                self.inputs[k] = v
                continue
            if not math.isfinite(v):
                raise SignalError(f"turbojet input {k} must be finite, got {v}", signal=k)
            lo, hi = INPUTS[k][1], INPUTS[k][2]
            self.inputs[k] = min(max(v, lo), hi)
        self._apply()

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

    def step(self, dt: float, inputs: Mapping[str, float] | None = None) -> dict[str, float]:
        """Advance ``dt`` seconds (whole RK4 steps; a remainder carries over)."""
        if inputs:
            self.set_inputs(inputs)
        h = self.config.h
        total = dt + self._carry
        nsub = int(total / h + 1e-9)
        self._carry = total - nsub * h
        n0 = self.x[4]
        bad = m.advance(self.x, self.u, self.p, h, nsub)
        m.check_step_error(bad, self.time_s, h)
        self.time_s += nsub * h
        m.outputs(self.x, self.u, self.p, self.y)
        if nsub:
            self.y[m.OUT_INDEX["ndot_pct_s"]] = (
                100.0 * (self.x[4] - n0) / self.p[m.P_ND] / (nsub * h)
            )
        return self.outputs()

    def outputs(self) -> dict[str, float]:
        """Current outputs by name."""
        return dict(zip(m.OUTPUTS, self.y.tolist(), strict=True))
