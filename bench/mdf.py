"""Export the store's per-point traces as an MDF4 file (asammdf).

asammdf keeps data in memory until ``save()``, so traces are logged into the crash-safe store
during the run and written to MDF afterwards. Two layouts:

* one channel group per point (default): the group's acquisition name is
  ``point <id> op <op_id> (<speed> rpm, <torque> Nm) <status>`` (``acq_source`` names the
  point too), the comment repeats it; ``MDF.get("speed_rpm", group=g)`` reads a channel of a
  group and :func:`group_of` finds the group of a point id;
* ``single_group=True``: every point in one group, in run order, with ``point_id`` and
  ``op_id`` channels, so ``to_dataframe()`` gives one tidy frame. The master (time) channel
  must increase: if a point's simulation time does not start after the previous point's
  end (points run on several plants), its times are shifted and the plant's own time is
  kept in the ``sim_time_s`` channel (present in both layouts).

Every channel has its unit and comment from the signal dictionary (``point_id``, ``op_id``
and ``sim_time_s`` have their own). The header's start time is the measurement's start (the
wall-clock start of the first exported point, from the store), not the time of the export.
Channels are appended in bulk (one ``append`` per group, never per sample). The file is
written to a temporary name and renamed.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bench.store import Store
from plant.errors import ConfigError, StoreError
from plant.signals import BY_NAME

log = logging.getLogger(__name__)

__all__ = ["export_mdf", "group_of", "parse_points"]

_EXTRA = {
    "point_id": ("-", "plan point id (bench store)"),
    "op_id": ("-", "operating point id of the plan point"),
    "sim_time_s": ("s", "plant simulation time of the sample"),
}
_RANGE_RE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")


def parse_points(spec: str) -> list[int]:
    """``"0,3,5-9"`` -> ``[0, 3, 5, 6, 7, 8, 9]`` (ConfigError naming a bad item)."""
    out: list[int] = []
    for item in spec.split(","):
        m = _RANGE_RE.match(item)
        if not m:
            raise ConfigError(
                f"--points: bad item {item.strip()!r} (use ids and ranges: 0,3,5-9)",
                key="--points",
            )
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo:
            raise ConfigError(f"--points: range {item.strip()!r} is reversed", key="--points")
        out.extend(i for i in range(lo, hi + 1) if i not in out)
    return out


def group_of(mdf: Any, point_id: int) -> int:
    """Index of the channel group of ``point_id`` in an MDF written by :func:`export_mdf`."""
    prefix = f"point {int(point_id)} "
    for i, grp in enumerate(mdf.groups):
        if (grp.channel_group.acq_name or "").startswith(prefix):
            return i
    raise KeyError(f"no channel group of point {point_id}")


def _group_name(row: pd.Series, pid: int) -> str:
    return (
        f"point {pid} op {int(row['op_id'])} ({row['speed_rpm']:g} rpm, "
        f"{row['torque_nm']:g} Nm) {row['status']}"
    )


def _unit_comment(col: str) -> tuple[str, str]:
    if col in _EXTRA:
        return _EXTRA[col]
    spec = BY_NAME.get(col)
    return (spec.unit, spec.description) if spec else ("", f"{col} (not in the signal dictionary)")


def _signals(frame: pd.DataFrame, t: np.ndarray) -> list[Any]:
    from asammdf import Signal

    sigs = []
    for col in frame.columns:
        unit, comment = _unit_comment(col)
        dtype = np.int32 if col in ("point_id", "op_id") else np.float32
        if col == "sim_time_s":
            dtype = np.float64
        sigs.append(
            Signal(
                samples=frame[col].to_numpy(dtype=dtype),
                timestamps=t,
                name=col,
                unit=unit,
                comment=comment,
            )
        )
    return sigs


def _trace(store: Store, pid: int) -> pd.DataFrame | None:
    tr = store.trace(pid)
    if "time_s" not in tr.columns or tr.empty or len(tr.columns) < 2:
        return None
    tr = tr.sort_values("time_s", kind="stable").reset_index(drop=True)
    return tr.rename(columns={"time_s": "sim_time_s"})


def _start_time(times: pd.DataFrame, pids: list[int]) -> _dt.datetime | None:
    started = times.set_index("point_id").loc[pids, "started"].dropna()
    if started.empty:
        return None
    first = min(_dt.datetime.fromisoformat(str(s)) for s in started)
    return first if first.tzinfo else first.replace(tzinfo=_dt.UTC)


def _select(store: Store, points: Iterable[int] | None) -> tuple[list[int], list[int]]:
    traced = store.traced_points()
    if points is None:
        return traced, []
    want = [int(p) for p in points]
    known = set(store.points()["point_id"].astype(int))
    unknown = [p for p in want if p not in known]
    if unknown:
        raise ConfigError(
            f"--points: no point {unknown[0]} in the store"
            + (f" (nor {', '.join(map(str, unknown[1:]))})" if len(unknown) > 1 else ""),
            key="--points",
        )
    have = set(traced)
    return [p for p in traced if p in set(want)], [p for p in want if p not in have]


def export_mdf(
    store: Store,
    path: str | os.PathLike[str],
    *,
    points: Iterable[int] | None = None,
    single_group: bool = False,
) -> dict[str, Any]:
    """Write the traced points of ``store`` to the MDF4 file ``path``.

    Parameters
    ----------
    points : iterable of int, optional
        Only these point ids (default: every traced point).
    single_group : bool
        All points in one channel group with ``point_id`` / ``op_id`` channels.

    Returns
    -------
    dict
        ``path``, ``points``, ``groups``, ``channels`` (per group), ``samples`` (total),
        ``start_time`` (ISO), ``untraced`` (selected points without a trace).

    Raises
    ------
    StoreError
        The store (or the selection) holds no trace.
    ConfigError
        A selected point id that is not in the store.
    """
    from asammdf import MDF

    out = Path(path)
    pids, untraced = _select(store, points)
    if untraced:
        log.warning("points without a trace (not exported): %s", untraced)
    if not pids:
        what = "the selected points have" if points is not None else f"store {store.path} holds"
        raise StoreError(f"{what} no traces yet (no completed point)")
    info = store.points().set_index("point_id")
    meta = store.meta()
    start = _start_time(store.point_times(), pids)
    mdf = MDF(version="4.10")
    try:
        mdf.header.comment = (  # near the file's start: the writer's mark for a later -o
            f"hil-calibrate bench: campaign {meta.get('name')} sha256 {meta.get('hash')} "
            f"toolkit {meta.get('package_version')}"
        )
        if start is not None:
            mdf.header.start_time = start
        stats = (_one_group if single_group else _per_point)(mdf, store, pids, info)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.mf4")
        written = Path(mdf.save(tmp, overwrite=True))
    finally:
        mdf.close()
    os.replace(written, out)
    log.info("wrote %s: %d points in %d group(s)", out, stats["points"], stats["groups"])
    return {
        "path": str(out),
        **stats,
        "start_time": start.isoformat() if start else None,
        "untraced": untraced,
    }


def _source(name: str) -> Any:
    from asammdf.blocks.source_utils import Source

    return Source(
        name=name,
        path="hil-calibrate bench",
        comment="plant trace recorded by the bench",
        source_type=Source.SOURCE_TOOL,
        bus_type=Source.BUS_TYPE_NONE,
    )


def _per_point(mdf: Any, store: Store, pids: list[int], info: pd.DataFrame) -> dict[str, int]:
    n_samples = n_channels = n_points = 0
    for pid in pids:
        tr = _trace(store, pid)
        if tr is None:
            continue
        t = tr["sim_time_s"].to_numpy(dtype=np.float64)
        name = _group_name(info.loc[pid], pid)
        sigs = _signals(tr, t)
        mdf.append(sigs, acq_name=name, acq_source=_source(name), comment=name)
        n_samples += len(t)
        n_channels = max(n_channels, len(sigs))
        n_points += 1
    return {"points": n_points, "groups": n_points, "channels": n_channels, "samples": n_samples}


def _one_group(mdf: Any, store: Store, pids: list[int], info: pd.DataFrame) -> dict[str, int]:
    frames, times, shifted = [], [], 0
    last = -np.inf
    for pid in pids:
        tr = _trace(store, pid)
        if tr is None:
            continue
        t = tr["sim_time_s"].to_numpy(dtype=np.float64)
        if t[0] <= last:  # overlapping plant clocks (several benches): keep time increasing
            dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
            t = t + (last - t[0] + dt)
            shifted += 1
        last = float(t[-1])
        tr.insert(0, "op_id", int(info.loc[pid, "op_id"]))
        tr.insert(0, "point_id", int(pid))
        frames.append(tr)
        times.append(t)
    if shifted:
        log.warning("%d points' times shifted to keep the master channel increasing", shifted)
    frame = pd.concat(frames, ignore_index=True)  # a channel missing in a point -> NaN there
    t = np.concatenate(times)
    name = f"{len(frames)} points (single group)"
    sigs = _signals(frame, t)
    mdf.append(sigs, acq_name=name, acq_source=_source(name), comment=name)
    return {"points": len(frames), "groups": 1, "channels": len(sigs), "samples": len(t)}
