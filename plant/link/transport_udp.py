"""UDP transports: one datagram per message (:mod:`plant.link.protocol` framing).

The server binds to loopback unless explicitly allowed otherwise (see
:func:`check_bind_host`); the client uses a connected socket, so datagrams from anyone but
the server are dropped by the kernel.
"""

from __future__ import annotations

import ipaddress
import logging
import select
import socket
from typing import Any

from plant.errors import ConfigError, TransportError
from plant.link import protocol as P
from plant.link.transport import DatagramClientTransport, DatagramServerTransport

log = logging.getLogger(__name__)
_RCVBUF = 4 << 20


def parse_hostport(text: str, *, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """Parse ``HOST:PORT`` / ``[v6]:PORT`` / ``:PORT`` / ``udp://HOST:PORT``.

    Raises
    ------
    ConfigError
        Naming the bad text.
    """
    s = text.removeprefix("udp://")
    if s.startswith("["):
        host, sep, port = s[1:].partition("]:")
    else:
        host, sep, port = s.rpartition(":")
    if not sep:
        raise ConfigError(f"UDP address {text!r} must be HOST:PORT", key="udp")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(
            f"UDP address {text!r}: port {port!r} is not a number", key="udp"
        ) from None
    if not 0 <= p <= 65535:
        raise ConfigError(f"UDP address {text!r}: port {p} out of range 0..65535", key="udp")
    return (host or default_host), p


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind_host(host: str, *, allow_remote: bool, key: bytes | None) -> None:
    """Refuse a non-loopback bind without ``allow_remote`` and a key.

    Raises
    ------
    ConfigError
        For a non-loopback ``host`` without ``--allow-remote``, or ``--allow-remote``
        without ``--key``.
    """
    if allow_remote and not key:
        raise ConfigError(
            "--allow-remote requires --key FILE (commands are then authenticated with HMAC-SHA256)",
            key="allow_remote",
        )
    if not is_loopback(host) and not allow_remote:
        raise ConfigError(
            f"refusing to listen on non-loopback address {host!r} without "
            "--allow-remote --key FILE",
            key="udp",
        )


def _family(host: str) -> socket.AddressFamily:
    try:
        return socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
    except ValueError:
        return socket.AF_INET


class UdpServerTransport(DatagramServerTransport):
    """Server transport on a UDP socket.

    Parameters
    ----------
    host, port : str, int
        Where to bind (port 0 picks a free port; see :attr:`address`).
    key : bytes, optional
        Shared key; commands must then be authenticated.
    allow_remote : bool
        Allow a non-loopback ``host`` (requires ``key``).
    """

    scheme = "udp"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        key: bytes | None = None,
        allow_remote: bool = False,
        lease_s: float = 10.0,
    ) -> None:
        check_bind_host(host, allow_remote=allow_remote, key=key)
        super().__init__(key=key, lease_s=lease_s)
        self.host = host
        self.port = int(port)
        self._sock: socket.socket | None = None

    @property
    def address(self) -> str:
        """``udp://host:port`` actually bound."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"udp://{host}:{self.port}"

    def fileno(self) -> int:
        """The socket's file descriptor (for select)."""
        if self._sock is None:
            raise TransportError("UDP server transport is not started")
        return self._sock.fileno()

    def _start_internal(self) -> None:
        sock = socket.socket(_family(self.host), socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise TransportError(f"cannot bind UDP {self.host}:{self.port}: {exc}") from exc
        sock.setblocking(False)
        self._sock = sock
        self.port = sock.getsockname()[1]
        log.info("plant UDP transport bound to %s", self.address)

    def _close_internal(self) -> None:
        if self._sock is not None:
            self._sock.close()

    def _recv_internal(self, timeout: float) -> tuple[bytes, Any] | None:
        sock = self._sock
        if sock is None:
            raise TransportError("UDP server transport is not started")
        try:
            return sock.recvfrom(P.MAX_FRAME + 1)
        except (BlockingIOError, ConnectionRefusedError):
            pass
        if timeout <= 0:
            return None
        r, _, _ = select.select([sock], [], [], timeout)
        if not r:
            return None
        try:
            return sock.recvfrom(P.MAX_FRAME + 1)
        except BlockingIOError:
            return None
        except ConnectionRefusedError:  # ICMP from an earlier send to a closed client port
            return None

    def _send_internal(self, payload: bytes, peer: Any) -> None:
        if self._sock is None:
            raise TransportError("UDP server transport is not started")
        self._sock.sendto(payload, peer)


class UdpClientTransport(DatagramClientTransport):
    """Client transport on a connected UDP socket.

    Parameters
    ----------
    host, port : str, int
        The plant server.
    key : bytes, optional
        Shared key for authenticated commands.
    """

    scheme = "udp"

    def __init__(self, host: str, port: int, *, key: bytes | None = None) -> None:
        super().__init__(key=key)
        self.host = host
        self.port = int(port)
        self._sock: socket.socket | None = None

    def _start_internal(self) -> None:
        sock = socket.socket(_family(self.host), socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            sock.connect((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise TransportError(f"cannot reach UDP {self.host}:{self.port}: {exc}") from exc
        self._sock = sock

    def _close_internal(self) -> None:
        if self._sock is not None:
            self._sock.close()

    def _recv_internal(self, timeout: float) -> bytes | None:
        sock = self._sock
        if sock is None:
            return None
        r, _, _ = select.select([sock], [], [], timeout)
        if not r:
            return None
        try:
            return sock.recv(P.MAX_FRAME + 1)
        except ConnectionRefusedError:
            # ICMP port unreachable: the server is not (or no longer) there; the request that
            # caused it times out, the stream goes stale - both reported to the owner.
            self.counters["refused"] += 1
            return None

    def _send_internal(self, payload: bytes) -> None:
        if self._sock is None:
            raise TransportError("UDP client transport is not started")
        try:
            self._sock.send(payload)
        except ConnectionRefusedError:
            self.counters["refused"] += 1
