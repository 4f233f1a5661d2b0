"""The car diesel (``pc-2.0``, ``hd-12.7``) behind the family interface.

:class:`DieselPlant` adapts :class:`plant.executive.Plant` (unchanged) to
:class:`plant.family.PlantModel`. The server and the bench keep using the full
:class:`~plant.executive.Plant` API (``set_inputs`` with dyno modes and overrides), reachable
as :attr:`DieselPlant.plant`.

Inputs (``set``): the bench demands of :meth:`Plant.set_inputs` by name -
``torque_demand_nm``, ``pedal_demand_pct``, ``vehicle_speed_demand_kmh``, ``dyno_mode`` (enumeration
off / speed / torque / vehicle), ``dyno_speed_rpm`` and ``dyno_torque_nm`` (the dyno value;
each also selects its dyno mode), ``engine_speed_rpm`` / ``engine_torque_nm`` (``part="vehicle"``
coupling), ``override_<factor>`` (an ECU override, e.g. ``override_soi_deg``) and
``overrides_enabled`` (0 releases every override). Outputs: :meth:`Plant.measured`'s
channels. Parameters (``reset``): ``seed``, ``noise`` (0/1) and ``engine_running`` (1: settled
at idle, 0: stopped).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from plant import signals
from plant.errors import SignalError
from plant.family import PlantModel, PlantSignal, SetReport

DYNO_MODES = ("off", "speed", "torque", "vehicle")
_DEMANDS = ("torque_demand_nm", "vehicle_speed_demand_kmh")
_COUPLING = ("engine_speed_rpm", "engine_torque_nm")


class DieselPlant(PlantModel):
    """Engine + ECU + driveline + vehicle + driver (the car diesel) as a :class:`PlantModel`.

    Parameters
    ----------
    name : str
        ``"pc-2.0"`` or ``"hd-12.7"``.
    **options
        Passed to :class:`plant.executive.Plant` (``part``, ``calibration``, ``seed``,
        ``method``, ``dt_s``, ``ecu_period_s``, ``noise``); or ``plant=`` an existing
        :class:`~plant.executive.Plant` to wrap.
    """

    def __init__(self, name: str = "pc-2.0", *, plant: Any = None, **options: Any) -> None:
        if plant is None:
            from plant.executive import Plant

            plant = Plant(name, **options)
        self.plant = plant
        self.name = plant.model
        self.description = {
            "pc-2.0": "2.0 l passenger-car diesel + driveline + ECU",
            "hd-12.7": "12.7 l heavy-duty diesel (Wahlstrom & Eriksson) + driveline + ECU",
        }.get(self.name, self.name)
        self._signals = self._make_signals()
        self._inputs: dict[str, float] = {}

    # -- model description --------------------------------------------------------------
    def _make_signals(self) -> tuple[PlantSignal, ...]:
        p = self.plant
        t_max, n_max = p.max_torque_nm, p.max_speed_rpm
        sig_n, sig_t = signals.BY_NAME["speed_rpm"], signals.BY_NAME["torque_nm"]
        ins = [
            PlantSignal("torque_demand_nm", "Nm", 0.0, t_max, "input", "Engine torque demand"),
            PlantSignal("pedal_demand_pct", "%", 0.0, 100.0, "input", "Accelerator pedal demand"),
            PlantSignal(
                "vehicle_speed_demand_kmh", "km/h", 0.0, 250.0, "input", "Driver's target speed"
            ),
            PlantSignal(
                "dyno_mode", "-", 0.0, 3.0, "input", "Dyno control mode", 0.0, DYNO_MODES, 1.0
            ),
            PlantSignal("dyno_speed_rpm", "rpm", 0.0, n_max, "input", "Dyno speed set-point"),
            PlantSignal(
                "dyno_torque_nm", "Nm", -1.5 * t_max, 1.5 * t_max, "input", "Dyno load torque"
            ),
            PlantSignal(
                "engine_speed_rpm", "rpm", 0.0, sig_n.high, "input", "Coupling: engine speed"
            ),
            PlantSignal(
                "engine_torque_nm", "Nm", sig_t.low, sig_t.high, "input", "Coupling: engine torque"
            ),
        ]
        for f, (lo, hi) in p.limits.items():
            desc = f"ECU override: {signals.BY_NAME[f].description}"
            ins.append(PlantSignal(f"override_{f}", signals.unit(f), lo, hi, "input", desc))
        ins.append(
            PlantSignal(
                "overrides_enabled",
                "-",
                0.0,
                1.0,
                "input",
                "0 releases every override",
                1.0,
                resolution=1.0,
            )
        )
        outs = []
        for ch in p.channels:
            s = signals.BY_NAME[ch]
            outs.append(
                PlantSignal(
                    ch, s.unit, s.low, s.high, "output", s.description, resolution=s.resolution
                )
            )
        pars = [
            PlantSignal(
                "seed", "-", 0.0, 2.0**31 - 1, "parameter", "Noise seed", 0.0, resolution=1.0
            ),
            PlantSignal(
                "noise", "-", 0.0, 1.0, "parameter", "Measurement noise on (1)", 1.0, resolution=1.0
            ),
            PlantSignal(
                "engine_running",
                "-",
                0.0,
                1.0,
                "parameter",
                "1: reset to idle, 0: stopped",
                1.0,
                resolution=1.0,
            ),
        ]
        return (*ins, *outs, *pars)

    def signals(self) -> tuple[PlantSignal, ...]:
        return self._signals

    @property
    def model_rate_hz(self) -> float:
        return 1.0 / self.plant.dt_s

    @property
    def control_rate_hz(self) -> float:
        return 1.0 / self.plant.ecu_period_s

    # -- lifecycle ------------------------------------------------------------------------
    def reset(self, **params: float) -> None:
        vals, _ = self.validate_inputs(params, "parameter")
        if "seed" in vals:
            self.plant.seed = int(vals["seed"])
        if "noise" in vals:
            self.plant.noise = bool(vals["noise"] >= 0.5)
        running = vals.get("engine_running", 1.0) >= 0.5
        self.plant.reset("idle" if running else "off")
        self._inputs = {}

    def step(self, dt_s: float) -> None:
        n = self.base_steps(dt_s)
        if n:
            self.plant.advance(n)

    @property
    def time_s(self) -> float:
        return self.plant.time_s

    def get(self, names: Iterable[str] | None = None) -> dict[str, float]:
        meas = self.plant.measured()
        if names is None:
            return {k: v for k, v in meas.items() if k != "time_s"}
        out: dict[str, float] = {}
        for name in names:
            sig = self.signal(name)
            if sig.causality == "output":
                out[name] = meas[name]
            elif sig.causality == "input":
                out[name] = self._inputs.get(name, self._input_default(name))
            else:
                out[name] = self._parameter(name)
        return out

    def _input_default(self, name: str) -> float:
        if name == "dyno_mode":
            return float(DYNO_MODES.index(self.plant.dyno_mode))
        if name == "overrides_enabled":
            return 1.0
        sig = self.signal(name)
        return sig.start if sig.start is not None else 0.0

    def _parameter(self, name: str) -> float:
        if name == "seed":
            return float(self.plant.seed)
        if name == "noise":
            return float(self.plant.noise)
        return 1.0 if self.plant.speed_rpm > 1.0 else 0.0

    def set(self, values: Mapping[str, float | str]) -> SetReport:
        vals, clamped = self.validate_inputs(values, "input")
        if "dyno_speed_rpm" in vals and "dyno_torque_nm" in vals:
            raise SignalError(
                "dyno_speed_rpm and dyno_torque_nm select different dyno modes; give one",
                signal="dyno_torque_nm",
            )
        kw: dict[str, Any] = {k: vals[k] for k in (*_DEMANDS, *_COUPLING) if k in vals}
        if "pedal_demand_pct" in vals:
            kw["pedal_pct"] = vals["pedal_demand_pct"]
        if "dyno_mode" in vals:
            kw["dyno_mode"] = DYNO_MODES[int(vals["dyno_mode"])]
        if "dyno_speed_rpm" in vals:
            kw["dyno_mode"], kw["dyno_value"] = "speed", vals["dyno_speed_rpm"]
        if "dyno_torque_nm" in vals:
            kw["dyno_mode"] = kw.get("dyno_mode") if kw.get("dyno_mode") == "vehicle" else "torque"
            kw["dyno_value"] = vals["dyno_torque_nm"]
        ovr = {k[len("override_") :]: v for k, v in vals.items() if k.startswith("override_")}
        if ovr:
            kw["overrides"] = ovr
        if vals.get("overrides_enabled", 1.0) < 0.5:
            kw["clear_overrides"] = True
        result = self.plant.set_inputs(**kw)
        report = SetReport(clamped=clamped, ignored=self._ignored(result.get("ignored", []), vals))
        for name, v in vals.items():
            if name not in report.ignored:
                self._inputs[name] = v
        return report

    @staticmethod
    def _ignored(plant_ignored: Iterable[str], vals: Mapping[str, float]) -> list[str]:
        """Plant.set_inputs' names of ignored inputs, as this interface's input names."""
        out: list[str] = []
        for name in plant_ignored:
            if name == "dyno_value":
                out += [n for n in ("dyno_speed_rpm", "dyno_torque_nm") if n in vals]
            elif name == "overrides":
                out += [n for n in vals if n.startswith("override_")]
            elif name == "pedal_pct":
                out.append("pedal_demand_pct")
            elif name == "dyno_mode":
                out += [n for n in ("dyno_mode",) if n in vals]
            else:
                out.append(name)
        return list(dict.fromkeys(out))

    # -- safe state -------------------------------------------------------------------------
    def safe_state(self) -> None:
        self.plant.enter_safe_state()

    def clear_safe_state(self) -> None:
        self.plant.clear_safe_state()

    @property
    def safe(self) -> bool:
        return self.plant.safe

    # -- optional ---------------------------------------------------------------------------
    def steady_state(self, inputs: Mapping[str, float]) -> dict[str, float]:
        """:func:`plant.models.steady.steady_state` of this model (``speed_rpm`` and
        ``torque_nm`` or ``fuel_mg``, optional factors ``soi_deg`` ... ``vgt_pct``)."""
        from plant.models.steady import steady_state

        allowed = ("speed_rpm", "torque_nm", "fuel_mg", *signals.FACTORS)
        signals.check_values(inputs, allowed=allowed)
        return steady_state(self.name, **{k: float(v) for k, v in inputs.items()})

    def snapshot(self) -> Any:
        return (self.plant.snapshot(), dict(self._inputs))

    def restore(self, state: Any) -> None:
        snap, inputs = state
        self.plant.reset(snap)
        self._inputs = dict(inputs)


def make(name: str, **options: Any) -> DieselPlant:
    """Registry factory of ``pc-2.0`` and ``hd-12.7``."""
    return DieselPlant(name, **options)
