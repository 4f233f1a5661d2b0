"""The transient bench: one scripted manoeuvre per plan point, its trace into the store.

A steady-state point (:mod:`bench.executor`) approaches an operating point and averages a
steady window; a *transient* point runs a manoeuvre: the plant is put back to its initial
state (``BenchSession.restart_plant``: disarm, reset the simulation, arm), the point's factor
settings and the manoeuvre's initial inputs are set at t = 0, and the manoeuvre's timed
set-points (a :class:`plant.scenario.Scenario`: steps and linear ramps by input name) are
applied on the plant's own clock while every sample is recorded. The responses are computed
from that trace by a function the caller injects (the campaign's response definitions); the
point (status, responses, evidence, limit events, the whole trace) is committed in ONE store
transaction, so a killed run resumes at the first point without a record.

The plant is reached over the plant link like every bench run (``embedded``: a ``python -m
plant serve --model NAME --clock lockstep`` subprocess; ``inproc``: the same server in this
process; ``udp://`` / ``can://``: a running lockstep server). The manoeuvre is timed on the
plant's steps, so the plant must run in ``lockstep``: each sample is one ``Step`` exchange of
``model_rate / record_hz`` base steps and set-points due at a sample time go out before the
next step. The heartbeat thread and the plant's watchdog work as in a steady-state run; a
lost link or a watchdog trip retries the point (:func:`bench.runner.run_point`), a hard limit
ends the manoeuvre (the point is *infeasible*, the plant goes safe and is restarted for the
next point).

Nothing here knows a campaign file: :class:`TransientSpec` is built by the layer above
(the campaign tool adapts its study into it).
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
import pandas as pd

from bench.limits import LimitMonitor
from bench.runner import _exclusive, _open_store, inproc_connector, open_link, run_point
from bench.session import BenchSession, PlantTripped
from bench.settings import CampaignRecord, LimitSpec, PlantSpec
from bench.store import PointRecord, Store
from plant.errors import BenchError, ConfigError, RemoteError
from plant.link.protocol import Code

__all__ = [
    "TransientBench",
    "TransientExecutor",
    "TransientSettings",
    "TransientSpec",
    "run_transient",
]

log = logging.getLogger(__name__)

#: ``responses(trace) -> {name: value}``: the campaign's response definitions (NaN: the
#: manoeuvre did not produce the figure, e.g. the speed never settled -> point unstable)
Responses = Callable[[pd.DataFrame], Mapping[str, float]]


@dataclass(frozen=True)
class TransientSettings:
    """What the transient executor needs.

    Attributes
    ----------
    factors : list of str
        Plant inputs the plan varies (set at t = 0 of every manoeuvre).
    bounds : dict
        Factor name -> (low, high).
    scenario : plant.scenario.Scenario
        The manoeuvre: duration, initial inputs, timed set-points, record rate.
    model_rate_hz : float
        The plant's base step rate (samples are ``model_rate_hz / record_hz`` steps apart).
    limits : list of LimitSpec
        Watched levels; a latched hard level ends the manoeuvre (point infeasible).
    channels : tuple of str
        Channels kept in the stored trace (empty: every measured channel).
    max_retries : int
        Retries of a point after a link fault or a watchdog trip.
    """

    factors: list[str]
    bounds: dict[str, tuple[float, float]]
    scenario: Any
    model_rate_hz: float = 1000.0
    limits: list[LimitSpec] = field(default_factory=list)
    channels: tuple[str, ...] = ()
    max_retries: int = 2

    @property
    def record_hz(self) -> float:
        """Sample rate of the trace (the scenario's ``record_hz``, default 100 Hz)."""
        return float(self.scenario.record_hz or 100.0)

    @property
    def steps_per_sample(self) -> int:
        """Base steps between two samples."""
        n = self.model_rate_hz / self.record_hz
        if n < 1 or abs(n - round(n)) > 1e-9:
            raise ConfigError(
                f"record_hz {self.record_hz:g} must divide the plant's step rate "
                f"{self.model_rate_hz:g} Hz",
                key="record_hz",
            )
        return round(n)


@dataclass(frozen=True)
class TransientSpec:
    """A transient bench run's inputs: campaign record, executor settings, plant."""

    campaign: CampaignRecord
    settings: TransientSettings
    plant: PlantSpec = field(default_factory=PlantSpec)


class _Applied:
    """The setting in force (the face :func:`bench.runner.run_point` reads: ``.applied``)."""

    def __init__(self) -> None:
        self.applied: dict[str, float] = {}


class _Schedule:
    """The manoeuvre's input values over time: steps and linear ramps per input."""

    def __init__(self, scenario: Any, start: Mapping[str, float]) -> None:
        self.start = dict(start)
        self.segments: dict[str, list[tuple[float, float, float, float]]] = {}
        held = dict(start)
        for sp in scenario.setpoints:
            v0 = float(held.get(sp.signal, _number(sp.signal, sp.value)))
            v1 = _number(sp.signal, sp.value)
            self.segments.setdefault(sp.signal, []).append((sp.t_s, sp.t_s + sp.ramp_s, v0, v1))
            held[sp.signal] = v1

    def value(self, name: str, t: float) -> float | None:
        v = self.start.get(name)
        for t0, t1, a, b in self.segments.get(name, ()):
            if t + 1e-9 < t0:
                break
            v = b if t >= t1 or t1 <= t0 else a + (b - a) * (t - t0) / (t1 - t0)
        return v


def _number(name: str, value: Any) -> float:
    if isinstance(value, str):
        raise ConfigError(
            f"manoeuvre input {name} = {value!r}: the bench sets numbers; give the number "
            "of that state",
            key=name,
        )
    return float(value)


class TransientExecutor:
    """Run one manoeuvre per point on a started lockstep :class:`BenchSession`.

    Parameters
    ----------
    session : BenchSession
        Started, ``lockstep=True``.
    settings : TransientSettings
    responses : callable
        ``responses(trace) -> {name: value}`` (the campaign's response definitions).
    """

    def __init__(
        self, session: BenchSession, settings: TransientSettings, responses: Responses
    ) -> None:
        if not session.lockstep:
            raise ConfigError(
                "a transient campaign needs a lockstep plant (its set-points are timed on "
                "the plant's steps); set [bench] clock = 'lockstep'",
                key="clock",
            )
        self.session = session
        self.s = settings
        self.responses = responses
        self.ctrl = _Applied()
        self.monitor = LimitMonitor(settings.limits)
        self.sim_elapsed_s = 0.0
        self.sim_time_s = 0.0
        self._trace: dict[str, list[float]] = {}

    # -- the face run_point uses ---------------------------------------------------------
    def trace_arrays(self) -> dict[str, np.ndarray]:
        """The samples recorded so far in this attempt, per channel."""
        return {k: np.asarray(v, dtype=float) for k, v in self._trace.items()}

    def go_safe(self) -> None:
        """Put the plant in its safe state (disarm: the server trips the plant's own safe
        state); the next point restarts it."""
        client = self.session.client
        if client is None:
            return
        try:
            client.disarm()
        except (RemoteError, OSError) as exc:
            log.info("going safe: %s", exc)

    def reset_link(self) -> None:
        """After a reconnect: nothing of the attempt is kept."""
        self._trace = {}
        self.monitor = LimitMonitor(self.s.limits)

    # -- one point -----------------------------------------------------------------------
    def _set(self, values: Mapping[str, float]) -> None:
        try:
            self.session.client.set_values(values)
        except RemoteError as exc:
            if exc.code in (int(Code.TRIPPED), int(Code.NOT_ARMED)):
                raise PlantTripped(f"the plant refused set-points: {exc}") from exc
            raise
        self.session.sends += 1

    def _record(self, values: Mapping[str, float], inputs: Mapping[str, float]) -> None:
        keep = self.s.channels
        row = {k: v for k, v in values.items() if not keep or k in keep or k == "time_s"}
        row.update(inputs)
        if not self._trace:
            self._trace = {k: [] for k in row}
        for k, col in self._trace.items():
            col.append(float(row.get(k, math.nan)))

    def run(self, pt: Mapping[str, Any]) -> PointRecord:
        """Restart the plant, run the manoeuvre with the point's factor settings, and return
        the record (responses, evidence, trace) for the store."""
        sc, s = self.s.scenario, self.s
        target = {f: float(pt["target"][f]) for f in s.factors}
        self.reset_link()
        self.session.restart_plant()
        start = {k: _number(k, v) for k, v in sc.initial.items()}
        start.update(target)
        sched = _Schedule(sc, start)
        names = list(dict.fromkeys([*start, *(sp.signal for sp in sc.setpoints)]))
        current = {n: v for n in names if (v := sched.value(n, 0.0)) is not None}
        self._set(current)
        self.ctrl.applied = dict(target)
        dt = s.steps_per_sample / s.model_rate_hz
        n = round(sc.duration_s / dt)
        t_wall = time.perf_counter()
        tripped: list[str] = []
        t = 0.0
        for k in range(1, n + 1):
            sample = self.session.next_sample()
            t = sample.time_s
            if abs(t - k * dt) > 0.5 * dt:
                raise BenchError(
                    f"plant time {t:.4f} s after {k} samples (expected {k * dt:.4f} s): "
                    "not restarted at 0, or not stepped in lockstep"
                )
            for ev in self.monitor.update(t, sample.values):
                if ev.level == "hard" and ev.kind == "trip":
                    tripped.append(f"{ev.signal} {ev.value:.4g} beyond {ev.threshold:.4g}")
            if tripped:
                self._record(sample.values, current)
                break
            change = {}
            for name in names:
                v = sched.value(name, t)
                if v is not None and current.get(name) != v:
                    change[name] = v
            if change:  # in force from this sample on (the next step), as the scenario runner
                self._set(change)
                current.update(change)
            self._record(sample.values, current)
        self.sim_elapsed_s += t
        self.sim_time_s = t
        trace = self.trace_arrays()
        events = [e.as_dict() for e in self.monitor.clear_events()]
        evidence: dict[str, Any] = {
            "manoeuvre": sc.name,
            "duration_s": sc.duration_s,
            "samples": len(trace.get("time_s", ())),
            "wall_s": round(time.perf_counter() - t_wall, 4),
        }
        if tripped:
            self.go_safe()
            return PointRecord(
                point_id=int(pt["point_id"]),
                status="infeasible",
                applied=dict(target),
                boundary=dict(target),
                reason="hard limit: " + "; ".join(tripped),
                evidence=evidence,
                events=events,
                trace=trace,
                sim_start_s=0.0,
                sim_end_s=t,
            )
        # the responses of the trace as the store keeps it (float32 channels): recomputing
        # them from the store gives the same numbers
        kept = {
            k: v if k == "time_s" else v.astype(np.float32).astype(float) for k, v in trace.items()
        }
        resp = {k: float(v) for k, v in self.responses(pd.DataFrame(kept)).items()}
        missing = sorted(k for k, v in resp.items() if not math.isfinite(v))
        evidence["responses"] = resp
        return PointRecord(
            point_id=int(pt["point_id"]),
            status="unstable" if missing else "done",
            applied=dict(target),
            reason=f"no value for {', '.join(missing)}" if missing else "",
            means=resp,
            evidence=evidence,
            events=events,
            trace=trace,
            sim_start_s=0.0,
            sim_end_s=t,
        )


def _reset_params(serve_args: tuple[str, ...]) -> dict[str, float]:
    """The ``--param NAME=VALUE`` pairs of serve arguments (the only ones ``inproc`` takes)."""
    out: dict[str, float] = {}
    args = list(serve_args)
    for i, a in enumerate(args):
        if a != "--param":
            if i == 0 or args[i - 1] != "--param":
                raise ConfigError(
                    f"serve argument {a!r}: an inproc family plant takes only --param",
                    key="serve_args",
                )
            continue
        name, _, value = args[i + 1].partition("=") if i + 1 < len(args) else ("", "", "")
        try:
            out[name] = float(value)
        except ValueError:
            raise ConfigError(f"--param {name}={value}: not a number", key="serve_args") from None
    return out


@contextlib.contextmanager
def _link(address: str, plant: PlantSpec) -> Iterator[tuple[Callable[[], Any], bool, str]]:
    """:func:`bench.runner.open_link`, with ``inproc`` serving a plant of the family (the
    car diesel's ``inproc`` is :class:`plant.executive.Plant`)."""
    if not address.startswith("inproc"):
        with open_link(address, plant) as link:
            yield link
        return
    from plant.family import get_plant
    from plant.link.served import ServedPlant

    model = get_plant(plant.model)
    params = _reset_params(plant.serve_args)
    if params:
        model.reset(**params)
    yield (*inproc_connector(plant, ServedPlant(model), address), address)


class TransientBench:
    """The plant link of one or more transient runs: the link and the lockstep session are
    opened on first use (:meth:`open`) and closed on exit, so a campaign's bench run and its
    confirmation runs share one embedded plant (and a run with nothing to do starts none).

    Parameters
    ----------
    spec : TransientSpec
    address : str, optional
        Plant address (default ``spec.plant.address``).
    """

    def __init__(self, spec: TransientSpec, address: str | None = None) -> None:
        self.spec = spec
        self.address = address or spec.plant.address
        self.session: BenchSession | None = None
        self.used: str | None = None
        self._stack: contextlib.ExitStack | None = None

    def __enter__(self) -> TransientBench:
        self._stack = contextlib.ExitStack()
        return self

    def __exit__(self, *exc: object) -> None:
        stack, self._stack = self._stack, None
        self.session = None
        if stack is not None:
            stack.close()

    def open(self) -> tuple[BenchSession, str]:
        """The started lockstep session and the address used (connecting the first time)."""
        if self._stack is None:
            raise BenchError("TransientBench is not entered (use it as a context manager)")
        if self.session is None:
            connect, lockstep, used = self._stack.enter_context(
                _link(self.address, self.spec.plant)
            )
            session = self._stack.enter_context(
                BenchSession(
                    connect,
                    lockstep=lockstep,
                    steps_per_sample=self.spec.settings.steps_per_sample,
                )
            )
            clock = (session.client.info or {}).get("clock")
            if clock not in (None, "lockstep"):
                raise ConfigError(
                    f"plant {used} runs the {clock} clock; a transient campaign needs a "
                    "lockstep plant",
                    key="address",
                )
            self.session, self.used = session, used
        return self.session, str(self.used)


def run_transient(
    spec: TransientSpec,
    plan: pd.DataFrame,
    store_path: str | Path,
    responses: Responses,
    *,
    address: str | None = None,
    limit_points: int | None = None,
    force_new: bool = False,
    progress: bool | None = None,
    bench: TransientBench | None = None,
) -> dict[str, Any]:
    """Run (or resume) a transient plan into the store at ``store_path``.

    Parameters
    ----------
    spec : TransientSpec
    plan : DataFrame
        ``point_id``, ``op_id``, ``speed_rpm``, ``torque_nm`` (the store's operating point:
        one, the manoeuvre) and one column per factor.
    store_path : path-like
        Store file; an existing one is resumed (same campaign file and plan).
    responses : callable
        ``responses(trace) -> {name: value}``.
    address : str, optional
        Plant address (default ``spec.plant.address``).
    limit_points : int, optional
        Run at most this many of the points still to run.
    force_new : bool
        Replace an existing store (kept as ``.bak``).
    progress : bool, optional
        Progress bar on stderr (default: when stderr is a terminal).
    bench : TransientBench, optional
        An entered link to run on (kept open for later runs); default: one of its own for
        this run (``address``).

    Returns
    -------
    dict
        Counts, points run, wall and sim time, link figures, ``plant``, ``resumed``.
    """
    if limit_points is not None and limit_points < 1:
        raise ConfigError(f"--limit-points must be >= 1, got {limit_points}", key="limit_points")
    p = Path(store_path)
    addr = address or spec.plant.address
    with _exclusive(p):
        store, resumed = _open_store(spec, plan, p, force_new)  # type: ignore[arg-type]
        with store:
            counts = store.counts()
            if counts["pending"] + counts["running"] == 0:
                return _summary(store, {}, 0.0, 0.0, None, resumed=resumed, plant=None)
            with contextlib.ExitStack() as stack:
                if bench is None:
                    bench = stack.enter_context(TransientBench(spec, addr))
                session, used = bench.open()
                ex = TransientExecutor(session, spec.settings, responses)
                ran, wall = _run_points(ex, session, store, spec, limit_points, progress)
                return _summary(store, ran, wall, ex.sim_elapsed_s, session, resumed, used)


def _run_points(
    ex: TransientExecutor,
    session: BenchSession,
    store: Store,
    spec: TransientSpec,
    limit_points: int | None,
    progress: bool | None,
) -> tuple[dict[str, int], float]:
    from tqdm import tqdm

    class _Bar(tqdm):  # type: ignore[type-arg]
        monitor_interval = 0

    max_attempts = 1 + spec.settings.max_retries
    todo = store.todo(max_attempts)[:limit_points]
    c0 = store.counts()
    bar = _Bar(
        total=c0["total"],
        initial=c0["total"] - c0["pending"] - c0["running"],
        disable=not (sys.stderr.isatty() if progress is None else progress),
        unit="pt",
        file=sys.stderr,
    )
    ran: dict[str, int] = {}
    t0 = time.monotonic()
    try:
        for pid in todo:
            pt = store.point(pid)
            status = run_point(
                ex,  # type: ignore[arg-type]
                session,
                pt,
                begin=lambda pid=pid: store.mark_running(pid, 0.0),
                commit=lambda rec, attempt: store.commit_point(rec, attempt=attempt),
                max_attempts=max_attempts,
            )
            ran[status] = ran.get(status, 0) + 1
            bar.update(1)
    finally:
        bar.close()
    return ran, time.monotonic() - t0


def _summary(
    store: Store,
    ran: dict[str, int],
    wall: float,
    sim: float,
    session: BenchSession | None,
    resumed: bool,
    plant: str | None,
) -> dict[str, Any]:
    counts = store.counts()
    n = sum(ran.values())
    out: dict[str, Any] = {
        "store": str(store.path),
        "ran": n,
        "ran_by_status": ran,
        "counts": counts,
        "complete": counts["pending"] == 0 and counts["running"] == 0,
        "wall_s": round(wall, 3),
        "sim_s": round(sim, 3),
        "points_per_min": round(60.0 * n / wall, 2) if wall > 0 and n else 0.0,
        "resumed": resumed,
        "plant": plant,
    }
    if session is not None:
        out.update(
            reconnects=session.reconnects,
            samples=session.samples,
            max_heartbeat_gap_s=round(session.max_heartbeat_gap_s, 4),
        )
    return out
