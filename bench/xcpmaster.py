"""A small XCP on Ethernet (UDP) master for the bench: memory access, dynamic DAQ, the A2L.

The bench talks to the ECU as a calibration tool does: it reads the ECU's A2L (``GET_ID``
type 4), takes the addresses of the labels it writes and the signals it measures from it,
writes labels with ``SET_MTA`` + ``DOWNLOAD`` (a write sequence ends with ``GET_STATUS``, at
which the slave publishes it to the running ECU), and measures with one dynamic DAQ list
(``FREE_DAQ``, ``ALLOC_DAQ``, ``ALLOC_ODT``, ``ALLOC_ODT_ENTRY``, ``SET_DAQ_PTR``,
``WRITE_DAQ``, ``SET_DAQ_LIST_MODE``, ``START_STOP_DAQ_LIST``) with timestamps.

It is built on the project's pure codec (:mod:`plant.link.xcp.codec`: framing, command codes,
error codes) rather than on ``pyxcp``: the bench needs the slave's absolute DAQ timestamps
(the ECU's clock is the plant's simulated time, which a lockstep bench matches sample by
sample), errors as the toolkit's exceptions with bounded timeouts (an unreachable address
must fail within a second, not after pyxcp's retry cascade), and no process-wide
configuration object (``pyxcp.config.set_application`` is global). ``pyxcp`` stays the
independent master the slave is tested with (``tests/plant/xcp``).

Threads: one receiver thread per open master (started in :meth:`XcpMaster.open`, stopped and
joined in :meth:`XcpMaster.close`); DAQ samples are handed to ``on_sample`` from it.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import re
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from plant.errors import BenchError, ConfigError, TransportError, TransportTimeout
from plant.link.xcp import codec as C

log = logging.getLogger(__name__)

#: Error code -> name (``ERR_OUT_OF_RANGE`` ...), for messages.
ERROR_NAMES: dict[int, str] = {
    v: k for k, v in vars(C).items() if k.startswith("ERR_") and isinstance(v, int)
}
#: ``EVENT_CHANNEL_TIME_UNIT`` code -> seconds (ASAM XCP: 0 = 1 ns ... 9 = 1 s).
TIME_UNITS_S: dict[int, float] = {k: 10.0 ** (k - 9) for k in range(10)}
_WRAP = 1 << 32
#: entries per ODT the master allocates at most (the slave's own limit is checked by it)
MAX_ENTRIES_PER_ODT = 32


class XcpCommandError(BenchError):
    """The slave refused a command with an XCP error code."""

    def __init__(self, command: str, code: int, detail: str = "") -> None:
        name = ERROR_NAMES.get(code, f"0x{code:02X}")
        super().__init__(f"XCP {command} refused by the ECU: {name}{detail}")
        self.command = command
        self.code = code
        self.name = name


@dataclass(frozen=True, slots=True)
class EcuObject:
    """One object of the ECU's A2L: a ``CHARACTERISTIC`` or a ``MEASUREMENT``.

    Attributes
    ----------
    name : str
    kind : str
        ``VALUE``, ``VAL_BLK``, ``CURVE``, ``MAP`` or ``MEASUREMENT``.
    address : int
    dtype : str
        ``FLOAT64_IEEE`` (the record layouts of this ECU) or the measurement's data type.
    """

    name: str
    kind: str
    address: int
    dtype: str


_CHAR = re.compile(
    r"/begin CHARACTERISTIC (\S+) \"(?:[^\"\\]|\\.)*\"\s+(\w+)\s+(0x[0-9A-Fa-f]+)\s+(\S+)"
)
_MEAS = re.compile(
    r"/begin MEASUREMENT (\S+) \"(?:[^\"\\]|\\.)*\"\s+(\w+)[^/]*?ECU_ADDRESS\s+(0x[0-9A-Fa-f]+)"
)
_SEGMENT = re.compile(
    r"/begin MEMORY_SEGMENT (\S+)\s+\"(?:[^\"\\]|\\.)*\"\s+DATA\s+\w+\s+\w+\s+"
    r"(0x[0-9A-Fa-f]+)\s+(0x[0-9A-Fa-f]+)"
)
_RECORD_LAYOUT = re.compile(r"/begin RECORD_LAYOUT (\S+)\s+FNC_VALUES\s+\d+\s+(\w+)")


def a2l_objects(text: str) -> dict[str, EcuObject]:
    """The ``CHARACTERISTIC`` and ``MEASUREMENT`` objects of an A2L text by name.

    A characteristic's ``dtype`` is the data type of its record layout's ``FNC_VALUES``.
    """
    layouts = {m[1]: m[2] for m in _RECORD_LAYOUT.finditer(text)}
    out: dict[str, EcuObject] = {}
    for m in _CHAR.finditer(text):
        out[m[1]] = EcuObject(m[1], m[2], int(m[3], 16), layouts.get(m[4], ""))
    for m in _MEAS.finditer(text):
        out[m[1]] = EcuObject(m[1], "MEASUREMENT", int(m[3], 16), m[2])
    return out


_MAP = re.compile(
    r"/begin CHARACTERISTIC (\S+) \"(?:[^\"\\]|\\.)*\"\s+MAP\s+(0x[0-9A-Fa-f]+)"
    r"(.*?)/end CHARACTERISTIC",
    re.S,
)
_AXIS_PTS = re.compile(
    r"/begin AXIS_PTS (\S+) \"(?:[^\"\\]|\\.)*\"\s+(0x[0-9A-Fa-f]+)\s+(\S+)\s+\S+\s+\S+\s+"
    r"\S+\s+(\d+)"
)


@dataclass(frozen=True, slots=True)
class A2lMap:
    """A ``MAP`` characteristic on two shared axes (``COM_AXIS`` -> ``AXIS_PTS``).

    Attributes
    ----------
    name : str
    address : int
    x_axis, y_axis : tuple of (name, address, points, input quantity)
        The X and Y axes (the first ``AXIS_DESCR`` is X).
    """

    name: str
    address: int
    x_axis: tuple[str, int, int, str]
    y_axis: tuple[str, int, int, str]


def a2l_maps(text: str) -> dict[str, A2lMap]:
    """The ``MAP`` characteristics of an A2L text whose axes are ``AXIS_PTS`` by name."""
    axes = {m[1]: (m[1], int(m[2], 16), int(m[4]), m[3]) for m in _AXIS_PTS.finditer(text)}
    out: dict[str, A2lMap] = {}
    for m in _MAP.finditer(text):
        refs = re.findall(r"AXIS_PTS_REF\s+(\S+)", m[3])
        if len(refs) == 2 and all(r in axes for r in refs):
            out[m[1]] = A2lMap(m[1], int(m[2], 16), axes[refs[0]], axes[refs[1]])
    return out


def a2l_cal_segment(text: str) -> tuple[int, int]:
    """``(address, size)`` of the A2L's calibration (``DATA``) memory segment."""
    m = _SEGMENT.search(text)
    if m is None:
        raise ConfigError("the ECU's A2L has no DATA MEMORY_SEGMENT", key="xcp")
    return int(m[2], 16), int(m[3], 16)


