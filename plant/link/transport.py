"""Transport base classes for the plant server and :class:`plant.link.client.PlantClient`.

The python-can ``_recv_internal`` pattern: the public methods of the base classes do the
closed-state checks, counters (received, sent, rejected by reason), timeouts and the client's
receiver thread once; a concrete transport implements a few narrow private hooks.

Messages are the dataclasses of :mod:`plant.link.protocol` (``SetPoint``, ``Heartbeat``, ``Arm``,
``Step``, ``Reply``, ``Measurement`` ...), whatever the wire format: the UDP transport frames
them with :mod:`plant.link.protocol`, a CAN transport maps them to DBC messages.

Server side - :class:`ServerTransport`
--------------------------------------
The server (single runner thread) calls ``start()``, then repeatedly ``poll(timeout)`` ->
list of :class:`Inbound` (commands to execute), ``reply(inbound, reply)`` for each, and
``publish(measurement)`` at the stream rate; finally ``close()``. Hooks to implement::

    _start_internal() -> None
    _close_internal() -> None
    _recv_internal(timeout: float) -> tuple[payload, peer] | None   # block <= timeout
    _send_internal(payload, peer) -> None
    _decode_internal(payload, peer) -> Inbound | None   # raise FrameError(reason) to reject
    _encode_reply(inbound, reply) -> Iterable[tuple[payload, peer]]
    _encode_measurement(measurement) -> Iterable[tuple[payload, peer]]

``payload`` is whatever the medium carries (``bytes`` for UDP, ``can.Message`` for CAN) and
``peer`` identifies the sender/destination (an address tuple, or ``None`` on a bus). A
``FrameError`` raised by ``_decode_internal`` is counted under ``rejected.<reason>`` and
changes no state. Optional: ``subscribe(peer, on)`` (stream subscription of a peer) and
``new_session(peer)`` (authentication; returns a dict merged into the HELLO reply).

Client side - :class:`ClientTransport`
--------------------------------------
``start()`` starts the receiver thread, ``request(message, timeout_s)`` -> ``Reply`` (raises
:class:`~plant.errors.TransportTimeout`), ``send(message)`` (no reply expected), measurements
go to the callable in ``on_measurement``; ``close()`` stops and joins the thread. A failure in
the receiver thread is kept and raised by the next ``request``/``check`` (background errors
reach the owner). Hooks::

    _start_internal(); _close_internal()
    _recv_internal(timeout: float) -> payload | None
    _send_internal(payload) -> None
    _encode_request(message) -> tuple[payload, key]   # key matches the reply (its counter)
    _decode_internal(payload) -> Reply | Measurement | None   # raise FrameError to reject

What :class:`plant.link.client.PlantClient` sends: ``Hello`` first (the reply ``body`` is the
server's info dict: ``clock``, ``dt_s``, ``stream_hz``, ``watchdog_s``, ``max_speedup`` ...;
a transport without request/response may synthesise it), then ``Subscribe(True)``, then
commands; ``Heartbeat(no_reply=True)`` via ``send`` from its heartbeat thread. A ``Reply`` with
a non-zero ``code`` becomes :class:`~plant.errors.RemoteError`.

Other transports (imported lazily by the CLI and the client)
------------------------------------------------------------
``plant.link.transport_can`` provides ``CanServerTransport(interface, channel)`` (a
:class:`ServerTransport`) for ``python -m plant serve --can INTERFACE/CHANNEL`` and
``CanClientTransport(interface, channel, key=None)`` (a :class:`ClientTransport`) for
``can://interface/channel`` addresses.

The datagram transports (:class:`DatagramServerTransport`, :class:`DatagramClientTransport`)
implement the codec hooks with :mod:`plant.link.protocol` (counters, E2E sequence checks, HMAC
sessions, subscriptions) and leave only the socket hooks; the in-process pair
(:class:`InprocServerTransport` / :class:`InprocClientTransport`) carries the same datagrams
through queues.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from plant.errors import FrameError, TransportError, TransportTimeout
from plant.link import protocol as P
from plant.link.auth import Signer, Verifier

log = logging.getLogger(__name__)


@dataclass
class Inbound:
    """A command received by a server transport.

    Attributes
    ----------
    message : protocol message
        The decoded command.
    peer : object
        Sender (for the reply).
    counter : int
        The frame counter (the reply echoes it).
    transport : ServerTransport
        The transport it came through.
    received_monotonic : float
        ``time.monotonic()`` at reception.
    extra : dict
        Transport data merged into the reply body (HELLO: the session).
    """

    message: Any
    peer: Any
    counter: int
    transport: ServerTransport
    received_monotonic: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


class ServerTransport(ABC):
    """Base of every server-side transport (see the module docstring for the hooks)."""

    #: URL-like scheme shown in ``address`` (``udp``, ``can``, ``inproc``).
    scheme = "transport"

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self._started = False
        self._closed = False

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Open the medium (bind the socket, open the bus)."""
        if self._closed:
            raise TransportError(f"{type(self).__name__} is closed")
        if not self._started:
            self._start_internal()
            self._started = True

    def close(self) -> None:
        """Close the medium; idempotent."""
        if self._started and not self._closed:
            try:
                self._close_internal()
            finally:
                self._closed = True
        self._closed = True

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def address(self) -> str:
        """Address clients use to reach this transport."""
        return f"{self.scheme}://"

    def __enter__(self) -> ServerTransport:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError(f"{type(self).__name__} is closed")
        if not self._started:
            raise TransportError(f"{type(self).__name__} is not started")

    # -- server API -----------------------------------------------------------------------------
    def poll(self, timeout: float = 0.0, *, max_batch: int = 64) -> list[Inbound]:
        """Receive pending commands, waiting up to ``timeout`` for the first one.

        Rejected frames are counted (``rejected.<reason>``) and dropped.
        """
        self._check_open()
        out: list[Inbound] = []
        t = max(0.0, timeout)
        while len(out) < max_batch:
            got = self._recv_internal(t)
            if got is None:
                break
            t = 0.0
            payload, peer = got
            self.counters["rx"] += 1
            try:
                inbound = self._decode_internal(payload, peer)
            except FrameError as exc:
                self.counters[f"rejected.{exc.reason}"] += 1
                log.debug("%s: rejected frame from %s: %s", self.scheme, peer, exc)
                continue
            if inbound is not None:
                out.append(inbound)
        return out

    def reply(self, inbound: Inbound, reply: P.Reply) -> None:
        """Send ``reply`` to the sender of ``inbound``."""
        if self._closed:
            return
        for payload, peer in self._encode_reply(inbound, reply):
            self._send(payload, peer)

    def publish(self, measurement: P.Measurement) -> None:
        """Publish one stream sample to every subscriber."""
        if self._closed:
            return
        for payload, peer in self._encode_measurement(measurement):
            self._send(payload, peer)
            self.counters["stream_tx"] += 1

    def subscribe(self, peer: Any, on: bool) -> None:  # noqa: B027 - optional hook
        """Add (``on``) or remove ``peer`` from the stream; the base streams to nobody."""

    def new_session(self, peer: Any) -> dict[str, Any]:
        """Start a session for ``peer`` (HELLO); returns data for the reply body."""
        return {}

    def stats(self) -> dict[str, Any]:
        """Counters: rx, tx, stream_tx, tx_error and ``rejected.<reason>``."""
        return dict(self.counters)

    def _send(self, payload: Any, peer: Any) -> None:
        try:
            self._send_internal(payload, peer)
            self.counters["tx"] += 1
        except OSError as exc:
            self.counters["tx_error"] += 1
            log.debug("%s: send to %s failed: %s", self.scheme, peer, exc)

    # -- hooks --------------------------------------------------------------------------------
    @abstractmethod
    def _start_internal(self) -> None: ...

    @abstractmethod
    def _close_internal(self) -> None: ...

    @abstractmethod
    def _recv_internal(self, timeout: float) -> tuple[Any, Any] | None: ...

    @abstractmethod
    def _send_internal(self, payload: Any, peer: Any) -> None: ...

    @abstractmethod
    def _decode_internal(self, payload: Any, peer: Any) -> Inbound | None: ...

    @abstractmethod
    def _encode_reply(self, inbound: Inbound, reply: P.Reply) -> Iterable[tuple[Any, Any]]: ...

    @abstractmethod
    def _encode_measurement(self, measurement: P.Measurement) -> Iterable[tuple[Any, Any]]: ...


