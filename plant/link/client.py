"""``PlantClient``: one API to a plant over UDP, CAN or in-process.

>>> from plant.executive import Plant                       # doctest: +SKIP
>>> with PlantClient.connect("inproc", plant=Plant()) as c:  # doctest: +SKIP
...     c.arm()
...     c.set(dyno_mode="speed", dyno_value=1500, torque_demand_nm=100)
...     m = c.latest()
...     m.values["torque_nm"]

Addresses: ``udp://host:port``, ``can://interface/channel`` (the CAN transport of
:mod:`plant.link.transport_can`, imported lazily) and ``inproc`` / ``inproc://<clock>`` (an
in-process server around the ``plant`` given, default clock ``fast``; the client owns that
server and stops it on close).

Threads: the transport's receiver thread and the heartbeat thread are started in
:meth:`PlantClient.connect` and stopped (event + join) in :meth:`PlantClient.close`; a failure
in either (or in a subscriber callback) is raised by the next call of the owner.

The stream is never held at its last value: :meth:`PlantClient.latest` raises
:class:`~plant.errors.StreamStale` when the newest sample is older than the allowed age.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

from plant.errors import (
    ConfigError,
    RemoteError,
    StreamStale,
    TransportError,
    TransportTimeout,
)
from plant.link import protocol as P
from plant.link.protocol import Measurement
from plant.link.transport import ClientTransport
from plant.signals import FACTORS, check_values

log = logging.getLogger(__name__)

__all__ = ["Measurement", "PlantClient", "Subscription"]


class Subscription:
    """Handle of a stream callback; :meth:`close` (or ``cancel``) removes it."""

    def __init__(self, client: PlantClient, callback: Callable[[Measurement], Any]) -> None:
        self._client = client
        self.callback = callback

    def close(self) -> None:
        """Stop calling the callback."""
        self._client._unsubscribe(self)

    cancel = close

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_transport(
    address: str,
    *,
    key: bytes | None,
    plant: Any,
    clock: str | None,
    server_options: Mapping[str, Any],
    can_codec: Any = None,
) -> tuple[ClientTransport, Any]:
    if address.startswith("udp://"):
        from plant.link.transport_udp import UdpClientTransport, parse_hostport

        host, port = parse_hostport(address)
        if port == 0:
            raise ConfigError(f"address {address!r}: port 0 is not a server port", key="address")
        return UdpClientTransport(host, port, key=key), None
    if address.startswith("can://"):
        iface, sep, channel = address.removeprefix("can://").partition("/")
        if not iface or not sep:
            raise ConfigError(
                f"CAN address {address!r} must be can://interface/channel", key="address"
            )
        try:
            from plant.link.transport_can import CanClientTransport
        except ImportError as exc:
            raise TransportError(f"CAN support not available: {exc}") from exc
        return CanClientTransport(iface, channel, key=key, can_codec=can_codec), None
    if address == "inproc" or address.startswith("inproc://"):
        if plant is None:
            raise ConfigError("address 'inproc' needs plant=<plant.executive.Plant>", key="address")
        from plant.link.server import PlantServer, ServerConfig
        from plant.link.transport import InprocServerTransport

        mode = address.removeprefix("inproc").removeprefix("://") or clock or "fast"
        st = InprocServerTransport(key=key)
        server = PlantServer(plant, [st], ServerConfig(clock=mode, **dict(server_options)))
        server.start()
        return st.connect(key=key), server
    raise ConfigError(
        f"plant address {address!r} must be udp://host:port, can://interface/channel or inproc",
        key="address",
    )


class PlantClient:
    """Client of a plant server (use :meth:`connect`).

    Parameters
    ----------
    transport : ClientTransport
        Not yet started; the client starts and closes it.
    timeout_s : float
        Default reply timeout.
    auto_heartbeat : bool
        Feed the plant's watchdog from a background thread at a rate derived from the
        server's watchdog timeout, clock and speed-up (see PROTOCOL.md).
    stale_after_s : float, optional
        Default maximum age of :meth:`latest`; default: 20 stream periods (at least 0.25 s)
        for realtime/fast, no limit in lockstep (the stream moves only with steps).
    server : PlantServer, optional
        An in-process server owned by this client (stopped on close).
    """

    def __init__(
        self,
        transport: ClientTransport,
        *,
        timeout_s: float = 1.0,
        auto_heartbeat: bool = True,
        stale_after_s: float | None = None,
        server: Any = None,
    ) -> None:
        if not timeout_s > 0:
            raise ConfigError(f"timeout_s must be positive, got {timeout_s}", key="timeout_s")
        self.transport = transport
        self.timeout_s = float(timeout_s)
        self.auto_heartbeat = auto_heartbeat
        self._stale_arg = stale_after_s
        self.stale_after_s: float | None = stale_after_s
        self._server = server
        self.info: dict[str, Any] = {}
        self._latest: Measurement | None = None
        self._cond = threading.Condition()
        self._subs: list[Subscription] = []
        self._queues: list[queue.SimpleQueue[Measurement]] = []
        self._error: BaseException | None = None
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.heartbeat_interval_s: float | None = None
        self._closed = False
        self._opened = False

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def connect(
        cls,
        address: str,
        *,
        timeout_s: float = 1.0,
        key: bytes | None = None,
        plant: Any = None,
        clock: str | None = None,
        auto_heartbeat: bool = True,
        stale_after_s: float | None = None,
        can_codec: Any = None,
        **server_options: Any,
    ) -> PlantClient:
        """Connect to the plant at ``address`` and start the client's threads.

        Parameters
        ----------
        address : str
            ``udp://host:port``, ``can://interface/channel``, ``inproc`` or
            ``inproc://realtime|fast|lockstep``.
        timeout_s : float
            Reply timeout (:class:`~plant.errors.TransportTimeout` when exceeded).
        key : bytes, optional
            Shared key for authenticated commands (servers started with ``--key``).
        plant : Plant, optional
            The plant of an ``inproc`` server.
        clock : str, optional
            Clock of an ``inproc`` server (default ``fast``).
        auto_heartbeat, stale_after_s
            See the class.
        can_codec : FamilyCodec, optional
            ``can://`` to a family plant other than the car diesel: its database
            (``plant.link.can.family.FamilyCodec(plant)``); its inputs become the names
            :meth:`set_values` accepts.
        **server_options
            Further :class:`plant.link.server.ServerConfig` fields for ``inproc``.

        Raises
        ------
        ConfigError
            Malformed address.
        TransportTimeout
            The server did not answer the HELLO.
        """
        transport, server = _open_transport(
            address,
            key=key,
            plant=plant,
            clock=clock,
            server_options=server_options,
            can_codec=can_codec,
        )
        try:
            client = cls(
                transport,
                timeout_s=timeout_s,
                auto_heartbeat=auto_heartbeat,
                stale_after_s=stale_after_s,
                server=server,
            )
        except BaseException:
            if server is not None:
                server.stop()
            raise
        try:
            client._open()
        except BaseException:
            client.close()
            raise
        if getattr(can_codec, "input_names", None):  # PLANT_INFO carries no names
            client.info.setdefault("setpoints", list(can_codec.input_names))
            client.info.setdefault("signals", list(can_codec.stream_signals))
        return client

    def _open(self) -> None:
        if self._opened:
            return
        self._opened = True
        self.transport.on_measurement = self._on_measurement
        self.transport.start()
        reply = self._call(P.Hello(os.urandom(8)))
        self.info = dict(reply.body or {})
        if self.info.get("signals"):
            layout = P.register_layout(self.info["signals"])  # the plant's own stream layout
            if layout.layout_id != self.info.get("layout"):
                raise TransportError(
                    f"server layout 0x{int(self.info.get('layout') or 0):08x} does not match "
                    f"its signal list (0x{layout.layout_id:08x})"
                )
        if self.info.get("auth"):
            set_session = getattr(self.transport, "set_session", None)
            if set_session is not None:
                set_session(self.info["session"])
        clock = self.info.get("clock", "fast")
        if self._stale_arg is None and clock != "lockstep":
            sh = float(self.info.get("stream_hz") or 100.0)
            self.stale_after_s = max(0.25, 20.0 / sh)
        self._call(P.Subscribe(True))
        if self.auto_heartbeat:
            self.heartbeat_interval_s = self._heartbeat_interval()
            self._hb_thread = threading.Thread(
                target=self._hb_loop, name="plant-heartbeat", daemon=True
            )
            self._hb_thread.start()

    def _heartbeat_interval(self) -> float:
        wd = float(self.info.get("watchdog_s") or 0.3)
        clock = self.info.get("clock", "fast")
        if clock == "lockstep":
            return 1.0  # steps feed the watchdog; heartbeats keep the stream lease
        if clock == "fast":
            speedup = float(self.info.get("max_speedup") or 0.0)
            wall = wd / speedup if speedup > 0 else 0.01
            return max(1e-3, min(0.05, wall / 5.0))
        return max(5e-3, min(0.1, wd / 5.0))

    # -- context manager and close --------------------------------------------------------------
    def __enter__(self) -> PlantClient:
        self._open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the heartbeat and receiver threads, close the link (and an owned server)."""
        if self._closed:
            return
        self._closed = True
        if self._server is not None:  # stop an owned server first: no trip on the way out
            server, self._server = self._server, None
            try:
                server.stop()
            finally:
                self._shutdown_link()
        else:
            self._shutdown_link()
        with self._cond:
            self._cond.notify_all()

    def _shutdown_link(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=5.0)
            self._hb_thread = None
        if self._opened and not self.transport.closed:
            with contextlib.suppress(TransportError):
                self.transport.send(P.Subscribe(False))
        self.transport.close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    # -- background ---------------------------------------------------------------------------
    def _hb_loop(self) -> None:
        interval = self.heartbeat_interval_s or 0.05
        msg = P.Heartbeat(no_reply=True)
        nxt = time.monotonic()
        while not self._hb_stop.is_set():
            try:
                self.transport.send(msg)
            except TransportError as exc:
                if not self._hb_stop.is_set():
                    self._error = exc
                return
            nxt += interval
            delay = nxt - time.monotonic()
            if delay < 0:
                nxt = time.monotonic()
                delay = 0.0
            if self._hb_stop.wait(delay):
                return

    def _on_measurement(self, m: Measurement) -> None:
        with self._cond:
            self._latest = m
            self._cond.notify_all()
        for q in list(self._queues):
            q.put(m)
        for s in list(self._subs):
            try:
                s.callback(m)
            except Exception as exc:
                log.error("stream callback %r failed: %s", s.callback, exc)
                self._error = exc
                self._unsubscribe(s)

    def _raise_background(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise TransportError(f"background failure in the plant client: {err}") from err
        if self._closed:
            raise TransportError("plant client is closed")

    def _call(self, message: Any, timeout_s: float | None = None) -> P.Reply:
        self._raise_background()
        reply = self.transport.request(message, self.timeout_s if timeout_s is None else timeout_s)
        if not reply.ok:
            raise RemoteError(reply.code, reply.message)
        return reply

    # -- commands -----------------------------------------------------------------------------
    def arm(self) -> None:
        """Arm the plant (refused after a watchdog trip until :meth:`reset`)."""
        self._call(P.Arm())

    def disarm(self) -> None:
        """Disarm: the plant goes to its safe state."""
        self._call(P.Disarm())

    def reset(self, *, simulation: bool = False) -> None:
        """Clear a latched watchdog trip; ``simulation=True`` also resets the plant state."""
        self._call(P.Reset(simulation))

    def heartbeat(self) -> None:
        """Feed the watchdog once (synchronously)."""
        self._call(P.Heartbeat())

    def set(
        self,
        *,
        dyno_mode: str | None = None,
        dyno_value: float | None = None,
        torque_demand_nm: float | None = None,
        pedal_pct: float | None = None,
        overrides: Mapping[str, float] | None = None,
        clear_overrides: bool | Iterable[str] = False,
        vehicle_speed_demand_kmh: float | None = None,
        engine_speed_rpm: float | None = None,
        engine_torque_nm: float | None = None,
        wait: bool = True,
    ) -> dict[str, Any]:
        """Send set-points (the keywords of ``Plant.set_inputs``).

        ``wait=False`` sends without waiting for the reply (returns ``{}``; a refusal is then
        only visible in the stream's state and the server's counters) - for a real-time loop
        that must not block on the link.

        Returns
        -------
        dict
            ``{"revision": n, "clamped": [...]}``: the server's input revision (stream samples
            with ``revision >= n`` reflect this set-point) and the clamped signals.

        Raises
        ------
        SignalError
            Unknown override name (naming it) or a non-finite value, before sending.
        RemoteError
            Refused by the plant (not armed, tripped, bad value).
        """
        sp = self._setpoint(
            dyno_mode=dyno_mode,
            dyno_value=dyno_value,
            torque_demand_nm=torque_demand_nm,
            pedal_pct=pedal_pct,
            overrides=overrides,
            clear_overrides=clear_overrides,
            vehicle_speed_demand_kmh=vehicle_speed_demand_kmh,
            engine_speed_rpm=engine_speed_rpm,
            engine_torque_nm=engine_torque_nm,
        )
        if not wait:
            self._raise_background()
            self.transport.send(sp)
            return {}
        return dict(self._call(sp).body or {})

    def set_values(self, values: Mapping[str, float], *, wait: bool = True) -> dict[str, Any]:
        """Set inputs by name on a plant of the family (``python -m plant list`` shows them):
        the names the server's HELLO reply lists under ``setpoints`` (the car diesel: the
        calibration factors, i.e. :meth:`set` ``overrides``).

        Raises
        ------
        SignalError
            A name the plant does not take or a non-finite value, before sending.
        RemoteError
            Refused by the plant.
        """
        sp = self._values_setpoint(values)
        if not wait:
            self._raise_background()
            self.transport.send(sp)
            return {}
        return dict(self._call(sp).body or {})

    def _values_setpoint(self, values: Mapping[str, float]) -> P.SetPoint:
        """A set-point of inputs by name (checked against the plant's ``setpoints``)."""
        check_values(values, self.info.get("setpoints") or FACTORS)
        return P.SetPoint(overrides=tuple((k, float(v)) for k, v in values.items()))

    @staticmethod
    def _setpoint(
        *,
        dyno_mode: str | None = None,
        dyno_value: float | None = None,
        torque_demand_nm: float | None = None,
        pedal_pct: float | None = None,
        overrides: Mapping[str, float] | None = None,
        clear_overrides: bool | Iterable[str] = False,
        vehicle_speed_demand_kmh: float | None = None,
        engine_speed_rpm: float | None = None,
        engine_torque_nm: float | None = None,
    ) -> P.SetPoint:
        """Validate set-point keywords into a :class:`plant.link.protocol.SetPoint`."""
        ov = dict(overrides or {})
        check_values(ov, FACTORS)
        clear: bool | tuple[str, ...]
        if clear_overrides is True or clear_overrides is False:
            clear = bool(clear_overrides)
        else:
            clear = tuple(clear_overrides)
            check_values(dict.fromkeys(clear, 0.0), FACTORS)
        nums = {
            "dyno_value": dyno_value,
            "torque_demand_nm": torque_demand_nm,
            "pedal_pct": pedal_pct,
            "vehicle_speed_demand_kmh": vehicle_speed_demand_kmh,
            "engine_speed_rpm": engine_speed_rpm,
            "engine_torque_nm": engine_torque_nm,
        }
        check_values({k: v for k, v in nums.items() if v is not None}, nums)
        if dyno_mode is not None and dyno_mode not in P.DYNO_MODES:
            raise ConfigError(
                f"dyno_mode {dyno_mode!r} is not one of {', '.join(P.DYNO_MODES)}", key="dyno_mode"
            )
        return P.SetPoint(
            dyno_mode=dyno_mode,
            overrides=tuple(ov.items()),
            clear_overrides=clear,
            **{k: (None if v is None else float(v)) for k, v in nums.items()},
        )

    def status(self) -> dict[str, Any]:
        """State machine, watchdog, limit flags and statistics of the plant."""
        return dict(self._call(P.StatusRequest()).body or {})

    def step(
        self, n: int = 1, *, values: Mapping[str, float] | None = None, **setpoints: Any
    ) -> Measurement:
        """Lockstep: advance ``n`` base steps; returns the measurement after them.

        Long steps are split into chunks of at most half the watchdog timeout (each chunk is
        a step command and feeds the watchdog).

        Parameters
        ----------
        n : int
            Base steps.
        values : mapping, optional
            Inputs by name, as :meth:`set_values` (a plant of the family), applied the same
            way; not together with ``setpoints``.
        **setpoints
            Keywords of :meth:`set`, applied just before the first step in the same round
            trip (a co-simulation exchange).
        """
        if values is not None and setpoints:
            raise ConfigError("step: give values or set-point keywords, not both", key="values")
        sp = self._setpoint(**setpoints) if setpoints else None
        if values:
            sp = self._values_setpoint(values)
        n = int(n)
        if n < 1:
            raise ConfigError(f"step n must be >= 1, got {n}", key="n")
        dt = float(self.info.get("dt_s") or 1e-3)
        wd = float(self.info.get("watchdog_s") or 0.3)
        chunk = max(1, min(P.MAX_STEPS, math.floor(0.5 * wd / dt)))
        m: Measurement | None = None
        while n > 0:
            k = min(n, chunk)
            reply = self._call(P.Step(k, sp), self.timeout_s + k * 2e-4)
            sp = None
            n -= k
            m = reply.measurement
        if m is None:  # pragma: no cover - the server always answers with a measurement
            raise TransportError("step reply without a measurement")
        rm = Measurement(
            m.time_s,
            m.step,
            m.revision,
            m.state,
            m.safe,
            m.values,
            m.counter,
            time.monotonic(),
            m.layout,
        )
        with self._cond:
            if self._latest is None or rm.step >= self._latest.step:
                self._latest = rm
        return rm

    # -- stream -------------------------------------------------------------------------------
    def latest(self, max_age_s: float | None = None) -> Measurement:
        """The newest stream sample.

        Parameters
        ----------
        max_age_s : float, optional
            Refuse a sample older than this (wall seconds since reception); default
            :attr:`stale_after_s`.

        Raises
        ------
        StreamStale
            No sample within ``timeout_s`` of connecting, or the newest one is too old.
        """
        self._raise_background()
        limit = self.stale_after_s if max_age_s is None else max_age_s
        with self._cond:
            if self._latest is None:
                self._cond.wait_for(
                    lambda: self._latest is not None or self._closed, self.timeout_s
                )
            m = self._latest
        if m is None:
            raise StreamStale(f"no measurement received within {self.timeout_s:g} s")
        age = time.monotonic() - m.received_monotonic
        if limit is not None and age > limit:
            raise StreamStale(
                f"measurement stream stale: newest sample is {age:.3f} s old "
                f"(limit {limit:g} s), sim time {m.time_s:.3f} s"
            )
        return m

    def wait_for(self, predicate: Callable[[Measurement], bool], timeout_s: float) -> Measurement:
        """Wait until a stream sample satisfies ``predicate``.

        Raises
        ------
        TransportTimeout
            None did within ``timeout_s`` (wall time).
        """
        for m in self.iter_stream(timeout_s=timeout_s):
            if predicate(m):
                return m
        raise TransportTimeout(f"no sample satisfied the condition within {timeout_s:g} s")

    def subscribe(self, callback: Callable[[Measurement], Any]) -> Subscription:
        """Call ``callback(measurement)`` for every stream sample (receiver thread).

        An exception in the callback removes it and is raised by the next client call.
        """
        self._raise_background()
        s = Subscription(self, callback)
        self._subs.append(s)
        return s

    def _unsubscribe(self, s: Subscription) -> None:
        if s in self._subs:
            self._subs.remove(s)

    def iter_stream(
        self, *, timeout_s: float | None = None, max_gap_s: float | None = None
    ) -> Iterator[Measurement]:
        """Iterate over stream samples as they arrive.

        Parameters
        ----------
        timeout_s : float, optional
            Stop iterating after this long (wall time).
        max_gap_s : float, optional
            Raise :class:`StreamStale` when no sample arrives for this long (default
            :attr:`stale_after_s`, or ``timeout_s`` in lockstep).
        """
        self._raise_background()
        q: queue.SimpleQueue[Measurement] = queue.SimpleQueue()
        self._queues.append(q)
        gap = (
            max_gap_s
            if max_gap_s is not None
            else (self.stale_after_s or timeout_s or self.timeout_s)
        )
        end = None if timeout_s is None else time.monotonic() + timeout_s
        try:
            while True:
                wait = gap
                if end is not None:
                    left = end - time.monotonic()
                    if left <= 0:
                        return
                    wait = min(wait, left)
                try:
                    m = q.get(timeout=wait)
                except queue.Empty:
                    self._raise_background()
                    if end is not None and time.monotonic() >= end:
                        return
                    raise StreamStale(f"no stream sample for {gap:g} s") from None
                yield m
        finally:
            if q in self._queues:
                self._queues.remove(q)

    def stats(self) -> dict[str, Any]:
        """Link statistics of the client (frames, rejections by reason, stream losses)."""
        return self.transport.stats()
