"""The campaign runner: every plan point, in plan order, into the store.

For each point (:class:`PointExecutor`):

1. **operating point** - when the operating point changes, speed and torque demand ramp to it
   while the factor overrides ramp to the nominal setting (the centre of the factor ranges);
   in fuel-hold mode the fuel that gives the target torque there is found and then held;
2. **approach** - the factor setting approaches the point's target from the last safe setting
   in steps (:class:`bench.limits.ApproachSearch`); each intermediate step is held for
   ``dwell_s`` while the limits are watched;
3. **steady state** at the target (:class:`bench.steady.SteadyStateDetector`), with the torque
   hold as an extra condition; mean and spread over the measuring window;
4. **limits** throughout: a soft-limit trip while approaching or measuring takes the setting
   back to the last safe one, waits for the channel to recover and re-approaches with smaller
   steps; after ``max_attempts`` trips the point is ``infeasible`` with its boundary (the last
   safe setting); a hard-limit trip drops the overrides at once, ramps to the safe operating
   point and records the point ``infeasible``; a point that never becomes steady is
   ``unstable``.

The campaign (:class:`CampaignRunner`) marks a point running (one small transaction), runs it
and commits it (one transaction: status, means, spreads, evidence, events, trace). A lost link
mid-point leaves nothing of the point in the store: the session reconnects and the point is
retried (bounded by ``1 + max_retries`` attempts, also across restarts of the runner).
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from bench.control import OperatingPointController
from bench.limits import ApproachSearch, LimitEvent, LimitMonitor
from bench.session import BenchSession, PlantTripped, Sample
from bench.settings import BenchSettings, BenchSpec, LimitSpec, PlantSpec
from bench.steady import SteadyResult, SteadyStateDetector, window_stats
from bench.store import PointRecord, Store
from plant.errors import BenchError, ConfigError, StoreError, TransportError

log = logging.getLogger(__name__)


class _SoftLimit(Exception):
    def __init__(self, specs: list[LimitSpec] | list[str]) -> None:
        super().__init__(", ".join(s if isinstance(s, str) else s.key for s in specs))
        self.specs = specs


class _HardLimit(Exception):
    def __init__(self, specs: list[LimitSpec]) -> None:
        super().__init__(", ".join(s.key for s in specs))
        self.specs = specs


@dataclass
class _Trace:
    period: float
    next_t: float = -math.inf
    cols: dict[str, list[float]] = field(default_factory=dict)

    def add(self, s: Sample) -> None:
        if s.time_s < self.next_t:
            return
        self.next_t = s.time_s + self.period
        n = len(self.cols.get("time_s", []))
        for k, v in s.values.items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                continue
            col = self.cols.get(k)
            if col is None:
                col = self.cols[k] = [math.nan] * n
            col.append(fv)
        for col in self.cols.values():
            if len(col) < n + 1:
                col.append(math.nan)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.cols.items()}


def _changed(cmd: Mapping[str, Any], last: Mapping[str, Any] | None) -> bool:
    """True when set-points differ from the last sent beyond a small deadband."""
    if last is None or cmd.keys() != last.keys():
        return True
    for k, v in cmd.items():
        w = last[k]
        if isinstance(v, Mapping):
            if v.keys() != w.keys() or any(
                abs(float(v[f]) - float(w[f])) > 1e-6 * (1 + abs(float(v[f]))) for f in v
            ):
                return True
        elif isinstance(v, float):
            band = 0.25 if k == "torque_demand_nm" else 1e-6 * (1.0 + abs(v))
            if abs(v - float(w)) > band:
                return True
        elif v != w:
            return True
    return False


class PointExecutor:
    """Runs single plan points on a started :class:`bench.session.BenchSession`.

    Parameters
    ----------
    session : BenchSession
        Started session.
    settings : BenchSettings
        Bench settings of the campaign.
    """

    #: set-points are re-sent at least this often (sim seconds) even when unchanged
    KEEPALIVE_S = 0.5
    #: an intermediate approach step is held until the limited channels' slopes are within
    #: this factor of their steady-state slope tolerance
    HOLD_SLOPE_FACTOR = 3.0
    #: the torque must be back within its tolerance this long for a step back to count
    RECOVER_TORQUE_S = 0.3
    #: a torque trim at its limit this long (sim seconds) means the torque cannot be held
    TORQUE_SATURATION_S = 1.0

    def __init__(self, session: BenchSession, settings: BenchSettings) -> None:
        self.session = session
        self.s = settings
        self.ctrl = OperatingPointController(settings.factors, settings.hold)
        self.monitor = LimitMonitor(settings.limits)
        self.current_op: tuple[float, float] | None = None
        self._soft_armed = False
        self._last_send = -math.inf
        self._last_cmd: dict[str, Any] | None = None
        self._trace = _Trace(1.0 / settings.trace_hz)
        self._sample: Sample | None = None
        self._initialised = False
        self._base: dict[str, float] | None = None
        self._last_done = False
        self.sim_time_s = 0.0
        #: sim time the bench spent on the plant (sum over links)
        self.sim_elapsed_s = 0.0
        self._accounting = False

    # ------------------------------------------------------------------ plumbing
    def reset_link(self) -> None:
        """Forget the plant state after a reconnect (the next point re-enters its op)."""
        self.current_op = None
        self._accounting = False
        self._initialised = False
        self._last_send = -math.inf
        self._last_cmd = None

    def _tick(self) -> Sample:
        s = self.session.next_sample()
        self._sample = s
        v = s.values
        if not self._initialised:
            # start from the measured state on the ECU's own calibration (at idle after arming)
            self.ctrl.initialise(v)
            self.session.send(clear_overrides=True)
            self._base = None
            self._initialised = True
        self._account(s)
        cmd = self.ctrl.update(s.time_s, v)
        since = s.time_s - self._last_send
        if since >= self.s.control_period_s - 1e-9 and (
            since >= self.KEEPALIVE_S or _changed(cmd, self._last_cmd)
        ):
            self.session.send(**cmd)
            self._last_send = s.time_s
            self._last_cmd = cmd
        self.monitor.update(s.time_s, v)
        self._trace.add(s)
        hard = self.monitor.latched("hard")
        if hard:
            raise _HardLimit(hard)
        if self._soft_armed:
            soft = self.monitor.latched("soft")
            if soft:
                raise _SoftLimit(soft)
            since = self.ctrl.saturated_since
            if since is not None and s.time_s - since >= self.TORQUE_SATURATION_S:
                # the torque cannot be held at this setting (smoke / full-load limiter):
                # treated like a soft limit of the approach, logged as an event
                self.ctrl.saturated_since = None
                target = float(self.ctrl.torque_target or 0.0)
                err = self.ctrl.torque_error(v)
                self.monitor.events.append(
                    LimitEvent(
                        s.time_s,
                        "torque_nm",
                        "soft",
                        "low" if err < 0 else "high",
                        float(v.get("torque_nm", math.nan)),
                        target - math.copysign(self.s.hold.torque_tol_nm, -err),
                    )
                )
                raise _SoftLimit(["torque_nm:hold"])
        return s

    def _account(self, s: Sample) -> None:
        """Track sim time (and the sim time the bench has been running, across reconnects)."""
        dt = s.time_s - self.sim_time_s
        if self._accounting and 0.0 < dt < 10.0:
            self.sim_elapsed_s += dt
        self._accounting = True
        self.sim_time_s = s.time_s

    def _wait(self, done: Callable[[Sample], bool], timeout_s: float, what: str) -> Sample:
        s = self._tick()
        t_end = s.time_s + timeout_s
        while not done(s):
            if s.time_s > t_end:
                raise BenchError(f"{what} not reached within {timeout_s:g} s of sim time")
            s = self._tick()
        return s

    def _dwell(self, seconds: float) -> Sample:
        s = self._tick()
        t_end = s.time_s + seconds
        while s.time_s < t_end:
            s = self._tick()
        return s

    def _hold_step(self) -> None:
        """Hold an intermediate approach step: at least ``dwell_s``, and until the limited
        channels that have a steady-state tolerance nearly stop moving (slope within
        :attr:`HOLD_SLOPE_FACTOR` times their tolerance) and the torque hold is satisfied, so
        that a slow channel (exhaust temperature) shows a violation before the step counts
        as safe; at most ``recover_s``."""
        watched = [c for c in self.monitor.signals if c in self.s.tolerances]
        slope_tol = self.HOLD_SLOPE_FACTOR * np.array(
            [self.s.tolerances[c].slope_per_s for c in watched]
        )
        span = max(self.s.dwell_s, 0.2)
        buf: list[tuple[float, list[float]]] = []
        s = self._tick()
        t0 = s.time_s
        while True:
            if watched:
                buf.append((s.time_s, [float(s.values.get(c, math.nan)) for c in watched]))
                while buf and buf[0][0] < s.time_s - span:
                    buf.pop(0)
            if s.time_s - t0 >= self.s.dwell_s:
                if s.time_s - t0 > self.s.recover_s:
                    return
                torque_ok = self.ctrl.torque_ok(s.values) is None
                if torque_ok and not watched:
                    return
                if torque_ok and len(buf) >= 3:
                    _, slope = window_stats(
                        np.array([b[0] for b in buf]), np.array([b[1] for b in buf])
                    )
                    if np.all(np.abs(slope) <= slope_tol):
                        return
            s = self._tick()

    def _recover(self) -> bool:
        """Wait until latched soft levels can be reset (channel back inside by the
        hysteresis) and the torque hold is satisfied again (for ``RECOVER_TORQUE_S``);
        latched warnings are reset where possible but never waited for. False when that
        does not happen within ``recover_s``."""
        s = self._tick()
        t_end = s.time_s + self.s.recover_s
        t_ok: float | None = None
        while True:
            limits_ok = self.monitor.reset(s.time_s, ("soft",))
            if limits_ok and self.ctrl.torque_ok(s.values) is None:
                t_ok = s.time_s if t_ok is None else t_ok
                if s.time_s - t_ok >= self.RECOVER_TORQUE_S:
                    break
            else:
                t_ok = None
            if s.time_s > t_end:
                return False
            s = self._tick()
        self.ctrl.saturated_since = None
        self.monitor.reset(s.time_s, ("warn",))
        return True

    # ------------------------------------------------------------------ phases
    def _move_op(self, speed: float, torque: float) -> None:
        """Move to a new operating point on the ECU's own calibration, then measure its own
        factor values there (the base setting the approach of the first point starts from).
        Overrides in force are first ramped back to the current operating point's base values
        and then released, so neither leaving nor taking over the factors is a jump."""
        if self.ctrl.applied:
            if self._base:
                self.ctrl.set_factors({f: v for f, v in self._base.items() if f in self.ctrl.ramps})
                self._wait(
                    lambda s: self.ctrl.factors_done, self.s.timeout_s, "return to the base setting"
                )
            self.ctrl.release_overrides()
            self.ctrl.release_fuel()
            self.session.send(clear_overrides=True)
        self.ctrl.set_operating_point(speed, torque)
        tol = self.s.speed_tol_rpm
        self._wait(
            lambda s: (
                self.ctrl.op_done and abs(float(s.values.get("speed_rpm", math.nan)) - speed) <= tol
            ),
            self.s.timeout_s,
            f"operating point {speed:g} rpm",
        )
        # the ECU's maps follow speed and torque demand: let them settle, then read them
        s = self._dwell(max(0.5, self.s.dwell_s))
        t_end = s.time_s + 0.5
        acc: dict[str, list[float]] = {f: [] for f in self.s.factors}
        while s.time_s < t_end:
            for f in self.s.factors:
                v = float(s.values.get(f, math.nan))
                if math.isfinite(v):
                    acc[f].append(v)
            s = self._tick()
        base = {f: (float(np.mean(x)) if x else self.s.nominal[f]) for f, x in acc.items()}
        self._base = base
        self.ctrl.adopt_base(base)
        if self.s.hold.hold == "fuel" and "fuel_mg" not in self.s.factors:
            self._find_fuel(torque)
        self.current_op = (speed, torque)

    def _find_fuel(self, torque: float) -> None:
        fuel: list[float] = []
        window = max(0.5, self.s.window_s / 2)
        s = self._tick()
        t_end = s.time_s + self.s.timeout_s
        t_ok: float | None = None
        while True:
            if self.ctrl.torque_ok(s.values) is None:
                t_ok = s.time_s if t_ok is None else t_ok
                fuel.append(float(s.values.get("fuel_mg", math.nan)))
                if s.time_s - t_ok >= window:
                    break
            else:
                t_ok, fuel = None, []
            if s.time_s > t_end:
                raise BenchError(f"torque {torque:g} Nm not reached for the fuel hold")
            s = self._tick()
        value = float(np.nanmean(fuel))
        if not math.isfinite(value):
            raise BenchError("the plant does not report fuel_mg; fuel hold is impossible")
        self.ctrl.hold_fuel(value)
        log.debug("fuel hold at %.3f mg for %g Nm", value, torque)

    def _approach(self, search: ApproachSearch) -> None:
        while not search.at_target:
            setting = search.next_setting()
            if setting is None:
                break
            self.ctrl.set_factors(setting)
            self._wait(lambda s: self.ctrl.factors_done, self.s.timeout_s, "factor ramp")
            if search.at_target:
                break
            self._hold_step()
            search.confirm_safe()
            self.ctrl.mark_safe()

    def _steady(self) -> SteadyResult:
        det = SteadyStateDetector(
            self.s.tolerances,
            settle_s=self.s.settle_s,
            window_s=self.s.window_s,
            measure_s=self.s.measure_s,
            timeout_s=self.s.timeout_s,
            extra_check=self.ctrl.torque_ok,
        )
        s = self._tick()
        det.start(s.time_s)
        while not det.finished:
            s = self._tick()
            det.update(s.time_s, s.values)
        return det.result()

    def go_safe(self) -> None:
        """Hard-limit reaction: overrides dropped at once, ramp to the safe operating point.

        Raises
        ------
        BenchError
            If the hard limits do not recover at the safe point within ``2 * recover_s``.
        """
        self._soft_armed = False
        self.ctrl.safe(self.s.safe_speed_rpm, self.s.safe_torque_nm)
        self.ctrl.torque.rate *= 4.0
        try:
            self.session.send(clear_overrides=True)
            if hasattr(self.session, "flush"):
                self.session.flush()
            # the hard trip stays latched while moving; do not re-raise it here
            s = self.session.next_sample()
            t_end = s.time_s + 2.0 * self.s.recover_s
            while True:
                self._account(s)
                cmd = self.ctrl.update(s.time_s, s.values)
                self.session.send(**cmd)
                self.monitor.update(s.time_s, s.values)
                self._trace.add(s)
                if (
                    self.ctrl.op_done
                    and self.ctrl.torque.done
                    and self.monitor.reset(s.time_s, ("warn", "soft", "hard"))
                ):
                    break
                if s.time_s > t_end:
                    raise BenchError(
                        "hard limit did not recover at the safe operating point: "
                        + ", ".join(x.key for x in self.monitor.latched())
                    )
                s = self.session.next_sample()
        finally:
            self.ctrl.torque.rate /= 4.0
        self.current_op = None

    # ------------------------------------------------------------------ one point
    def run(self, point: Mapping[str, Any]) -> PointRecord:
        """Run one plan point; returns the record to commit.

        Parameters
        ----------
        point : mapping
            ``point_id``, ``speed_rpm``, ``torque_nm``, ``target`` (factor -> value).

        Raises
        ------
        TransportError
            When the link breaks (nothing of the point is valid then).
        BenchError
            When the bench cannot continue (operating point not reachable, hard limit not
            recovering).
        """
        pid = int(point["point_id"])
        target = {f: float(point["target"][f]) for f in self.s.factors}
        speed, torque = float(point["speed_rpm"]), float(point["torque_nm"])
        self.monitor.clear_events()
        self._trace = _Trace(1.0 / self.s.trace_hz)
        self._soft_armed = False
        t0 = self._tick().time_s
        search: ApproachSearch | None = None
        evidence: dict[str, Any] = {"attempt_start_s": t0}
        try:
            if not self._recover():
                self.go_safe()
            if self.current_op != (speed, torque):
                self._move_op(speed, torque)
            evidence["op_reached_s"] = self.sim_time_s - t0
            base = {f: (self._base or self.s.nominal)[f] for f in self.s.factors}
            if not self._last_done:
                # after an infeasible / unstable / failed point the setting in force is at a
                # limit: approach the next point from the operating point's base instead
                self.ctrl.set_factors(base)
                self._wait(
                    lambda s: self.ctrl.factors_done, self.s.timeout_s, "return to the base setting"
                )
            start = dict(self.ctrl.applied)
            start = {f: start.get(f, base[f]) for f in self.s.factors}
            search = ApproachSearch(
                start,
                target,
                first_step=1.0 / self.s.approach_steps,
                max_attempts=self.s.max_attempts,
            )
            if not self._recover():
                return self._record(
                    pid,
                    "infeasible",
                    t0,
                    evidence,
                    boundary=start,
                    reason="soft limit or torque hold already violated at the start setting",
                )
            self.ctrl.mark_safe()
            while True:
                self._soft_armed = True
                try:
                    self._approach(search)
                    result = self._steady()
                    search.confirm_safe()
                    break
                except _SoftLimit as exc:
                    self._soft_armed = False
                    back = search.violation()
                    if str(exc) == "torque_nm:hold":
                        self.ctrl.restore_safe_trim()  # no wound-up trim into the step back
                    evidence.setdefault("violations", []).append(
                        {"time_s": self.sim_time_s, "limits": str(exc), "lam": search.lam}
                    )
                    self.ctrl.set_factors(back)
                    self._wait(lambda s: self.ctrl.factors_done, self.s.timeout_s, "step back")
                    recovered = self._recover()
                    while not recovered and search.lam_safe > 0.0:
                        # a slow channel: the last "safe" step was not; retreat further
                        self.ctrl.set_factors(search.retreat())
                        evidence["violations"][-1]["retreated_to"] = search.lam_safe
                        self._wait(lambda s: self.ctrl.factors_done, self.s.timeout_s, "step back")
                        recovered = self._recover()
                    if recovered:
                        self.ctrl.mark_safe()
                    else:
                        self.go_safe()
                        return self._record(
                            pid,
                            "infeasible",
                            t0,
                            evidence,
                            boundary=search.boundary,
                            reason=f"soft limit {exc} did not recover after stepping back",
                        )
                    if search.exhausted:
                        return self._record(
                            pid,
                            "infeasible",
                            t0,
                            evidence,
                            boundary=search.boundary,
                            reason=f"soft limit {exc}: {search.violations} approach attempt(s)",
                        )
        except _HardLimit as exc:
            boundary = search.boundary if search is not None else None
            evidence["hard"] = {"time_s": self.sim_time_s, "limits": str(exc)}
            self.go_safe()
            return self._record(
                pid, "infeasible", t0, evidence, boundary=boundary, reason=f"hard limit {exc}"
            )
        finally:
            self._soft_armed = False
        evidence.update(result.evidence)
        evidence["approach"] = {"violations": search.violations, "steps": search.step}
        if not result.stable:
            return self._record(
                pid,
                "unstable",
                t0,
                evidence,
                reason=str(result.evidence.get("reason", "not steady")),
            )
        return self._record(pid, "done", t0, evidence, means=result.means, spreads=result.spreads)

    def _record(
        self,
        pid: int,
        status: str,
        t0: float,
        evidence: dict[str, Any],
        *,
        boundary: Mapping[str, float] | None = None,
        reason: str = "",
        means: Mapping[str, float] | None = None,
        spreads: Mapping[str, float] | None = None,
    ) -> PointRecord:
        self._last_done = status == "done"
        evidence["limits_max_beyond_s"] = {
            k: v for k, v in self.monitor.max_beyond_s.items() if v > 0
        }
        for k in self.monitor.max_beyond_s:  # per point
            self.monitor.max_beyond_s[k] = 0.0
        return PointRecord(
            point_id=pid,
            status=status,
            applied=dict(self.ctrl.applied),
            boundary=dict(boundary) if boundary is not None else None,
            reason=reason,
            means={k: v for k, v in (means or {}).items() if k != "time_s"},
            spreads={k: v for k, v in (spreads or {}).items() if k != "time_s"},
            evidence=evidence,
            events=[e.as_dict() for e in self.monitor.clear_events()],
            trace=self._trace.arrays(),
            sim_start_s=t0,
            sim_end_s=self.sim_time_s,
        )


def _tripped(status: Mapping[str, Any]) -> bool:
    """True when a plant status shows a watchdog trip or the safe state while armed."""
    state = str(status.get("state", "")).lower()
    return state == "tripped" or (state == "armed" and bool(status.get("safe")))


class CampaignRunner:
    """Run a campaign's remaining plan points into its store.

    Parameters
    ----------
    settings : BenchSettings
        The executor settings (the campaign tool's ``benchspec.bench_settings`` makes them
        from a campaign).
    store : Store
        Open (writable) store of the campaign.
    session : BenchSession
        Started session.
    limit_points : int, optional
        Run at most this many points (of those still to run).
    progress : bool, optional
        Show a tqdm progress bar on stderr (default: only when stderr is a terminal).
    check_status : bool
        Ask the plant for its status before committing a measured point (a watchdog trip
        during the point makes it invalid and it is retried).
    """

    def __init__(
        self,
        settings: BenchSettings,
        store: Store,
        session: BenchSession,
        *,
        limit_points: int | None = None,
        progress: bool | None = None,
        check_status: bool = True,
    ) -> None:
        if limit_points is not None and limit_points < 1:
            raise ConfigError(f"--limit-points must be >= 1, got {limit_points}")
        self.s = settings
        self.store = store
        self.session = session
        self.limit_points = limit_points
        self.progress = progress
        self.check_status = check_status
        self.executor = PointExecutor(session, settings)

    @property
    def max_attempts(self) -> int:
        """Attempts per point (1 + retries)."""
        return 1 + self.s.max_retries

    def run(self) -> dict[str, Any]:
        """Run; returns the summary (counts, points run, wall and sim time, rates)."""

        class _Bar(tqdm):  # type: ignore[type-arg]
            monitor_interval = 0  # no tqdm monitor thread (threads are owned and joined)

        t_wall = time.monotonic()
        todo = self.store.todo(self.max_attempts)
        if self.limit_points is not None:
            todo = todo[: self.limit_points]
        counts0 = self.store.counts()
        done_before = counts0["total"] - counts0["pending"] - counts0["running"]
        show = sys.stderr.isatty() if self.progress is None else self.progress
        bar = _Bar(
            total=counts0["total"],
            initial=done_before,
            disable=not show,
            unit="pt",
            dynamic_ncols=True,
            file=sys.stderr,
        )
        ran: dict[str, int] = {}
        try:
            for pid in todo:
                pt = self.store.point(pid)
                bar.set_postfix_str(
                    f"op {pt['op_id']} {pt['speed_rpm']:g} rpm/{pt['torque_nm']:g} Nm pt {pid}"
                )
                status = self._run_one(pt)
                ran[status] = ran.get(status, 0) + 1
                bar.update(1)
        finally:
            bar.close()
        wall = time.monotonic() - t_wall
        sim = self.executor.sim_elapsed_s
        n = sum(ran.values())
        counts = self.store.counts()
        return {
            "store": str(self.store.path),
            "ran": n,
            "ran_by_status": ran,
            "counts": counts,
            "complete": counts["pending"] == 0 and counts["running"] == 0,
            "wall_s": round(wall, 3),
            "sim_s": round(sim, 3),
            "points_per_min": round(60.0 * n / wall, 2) if wall > 0 and n else 0.0,
            "reconnects": self.session.reconnects,
            "samples": self.session.samples,
            "dropped_samples": self.session.dropped,
            "max_heartbeat_gap_s": round(self.session.max_heartbeat_gap_s, 4),
        }

    def _run_one(self, pt: dict[str, Any]) -> str:
        pid = int(pt["point_id"])
        while True:
            if self.check_status:
                st = self.session.status()
                if _tripped(st):
                    log.warning("plant is in its safe state (%s); resetting and re-arming", st)
                    self.session.recover()
                    self.executor.reset_link()
            attempt = self.store.mark_running(pid, self.executor.sim_time_s)
            try:
                rec = self.executor.run(pt)
                if self.check_status and rec.status == "done" and _tripped(self.session.status()):
                    raise PlantTripped("plant went to its safe state during the point")
            except (TransportError, PlantTripped) as exc:
                log.warning("point %d attempt %d: link fault (%s)", pid, attempt, exc)
                if attempt >= self.max_attempts:
                    self.store.commit_point(
                        PointRecord(
                            point_id=pid,
                            status="failed",
                            reason=f"link fault: {exc}",
                            applied=dict(self.executor.ctrl.applied),
                        ),
                        attempt=attempt,
                    )
                    self._relink()
                    return "failed"
                self._relink()
                continue
            except BenchError as exc:
                log.warning("point %d: %s", pid, exc)
                self.store.commit_point(
                    PointRecord(
                        point_id=pid,
                        status="failed",
                        reason=str(exc),
                        applied=dict(self.executor.ctrl.applied),
                        events=[e.as_dict() for e in self.executor.monitor.clear_events()],
                        trace=self.executor._trace.arrays(),
                    ),
                    attempt=attempt,
                )
                self.executor.go_safe()
                return "failed"
            self.store.commit_point(rec, attempt=attempt)
            log.info("point %d: %s%s", pid, rec.status, f" ({rec.reason})" if rec.reason else "")
            return rec.status

    def _relink(self) -> None:
        """Reconnect after a link fault (re-arming resets a latched watchdog trip)."""
        self.session.reconnect()
        self.executor.reset_link()


@contextlib.contextmanager
def open_link(address: str, plant: PlantSpec) -> Iterator[tuple[Callable[[], Any], bool, str]]:
    """Resolve a plant address into ``(connect, lockstep, address)``.

    ``embedded`` starts a plant server subprocess (stopped on exit);
    ``inproc[://clock]`` serves an in-process :class:`plant.executive.Plant`; ``udp://`` and
    ``can://`` addresses reach a running server. ``connect()`` makes a new
    :class:`plant.client.PlantClient` (called again on reconnects).
    """
    from plant.client import PlantClient

    pl = plant
    if address == "embedded":
        from bench.embedded import EmbeddedPlant

        with EmbeddedPlant(
            model=pl.model,
            clock=pl.clock,
            seed=pl.seed,
            max_speedup=pl.max_speedup,
            stream_hz=pl.stream_hz,
            watchdog_ms=pl.watchdog_ms,
            cal=pl.cal,
        ) as emb:
            addr = emb.address or ""
            yield (
                lambda: PlantClient.connect(addr, timeout_s=2.0, auto_heartbeat=False),
                pl.clock == "lockstep",
                addr,
            )
        return
    if address.startswith("inproc"):
        from plant.executive import Plant

        model = Plant(pl.model, seed=pl.seed)
        clock = address.split("://", 1)[1] if "://" in address else pl.clock
        yield (
            lambda: PlantClient.connect(
                f"inproc://{clock}",
                plant=model,
                timeout_s=2.0,
                auto_heartbeat=False,
                max_speedup=pl.max_speedup,
                watchdog_s=pl.watchdog_ms / 1000.0,
                stream_hz=pl.stream_hz,
            ),
            clock == "lockstep",
            address,
        )
        return
    yield (
        lambda: PlantClient.connect(address, timeout_s=2.0, auto_heartbeat=False),
        pl.clock == "lockstep",
        address,
    )


def run_campaign(
    spec: BenchSpec,
    plan: Any,
    store_path: str | Path,
    *,
    address: str | None = None,
    limit_points: int | None = None,
    force_new: bool = False,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Run (or resume) ``plan`` into the store at ``store_path``.

    Parameters
    ----------
    spec : BenchSpec
        Campaign record, executor settings and plant (the campaign tool's
        ``benchspec.bench_spec`` makes it from a campaign).
    plan : plans.plan.Plan or DataFrame
        The plan, already checked against the campaign.
    store_path : path-like
        Store file; an existing one is resumed (it must belong to this campaign and plan).
    address : str, optional
        Plant address (default: ``spec.plant.address``).
    limit_points : int, optional
        Run at most this many of the points still to run.
    force_new : bool
        Replace an existing store (kept as ``.bak``).
    progress : bool, optional
        Progress bar on stderr (default: when stderr is a terminal).

    Returns
    -------
    dict
        The runner's summary plus ``plant`` (address used) and ``resumed``.

    Raises
    ------
    StoreError
        The store belongs to another campaign file or plan.
    BenchError, TransportError
        The run could not go on.
    """
    p = Path(store_path)
    with _exclusive(p):
        return _run_locked(
            spec,
            plan,
            p,
            address=address,
            limit_points=limit_points,
            force_new=force_new,
            progress=progress,
        )


@contextlib.contextmanager
def _exclusive(store_path: Path) -> Iterator[None]:
    """One bench run per store: an advisory lock on ``<store>.lock`` (released by the kernel
    even when the run is killed)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    store_path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = store_path.with_name(store_path.name + ".lock")
    with open(lock_path, "a+") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise StoreError(f"store {store_path} is in use by another bench run") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _open_store(spec: BenchSpec, plan: Any, p: Path, force_new: bool) -> tuple[Store, bool]:
    """Open (and check) the store for resuming, or create it; returns (store, resumed)."""
    if p.exists() and not force_new:
        store = Store.open(p)
        try:
            store.check_campaign(spec.campaign, plan)
        except BaseException:
            store.close()
            raise
        return store, True
    return Store.create(p, spec.campaign, plan, force_new=force_new), False


def _run_locked(
    spec: BenchSpec,
    plan: Any,
    p: Path,
    *,
    address: str | None,
    limit_points: int | None,
    force_new: bool,
    progress: bool | None,
) -> dict[str, Any]:
    store, resumed = _open_store(spec, plan, p, force_new)
    addr = address or spec.plant.address
    with store:
        counts = store.counts()
        if counts["pending"] + counts["running"] == 0:
            return {
                "store": str(p),
                "ran": 0,
                "ran_by_status": {},
                "counts": counts,
                "complete": True,
                "resumed": resumed,
                "plant": None,
            }
        with (
            open_link(addr, spec.plant) as (connect, lockstep, used),
            BenchSession(connect, lockstep=lockstep) as session,
        ):
            summary = CampaignRunner(
                spec.settings, store, session, limit_points=limit_points, progress=progress
            ).run()
    summary["plant"] = used
    summary["resumed"] = resumed
    return summary
