"""Run order that saves bench time: operating point by operating point, and inside each a short
tour through factor space (nearest neighbour, then 2-opt) so consecutive points are close."""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

log = logging.getLogger(__name__)


def path_length(x: np.ndarray, order: np.ndarray | None = None) -> float:
    """Length of the open path visiting the rows of ``x`` in ``order`` (default: as given)."""
    x = np.asarray(x, dtype=float)
    if order is not None:
        x = x[np.asarray(order)]
    if len(x) < 2:
        return 0.0
    return float(np.sum(np.sqrt(np.sum(np.diff(x, axis=0) ** 2, axis=1))))


def tour(x: np.ndarray, *, start: int | None = None, max_passes: int = 1000) -> np.ndarray:
    """A short open path through the rows of ``x``: nearest neighbour, then 2-opt.

    Parameters
    ----------
    x : ndarray (n, k)
        Points (use comparable units, e.g. coded).
    start : int, optional
        First point (default: the point nearest the centroid -- a moderate setting first).
    max_passes : int
        Upper bound on 2-opt improvements.

    Returns
    -------
    ndarray of int
        A permutation of ``range(n)``.
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n <= 2:
        return np.arange(n)
    d = np.sqrt(np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=2))
    if start is None:
        start = int(np.argmin(np.sum((x - x.mean(axis=0)) ** 2, axis=1)))
    visited = np.zeros(n, dtype=bool)
    path = [start]
    visited[start] = True
    for _ in range(n - 1):
        row = np.where(visited, np.inf, d[path[-1]])
        j = int(np.argmin(row))
        path.append(j)
        visited[j] = True
    p = np.array(path)
    # 2-opt on an open path with a fixed start: reverse p[i..j], 1 <= i < j <= n-1
    ii, jj = np.triu_indices(n, k=1)
    keep = ii >= 1
    ii, jj = ii[keep], jj[keep]
    for _ in range(max_passes):
        a, b = p[ii - 1], p[ii]
        c = p[jj]
        has_next = jj < n - 1
        dn = np.zeros(len(jj))
        e = p[np.minimum(jj + 1, n - 1)]
        dn[has_next] = d[c[has_next], e[has_next]] - d[b[has_next], e[has_next]]
        gain = d[a, b] - d[a, c] + dn
        k = int(np.argmax(gain))
        if not gain[k] > 1e-12:
            break
        i, j = ii[k], jj[k]
        p[i : j + 1] = p[i : j + 1][::-1].copy()
    return p


def order_points(
    points: pd.DataFrame, coded: np.ndarray, operating_points: pd.DataFrame, *, start_order: int = 0
) -> np.ndarray:
    """Run order for ``points`` (one entry per row, starting at ``start_order``).

    Operating points are visited along a short tour over speed and torque (scaled to their
    ranges, starting at the lowest load), and the points of each operating point along a
    short tour through the coded factor space.
    """
    ops = operating_points.set_index("op_id")
    used = [o for o in ops.index if (points["op_id"] == o).any()]
    extra = sorted(set(points["op_id"]) - set(ops.index))
    if extra:
        used += extra
    op_xy = np.array(
        [
            [ops.loc[o, "speed_rpm"], ops.loc[o, "torque_nm"]]
            if o in ops.index
            else [np.inf, np.inf]
            for o in used
        ],
        dtype=float,
    )
    finite = np.isfinite(op_xy).all(axis=1)
    if finite.sum() > 1:
        xy = op_xy[finite]
        span = np.maximum(xy.max(axis=0) - xy.min(axis=0), 1e-12)
        z = (xy - xy.min(axis=0)) / span
        first = int(np.argmin(z.sum(axis=1)))
        seq = [np.array(used)[finite][k] for k in tour(z, start=first)]
        seq += [o for o, f in zip(used, finite, strict=True) if not f]
    else:
        seq = used
    order = np.empty(len(points), dtype=int)
    nxt = start_order
    op_col = points["op_id"].to_numpy()
    for o in seq:
        rows = np.flatnonzero(op_col == o)
        for r in rows[tour(coded[rows])]:
            order[r] = nxt
            nxt += 1
    return order
