"""One plan point on the plant: the point executor, an explicit state machine.

For each point (:class:`PointExecutor`) the executor walks through the states of
:class:`State`:

``enter``
    when the operating point changes, speed and torque demand ramp to it while the factor
    overrides ramp to the nominal setting (the centre of the factor ranges); in fuel-hold
    mode the fuel that gives the target torque there is found and then held; the approach
    starts from the last safe setting (or the operating point's base after a failed point);
``approach``
    the factor setting approaches the point's target in steps
    (:class:`bench.limits.ApproachSearch`); each intermediate step is held for ``dwell_s``
    while the limits are watched;
``settle`` / ``measure``
    steady state at the target (:class:`bench.steady.SteadyStateDetector`), with the torque
    hold as an extra condition; mean and spread over the measuring window (a measurement
    that drifts goes back to ``settle``);
``step_back`` / ``recover``
    a soft-limit trip (or a torque hold that cannot be kept) while approaching or measuring
    takes the setting back to the last safe one, waits for the channel to recover and
    re-approaches with smaller steps;
``abort``
    the point ends ``infeasible`` with its boundary (the last safe setting), going to the
    safe operating point first where the reaction asks for it.

What a limit trip leads to is decided by the injected :class:`LimitReaction` (default
:class:`StepBackReaction`: step back, retreat further when a slow channel does not recover,
infeasible after ``max_attempts`` trips; a hard-limit trip drops the overrides at once, ramps
to the safe operating point and records the point ``infeasible``). A point that never becomes
steady is ``unstable``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import numpy as np

from bench.control import OperatingPointController
from bench.limits import ApproachSearch, LimitEvent, LimitMonitor
from bench.session import BenchSession, Sample
from bench.settings import BenchSettings, LimitSpec
from bench.steady import Phase, SteadyResult, SteadyStateDetector, window_stats
from bench.store import PointRecord
from plant.errors import BenchError

log = logging.getLogger(__name__)

#: the name a torque hold that cannot be kept is logged and reported under
TORQUE_HOLD = "torque_nm:hold"


class SoftLimitTrip(Exception):
    """A soft limit latched (or the torque hold could not be kept) while armed."""

    def __init__(self, specs: list[LimitSpec], *, torque_hold: bool = False) -> None:
        super().__init__(TORQUE_HOLD if torque_hold else ", ".join(s.key for s in specs))
        self.specs = specs
        self.torque_hold = torque_hold


class HardLimitTrip(Exception):
    """A hard limit latched."""

    def __init__(self, specs: list[LimitSpec]) -> None:
        super().__init__(", ".join(s.key for s in specs))
        self.specs = specs


class State(StrEnum):
    """States of one point run."""

    ENTER = "enter"
    APPROACH = "approach"
    SETTLE = "settle"
    MEASURE = "measure"
    STEP_BACK = "step_back"
    RECOVER = "recover"
    ABORT = "abort"
    DONE = "done"


#: states in which a soft limit (or the torque hold) ends the state
ARMED: frozenset[State] = frozenset({State.APPROACH, State.SETTLE, State.MEASURE})


@dataclass
class PointRun:
    """The state of one point run (what the states and the reaction share).

    Attributes
    ----------
    point_id : int
    target : dict
        The point's factor setting.
    speed, torque : float
        The operating point.
    t0 : float
        Sim time at the start.
    evidence : dict
        What is stored as the point's evidence.
    search : ApproachSearch or None
        The approach (from the ``enter`` state on).
    detector : SteadyStateDetector or None
        The steady-state gate of the current approach.
    fault : SoftLimitTrip or HardLimitTrip or None
        The last limit trip.
    back : dict or None
        The setting ``step_back`` moves to.
    reason : str
        Why the point is aborted.
    go_safe : bool
        ``abort`` first goes to the safe operating point.
    record : PointRecord or None
        The result (set by ``abort`` and the end of ``measure``).
    states : list of State
        The states visited, in order.
    """

    point_id: int
    target: dict[str, float]
    speed: float
    torque: float
    t0: float
    evidence: dict[str, Any]
    search: ApproachSearch | None = None
    detector: SteadyStateDetector | None = None
    fault: SoftLimitTrip | HardLimitTrip | None = None
    back: dict[str, float] | None = None
    reason: str = ""
    go_safe: bool = False
    record: PointRecord | None = None
    states: list[State] = field(default_factory=list)

    def abort(self, reason: str, *, go_safe: bool = False) -> State:
        """End the point infeasible (the reaction's way out); returns :attr:`State.ABORT`."""
        self.reason = reason
        self.go_safe = go_safe
        return State.ABORT


class LimitReaction(Protocol):
    """What the executor does about limit trips (injected into :class:`PointExecutor`).

    Each method gets the executor (for its controller) and the run, and returns the next
    state.
    """

    def on_soft(self, ex: PointExecutor, run: PointRun, trip: SoftLimitTrip) -> State:
        """A soft limit tripped while approaching or measuring."""
        ...

    def after_recover(self, ex: PointExecutor, run: PointRun, recovered: bool) -> State:
        """The ``recover`` state ended (``recovered``: the limits and the torque hold are
        satisfied again)."""
        ...

    def on_hard(self, ex: PointExecutor, run: PointRun, trip: HardLimitTrip) -> State:
        """A hard limit tripped (any state)."""
        ...


class StepBackReaction:
    """The online limit search of AVL CAMEO: step back to the last safe setting, retreat
    further while a slow channel does not recover, re-approach with smaller steps; infeasible
    after ``max_attempts`` trips or when nothing recovers; a hard limit goes safe at once."""

    def on_soft(self, ex: PointExecutor, run: PointRun, trip: SoftLimitTrip) -> State:
        """Step back to the last safe setting (the torque trim too, for a torque hold)."""
        search = _search(run)
        run.back = search.violation()
        if trip.torque_hold:
            ex.ctrl.restore_safe_trim()  # no wound-up trim into the step back
        run.evidence.setdefault("violations", []).append(
            {"time_s": ex.sim_time_s, "limits": str(trip), "lam": search.lam}
        )
        return State.STEP_BACK

    def after_recover(self, ex: PointExecutor, run: PointRun, recovered: bool) -> State:
        """Retreat further, give up, or approach again."""
        search = _search(run)
        if not recovered and search.lam_safe > 0.0:
            # a slow channel: the last "safe" step was not; retreat further
            run.back = search.retreat()
            run.evidence["violations"][-1]["retreated_to"] = search.lam_safe
            return State.STEP_BACK
        if not recovered:
            return run.abort(
                f"soft limit {run.fault} did not recover after stepping back", go_safe=True
            )
        ex.ctrl.mark_safe()
        if search.exhausted:
            return run.abort(f"soft limit {run.fault}: {search.violations} approach attempt(s)")
        return State.APPROACH

    def on_hard(self, ex: PointExecutor, run: PointRun, trip: HardLimitTrip) -> State:
        """Drop everything and go to the safe operating point."""
        run.evidence["hard"] = {"time_s": ex.sim_time_s, "limits": str(trip)}
        return run.abort(f"hard limit {trip}", go_safe=True)


def _search(run: PointRun) -> ApproachSearch:
    if run.search is None:  # pragma: no cover - the enter state makes it before arming
        raise BenchError(f"point {run.point_id}: limit trip before the approach started")
    return run.search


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
    reaction : LimitReaction, optional
        What a limit trip leads to (default :class:`StepBackReaction`).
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

    def __init__(
        self,
        session: BenchSession,
        settings: BenchSettings,
        *,
        reaction: LimitReaction | None = None,
    ) -> None:
        self.session = session
        self.s = settings
        self.reaction: LimitReaction = reaction if reaction is not None else StepBackReaction()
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

    #: Samples without a finite speed and torque skipped before initialising (a plant that
    #: comes back from its safe state may still have NaN samples on the way).
    NAN_SAMPLES_MAX = 50

    def _tick(self) -> Sample:
        s = self.session.next_sample()
        skipped = 0
        while not self._initialised and not all(
            math.isfinite(float(s.values.get(k, math.nan))) for k in ("speed_rpm", "torque_nm")
        ):
            skipped += 1
            if skipped > self.NAN_SAMPLES_MAX:
                raise BenchError(
                    f"the plant streams no speed and torque ({skipped} samples of NaN, "
                    f"safe state: {s.safe}); it cannot be driven to the point"
                )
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
            raise HardLimitTrip(hard)
        if self._soft_armed:
            soft = self.monitor.latched("soft")
            if soft:
                raise SoftLimitTrip(soft)
            self._check_torque_hold(s)
        return s

    def _check_torque_hold(self, s: Sample) -> None:
        """A torque trim at its limit for :attr:`TORQUE_SATURATION_S` means the torque cannot
        be held at this setting (smoke / full-load limiter): treated like a soft limit of the
        approach, logged as an event."""
        if self.ctrl.saturated_for(s.time_s) < self.TORQUE_SATURATION_S:
            return
        self.ctrl.clear_saturation()
        side, value, threshold = self.ctrl.hold_violation(s.values)
        self.monitor.note(LimitEvent(s.time_s, "torque_nm", "soft", side, value, threshold))
        raise SoftLimitTrip([], torque_hold=True)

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
        self.ctrl.clear_saturation()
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

    def go_safe(self) -> None:
        """Hard-limit reaction: overrides dropped at once, ramp to the safe operating point.

        Raises
        ------
        BenchError
            If the hard limits do not recover at the safe point within ``2 * recover_s``.
        """
        self._soft_armed = False
        self.ctrl.safe(self.s.safe_speed_rpm, self.s.safe_torque_nm)
        with self.ctrl.quick_torque(4.0):
            self.session.send(clear_overrides=True)
            if hasattr(self.session, "flush"):
                self.session.flush()
            self._ramp_to_safe()
        self.current_op = None

    def _ramp_to_safe(self) -> None:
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
                return
            if s.time_s > t_end:
                raise BenchError(
                    "hard limit did not recover at the safe operating point: "
                    + ", ".join(x.key for x in self.monitor.latched())
                )
            s = self.session.next_sample()

    def trace_arrays(self) -> dict[str, np.ndarray]:
        """The trace recorded so far in the current point."""
        return self._trace.arrays()

    # ------------------------------------------------------------------ one point
    def run(self, point: Mapping[str, Any]) -> PointRecord:
        """Run one plan point through the states; returns the record to commit.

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
        self.monitor.clear_events()
        self._trace = _Trace(1.0 / self.s.trace_hz)
        self._soft_armed = False
        t0 = self._tick().time_s
        run = PointRun(
            point_id=int(point["point_id"]),
            target={f: float(point["target"][f]) for f in self.s.factors},
            speed=float(point["speed_rpm"]),
            torque=float(point["torque_nm"]),
            t0=t0,
            evidence={"attempt_start_s": t0},
        )
        handlers: dict[State, Callable[[PointRun], State]] = {
            State.ENTER: self._enter,
            State.APPROACH: self._approach,
            State.SETTLE: self._settle,
            State.MEASURE: self._measure,
            State.STEP_BACK: self._step_back,
            State.RECOVER: self._recover_state,
            State.ABORT: self._abort,
        }
        state = State.ENTER
        try:
            while state is not State.DONE:
                run.states.append(state)
                self._soft_armed = state in ARMED
                try:
                    state = handlers[state](run)
                except SoftLimitTrip as trip:
                    self._soft_armed = False
                    run.fault = trip
                    state = self.reaction.on_soft(self, run, trip)
                except HardLimitTrip as trip:
                    self._soft_armed = False
                    run.fault = trip
                    state = self.reaction.on_hard(self, run, trip)
        finally:
            self._soft_armed = False
        if run.record is None:  # pragma: no cover - every way to DONE sets the record
            raise BenchError(f"point {run.point_id}: ended without a result")
        return run.record

    # ------------------------------------------------------------------ states
    def _enter(self, run: PointRun) -> State:
        """Reach the operating point and the start setting; make the approach."""
        if not self._recover():
            self.go_safe()
        if self.current_op != (run.speed, run.torque):
            self._move_op(run.speed, run.torque)
        run.evidence["op_reached_s"] = self.sim_time_s - run.t0
        base = {f: (self._base or self.s.nominal)[f] for f in self.s.factors}
        if not self._last_done:
            # after an infeasible / unstable / failed point the setting in force is at a
            # limit: approach the next point from the operating point's base instead
            self._ramp_factors(base, "return to the base setting")
        applied = dict(self.ctrl.applied)
        start = {f: applied.get(f, base[f]) for f in self.s.factors}
        run.search = ApproachSearch(
            start,
            run.target,
            first_step=1.0 / self.s.approach_steps,
            max_attempts=self.s.max_attempts,
        )
        if not self._recover():
            return run.abort("soft limit or torque hold already violated at the start setting")
        self.ctrl.mark_safe()
        return State.APPROACH

    def _approach(self, run: PointRun) -> State:
        """One approach step; held (and confirmed safe) unless it is the target."""
        search = _search(run)
        run.detector = None  # a new approach: a new steady-state gate
        setting = search.next_setting()
        if setting is None:
            return State.SETTLE
        self._ramp_factors(setting, "factor ramp")
        if search.at_target:
            return State.SETTLE
        self._hold_step()
        search.confirm_safe()
        self.ctrl.mark_safe()
        return State.APPROACH

    def _settle(self, run: PointRun) -> State:
        """Wait for steady state at the target (the gate's settle and window phases)."""
        det = run.detector
        if det is None:
            det = run.detector = SteadyStateDetector(
                self.s.tolerances,
                settle_s=self.s.settle_s,
                window_s=self.s.window_s,
                measure_s=self.s.measure_s,
                timeout_s=self.s.timeout_s,
                extra_check=self.ctrl.torque_ok,
            )
            det.start(self._tick().time_s)
        while True:
            s = self._tick()
            phase = det.update(s.time_s, s.values)
            if det.finished:
                return self._measured(run, det.result())
            if phase is Phase.MEASURING:
                return State.MEASURE

    def _measure(self, run: PointRun) -> State:
        """Average over the measuring window (back to settling if the gate drops out)."""
        det = run.detector
        if det is None:  # pragma: no cover - settle makes it
            return State.SETTLE
        while True:
            s = self._tick()
            phase = det.update(s.time_s, s.values)
            if det.finished:
                return self._measured(run, det.result())
            if phase is not Phase.MEASURING:
                return State.SETTLE

    def _measured(self, run: PointRun, result: SteadyResult) -> State:
        search = _search(run)
        search.confirm_safe()
        ev = run.evidence
        ev.update(result.evidence)
        ev["approach"] = {"violations": search.violations, "steps": search.step}
        if result.stable:
            run.record = self._record(
                run.point_id, "done", run.t0, ev, means=result.means, spreads=result.spreads
            )
        else:
            reason = str(result.evidence.get("reason", "not steady"))
            run.record = self._record(run.point_id, "unstable", run.t0, ev, reason=reason)
        return State.DONE

    def _step_back(self, run: PointRun) -> State:
        """Ramp the factors to the setting the reaction chose."""
        if run.back is not None:
            self._ramp_factors(run.back, "step back")
        return State.RECOVER

    def _recover_state(self, run: PointRun) -> State:
        """Wait for the limits and the torque hold; the reaction decides what follows."""
        return self.reaction.after_recover(self, run, self._recover())

    def _abort(self, run: PointRun) -> State:
        """End the point infeasible at its boundary (the safe operating point first if
        asked)."""
        boundary = run.search.boundary if run.search is not None else None
        if run.go_safe:
            self.go_safe()
        run.record = self._record(
            run.point_id, "infeasible", run.t0, run.evidence, boundary=boundary, reason=run.reason
        )
        return State.DONE

    def _ramp_factors(self, setting: Mapping[str, float], what: str) -> None:
        self.ctrl.set_factors(setting)
        self._wait(lambda s: self.ctrl.factors_done, self.s.timeout_s, what)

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
        evidence["limits_max_beyond_s"] = self.monitor.take_max_beyond()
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
