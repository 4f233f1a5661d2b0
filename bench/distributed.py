"""Many virtual benches at once, on Dask distributed.

The plan's remaining points are grouped per operating point (in plan order) and each group is
one Dask task. A worker keeps its own plant (``embedded``: a plant server subprocess per
worker; ``inproc``: an in-process plant; real benches: one address per worker, given as a
comma-separated list indexed by the worker's name) and its own bench session for its whole
life; at the start of every group the plant is put back to its initial state
(:meth:`bench.session.BenchSession.restart_plant`) and a fresh point executor enters the
operating point. So a group's results depend only on the group and the campaign's seed, not
on the worker, the worker count or what ran before: with the lockstep clock a run over 1 or 2
workers stores identical means.

The client is the only writer of the store: each finished group's points are committed one
transaction per point as its result arrives (:meth:`bench.store.Store.commit_point` with
``claim``, which refuses a point that is already final, so no point is ever stored twice).
A worker killed mid-group (even by SIGKILL) loses nothing: the scheduler reschedules its task
on another worker (Dask's own worker-loss handling) and the group runs again from the initial
plant state; a group that keeps killing workers (``distributed.scheduler.allowed-failures``)
is recorded ``failed``. Resuming works as for a serial run, whatever the worker count was.

Nothing here starts a cluster unless asked: :func:`connect_cluster` makes a ``LocalCluster``
of ``workers`` single-threaded worker processes, or connects to ``scheduler``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from bench.executor import PointExecutor
from bench.runner import open_link, run_point
from bench.session import BenchSession
from bench.settings import BenchSpec
from bench.store import PointRecord, Store
from plant.errors import ConfigError

log = logging.getLogger(__name__)

#: addresses a worker can start a plant of its own from
_OWN_PLANT = ("embedded", "inproc")


@dataclass
class GroupResult:
    """What a worker sends back for one operating-point group.

    Attributes
    ----------
    op_id : int
    records : list of (PointRecord, int)
        Each point's final record and the attempt that made it, in run order.
    sim_s : float
        Sim time the group took on the plant.
    wall_s : float
        Wall time on the worker.
    worker : str
        Name of the worker that ran it, ``pid`` its process id.
    samples, dropped, reconnects : int
        Session statistics of the group.
    """

    op_id: int
    records: list[tuple[PointRecord, int]] = field(default_factory=list)
    sim_s: float = 0.0
    wall_s: float = 0.0
    worker: str = ""
    pid: int = 0
    samples: int = 0
    dropped: int = 0
    reconnects: int = 0


# --------------------------------------------------------------------------------- worker side
class _WorkerBench:
    """A worker's plant and bench session (kept for the worker's life)."""

    def __init__(self, spec: BenchSpec, address: str) -> None:
        self.lock = threading.Lock()
        self.spec = spec
        self.address = address
        self._stack = contextlib.ExitStack()
        try:
            connect, lockstep, self.used = self._stack.enter_context(open_link(address, spec.plant))
            self.session = self._stack.enter_context(BenchSession(connect, lockstep=lockstep))
        except BaseException:
            self._stack.close()
            raise

    def close(self) -> None:
        self._stack.close()

    def run_group(self, op_id: int, points: list[dict[str, Any]]) -> GroupResult:
        t_wall = time.monotonic()
        session = self.session
        s0, d0, r0 = session.samples, session.dropped, session.reconnects
        session.restart_plant()
        executor = PointExecutor(session, self.spec.settings)
        out = GroupResult(op_id=op_id)
        max_attempts = 1 + self.spec.settings.max_retries
        _PROGRESS.update(op_id=op_id, points=len(points), done=0, point_id=None)
        for pt in points:
            _PROGRESS["point_id"] = int(pt["point_id"])
            attempts = [int(pt.get("attempts", 0))]

            def begin(attempts: list[int] = attempts) -> int:
                attempts[0] += 1
                return attempts[0]

            run_point(
                executor,
                session,
                pt,
                begin=begin,
                commit=lambda rec, attempt: out.records.append((rec, attempt)),
                max_attempts=max_attempts,
            )
            _PROGRESS["done"] += 1
        _PROGRESS.update(op_id=None, point_id=None)
        out.sim_s = executor.sim_elapsed_s
        out.wall_s = time.monotonic() - t_wall
        out.samples = session.samples - s0
        out.dropped = session.dropped - d0
        out.reconnects = session.reconnects - r0
        return out


_BENCHES: dict[tuple[Any, ...], _WorkerBench] = {}
_BENCHES_LOCK = threading.Lock()
#: what this worker is doing (read by the client for the progress bar, and by tests)
_PROGRESS: dict[str, Any] = {"op_id": None, "points": 0, "done": 0, "point_id": None}


def worker_progress() -> dict[str, Any]:
    """This worker's group in progress: ``op_id`` (None when idle), ``points`` in the
    group, ``done`` of them, the ``point_id`` running, and the worker's ``pid``."""
    return {**_PROGRESS, "pid": os.getpid()}