@dataclass(frozen=True, slots=True)
class DaqSample:
    """One DAQ sample: the slave's timestamp (s, unwrapped) and the values by signal name."""

    time_s: float
    values: dict[str, float]


class XcpMaster:
    """XCP on UDP master.

    Parameters
    ----------
    host, port : str, int
        The slave.
    timeout_s : float
        Response timeout of a command (``TransportTimeout`` after it).
    on_sample : callable, optional
        Receives every decoded :class:`DaqSample` (receiver thread).
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        timeout_s: float = 1.0,
        on_sample: Callable[[DaqSample], None] | None = None,
    ) -> None:
        self.host, self.port = host, int(port)
        self.timeout_s = float(timeout_s)
        self.on_sample = on_sample
        self.max_cto = 8
        self.max_dto = 8
        self._sock: socket.socket | None = None
        self._rx: threading.Thread | None = None
        self._stop = threading.Event()
        self._responses: queue.Queue[bytes] = queue.Queue()
        self._lock = threading.Lock()
        self._ctr = 0
        self._refused = False
        self._daq: list[tuple[str, int]] = []  # (name, size) per entry, in ODT order
        self._odts: list[list[tuple[str, int]]] = []
        self._first_pid = 0
        self._pending: tuple[int, list[bytes]] | None = None
        self._ts_last: int | None = None
        self._ts_base = 0
        #: DTOs decoded, DTOs dropped (incomplete sample, unknown PID), async events
        self.counters = {"dto": 0, "dto_dropped": 0, "events": 0}

    @classmethod
    def for_address(cls, spec: str, **kw: object) -> XcpMaster:
        """A master for ``HOST:PORT`` (also ``xcp://HOST:PORT``)."""
        from plant.link.transport_udp import parse_hostport

        try:
            host, port = parse_hostport(spec.removeprefix("xcp://"))
        except ConfigError as exc:
            raise ConfigError(f"[plant] xcp: {exc}", key="xcp") from None
        if port == 0:
            raise ConfigError(f"[plant] xcp: {spec!r} needs a port", key="xcp")
        return cls(host, port, **kw)  # type: ignore[arg-type]

    @property
    def address(self) -> str:
        """``xcp://HOST:PORT``."""
        return f"xcp://{self.host}:{self.port}"

    # ------------------------------------------------------------------ transport
    def open(self) -> XcpMaster:
        """Open the UDP socket and start the receiver thread."""
        fam = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(fam, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.connect((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise TransportError(f"XCP: cannot reach {self.host}:{self.port}: {exc}") from exc
        sock.settimeout(0.1)
        self._sock = sock
        self._stop.clear()
        self._rx = threading.Thread(target=self._receive, name="bench-xcp-rx", daemon=True)
        self._rx.start()
        return self

    def close(self) -> None:
        """Stop the receiver thread and close the socket (idempotent; no DISCONNECT)."""
        self._stop.set()
        if self._rx is not None:
            self._rx.join(timeout=5.0)
            self._rx = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _receive(self) -> None:
        sock = self._sock
        while sock is not None and not self._stop.is_set():
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            except ConnectionRefusedError:  # ICMP port unreachable: nothing listens there
                self._refused = True
                continue
            except OSError:
                return
            try:
                packets = C.unframe(data)
            except C.CodecError:
                self.counters["dto_dropped"] += 1
                continue
            for _ctr, packet in packets:
                pid = packet[0]
                if pid in (C.PID_RES, C.PID_ERR):
                    self._responses.put(packet)
                elif pid in (C.PID_EV, C.PID_SERV):
                    self.counters["events"] += 1
                else:
                    self._dto(packet)

    def command(self, packet: bytes, *, timeout_s: float | None = None) -> bytes:
        """Send one command; returns the positive response's payload (after ``FF``).

        Raises
        ------
        TransportTimeout
            No response within the timeout.
        TransportError
            The slave's port is closed (ICMP port unreachable).
        XcpCommandError
            An error response.
        """
        if self._sock is None:
            raise TransportError("XCP master is not open")
        name = C.COMMAND_NAMES.get(packet[0], f"0x{packet[0]:02X}")
        wait = self.timeout_s if timeout_s is None else timeout_s
        with self._lock:
            while not self._responses.empty():  # a late answer to a timed-out command
                self._responses.get_nowait()
            self._refused = False
            frame = C.frame(self._ctr, packet)
            self._ctr = (self._ctr + 1) & 0xFFFF
            try:
                self._sock.send(frame)
            except OSError as exc:
                raise TransportError(f"XCP {name} to {self.host}:{self.port}: {exc}") from exc
            res = self._response(name, wait)
        if res[0] == C.PID_ERR:
            raise XcpCommandError(name, res[1] if len(res) > 1 else C.ERR_GENERIC)
        return res[1:]

    def _response(self, name: str, wait: float) -> bytes:
        """The next response (polled in short slices: a refused port fails at once)."""
        deadline = time.monotonic() + wait
        while True:
            left = max(deadline - time.monotonic(), 0.0)
            try:
                return self._responses.get(timeout=min(0.05, left))
            except queue.Empty:
                pass
            if self._refused:
                raise TransportError(
                    f"XCP {name}: {self.host}:{self.port} refused (no XCP slave listens there)"
                )
            if time.monotonic() >= deadline:
                raise TransportTimeout(
                    f"XCP {name}: no response from {self.host}:{self.port} within {wait:g} s"
                )

    # ------------------------------------------------------------------ session
    def connect(self) -> None:
        """``CONNECT`` (normal mode); checks byte order and address granularity."""
        res = self.command(bytes((C.CONNECT, 0)))
        if len(res) < 7:
            raise TransportError(f"XCP CONNECT: short response {res.hex()}")
        comm = res[1]
        if comm & 0x07:
            raise BenchError(
                f"XCP CONNECT: the ECU uses Motorola byte order or word granularity "
                f"(COMM_MODE_BASIC 0x{comm:02X}); the bench supports Intel, byte only"
            )
        self.max_cto = res[2]
        self.max_dto = int.from_bytes(res[3:5], "little")

    def disconnect(self) -> None:
        """``DISCONNECT`` (errors ignored: the session ends anyway)."""
        with contextlib.suppress(TransportError, XcpCommandError):
            self.command(bytes((C.DISCONNECT,)), timeout_s=min(self.timeout_s, 0.5))

    def status(self) -> int:
        """``GET_STATUS``: the session status byte (also ends a download sequence)."""
        return self.command(bytes((C.GET_STATUS,)))[0]

    def identifier(self, kind: int) -> str:
        """``GET_ID`` of ``kind`` (1: the A2L name, 4: the A2L file), uploaded."""
        res = self.command(bytes((C.GET_ID, kind)))
        mode, length = res[0], int.from_bytes(res[3:7], "little")
        if mode & 0x01:  # the identification is in the response itself
            return bytes(res[7 : 7 + length]).decode("latin-1")
        return self._upload_from_mta(length).decode("latin-1")

    # ------------------------------------------------------------------ memory
    def set_mta(self, address: int) -> None:
        """``SET_MTA`` (address extension 0)."""
        self.command(struct.pack("<BBBBI", C.SET_MTA, 0, 0, 0, address))

    def _upload_from_mta(self, size: int) -> bytes:
        chunk = self.max_cto - 1
        out = bytearray()
        while len(out) < size:
            n = min(chunk, size - len(out))
            out += self.command(bytes((C.UPLOAD, n)))[:n]
        return bytes(out)

    def upload(self, address: int, size: int) -> bytes:
        """``size`` bytes at ``address`` (``SET_MTA`` + ``UPLOAD`` packets)."""
        self.set_mta(address)
        return self._upload_from_mta(size)

    def download(self, address: int, data: bytes) -> None:
        """Write ``data`` at ``address`` (``SET_MTA`` + ``DOWNLOAD`` packets). The slave
        publishes the writes at the next other command (:meth:`status`)."""
        self.set_mta(address)
        chunk = self.max_cto - 2
        for k in range(0, len(data), chunk):
            part = data[k : k + chunk]
            self.command(bytes((C.DOWNLOAD, len(part))) + part)

    def checksum(self, address: int, size: int) -> int:
        """``BUILD_CHECKSUM`` over ``size`` bytes at ``address`` (the slave's CRC-32)."""
        self.set_mta(address)
        res = self.command(struct.pack("<BBBBI", C.BUILD_CHECKSUM, 0, 0, 0, size))
        return int.from_bytes(res[3:7], "little")

    # ------------------------------------------------------------------ DAQ
    def event_periods(self) -> list[float]:
        """Cycle time (s) of each DAQ event channel (``GET_DAQ_PROCESSOR_INFO`` and
        ``GET_DAQ_EVENT_INFO``; 0 for an event without a fixed cycle)."""
        info = self.command(bytes((C.GET_DAQ_PROCESSOR_INFO,)))
        n = int.from_bytes(info[3:5], "little")
        out = []
        for k in range(n):
            ev = self.command(struct.pack("<BBH", C.GET_DAQ_EVENT_INFO, 0, k))
            out.append(ev[3] * TIME_UNITS_S.get(ev[4], 0.0))
        return out

    def start_daq(
        self, entries: Sequence[tuple[str, int, int]], event: int, prescaler: int = 1
    ) -> None:
        """Measure ``entries`` (name, address, size; float32 signals) with one dynamic DAQ
        list on ``event``, timestamped, every ``prescaler``-th event cycle, and start it."""
        if not entries:
            raise ConfigError("XCP DAQ: nothing to measure", key="xcp")
        per = max(1, min(MAX_ENTRIES_PER_ODT, (self.max_dto - 1 - 4) // 4))
        odts = [list(entries[k : k + per]) for k in range(0, len(entries), per)]
        self.stop_daq()
        self.command(bytes((C.FREE_DAQ,)))
        self.command(struct.pack("<BBH", C.ALLOC_DAQ, 0, 1))
        self.command(struct.pack("<BBHB", C.ALLOC_ODT, 0, 0, len(odts)))
        for k, odt in enumerate(odts):
            self.command(struct.pack("<BBHBB", C.ALLOC_ODT_ENTRY, 0, 0, k, len(odt)))
        for k, odt in enumerate(odts):
            self.command(struct.pack("<BBHBB", C.SET_DAQ_PTR, 0, 0, k, 0))
            for _name, address, size in odt:
                self.command(struct.pack("<BBBBI", C.WRITE_DAQ, 0xFF, size, 0, address))
        mode = C.DAQ_MODE_TIMESTAMP
        self.command(struct.pack("<BBHHBB", C.SET_DAQ_LIST_MODE, mode, 0, event, prescaler, 0))
        self._odts = [[(n, s) for n, _a, s in odt] for odt in odts]
        self._pending = None
        self._ts_last = None
        self._ts_base = 0
        res = self.command(struct.pack("<BBH", C.START_STOP_DAQ_LIST, 1, 0))
        self._first_pid = res[0]

    def stop_daq(self) -> None:
        """Stop every DAQ list (``START_STOP_SYNCH`` stop all)."""
        self.command(bytes((C.START_STOP_SYNCH, 0)))
        self._odts = []

    def _dto(self, packet: bytes) -> None:
        odts = self._odts
        k = packet[0] - self._first_pid
        if not 0 <= k < len(odts):
            self.counters["dto_dropped"] += 1
            return
        if k == 0:
            if self._pending is not None:
                self.counters["dto_dropped"] += 1  # the previous sample lost an ODT
            ts = int.from_bytes(packet[1:5], "little")
            self._pending = (ts, [packet[5:]])
        elif self._pending is not None and len(self._pending[1]) == k:
            self._pending[1].append(packet[1:])
        else:
            self.counters["dto_dropped"] += 1
            self._pending = None
            return
        if len(self._pending[1]) < len(odts):
            return
        ts, parts = self._pending
        self._pending = None
        values: dict[str, float] = {}
        for odt, data in zip(odts, parts, strict=True):
            pos = 0
            for name, size in odt:
                values[name] = float(struct.unpack_from("<f", data, pos)[0]) if size == 4 else 0.0
                pos += size
        self.counters["dto"] += 1
        if self.on_sample is not None:
            self.on_sample(DaqSample(self._unwrap(ts) * 1e-6, values))

    def _unwrap(self, ts: int) -> int:
        """The slave's uint32 microsecond timestamp without its wraps (a large step back is
        a wrap; a step back from the low part is a restarted simulation)."""
        last = self._ts_last
        if last is not None and ts < last:
            if last > 3 * _WRAP // 4 and ts < _WRAP // 4:
                self._ts_base += _WRAP
            else:
                self._ts_base = 0
        self._ts_last = ts
        return self._ts_base + ts


def changed_spans(old: bytes | bytearray, new: bytes | bytearray) -> list[tuple[int, int]]:
    """Byte ranges (8-byte words) where ``new`` differs from ``old``, adjacent ones merged."""
    spans: list[tuple[int, int]] = []
    for k in range(0, len(new), 8):
        if old[k : k + 8] != new[k : k + 8]:
            if spans and spans[-1][1] == k:
                spans[-1] = (spans[-1][0], k + 8)
            else:
                spans.append((k, k + 8))
    return spans
