"""Limit monitoring and the online limit search.

:class:`LimitMonitor` watches measured channels against warn / soft / hard levels, high and
low. A level trips only when the channel stays beyond it for the persistence time; it then
latches (logged with sim time and value) until reset explicitly, and a reset only succeeds once
the channel is back inside by the hysteresis band, so a noisy channel near a level does not
chatter.

:class:`ApproachSearch` is the online DoE screening of AVL CAMEO: a variation is approached
from the last safe setting in steps along the straight line to the target; a soft-limit
violation takes the setting back to the last safe one and the approach is repeated with
smaller steps; after a bounded number of violations the point is infeasible and the last safe
setting reached is its boundary. Both classes are pure (no I/O) and fed sim time.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Literal

from bench.settings import Level, LimitSpec, Side
from plant.errors import ConfigError

__all__ = [
    "LEVELS",
    "ApproachSearch",
    "Level",
    "LimitEvent",
    "LimitMonitor",
    "LimitSpec",
    "Side",
]

log = logging.getLogger(__name__)

LEVELS: tuple[Level, ...] = ("warn", "soft", "hard")
_RANK = {"warn": 1, "soft": 2, "hard": 3}


@dataclass(frozen=True, slots=True)
class LimitEvent:
    """A trip (or a reset) of a limit, as logged in the store."""

    time_s: float
    signal: str
    level: str
    side: str
    value: float
    threshold: float
    kind: Literal["trip", "reset"] = "trip"

    def as_dict(self) -> dict[str, object]:
        """Plain dict (for JSON and the store)."""
        return asdict(self)


class LimitMonitor:
    """Watch channels against limit levels with persistence, latching and hysteresis.

    Parameters
    ----------
    specs : sequence of LimitSpec
        The levels to watch.

    Attributes
    ----------
    events : list of LimitEvent
        Every trip and reset since construction or :meth:`clear_events`.
    """

    def __init__(self, specs: Sequence[LimitSpec]) -> None:
        for s in specs:
            if not math.isfinite(s.threshold):
                raise ConfigError(f"limit {s.key}: threshold must be finite", key=s.signal)
            if s.persistence_s < 0 or s.hysteresis < 0:
                raise ConfigError(
                    f"limit {s.key}: persistence and hysteresis must be >= 0", key=s.signal
                )
        self.specs = list(specs)
        self._since: list[float | None] = [None] * len(self.specs)
        self._latched: list[bool] = [False] * len(self.specs)
        self._last: dict[str, float] = {}
        self.events: list[LimitEvent] = []
        #: longest time (s) each spec stayed beyond its level, per spec key
        self.max_beyond_s: dict[str, float] = {s.key: 0.0 for s in self.specs}

    @property
    def signals(self) -> set[str]:
        """The watched signal names."""
        return {s.signal for s in self.specs}

    def update(self, t: float, values: Mapping[str, float]) -> list[LimitEvent]:
        """Check one sample; returns the levels that tripped with it (newly latched)."""
        new: list[LimitEvent] = []
        for i, spec in enumerate(self.specs):
            v = values.get(spec.signal)
            if v is None or not math.isfinite(v):
                continue
            v = float(v)
            self._last[spec.signal] = v
            since = self._since[i]
            if spec.beyond(v):
                if since is None:
                    self._since[i] = since = t
                dur = t - since
                if dur > self.max_beyond_s[spec.key]:
                    self.max_beyond_s[spec.key] = dur
                if not self._latched[i] and dur >= spec.persistence_s - 1e-9:
                    self._latched[i] = True
                    ev = LimitEvent(t, spec.signal, spec.level, spec.side, v, spec.threshold)
                    self.events.append(ev)
                    new.append(ev)
                    log.info(
                        "limit %s tripped at t=%.3f s: %.4g (level %.4g)",
                        spec.key,
                        t,
                        v,
                        spec.threshold,
                    )
            elif since is not None and spec.recovered(v):
                self._since[i] = None
        return new

    def latched(self, level: Level | None = None) -> list[LimitSpec]:
        """The latched levels (optionally only of one severity)."""
        return [
            s
            for s, on in zip(self.specs, self._latched, strict=True)
            if on and (level is None or s.level == level)
        ]

    def worst(self) -> str | None:
        """Highest latched severity (``"hard"`` > ``"soft"`` > ``"warn"``) or None."""
        levels = [s.level for s in self.latched()]
        return max(levels, key=_RANK.__getitem__) if levels else None

    def reset(self, t: float, levels: Iterable[Level] = LEVELS) -> bool:
        """Reset latched levels whose channel has recovered (inside by the hysteresis).

        Parameters
        ----------
        t : float
            Sim time of the reset (logged).
        levels : iterable of str
            Severities to reset.

        Returns
        -------
        bool
            True when no level of those severities is latched any more.
        """
        wanted = set(levels)
        ok = True
        for i, spec in enumerate(self.specs):
            if not self._latched[i] or spec.level not in wanted:
                continue
            v = self._last.get(spec.signal)
            if v is not None and spec.recovered(v):
                self._latched[i] = False
                self._since[i] = None
                self.events.append(
                    LimitEvent(
                        t, spec.signal, spec.level, spec.side, v, spec.threshold, kind="reset"
                    )
                )
            else:
                ok = False
        return ok

    def note(self, event: LimitEvent) -> None:
        """Log an event the monitor did not detect itself (e.g. a torque hold that cannot be
        kept, which the bench treats like a soft limit)."""
        log.info("limit %s:%s_%s at t=%.3f s", event.signal, event.level, event.side, event.time_s)
        self.events.append(event)

    def take_max_beyond(self) -> dict[str, float]:
        """The longest time each level was exceeded (only those > 0) since the last call;
        starts the next period (per point)."""
        out = {k: v for k, v in self.max_beyond_s.items() if v > 0}
        self.max_beyond_s = dict.fromkeys(self.max_beyond_s, 0.0)
        return out

    def clear_events(self) -> list[LimitEvent]:
        """Return and forget the logged events."""
        out, self.events = self.events, []
        return out


class ApproachSearch:
    """Stepwise approach of a target setting with step-back on limit violations.

    The setting moves along ``start + lam * (target - start)``, ``lam`` from 0 to 1, in steps of
    ``first_step``; each violation sets ``lam`` back to the last confirmed safe value and halves
    (``shrink``) the step. After ``max_attempts`` violations the search is exhausted: the
    point is infeasible and :attr:`boundary` is the last safe setting.

    Parameters
    ----------
    start, target : mapping of str to float
        Factor settings (same keys).
    first_step : float
        Fraction of the way covered by one step on the first attempt (0 < step <= 1).
    max_attempts : int
        Number of violations allowed before the point is infeasible.
    shrink : float
        Factor applied to the step after each violation.
    min_step : float
        Smallest step fraction (steps are never smaller).
    """

    def __init__(
        self,
        start: Mapping[str, float],
        target: Mapping[str, float],
        *,
        first_step: float = 1.0,
        max_attempts: int = 3,
        shrink: float = 0.5,
        min_step: float = 0.02,
    ) -> None:
        if set(start) != set(target):
            raise ConfigError(
                "approach start and target must set the same factors: "
                f"{sorted(start)} vs {sorted(target)}"
            )
        if not 0 < first_step <= 1 or not 0 < shrink < 1 or max_attempts < 1:
            raise ConfigError(
                "approach: need 0 < first_step <= 1, 0 < shrink < 1, max_attempts >= 1"
            )
        self.start = {k: float(v) for k, v in start.items()}
        self.target = {k: float(target[k]) for k in self.start}
        self.step = float(first_step)
        self.shrink = float(shrink)
        self.min_step = float(min_step)
        self.max_attempts = int(max_attempts)
        self.violations = 0
        self.lam = 0.0
        self.lam_safe = 0.0
        self.exhausted = False

    def setting(self, lam: float | None = None) -> dict[str, float]:
        """The setting at fraction ``lam`` (default: the current one)."""
        lam = self.lam if lam is None else lam
        return {k: self.start[k] + lam * (self.target[k] - self.start[k]) for k in self.start}

    @property
    def boundary(self) -> dict[str, float]:
        """The last safe setting reached."""
        return self.setting(self.lam_safe)

    @property
    def at_target(self) -> bool:
        """True when the current setting is the target."""
        return self.lam >= 1.0

    @property
    def attempts(self) -> int:
        """Approach attempts made so far (1 + violations, capped)."""
        return min(self.violations + 1, self.max_attempts)

    def next_setting(self) -> dict[str, float] | None:
        """Advance one step; None when already at the target or exhausted."""
        if self.exhausted or self.at_target:
            return None
        self.lam = min(1.0, self.lam_safe + max(self.step, self.min_step))
        if 1.0 - self.lam < 1e-9:
            self.lam = 1.0
        return self.setting()

    def confirm_safe(self) -> None:
        """The current setting was held without a violation: it is the new safe one."""
        self.lam_safe = self.lam

    def retreat(self, fraction: float = 0.5) -> dict[str, float]:
        """The last safe setting proved unsafe after all (a slow channel): move the safe
        setting back toward the start by ``fraction`` of the way (to the start when that is
        less than the smallest step); returns the new safe setting."""
        lam = self.lam_safe * (1.0 - fraction)
        self.lam = self.lam_safe = lam if lam >= self.min_step else 0.0
        return self.setting()

    def violation(self) -> dict[str, float]:
        """A soft limit tripped at the current setting.

        Returns
        -------
        dict
            The setting to step back to (the last safe one). :attr:`exhausted` tells whether
            another attempt is allowed.
        """
        self.violations += 1
        log.info(
            "limit violation at lam=%.3f (safe %.3f), attempt %d/%d",
            self.lam,
            self.lam_safe,
            self.violations,
            self.max_attempts,
        )
        if self.violations >= self.max_attempts:
            self.exhausted = True
        else:
            span = self.lam - self.lam_safe
            self.step = max(self.min_step, min(self.step, span) * self.shrink)
        self.lam = self.lam_safe
        return self.setting()
