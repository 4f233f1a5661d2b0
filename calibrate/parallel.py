"""The run's Dask cluster for calibrate's heavy stages (model fitting, dense search).

A run with workers (``calibrate run --workers N`` / ``--scheduler`` / ``[bench] workers``)
opens one cluster (:func:`bench.distributed.connect_cluster`) and makes it the run's with
:func:`using`; the bench stage, :func:`calibrate.fitting.fit_responses` and
:func:`calibrate.optimise.dense.dense_cycle_search` then share it. Without it every call runs
here, in order, exactly as before; Dask is imported only when a cluster is in use.

:func:`run_tasks` is the one way these stages use the cluster: independent calls of a
module-level function, submitted as tasks, results back in call order. A task's result
depends only on its arguments (seeds are arguments, never per worker), so the results are
the serial ones whatever the worker count.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from contextvars import ContextVar
from typing import Any

_CLIENT: ContextVar[Any] = ContextVar("calibrate_cluster_client", default=None)


def active_client() -> Any:
    """The client made the run's by :func:`using` (None: no cluster, run serially)."""
    return _CLIENT.get()


@contextlib.contextmanager
def using(client: Any) -> Iterator[Any]:
    """Make ``client`` (a ``distributed.Client``, or None for serial) the one the heavy
    stages use inside the ``with`` block."""
    token = _CLIENT.set(client)
    try:
        yield client
    finally:
        _CLIENT.reset(token)


def worker_count(client: Any) -> int:
    """Workers of the cluster behind ``client`` (1 without a client)."""
    if client is None:
        return 1
    return max(1, len(client.scheduler_info(n_workers=-1).get("workers", {})))


def run_tasks(
    fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]], client: Any = None
) -> list[Any]:
    """``[fn(*args) for args in calls]``: here, or as Dask tasks on ``client`` (default the
    :func:`active_client`), results in call order.

    ``fn`` must be a module-level function (tasks are pickled by reference). A task that
    raises re-raises here (the first failing one in call order), the others cancelled; a task
    whose worker dies is run again elsewhere (one retry).
    """
    client = client if client is not None else active_client()
    if client is None:
        return [fn(*args) for args in calls]
    futures = [client.submit(fn, *args, pure=False, retries=1) for args in calls]
    try:
        return [f.result() for f in futures]
    finally:
        client.cancel([f for f in futures if not f.done()])


def share(value: Any, client: Any = None) -> Any:
    """``value`` as a task argument: on a cluster, scattered once to every worker (a future
    the tasks resolve to their worker's copy), else the value itself."""
    client = client if client is not None else active_client()
    if client is None:
        return value
    return client.scatter(value, broadcast=True, hash=False)


__all__ = ["active_client", "run_tasks", "share", "using", "worker_count"]