class _Waiter:
    """One pending request: a pre-acquired lock released by the receiver (cheaper than an
    Event on the reply path)."""

    __slots__ = ("_lock", "reply")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()
        self.reply: P.Reply | None = None

    def set(self) -> None:
        with contextlib.suppress(RuntimeError):  # already released
            self._lock.release()

    def wait(self, timeout: float) -> bool:
        return self._lock.acquire(timeout=max(0.0, timeout))


class ClientTransport(ABC):
    """Base of every client-side transport (see the module docstring for the hooks)."""

    scheme = "transport"

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self.on_measurement: Callable[[P.Measurement], None] | None = None
        self._waiters: dict[Any, _Waiter] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._started = False
        self._closed = False

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Open the medium and start the receiver thread."""
        if self._closed:
            raise TransportError(f"{type(self).__name__} is closed")
        if self._started:
            return
        self._start_internal()
        self._started = True
        self._thread = threading.Thread(
            target=self._rx_loop, name=f"{self.scheme}-client-rx", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        """Stop and join the receiver thread, close the medium; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._started:
            self._close_internal()
        with self._lock:
            for w in self._waiters.values():
                w.set()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def check(self) -> None:
        """Raise the receiver thread's failure, or a closed/not-started error."""
        if self._error is not None:
            err = self._error
            raise TransportError(f"{self.scheme} receiver failed: {err}") from err
        if self._closed:
            raise TransportError(f"{type(self).__name__} is closed")
        if not self._started:
            raise TransportError(f"{type(self).__name__} is not started")

    # -- client API ---------------------------------------------------------------------------
    def request(self, message: Any, timeout_s: float) -> P.Reply:
        """Send ``message`` and wait for its reply.

        Raises
        ------
        TransportTimeout
            No reply within ``timeout_s``.
        TransportError
            Closed transport, send failure or a failed receiver thread.
        """
        self.check()
        waiter = _Waiter()
        with self._send_lock:
            payload, key = self._encode_request(message)
            with self._lock:
                self._waiters[key] = waiter
            try:
                self._send_internal(payload)
            except OSError as exc:
                with self._lock:
                    self._waiters.pop(key, None)
                raise TransportError(f"{self.scheme}: send failed: {exc}") from exc
        self.counters["tx"] += 1
        ok = waiter.wait(timeout_s)
        with self._lock:
            self._waiters.pop(key, None)
        if waiter.reply is not None:
            return waiter.reply
        self.check()
        if not ok:
            self.counters["timeout"] += 1
            raise TransportTimeout(
                f"{self.scheme}: no reply to {type(message).__name__} within {timeout_s:g} s"
            )
        raise TransportError(f"{self.scheme}: transport closed while waiting")  # pragma: no cover

    def send(self, message: Any) -> None:
        """Send ``message`` without waiting for a reply."""
        self.check()
        with self._send_lock:
            payload, _ = self._encode_request(message)
            try:
                self._send_internal(payload)
            except OSError as exc:
                raise TransportError(f"{self.scheme}: send failed: {exc}") from exc
        self.counters["tx"] += 1

    def stats(self) -> dict[str, Any]:
        """Counters: tx, rx, stream, replies, timeout, late_reply, ``rejected.<reason>``, and
        the stream's E2E classification."""
        return dict(self.counters)

    # -- receiver thread ------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        try:
            while not self._stop.is_set():
                payload = self._recv_internal(0.05)
                if payload is None:
                    continue
                self.counters["rx"] += 1
                try:
                    msg = self._decode_internal(payload)
                except FrameError as exc:
                    self.counters[f"rejected.{exc.reason}"] += 1
                    continue
                if msg is None:
                    continue
                if isinstance(msg, P.Reply):
                    self.counters["replies"] += 1
                    with self._lock:
                        w = self._waiters.get(msg.request_counter)
                    if w is None:
                        self.counters["late_reply"] += 1
                        continue
                    w.reply = msg
                    w.set()
                elif isinstance(msg, P.Measurement):
                    self.counters["stream"] += 1
                    cb = self.on_measurement
                    if cb is not None:
                        cb(msg)
        except BaseException as exc:
            if not self._stop.is_set():
                log.error("%s receiver thread failed: %s", self.scheme, exc)
                self._error = exc
            with self._lock:
                for w in self._waiters.values():
                    w.set()

    # -- hooks --------------------------------------------------------------------------------
    @abstractmethod
    def _start_internal(self) -> None: ...

    @abstractmethod
    def _close_internal(self) -> None: ...

    @abstractmethod
    def _recv_internal(self, timeout: float) -> Any | None: ...

    @abstractmethod
    def _send_internal(self, payload: Any) -> None: ...

    @abstractmethod
    def _encode_request(self, message: Any) -> tuple[Any, Any]: ...

    @abstractmethod
    def _decode_internal(self, payload: Any) -> P.Reply | P.Measurement | None: ...


