"""The turbojet (engine + FCU + min-max ECU) behind :class:`plant.family.PlantModel`.

Registered as ``turbojet``. The engine and FCU integrate at the fixed RK4 step (1 ms; the
factory option ``paper_step=True`` gives the paper's 56 ms with enlarged volumes); the ECU
ticks every ``ecu_period_ms`` (56). With the parameter ``ecu_internal=0`` the ECU is bypassed
and ``ext_fuel_cmd_kg_s`` drives the FCU servo: the served engine of the HIL rig, whose ECU is
a separate process. ``ext_fuel_kg_s`` >= 0 replaces the modelled FCU by a measured flow.

Safe state (the server's watchdog): the power lever to idle with the internal ECU in charge,
so the limit loops still protect the engine while it decelerates.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from plant.errors import ConfigError, SignalError
from plant.family import PlantSignal
from plant.turbine_common import TurbineFamilyModel, output_signals
from plant.turbojet import model as m
from plant.turbojet.ecu import LOOP_NAMES, TurbojetEcu, TurbojetEcuSettings
from plant.turbojet.plant import OUTPUT_UNITS, TurbojetConfig, TurbojetPlant

_OUT_RANGE: dict[str, tuple[float, float]] = {
    "n_rpm": (0.0, 36000.0),
    "n_pct": (0.0, 120.0),
    "ndot_pct_s": (-100.0, 100.0),
    "cpr": (0.0, 6.0),
    "p2_bar": (0.0, 2.0),
    "t2_c": (-80.0, 80.0),
    "p3_bar": (0.0, 8.0),
    "t3_c": (-80.0, 400.0),
    "tit_c": (-80.0, 1500.0),
    "p_noz_bar": (0.0, 4.0),
    "t_noz_c": (-80.0, 1300.0),
    "airflow_kg_s": (0.0, 8.0),
    "thrust_kn": (-5.0, 6.0),
    "thrust_gross_kn": (0.0, 6.0),
    "surge_flag": (0.0, 1.0),
    "fuel_kg_s": (0.0, 0.3),
    "pump_rpm_cmd": (0.0, 9000.0),
    "pump_rpm": (0.0, 9000.0),
    "servo_cmd_pct": (0.0, 100.0),
    "servo_pct": (0.0, 100.0),
    "p_amb_bar": (0.0, 1.2),
    "t_amb_c": (-80.0, 60.0),
}


class TurbojetModel(TurbineFamilyModel):
    """Turbojet engine + FCU + ECU as a family plant.

    Parameters
    ----------
    name : str
        Registry name (``"turbojet"``).
    ecu_period_ms : int
        ECU period, whole milliseconds (default 56, the paper's).
    paper_step : bool
        Integrate at the ECU period with the volumes x 60 (reference §3).
    tau_servo_s : float
        FCU servo lag (0.05 s; the reference's emulated HIL uses 0.08 s).
    ecu : dict, optional
        :class:`TurbojetEcuSettings` overrides (gains, schedules).
    """

    description = "single-spool turbojet + FCU + min-max ECU (Montazeri-Gh 2012)"
    SAFE_LOCKED = ("pla_deg", "ext_fuel_cmd_kg_s")

    def __init__(
        self,
        name: str = "turbojet",
        *,
        ecu_period_ms: int = 56,
        paper_step: bool = False,
        tau_servo_s: float = 0.05,
        ecu: Mapping[str, Any] | None = None,
    ) -> None:
        self.name = name
        if int(ecu_period_ms) != ecu_period_ms or not 1 <= ecu_period_ms <= 1000:
            raise ConfigError(
                f"turbojet: ecu_period_ms must be a whole number 1..1000, got {ecu_period_ms}",
                key="ecu_period_ms",
            )
        if paper_step and ecu_period_ms != 56:
            raise ConfigError("turbojet: paper_step needs the 56 ms ECU period", key="paper_step")
        self.engine = TurbojetPlant(TurbojetConfig(paper_step=paper_step, tau_servo_s=tau_servo_s))
        self.ecu_settings = TurbojetEcuSettings(period_s=ecu_period_ms / 1000.0, **dict(ecu or {}))
        self._rate = 1.0 / self.engine.config.h
        self._per = round(ecu_period_ms / 1000.0 * self._rate)
        self.ecu = TurbojetEcu(self.ecu_settings)
        self._finish_init()

    def _make_signals(self) -> tuple[PlantSignal, ...]:
        i = [
            PlantSignal("pla_deg", "deg", 0.0, 70.0, "input", "Power lever angle", 0.0),
            PlantSignal("altitude_m", "m", -500.0, 11000.0, "input", "Flight altitude", 0.0),
            PlantSignal("mach", "-", 0.0, 0.95, "input", "Flight Mach number", 0.0),
            PlantSignal("dt_isa_k", "K", -40.0, 40.0, "input", "ISA temperature deviation", 0.0),
            PlantSignal(
                "ext_fuel_cmd_kg_s", "kg/s", 0.0, 0.16, "input", "External ECU fuel command", 0.0
            ),
            PlantSignal(
                "ext_fuel_kg_s", "kg/s", -1.0, 0.3, "input", "Measured external FCU flow", -1.0
            ),
            PlantSignal(
                "pump_const", "-", 0.0, 1.0, "input", "Pump drive", 0.0, ("emulated", "constant")
            ),
        ]
        o = output_signals(m.OUTPUTS, OUTPUT_UNITS, _OUT_RANGE)
        o += [
            PlantSignal("fuel_cmd_kg_s", "kg/s", 0.0, 0.16, "output", "Fuel command to the FCU"),
            PlantSignal("cpr_dem", "-", 0.0, 6.0, "output", "CPR demand of the power lever"),
            PlantSignal(
                "active_loop", "-", 0.0, 3.0, "output", "Min-max winner", values=LOOP_NAMES
            ),
            PlantSignal("ecu_period_ms", "ms", 1.0, 1000.0, "output", "ECU period"),
        ]
        p = [
            PlantSignal("ecu_internal", "-", 0.0, 1.0, "parameter", "ECU in the plant", 1.0),
            PlantSignal("pla0_deg", "deg", 0.0, 70.0, "parameter", "Trim: power lever", 0.0),
            PlantSignal("altitude0_m", "m", -500.0, 11000.0, "parameter", "Trim: altitude", 0.0),
            PlantSignal("mach0", "-", 0.0, 0.95, "parameter", "Trim: Mach", 0.0),
        ]
        return tuple(i + o + p)

    # -- lifecycle ---------------------------------------------------------------------------
    def reset(self, **params: float) -> None:
        pr = self._set_params(params)
        st = self.engine.trim(
            cpr=self.ecu.demand(pr["pla0_deg"]), altitude_m=pr["altitude0_m"], mach=pr["mach0"]
        )
        y = self.engine.reset(st)
        self.ecu = TurbojetEcu(self.ecu_settings)
        self.ecu.reset(st.fuel_cmd_kg_s, y["n_rpm"], y["cpr"], pr["pla0_deg"])
        self._inputs = {s.name: float(s.start or 0.0) for s in self.inputs()}
        self._inputs.update(
            pla_deg=pr["pla0_deg"],
            altitude_m=pr["altitude0_m"],
            mach=pr["mach0"],
            ext_fuel_cmd_kg_s=st.fuel_cmd_kg_s,
        )
        self._cmd = st.fuel_cmd_kg_s
        self._restarted()

    def _push(self) -> None:
        i = self._inputs
        self.engine.set_inputs(
            {
                "fuel_cmd_kg_s": self._cmd,
                "altitude_m": i["altitude_m"],
                "mach": i["mach"],
                "fuel_kg_s": i["ext_fuel_kg_s"],
                "pump_const": i["pump_const"],
                "t_amb_c": m.isa(i["altitude_m"], i["dt_isa_k"])[0] - 273.15,
            }
        )

    def _control(self, y: dict[str, float]) -> float:
        pla = 0.0 if self._safe else self._inputs["pla_deg"]
        return self.ecu.tick(y["n_rpm"], y["cpr"], pla)

    def _external_cmd(self) -> float:
        return self._inputs["ext_fuel_cmd_kg_s"]

    def _extra_outputs(self, y: dict[str, float]) -> None:
        y["fuel_cmd_kg_s"] = self._cmd
        y["cpr_dem"] = self.ecu.cpr_dem
        y["active_loop"] = float(self.ecu.active_loop)
        y["ecu_period_ms"] = self.ecu_settings.period_s * 1000.0

    def safe_state(self) -> None:
        self._safe = True
        self._inputs["pla_deg"] = 0.0

    def clear_safe_state(self) -> None:
        self._safe = False
        self._inputs["pla_deg"] = 0.0

    def steady_state(self, inputs: Mapping[str, float]) -> dict[str, float]:
        """Trimmed engine at a power lever (CPR demand) and flight condition."""
        bad = sorted(set(inputs) - {"pla_deg", "altitude_m", "mach"})
        if bad:
            raise SignalError(f"turbojet steady state takes pla_deg, altitude_m, mach; not {bad}")
        st = self.engine.trim(
            cpr=self.ecu.demand(float(inputs.get("pla_deg", 70.0))),
            altitude_m=float(inputs.get("altitude_m", 0.0)),
            mach=float(inputs.get("mach", 0.0)),
        )
        return dict(st.outputs)


def make(name: str = "turbojet", **options: Any) -> TurbojetModel:
    """Registry factory."""
    return TurbojetModel(name, **options)
