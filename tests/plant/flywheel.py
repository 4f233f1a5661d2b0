"""A second, small member of the plant family for the tests: a DC motor driving a flywheel.

Physics (explicit Euler at 1 kHz, controller at 100 Hz): armature current
``L di/dt = u - R i - k w``, speed ``J dw/dt = k i - b w - T_load``; a PI speed controller
sets the voltage from ``speed_demand_rpm`` (or ``voltage_v`` directly when the demand is
negative, i.e. open loop). Safe state: voltage 0 (the flywheel coasts down). Analytic steady
state: ``w = k u / (R b + k^2)`` for a voltage, used by :meth:`Flywheel.steady_state`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from plant.errors import SignalError
from plant.family import PlantModel, PlantSignal, SetReport

R, L, K, J, B = 1.0, 0.5e-3 * 10, 0.05, 2e-3, 1e-4  # ohm, H, V s/rad, kg m^2, N m s/rad
KP, KI = 0.02, 0.4  # V per rpm, V per rpm s
RPM = math.pi / 30.0


class Flywheel(PlantModel):
    """DC motor + flywheel + PI speed controller."""

    description = "DC motor with flywheel and PI speed control (test plant)"

    def __init__(self, name: str = "flywheel") -> None:
        self.name = name
        self._signals = (
            PlantSignal("speed_demand_rpm", "rpm", -1.0, 6000.0, "input", "Speed set-point"),
            PlantSignal("voltage_demand_v", "V", 0.0, 24.0, "input", "Open-loop voltage"),
            PlantSignal("load_torque_nm", "Nm", 0.0, 0.5, "input", "Load torque"),
            PlantSignal("speed_rpm", "rpm", -100.0, 6000.0, "output", "Flywheel speed"),
            PlantSignal("current_a", "A", -50.0, 50.0, "output", "Armature current"),
            PlantSignal("voltage_v", "V", 0.0, 24.0, "output", "Applied voltage"),
            PlantSignal("inertia_scale", "-", 0.5, 2.0, "parameter", "Inertia factor", 1.0),
        )
        self._inertia = 1.0
        self.reset()

    def signals(self) -> tuple[PlantSignal, ...]:
        return self._signals

    @property
    def model_rate_hz(self) -> float:
        return 1000.0

    @property
    def control_rate_hz(self) -> float:
        return 100.0

    def reset(self, **params: float) -> None:
        vals, _ = self.validate_inputs(params, "parameter")
        self._inertia = vals.get("inertia_scale", self._inertia)
        self._n = 0
        self._w = self._i = self._u = self._integ = 0.0
        self._in = {"speed_demand_rpm": 0.0, "voltage_demand_v": 0.0, "load_torque_nm": 0.0}
        self._safe = False

    @property
    def time_s(self) -> float:
        return self._n / 1000.0

    def _control(self) -> None:
        if self._safe:
            self._u, self._integ = 0.0, 0.0
            return
        demand = self._in["speed_demand_rpm"]
        if demand < 0:
            self._u = self._in["voltage_demand_v"]
            return
        err = demand - self._w / RPM
        u = KP * err + self._integ
        if 0.0 < u < 24.0:  # anti-windup: integrate only when not saturated
            self._integ += KI * err * 0.01
        self._u = min(max(u, 0.0), 24.0)

    def step(self, dt_s: float) -> None:
        for _ in range(self.base_steps(dt_s)):
            if self._n % 10 == 0:
                self._control()
            di = (self._u - R * self._i - K * self._w) / L
            dw = (K * self._i - B * self._w - self._in["load_torque_nm"]) / (J * self._inertia)
            self._i += 1e-3 * di
            self._w += 1e-3 * dw
            self._n += 1

    def get(self, names: Iterable[str] | None = None) -> dict[str, float]:
        out = {"speed_rpm": self._w / RPM, "current_a": self._i, "voltage_v": self._u}
        if names is None:
            return out
        res = {}
        for n in names:
            sig = self.signal(n)
            if sig.causality == "output":
                res[n] = out[n]
            elif sig.causality == "input":
                res[n] = self._in[n]
            else:
                res[n] = self._inertia
        return res

    def set(self, values: Mapping[str, float | str]) -> SetReport:
        vals, clamped = self.validate_inputs(values)
        if self._safe:
            return SetReport(clamped=clamped, ignored=sorted(vals))
        self._in.update(vals)
        return SetReport(clamped=clamped)

    def safe_state(self) -> None:
        self._safe = True

    def clear_safe_state(self) -> None:
        if self._safe:
            self._safe = False
            self._in.update(speed_demand_rpm=0.0, voltage_demand_v=0.0)

    @property
    def safe(self) -> bool:
        return self._safe

    def steady_state(self, inputs: Mapping[str, float]) -> dict[str, float]:
        if set(inputs) != {"voltage_demand_v"}:
            raise SignalError("flywheel steady state: give voltage_demand_v only")
        u = float(inputs["voltage_demand_v"])
        w = K * u / (R * B + K * K)
        return {"speed_rpm": w / RPM, "current_a": B * w / K, "voltage_v": u}

    def snapshot(self) -> Any:
        return (self._n, self._w, self._i, self._u, self._integ, dict(self._in), self._safe)

    def restore(self, state: Any) -> None:
        self._n, self._w, self._i, self._u, self._integ, inp, self._safe = state
        self._in = dict(inp)


def make(name: str, **options: Any) -> Flywheel:
    """Registry factory."""
    return Flywheel(name, **options)
