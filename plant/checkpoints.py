"""Checkpoint figures of an experiment: a measured value against a band from a reference."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Checkpoint:
    """One figure: ``value`` must lie in ``[low, high]`` (``ref`` says where that comes from)."""

    name: str
    value: float
    low: float
    high: float
    unit: str = ""
    ref: str = ""

    @property
    def ok(self) -> bool:
        """The value lies in the band (NaN never does)."""
        return not math.isnan(self.value) and self.low <= self.value <= self.high

    def as_dict(self) -> dict[str, object]:
        """Plain dict for ``--json``."""

        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "name": self.name,
            "value": num(self.value),
            "low": num(self.low),
            "high": num(self.high),
            "unit": self.unit,
            "ok": self.ok,
            "ref": self.ref,
        }

    def line(self) -> str:
        """One line of a report."""
        band = f"[{self.low:.4g}, {self.high:.4g}]"
        mark = "ok  " if self.ok else "FAIL"
        return f"  {mark} {self.name:34s} {self.value:10.4g} {self.unit:6s} {band:22s} {self.ref}"


def near(name: str, value: float, target: float, tol: float, unit: str = "", ref: str = ""):
    """A checkpoint ``target +/- tol``."""
    return Checkpoint(name, float(value), target - tol, target + tol, unit, ref)


def within(name: str, value: float, low: float, high: float, unit: str = "", ref: str = ""):
    """A checkpoint ``[low, high]`` (use +/-inf for a one-sided bound)."""
    return Checkpoint(name, float(value), low, high, unit, ref)


@dataclass
class ScenarioResult:
    """Trace, figures, checkpoints and (HIL) link statistics of one scenario run."""

    scenario: str
    mode: str
    trace: dict[str, np.ndarray]
    figures: dict[str, float]
    checks: list[Checkpoint]
    stats: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Every checkpoint met."""
        return all(c.ok for c in self.checks)
