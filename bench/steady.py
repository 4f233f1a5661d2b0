"""Steady-state detection and measurement over a moving window.

A point is measured only once the engine is stationary. The gate, as on real benches:

1. a minimum **settle time** after the set-point is reached;
2. then, over a **moving window** of ``window_s`` (sim time), every watched channel's
   ``max - min`` and the magnitude of its least-squares slope must be below the channel's
   tolerance (exhaust temperature is the slow one and usually decides);
3. the **measurement** is the mean and standard deviation of every channel over a following
   measuring window of ``measure_s``; the measuring window must itself pass the same
   tolerances, otherwise the detector goes back to waiting (a drift that starts while
   measuring is never averaged);
4. when no measurement passes within ``timeout_s`` of the start, the point is **unstable**
   and nothing is measured.

The detector is pure: it is fed ``(sim time, values)`` samples and does no I/O, so it is tested
with synthetic signals.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from plant.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Tolerance:
    """Steady-state tolerance of one watched channel.

    Attributes
    ----------
    range : float
        Largest allowed ``max - min`` over the window (channel units).
    slope_per_s : float
        Largest allowed magnitude of the least-squares slope (channel units per second).
    """

    range: float
    slope_per_s: float

    def __post_init__(self) -> None:
        for name in ("range", "slope_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(
                    f"steady-state tolerance {name} must be a positive number, got {v!r}", key=name
                )


#: Default watched channels and tolerances (sized for the plant's sensor noise).
DEFAULT_TOLERANCES: Mapping[str, Tolerance] = {
    "speed_rpm": Tolerance(range=30.0, slope_per_s=5.0),
    "torque_nm": Tolerance(range=12.0, slope_per_s=2.0),
    "t_exh_c": Tolerance(range=8.0, slope_per_s=1.5),
}


class Phase(StrEnum):
    """Where the detector is."""

    IDLE = "idle"
    SETTLING = "settling"
    WAITING = "waiting"
    MEASURING = "measuring"
    DONE = "done"
    UNSTABLE = "unstable"


@dataclass
class SteadyResult:
    """Outcome of one steady-state gate.

    Attributes
    ----------
    stable : bool
        True when a measurement passed the gate.
    means, spreads : dict
        Per channel mean and standard deviation over the measuring window (empty if unstable).
    evidence : dict
        What the decision rests on: settle time, time to steady, per-channel range and slope
        against tolerance over the window and the measuring window, restarts, samples.
    """

    stable: bool
    means: dict[str, float] = field(default_factory=dict)
    spreads: dict[str, float] = field(default_factory=dict)
    evidence: dict[str, Any] = field(default_factory=dict)


def window_stats(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range and least-squares slope of each column of ``y`` over times ``t``.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Sample times in seconds.
    y : ndarray, shape (n, k)
        Values, one column per channel.

    Returns
    -------
    range, slope : ndarray, shape (k,)
        ``max - min`` and ``d y / d t`` per channel (slope 0 when fewer than two samples or
        no time span).
    """
    if y.shape[0] == 0:
        return np.full(y.shape[1], np.nan), np.full(y.shape[1], np.nan)
    rng = y.max(axis=0) - y.min(axis=0)
    tc = t - t.mean()
    denom = float(tc @ tc)
    if y.shape[0] < 2 or denom <= 0.0:
        return rng, np.zeros(y.shape[1])
    slope = (tc @ (y - y.mean(axis=0))) / denom
    return rng, slope