# =============================================================================================
# datagram transports (UDP and in-process share the protocol logic)
# =============================================================================================
@dataclass
class _Peer:
    seq: P.SequenceChecker = field(default_factory=P.SequenceChecker)
    reply_counter: int = 0
    stream_counter: int = 0
    subscribed: bool = False
    last_seen: float = 0.0


class DatagramServerTransport(ServerTransport):
    """Server transport speaking :mod:`plant.link.protocol` datagrams (UDP, in-process).

    Per peer it keeps the E2E sequence check of incoming commands, its own outgoing counter
    and the stream subscription; with a ``key`` every command except HELLO must be
    authenticated (HMAC-SHA256, replays refused).

    Parameters
    ----------
    key : bytes, optional
        Shared key; commands are then authenticated.
    lease_s : float
        A subscriber not heard from for this long (wall time) stops receiving the stream.
    max_peers : int
        Peers remembered (oldest forgotten first).
    """

    def __init__(
        self, *, key: bytes | None = None, lease_s: float = 10.0, max_peers: int = 64
    ) -> None:
        super().__init__()
        self._verifier = Verifier(key) if key else None
        self.lease_s = float(lease_s)
        self.max_peers = int(max_peers)
        self._peers: dict[Any, _Peer] = {}

    @property
    def authenticated(self) -> bool:
        """Commands must carry a valid HMAC."""
        return self._verifier is not None

    def _peer(self, peer: Any) -> _Peer:
        st = self._peers.get(peer)
        if st is None:
            if len(self._peers) >= self.max_peers:
                oldest = min(self._peers, key=lambda k: self._peers[k].last_seen)
                del self._peers[oldest]
            st = self._peers[peer] = _Peer()
        return st

    def _decode_internal(self, payload: bytes, peer: Any) -> Inbound | None:
        frame = P.decode_frame(payload)  # size, length, CRC, version, data id
        if frame.data_id in (P.MsgId.REPLY, P.MsgId.MEASUREMENT):
            raise FrameError("data_id", f"{frame.data_id.name} is not a command")
        is_hello = frame.data_id == P.MsgId.HELLO
        if self._verifier is not None and not is_hello:
            try:
                self._verifier.verify(frame)
            except FrameError as exc:
                self._error_reply(peer, frame.counter, P.Code.AUTH, str(exc))
                raise
        st = self._peers.get(peer)
        if st is None and not is_hello:
            self._error_reply(
                peer, frame.counter, P.Code.BAD_REQUEST, "no session: send HELLO first"
            )
            raise FrameError("no_session", "command from a peer without HELLO")
        try:
            message = P.decode_message(frame)
        except FrameError as exc:
            code = P.Code.UNKNOWN_SIGNAL if exc.reason == "signal" else P.Code.BAD_REQUEST
            self._error_reply(peer, frame.counter, code, str(exc))
            raise
        if is_hello:
            st = self._peer(peer)
            st.seq.reset()
        res = st.seq.classify(frame.counter)
        if not res.accepted:
            raise FrameError(res.value, f"counter {frame.counter}: {res.value}")
        now = time.monotonic()
        st.last_seen = now
        return Inbound(message, peer, frame.counter, self, now)

    def _error_reply(self, peer: Any, counter: int, code: P.Code, text: str) -> None:
        st = self._peers.get(peer)  # no state is created for a rejected frame
        out = 0
        if st is not None:
            st.reply_counter += 1
            out = st.reply_counter
        self._send(P.encode(P.Reply(counter, code, text), out), peer)

    def new_session(self, peer: Any) -> dict[str, Any]:
        """HELLO: a fresh HMAC session when authenticated."""
        if self._verifier is None:
            return {"auth": False}
        return {"auth": True, "session": self._verifier.new_session().hex()}

    def subscribe(self, peer: Any, on: bool) -> None:
        """Add or remove ``peer`` from the stream."""
        self._peer(peer).subscribed = bool(on)

    def _encode_reply(self, inbound: Inbound, reply: P.Reply) -> Iterable[tuple[bytes, Any]]:
        st = self._peer(inbound.peer)
        st.reply_counter += 1
        return [(P.encode(reply, st.reply_counter), inbound.peer)]

    def _encode_measurement(self, measurement: P.Measurement) -> Iterable[tuple[bytes, Any]]:
        subs = [(p, st) for p, st in self._peers.items() if st.subscribed]
        if not subs:
            return []
        now = time.monotonic()
        payload = P.encode_payload(measurement)
        out = []
        for peer, st in subs:
            if now - st.last_seen > self.lease_s:
                st.subscribed = False
                self.counters["lease_expired"] += 1
                continue
            st.stream_counter += 1
            out.append((P.encode_frame(P.MsgId.MEASUREMENT, payload, st.stream_counter), peer))
        return out

    def stats(self) -> dict[str, Any]:
        """Counters plus the E2E classification of commands summed over peers."""
        out = super().stats()
        seq: Counter[str] = Counter()
        for st in self._peers.values():
            seq.update(st.seq.counts)
        out["sequence"] = dict(seq)
        out["peers"] = len(self._peers)
        out["subscribers"] = sum(1 for st in self._peers.values() if st.subscribed)
        return out


