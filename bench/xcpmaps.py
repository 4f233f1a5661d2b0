"""Factors through the ECU's set-point maps: the map cells the ECU interpolates at the
operating point (``[plant] xcp_factors = "map"``).

An ECU without dedicated override labels is calibrated online by writing its maps. The ECU
looks a set-point up bilinearly over (engine speed, torque demand); it runs the value ``v`` at
the operating point exactly when the four cells around it hold ``v``. :class:`MapCellWriter`
therefore writes ``v`` into every cell of the patches that the operating point's neighbourhood
touches - speed +/- ``speed_margin_rpm``, torque demand +/- ``torque_margin_nm`` plus
``torque_margin_frac`` of it - and grows that set while the torque trim moves the demand (every
cell written so far keeps the current value, so the region stays flat). A "clear" writes the
cells back to the map as the bench found it (the whole map is uploaded at the first connect),
so leaving an operating point leaves the calibration unchanged.

Unlike an override, the value passes through the ECU's own set-point chain: the EGR map value
is still closed down by the smoke limiter's air priority, as it would be on a real ECU.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from bench.xcpmaster import A2lMap, XcpMaster, a2l_maps, changed_spans
from plant.errors import BenchError, ConfigError

#: The ECU's set-point map of each factor (a campaign's ``[maps] labels`` name others).
SETPOINT_MAPS: Mapping[str, str] = {
    "soi_deg": "SOI_Main_KF",
    "rail_bar": "RailP_Set_KF",
    "egr_pct": "EGR_Pos_KF",
    "vgt_pct": "VGT_Pos_KF",
}


def _bracket(axis: np.ndarray, lo: float, hi: float) -> range:
    """Indices of the breakpoints of every axis segment that ``[lo, hi]`` touches."""
    n = axis.size
    i0 = int(np.clip(np.searchsorted(axis, lo, side="right") - 1, 0, n - 1))
    i1 = int(np.clip(np.searchsorted(axis, hi, side="left"), 0, n - 1))
    return range(i0, max(i0, i1) + 1)


class _Map:
    """One map of the ECU: its place, axes and the contents the bench found."""

    def __init__(self, master: XcpMaster, info: A2lMap, original: bytes | None) -> None:
        self.info = info
        self.x = np.frombuffer(master.upload(info.x_axis[1], 8 * info.x_axis[2]), "<f8")
        self.y = np.frombuffer(master.upload(info.y_axis[1], 8 * info.y_axis[2]), "<f8")
        self.size = 8 * self.x.size * self.y.size
        self.original = original if original is not None else master.upload(info.address, self.size)
        self.image = bytearray(master.upload(info.address, self.size))
        self.cells: set[tuple[int, int]] = set()


class MapCellWriter:
    """Writes factor values into the ECU's set-point maps around the operating point.

    Parameters
    ----------
    master : XcpMaster
        Connected master.
    a2l : str
        The ECU's A2L text.
    factors : sequence of str
        The factors the bench sets.
    labels : mapping, optional
        Factor -> map label (default :data:`SETPOINT_MAPS`).
    originals : mapping, optional
        Map label -> contents found at the first connect (None: read them now).
    speed_margin_rpm, torque_margin_nm, torque_margin_frac : float
        The neighbourhood of the operating point whose cells are written.
    """

    def __init__(
        self,
        master: XcpMaster,
        a2l: str,
        factors: Sequence[str],
        labels: Mapping[str, str] | None = None,
        originals: Mapping[str, bytes] | None = None,
        *,
        speed_margin_rpm: float = 60.0,
        torque_margin_nm: float = 5.0,
        torque_margin_frac: float = 0.05,
    ) -> None:
        names = {**SETPOINT_MAPS, **(labels or {})}
        maps = a2l_maps(a2l)
        self.master = master
        self.maps: dict[str, _Map] = {}
        for f in factors:
            label = names.get(f)
            if label is None:
                raise ConfigError(
                    f"xcp_factors = 'map': factor {f!r} has no set-point map in the ECU "
                    "(fuel is a result of the torque structure); use the override labels",
                    key="xcp_factors",
                )
            if label not in maps:
                raise ConfigError(
                    f"xcp_factors = 'map': the ECU's A2L has no MAP {label!r} for {f}",
                    key="xcp_factors",
                )
            orig = (originals or {}).get(label)
            self.maps[f] = _Map(master, maps[label], orig)
        self.margins = (float(speed_margin_rpm), float(torque_margin_nm), float(torque_margin_frac))
        self.values: dict[str, float] = {}
        self.op: tuple[float, float] | None = None
        self.writes = 0

    @property
    def originals(self) -> dict[str, bytes]:
        """Map label -> contents found at the first connect."""
        return {m.info.name: m.original for m in self.maps.values()}

    def note_op(self, speed_rpm: float | None, torque_demand_nm: float | None) -> None:
        """The operating point the ECU looks its maps up at (dyno speed, torque demand)."""
        if speed_rpm is None or torque_demand_nm is None:
            return
        if math.isfinite(speed_rpm) and math.isfinite(torque_demand_nm):
            self.op = (float(speed_rpm), float(torque_demand_nm))

    def _cells_at(self, m: _Map) -> set[tuple[int, int]]:
        if self.op is None:
            raise BenchError("map cells cannot be written before the operating point is known")
        n, t = self.op
        dn, dt, frac = self.margins
        dt = dt + frac * abs(t)
        xs, ys = _bracket(m.x, n - dn, n + dn), _bracket(m.y, t - dt, t + dt)
        return {(j, i) for j in ys for i in xs}

    def apply(
        self, overrides: Mapping[str, float] | None, clear: bool | Iterable[str] = False
    ) -> None:
        """Clear ``clear`` (True: every factor) back to the found maps, then write
        ``overrides`` (and keep the region of the factors in force covering the current
        operating point) in one download sequence."""
        wanted = self.maps if clear is True else (clear or ())
        cleared = [f for f in wanted if f in self.maps]
        for f in cleared:
            self.values.pop(f, None)
            self.maps[f].cells.clear()
        for f, v in (overrides or {}).items():
            if f not in self.maps:
                raise BenchError(f"factor {f!r} has no map the bench writes")
            if not math.isfinite(float(v)):
                raise BenchError(f"map value {f} = {v!r} is not a finite number")
            self.values[f] = float(v)
        writes: list[tuple[_Map, bytearray]] = []
        for f, m in self.maps.items():
            new = bytearray(m.original)
            if f in self.values:
                m.cells |= self._cells_at(m)
                nx = m.x.size
                for j, i in m.cells:
                    off = 8 * (j * nx + i)
                    new[off : off + 8] = np.float64(self.values[f]).tobytes()
            writes.append((m, new))
        self._write(writes)

    def restore(self) -> None:
        """Write every map back to what it held when the bench connected."""
        self.values.clear()
        for m in self.maps.values():
            m.cells.clear()
        self._write([(m, bytearray(m.original)) for m in self.maps.values()])

    def _write(self, writes: list[tuple[_Map, bytearray]]) -> None:
        done = False
        for m, new in writes:
            for a, b in changed_spans(m.image, new):
                self.master.download(m.info.address + a, bytes(new[a:b]))
                done = True
            m.image = new
        if done:
            self.master.status()  # ends the download sequence: the ECU publishes it
            self.writes += 1
