"""XCP command processor and DAQ of the plant's ECU (no sockets).

:class:`XcpSlave` answers command packets (:meth:`XcpSlave.handle`) on the ECU memory image
(:class:`plant.ecu.memory.EcuMemory`) and, as the memory's sampler, builds the DAQ packets of
the running DAQ lists at the plant's event times (:meth:`XcpSlave.sample`, called by the plant
thread). The socket loop (:mod:`plant.link.xcp.server`) frames and sends what it returns.

Timestamps are the plant's simulation time in microseconds (uint32, wrapping): the ECU's clock
is the simulated one, so the timestamps of a 10 ms event are exactly 10 000 apart however the
plant is paced. Writes are published to the ECU (:meth:`EcuMemory.commit`) when a download
sequence ends: at the first command that is not ``DOWNLOAD``, ``DOWNLOAD_NEXT`` or
``SET_MTA``, or when the server sees the link idle (:meth:`XcpSlave.idle`).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from plant.ecu.memory import (
    CAL_BASE,
    MEAS_BASE,
    REFERENCE_PAGE,
    WORKING_PAGE,
    EcuMemory,
    MemoryAccessError,
    checksum_crc32,
)
from plant.errors import ToolkitError
from plant.link.xcp import codec as C

log = logging.getLogger(__name__)

#: Address of the identification string GET_ID points the MTA at (read-only).
ID_BASE = 0x0003_0000
_NO_COMMIT = {C.DOWNLOAD, C.DOWNLOAD_NEXT, C.SET_MTA}


class XcpError(Exception):
    """A command refused with an XCP error code (becomes the ``FE code`` response)."""

    def __init__(self, code: int, why: str) -> None:
        super().__init__(why)
        self.code = code


@dataclass
class DaqList:
    """One dynamic DAQ list."""

    odts: list[list[tuple[int, int]]] = field(default_factory=list)  # (address, size)
    mode: int = 0
    event: int = 0
    prescaler: int = 1
    priority: int = 0
    selected: bool = False
    running: bool = False
    first_pid: int = 0
    configured: bool = False
    count: int = 0


class XcpSlave:
    """XCP protocol layer of the ECU.

    Parameters
    ----------
    memory : EcuMemory
        The memory image the commands read and write.
    clock_s : callable
        Current ECU time in seconds (the plant's simulation time), for ``GET_DAQ_CLOCK``.
    ident : str
        What ``GET_ID`` type 1 returns (the A2L file name without extension).
    a2l : callable, optional
        Returns the A2L text for ``GET_ID`` type 4 (the file, uploaded by the master).
    params : SlaveParams, optional
        Limits offered to the master.
    """

    #: sampling period the plant calls :meth:`sample` at: the greatest common divisor of the
    #: running DAQ lists' event cycles (1 ms, the fastest event, before any list runs)
    period_s = 1e-3

    def __init__(
        self,
        memory: EcuMemory,
        clock_s: Callable[[], float],
        *,
        ident: str,
        a2l: Callable[[], str] | None = None,
        params: C.SlaveParams | None = None,
    ) -> None:
        self.memory = memory
        self.clock_s = clock_s
        self.ident = ident
        self.a2l = a2l
        self.p = params or C.SlaveParams()
        self.counters: Counter[str] = Counter()
        self.connected = False
        self.mta = 0
        self.daq: list[DaqList] = []
        self._daq_ptr: tuple[int, int, int] | None = None
        self._alloc_stage = 0  # 0 free, 1 DAQ allocated, 2 ODTs, 3 entries
        self._id_data = b""
        self._block: int = 0  # bytes still expected in a master block download
        self._lock = threading.Lock()
        #: called with each DAQ packet (unframed) from the plant thread
        self.send_dto: Callable[[bytes], None] = lambda _p: None
        self._handlers: dict[int, Callable[[bytes], bytes]] = {
            C.CONNECT: self._connect,
            C.DISCONNECT: self._disconnect,
            C.GET_STATUS: self._get_status,
            C.SYNCH: lambda _c: C.error(C.ERR_CMD_SYNCH),
            C.GET_COMM_MODE_INFO: lambda _c: C.comm_mode_info_response(self.p),
            C.GET_ID: self._get_id,
            C.SET_MTA: self._set_mta,
            C.UPLOAD: self._upload,
            C.SHORT_UPLOAD: self._short_upload,
            C.BUILD_CHECKSUM: self._build_checksum,
            C.DOWNLOAD: self._download,
            C.DOWNLOAD_NEXT: self._download_next,
            C.SET_CAL_PAGE: self._set_cal_page,
            C.GET_CAL_PAGE: self._get_cal_page,
            C.GET_PAG_PROCESSOR_INFO: lambda _c: C.ok(bytes((1, 0x01))),
            C.COPY_CAL_PAGE: self._copy_cal_page,
            C.FREE_DAQ: self._free_daq,
            C.ALLOC_DAQ: self._alloc_daq,
            C.ALLOC_ODT: self._alloc_odt,
            C.ALLOC_ODT_ENTRY: self._alloc_odt_entry,
            C.SET_DAQ_PTR: self._set_daq_ptr,
            C.WRITE_DAQ: self._write_daq,
            C.SET_DAQ_LIST_MODE: self._set_daq_list_mode,
            C.GET_DAQ_LIST_MODE: self._get_daq_list_mode,
            C.START_STOP_DAQ_LIST: self._start_stop_daq_list,
            C.START_STOP_SYNCH: self._start_stop_synch,
            C.GET_DAQ_CLOCK: lambda _c: C.ok(struct.pack("<BBBI", 0, 0, 0, self._timestamp())),
            C.GET_DAQ_PROCESSOR_INFO: lambda _c: C.daq_processor_info_response(self.p),
            C.GET_DAQ_RESOLUTION_INFO: lambda _c: C.daq_resolution_info_response(self.p),
            C.GET_DAQ_EVENT_INFO: self._get_daq_event_info,
        }

    # ------------------------------------------------------------------ entry points
    def handle(self, cmd: bytes) -> bytes | None:
        """The response to command packet ``cmd`` (None: no response is to be sent)."""
        if not cmd:
            self.counters["malformed"] += 1
            return None
        code = cmd[0]
        if code < 0xC0:
            self.counters["dropped_stim"] += 1  # a STIM DTO: not supported, dropped
            return None
        if not self.connected and code != C.CONNECT:
            self.counters["not_connected"] += 1
            return None  # a slave answers nothing but CONNECT while disconnected
        self.counters["commands"] += 1
        if code not in _NO_COMMIT and self.memory.dirty:
            self.memory.commit()
        if self._block and code != C.DOWNLOAD_NEXT:
            self._block = 0  # a block download interrupted by another command
        handler = self._handlers.get(code)
        if handler is None:
            self.counters["err_unknown"] += 1
            return C.error(C.ERR_CMD_UNKNOWN)
        if not C.check_length(cmd):
            self.counters["err_syntax"] += 1
            return C.error(C.ERR_CMD_SYNTAX)
        try:
            return handler(cmd)
        except XcpError as exc:
            self.counters[f"err_0x{exc.code:02x}"] += 1
            log.debug("XCP %s refused: %s", C.COMMAND_NAMES.get(code, hex(code)), exc)
            if exc.code == C.ERR_SEQUENCE and code == C.DOWNLOAD_NEXT:
                return C.error(exc.code, self._block & 0xFF)
            return C.error(exc.code)
        except (ToolkitError, ValueError, IndexError, struct.error) as exc:
            # a defect must not take the ECU's communication down: answered, logged, counted
            self.counters["err_generic"] += 1
            log.warning("XCP %s failed: %s", C.COMMAND_NAMES.get(code, hex(code)), exc)
            return C.error(C.ERR_GENERIC)

    def idle(self) -> None:
        """The link was quiet: publish pending writes (end of a download sequence)."""
        if self.memory.dirty and not self._block:
            self.memory.commit()

    # ------------------------------------------------------------------ session
    def _connect(self, cmd: bytes) -> bytes:
        if cmd[1] not in (0, 1):
            raise XcpError(C.ERR_OUT_OF_RANGE, f"CONNECT mode {cmd[1]}")
        self.connected = True
        return C.connect_response(self.p)

    def _disconnect(self, _cmd: bytes) -> bytes:
        self._stop_all()
        self.connected = False
        return C.ok()

    def _get_status(self, _cmd: bytes) -> bytes:
        running = any(d.running for d in self.daq)
        return C.status_response(C.SESSION_DAQ_RUNNING if running else 0)

    def _get_id(self, cmd: bytes) -> bytes:
        kind = cmd[1]
        if kind == 1:
            data = self.ident.encode("ascii")
        elif kind == 4 and self.a2l is not None:
            data = self.a2l().encode("latin-1", errors="replace")
        else:
            data = b""
        self._id_data = data
        self.mta = ID_BASE
        return C.ok(struct.pack("<BBBI", 0, 0, 0, len(data)))

    # ------------------------------------------------------------------ memory access
    def _read(self, address: int, size: int) -> bytes:
        if address >= ID_BASE and address + size <= ID_BASE + len(self._id_data):
            return self._id_data[address - ID_BASE : address - ID_BASE + size]
        try:
            return self.memory.read(address, size)
        except MemoryAccessError as exc:
            raise XcpError(C.ERR_ACCESS_DENIED, str(exc)) from None

    def _check_write(self, address: int, size: int) -> None:
        try:
            self.memory.writable(address, size)
        except MemoryAccessError as exc:
            code = C.ERR_WRITE_PROTECTED if exc.protected else C.ERR_ACCESS_DENIED
            raise XcpError(code, str(exc)) from None

    def _set_mta(self, cmd: bytes) -> bytes:
        if cmd[3] != 0:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"address extension {cmd[3]}")
        self.mta = C.u32(cmd, 4)
        return C.ok()

    def _upload(self, cmd: bytes) -> bytes:
        n = cmd[1]
        if not 1 <= n <= self.p.max_cto - 1:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"UPLOAD of {n} bytes")
        data = self._read(self.mta, n)
        self.mta += n
        return C.ok(data)

    def _short_upload(self, cmd: bytes) -> bytes:
        n = cmd[1]
        if not 1 <= n <= self.p.max_cto - 1:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"SHORT_UPLOAD of {n} bytes")
        if cmd[3] != 0:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"address extension {cmd[3]}")
        address = C.u32(cmd, 4)
        data = self._read(address, n)
        self.mta = address + n
        return C.ok(data)

    def _build_checksum(self, cmd: bytes) -> bytes:
        size = C.u32(cmd, 4)
        if size == 0 or size > 0xFFFF:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"checksum block of {size} bytes")
        data = self._read(self.mta, size)
        self.mta += size
        crc = checksum_crc32(data)
        return C.ok(struct.pack("<BBBI", C.CHECKSUM_CRC_32, 0, 0, crc))

    def _download(self, cmd: bytes) -> bytes | None:
        n = cmd[1]
        room = self.p.max_cto - 2
        if n == 0 or n > room * self.p.max_bs:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"DOWNLOAD of {n} bytes")
        self._check_write(self.mta, n)
        first = min(n, room)
        self.memory.write(self.mta, cmd[2 : 2 + first])
        self.mta += first
        if n > first:  # master block mode: the rest follows in DOWNLOAD_NEXT
            self._block = n - first
            return None
        return C.ok()

    def _download_next(self, cmd: bytes) -> bytes | None:
        n = cmd[1]
        if not self._block or n != self._block:
            raise XcpError(C.ERR_SEQUENCE, f"DOWNLOAD_NEXT of {n}, expected {self._block}")
        chunk = min(n, self.p.max_cto - 2)
        self.memory.write(self.mta, cmd[2 : 2 + chunk])
        self.mta += chunk
        self._block -= chunk
        return None if self._block else C.ok()

    # ------------------------------------------------------------------ pages
    def _set_cal_page(self, cmd: bytes) -> bytes:
        mode, seg, page = cmd[1], cmd[2], cmd[3]
        if not mode & (C.CAL_PAGE_ECU | C.CAL_PAGE_XCP):
            raise XcpError(C.ERR_MODE_NOT_VALID, f"SET_CAL_PAGE mode 0x{mode:02x}")
        if seg != 0 and not mode & C.CAL_PAGE_ALL:
            raise XcpError(C.ERR_SEGMENT_NOT_VALID, f"segment {seg}")
        if page not in (WORKING_PAGE, REFERENCE_PAGE):
            raise XcpError(C.ERR_PAGE_NOT_VALID, f"page {page}")
        self.memory.set_pages(
            ecu=page if mode & C.CAL_PAGE_ECU else None,
            tool=page if mode & C.CAL_PAGE_XCP else None,
        )
        return C.ok()

    def _get_cal_page(self, cmd: bytes) -> bytes:
        mode, seg = cmd[1], cmd[2]
        if mode not in (C.CAL_PAGE_ECU, C.CAL_PAGE_XCP):
            raise XcpError(C.ERR_MODE_NOT_VALID, f"GET_CAL_PAGE mode 0x{mode:02x}")
        if seg != 0:
            raise XcpError(C.ERR_SEGMENT_NOT_VALID, f"segment {seg}")
        page = self.memory.ecu_page if mode == C.CAL_PAGE_ECU else self.memory.tool_page
        return C.ok(bytes((0, 0, page)))

    def _copy_cal_page(self, cmd: bytes) -> bytes:
        if cmd[1] != 0 or cmd[3] != 0:
            raise XcpError(C.ERR_SEGMENT_NOT_VALID, f"segments {cmd[1]}, {cmd[3]}")
        src, dst = cmd[2], cmd[4]
        if src not in (WORKING_PAGE, REFERENCE_PAGE) or dst not in (0, 1):
            raise XcpError(C.ERR_PAGE_NOT_VALID, f"pages {src} -> {dst}")
        if dst != WORKING_PAGE:
            raise XcpError(C.ERR_WRITE_PROTECTED, "the reference page is flash")
        self.memory.copy_page(src, dst)
        return C.ok()

    # ------------------------------------------------------------------ DAQ configuration
    def _list(self, number: int) -> DaqList:
        if number >= len(self.daq):
            raise XcpError(C.ERR_OUT_OF_RANGE, f"DAQ list {number} of {len(self.daq)}")
        return self.daq[number]

    def _free_daq(self, _cmd: bytes) -> bytes:
        self._stop_all()
        with self._lock:
            self.daq = []
        self._daq_ptr = None
        self._alloc_stage = 0
        return C.ok()

    def _alloc_daq(self, cmd: bytes) -> bytes:
        n = C.u16(cmd, 2)
        if self._alloc_stage != 0:
            raise XcpError(C.ERR_SEQUENCE, "ALLOC_DAQ must follow FREE_DAQ")
        if n > self.p.max_daq:
            raise XcpError(C.ERR_MEMORY_OVERFLOW, f"{n} DAQ lists > {self.p.max_daq}")
        with self._lock:
            self.daq = [DaqList() for _ in range(n)]
        self._alloc_stage = 1
        return C.ok()

    def _alloc_odt(self, cmd: bytes) -> bytes:
        if self._alloc_stage not in (1, 2):
            raise XcpError(C.ERR_SEQUENCE, "ALLOC_ODT must follow ALLOC_DAQ")
        d = self._list(C.u16(cmd, 2))
        n = cmd[4]
        total = sum(len(x.odts) for x in self.daq) + n
        if len(d.odts) + n > self.p.max_odt_per_daq or total > 0xFC:
            raise XcpError(C.ERR_MEMORY_OVERFLOW, f"{n} more ODTs do not fit")
        d.odts.extend([] for _ in range(n))
        pid = 0
        for x in self.daq:
            x.first_pid = pid
            pid += len(x.odts)
        self._alloc_stage = 2
        return C.ok()

    def _alloc_odt_entry(self, cmd: bytes) -> bytes:
        if self._alloc_stage not in (2, 3):
            raise XcpError(C.ERR_SEQUENCE, "ALLOC_ODT_ENTRY must follow ALLOC_ODT")
        d = self._list(C.u16(cmd, 2))
        odt, n = cmd[4], cmd[5]
        if odt >= len(d.odts):
            raise XcpError(C.ERR_OUT_OF_RANGE, f"ODT {odt} of {len(d.odts)}")
        if n > self.p.max_entries_per_odt:
            raise XcpError(C.ERR_MEMORY_OVERFLOW, f"{n} entries > {self.p.max_entries_per_odt}")
        d.odts[odt] = [(0, 0)] * n
        self._alloc_stage = 3
        return C.ok()

    def _set_daq_ptr(self, cmd: bytes) -> bytes:
        number, odt, entry = C.u16(cmd, 2), cmd[4], cmd[5]
        d = self._list(number)
        if d.running:
            raise XcpError(C.ERR_DAQ_ACTIVE, f"DAQ list {number} is running")
        if odt >= len(d.odts) or entry >= len(d.odts[odt]):
            raise XcpError(C.ERR_OUT_OF_RANGE, f"ODT {odt} entry {entry}")
        self._daq_ptr = (number, odt, entry)
        return C.ok()

    def _write_daq(self, cmd: bytes) -> bytes:
        if self._daq_ptr is None:
            raise XcpError(C.ERR_SEQUENCE, "WRITE_DAQ without SET_DAQ_PTR")
        bit, size, ext, address = cmd[1], cmd[2], cmd[3], C.u32(cmd, 4)
        number, odt, entry = self._daq_ptr
        d = self.daq[number]
        if entry >= len(d.odts[odt]):
            raise XcpError(C.ERR_OUT_OF_RANGE, "WRITE_DAQ past the last entry of the ODT")
        if bit != 0xFF or ext != 0 or not 1 <= size <= self.p.max_odt_entry_size:
            raise XcpError(C.ERR_OUT_OF_RANGE, f"entry size {size}, bit {bit}, ext {ext}")
        try:
            self.memory.read(address, size)
        except MemoryAccessError as exc:
            raise XcpError(C.ERR_ACCESS_DENIED, str(exc)) from None
        entries = list(d.odts[odt])
        entries[entry] = (address, size)
        header = 1 + (self.p.timestamp_size if odt == 0 else 0)
        if header + sum(s for _, s in entries) > self.p.max_dto:
            raise XcpError(C.ERR_DAQ_CONFIG, f"ODT {odt} does not fit MAX_DTO")
        d.odts[odt] = entries
        self._daq_ptr = (number, odt, entry + 1)
        return C.ok()

    def _set_daq_list_mode(self, cmd: bytes) -> bytes:
        mode, number, event, prescaler, prio = cmd[1], C.u16(cmd, 2), C.u16(cmd, 4), cmd[6], cmd[7]
        d = self._list(number)
        if mode & (C.DAQ_MODE_DIRECTION | C.DAQ_MODE_PID_OFF | C.DAQ_MODE_DTO_CTR | 0x01):
            raise XcpError(C.ERR_MODE_NOT_VALID, f"DAQ list mode 0x{mode:02x} (STIM/PID_OFF)")
        if event >= len(self.p.events):
            raise XcpError(C.ERR_OUT_OF_RANGE, f"event {event} of {len(self.p.events)}")
        if prescaler == 0:
            raise XcpError(C.ERR_OUT_OF_RANGE, "prescaler 0")
        if d.running:
            raise XcpError(C.ERR_DAQ_ACTIVE, f"DAQ list {number} is running")
        d.mode, d.event, d.prescaler, d.priority = mode, event, prescaler, prio
        d.configured = True
        return C.ok()

    def _get_daq_list_mode(self, cmd: bytes) -> bytes:
        d = self._list(C.u16(cmd, 2))
        mode = d.mode | (C.DAQ_MODE_SELECTED if d.selected else 0)
        mode |= C.DAQ_MODE_RUNNING if d.running else 0
        return C.ok(struct.pack("<BBBHBB", mode, 0, 0, d.event, d.prescaler, d.priority))

    def _start_stop_daq_list(self, cmd: bytes) -> bytes:
        mode, number = cmd[1], C.u16(cmd, 2)
        d = self._list(number)
        if mode > 2:
            raise XcpError(C.ERR_MODE_NOT_VALID, f"START_STOP_DAQ_LIST mode {mode}")
        if mode != 0 and (not d.odts or any(not o or (0, 0) in o for o in d.odts)):
            raise XcpError(C.ERR_DAQ_CONFIG, f"DAQ list {number} has unwritten ODT entries")
        with self._lock:
            if mode == 0:
                d.running = d.selected = False
            elif mode == 1:
                d.count, d.running = 0, True
            else:
                d.selected = True
        self._update_sampler()
        return C.ok(bytes((d.first_pid,)))

    def _start_stop_synch(self, cmd: bytes) -> bytes:
        mode = cmd[1]
        if mode > 2:
            raise XcpError(C.ERR_MODE_NOT_VALID, f"START_STOP_SYNCH mode {mode}")
        with self._lock:
            for d in self.daq:
                if mode == 0:
                    d.running = d.selected = False
                elif d.selected:
                    if mode == 1:
                        d.count, d.running = 0, True
                    else:
                        d.running = False
                    d.selected = False
        self._update_sampler()
        return C.ok()

    def _get_daq_event_info(self, cmd: bytes) -> bytes:
        k = C.u16(cmd, 2)
        if k >= len(self.p.events):
            raise XcpError(C.ERR_OUT_OF_RANGE, f"event {k} of {len(self.p.events)}")
        e = self.p.events[k]
        self._id_data = e.name.encode("ascii")
        self.mta = ID_BASE
        return C.ok(
            struct.pack("<BBBBBB", 0x04, 0xFF, len(self._id_data), e.cycle_ms, C.TIME_UNIT_1MS, 0)
        )

    def _stop_all(self) -> None:
        with self._lock:
            for d in self.daq:
                d.running = d.selected = False
        self._update_sampler()

    def _update_sampler(self) -> None:
        running = [d for d in self.daq if d.running]
        if running:  # the plant calls sample() only as often as the running events need
            g = 0
            for d in running:
                g = math.gcd(g, self.p.events[d.event].cycle_ms)
            self.period_s = max(g, 1) * 1e-3
        self.memory.sampler = self if running else None

    # ------------------------------------------------------------------ DAQ sampling
    def _timestamp(self) -> int:
        return round(self.clock_s() * 1e6) & 0xFFFFFFFF

    def sample(self, steps: int, time_s: float) -> None:
        """Plant thread: send the DTOs of every running list whose event is due now."""
        ms = round(time_s * 1000.0)
        ts = round(time_s * 1e6) & 0xFFFFFFFF
        meas: bytes | None = None
        with self._lock:
            for d in self.daq:
                if not d.running or ms % self.p.events[d.event].cycle_ms:
                    continue
                d.count += 1
                if (d.count - 1) % d.prescaler:
                    continue
                if meas is None:
                    meas = self.memory.meas.tobytes()
                for k, odt in enumerate(d.odts):
                    parts = [bytes((d.first_pid + k,))]
                    if k == 0 and d.mode & C.DAQ_MODE_TIMESTAMP:
                        parts.append(struct.pack("<I", ts))
                    parts += [self._sample_entry(meas, a, s) for a, s in odt]
                    self.send_dto(b"".join(parts))
                    self.counters["dto"] += 1

    def _sample_entry(self, meas: bytes, address: int, size: int) -> bytes:
        off = address - MEAS_BASE
        if off >= 0 and off + size <= len(meas):
            return meas[off : off + size]
        if address >= CAL_BASE:
            return self.memory.read(address, size)
        return bytes(size)  # pragma: no cover - checked by WRITE_DAQ