class DatagramClientTransport(ClientTransport):
    """Client transport speaking :mod:`plant.link.protocol` datagrams (UDP, in-process).

    Parameters
    ----------
    key : bytes, optional
        Shared key: after HELLO every command is signed with the session the server returned.
    """

    def __init__(self, *, key: bytes | None = None) -> None:
        super().__init__()
        self._key = key
        self._signer: Signer | None = None
        self._counter = int.from_bytes(os.urandom(2), "big")
        self.stream_seq = P.SequenceChecker()
        self.reply_seq = P.SequenceChecker()

    def set_session(self, session_hex: str) -> None:
        """Sign further commands with the server's session (from the HELLO reply)."""
        if self._key is None:
            raise TransportError("the plant requires authentication: pass key=...")
        self._signer = Signer(self._key, bytes.fromhex(session_hex))

    def _encode_request(self, message: Any) -> tuple[bytes, int]:
        self._counter = (self._counter + 1) & 0xFFFFFFFF
        signer = None if isinstance(message, P.Hello) else self._signer
        return P.encode(message, self._counter, signer=signer), self._counter

    def _decode_internal(self, payload: bytes) -> P.Reply | P.Measurement | None:
        frame = P.decode_frame(payload)
        if frame.data_id == P.MsgId.MEASUREMENT:
            res = self.stream_seq.classify(frame.counter)
            if res in (P.Seq.REPEATED, P.Seq.WRONG_SEQUENCE):
                raise FrameError(res.value, f"stream counter {frame.counter}: {res.value}")
            m = P.decode_message(frame)
            return P.Measurement(
                m.time_s,
                m.step,
                m.revision,
                m.state,
                m.safe,
                m.values,
                frame.counter,
                time.monotonic(),
                m.layout,
            )
        if frame.data_id == P.MsgId.REPLY:
            res = self.reply_seq.classify(frame.counter)
            if res in (P.Seq.REPEATED, P.Seq.WRONG_SEQUENCE):
                raise FrameError(res.value, f"reply counter {frame.counter}: {res.value}")
            return P.decode_message(frame)  # type: ignore[return-value]
        raise FrameError("data_id", f"{frame.data_id.name} is not sent by a plant")

    def stats(self) -> dict[str, Any]:
        """Counters plus the stream's E2E classification and frames lost."""
        out = super().stats()
        out["stream_sequence"] = dict(self.stream_seq.counts)
        out["stream_lost"] = self.stream_seq.lost
        return out


