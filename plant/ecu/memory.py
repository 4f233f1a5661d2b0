"""The ECU's memory image: every calibration label and measured signal at a fixed address.

A real ECU keeps its calibration in memory that a calibration tool reads and writes by
address (XCP ``UPLOAD`` / ``DOWNLOAD``), with the addresses and data types published in its
A2L file. This module is that memory for the plant's ECU:

* :class:`MemoryLayout` places every label of :data:`plant.ecu.labels.LABELS` (values,
  curves, maps) and the shared breakpoint axes (``AXIS_PTS``) in the calibration segment,
  and every signal of :data:`plant.signals.SIGNALS` in the measurement RAM. The layout is a
  pure function of the calibration's *shape* (the axis sizes and which labels share an axis),
  so the same calibration structure always gives the same addresses; :mod:`plant.ecu.a2l`
  writes it out.
* :class:`EcuMemory` holds two pages of the calibration segment - page 0 the *working page*
  (RAM, writable) and page 1 the *reference page* (flash, read-only) - plus the measurement
  RAM. The ECU (:class:`plant.executive.Plant`) runs on the calibration decoded from the page
  selected for it; a tool reads and writes the page selected for the tool.

Consistency
-----------
Writes land in the page bytes at once (an upload reads them back) but reach the ECU only when
:meth:`EcuMemory.commit` publishes them, and the plant applies a published calibration at the
start of its next 100 Hz ECU task. The XCP slave commits at the end of a download sequence
(the first command that is not a download or ``SET_MTA``, or a short idle time), so a map
written in several packets is never used half written. A commit validates every changed
item (axes strictly increasing, values finite, the label's own rules); an item that fails is
restored to its last published bytes and counted in :attr:`EcuMemory.rejected`.

Encoding: calibration values and axis points are IEEE-754 float64, little endian (A2L
``FLOAT64_IEEE``, ``BYTE_ORDER MSB_LAST``); maps are stored row by row (all x for the first
y breakpoint, then the next: A2L ``COLUMN_DIR``, the x index varying fastest, as pya2l
reads it). Measurements are float32 (``FLOAT32_IEEE``);
a signal the plant does not produce reads NaN.
"""

from __future__ import annotations

import logging
import threading
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from plant import signals
from plant.ecu.labels import LABELS, SPEC, Curve, EcuCalibration, Map
from plant.errors import ConfigError, ToolkitError

log = logging.getLogger(__name__)

#: Start of the calibration segment (both pages live at these addresses).
CAL_BASE = 0x0001_0000
#: Start of the measurement RAM.
MEAS_BASE = 0x0002_0000
#: Size reserved for the measurement RAM.
MEAS_SIZE = 0x1000
#: Address of the EPK (ECU software identifier) string, read-only.
EPK_ADDRESS = 0x0003_1000
WORKING_PAGE, REFERENCE_PAGE = 0, 1
CAL_DTYPE = np.dtype("<f8")
MEAS_DTYPE = np.dtype("<f4")
_ALIGN = 8

#: Name of the shared axis of each breakpoint unit (first calibration to use it).
AXIS_NAMES: dict[str, str] = {"rpm": "EngSpd_Ax", "Nm": "TrqDem_Ax", "%": "AccPed_Ax"}


#: Online override labels (not part of a calibration file): a tool sets a factor directly by
#: writing its value and its flag in the enable block, as the project's override command does.
OVERRIDE_ENABLE = "FacOvr_Ena"
OVERRIDE_VALUES: tuple[tuple[str, str, str], ...] = (
    ("FacOvr_Fuel", "mg", "fuel_mg"),
    ("FacOvr_SOI", "degCA", "soi_deg"),
    ("FacOvr_Rail", "bar", "rail_bar"),
    ("FacOvr_EGR", "%", "egr_pct"),
    ("FacOvr_VGT", "%", "vgt_pct"),
)
ONLINE_LABELS: tuple[str, ...] = (OVERRIDE_ENABLE, *(n for n, _, _ in OVERRIDE_VALUES))


class MemoryAccessError(ToolkitError, ValueError):
    """An access outside the image (``protected`` False), or a write into a read-only page or
    the measurement RAM (``protected`` True)."""

    def __init__(self, message: str, *, protected: bool = False) -> None:
        super().__init__(message)
        self.protected = protected


