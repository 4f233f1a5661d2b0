"""Operating-point control: dyno speed, torque held in closed loop, ramped factor overrides.

The bench runs the engine in n-alpha: the dyno holds ``speed_rpm`` and the bench commands the
engine's torque demand. Two hold modes (campaign ``[bench] hold``):

``torque``
    the torque demand is trimmed by an integral controller until the measured torque is within
    ``torque_tol_nm`` of the operating point's torque (the factors change the efficiency, so
    the demand needed for a given brake torque changes with them);
``fuel``
    a fixed fuel quantity: once the operating point is reached at the nominal setting the
    torque trim stops and the fuel in force then (measured ``fuel_mg``) is held as an ECU
    override, so the factors vary at constant fuel and torque becomes a response. If
    ``fuel_mg`` is itself a factor it is applied directly and never trimmed.

Every commanded value (speed, torque demand, factor overrides) goes through a rate limiter
(:class:`Ramp`): set-points move at their ramp rate, never as jumps. The controller is pure
(fed sim time and measured values, returns the set-points to send).
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from plant.errors import ConfigError
from plant.signals import FACTORS, get

log = logging.getLogger(__name__)

#: Default ramp rates (units per second of sim time).
DEFAULT_RAMPS: Mapping[str, float] = {
    "speed_rpm": 1000.0,
    "torque_nm": 250.0,
    "fuel_mg": 25.0,
    "soi_deg": 10.0,
    "rail_bar": 1000.0,
    "egr_pct": 50.0,
    "vgt_pct": 50.0,
    "pedal_pct": 100.0,
}


class Ramp:
    """Rate-limited set-point: the output moves toward the target at ``rate`` per second.

    Parameters
    ----------
    rate : float
        Largest change per second (> 0).
    value : float, optional
        Initial output (None: the first target is taken as it is).
    """

    def __init__(self, rate: float, value: float | None = None) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"ramp rate must be a positive number, got {rate!r}")
        self.rate = float(rate)
        self.value = value
        self.target = value

    def set_target(self, target: float) -> None:
        """Move toward ``target`` from now on."""
        if not math.isfinite(target):
            raise ConfigError(f"ramp target must be finite, got {target!r}")
        self.target = float(target)
        if self.value is None:
            self.value = self.target

    def jump(self, value: float) -> None:
        """Set output and target at once (initialisation from a measured value only)."""
        self.value = self.target = float(value)

    def advance(self, dt: float) -> float | None:
        """Advance by ``dt`` seconds; returns the output."""
        if self.value is None or self.target is None:
            return self.value
        step = self.rate * max(dt, 0.0)
        diff = self.target - self.value
        self.value = self.target if abs(diff) <= step else self.value + math.copysign(step, diff)
        return self.value

    @property
    def done(self) -> bool:
        """True when the output has reached the target."""
        return self.value is None or self.value == self.target


@dataclass
class HoldSettings:
    """Operating-point control settings (from the campaign's ``[bench]``).

    Attributes
    ----------
    hold : {"torque", "fuel"}
    torque_tol_nm : float
        Torque tolerance of the torque hold.
    trim_gain_per_s : float
        Integral gain of the torque trim (demand change per second per Nm of error).
    trim_limit_nm : float
        Largest trim (demand minus target) allowed; at most ``trim_limit_frac`` of the target
        torque plus 10 Nm (anti-windup, e.g. while the engine leaves its safe state).
    trim_limit_frac : float
        See ``trim_limit_nm``.
    ramps : mapping
        Ramp rate per commanded name (speed_rpm, torque_nm, factors).
    """

    hold: Literal["torque", "fuel"] = "torque"
    torque_tol_nm: float = 2.0
    trim_gain_per_s: float = 1.5
    trim_limit_nm: float = 150.0
    trim_limit_frac: float = 0.35
    ramps: Mapping[str, float] | None = None

    def rate(self, name: str) -> float:
        """Ramp rate of ``name``."""
        if self.ramps and name in self.ramps:
            return float(self.ramps[name])
        return float(DEFAULT_RAMPS.get(name, 50.0))


class OperatingPointController:
    """Closed-loop operating-point control with ramped set-points.

    Parameters
    ----------
    factors : sequence of str
        The campaign's factor names (ECU overrides).
    settings : HoldSettings
        Hold mode, tolerance, gains and ramps.

    Notes
    -----
    Call :meth:`set_operating_point` and :meth:`set_factors` to change targets, then
    :meth:`update` with every measured sample; it returns the keyword arguments for
    ``PlantClient.set`` (``dyno_mode``, ``dyno_value``, ``torque_demand_nm``, ``overrides``).
    """

    def __init__(self, factors: list[str] | tuple[str, ...], settings: HoldSettings) -> None:
        for f in factors:
            if f not in FACTORS:
                raise ConfigError(
                    f"factor {f!r} cannot be overridden in the ECU; valid: {', '.join(FACTORS)}",
                    key=f,
                )
        self.factors = list(factors)
        self.settings = settings
        self.speed = Ramp(settings.rate("speed_rpm"))
        self.torque = Ramp(settings.rate("torque_nm"))
        self.ramps: dict[str, Ramp] = {f: Ramp(settings.rate(f)) for f in self.factors}
        self.fuel_ramp = Ramp(settings.rate("fuel_mg"))
        self.trim = 0.0
        self._trim_safe = 0.0
        #: sim time since which the torque trim is at its limit with the torque off target
        self.saturated_since: float | None = None
        self.trimming = settings.hold == "torque" and "fuel_mg" not in self.factors
        self.fuel_hold: float | None = None
        self._t: float | None = None
        self.torque_target: float | None = None

    # ------------------------------------------------------------------ targets
    def initialise(self, values: Mapping[str, float]) -> None:
        """Start the ramps from the measured state (speed, torque, actuator positions)."""
        self.speed.jump(float(values.get("speed_rpm", 0.0)))
        self.torque.jump(float(values.get("torque_nm", 0.0)))
        self.release_overrides()
        self._t = None

    def release_overrides(self) -> None:
        """Stop overriding: the ECU's own maps are in force (send ``clear_overrides``)."""
        for r in self.ramps.values():
            r.value = r.target = None

    def adopt_base(self, base: Mapping[str, float]) -> None:
        """Start overriding at ``base`` (the ECU's own values measured at this operating
        point), so that taking over the factors is no jump."""
        for f, r in self.ramps.items():
            if f in base and math.isfinite(base[f]):
                r.jump(float(base[f]))

    def set_operating_point(self, speed_rpm: float, torque_nm: float) -> None:
        """New operating point: ramp speed and the torque demand to it."""
        get("speed_rpm").clamp(speed_rpm)
        self.speed.set_target(float(speed_rpm))
        self.torque_target = float(torque_nm)
        self.trim = self._trim_safe = 0.0
        self.torque.set_target(float(torque_nm))
        self.trimming = self.settings.hold == "torque" and "fuel_mg" not in self.factors
        if self.settings.hold == "fuel" and "fuel_mg" not in self.factors:
            # re-find the fuel for this operating point at its nominal setting
            self.release_fuel()

    def set_factors(self, setting: Mapping[str, float]) -> None:
        """Ramp the factor overrides to ``setting`` (factor name -> value)."""
        for f, v in setting.items():
            if f not in self.ramps:
                raise ConfigError(
                    f"{f!r} is not a factor of this campaign; factors: {', '.join(self.factors)}",
                    key=f,
                )
            self.ramps[f].set_target(float(v))
        self.saturated_since = None  # a new setting: the torque hold gets a fresh chance

    def mark_safe(self) -> None:
        """Remember the torque trim of the setting just confirmed safe."""
        self._trim_safe = self.trim

    def restore_safe_trim(self) -> None:
        """Put the torque trim back to its value at the last safe setting (anti-windup when
        stepping back from a setting where the torque could not be held)."""
        self.trim = self._trim_safe
        if self.torque_target is not None:
            self.torque.set_target(self.torque_target + self.trim)
        self.saturated_since = None

    def clear_saturation(self) -> None:
        """Forget that the torque trim was at its limit (a new setting or a recovered one)."""
        self.saturated_since = None

    def saturated_for(self, t: float) -> float:
        """How long (sim seconds, up to ``t``) the torque trim has been at its limit with the
        torque off target (0 when it is not)."""
        return 0.0 if self.saturated_since is None else t - self.saturated_since

    def hold_violation(self, values: Mapping[str, float]) -> tuple[str, float, float]:
        """The torque hold as a limit reading: ``(side, value, threshold)`` - the side of
        the target the torque is on, the measured torque and the edge of the tolerance band
        it is beyond."""
        target = float(self.torque_target or 0.0)
        err = self.torque_error(values)
        return (
            "low" if err < 0 else "high",
            float(values.get("torque_nm", math.nan)),
            target - math.copysign(self.settings.torque_tol_nm, -err),
        )

    @contextlib.contextmanager
    def quick_torque(self, factor: float) -> Iterator[None]:
        """Within the block the torque demand ramps ``factor`` times faster (the way to a
        safe operating point)."""
        rate = self.torque.rate
        self.torque.rate = rate * float(factor)
        try:
            yield
        finally:
            self.torque.rate = rate

    def hold_fuel(self, fuel_mg: float) -> None:
        """Fuel hold: stop the torque trim and hold ``fuel_mg`` as an override."""
        self.fuel_hold = float(fuel_mg)
        self.fuel_ramp.jump(self.fuel_hold)
        self.trimming = False

    def release_fuel(self) -> None:
        """Leave the fuel hold (the torque trim takes over again)."""
        self.fuel_hold = None
        self.trimming = "fuel_mg" not in self.factors

    # ------------------------------------------------------------------ state
    @property
    def applied(self) -> dict[str, float]:
        """The factor overrides currently commanded."""
        return {f: float(r.value) for f, r in self.ramps.items() if r.value is not None}

    @property
    def factors_done(self) -> bool:
        """True when every factor ramp reached its target."""
        return all(r.done for r in self.ramps.values())

    @property
    def op_done(self) -> bool:
        """True when the speed ramp reached its target."""
        return self.speed.done

    def torque_error(self, values: Mapping[str, float]) -> float:
        """Measured minus target torque (NaN without a target)."""
        if self.torque_target is None:
            return math.nan
        return float(values.get("torque_nm", math.nan)) - self.torque_target

    def torque_ok(self, values: Mapping[str, float]) -> str | None:
        """None when the torque hold is satisfied, else why not (for the steady gate)."""
        if not self.trimming:
            return None
        err = self.torque_error(values)
        if math.isfinite(err) and abs(err) <= self.settings.torque_tol_nm:
            return None
        return f"torque {err:+.2f} Nm off target (tolerance {self.settings.torque_tol_nm})"

    # ------------------------------------------------------------------ loop
    def update(self, t: float, values: Mapping[str, float]) -> dict[str, Any]:
        """Advance ramps and the torque trim to sim time ``t``; returns set-point keywords."""
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        self.speed.advance(dt)
        if self.trimming and self.torque_target is not None and self.speed.done:
            err = self.torque_target - float(values.get("torque_nm", self.torque_target))
            if math.isfinite(err):
                lim = min(
                    self.settings.trim_limit_nm,
                    10.0 + self.settings.trim_limit_frac * abs(self.torque_target),
                )
                self.trim = min(
                    lim, max(-lim, self.trim + self.settings.trim_gain_per_s * err * dt)
                )
                self.torque.set_target(self.torque_target + self.trim)
                if abs(self.trim) >= lim - 1e-9 and abs(err) > self.settings.torque_tol_nm:
                    if self.saturated_since is None:
                        self.saturated_since = t
                else:
                    self.saturated_since = None
        else:
            self.saturated_since = None
        self.torque.advance(dt)
        for r in self.ramps.values():
            r.advance(dt)
        overrides = self.applied
        if self.fuel_hold is not None and "fuel_mg" not in self.factors:
            overrides["fuel_mg"] = self.fuel_hold
        out: dict[str, Any] = {"dyno_mode": "speed"}
        if self.speed.value is not None:
            out["dyno_value"] = float(self.speed.value)
        if self.torque.value is not None:
            out["torque_demand_nm"] = float(self.torque.value)
        if overrides:
            out["overrides"] = overrides
        return out

    def safe(self, speed_rpm: float, torque_nm: float) -> None:
        """Go to a safe operating point: overrides dropped, trim reset, ramps to the point."""
        self.release_overrides()
        self.fuel_hold = None
        self.trim = 0.0
        self.trimming = False
        self.torque_target = float(torque_nm)
        self.speed.set_target(float(speed_rpm))
        self.torque.set_target(float(torque_nm))