def _worker_address(address: str) -> str:
    """This worker's plant address: ``embedded`` / ``inproc`` as they are, else one address
    of the comma-separated list, picked by the worker's (integer) name."""
    addresses = [a.strip() for a in address.split(",") if a.strip()]
    if len(addresses) == 1:
        return addresses[0]
    from distributed import get_worker

    name = get_worker().name
    try:
        index = int(name)
    except (TypeError, ValueError):
        raise ConfigError(
            f"worker {name!r}: a list of plant addresses needs workers named 0..N-1",
            key="--plant",
        ) from None
    if not 0 <= index < len(addresses):
        raise ConfigError(
            f"worker {index} has no plant address ({len(addresses)} given)", key="--plant"
        )
    return addresses[index]


def _bench_for(spec: BenchSpec, address: str) -> tuple[tuple[Any, ...], _WorkerBench]:
    """This worker's bench for ``spec.plant`` (started on first use)."""
    addr = _worker_address(address)
    key = (spec.plant, addr)
    with _BENCHES_LOCK:
        bench = _BENCHES.get(key)
        if bench is None:
            for old in list(_BENCHES.values()):  # another plant: the old one is not needed
                old.close()
            _BENCHES.clear()
            bench = _BENCHES[key] = _WorkerBench(spec, addr)
    return key, bench


def warm_up_task(spec: BenchSpec, address: str) -> str:
    """Start this worker's plant and session before the first group (returns its name)."""
    _bench_for(spec, address)
    return str(_worker_name())


def run_group_task(spec: BenchSpec, address: str, op_id: int, points: list[dict[str, Any]]) -> Any:
    """The Dask task: run one operating-point group on this worker's plant."""
    key, bench = _bench_for(spec, address)
    with bench.lock:
        bench.spec = spec
        try:
            res = bench.run_group(op_id, points)
        except BaseException:
            # a plant or link that failed outside a point's own retries: start afresh next
            # time (Dask retries the task once, then the run reports the error)
            _PROGRESS.update(op_id=None, point_id=None)
            with _BENCHES_LOCK:
                _BENCHES.pop(key, None)
            with contextlib.suppress(Exception):
                bench.close()
            raise
    res.worker = str(_worker_name())
    res.pid = os.getpid()
    return res


def _worker_name() -> Any:
    try:
        from distributed import get_worker

        return get_worker().name
    except ValueError:  # pragma: no cover - not on a worker
        return "local"


def close_worker_benches() -> int:
    """Stop this worker's plants and sessions (run on every worker at the end)."""
    with _BENCHES_LOCK:
        n = len(_BENCHES)
        for bench in _BENCHES.values():
            bench.close()
        _BENCHES.clear()
    return n