@dataclass(frozen=True, slots=True)
class Item:
    """One object of the memory image.

    Attributes
    ----------
    name : str
        Label, axis or signal name.
    kind : {"value", "curve", "map", "axis", "val_blk", "measurement"}
        What it is.
    address : int
        First byte.
    shape : tuple of int
        Value array shape (``()`` value, ``(nx,)`` curve/axis, ``(ny, nx)`` map).
    x_axis, y_axis : str
        Shared axes (``AXIS_PTS`` names) of a curve / map ("" if none).
    """

    name: str
    kind: str
    address: int
    shape: tuple[int, ...]
    x_axis: str = ""
    y_axis: str = ""

    @property
    def count(self) -> int:
        """Number of values."""
        return int(np.prod(self.shape)) if self.shape else 1

    @property
    def size(self) -> int:
        """Size in bytes."""
        dt = MEAS_DTYPE if self.kind == "measurement" else CAL_DTYPE
        return self.count * dt.itemsize

    @property
    def end(self) -> int:
        """One past the last byte."""
        return self.address + self.size


def _align(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


class MemoryLayout:
    """Addresses of every axis, label and signal (see the module docstring).

    Build it with :meth:`for_calibration`; ``items`` is ordered by address.
    """

    def __init__(self, items: Iterable[Item], axes: dict[str, np.ndarray]) -> None:
        self.items: tuple[Item, ...] = tuple(sorted(items, key=lambda i: i.address))
        self.by_name: dict[str, Item] = {i.name: i for i in self.items}
        #: Axis values of the calibration the layout was made from (name -> breakpoints).
        self.axes = axes
        cal = [i for i in self.items if i.kind != "measurement"]
        self.cal_size = _align(max(i.end for i in cal) - CAL_BASE)
        self._starts = np.array([i.address for i in self.items], dtype=np.int64)

    @classmethod
    def for_calibration(cls, cal: EcuCalibration) -> MemoryLayout:
        """The layout of ``cal``'s structure: one ``AXIS_PTS`` per distinct breakpoint set.

        The first breakpoint set of a unit is the shared axis of :data:`AXIS_NAMES`; a label
        whose breakpoints differ from it gets its own axis ``<label>_X`` / ``<label>_Y``.
        """
        axes: dict[str, np.ndarray] = {}
        refs: dict[str, tuple[str, str]] = {}
        for spec in LABELS:
            if spec.kind == "value":
                continue
            t = getattr(cal, spec.name)
            names = []
            for which, unit, vals in (
                ("X", spec.x_unit, t.x),
                ("Y", spec.y_unit, getattr(t, "y", None)),
            ):
                if vals is None:
                    names.append("")
                    continue
                shared = AXIS_NAMES.get(unit, f"{spec.name}_{which}")
                if shared not in axes:
                    axes[shared] = np.asarray(vals, dtype=float)
                    names.append(shared)
                elif np.array_equal(axes[shared], vals):
                    names.append(shared)
                else:
                    own = f"{spec.name}_{which}"
                    axes[own] = np.asarray(vals, dtype=float)
                    names.append(own)
            refs[spec.name] = (names[0], names[1])
        items: list[Item] = []
        addr = CAL_BASE
        for name, vals in axes.items():
            items.append(Item(name, "axis", addr, (vals.size,)))
            addr = _align(items[-1].end)
        for spec in LABELS:
            if spec.kind == "value":
                shape: tuple[int, ...] = ()
            elif spec.kind == "curve":
                shape = (axes[refs[spec.name][0]].size,)
            else:
                x, y = refs[spec.name]
                shape = (axes[y].size, axes[x].size)
            xa, ya = refs.get(spec.name, ("", ""))
            items.append(Item(spec.name, spec.kind, addr, shape, xa, ya))
            addr = _align(items[-1].end)
        items.append(Item(OVERRIDE_ENABLE, "val_blk", addr, (len(OVERRIDE_VALUES),)))
        addr = _align(items[-1].end)
        for name, _, _ in OVERRIDE_VALUES:
            items.append(Item(name, "value", addr, ()))
            addr = _align(items[-1].end)
        maddr = MEAS_BASE
        for sig in signals.SIGNALS:
            items.append(Item(sig.name, "measurement", maddr, ()))
            maddr += MEAS_DTYPE.itemsize
        if maddr - MEAS_BASE > MEAS_SIZE or addr > MEAS_BASE:
            raise ConfigError("ECU memory layout does not fit its segments", key="layout")
        return cls(items, axes)

    @property
    def epk(self) -> str:
        """The EPK string: names the layout (a CRC of every item's name, address and shape),
        so a tool can tell whether its A2L matches the ECU."""
        text = ";".join(f"{i.name}@{i.address:x}{i.shape}" for i in self.items)
        return f"hil-calibrate plant ECU layout {checksum_crc32(text.encode()):08X}"

    @property
    def cal_items(self) -> tuple[Item, ...]:
        """Axes and labels (the calibration segment)."""
        return tuple(i for i in self.items if i.kind != "measurement")

    def measurement(self, name: str) -> Item:
        """The measurement item of signal ``name`` (SignalError for an unknown one)."""
        signals.get(name)
        return self.by_name[name]

    def items_in(self, address: int, size: int) -> list[Item]:
        """Items overlapping ``[address, address + size)``."""
        return [i for i in self.items if i.address < address + size and address < i.end]

    def encode(self, cal: EcuCalibration) -> bytearray:
        """The calibration segment bytes of ``cal`` (which must have this layout's shape).

        Raises
        ------
        ConfigError
            ``cal`` has a different structure (axis sizes, shared axes).
        """
        if MemoryLayout.for_calibration(cal).cal_items != self.cal_items:
            raise ConfigError(
                "calibration does not fit the ECU memory layout (different axis sizes or "
                "breakpoints that the layout shares)",
                key="calibration",
            )
        page = bytearray(self.cal_size)
        for item in self.cal_items:
            page[item.address - CAL_BASE : item.end - CAL_BASE] = self._item_bytes(cal, item)
        return page

    def _item_bytes(self, cal: EcuCalibration, item: Item) -> bytes:
        if item.name in ONLINE_LABELS:
            return bytes(item.size)  # overrides off
        if item.kind == "axis":
            v = self.axes_of(cal)[item.name]
        elif item.kind == "value":
            v = np.array([getattr(cal, item.name)])
        else:
            v = np.asarray(getattr(cal, item.name).z)
        return np.ascontiguousarray(v, dtype=CAL_DTYPE).tobytes()

    def axes_of(self, cal: EcuCalibration) -> dict[str, np.ndarray]:
        """Axis name -> breakpoints as ``cal`` has them."""
        out: dict[str, np.ndarray] = {}
        for item in self.cal_items:
            if item.kind in ("map", "curve"):
                t = getattr(cal, item.name)
                out.setdefault(item.x_axis, np.asarray(t.x))
                if item.y_axis:
                    out.setdefault(item.y_axis, np.asarray(t.y))
        return out

    def values(self, page: bytes | bytearray, item: Item) -> np.ndarray:
        """The values of a calibration ``item`` in ``page`` (array of ``item.shape``)."""
        off = item.address - CAL_BASE
        arr = np.frombuffer(bytes(page[off : off + item.size]), dtype=CAL_DTYPE)
        return arr.reshape(item.shape) if item.shape else arr

    def decode_label(self, page: bytes | bytearray, name: str) -> Map | Curve | float:
        """One label from ``page`` (ConfigError if its axes or values are invalid)."""
        item = self.by_name[name]
        if name in ONLINE_LABELS:
            v = self.values(page, item)
            if not np.all(np.isfinite(v)) or (
                name == OVERRIDE_ENABLE and not np.all((v == 0.0) | (v == 1.0))
            ):
                raise ConfigError(f"label {name!r}: invalid value {v.tolist()}", key=name)
            return float(v[0]) if item.kind == "value" else float(v.sum())
        if item.kind == "value":
            return float(self.values(page, item)[0])
        x = self.values(page, self.by_name[item.x_axis])
        if item.kind == "curve":
            return Curve(x, self.values(page, item), name=name)
        y = self.values(page, self.by_name[item.y_axis])
        return Map(x, y, self.values(page, item), name=name)

    def decode(self, page: bytes | bytearray, model: str) -> EcuCalibration:
        """The calibration in ``page`` (ConfigError naming the first invalid label)."""
        kw: dict[str, object] = {s.name: self.decode_label(page, s.name) for s in LABELS}
        return EcuCalibration(model=model, **kw)  # type: ignore[arg-type]


class Sampler(Protocol):
    """What the plant calls on a fixed period (the XCP slave's DAQ event processor)."""

    period_s: float

    def sample(self, steps: int, time_s: float) -> None: ...


def checksum_crc32(data: bytes | bytearray) -> int:
    """XCP ``XCP_CRC_32`` (the CRC-32 of IEEE 802.3 / zlib)."""
    return zlib.crc32(bytes(data)) & 0xFFFFFFFF


class EcuMemory:
    """Working and reference page of the calibration segment plus the measurement RAM.

    Parameters
    ----------
    calibration : EcuCalibration
        The calibration the ECU starts with; it fills both pages (the reference page is what
        the ECU was "flashed" with).

    Attributes
    ----------
    calibration : EcuCalibration
        The last published calibration of the page the ECU runs on.
    version : int
        Incremented by every publish (the plant applies a new version at its next ECU task).
    rejected : int
        Items restored by :meth:`commit` because their new contents were invalid.
    """

    def __init__(self, calibration: EcuCalibration) -> None:
        self.layout = MemoryLayout.for_calibration(calibration)
        self._epk = self.layout.epk.encode("ascii")
        self.model = calibration.model
        page = self.layout.encode(calibration)
        self.pages: list[bytearray] = [bytearray(page), bytearray(page)]
        self.ecu_page = WORKING_PAGE
        self.tool_page = WORKING_PAGE
        self.calibration = calibration
        self._published = [bytes(page), bytes(page)]
        self.version = 0
        self.rejected = 0
        self.meas = np.full(len(signals.SIGNALS), np.nan, dtype=MEAS_DTYPE)
        self._sig_index = {s.name: k for k, s in enumerate(signals.SIGNALS)}
        self._dirty = False
        self.lock = threading.RLock()
        #: Called by the plant every ``sampler.period_s`` of simulated time with
        #: ``sample(steps, time_s)`` after the measurement RAM was refreshed (XCP DAQ).
        self.sampler: Sampler | None = None

    # ------------------------------------------------------------------ measurement RAM
    def measurement_slots(self, names: Iterable[str]) -> np.ndarray:
        """Indices into :attr:`meas` of signals ``names`` (for :meth:`store_measurements`)."""
        return np.array([self._sig_index[n] for n in names], dtype=np.int64)

    def store_measurements(self, slots: np.ndarray, values: np.ndarray) -> None:
        """Write measured values (plant thread) into the measurement RAM."""
        self.meas[slots] = values

    # ------------------------------------------------------------------ tool access
    def _check(self, address: int, size: int) -> str:
        if size < 0:
            raise MemoryAccessError(f"negative size {size}")
        if address >= CAL_BASE and address + size <= CAL_BASE + self.layout.cal_size:
            return "cal"
        mend = MEAS_BASE + len(self.meas) * MEAS_DTYPE.itemsize
        if address >= MEAS_BASE and address + size <= mend:
            return "meas"
        if address >= EPK_ADDRESS and address + size <= EPK_ADDRESS + len(self._epk):
            return "epk"
        raise MemoryAccessError(
            f"access 0x{address:08X}+{size} is outside the ECU memory image (calibration "
            f"0x{CAL_BASE:08X}..0x{CAL_BASE + self.layout.cal_size:08X}, measurement "
            f"0x{MEAS_BASE:08X}..0x{mend:08X})"
        )

    def read(self, address: int, size: int) -> bytes:
        """Bytes at ``address`` of the tool's page (or of the measurement RAM)."""
        region = self._check(address, size)
        if region == "meas":
            off = address - MEAS_BASE
            return self.meas.tobytes()[off : off + size]
        if region == "epk":
            off = address - EPK_ADDRESS
            return self._epk[off : off + size]
        off = address - CAL_BASE
        with self.lock:
            return bytes(self.pages[self.tool_page][off : off + size])

    def writable(self, address: int, size: int) -> None:
        """Raise MemoryAccessError unless ``size`` bytes at ``address`` may be written."""
        region = self._check(address, size)
        if region == "epk":
            raise MemoryAccessError(f"0x{address:08X} is the EPK (read-only)", protected=True)
        if region == "meas":
            raise MemoryAccessError(
                f"0x{address:08X} is in the measurement RAM (read-only)", protected=True
            )
        if self.tool_page != WORKING_PAGE:
            raise MemoryAccessError("the reference page is write-protected", protected=True)

    def write(self, address: int, data: bytes) -> None:
        """Write ``data`` into the working page (published by the next :meth:`commit`)."""
        self.writable(address, len(data))
        off = address - CAL_BASE
        with self.lock:
            self.pages[WORKING_PAGE][off : off + len(data)] = data
            self._dirty = True

    @property
    def dirty(self) -> bool:
        """Written since the last commit."""
        return self._dirty

    def checksum(self, address: int, size: int) -> int:
        """CRC-32 of ``size`` bytes at ``address`` (tool's page / measurement RAM)."""
        return checksum_crc32(self.read(address, size))

    def image_checksum(self) -> int:
        """CRC-32 over both calibration pages (for tests: 'nothing changed')."""
        with self.lock:
            return checksum_crc32(self.pages[0] + self.pages[1])

    # ------------------------------------------------------------------ pages
    def set_pages(self, *, ecu: int | None = None, tool: int | None = None) -> None:
        """Select the page the ECU runs on and / or the page the tool accesses."""
        for p in (ecu, tool):
            if p is not None and p not in (WORKING_PAGE, REFERENCE_PAGE):
                raise MemoryAccessError(f"no calibration page {p} (pages 0 and 1)")
        with self.lock:
            if tool is not None:
                self.tool_page = tool
            if ecu is not None and ecu != self.ecu_page:
                self.ecu_page = ecu
                self._publish_page()

    def copy_page(self, src: int, dst: int) -> None:
        """Copy page ``src`` onto page ``dst`` (only the working page may be the target)."""
        if src not in (WORKING_PAGE, REFERENCE_PAGE):
            raise MemoryAccessError(f"no calibration page {src}")
        if dst != WORKING_PAGE:
            raise MemoryAccessError(f"page {dst} is write-protected (only page 0 is RAM)")
        with self.lock:
            if src != dst:
                self.pages[dst][:] = self.pages[src]
                self._dirty = True
        self.commit()

    # ------------------------------------------------------------------ publishing
    def commit(self) -> bool:
        """Validate the working page and publish it to the ECU; True if something changed.

        Items whose new contents are invalid are restored from the last published page.
        """
        with self.lock:
            self._dirty = False
            page = self.pages[WORKING_PAGE]
            old = self._published[WORKING_PAGE]
            if page == old:
                return False
            self._repair(page, old)
            self._published[WORKING_PAGE] = bytes(page)
            if self.ecu_page == WORKING_PAGE:
                self._publish_page()
            return True

    def _repair(self, page: bytearray, old: bytes) -> None:
        lay = self.layout
        for _ in range(len(lay.cal_items) + 1):
            bad = self._first_invalid(page)
            if bad is None:
                return
            item = lay.by_name[bad]
            a, b = item.address - CAL_BASE, item.end - CAL_BASE
            log.warning("ECU memory: invalid contents of %s rejected (restored)", bad)
            page[a:b] = old[a:b]
            self.rejected += 1
        raise ConfigError("ECU memory: cannot restore a valid calibration", key="memory")

    def _first_invalid(self, page: bytearray) -> str | None:
        lay = self.layout
        for item in lay.cal_items:
            if item.kind == "axis":
                v = lay.values(page, item)
                if not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
                    return item.name
        for item in lay.cal_items:
            if item.kind != "axis":
                try:
                    lay.decode_label(page, item.name)
                except ConfigError:
                    return item.name
        try:
            lay.decode(page, self.model)
        except ConfigError as exc:
            key = getattr(exc, "key", None)
            if key in SPEC:
                return str(key)
            raise
        return None

    def overrides(self) -> tuple[np.ndarray, np.ndarray]:
        """``(enable, value)`` of the factor overrides in the published ECU page (factor
        order of :data:`OVERRIDE_VALUES`)."""
        with self.lock:
            page = self._published[self.ecu_page]
        lay = self.layout
        ena = lay.values(page, lay.by_name[OVERRIDE_ENABLE]).copy()
        val = np.array([lay.values(page, lay.by_name[n])[0] for n, _, _ in OVERRIDE_VALUES])
        return ena, val

    def _publish_page(self) -> None:
        cal = self.layout.decode(self._published[self.ecu_page], self.model)
        self.calibration = cal
        self.version += 1

    def load(self, cal: EcuCalibration) -> None:
        """Write a whole calibration into the working page and publish it."""
        page = self.layout.encode(cal)
        with self.lock:
            for name in ONLINE_LABELS:  # the online overrides stay as they are
                item = self.layout.by_name[name]
                a, b = item.address - CAL_BASE, item.end - CAL_BASE
                page[a:b] = self.pages[WORKING_PAGE][a:b]
            self.pages[WORKING_PAGE][:] = page
        self.commit()
