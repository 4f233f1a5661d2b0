"""Operating points: explicit lists, speed x torque grids, and points clustered from a cycle.

Every function returns a DataFrame with columns ``op_id`` (0..k-1), ``speed_rpm``,
``torque_nm`` and ``weight`` (non-negative, summing to one).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from plant.errors import ConfigError, PlanError

log = logging.getLogger(__name__)

COLUMNS = ["op_id", "speed_rpm", "torque_nm", "weight"]


def _finish(speed: np.ndarray, torque: np.ndarray, weight: np.ndarray) -> pd.DataFrame:
    total = float(np.sum(weight))
    if not total > 0:
        raise ConfigError("operating point weights must not all be zero")
    df = pd.DataFrame(
        {
            "speed_rpm": speed.astype(float),
            "torque_nm": torque.astype(float),
            "weight": weight.astype(float) / total,
        }
    )
    df.insert(0, "op_id", np.arange(len(df), dtype=int))
    return df


def explicit_points(points: Iterable[Mapping[str, float]]) -> pd.DataFrame:
    """Operating points from a list of ``{speed_rpm, torque_nm[, weight]}`` mappings.

    Weights default to 1 and are normalised to sum to one; duplicates are an error.
    """
    rows = list(points)
    if not rows:
        raise ConfigError("no operating points given")
    problems = []
    speed, torque, weight = [], [], []
    for i, p in enumerate(rows):
        try:
            s, t, w = float(p["speed_rpm"]), float(p["torque_nm"]), float(p.get("weight", 1.0))
        except (KeyError, TypeError, ValueError) as exc:
            problems.append(f"operating_points[{i}]: needs numeric speed_rpm and torque_nm ({exc})")
            continue
        if not (np.isfinite([s, t, w]).all() and s > 0 and w >= 0):
            problems.append(
                f"operating_points[{i}]: speed_rpm must be > 0, weight >= 0, all finite"
            )
        speed.append(s)
        torque.append(t)
        weight.append(w)
    seen: dict[tuple[float, float], int] = {}
    for i, key in enumerate(zip(speed, torque, strict=True)):
        if key in seen:
            problems.append(
                f"operating_points[{i}]: duplicate of operating_points[{seen[key]}] "
                f"({key[0]:g} rpm, {key[1]:g} Nm)"
            )
        seen.setdefault(key, i)
    if problems:
        raise ConfigError(
            problems[0]
            if len(problems) == 1
            else f"{len(problems)} problems in the operating points",
            problems=problems,
        )
    return _finish(np.array(speed), np.array(torque), np.array(weight))


def grid_points(speed_rpm: Sequence[float], torque_nm: Sequence[float]) -> pd.DataFrame:
    """A speed x torque grid of operating points with equal weights (speed varies slowest)."""
    s = np.asarray(speed_rpm, dtype=float)
    t = np.asarray(torque_nm, dtype=float)
    if s.size == 0 or t.size == 0:
        raise ConfigError("operating_grid: speed_rpm and torque_nm need at least one value each")
    if len(np.unique(s)) != s.size or len(np.unique(t)) != t.size:
        raise ConfigError("operating_grid: values repeat")
    if not (np.isfinite(s).all() and np.isfinite(t).all() and (s > 0).all()):
        raise ConfigError("operating_grid: values must be finite and speeds > 0")
    ss, tt = np.meshgrid(s, t, indexing="ij")
    return _finish(ss.ravel(), tt.ravel(), np.ones(ss.size))


def _kmeans_pp(x: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centres = [x[rng.choice(len(x), p=w / w.sum())]]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        p = w * d2
        if p.sum() <= 0:
            p = w.copy()
        c = x[rng.choice(len(x), p=p / p.sum())]
        centres.append(c)
        d2 = np.minimum(d2, np.sum((x - c) ** 2, axis=1))
    return np.array(centres)


def cycle_points(
    time_s: Sequence[float],
    speed_rpm: Sequence[float],
    torque_nm: Sequence[float],
    k: int,
    *,
    min_torque_nm: float = 0.0,
    min_speed_rpm: float = 0.0,
    seed: int = 0,
    n_init: int = 4,
    max_iter: int = 100,
) -> pd.DataFrame:
    """Cluster a speed/torque time series into ``k`` operating points weighted by dwell time.

    Each sample is weighted with the time it represents (forward difference of ``time_s``);
    samples below ``min_torque_nm`` or ``min_speed_rpm`` (motoring, standstill) are left out.
    A weighted k-means (k-means++ start, ``n_init`` seeded restarts) runs on speed and torque
    scaled to their ranges; each point is the dwell-weighted centroid of its cluster and its
    weight is the cluster's share of the retained dwell time.

    Parameters
    ----------
    time_s, speed_rpm, torque_nm : sequence of float
        The series (same length, time strictly increasing).
    k : int
        Number of operating points.
    min_torque_nm, min_speed_rpm : float
        Samples below these are dropped.
    seed : int
        Seed of the k-means starts.
    n_init, max_iter : int
        Restarts and Lloyd iterations per restart.

    Returns
    -------
    DataFrame
        ``op_id, speed_rpm, torque_nm, weight`` sorted by speed then torque, weights sum to 1.

    Raises
    ------
    PlanError
        Bad series (length mismatch, non-increasing time, NaN) or fewer distinct retained
        samples than ``k``.
    """
    t = np.asarray(time_s, dtype=float)
    s = np.asarray(speed_rpm, dtype=float)
    q = np.asarray(torque_nm, dtype=float)
    if not (t.shape == s.shape == q.shape) or t.ndim != 1:
        raise PlanError(
            f"cycle series lengths differ: time {t.shape}, speed {s.shape}, torque {q.shape}"
        )
    if k < 1:
        raise ConfigError(f"operating_cycle.points must be >= 1, got {k}")
    if t.size < 2:
        raise PlanError("cycle series needs at least two samples")
    if not (np.isfinite(t).all() and np.isfinite(s).all() and np.isfinite(q).all()):
        raise PlanError("cycle series contains NaN or infinite values")
    dt = np.diff(t)
    if (dt <= 0).any():
        raise PlanError(
            f"cycle time is not strictly increasing at sample {int(np.argmax(dt <= 0)) + 1}"
        )
    w = np.append(dt, dt[-1])
    keep = (q >= min_torque_nm) & (s >= min_speed_rpm)
    s, q, w = s[keep], q[keep], w[keep]
    distinct = len(np.unique(np.column_stack([s, q]), axis=0)) if s.size else 0
    if distinct < k:
        raise PlanError(
            f"the cycle has only {distinct} distinct samples at torque >= "
            f"{min_torque_nm:g} Nm; cannot make {k} operating points"
        )
    lo = np.array([s.min(), q.min()])
    span = np.maximum(np.array([s.max(), q.max()]) - lo, 1e-12)
    x = (np.column_stack([s, q]) - lo) / span
    rng = np.random.default_rng(seed)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for _ in range(max(1, n_init)):
        c = _kmeans_pp(x, w, k, rng)
        for _it in range(max_iter):
            d2 = ((x[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
            lab = np.argmin(d2, axis=1)
            mass = np.bincount(lab, weights=w, minlength=k)
            new = np.column_stack(
                [np.bincount(lab, weights=w * x[:, j], minlength=k) for j in range(2)]
            )
            empty = mass <= 0
            new[~empty] /= mass[~empty, None]
            if empty.any():  # re-seed empty clusters at the worst-served samples
                far = np.argsort(-w * d2[np.arange(len(x)), lab])[: int(empty.sum())]
                new[empty] = x[far]
            if np.allclose(new, c, atol=1e-10):
                c = new
                break
            c = new
        d2 = ((x[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        lab = np.argmin(d2, axis=1)
        inertia = float(np.sum(w * d2[np.arange(len(x)), lab]))
        if best is None or inertia < best[0]:
            best = (inertia, c, lab)
    _, c, lab = best  # type: ignore[misc]  # n_init >= 1 guarantees a result
    mass = np.bincount(lab, weights=w, minlength=k)
    centre = c * span + lo
    order = np.lexsort((centre[:, 1], centre[:, 0]))
    centre, mass = centre[order], mass[order]
    log.debug("clustered %d samples into %d operating points", s.size, k)
    return _finish(centre[:, 0], centre[:, 1], mass)


def from_trace(trace: pd.DataFrame, k: int, **kwargs: float) -> pd.DataFrame:
    """:func:`cycle_points` on a trace DataFrame with ``time_s, speed_rpm, torque_nm``."""
    missing = [c for c in ("time_s", "speed_rpm", "torque_nm") if c not in trace.columns]
    if missing:
        raise PlanError(f"cycle trace lacks column(s) {', '.join(missing)}")
    return cycle_points(trace["time_s"], trace["speed_rpm"], trace["torque_nm"], k, **kwargs)


def normalise(ops: pd.DataFrame) -> pd.DataFrame:
    """Validate an operating-point table and return a clean copy with weights summing to 1."""
    missing = [c for c in ("speed_rpm", "torque_nm") if c not in ops.columns]
    if missing:
        raise ConfigError(f"operating points lack column(s) {', '.join(missing)}")
    w = ops["weight"].to_numpy(dtype=float) if "weight" in ops.columns else np.ones(len(ops))
    if len(ops) == 0:
        raise ConfigError("no operating points given")
    df = _finish(ops["speed_rpm"].to_numpy(dtype=float), ops["torque_nm"].to_numpy(dtype=float), w)
    if "op_id" in ops.columns:
        ids = ops["op_id"].to_numpy()
        if len(set(ids.tolist())) != len(ids):
            raise ConfigError("operating point ids repeat")
        df["op_id"] = ids.astype(int)
    return df
