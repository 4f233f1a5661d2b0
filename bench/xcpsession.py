"""The bench calibrating through XCP (``[plant] calibration = "xcp"``), as with a real ECU.

With a real ECU the test bench has two links: the bench automation's own (dyno speed, torque
demand, the watchdog) and the calibration tool's XCP link to the ECU. :class:`XcpBenchSession`
is a :class:`bench.session.BenchSession` that keeps the first for the dyno, the torque demand,
arming and the heartbeat (the watchdog behaves as before) and moves the rest to XCP:

* **factors** are applied by ``DOWNLOAD`` to the ECU's dedicated online override labels
  (``FacOvr_<factor>`` values and the ``FacOvr_Ena`` enable block, addresses from the A2L the
  ECU hands out with ``GET_ID``). This ECU has a dedicated override label for every factor,
  so the bench uses those rather than map cells: the ECU runs exactly the written value at any
  operating point, and releasing it (enable 0) hands control back to the maps at once. A
  "clear overrides" (entering a new operating point, a hard limit's safe reaction, a step
  back to the ECU's own calibration) writes the labels back to the values they had when the
  bench connected. A write sequence ends with ``GET_STATUS``, at which the ECU publishes it
  (it takes effect at the ECU's next 100 Hz task).
* **measurement** comes from one dynamic DAQ list (the campaign's responses plus what the
  bench itself watches: operating point, factors, limited and steady-state channels) on the
  ECU's 10 ms event, prescaled to the plant's stream rate; the samples carry the ECU's
  timestamps and feed the same steady-state detection and limit monitor. In lockstep the
  bench steps the plant and takes the DAQ sample of the step's end time. The plant's own
  stream is only read for its safe-state flag (a watchdog trip is seen as before).

At the end of the session (and before a reconnect) the override labels are written back and
the calibration segment's checksum (``BUILD_CHECKSUM``) is compared with the one taken at the
first connect: :attr:`XcpBenchSession.restored` says whether the ECU's memory image is as the
bench found it.

:func:`open_xcp_session` resolves the plant address: ``embedded`` starts the plant server
with ``--xcp`` on a free loopback port, ``inproc`` serves the in-process plant's ECU on one,
``udp://`` / ``can://`` plants need ``[plant] xcp = "HOST:PORT"``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

from bench.session import BenchSession, Sample
from bench.settings import BenchSettings, PlantSpec
from bench.xcpmaster import (
    DaqSample,
    XcpMaster,
    a2l_cal_segment,
    a2l_objects,
    changed_spans,
)
from plant.errors import BenchError, ConfigError, StreamStale, TransportError
from plant.signals import FACTORS

log = logging.getLogger(__name__)

#: The ECU's online override labels: the enable block and the value label of each factor
#: (the enable block's elements are in :data:`plant.signals.FACTORS` order).
OVERRIDE_ENABLE = "FacOvr_Ena"
OVERRIDE_LABELS: Mapping[str, str] = {
    "fuel_mg": "FacOvr_Fuel",
    "soi_deg": "FacOvr_SOI",
    "rail_bar": "FacOvr_Rail",
    "egr_pct": "FacOvr_EGR",
    "vgt_pct": "FacOvr_VGT",
}
#: Always measured (the operating point and the torque hold).
BASE_SIGNALS = ("speed_rpm", "torque_nm", "fuel_mg")


def daq_signals(settings: BenchSettings, extra: Iterable[str] = ()) -> list[str]:
    """The signals the bench measures through DAQ: the operating point, the factors, the
    limited and steady-state channels and ``extra`` (the campaign's responses), in that
    order without repeats."""
    names = [
        *BASE_SIGNALS,
        *settings.factors,
        *(lim.signal for lim in settings.limits),
        *settings.tolerances,
        *extra,
    ]
    return list(dict.fromkeys(n for n in names if n != "time_s"))


class OverrideWriter:
    """Writes factor overrides into the ECU's override labels through an open master.

    Parameters
    ----------
    master : XcpMaster
        Connected master.
    objects : mapping
        The A2L objects (:func:`bench.xcpmaster.a2l_objects`).
    factors : sequence of str
        The factors the bench may set (each needs its override label).
    original : bytes, optional
        The override block as the bench found it (None: read it now).
    """

    def __init__(
        self,
        master: XcpMaster,
        objects: Mapping[str, Any],
        factors: Sequence[str],
        original: bytes | None = None,
    ) -> None:
        missing = [
            OVERRIDE_LABELS.get(f, f"<no override label for {f}>")
            for f in (*factors, "fuel_mg")
            if OVERRIDE_LABELS.get(f) not in objects
        ]
        if OVERRIDE_ENABLE not in objects:
            missing.insert(0, OVERRIDE_ENABLE)
        if missing:
            raise ConfigError(
                "calibration = 'xcp': the ECU's A2L has no override label "
                f"{', '.join(dict.fromkeys(missing))}; the bench cannot set the factors there",
                key="xcp",
            )
        self.master = master
        self.enable = int(objects[OVERRIDE_ENABLE].address)
        self.value = {f: int(objects[lab].address) for f, lab in OVERRIDE_LABELS.items()}
        for name in (OVERRIDE_ENABLE, *OVERRIDE_LABELS.values()):
            if objects[name].dtype != "FLOAT64_IEEE":
                raise ConfigError(
                    f"calibration = 'xcp': label {name} is {objects[name].dtype or '?'}, the "
                    "bench writes FLOAT64_IEEE override labels",
                    key="xcp",
                )
        lo = min(self.enable, *self.value.values())
        hi = max(self.enable + 8 * len(FACTORS), *(a + 8 for a in self.value.values()))
        self.base, self.size = lo, hi - lo
        self.original = original if original is not None else master.upload(lo, self.size)
        self.image = bytearray(self.original)
        self.writes = 0

    def _put(self, image: bytearray, address: int, value: float) -> None:
        off = address - self.base
        image[off : off + 8] = struct.pack("<d", value)

    def apply(
        self, overrides: Mapping[str, float] | None, clear: bool | Iterable[str] = False
    ) -> None:
        """Write ``overrides`` (factor -> value, enabled) after clearing ``clear`` (True:
        every factor back to its original label contents) in one download sequence."""
        new = bytearray(self.image)
        if clear is True:
            new[:] = self.original
        elif clear:
            for f in clear:
                k = FACTORS.index(f)
                for a in (self.enable + 8 * k, self.value[f]):
                    off = a - self.base
                    new[off : off + 8] = self.original[off : off + 8]
        for f, v in (overrides or {}).items():
            if not math.isfinite(float(v)):
                raise BenchError(f"override {f} = {v!r} is not a finite number")
            self._put(new, self.value[f], float(v))
            self._put(new, self.enable + 8 * FACTORS.index(f), 1.0)
        self._write(new)

    def restore(self) -> None:
        """Write the labels back to what they held when the bench connected."""
        self._write(bytearray(self.original))

    def _write(self, new: bytearray) -> None:
        spans = changed_spans(self.image, new)
        if not spans:
            return
        for a, b in spans:
            self.master.download(self.base + a, bytes(new[a:b]))
        self.master.status()  # ends the download sequence: the ECU publishes it
        self.image = new
        self.writes += 1


class XcpBenchSession(BenchSession):
    """A bench session that sets the factors and measures through XCP.

    Parameters
    ----------
    connect : callable
        Makes the plant-link client (dyno, torque demand, arming, heartbeat), as for
        :class:`BenchSession`.
    xcp_address : str
        ``HOST:PORT`` of the ECU's XCP on Ethernet slave.
    signals : sequence of str
        Signals measured through DAQ (:func:`daq_signals`).
    factors : sequence of str
        The campaign's factors (each needs an override label in the ECU).
    sample_period_s : float
        Sim time between DAQ samples in streaming mode (lockstep: ``steps_per_sample``
        base steps of 1 ms).
    xcp_timeout_s : float
        XCP command timeout.
    factor_mode : {"override", "map"}
        Write the dedicated override labels, or the set-point map cells around the operating
        point (:class:`bench.xcpmaps.MapCellWriter`).
    map_labels : mapping, optional
        Factor -> map label for ``"map"`` (default :data:`bench.xcpmaps.SETPOINT_MAPS`).
    **kw
        :class:`BenchSession` arguments (``lockstep``, ``steps_per_sample``, ...).
    """

    def __init__(
        self,
        connect: Callable[[], Any],
        xcp_address: str,
        signals: Sequence[str],
        factors: Sequence[str],
        *,
        sample_period_s: float = 0.05,
        xcp_timeout_s: float = 1.0,
        factor_mode: str = "override",
        map_labels: Mapping[str, str] | None = None,
        **kw: Any,
    ) -> None:
        if factor_mode not in ("override", "map"):
            raise ConfigError(
                f"xcp_factors {factor_mode!r} is not 'override' or 'map'", key="xcp_factors"
            )
        super().__init__(connect, **kw)
        self.factor_mode = factor_mode
        self.map_labels = dict(map_labels or {})
        self.xcp_address = xcp_address.removeprefix("xcp://")
        self.signals = list(signals)
        self.factors = list(factors)
        self.sample_period_s = float(sample_period_s)
        self.xcp_timeout_s = float(xcp_timeout_s)
        self.master: XcpMaster | None = None
        self.writer: Any = None  # OverrideWriter or MapCellWriter
        self._daq: queue.Queue[DaqSample] = queue.Queue()
        self._stream_safe = False
        self._original: Any = None  # what the writer found at the first connect
        self._segment: tuple[int, int] | None = None
        #: CRC-32 of the calibration segment at the first connect / after the last restore
        self.checksum_before: int | None = None
        self.checksum_after: int | None = None
        self.label_writes = 0
        self.daq_samples = 0
        self.dto_dropped = 0
        self._cycle_us = 10_000

    @property
    def restored(self) -> bool | None:
        """Whether the ECU's calibration segment was as found when the session ended."""
        if self.checksum_before is None or self.checksum_after is None:
            return None
        return self.checksum_before == self.checksum_after

    def xcp_summary(self) -> dict[str, Any]:
        """What the run summary reports of the XCP side."""
        m = self.master
        return {
            "address": self.xcp_address,
            "signals": list(self.signals),
            "label_writes": self.label_writes,
            "daq_samples": self.daq_samples,
            "dto_dropped": self.dto_dropped + (m.counters["dto_dropped"] if m else 0),
            "checksum_before": self.checksum_before,
            "checksum_after": self.checksum_after,
            "restored": self.restored,
        }

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> XcpBenchSession:
        """Connect the plant link (as :class:`BenchSession`) and the ECU's XCP: read the A2L,
        note the override labels and the image checksum (first connect), write the labels back
        to their original contents and start DAQ.

        Raises
        ------
        ConfigError
            At the first connect: no XCP slave answers at the address, or the ECU lacks the
            labels or signals the bench needs.
        """
        first = not getattr(self, "_connected_once", False)
        super().start()
        try:
            self._start_xcp(first)
        except BaseException:
            self._teardown(disarm=first)  # a refused first connect leaves the plant disarmed
            raise
        return self

    def _start_xcp(self, first: bool) -> None:
        master = XcpMaster.for_address(
            self.xcp_address, timeout_s=self.xcp_timeout_s, on_sample=self._on_daq
        )
        self.master = master.open()
        try:
            master.connect()
        except TransportError as exc:
            if not first:
                raise
            raise ConfigError(
                f"[plant] calibration = 'xcp': no XCP slave answers at {self.xcp_address} "
                f"({exc}); is the plant served with --xcp HOST:PORT?",
                key="xcp",
            ) from None
        text = master.identifier(4)
        objects = a2l_objects(text)
        self._segment = a2l_cal_segment(text)
        entries = []
        for name in self.signals:
            obj = objects.get(name)
            if obj is None or obj.kind != "MEASUREMENT" or obj.dtype != "FLOAT32_IEEE":
                raise ConfigError(
                    f"calibration = 'xcp': the ECU's A2L has no FLOAT32 MEASUREMENT {name!r} "
                    "to measure by DAQ",
                    key="xcp",
                )
            entries.append((name, obj.address, 4))
        if first:
            self.checksum_before = master.checksum(*self._segment)
        if self.factor_mode == "map":
            from bench.xcpmaps import MapCellWriter

            self.writer = MapCellWriter(master, text, self.factors, self.map_labels, self._original)
            self._original = self.writer.originals
        else:
            self.writer = OverrideWriter(master, objects, self.factors, self._original)
            self._original = self.writer.original
            self.writer.image = bytearray(master.upload(self.writer.base, self.writer.size))
        self.writer.restore()  # labels left by an earlier session or before a lost link
        event, prescaler = self._daq_event(master)
        self._daq = queue.Queue()
        master.start_daq(entries, event, prescaler)
        log.info(
            "XCP: %d signals by DAQ (event %d, prescaler %d) from %s",
            len(entries),
            event,
            prescaler,
            master.address,
        )

    def _daq_event(self, master: XcpMaster) -> tuple[int, int]:
        """The event and prescaler of the DAQ list: the slowest event whose cycle divides the
        sample period, prescaled to it (lockstep: every cycle, the bench takes the sample of
        each step's end)."""
        period = self.steps_per_sample * 1e-3 if self.lockstep else self.sample_period_s
        best: tuple[int, int, float] | None = None
        for k, cycle in enumerate(master.event_periods()):
            if cycle <= 0:
                continue
            n = period / cycle
            if abs(n - round(n)) < 1e-6 and round(n) >= 1 and (best is None or round(n) < best[1]):
                best = (k, round(n), cycle)
        if best is None or (best[1] > 255 and not self.lockstep):
            raise ConfigError(
                f"calibration = 'xcp': no DAQ event of the ECU divides the sample period "
                f"{period:g} s",
                key="xcp",
            )
        self._cycle_us = round(best[2] * 1e6)
        return best[0], 1 if self.lockstep else best[1]

    def _teardown(self, *, disarm: bool) -> None:
        super()._teardown(disarm=disarm)  # sender and heartbeat stopped, plant link closed
        master, self.master = self.master, None
        if master is None:
            return
        try:
            if self.writer is not None:
                self.writer.restore()
                self.label_writes += self.writer.writes
            master.stop_daq()
            if self._segment is not None:
                self.checksum_after = master.checksum(*self._segment)
            master.disconnect()
        except (TransportError, BenchError) as exc:
            log.warning("XCP: could not restore the override labels: %s", exc)
        finally:
            master.close()
            self.dto_dropped += master.counters["dto_dropped"]
            self.writer = None
        if disarm and self.restored is False:
            log.warning(
                "XCP: the ECU's calibration segment differs from the start (CRC %08X -> %08X)",
                self.checksum_before,
                self.checksum_after,
            )

    # ------------------------------------------------------------------ data
    def _on_measurement(self, m: Any) -> None:
        self._stream_safe = bool(getattr(m, "safe", False))  # the plant stream: safe flag only

    def _on_daq(self, s: DaqSample) -> None:
        self._daq.put(s)

    def _daq_at(self, t: float) -> DaqSample:
        """The DAQ sample of the last event at or before sim time ``t`` (older ones
        dropped)."""
        t_us = round(t * 1e6)
        want = t_us - t_us % max(self._cycle_us, 1)
        deadline = time.monotonic() + self.stale_s
        while True:
            left = deadline - time.monotonic()
            try:
                d = self._daq.get(timeout=max(left, 0.0))
            except queue.Empty:
                raise StreamStale(
                    f"no XCP DAQ sample of t={t:.3f} s for {self.stale_s} s"
                ) from None
            if round(d.time_s * 1e6) >= want:
                return d

    def next_sample(self) -> Sample:
        """The next DAQ sample (lockstep: step the plant, then its DAQ sample)."""
        self.check()
        if self.client is None:
            raise BenchError("bench session is not started")
        if self.lockstep:
            m = self.client.step(self.steps_per_sample)
            t = float(getattr(m, "time_s", math.nan))
            d = self._daq_at(t)
            sample = Sample(t, {**d.values, "time_s": t}, bool(getattr(m, "safe", False)))
        else:
            try:
                d = self._daq.get(timeout=self.stale_s)
            except queue.Empty:
                self.check()
                raise StreamStale(f"no XCP DAQ sample for {self.stale_s} s") from None
            backlog = self._daq.qsize()
            for _ in range(max(0, backlog - self.max_backlog)):
                try:
                    d = self._daq.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    break
            sample = Sample(d.time_s, {**d.values, "time_s": d.time_s}, self._stream_safe)
        self.daq_samples += 1
        return self._taken(sample)

    def _set(self, setpoints: Mapping[str, Any]) -> None:
        """Dyno and torque demand over the plant link; factor overrides into the ECU's labels
        over XCP."""
        sp = dict(setpoints)
        overrides = sp.pop("overrides", None)
        clear = sp.pop("clear_overrides", False)
        if sp:
            super()._set(sp)
        w = self.writer
        if w is None:
            return
        if self.factor_mode == "map":  # the cells follow the operating point
            w.note_op(sp.get("dyno_value"), sp.get("torque_demand_nm"))
            if w.op is None and self.last is not None:
                v = self.last.values
                w.note_op(v.get("speed_rpm"), v.get("torque_nm"))
            if overrides or clear or w.values:
                w.apply(overrides, clear)
        elif overrides or clear:
            w.apply(overrides, clear)

    def restart_plant(self) -> None:
        """As :meth:`BenchSession.restart_plant`; DAQ samples from before are dropped."""
        super().restart_plant()
        while True:
            try:
                self._daq.get_nowait()
            except queue.Empty:
                break


@contextlib.contextmanager
def open_xcp_session(
    address: str, plant: PlantSpec, settings: BenchSettings
) -> Iterator[tuple[XcpBenchSession, str]]:
    """Start the plant (or reach it) and its ECU's XCP, and a started session on both;
    yields ``(session, plant address)``.

    Raises
    ------
    ConfigError
        A plant that cannot serve XCP (an FMU, an address without ``[plant] xcp``), or no
        XCP slave at the address.
    """
    if plant.serve_args:
        raise ConfigError(
            "calibration = 'xcp' needs the plant's own ECU; an FMU plant has no XCP slave",
            key="calibration",
        )
    signals = daq_signals(settings, plant.measure)
    with contextlib.ExitStack() as stack:
        connect, lockstep, used, xcp = _resolve(address, plant, stack)
        session = XcpBenchSession(
            connect,
            xcp,
            signals,
            settings.factors,
            sample_period_s=1.0 / plant.stream_hz,
            factor_mode=plant.xcp_factors,
            map_labels=dict(plant.map_labels),
            lockstep=lockstep,
        )
        stack.enter_context(session)
        yield session, used


def _resolve(
    address: str, pl: PlantSpec, stack: contextlib.ExitStack
) -> tuple[Callable[[], Any], bool, str, str]:
    """``(connect, lockstep, plant address, XCP address)`` of a plant address."""
    from bench.runner import embedded_plant, inproc_connector, remote_connector

    if address == "embedded":
        emb = stack.enter_context(embedded_plant(pl, xcp=pl.xcp or "127.0.0.1:0"))
        addr = emb.address or ""
        return remote_connector(addr), pl.clock == "lockstep", addr, emb.xcp_address or ""
    if address.startswith("inproc"):
        from plant.executive import Plant
        from plant.link.xcp.server import for_plant

        model = Plant(pl.model, seed=pl.seed)
        srv = for_plant(model, pl.xcp or "127.0.0.1:0").start()
        stack.callback(srv.close)
        return (*inproc_connector(pl, model, address), address, srv.address)
    if not pl.xcp:
        raise ConfigError(
            f"calibration = 'xcp' with plant address {address!r} needs [plant] xcp = "
            "'HOST:PORT' (the ECU's XCP on Ethernet, e.g. python -m plant serve --xcp)",
            key="xcp",
        )
    return remote_connector(address), pl.clock == "lockstep", address, pl.xcp
