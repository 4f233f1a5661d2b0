"""The campaign runner: every plan point, in plan order, into the store.

Each point is run by :class:`bench.executor.PointExecutor` (the state machine: enter,
approach, settle, measure, step back, recover, abort). The campaign (:class:`CampaignRunner`)
marks a point running (one small transaction), runs it and commits it (one transaction:
status, means, spreads, evidence, events, trace). A lost link mid-point leaves nothing of the
point in the store: the session reconnects and the point is retried (bounded by
``1 + max_retries`` attempts, also across restarts of the runner).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from tqdm import tqdm

from bench.executor import LimitReaction, PointExecutor
from bench.session import BenchSession, PlantTripped
from bench.settings import BenchSettings, BenchSpec, PlantSpec
from bench.store import PointRecord, Store, StoreBusy
from plant.errors import BenchError, ConfigError, TransportError

__all__ = ["BenchSettings", "CampaignRunner", "PointExecutor", "open_link", "run_campaign"]

log = logging.getLogger(__name__)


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
    reaction : LimitReaction, optional
        What a limit trip leads to (default: step back and re-approach,
        :class:`bench.executor.StepBackReaction`).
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
        reaction: LimitReaction | None = None,
    ) -> None:
        if limit_points is not None and limit_points < 1:
            raise ConfigError(f"--limit-points must be >= 1, got {limit_points}")
        self.s = settings
        self.store = store
        self.session = session
        self.limit_points = limit_points
        self.progress = progress
        self.check_status = check_status
        self.executor = PointExecutor(session, settings, reaction=reaction)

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
        return run_point(
            self.executor,
            self.session,
            pt,
            begin=lambda: self.store.mark_running(pid, self.executor.sim_time_s),
            commit=lambda rec, attempt: self.store.commit_point(rec, attempt=attempt),
            max_attempts=self.max_attempts,
            check_status=self.check_status,
        )


def run_point(
    executor: PointExecutor,
    session: BenchSession,
    pt: Mapping[str, Any],
    *,
    begin: Callable[[], int],
    commit: Callable[[PointRecord, int], None],
    max_attempts: int,
    check_status: bool = True,
) -> str:
    """Run one point with its retries: a link fault (or a watchdog trip) reconnects and
    retries, up to ``max_attempts`` attempts; a bench error records the point failed and
    goes safe. Returns the status committed.

    Parameters
    ----------
    executor, session : PointExecutor, BenchSession
        The plant the point runs on.
    pt : mapping
        The point (``point_id``, ``speed_rpm``, ``torque_nm``, ``target``).
    begin : callable
        Called before each attempt; returns the attempt number (the store marks the point
        running).
    commit : callable
        ``commit(record, attempt)`` keeps the final record.
    max_attempts : int
        Attempts allowed.
    check_status : bool
        Ask the plant for its status before and after the point.
    """
    pid = int(pt["point_id"])
    while True:
        if check_status:
            st = session.status()
            if _tripped(st):
                log.warning("plant is in its safe state (%s); resetting and re-arming", st)
                session.recover()
                executor.reset_link()
        attempt = begin()
        try:
            rec = executor.run(pt)
            if check_status and rec.status == "done" and _tripped(session.status()):
                raise PlantTripped("plant went to its safe state during the point")
        except (TransportError, PlantTripped) as exc:
            log.warning("point %d attempt %d: link fault (%s)", pid, attempt, exc)
            if attempt >= max_attempts:
                failed = PointRecord(
                    point_id=pid,
                    status="failed",
                    reason=f"link fault: {exc}",
                    applied=dict(executor.ctrl.applied),
                )
                commit(failed, attempt)
                _relink(session, executor)
                return "failed"
            _relink(session, executor)
            continue
        except BenchError as exc:
            log.warning("point %d: %s", pid, exc)
            failed = PointRecord(
                point_id=pid,
                status="failed",
                reason=str(exc),
                applied=dict(executor.ctrl.applied),
                events=[e.as_dict() for e in executor.monitor.clear_events()],
                trace=executor.trace_arrays(),
            )
            commit(failed, attempt)
            executor.go_safe()
            return "failed"
        commit(rec, attempt)
        log.info("point %d: %s%s", pid, rec.status, f" ({rec.reason})" if rec.reason else "")
        return rec.status


def _relink(session: BenchSession, executor: PointExecutor) -> None:
    """Reconnect after a link fault (re-arming resets a latched watchdog trip)."""
    session.reconnect()
    executor.reset_link()


@contextlib.contextmanager
def open_link(address: str, plant: PlantSpec) -> Iterator[tuple[Callable[[], Any], bool, str]]:
    """Resolve a plant address into ``(connect, lockstep, address)``.

    ``embedded`` starts a plant server subprocess (stopped on exit);
    ``inproc[://clock]`` serves an in-process :class:`plant.executive.Plant`; ``udp://`` and
    ``can://`` addresses reach a running server. ``connect()`` makes a new
    :class:`plant.link.client.PlantClient` (called again on reconnects).
    """
    pl = plant
    if address == "embedded":
        with embedded_plant(pl, extra_args=pl.serve_args) as emb:
            addr = emb.address or ""
            yield remote_connector(addr), pl.clock == "lockstep", addr
        return
    if address.startswith("inproc"):
        from plant.executive import Plant

        if pl.serve_args:  # an FMU ([plant] fmu): the serve arguments build it
            from plant.serve import served_plant_from_serve_args

            model = served_plant_from_serve_args(pl.serve_args)
        else:
            model = Plant(pl.model, seed=pl.seed)
        yield (*inproc_connector(pl, model, address), address)
        return
    yield remote_connector(address), pl.clock == "lockstep", address


def run_campaign(
    spec: BenchSpec,
    plan: Any,
    store_path: str | Path,
    *,
    address: str | None = None,
    limit_points: int | None = None,
    force_new: bool = False,
    progress: bool | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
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
    workers : int, optional
        Distribute the points over a new Dask ``LocalCluster`` of this many workers, each
        with its own plant (:mod:`bench.distributed`; default ``spec.workers``; neither:
        serial, one plant, no cluster).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler to distribute over instead.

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
            workers=workers if workers is not None else spec.workers,
            scheduler=scheduler,
        )


def embedded_plant(pl: PlantSpec, **options: Any) -> Any:
    """The :class:`bench.embedded.EmbeddedPlant` of ``pl`` (a context manager; ``options``:
    more of its arguments, e.g. ``extra_args`` or ``xcp``)."""
    from bench.embedded import EmbeddedPlant

    return EmbeddedPlant(
        model=pl.model,
        clock=pl.clock,
        seed=pl.seed,
        max_speedup=pl.max_speedup,
        stream_hz=pl.stream_hz,
        watchdog_ms=pl.watchdog_ms,
        cal=pl.cal,
        **options,
    )


def remote_connector(address: str) -> Callable[[], Any]:
    """The connect function of a served plant at ``address`` (``udp://`` or ``can://``)."""

    def connect() -> Any:
        from plant.link.client import PlantClient

        return PlantClient.connect(address, timeout_s=2.0, auto_heartbeat=False)

    return connect


def inproc_connector(pl: PlantSpec, model: Any, address: str) -> tuple[Callable[[], Any], bool]:
    """The connect function of an in-process plant ``model`` (``inproc`` or
    ``inproc://CLOCK``) and whether it runs in lockstep."""
    clock = address.split("://", 1)[1] if "://" in address else pl.clock

    def connect() -> Any:
        from plant.link.client import PlantClient

        return PlantClient.connect(
            f"inproc://{clock}",
            plant=model,
            timeout_s=2.0,
            auto_heartbeat=False,
            max_speedup=pl.max_speedup,
            watchdog_s=pl.watchdog_ms / 1000.0,
            stream_hz=pl.stream_hz,
        )

    return connect, clock == "lockstep"


@contextlib.contextmanager
def _exclusive(store_path: Path) -> Iterator[None]:
    """One bench run per store: an advisory lock on ``<store>.lock`` (released by the kernel
    even when the run is killed; the file is removed when the run ends).

    Raises
    ------
    StoreBusy
        Another bench run holds the lock (bad input: exit 2).
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    store_path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = store_path.with_name(store_path.name + ".lock")
    while True:
        fh = open(lock_path, "a+")  # noqa: SIM115 - held open for the whole run
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise StoreBusy(
                f"store {store_path} is in use by another bench run (lock {lock_path.name})"
            ) from None
        try:  # the file may have been removed by the run that held it: lock the current one
            same = os.fstat(fh.fileno()).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        fh.close()
    try:
        yield
    finally:
        with contextlib.suppress(OSError):  # still holding the lock: a waiter re-checks
            os.unlink(lock_path)
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        fh.close()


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
    workers: int | None = None,
    scheduler: str | None = None,
) -> dict[str, Any]:
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise ConfigError(f"workers must be >= 1, got {workers}", key="--workers")
    addr = address or spec.plant.address
    if spec.plant.calibration not in ("overrides", "xcp"):
        raise ConfigError(
            f"calibration {spec.plant.calibration!r} is not 'overrides' or 'xcp'",
            key="calibration",
        )
    xcp = spec.plant.calibration == "xcp"
    if xcp and (scheduler or workers is not None):
        raise ConfigError(
            "calibration = 'xcp' runs on one plant (one ECU); workers and a scheduler "
            "are not supported with it",
            key="workers",
        )
    with contextlib.ExitStack() as stack:
        client = None
        if scheduler:  # a bad scheduler address is refused before the store is touched
            from bench.distributed import connect_cluster

            client = stack.enter_context(connect_cluster(None, scheduler))
        store, resumed = _open_store(spec, plan, p, force_new)
        stack.enter_context(store)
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
        if xcp:
            from bench.xcpsession import open_xcp_session

            with open_xcp_session(addr, spec.plant, spec.settings) as (session, used):
                summary = CampaignRunner(
                    spec.settings, store, session, limit_points=limit_points, progress=progress
                ).run()
            summary["xcp"] = session.xcp_summary()
        elif client is not None or workers is not None:
            from bench.distributed import DistributedRunner, connect_cluster

            if client is None:
                client = stack.enter_context(connect_cluster(workers))
            summary = DistributedRunner(
                spec, store, client, addr, limit_points=limit_points, progress=progress
            ).run()
            used = addr
        else:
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
