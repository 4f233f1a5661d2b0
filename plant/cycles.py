"""Drive cycles shipped as package data (WLTC class 3b, NEDC).

The traces are the regulations' 1 Hz speed tables (see ``plant/data/cycles/README.md`` for
their provenance). :func:`load_cycle` returns them as a :class:`pandas.DataFrame`;
:func:`cycle_speed` interpolates a trace at arbitrary times.
"""

from __future__ import annotations

import logging
from importlib import resources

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


def load_cycle(name: str) -> pd.DataFrame:
    """Load a shipped drive cycle.

    Parameters
    ----------
    name : str
        ``"wltc3b"`` or ``"nedc"``.

    Returns
    -------
    pandas.DataFrame
        Columns ``time_s`` (float, s, from 0 at 1 Hz) and ``speed_kmh`` (float, km/h).

    Raises
    ------
    UnknownNameError
        For an unknown cycle; the message lists the valid names.
    FormatError
        If the shipped file is damaged (wrong columns, time not increasing, negative speed).
    """
    try:
        fname = CYCLES[name]
    except (KeyError, TypeError):
        raise UnknownNameError("cycle", str(name), CYCLES) from None
    ref = resources.files("plant") / "data" / "cycles" / fname
    with resources.as_file(ref) as path:
        df = pd.read_csv(path)
    if list(df.columns) != ["time_s", "speed_kmh"]:
        raise FormatError(
            f"expected columns time_s,speed_kmh, got {list(df.columns)}", path=str(fname)
        )
    df = df.astype({"time_s": float, "speed_kmh": float})
    t = df["time_s"].to_numpy()
    v = df["speed_kmh"].to_numpy()
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise FormatError("non-finite value in the trace", path=str(fname))
    if np.any(np.diff(t) <= 0):
        raise FormatError("time_s is not strictly increasing", path=str(fname))
    if np.any(v < 0):
        raise FormatError("negative speed in the trace", path=str(fname))
    log.debug("loaded cycle %s: %d rows", name, len(df))
    return df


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