class SteadyStateDetector:
    """Settle, wait for a steady window, then measure.

    Parameters
    ----------
    tolerances : mapping of str to Tolerance
        Watched channels and their tolerances.
    settle_s : float
        Minimum time after :meth:`start` before any window counts.
    window_s : float
        Length of the moving window the tolerances are checked on.
    measure_s : float
        Length of the measuring window (means and spreads).
    timeout_s : float
        Time after :meth:`start` after which the point is unstable.
    check_every_s : float, optional
        How often (sim time) the window is evaluated; the window moves with every sample.
    extra_check : callable, optional
        ``f(values) -> str | None``: an additional condition on the latest sample (e.g. the
        torque within its tolerance); a returned string names why it is not steady.

    Notes
    -----
    Call :meth:`start` when the set-point has been reached, then :meth:`update` with each
    sample until :attr:`phase` is ``DONE`` or ``UNSTABLE``; :meth:`result` gives the outcome.
    """

    def __init__(
        self,
        tolerances: Mapping[str, Tolerance],
        *,
        settle_s: float,
        window_s: float,
        measure_s: float,
        timeout_s: float,
        check_every_s: float = 0.1,
        extra_check: Any = None,
    ) -> None:
        if not tolerances:
            raise ConfigError("steady-state detection needs at least one watched channel")
        for name, v in (
            ("settle_s", settle_s),
            ("window_s", window_s),
            ("measure_s", measure_s),
            ("timeout_s", timeout_s),
        ):
            if not math.isfinite(v) or v < 0 or (name != "settle_s" and v == 0):
                raise ConfigError(
                    f"steady-state {name} must be a positive number, got {v!r}", key=name
                )
        if timeout_s < settle_s + window_s + measure_s:
            raise ConfigError(
                f"steady-state timeout_s ({timeout_s}) is shorter than settle_s + window_s + "
                f"measure_s ({settle_s + window_s + measure_s})",
                key="timeout_s",
            )
        self.tolerances = dict(tolerances)
        self.channels = list(self.tolerances)
        self._rng_tol = np.array([self.tolerances[c].range for c in self.channels])
        self._slope_tol = np.array([self.tolerances[c].slope_per_s for c in self.channels])
        self.settle_s = float(settle_s)
        self.window_s = float(window_s)
        self.measure_s = float(measure_s)
        self.timeout_s = float(timeout_s)
        self.check_every_s = float(check_every_s)
        self.extra_check = extra_check
        self.phase = Phase.IDLE
        self._t0 = math.nan
        self._window: deque[tuple[float, np.ndarray]] = deque()
        self._measure_t: list[float] = []
        self._measure_v: list[dict[str, float]] = []
        self._measure_start = math.nan
        self._last_check = -math.inf
        self._restarts = 0
        self._samples = 0
        self._window_evidence: dict[str, Any] = {}
        self._steady_at = math.nan
        self._last_reason = ""
        self._result: SteadyResult | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, t0: float) -> None:
        """Begin a new gate at sim time ``t0`` (the set-point was reached then)."""
        self.phase = Phase.SETTLING if self.settle_s > 0 else Phase.WAITING
        self._t0 = float(t0)
        self._window.clear()
        self._measure_t, self._measure_v = [], []
        self._last_check = -math.inf
        self._restarts = 0
        self._samples = 0
        self._window_evidence = {}
        self._steady_at = math.nan
        self._last_reason = ""
        self._last_fail = ""
        self._result = None

    @property
    def finished(self) -> bool:
        """True once the gate decided (measured or unstable)."""
        return self.phase in (Phase.DONE, Phase.UNSTABLE)

    @property
    def reason(self) -> str:
        """Why the latest evaluated window was not steady (empty when it was)."""
        return self._last_reason

    def result(self) -> SteadyResult:
        """The outcome; only valid once :attr:`finished`."""
        if self._result is None:
            raise RuntimeError("steady-state gate has not finished")
        return self._result

    # ------------------------------------------------------------------ feeding
    def update(self, t: float, values: Mapping[str, float]) -> Phase:
        """Feed one sample at sim time ``t``; returns the phase after it."""
        if self.phase in (Phase.IDLE, Phase.DONE, Phase.UNSTABLE):
            return self.phase
        self._samples += 1
        elapsed = t - self._t0
        if elapsed > self.timeout_s:
            self._finish_unstable(elapsed)
            return self.phase
        if self.phase is Phase.SETTLING:
            if elapsed < self.settle_s:
                return self.phase
            self.phase = Phase.WAITING
        try:
            vec = np.array([float(values[c]) for c in self.channels])
        except KeyError as exc:
            raise ConfigError(
                f"steady-state channel {exc.args[0]!r} is not in the measurement stream",
                key=str(exc.args[0]),
            ) from None
        if not np.all(np.isfinite(vec)):
            return self.phase  # a channel missing from this sample (e.g. a lost CAN frame)
        if self.phase is Phase.WAITING:
            self._window.append((t, vec))
            # keep the sample at exactly t - window_s (sim times carry rounding errors)
            while self._window and self._window[0][0] < t - self.window_s - 1e-6:
                self._window.popleft()
            if t - self._last_check < self.check_every_s:
                return self.phase
            self._last_check = t
            span = t - self._window[0][0]
            if span < self.window_s * 0.95:
                return self.phase
            ok, ev = self._check(
                np.array([w[0] for w in self._window]),
                np.vstack([w[1] for w in self._window]),
                values,
            )
            if ok:
                self._window_evidence = ev
                self._steady_at = elapsed
                self.phase = Phase.MEASURING
                self._measure_start = t
                self._measure_t, self._measure_v = [], []
            return self.phase
        # measuring
        self._measure_t.append(t)
        self._measure_v.append(dict(values))
        if t - self._measure_start >= self.measure_s:
            self._finish_measure(elapsed, values)
        return self.phase

    # ------------------------------------------------------------------ internals
    def _check(
        self, t: np.ndarray, y: np.ndarray, latest: Mapping[str, float]
    ) -> tuple[bool, dict[str, Any]]:
        rng, slope = window_stats(t, y)
        ev = {
            c: {
                "range": float(rng[i]),
                "slope_per_s": float(slope[i]),
                "range_tol": float(self._rng_tol[i]),
                "slope_tol": float(self._slope_tol[i]),
            }
            for i, c in enumerate(self.channels)
        }
        bad = [
            c
            for i, c in enumerate(self.channels)
            if not (rng[i] <= self._rng_tol[i] and abs(slope[i]) <= self._slope_tol[i])
        ]
        reason = ", ".join(
            f"{c} range {ev[c]['range']:.3g}/{ev[c]['range_tol']:.3g} "
            f"slope {ev[c]['slope_per_s']:.3g}/{ev[c]['slope_tol']:.3g}"
            for c in bad
        )
        if self.extra_check is not None:
            extra = self.extra_check(latest)
            if extra:
                reason = f"{reason}; {extra}" if reason else extra
        self._last_reason = reason
        if reason:
            self._last_fail = reason
        return not reason, ev

    def _finish_measure(self, elapsed: float, latest: Mapping[str, float]) -> None:
        t = np.asarray(self._measure_t)
        y = np.array([[float(v[c]) for c in self.channels] for v in self._measure_v])
        ok, ev = self._check(t, y, latest)
        if not ok:
            # drift started while measuring: discard, wait for a new steady window
            self._restarts += 1
            log.debug(
                "measuring window failed the tolerances (%s); waiting again", self._last_reason
            )
            self.phase = Phase.WAITING
            self._window = deque(zip(self._measure_t, list(y), strict=True))
            self._last_check = -math.inf
            return
        names = [k for k in self._measure_v[0] if k != "time_s"]
        arr = np.array([[float(v.get(k, math.nan)) for k in names] for v in self._measure_v])
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN channels stay NaN
            means = dict(zip(names, np.nanmean(arr, axis=0).tolist(), strict=True))
            spreads = dict(
                zip(
                    names,
                    (
                        np.nanstd(arr, axis=0, ddof=1) if len(arr) > 1 else np.zeros(len(names))
                    ).tolist(),
                    strict=True,
                )
            )
        evidence = {
            "settle_s": self.settle_s,
            "window_s": self.window_s,
            "measure_s": self.measure_s,
            "steady_after_s": self._steady_at,
            "measured_after_s": elapsed,
            "window": self._window_evidence,
            "measure": ev,
            "restarts": self._restarts,
            "samples": len(self._measure_v),
        }
        self._result = SteadyResult(True, means, spreads, evidence)
        self.phase = Phase.DONE

    def _finish_unstable(self, elapsed: float) -> None:
        self._result = SteadyResult(
            False,
            evidence={
                "settle_s": self.settle_s,
                "window_s": self.window_s,
                "measure_s": self.measure_s,
                "timeout_s": self.timeout_s,
                "elapsed_s": elapsed,
                "restarts": self._restarts,
                "reason": self._last_fail or "no full steady window within the timeout",
                "window": self._window_evidence,
            },
        )
        self.phase = Phase.UNSTABLE
        log.info(
            "steady state not reached within %.1f s: %s",
            self.timeout_s,
            self._result.evidence["reason"],
        )
