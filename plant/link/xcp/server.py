"""XCP on Ethernet (UDP and TCP) socket loop of the plant's ECU.

One thread owns the sockets (a selector over the UDP socket, the TCP listener and at most one
TCP connection, all on the same port number): it splits what arrives into packets
(:func:`plant.link.xcp.codec.unframe`; a malformed datagram is dropped whole and counted, a TCP
stream that loses its framing is closed), lets :class:`plant.link.xcp.slave.XcpSlave` answer
each command and sends the responses to the master. DAQ packets are sent from the plant thread
through :meth:`XcpServer._send` (under the counter lock). The master is the peer whose
``CONNECT`` was accepted; other peers' packets are dropped and counted, except a ``CONNECT``,
which takes the session over (a master that vanished without ``DISCONNECT`` does not lock the
ECU).
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading
from typing import Any

from plant.ecu.memory import EcuMemory
from plant.errors import ConfigError, TransportError
from plant.link.xcp import codec as C
from plant.link.xcp.slave import XcpSlave

log = logging.getLogger(__name__)

#: Link quiet this long: pending writes are published (end of a download sequence).
IDLE_COMMIT_S = 0.02
#: A TCP master that does not take its data for this long is dropped.
TCP_SEND_TIMEOUT_S = 0.5
MAX_TCP_PACKET = 4096


class XcpServer:
    """XCP on UDP slave of an ECU memory image.

    Parameters
    ----------
    memory : EcuMemory
        The ECU's memory image (``Plant.ecu_memory``).
    clock_s : callable
        ECU time in seconds (the plant's ``time_s``).
    host, port : str, int
        Where to listen (port 0: a free port; see :attr:`address`).
    allow_remote : bool
        Allow a non-loopback ``host`` (XCP has no authentication here: anyone who reaches the
        port can calibrate the ECU).
    ident : str
        ``GET_ID`` type 1 answer (the A2L name).
    a2l : callable, optional
        Returns the A2L text (``GET_ID`` type 4).
    tcp : bool
        Also accept one XCP-on-TCP master on the same port number.
    """

    def __init__(
        self,
        memory: EcuMemory,
        clock_s: Any,
        host: str = "127.0.0.1",
        port: int = 5555,
        *,
        allow_remote: bool = False,
        ident: str = "plant_ecu",
        a2l: Any = None,
        params: C.SlaveParams | None = None,
        tcp: bool = True,
    ) -> None:
        from plant.link.transport_udp import is_loopback

        if not is_loopback(host) and not allow_remote:
            raise ConfigError(
                f"refusing to serve XCP on non-loopback address {host!r} without "
                "--allow-remote (XCP calibration access has no authentication)",
                key="xcp",
            )
        self.host, self.port = host, int(port)
        self.slave = XcpSlave(memory, clock_s, ident=ident, a2l=a2l, params=params)
        self.slave.send_dto = self._send
        self.tcp = bool(tcp)
        self._udp: socket.socket | None = None
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._rx = bytearray()
        self._sel: selectors.BaseSelector | None = None
        self._peer: Any = None
        self._ctr = 0
        self._ctr_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def counters(self) -> dict[str, int]:
        """Commands, errors, malformed / foreign datagrams, DTOs sent."""
        return dict(self.slave.counters)

    @property
    def address(self) -> str:
        """``xcp://HOST:PORT`` actually bound."""
        host, port = self._udp.getsockname()[:2] if self._udp else (self.host, self.port)
        return f"xcp://{host}:{port}"

    def start(self) -> XcpServer:
        """Bind UDP (and TCP on the same port) and start the server thread."""
        if self._thread is not None:
            raise TransportError("XCP server already started")
        self._udp, self._listener = _bind_pair(self.host, self.port, tcp=self.tcp)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._udp, selectors.EVENT_READ, "udp")
        if self._listener is not None:
            self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._thread = threading.Thread(target=self._run_guarded, name="xcp-server", daemon=True)
        self._thread.start()
        log.info("XCP on Ethernet listening on %s", self.address)
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop DAQ, the thread and close the sockets."""
        self._stop.set()
        self.slave.memory.sampler = None
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for sock in (self._conn, self._listener, self._udp):
            if sock is not None:
                sock.close()
        self._conn = self._listener = self._udp = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    def __enter__(self) -> XcpServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ loop
    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reaches the owner through .error
            log.error("XCP server failed: %s", exc)
            self.error = exc

    def _run(self) -> None:
        sel = self._sel
        while sel is not None and not self._stop.is_set():
            events = sel.select(IDLE_COMMIT_S)
            if not events:
                self.slave.idle()
            for key, _mask in events:
                if key.data == "udp":
                    try:
                        data, addr = self._udp.recvfrom(65535)  # type: ignore[union-attr]
                    except OSError:
                        continue
                    self._datagram(data, ("udp", addr))
                elif key.data == "listen":
                    self._accept()
                else:
                    self._tcp_readable()

    def _accept(self) -> None:
        try:
            conn, addr = self._listener.accept()  # type: ignore[union-attr]
        except OSError:
            return
        if self._conn is not None:  # one TCP master at a time: the new one replaces it
            self._drop_tcp()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(TCP_SEND_TIMEOUT_S)
        self._conn, self._rx = conn, bytearray()
        self._sel.register(conn, selectors.EVENT_READ, "tcp")  # type: ignore[union-attr]
        log.info("XCP on TCP: master %s connected", addr)

    def _drop_tcp(self) -> None:
        conn, self._conn = self._conn, None
        if conn is None:
            return
        if self._peer is not None and self._peer[1] is conn:
            self.slave.handle(bytes((C.DISCONNECT,)))
            self._peer = None
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(conn)  # type: ignore[union-attr]
        conn.close()

    def _tcp_readable(self) -> None:
        conn = self._conn
        try:
            data = conn.recv(65536) if conn is not None else b""
        except OSError:
            data = b""
        if not data:
            self._drop_tcp()
            return
        rx = self._rx
        rx += data
        while len(rx) >= C.HEADER.size:
            length, _ctr = C.HEADER.unpack_from(rx, 0)
            if length == 0 or length > MAX_TCP_PACKET:
                self.slave.counters["malformed"] += 1  # the stream lost its framing
                self._drop_tcp()
                return
            if len(rx) < C.HEADER.size + length:
                return
            packet = bytes(rx[C.HEADER.size : C.HEADER.size + length])
            del rx[: C.HEADER.size + length]
            self._packets([packet], ("tcp", conn))

    def _datagram(self, data: bytes, peer: Any) -> None:
        try:
            packets = C.unframe(data)
        except C.CodecError as exc:
            self.slave.counters["malformed"] += 1
            log.debug("XCP: malformed datagram dropped (%s)", exc)
            return
        self._packets([p for _, p in packets], peer)

    def _packets(self, packets: list[bytes], peer: Any) -> None:
        slave = self.slave
        for packet in packets:
            if slave.connected and peer != self._peer:
                if packet[:1] != bytes((C.CONNECT,)):
                    slave.counters["foreign"] += 1
                    continue
                slave.counters["takeover"] += 1  # a new master: the old session ends
                slave.handle(bytes((C.DISCONNECT,)))
            was = slave.connected
            reply = slave.handle(packet)
            if slave.connected and not was:
                self._peer = peer
            if reply is not None:
                self._send(reply, peer)
            if not slave.connected:
                self._peer = None

    def _send(self, packet: bytes, peer: Any = None) -> None:
        to = peer if peer is not None else self._peer
        if to is None:
            return
        with self._ctr_lock:
            frame = C.frame(self._ctr, packet)
            self._ctr = (self._ctr + 1) & 0xFFFF
            try:
                if to[0] == "udp":
                    if self._udp is not None:
                        self._udp.sendto(frame, to[1])
                else:
                    to[1].sendall(frame)
            except OSError as exc:  # a vanished master must not stop the plant
                self.slave.counters["send_errors"] += 1
                log.debug("XCP send failed: %s", exc)


def _bind_pair(host: str, port: int, *, tcp: bool) -> tuple[socket.socket, socket.socket | None]:
    """UDP and TCP sockets bound to the same port (port 0: a free port for both)."""
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    last: OSError | None = None
    for _ in range(5 if port == 0 else 1):
        udp = socket.socket(fam, socket.SOCK_DGRAM)
        try:
            udp.bind((host, port))
        except OSError as exc:
            udp.close()
            raise TransportError(f"XCP: cannot bind UDP {host}:{port}: {exc}") from exc
        if not tcp:
            return udp, None
        lst = socket.socket(fam, socket.SOCK_STREAM)
        lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lst.bind((host, udp.getsockname()[1]))
            lst.listen(2)
        except OSError as exc:
            lst.close()
            udp.close()
            last = exc
            continue
        return udp, lst
    raise TransportError(f"XCP: cannot bind TCP {host}:{port}: {last}")


def for_plant(plant: Any, spec: str, *, allow_remote: bool = False) -> XcpServer:
    """An (unstarted) XCP server for ``plant``'s ECU at ``spec`` (``HOST:PORT``).

    ``GET_ID`` answers the A2L name (type 1) and the A2L text (type 4) of the calibration
    structure the plant started with.

    Raises
    ------
    ConfigError
        A bad address, a non-loopback host without ``allow_remote``, or a plant without ECU.
    """
    from plant.ecu import a2l
    from plant.link.transport_udp import parse_hostport

    if getattr(plant, "part", "both") == "vehicle":
        raise ConfigError("--xcp: a --part vehicle plant has no ECU to serve", key="xcp")
    try:
        host, port = parse_hostport(spec)
    except ConfigError as exc:
        raise ConfigError(f"--xcp: {exc}", key="xcp") from None
    cal = plant.calibration
    text = a2l.dumps(cal, host=host, port=port or 5555)
    return XcpServer(
        plant.ecu_memory,
        lambda: plant.time_s,
        host,
        port,
        allow_remote=allow_remote,
        ident=a2l.a2l_name(cal.model),
        a2l=lambda: text,
    )
