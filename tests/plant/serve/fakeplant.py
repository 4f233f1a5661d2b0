"""A small deterministic stand-in with the ``plant.executive.Plant`` API (test double).

Used by the server unit tests so they do not depend on the numerical plant: first-order
engine speed towards the dyno speed demand, torque towards the torque demand, fuel ramping to
zero in the safe state.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from plant.signals import FACTORS, check_values


class FakePlant:
    """Deterministic test double of ``plant.executive.Plant``."""

    def __init__(
        self,
        model: str = "pc-2.0",
        *,
        part: str = "both",
        seed: int = 0,
        dt_s: float = 1e-3,
        noise: bool = True,
        **_: Any,
    ) -> None:
        self.dt_s = dt_s
        self.part = part
        self.seed = seed
        self.noise = noise
        self.reset()

    def reset(self, state: Any = None) -> None:
        self.time_s = 0.0
        self.speed = 800.0
        self.torque = 0.0
        self.fuel_scale = 1.0
        self.safe = False
        self.ramp_s = 0.5
        self.inputs: dict[str, Any] = {
            "dyno_mode": "off",
            "dyno_value": 0.0,
            "torque_demand_nm": 0.0,
            "pedal_pct": 0.0,
        }
        self.overrides: dict[str, float] = {}
        self.calls: list[tuple[str, Any]] = []
        self._rng = np.random.default_rng(self.seed)
        self._k = 0

    def snapshot(self) -> Any:
        return (self.time_s, self.speed, self.torque)

    def set_inputs(self, **kw: Any) -> dict[str, list[str]]:
        self.calls.append(("set_inputs", kw))
        ov = kw.pop("overrides", None)
        clear = kw.pop("clear_overrides", False)
        if ov:
            check_values(ov, FACTORS)
            self.overrides.update(ov)
        if clear is True:
            self.overrides.clear()
        elif clear:
            for n in clear:
                self.overrides.pop(n, None)
        clamped = []
        for k, v in kw.items():
            if v is None:
                continue
            if k != "dyno_mode" and not math.isfinite(float(v)):
                raise ValueError(f"{k} not finite")
            if k == "torque_demand_nm" and v > 400:
                v = 400.0
                clamped.append("torque_nm")
            self.inputs[k] = v
        return {"clamped": clamped}

    def step(self, n: int = 1) -> dict[str, float]:
        for _ in range(n):
            self._k += 1
            self.time_s = self._k * self.dt_s
            target_t = 0.0 if self.safe else float(self.inputs.get("torque_demand_nm") or 0.0)
            if self.safe:
                self.fuel_scale = max(0.0, self.fuel_scale - self.dt_s / self.ramp_s)
            if self.inputs.get("dyno_mode") == "speed":
                target_n = float(self.inputs.get("dyno_value") or 800.0)
            else:
                target_n = 800.0 + 5.0 * target_t
            a = self.dt_s / 0.05
            self.speed += a * (target_n - self.speed)
            self.torque += a * (target_t * self.fuel_scale - self.torque)
        return self.measured()

    def truth(self) -> dict[str, float]:
        return {
            "time_s": self.time_s,
            "speed_rpm": self.speed,
            "torque_nm": self.torque,
            "fuel_mg": 10.0 * self.fuel_scale,
            "pedal_pct": float(self.inputs.get("pedal_pct") or 0.0),
            "power_kw": self.speed * self.torque / 9549.3,
        }

    def measured(self) -> dict[str, float]:
        t = self.truth()
        if self.noise:
            t["torque_nm"] += float(self._rng.normal(0.0, 0.1))
        return t

    def enter_safe_state(self, fuel_ramp_s: float = 0.5) -> None:
        self.calls.append(("enter_safe_state", fuel_ramp_s))
        self.safe = True
        self.ramp_s = fuel_ramp_s

    def clear_safe_state(self) -> None:
        self.calls.append(("clear_safe_state", None))
        self.safe = False
        self.fuel_scale = 1.0
