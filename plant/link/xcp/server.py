"""XCP on Ethernet (UDP) socket loop of the plant's ECU.

One thread owns the socket: it receives datagrams, splits them into packets
(:func:`plant.link.xcp.codec.unframe`; a malformed datagram is dropped whole and counted),
lets :class:`plant.link.xcp.slave.XcpSlave` answer each command and sends the responses to the
master. DAQ packets are sent from the plant thread through :meth:`XcpServer._send` (a UDP
``sendto`` is atomic, the counter is taken under a lock). The master is the address that sent
the accepted ``CONNECT``; datagrams from any other address are dropped and counted while it is
connected.
"""

from __future__ import annotations

import logging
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
    ) -> None:
        from plant.transport_udp import is_loopback

        if not is_loopback(host) and not allow_remote:
            raise ConfigError(
                f"refusing to serve XCP on non-loopback address {host!r} without "
                "--allow-remote (XCP calibration access has no authentication)",
                key="xcp",
            )
        self.host, self.port = host, int(port)
        self.slave = XcpSlave(memory, clock_s, ident=ident, a2l=a2l, params=params)
        self.slave.send_dto = self._send
        self._sock: socket.socket | None = None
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
        host, port = self._sock.getsockname()[:2] if self._sock else (self.host, self.port)
        return f"xcp://{host}:{port}"

    def start(self) -> XcpServer:
        """Bind and start the receive thread."""
        if self._thread is not None:
            raise TransportError("XCP server already started")
        fam = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(fam, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise TransportError(f"XCP: cannot bind {self.host}:{self.port}: {exc}") from exc
        sock.settimeout(IDLE_COMMIT_S)
        self._sock = sock
        self._thread = threading.Thread(target=self._run_guarded, name="xcp-server", daemon=True)
        self._thread.start()
        log.info("XCP on UDP listening on %s", self.address)
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop DAQ, the thread and close the socket."""
        self._stop.set()
        self.slave.memory.sampler = None
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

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
        sock = self._sock
        if sock is None:
            return
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                self.slave.idle()
                continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            self._datagram(data, addr)

    def _datagram(self, data: bytes, addr: Any) -> None:
        slave = self.slave
        if slave.connected and addr != self._peer:
            slave.counters["foreign"] += 1
            return
        try:
            packets = C.unframe(data)
        except C.CodecError as exc:
            slave.counters["malformed"] += 1
            log.debug("XCP: malformed datagram dropped (%s)", exc)
            return
        for _ctr, packet in packets:
            was = slave.connected
            reply = slave.handle(packet)
            if slave.connected and not was:
                self._peer = addr
            if reply is not None:
                self._send(reply, addr)
            if not slave.connected:
                self._peer = None

    def _send(self, packet: bytes, addr: Any = None) -> None:
        sock, to = self._sock, addr if addr is not None else self._peer
        if sock is None or to is None:
            return
        with self._ctr_lock:
            frame = C.frame(self._ctr, packet)
            self._ctr = (self._ctr + 1) & 0xFFFF
            try:
                sock.sendto(frame, to)
            except OSError as exc:  # a vanished master must not stop the plant
                self.slave.counters["send_errors"] += 1
                log.debug("XCP send failed: %s", exc)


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
    from plant.transport_udp import parse_hostport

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
