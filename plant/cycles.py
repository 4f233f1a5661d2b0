"""Drive cycles shipped as package data (WLTC class 3b, NEDC).

The traces are the regulations' 1 Hz speed tables (see ``plant/data/cycles/README.md`` for
their provenance). :func:`load_cycle` returns them as a :class:`pandas.DataFrame`;
:func:`cycle_speed` interpolates a trace at arbitrary times.
"""

from __future__ import annotations

import logging
import os
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from plant.errors import FormatError, UnknownNameError

log = logging.getLogger(__name__)

#: Cycle name -> file name under ``plant/data/cycles``.
CYCLES: dict[str, str] = {"wltc3b": "wltc_class3b.csv", "nedc": "nedc.csv"}

#: Regulation tolerance band of a speed trace: +/- this speed ...
TOLERANCE_KMH = 2.0
#: ... and +/- this time shift.
TOLERANCE_S = 1.0


def cycle_names() -> tuple[str, ...]:
    """Names of the shipped cycles."""
    return tuple(CYCLES)


def is_cycle_file(name: object) -> bool:
    """True when ``name`` names a cycle CSV file rather than a shipped cycle."""
    return isinstance(name, str | os.PathLike) and str(name).lower().endswith(".csv")


def check_cycle_name(name: object, what: str = "cycle") -> str:
    """``name`` if it is a shipped cycle or an existing CSV file; else a clear error.

    Raises
    ------
    UnknownNameError
        Neither a shipped name nor a ``.csv`` path.
    FormatError
        A ``.csv`` path that does not exist.
    """
    if is_cycle_file(name):
        if not Path(str(name)).is_file():
            raise FormatError("cycle file does not exist", path=str(name))
        return str(name)
    if name not in CYCLES:
        raise UnknownNameError(what, str(name), [*CYCLES, "<file>.csv"])
    return str(name)


def load_cycle(name: str) -> pd.DataFrame:
    """Load a drive cycle: a shipped one by name, or a user's CSV file.

    Parameters
    ----------
    name : str
        ``"wltc3b"``, ``"nedc"``, or the path of a CSV file (``*.csv``) with the header
        ``time_s,speed_kmh`` (time in s, strictly increasing, from any start; speed in km/h,
        not negative). A user's file is shifted to start at 0 s.

    Returns
    -------
    pandas.DataFrame
        Columns ``time_s`` (float, s, from 0) and ``speed_kmh`` (float, km/h).

    Raises
    ------
    UnknownNameError
        For an unknown cycle name; the message lists the valid names.
    FormatError
        A damaged shipped file or a bad user file (missing file, wrong columns, non-numeric,
        time not increasing, negative speed, fewer than two rows), naming the file and row.
    """
    if is_cycle_file(name):
        return _read_cycle_file(Path(str(name)), user=True)
    try:
        fname = CYCLES[name]
    except (KeyError, TypeError):
        raise UnknownNameError("cycle", str(name), [*CYCLES, "<file>.csv"]) from None
    ref = resources.files("plant") / "data" / "cycles" / fname
    with resources.as_file(ref) as path:
        df = _read_cycle_file(Path(path), user=False, label=fname)
    log.debug("loaded cycle %s: %d rows", name, len(df))
    return df


def _read_cycle_file(path: Path, *, user: bool, label: str | None = None) -> pd.DataFrame:
    where = label or str(path)
    if not path.is_file():
        raise FormatError("cycle file does not exist", path=where)
    try:
        df = pd.read_csv(path, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise FormatError(f"not a readable CSV file ({exc})", path=where) from None
    if list(df.columns) != ["time_s", "speed_kmh"]:
        raise FormatError(
            f"expected the header time_s,speed_kmh, got {','.join(map(str, df.columns))}",
            path=where,
        )
    if len(df) < 2:
        raise FormatError(f"a cycle needs at least two rows, got {len(df)}", path=where)
    for col in df.columns:
        num = pd.to_numeric(df[col], errors="coerce")
        bad = np.flatnonzero(num.isna().to_numpy() | ~np.isfinite(num.to_numpy(dtype=float)))
        if bad.size:
            raise FormatError(
                f"{col}: not a finite number in row {int(bad[0]) + 2}: {df[col].iloc[bad[0]]!r}",
                path=where,
            )
        df[col] = num.astype(float)
    t = df["time_s"].to_numpy()
    v = df["speed_kmh"].to_numpy()
    if np.any(np.diff(t) <= 0):
        row = int(np.argmax(np.diff(t) <= 0)) + 3
        raise FormatError(f"time_s is not strictly increasing at row {row}", path=where)
    if np.any(v < 0):
        raise FormatError(f"negative speed in row {int(np.argmax(v < 0)) + 2}", path=where)
    if user and t[0] != 0.0:
        df["time_s"] = t - t[0]
    return df.reset_index(drop=True)


def cycle_speed(cycle: pd.DataFrame, time_s: np.ndarray | float) -> np.ndarray:
    """Linearly interpolated cycle speed (km/h) at ``time_s`` (held beyond the ends)."""
    return np.interp(time_s, cycle["time_s"].to_numpy(), cycle["speed_kmh"].to_numpy())


def tolerance_band(
    cycle: pd.DataFrame,
    time_s: np.ndarray,
    tol_kmh: float = TOLERANCE_KMH,
    tol_s: float = TOLERANCE_S,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits of the regulation tolerance band at ``time_s``.

    The band at time t is ``[min v_ref(t') - tol_kmh, max v_ref(t') + tol_kmh]`` over
    ``t' in [t - tol_s, t + tol_s]`` (the trace is piecewise linear, so the extremes are at
    the window ends or at trace points inside the window).
    """
    tc = cycle["time_s"].to_numpy()
    vc = cycle["speed_kmh"].to_numpy()
    time_s = np.asarray(time_s, dtype=float)
    lo = np.minimum(np.interp(time_s - tol_s, tc, vc), np.interp(time_s + tol_s, tc, vc))
    hi = np.maximum(np.interp(time_s - tol_s, tc, vc), np.interp(time_s + tol_s, tc, vc))
    # trace points inside the window
    i0 = np.searchsorted(tc, time_s - tol_s, side="left")
    i1 = np.searchsorted(tc, time_s + tol_s, side="right")
    width = int(np.max(i1 - i0)) if time_s.size else 0
    for k in range(width):
        idx = i0 + k
        ok = idx < i1
        idxc = np.minimum(idx, len(vc) - 1)
        vk = vc[idxc]
        lo = np.where(ok, np.minimum(lo, vk), lo)
        hi = np.where(ok, np.maximum(hi, vk), hi)
    return lo - tol_kmh, hi + tol_kmh


def tracking_share(cycle: pd.DataFrame, time_s: np.ndarray, vehicle_kmh: np.ndarray) -> float:
    """Share of samples (0..1) whose vehicle speed lies inside the tolerance band."""
    lo, hi = tolerance_band(cycle, time_s)
    v = np.asarray(vehicle_kmh, dtype=float)
    inside = (v >= lo) & (v <= hi)
    return float(np.mean(inside)) if inside.size else 0.0
