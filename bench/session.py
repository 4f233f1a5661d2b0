"""A bench session on a :class:`plant.link.client.PlantClient`.

The session connects (through a factory, so it can reconnect after a lost link), arms the
plant, feeds the plant's watchdog from a heartbeat thread it owns, delivers measurement
samples to the bench in order (from the stream, or by stepping a lockstep plant), and on exit
or error stops everything it started: heartbeat thread stopped and joined, overrides cleared,
plant disarmed, client closed.

The plant's watchdog stays the independent last line: when the bench process dies, the
heartbeats stop and the plant goes to its safe state on its own.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from plant.errors import (
    BenchError,
    PlantError,
    RemoteError,
    StreamStale,
    ToolkitError,
    TransportError,
    TransportTimeout,
)
from plant.link.protocol import Code, Heartbeat

log = logging.getLogger(__name__)


class PlantTripped(PlantError):
    """The plant went to its safe state (watchdog or its own protection) while the bench was
    running a point; that point's data are invalid and it is retried after recovery."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One measurement: sim time, the measured values (signal name -> value), and whether
    the plant was in its safe state."""

    time_s: float
    values: Mapping[str, float]
    safe: bool = False


def _to_sample(m: Any) -> Sample:
    values = dict(m) if isinstance(m, Mapping) else dict(m.values)
    t = getattr(m, "time_s", None)
    if t is None:
        t = values.get("time_s", math.nan)
    values.setdefault("time_s", float(t))
    return Sample(float(t), values, bool(getattr(m, "safe", False)))


def heartbeat_period(info: Mapping[str, Any], default: float = 0.02) -> float:
    """Wall-clock heartbeat period for a server described by its HELLO ``info``: a fifth of
    the watchdog timeout in wall time (the fast clock divides it by the speed-up cap)."""
    wd = info.get("watchdog_s")
    if not wd:
        return default
    wall = float(wd)
    if info.get("clock") == "fast":
        speedup = float(info.get("max_speedup") or 0.0)
        wall = wall / speedup if speedup > 0 else 0.01
    return max(2e-3, min(0.1, wall / 5.0))


class BenchSession:
    """Owns the link to the plant for one bench run.

    Parameters
    ----------
    connect : callable
        ``connect() -> client`` returning a connected PlantClient-like object (``arm``,
        ``disarm``, ``reset``, ``heartbeat``, ``set``, ``subscribe`` or ``step``, ``status``,
        ``close``).
    lockstep : bool
        Advance the plant with ``client.step(steps_per_sample)`` instead of reading the stream.
    steps_per_sample : int
        Base steps per sample in lockstep (10 = 10 ms at the default 1 kHz).
    heartbeat_s : float
        Wall-clock period of the heartbeat thread.
    stale_s : float
        Wall-clock time without a sample after which the stream is reported stale.
    max_backlog : int
        Samples allowed to queue up when the bench falls behind the stream; older ones are
        dropped (counted in :attr:`dropped`) so that control never acts on stale data.

    Notes
    -----
    Use as a context manager or call :meth:`start` / :meth:`stop`; the heartbeat thread is
    started in :meth:`start` (never in ``__init__``), stopped with an event and joined in
    :meth:`stop`; its exceptions are raised in the owner by :meth:`check` and
    :meth:`next_sample`.
    """

    def __init__(
        self,
        connect: Callable[[], Any],
        *,
        lockstep: bool = False,
        steps_per_sample: int = 10,
        heartbeat_s: float = 0.02,
        stale_s: float = 2.0,
        max_backlog: int = 2,
    ) -> None:
        self._connect = connect
        self.lockstep = bool(lockstep)
        self.steps_per_sample = int(steps_per_sample)
        self.heartbeat_s = float(heartbeat_s)
        self.stale_s = float(stale_s)
        self.max_backlog = int(max_backlog)
        self.client: Any = None
        self._queue: queue.Queue[Sample] = queue.Queue()
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self._hb_error: BaseException | None = None
        self._sub: Any = None
        self.dropped = 0
        self.samples = 0
        self.reconnects = 0
        self.sends = 0
        self.last: Sample | None = None
        self._seen_unsafe_free = False
        self.max_heartbeat_gap_s = 0.0
        self.coalesced = 0
        self._tx_thread: threading.Thread | None = None
        self._tx_cond = threading.Condition()
        self._tx_pending: dict[str, Any] | None = None
        self._tx_busy = False
        self._tx_stop = False
        self._tx_error: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> BenchSession:
        """Connect, arm and start the heartbeat thread and the stream subscription.

        The very first Hello that times out is retried (3 attempts, growing back-off): a plant
        server that has just started on a loaded machine may take seconds to answer. Later
        connects (:meth:`reconnect`) have their own bounded attempts.
        """
        first = not getattr(self, "_connected_once", False)
        self.client = self._connect_patiently() if first else self._connect()
        self._connected_once = True
        info = getattr(self.client, "info", None)
        if isinstance(info, Mapping) and info:
            self.heartbeat_s = min(self.heartbeat_s, heartbeat_period(info))
        try:
            self._arm()
            if not self.lockstep:
                self._queue = queue.Queue()
                self._sub = self.client.subscribe(self._on_measurement)
            self._hb_stop.clear()
            self._hb_error = None
            self._hb_thread = threading.Thread(
                target=self._heartbeat_loop, name="bench-heartbeat", daemon=True
            )
            self._hb_thread.start()
            if not self.lockstep:
                self._tx_stop = False
                self._tx_pending = None
                self._tx_error = None
                self._tx_thread = threading.Thread(
                    target=self._sender_loop, name="bench-setpoints", daemon=True
                )
                self._tx_thread.start()
        except BaseException:
            self._teardown(disarm=False)
            raise
        return self

    def _arm(self) -> None:
        st = self._status()
        if str(st.get("state", "")).lower() == "tripped":
            log.info("plant watchdog trip latched; resetting before arming")
            self.client.reset()
        self.client.arm()
        self._seen_unsafe_free = False
        self._seen_unsafe_free = False

    def _status(self) -> dict[str, Any]:
        try:
            st = self.client.status()
        except TransportError:
            raise
        except (AttributeError, TypeError):  # client without status
            return {}
        return dict(st) if isinstance(st, Mapping) else {}

    def stop(self) -> None:
        """Stop the heartbeat thread, clear overrides, disarm and close (idempotent)."""
        self._teardown(disarm=True)

    def _teardown(self, *, disarm: bool) -> None:
        if self._tx_thread is not None:
            with self._tx_cond:
                self._tx_stop = True
                if not disarm:
                    self._tx_pending = None
                self._tx_cond.notify_all()
            self._tx_thread.join(timeout=5.0)
            self._tx_thread = None
            self._tx_error = None
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=5.0)
            if self._hb_thread.is_alive():  # pragma: no cover - heartbeat stuck in I/O
                log.warning("heartbeat thread did not stop within 5 s")
            self._hb_thread = None
        client, self.client = self.client, None
        if client is None:
            return
        if self._sub is not None:
            unsub = getattr(self._sub, "close", None) or getattr(self._sub, "cancel", None)
            try:
                if callable(unsub):
                    unsub()
                elif hasattr(client, "unsubscribe"):
                    client.unsubscribe(self._sub)
            except TransportError as exc:
                log.debug("unsubscribe failed: %s", exc)
            self._sub = None
        if disarm:
            for action in (lambda: client.set(clear_overrides=True), client.disarm):
                try:
                    action()
                except (ToolkitError, OSError) as exc:
                    log.info("while stopping the session: %s", exc)
                    break
        try:
            client.close()
        except (TransportError, OSError) as exc:
            log.debug("close failed: %s", exc)

    def __enter__(self) -> BenchSession:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _connect_patiently(self, attempts: int = 3, backoff_s: float = 0.5) -> Any:
        for i in range(attempts):
            try:
                return self._connect()
            except TransportTimeout as exc:
                if i == attempts - 1:
                    raise
                log.info("plant did not answer (attempt %d): %s; retrying", i + 1, exc)
                time.sleep(backoff_s * (i + 1))
        raise AssertionError("unreachable")  # pragma: no cover

    def reconnect(self, *, attempts: int = 5, backoff_s: float = 0.2) -> None:
        """Drop the link and connect again (bounded attempts, growing back-off).

        Raises
        ------
        BenchError
            When no attempt succeeded; names the last error.
        """
        self._teardown(disarm=False)
        last: BaseException | None = None
        for i in range(attempts):
            try:
                self.start()
                self.reconnects += 1
                log.info("reconnected to the plant (attempt %d)", i + 1)
                return
            except (TransportError, OSError) as exc:
                last = exc
                log.info("reconnect attempt %d failed: %s", i + 1, exc)
                time.sleep(backoff_s * (i + 1))
        raise BenchError(
            f"lost the plant and could not reconnect after {attempts} attempts: {last}"
        )

    # ------------------------------------------------------------------ heartbeat
    def _heartbeat_loop(self) -> None:
        client = self.client
        beat = client.heartbeat
        transport = getattr(client, "transport", None)
        if transport is not None and callable(getattr(transport, "send", None)):
            # a PlantClient: send fire-and-forget heartbeats (no reply to wait for, so a busy
            # receiver thread cannot delay the next one)
            msg = Heartbeat(no_reply=True)

            def beat() -> None:
                transport.send(msg)

        last = time.monotonic()
        while not self._hb_stop.wait(self.heartbeat_s):
            now = time.monotonic()
            self.max_heartbeat_gap_s = max(self.max_heartbeat_gap_s, now - last)
            last = now
            try:
                beat()
            except (TransportError, OSError) as exc:
                if self._hb_stop.is_set():
                    return
                self._hb_error = exc
                log.info("heartbeat failed: %s", exc)
                return
            except BaseException as exc:
                self._hb_error = exc
                return

    def check(self) -> None:
        """Raise a background error of the heartbeat or sender thread in the owner."""
        if self._tx_error is not None:
            err, self._tx_error = self._tx_error, None
            if isinstance(err, (ToolkitError, OSError)):
                raise err
            raise BenchError(f"set-point sender failed: {err!r}") from err
        if self._hb_error is not None:
            err, self._hb_error = self._hb_error, None
            if isinstance(err, TransportError):
                raise err
            raise BenchError(f"heartbeat thread failed: {err!r}") from err

    # ------------------------------------------------------------------ data
    def _on_measurement(self, m: Any) -> None:
        self._queue.put(_to_sample(m))

    def next_sample(self) -> Sample:
        """The next measurement in order (blocking).

        Raises
        ------
        StreamStale
            No sample within ``stale_s`` (wall clock).
        TransportError
            Heartbeats failed or the link broke.
        """
        self.check()
        if self.client is None:
            raise BenchError("bench session is not started")
        if self.lockstep:
            sample = _to_sample(self.client.step(self.steps_per_sample))
        else:
            try:
                sample = self._queue.get(timeout=self.stale_s)
            except queue.Empty:
                self.check()
                raise StreamStale(f"no measurement from the plant for {self.stale_s} s") from None
            backlog = self._queue.qsize()
            if backlog > self.max_backlog:
                for _ in range(backlog - self.max_backlog):
                    try:
                        sample = self._queue.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        break
        return self._taken(sample)

    def _taken(self, sample: Sample) -> Sample:
        """Count ``sample`` as the latest and return it.

        Raises
        ------
        PlantTripped
            The plant went to its safe state (a safe sample after an unsafe-free one).
        """
        self.samples += 1
        self.last = sample
        if not sample.safe:
            self._seen_unsafe_free = True
        elif self._seen_unsafe_free:
            self._seen_unsafe_free = False
            raise PlantTripped(
                f"the plant went to its safe state at sim time {sample.time_s:.3f} s"
            )
        return sample

    def _set(self, setpoints: Mapping[str, Any]) -> None:
        try:
            self.client.set(**setpoints)
        except RemoteError as exc:
            if exc.code in (int(Code.TRIPPED), int(Code.NOT_ARMED)):
                raise PlantTripped(f"the plant refused set-points: {exc}") from exc
            raise

    def send(self, **setpoints: Any) -> None:
        """Send set-points (``PlantClient.set`` keywords).

        In lockstep the call is synchronous. Otherwise the set-points go to the sender thread
        (latest wins: set-points not yet sent are merged with the new ones, a pending
        ``clear_overrides`` is kept), so the bench loop never waits for a reply; a failure
        is raised by the next :meth:`send`, :meth:`next_sample` or :meth:`check`.
        """
        if self.client is None:
            raise BenchError("bench session is not started")
        self.check()
        self.sends += 1
        if self.lockstep or self._tx_thread is None:
            self._set(setpoints)
            return
        with self._tx_cond:
            pending = self._tx_pending
            if pending is None:
                merged = dict(setpoints)
            else:
                if setpoints.get("clear_overrides") is True:
                    # a clear supersedes overrides not sent yet
                    pending = {k: v for k, v in pending.items() if k != "overrides"}
                merged = {**pending, **setpoints}
                if pending.get("clear_overrides") and not setpoints.get("clear_overrides"):
                    merged["clear_overrides"] = pending["clear_overrides"]
                if (
                    "overrides" in pending
                    and "overrides" in setpoints
                    and not setpoints.get("clear_overrides")
                ):
                    merged["overrides"] = {**pending["overrides"], **setpoints["overrides"]}
                self.coalesced += 1
            self._tx_pending = merged
            self._tx_cond.notify_all()

    def flush(self, timeout_s: float = 5.0) -> None:
        """Wait until every set-point handed to :meth:`send` went out (or raise its error)."""
        deadline = time.monotonic() + timeout_s
        with self._tx_cond:
            while (self._tx_pending is not None or self._tx_busy) and self._tx_error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BenchError(f"set-points not sent within {timeout_s:g} s")
                self._tx_cond.wait(left)
        self.check()

    def _sender_loop(self) -> None:
        while True:
            with self._tx_cond:
                while self._tx_pending is None and not self._tx_stop:
                    self._tx_cond.wait(0.5)
                if self._tx_stop and self._tx_pending is None:
                    return
                sp, self._tx_pending = self._tx_pending, None
                self._tx_busy = True
            try:
                self._set(sp)
            except (ToolkitError, OSError) as exc:
                # kept for the owner; the thread goes on (the owner recovers or reconnects)
                with self._tx_cond:
                    self._tx_error = exc
                    self._tx_busy = False
                    self._tx_pending = None
                    self._tx_cond.notify_all()
                continue
            except BaseException as exc:  # handed to the owner
                with self._tx_cond:
                    self._tx_error = exc
                    self._tx_busy = False
                    self._tx_cond.notify_all()
                return
            with self._tx_cond:
                self._tx_busy = False
                self._tx_cond.notify_all()

    def status(self) -> dict[str, Any]:
        """The plant's status dict ({} if the client has none)."""
        return self._status()

    def restart_plant(self) -> None:
        """Put the plant back to its initial state (engine at idle, sim time 0): disarm,
        reset the simulation, arm. Samples and set-points from before are dropped. A
        lockstep plant then repeats exactly what it did after the first start (the seeded
        noise follows the sim time), which makes a run independent of what ran before."""
        with self._tx_cond:
            self._tx_pending = None
            self._tx_error = None
        st = self._status()
        if str(st.get("state", "")).lower() == "armed":
            self.client.disarm()
        self.client.reset(simulation=True)
        self.client.arm()
        self._seen_unsafe_free = False
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self.last = None

    def recover(self) -> None:
        """Bring a plant that went to its safe state back: disarm, reset, arm (set-points not
        yet sent are dropped)."""
        with self._tx_cond:
            self._tx_pending = None
            self._tx_error = None
        st = self._status()
        if str(st.get("state", "")).lower() == "armed":
            self.client.disarm()
        self.client.reset()
        self.client.arm()
        self._seen_unsafe_free = False
