"""Clocks that pace the executive: realtime, fast and lockstep.

* :class:`RealtimeClock` - absolute deadlines ``t0 + k * period`` on ``time.perf_counter``:
  the waiter sleeps (or waits for input) until ``spin_s`` before the deadline, then spins.
  Lateness (start - deadline) is recorded for every step in a 1 us histogram (unbounded run
  length, exact max); a step that starts more than one period late is an *overrun*. After a
  stall of more than ``resync_periods`` periods the deadlines are re-anchored (counted in
  ``resyncs``) instead of bursting through the backlog.
* :class:`FastClock` - free-running, but at most ``max_speedup`` x real time (0 = unlimited):
  the same deadline logic with a period of ``period / max_speedup`` applied per chunk of steps.
* :class:`LockstepClock` - never waits by itself; the executive advances on step commands.

The clocks do no I/O: :meth:`RealtimeClock.wait` takes an optional ``idle(timeout)``
callable that is called with the time left until the spin phase, so a server can receive
commands while it waits.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

_HIST_US = 100_000  # histogram range: 0 .. 100 ms in 1 us bins (+ overflow bin)


class LatencyStats:
    """Histogram of non-negative durations with 1 us bins: count, p50, p99, max."""

    def __init__(self) -> None:
        self._hist = np.zeros(_HIST_US + 1, dtype=np.int64)
        self.count = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    def add(self, seconds: float) -> None:
        """Record one duration (negative values count as 0)."""
        s = seconds if seconds > 0.0 else 0.0
        i = int(s * 1e6)
        self._hist[i if i < _HIST_US else _HIST_US] += 1
        self.count += 1
        self.sum_s += s
        if s > self.max_s:
            self.max_s = s

    def percentile_us(self, q: float) -> float:
        """The ``q``-th percentile in microseconds (upper edge of its bin; 0 if empty)."""
        if self.count == 0:
            return 0.0
        rank = max(1, int(np.ceil(q / 100.0 * self.count)))
        idx = int(np.searchsorted(np.cumsum(self._hist), rank))
        if idx >= _HIST_US:
            return self.max_s * 1e6
        return float(min(idx + 1, self.max_s * 1e6 + 1))

    def summary(self) -> dict[str, float]:
        """``{"count", "p50_us", "p99_us", "max_us", "mean_us"}``."""
        return {
            "count": self.count,
            "p50_us": self.percentile_us(50.0),
            "p99_us": self.percentile_us(99.0),
            "max_us": round(self.max_s * 1e6, 1),
            "mean_us": round(self.sum_s / self.count * 1e6, 1) if self.count else 0.0,
        }


class RealtimeClock:
    """Absolute-deadline pacing at a fixed period (sleep, then spin).

    Parameters
    ----------
    period_s : float
        Step period.
    spin_s : float
        Busy-wait for the last ``spin_s`` before each deadline.
    resync_periods : int
        Re-anchor the deadlines after falling this many periods behind.
    count_overruns : bool
        Whether lateness beyond one period counts as an overrun (False for :class:`FastClock`).
    """

    mode = "realtime"

    def __init__(
        self,
        period_s: float,
        *,
        spin_s: float = 2e-4,
        resync_periods: int = 50,
        count_overruns: bool = True,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self.resync_periods = int(resync_periods)
        self.count_overruns = count_overruns
        self.lateness = LatencyStats()
        self.overruns = 0
        self.resyncs = 0
        self.ticks = 0
        self._t0: float | None = None
        self._k = 0

    def start(self, now: float | None = None) -> None:
        """Anchor deadline 0 at ``now`` (default: the current time)."""
        self._t0 = time.perf_counter() if now is None else now
        self._k = 0

    @property
    def next_deadline(self) -> float:
        """perf_counter time of the next deadline."""
        if self._t0 is None:
            self.start()
        return self._t0 + self._k * self.period_s  # type: ignore[operator]

    def wait(self, periods: int = 1, idle: Callable[[float], Any] | None = None) -> float:
        """Wait for the next deadline, then schedule the one ``periods`` later.

        Parameters
        ----------
        periods : int
            Periods until the deadline after this one (a chunk of steps).
        idle : callable, optional
            ``idle(timeout_s)`` called repeatedly while more than ``spin_s`` remains; it may
            block up to ``timeout_s`` (e.g. waiting for datagrams).

        Returns
        -------
        float
            Lateness of this start in seconds (>= 0).
        """
        deadline = self.next_deadline
        spin_at = deadline - self.spin_s
        now = time.perf_counter()
        while now < spin_at:
            left = spin_at - now
            if idle is not None:
                idle(left)
            else:
                time.sleep(left)
            now = time.perf_counter()
        while now < deadline:
            now = time.perf_counter()
        late = now - deadline
        self.ticks += 1
        self.lateness.add(late)
        if self.count_overruns and late > self.period_s:
            self.overruns += 1
        self._k += periods
        if late > self.resync_periods * self.period_s:
            self.resyncs += 1
            self._t0 = now
            self._k = periods
        return late

    def stats(self) -> dict[str, Any]:
        """Pacing statistics (overruns, lateness percentiles in microseconds)."""
        return {
            "mode": self.mode,
            "period_us": round(self.period_s * 1e6, 3),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "resyncs": self.resyncs,
            "lateness": self.lateness.summary(),
        }


class FastClock(RealtimeClock):
    """Free-running clock capped at ``max_speedup`` x real time (0 = uncapped).

    Parameters
    ----------
    period_s : float
        Simulation step period.
    max_speedup : float
        Largest ratio of simulated to wall time.
    """

    mode = "fast"

    def __init__(self, period_s: float, *, max_speedup: float = 10.0) -> None:
        if max_speedup < 0:
            raise ValueError(f"max_speedup must be >= 0, got {max_speedup}")
        self.max_speedup = float(max_speedup)
        wall = period_s / max_speedup if max_speedup > 0 else period_s
        super().__init__(wall, spin_s=0.0, resync_periods=1000, count_overruns=False)

    def wait(self, periods: int = 1, idle: Callable[[float], Any] | None = None) -> float:
        """Wait so that the simulation stays below ``max_speedup`` (no wait when uncapped).

        Never catches up: after a stall the schedule is re-anchored, so the simulation does
        not run faster than the cap to make up for lost wall time (a burst would outrun the
        heartbeats that feed a simulation-time watchdog). ``idle(0)`` is called even when
        there is no time left, so commands are always received between chunks.
        """
        if self.max_speedup == 0:
            if idle is not None:
                idle(0.0)
            self.ticks += 1
            return 0.0
        deadline = self.next_deadline
        if idle is not None and time.perf_counter() >= deadline - self.spin_s:
            idle(0.0)
        late = super().wait(periods, idle)
        if late > 0.0:
            self._t0 = time.perf_counter()
            self._k = periods
        return late

    def stats(self) -> dict[str, Any]:
        """Statistics including the speed-up cap."""
        out = super().stats()
        out["max_speedup"] = self.max_speedup
        return out


class LockstepClock:
    """Clock of the lockstep mode: the executive advances only on step commands."""

    mode = "lockstep"

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self.ticks = 0

    def start(self, now: float | None = None) -> None:
        """Nothing to anchor."""

    def stats(self) -> dict[str, Any]:
        """Statistics (number of step commands served)."""
        return {
            "mode": self.mode,
            "period_us": round(self.period_s * 1e6, 3),
            "ticks": self.ticks,
            "overruns": 0,
            "lateness": LatencyStats().summary(),
        }


def make_clock(
    mode: str, period_s: float, *, max_speedup: float = 10.0, spin_s: float = 2e-4
) -> RealtimeClock | LockstepClock:
    """Build the clock for ``mode`` (``realtime``, ``fast`` or ``lockstep``)."""
    from plant.errors import UnknownNameError

    if mode == "realtime":
        return RealtimeClock(period_s, spin_s=spin_s)
    if mode == "fast":
        return FastClock(period_s, max_speedup=max_speedup)
    if mode == "lockstep":
        return LockstepClock(period_s)
    raise UnknownNameError("clock", mode, ("realtime", "fast", "lockstep"))
