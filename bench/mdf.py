"""Export the store's per-point traces as an MDF4 file (asammdf).

asammdf keeps data in memory until ``save()``, so traces are logged into the crash-safe store
during the run and written to MDF afterwards. One channel group per point (``point <id>``,
with operating point and status in the comment), every channel appended in bulk (one
``append`` per group, never per sample); channel names and units come from the signal
dictionary. The file is written to a temporary name and renamed.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from bench.store import Store
from plant.errors import StoreError
from plant.signals import BY_NAME

log = logging.getLogger(__name__)


def export_mdf(store: Store, path: str | os.PathLike[str]) -> dict[str, Any]:
    """Write every traced point of ``store`` to the MDF4 file ``path``.

    Returns
    -------
    dict
        ``path``, ``points``, ``channels`` (per group), ``samples`` (total).

    Raises
    ------
    StoreError
        If the store holds no trace.
    """
    from asammdf import MDF, Signal

    out = Path(path)
    points = store.traced_points()
    if not points:
        raise StoreError(f"store {store.path} holds no traces yet (no completed point)")
    info = store.points().set_index("point_id")
    meta = store.meta()
    mdf = MDF(version="4.10")
    n_samples = 0
    n_channels = 0
    try:
        mdf.header.comment = (
            f"campaign {meta.get('name')} sha256 {meta.get('hash')} "
            f"toolkit {meta.get('package_version')}"
        )
        for pid in points:
            tr = store.trace(pid)
            if "time_s" not in tr.columns or tr.empty:
                continue
            t = tr["time_s"].to_numpy(dtype=np.float64)
            order = np.argsort(t, kind="stable")
            t = t[order]
            sigs = []
            for col in tr.columns:
                if col == "time_s":
                    continue
                spec = BY_NAME.get(col)
                sigs.append(
                    Signal(
                        samples=tr[col].to_numpy(dtype=np.float32)[order],
                        timestamps=t,
                        name=col,
                        unit=spec.unit if spec else "",
                        comment=spec.description if spec else col,
                    )
                )
            if not sigs:
                continue
            row = info.loc[pid]
            mdf.append(
                sigs,
                comment=(
                    f"point {pid} op {int(row['op_id'])} {row['speed_rpm']:g} rpm "
                    f"{row['torque_nm']:g} Nm status {row['status']}"
                ),
            )
            n_samples += len(t)
            n_channels = max(n_channels, len(sigs))
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.mf4")
        written = Path(mdf.save(tmp, overwrite=True))
    finally:
        mdf.close()
    os.replace(written, out)
    log.info("wrote %s: %d points", out, len(points))
    return {"path": str(out), "points": len(points), "channels": n_channels, "samples": n_samples}