# -- in-process ---------------------------------------------------------------------------------
class InprocServerTransport(DatagramServerTransport):
    """In-process server transport: datagrams through queues (same codec as UDP).

    Use :meth:`connect` to make a matching :class:`InprocClientTransport`.
    """

    scheme = "inproc"

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self._inbox: queue.Queue[tuple[bytes, Any]] = queue.Queue()
        self._clients: dict[int, InprocClientTransport] = {}
        self._next_id = 0
        self._cl_lock = threading.Lock()

    def connect(self, *, key: bytes | None = None) -> InprocClientTransport:
        """A new client transport attached to this server transport."""
        with self._cl_lock:
            self._next_id += 1
            c = InprocClientTransport(self, self._next_id, key=key)
            self._clients[self._next_id] = c
        return c

    def _start_internal(self) -> None:
        pass

    def _close_internal(self) -> None:
        pass

    def _recv_internal(self, timeout: float) -> tuple[bytes, Any] | None:
        try:
            if timeout <= 0:
                return self._inbox.get_nowait()
            return self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def _send_internal(self, payload: bytes, peer: Any) -> None:
        c = self._clients.get(peer)
        if c is None or c.closed:
            raise TransportError(f"in-process peer {peer} is gone")
        c._inbox.put(payload)

    def _deliver(self, payload: bytes, peer: int) -> None:
        if self._closed:
            raise TransportError("in-process server transport is closed")
        self._inbox.put((payload, peer))


class InprocClientTransport(DatagramClientTransport):
    """Client side of :class:`InprocServerTransport`."""

    scheme = "inproc"

    def __init__(
        self, server: InprocServerTransport, peer_id: int, *, key: bytes | None = None
    ) -> None:
        super().__init__(key=key)
        self._server = server
        self._peer_id = peer_id
        self._inbox: queue.Queue[bytes] = queue.Queue()

    def _start_internal(self) -> None:
        pass

    def _close_internal(self) -> None:
        pass

    def _recv_internal(self, timeout: float) -> bytes | None:
        try:
            return self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def _send_internal(self, payload: bytes) -> None:
        self._server._deliver(payload, self._peer_id)
