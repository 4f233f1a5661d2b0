"""The two-shaft gas turbine (engine + min-max controller) behind :class:`PlantModel`.

Registered as ``gt-2shaft``. Gas path, spools, fuel valve and VIGV actuator integrate at the
fixed 1 ms RK4 step; the controller ticks every ``sampling_ms`` (53, 75 or 102 in the paper).
With the parameter ``ecu_internal=0`` the controller is bypassed and ``ext_fuel_cmd_kg_s`` /
``ext_vigv_cmd_deg`` drive the actuators: the served engine of the HIL rig. ``io_delay_ticks``
(0 or 1) delays the internal controller's commands by whole ticks (the reference's HIL
emulation).

Safe state (the server's watchdog): load shed to zero with the internal controller in charge
(the governor holds the power turbine at its reference on minimum fuel).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from plant.errors import ConfigError, SignalError
from plant.family import PlantSignal
from plant.gasturbine import model as m
from plant.gasturbine.controller import LOOP_NAMES, GtController, GtControllerSettings
from plant.gasturbine.plant import OUTPUT_UNITS, GasTurbineConfig, GasTurbinePlant
from plant.turbine_common import TurbineFamilyModel, output_signals

_OUT_RANGE: dict[str, tuple[float, float]] = {
    "n_gg_rpm": (0.0, 12000.0),
    "n_pt_rpm": (0.0, 10000.0),
    "ndot_gg_pct_s": (-100.0, 100.0),
    "power_mw": (-5.0, 35.0),
    "fuel_kg_s": (0.0, 2.0),
    "vigv_deg": (-35.0, 0.0),
    "tit_c": (-50.0, 1500.0),
    "p2_bar": (0.0, 20.0),
    "t2_c": (-50.0, 600.0),
    "cpr": (0.0, 20.0),
    "p_cc_bar": (0.0, 20.0),
    "p_it_bar": (0.0, 8.0),
    "t_it_c": (-50.0, 1200.0),
    "egt_c": (-50.0, 900.0),
    "airflow_kg_s": (0.0, 120.0),
    "exhaust_kg_s": (0.0, 120.0),
    "far": (0.0, 0.1),
    "surge_flag": (0.0, 1.0),
    "eta_th_pct": (0.0, 60.0),
    "load_abs_mw": (0.0, 35.0),
}
_INPUT_KEYS = {
    "load_mw": "load_mw",
    "t_amb_c": "t_amb_c",
    "p_amb_bar": "p_amb_bar",
    "grid": "grid",
}


class GasTurbineModel(TurbineFamilyModel):
    """Two-shaft gas turbine + min-max controller as a family plant.

    Parameters
    ----------
    name : str
        Registry name (``"gt-2shaft"``).
    sampling_ms : int
        Controller sampling time, whole milliseconds (default 53).
    controller : dict, optional
        :class:`GtControllerSettings` overrides (gains, limits, droop).
    """

    description = "two-shaft industrial gas turbine, VIGV, min-max control (Montazeri-Gh 2018)"
    SAFE_LOCKED = ("load_mw", "ext_fuel_cmd_kg_s", "ext_vigv_cmd_deg")

    def __init__(
        self,
        name: str = "gt-2shaft",
        *,
        sampling_ms: int = 53,
        controller: Mapping[str, Any] | None = None,
    ) -> None:
        self.name = name
        if int(sampling_ms) != sampling_ms or not 5 <= sampling_ms <= 500:
            raise ConfigError(
                f"gt-2shaft: sampling_ms must be a whole number 5..500, got {sampling_ms}",
                key="sampling_ms",
            )
        self.engine = GasTurbinePlant(GasTurbineConfig())
        self.settings = GtControllerSettings(
            period_s=sampling_ms / 1000.0, **dict(controller or {})
        )
        self._rate = 1.0 / self.engine.config.h
        self._per = round(sampling_ms / 1000.0 * self._rate)
        self.ctl = GtController(self.settings)
        self._finish_init()

    def _make_signals(self) -> tuple[PlantSignal, ...]:
        i = [
            PlantSignal("load_mw", "MW", 0.0, 30.0, "input", "Load demand at rated PT speed"),
            PlantSignal("n_pt_ref_rpm", "rpm", 6000.0, 8500.0, "input", "PT speed reference", 7700),
            PlantSignal("t_amb_c", "degC", -40.0, 50.0, "input", "Ambient temperature", 15.0),
            PlantSignal("p_amb_bar", "bar", 0.7, 1.1, "input", "Ambient pressure", 1.01325),
            PlantSignal("grid", "-", 0.0, 1.0, "input", "Generator", 0.0, ("island", "grid")),
            PlantSignal("ext_fuel_cmd_kg_s", "kg/s", 0.0, 2.0, "input", "External fuel command"),
            PlantSignal("ext_vigv_cmd_deg", "deg", -35.0, 0.0, "input", "External VIGV command"),
            PlantSignal("gov_kp", "kg/s", 1.0, 150.0, "input", "PT governor gain", 40.0),
            PlantSignal("gov_ki", "kg/s2", 0.5, 120.0, "input", "PT governor integral gain", 30.0),
        ]
        o = output_signals(m.OUTPUTS, OUTPUT_UNITS, _OUT_RANGE)
        o += [
            PlantSignal("fuel_cmd_kg_s", "kg/s", 0.0, 2.0, "output", "Fuel command"),
            PlantSignal("vigv_cmd_deg", "deg", -35.0, 0.0, "output", "VIGV command"),
            PlantSignal(
                "active_loop", "-", 0.0, 5.0, "output", "Min-max winner", values=LOOP_NAMES
            ),
            PlantSignal("ecu_period_ms", "ms", 5.0, 500.0, "output", "Controller sampling time"),
        ]
        p = [
            PlantSignal("ecu_internal", "-", 0.0, 1.0, "parameter", "Controller in the plant", 1.0),
            PlantSignal("load0_mw", "MW", 1.5, 28.0, "parameter", "Trim: load", 12.385),
            PlantSignal("io_delay_ticks", "-", 0.0, 3.0, "parameter", "Command delay", 0.0),
        ]
        return tuple(i + o + p)

    def reset(self, **params: float) -> None:
        pr = self._set_params(params)
        st = self.engine.trim(pr["load0_mw"], n_pt_rpm=self.settings.n_pt_d_rpm)
        y = self.engine.reset(st)
        self.ctl = GtController(self.settings)
        self.ctl.reset(y["fuel_kg_s"], y["n_gg_rpm"], y["n_pt_rpm"])
        self._inputs = {s.name: float(s.start or 0.0) for s in self.inputs()}
        self._inputs.update(
            load_mw=st.load_mw,
            ext_fuel_cmd_kg_s=y["fuel_kg_s"],
            ext_vigv_cmd_deg=y["vigv_deg"],
            gov_kp=self.settings.kp,
            gov_ki=self.settings.ki,
        )
        self._cmd = (y["fuel_kg_s"], y["vigv_deg"])
        self._pending = [self._cmd] * round(pr["io_delay_ticks"])
        self._restarted()

    def _push(self) -> None:
        i = self._inputs
        vals = {k: i[v] for k, v in _INPUT_KEYS.items()}
        if self._safe:
            vals["load_mw"] = 0.0
        vals["fuel_cmd_kg_s"], vals["vigv_cmd_deg"] = self._cmd
        self.engine.set_inputs(vals)

    def _control(self, y: dict[str, float]) -> tuple[float, float]:
        rrv = self._inputs["n_pt_ref_rpm"] / self.settings.n_pt_d_rpm
        cmd = self.ctl.tick(y["n_gg_rpm"], y["n_pt_rpm"], rrv, self._inputs["t_amb_c"], y["tit_c"])
        if self._pending:
            self._pending.append(cmd)
            cmd = self._pending.pop(0)
        return cmd

    def _external_cmd(self) -> tuple[float, float]:
        return (self._inputs["ext_fuel_cmd_kg_s"], self._inputs["ext_vigv_cmd_deg"])

    def _extra_outputs(self, y: dict[str, float]) -> None:
        y["fuel_cmd_kg_s"], y["vigv_cmd_deg"] = self._cmd
        y["active_loop"] = float(self.ctl.active_loop)
        y["ecu_period_ms"] = self.settings.period_s * 1000.0

    def _inputs_changed(self, vals: Mapping[str, float]) -> None:
        if "gov_kp" in vals or "gov_ki" in vals:  # governor gains: a calibration input
            self.ctl.settings = self.ctl.settings.with_(
                kp=self._inputs["gov_kp"], ki=self._inputs["gov_ki"]
            )

    def safe_state(self) -> None:
        self._safe = True
        self._push()

    def clear_safe_state(self) -> None:
        self._safe = False
        self._inputs["load_mw"] = 0.0
        self._push()

    def steady_state(self, inputs: Mapping[str, float]) -> dict[str, float]:
        """Trimmed engine at a load (MW) and PT speed."""
        bad = sorted(set(inputs) - {"load_mw", "n_pt_ref_rpm", "t_amb_c", "p_amb_bar"})
        if bad:
            raise SignalError(f"gt-2shaft steady state takes load_mw, n_pt_ref_rpm; not {bad}")
        st = self.engine.trim(
            float(inputs.get("load_mw", 24.77)),
            n_pt_rpm=float(inputs.get("n_pt_ref_rpm", 7700.0)),
            t_amb_c=float(inputs.get("t_amb_c", 15.0)),
            p_amb_bar=float(inputs.get("p_amb_bar", 1.01325)),
        )
        return dict(st.outputs)


def make(name: str = "gt-2shaft", **options: Any) -> GasTurbineModel:
    """Registry factory."""
    return GasTurbineModel(name, **options)