# --------------------------------------------------------------------------------- client side
@contextlib.contextmanager
def connect_cluster(workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A Dask client: on the scheduler at ``scheduler``, or on a new ``LocalCluster`` of
    ``workers`` single-threaded worker processes (closed on exit) whose BLAS uses this
    process's thread count (:func:`blas_environ`: the same numbers as a serial run).

    Raises
    ------
    ConfigError
        Bad worker count, or a scheduler that cannot be reached (naming the address).
    """
    from distributed import Client, LocalCluster

    if not log.isEnabledFor(logging.DEBUG):
        # the cluster's own INFO chatter (workers coming and going, closed comms) is not news
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler:
        if "://" not in scheduler:
            raise ConfigError(
                f"scheduler address {scheduler!r} is not of the form tcp://HOST:PORT",
                key="--scheduler",
            )
        try:
            client = Client(scheduler, timeout=5, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(
                f"cannot reach the Dask scheduler at {scheduler}: {exc}", key="--scheduler"
            ) from None
        try:
            yield client
        finally:
            client.close()
        return
    n = int(workers or 1)
    if n < 1:
        raise ConfigError(f"workers must be >= 1, got {n}", key="--workers")
    import dask

    environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **blas_environ()}
    with (
        dask.config.set({"distributed.nanny.pre-spawn-environ": environ}),
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.WARNING,
        ) as cluster,
        Client(cluster, set_as_default=False) as client,
    ):
        yield client


#: the thread-count variables Dask sets to 1 in its worker processes by default
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def blas_environ() -> dict[str, str]:
    """Thread settings for local worker processes that give their BLAS the thread count of
    this process (Dask's default is one thread). A BLAS sums in another order with another
    thread count, so without this a model fitted on a worker differs from the serial fit in
    the last bits; with it local workers compute exactly what this process computes.
    Variables this process has set are passed on as they are."""
    n = None
    with contextlib.suppress(Exception):  # threadpoolctl comes with scikit-learn
        from threadpoolctl import threadpool_info

        counts = [int(p["num_threads"]) for p in threadpool_info() if p["user_api"] == "blas"]
        n = max(counts) if counts else None
    out = {k: os.environ[k] for k in _THREAD_VARS if k in os.environ}
    if n is not None:
        for k in _THREAD_VARS:
            out.setdefault(k, str(n))
    return out


def group_points(store: Store, todo: list[int]) -> list[tuple[int, list[dict[str, Any]]]]:
    """The points to run, grouped per operating point (groups and points in plan order)."""
    groups: dict[int, list[dict[str, Any]]] = {}
    for pid in todo:
        pt = store.point(pid)
        groups.setdefault(int(pt["op_id"]), []).append(pt)
    return list(groups.items())


class DistributedRunner:
    """Run a store's remaining points over a Dask cluster; the client commits every point.

    Parameters
    ----------
    spec : BenchSpec
        Campaign record, settings and plant.
    store : Store
        Open (writable) store.
    client : distributed.Client
        Client of the cluster.
    address : str
        Plant address for the workers (``embedded``, ``inproc[://clock]`` or one address per
        worker, comma-separated).
    limit_points : int, optional
        Run at most this many of the points still to run.
    progress : bool, optional
        Progress bar on stderr over all workers (default: only on a terminal).
    """

    #: how often (wall seconds) the client looks at the workers' progress
    POLL_S = 0.5

    def __init__(
        self,
        spec: BenchSpec,
        store: Store,
        client: Any,
        address: str,
        *,
        limit_points: int | None = None,
        progress: bool | None = None,
    ) -> None:
        if limit_points is not None and limit_points < 1:
            raise ConfigError(f"--limit-points must be >= 1, got {limit_points}")
        self.spec = spec
        self.store = store
        self.client = client
        self.address = address
        self.limit_points = limit_points
        self.progress = progress

    def run(self) -> dict[str, Any]:
        """Run; returns the summary (as :meth:`bench.runner.CampaignRunner.run`, plus
        ``workers``, per-worker point counts and ``startup_s``, the time the workers took to
        start their plants; ``wall_s`` is the time from then on)."""
        n_workers = len(self.client.scheduler_info(n_workers=-1).get("workers", {}))
        one_bench = "," not in self.address and not self.address.startswith(_OWN_PLANT)
        if one_bench and n_workers > 1:
            raise ConfigError(
                f"plant {self.address!r} is one bench: with {n_workers} workers give one "
                "address per worker (comma-separated), or use embedded / inproc",
                key="--plant",
            )
        todo = self.store.todo(1 + self.spec.settings.max_retries)
        if self.limit_points is not None:
            todo = todo[: self.limit_points]
        groups = group_points(self.store, todo)
        bar, initial = _progress_bar(self.store, self.progress)
        stats: dict[str, Any] = {"ran": {}, "sim_s": 0.0, "samples": 0, "dropped": 0}
        stats.update({"reconnects": 0, "by_worker": {}, "worker_wall_s": 0.0, "commit_s": 0.0})
        futures: dict[Any, tuple[int, list[dict[str, Any]]]] = {}
        t_start = t_wall = time.monotonic()
        try:
            if groups:
                self._warm_up()
            t_wall = time.monotonic()
            futures = {
                self.client.submit(
                    run_group_task, self.spec, self.address, op_id, pts, pure=False, retries=1
                ): (op_id, pts)
                for op_id, pts in groups
            }
            self._drain(futures, bar, initial, stats)
            wall = time.monotonic() - t_wall
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
        finally:
            bar.close()
            with contextlib.suppress(Exception):
                self.client.run(close_worker_benches)
        summary = self._summary(stats, wall)
        summary["workers"] = n_workers
        summary["startup_s"] = round(t_wall - t_start, 3)
        return summary

    def _drain(
        self,
        futures: dict[Any, tuple[int, list[dict[str, Any]]]],
        bar: Any,
        initial: int,
        stats: dict[str, Any],
    ) -> None:
        """Commit the groups as they finish; keep the bar on the points done everywhere."""
        from distributed import as_completed

        committed = 0
        ready = as_completed(list(futures), loop=self.client.loop)
        while not ready.is_empty():
            batch = ready.next_batch(block=False) if ready.has_ready() else []
            for fut in batch:
                op_id, pts = futures[fut]
                self._collect(fut, op_id, pts, stats)
                committed += len(pts)
            if not batch:
                time.sleep(self.POLL_S)
            if not bar.disable:
                # points finished on the workers but not yet sent back count too
                bar.n = initial + committed + self._in_flight()
                bar.refresh()

    def _warm_up(self) -> None:
        """Start every worker's plant at once, before the timed part (a worker that is lost
        meanwhile lets another one take its warm-up task)."""
        workers = list(self.client.scheduler_info(n_workers=-1).get("workers", {}))
        futs = [
            self.client.submit(
                warm_up_task,
                self.spec,
                self.address,
                workers=[w],
                allow_other_workers=True,
                pure=False,
            )
            for w in workers
        ]
        self.client.gather(futs)

    def _in_flight(self) -> int:
        """Points finished in the groups the workers are running now."""
        try:
            states = self.client.run(worker_progress, on_error="ignore")
        except Exception:  # a worker going away mid-poll: no progress figure this time
            return 0
        return sum(int(st["done"]) for st in states.values() if st.get("op_id") is not None)

    def _collect(
        self, fut: Any, op_id: int, pts: list[dict[str, Any]], stats: dict[str, Any]
    ) -> None:
        """Commit one group's points (one transaction each), or record them failed when the
        group kept killing workers."""
        from distributed.scheduler import KilledWorker

        try:
            res: GroupResult = fut.result()
        except KilledWorker as exc:
            log.warning("operating point %d: workers lost running it (%s)", op_id, exc)
            res = GroupResult(op_id=op_id)
            for pt in pts:
                rec = PointRecord(
                    point_id=int(pt["point_id"]),
                    status="failed",
                    reason=f"worker lost while running it, retries exhausted: {exc}",
                )
                res.records.append((rec, int(pt.get("attempts", 0)) + 1))
        t0 = time.perf_counter()
        for rec, attempt in res.records:
            if self.store.point(rec.point_id)["status"] not in ("pending", "running"):
                log.warning("point %d is already stored; result not committed", rec.point_id)
                continue
            self.store.commit_point(rec, attempt=attempt, claim=True)
            stats["ran"][rec.status] = stats["ran"].get(rec.status, 0) + 1
        stats["commit_s"] += time.perf_counter() - t0
        stats["worker_wall_s"] += res.wall_s
        for k in ("sim_s", "samples", "dropped", "reconnects"):
            stats[k] += getattr(res, k)
        if res.worker:
            by = stats["by_worker"]
            by[res.worker] = by.get(res.worker, 0) + len(res.records)

    def _summary(self, stats: dict[str, Any], wall: float) -> dict[str, Any]:
        n = sum(stats["ran"].values())
        counts = self.store.counts()
        return {
            "store": str(self.store.path),
            "ran": n,
            "ran_by_status": stats["ran"],
            "counts": counts,
            "complete": counts["pending"] == 0 and counts["running"] == 0,
            "wall_s": round(wall, 3),
            "sim_s": round(stats["sim_s"], 3),
            "points_per_min": round(60.0 * n / wall, 2) if wall > 0 and n else 0.0,
            "reconnects": stats["reconnects"],
            "samples": stats["samples"],
            "dropped_samples": stats["dropped"],
            "points_by_worker": stats["by_worker"],
            # the cost figures of the single writer: wall time of the groups on the workers
            # and of the client's commits
            "worker_wall_s": round(stats["worker_wall_s"], 3),
            "commit_s": round(stats["commit_s"], 4),
        }


def _progress_bar(store: Store, progress: bool | None) -> tuple[Any, int]:
    """A tqdm bar over all points (and the number already final when it starts)."""
    from tqdm import tqdm

    class _Bar(tqdm):  # type: ignore[type-arg]
        monitor_interval = 0  # no tqdm monitor thread (threads are owned and joined)

    counts = store.counts()
    show = sys.stderr.isatty() if progress is None else progress
    initial = counts["total"] - counts["pending"] - counts["running"]
    bar = _Bar(
        total=counts["total"],
        initial=initial,
        disable=not show,
        unit="pt",
        dynamic_ncols=True,
        file=sys.stderr,
    )
    return bar, initial


def check_workers(workers: Any) -> int | None:
    """Validate a worker count (None stays None: no cluster)."""
    if workers is None:
        return None
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}", key="--workers")
    return workers


__all__ = [
    "DistributedRunner",
    "GroupResult",
    "blas_environ",
    "check_workers",
    "close_worker_benches",
    "connect_cluster",
    "group_points",
    "run_group_task",
    "warm_up_task",
    "worker_progress",
]
