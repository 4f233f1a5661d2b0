"""DoE factors and the one validated scaling step between coded and physical units.

Designs are made in *coded* units, where every factor runs from -1 (its ``low``) to +1 (its
``high``); :class:`FactorSpace` converts a coded design to physical units in one checked step
(:meth:`FactorSpace.to_physical`) and snaps discrete factors to their steps or levels.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from plant.errors import ConfigError, PlanError

log = logging.getLogger(__name__)

#: Tolerance (in coded units) for values that sit on a bound up to rounding.
CODED_TOL = 1e-9


@dataclass(frozen=True)
class Factor:
    """One DoE factor.

    Parameters
    ----------
    name : str
        Signal name the factor sets (``soi_deg``), unit included.
    low, high : float
        Physical range, ``low < high``.
    unit : str, optional
        Physical unit (documentation and plan files).
    step : float, optional
        A discrete factor with values ``low, low + step, ..., high``; the step must divide
        the range.
    levels : sequence of float, optional
        A discrete factor with these values (within ``low..high``), instead of a step.

    Raises
    ------
    ConfigError
        Non-finite values, ``low >= high``, a step that does not divide the range, fewer than
        two levels or a level outside the range.
    """

    name: str
    low: float
    high: float
    unit: str | None = None
    step: float | None = None
    levels: tuple[float, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        where = f"factor {self.name!r}"
        if not self.name or not isinstance(self.name, str):
            raise ConfigError("a factor needs a non-empty name", key="name")
        for attr in ("low", "high"):
            v = getattr(self, attr)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(
                    f"{where}: {attr} must be a finite number, got {v!r}", key=self.name
                )
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))
        if not self.low < self.high:
            raise ConfigError(
                f"{where}: low ({self.low:g}) must be below high ({self.high:g})", key=self.name
            )
        if self.step is not None and self.levels is not None:
            raise ConfigError(f"{where}: give either step or levels, not both", key=self.name)
        if self.step is not None:
            if not math.isfinite(self.step) or self.step <= 0:
                raise ConfigError(
                    f"{where}: step must be a positive number, got {self.step!r}", key=self.name
                )
            n = (self.high - self.low) / self.step
            if abs(n - round(n)) > 1e-9 * max(1.0, abs(n)):
                raise ConfigError(
                    f"{where}: step {self.step:g} does not divide the range "
                    f"{self.low:g}..{self.high:g} ({n:.4g} steps)",
                    key=self.name,
                )
            object.__setattr__(self, "step", float(self.step))
        if self.levels is not None:
            lv = tuple(sorted({float(x) for x in self.levels}))
            if len(lv) < 2:
                raise ConfigError(
                    f"{where}: levels needs at least two distinct values", key=self.name
                )
            bad = [x for x in lv if not (math.isfinite(x) and self.low <= x <= self.high)]
            if bad:
                raise ConfigError(
                    f"{where}: levels {bad} lie outside {self.low:g}..{self.high:g}", key=self.name
                )
            object.__setattr__(self, "levels", lv)

    @property
    def discrete(self) -> bool:
        """True for a factor with a step or a list of levels."""
        return self.step is not None or self.levels is not None

    def values(self) -> np.ndarray | None:
        """The allowed physical values of a discrete factor (None when continuous)."""
        if self.levels is not None:
            return np.asarray(self.levels, dtype=float)
        if self.step is not None:
            n = round((self.high - self.low) / self.step)
            return self.low + self.step * np.arange(n + 1, dtype=float)
        return None

    def n_levels(self) -> int | None:
        """Number of allowed values of a discrete factor (None when continuous)."""
        v = self.values()
        return None if v is None else len(v)

    def snap(self, x: np.ndarray) -> np.ndarray:
        """Snap physical values to the nearest allowed value (identity when continuous)."""
        v = self.values()
        x = np.asarray(x, dtype=float)
        if v is None:
            return x
        idx = np.clip(np.searchsorted(v, x), 1, len(v) - 1)
        lo, hi = v[idx - 1], v[idx]
        return np.where(np.abs(x - lo) <= np.abs(hi - x), lo, hi)

    def on_grid(self, x: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
        """Boolean mask: values that are allowed values of a discrete factor."""
        x = np.asarray(x, dtype=float)
        if not self.discrete:
            return np.ones(x.shape, dtype=bool)
        return np.abs(self.snap(x) - x) <= rtol * max(1.0, self.high - self.low)

    def to_dict(self) -> dict:
        """Plain dict for plan files (None entries dropped)."""
        d: dict = {"name": self.name, "low": self.low, "high": self.high}
        if self.unit is not None:
            d["unit"] = self.unit
        if self.step is not None:
            d["step"] = self.step
        if self.levels is not None:
            d["levels"] = list(self.levels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Factor:
        """Inverse of :meth:`to_dict`."""
        levels = d.get("levels")
        return cls(
            name=d["name"],
            low=d["low"],
            high=d["high"],
            unit=d.get("unit"),
            step=d.get("step"),
            levels=tuple(levels) if levels is not None else None,
        )


def as_factor(obj: object, name: str | None = None) -> Factor:
    """Coerce ``obj`` to a :class:`Factor`: a Factor, a dict, or an object with ``low``,
    ``high`` (and optionally ``unit``, ``step``, ``levels``) such as the campaign's section,
    named ``name``."""
    if isinstance(obj, Factor):
        return obj
    if isinstance(obj, dict):
        d = dict(obj)
        d.setdefault("name", name)
        return Factor.from_dict(d)
    if hasattr(obj, "low") and hasattr(obj, "high"):
        levels = getattr(obj, "levels", None)
        return Factor(
            name=name or getattr(obj, "name", ""),
            low=obj.low,
            high=obj.high,
            unit=getattr(obj, "unit", None),
            step=getattr(obj, "step", None),
            levels=tuple(levels) if levels is not None else None,
        )
    raise ConfigError(f"not a factor: {obj!r}")


class FactorSpace:
    """An ordered set of factors: coded <-> physical conversion and discrete snapping.

    Parameters
    ----------
    factors : sequence of Factor
        The factors, in design column order; names must be unique.
    """

    def __init__(self, factors: Sequence[Factor]) -> None:
        factors = list(factors)
        if not factors:
            raise ConfigError("a design needs at least one factor")
        names = [f.name for f in factors]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"duplicate factor name(s): {', '.join(dup)}", key=dup[0])
        for f in factors:
            if not isinstance(f, Factor):
                raise ConfigError(f"not a Factor: {f!r}")
        self.factors: list[Factor] = factors
        self.names: list[str] = names
        self.low = np.array([f.low for f in factors])
        self.high = np.array([f.high for f in factors])

    def __len__(self) -> int:
        return len(self.factors)

    def __iter__(self) -> Iterable[Factor]:
        return iter(self.factors)

    @property
    def discrete(self) -> bool:
        """True when any factor is discrete."""
        return any(f.discrete for f in self.factors)

    def to_physical(self, coded: np.ndarray, *, snap: bool = True) -> pd.DataFrame:
        """Scale a coded design (-1..+1 per column) to physical units, the one scaling step.

        Parameters
        ----------
        coded : array of shape (n, k)
            Coded design; k must equal the number of factors, values within -1..+1.
        snap : bool
            Snap discrete factors to their allowed values.

        Returns
        -------
        DataFrame
            One column per factor, physical units.

        Raises
        ------
        PlanError
            Wrong shape, non-finite values or values outside -1..+1 (the first offenders
            are named).
        """
        c = np.asarray(coded, dtype=float)
        if c.ndim != 2 or c.shape[1] != len(self.factors):
            raise PlanError(
                f"coded design has shape {c.shape}, expected (n, {len(self)}) "
                f"for factors {', '.join(self.names)}"
            )
        if not np.all(np.isfinite(c)):
            rows = np.unique(np.nonzero(~np.isfinite(c))[0])[:5].tolist()
            raise PlanError(f"coded design has non-finite values in rows {rows}")
        out = np.abs(c) > 1.0 + CODED_TOL
        if out.any():
            r, j = np.nonzero(out)
            bad = [
                f"row {a} {self.names[b]}={c[a, b]:.4g}" for a, b in zip(r[:5], j[:5], strict=True)
            ]
            raise PlanError(f"coded design leaves -1..+1 at {'; '.join(bad)}")
        c = np.clip(c, -1.0, 1.0)
        phys = self.low + (c + 1.0) * 0.5 * (self.high - self.low)
        if snap:
            phys = self.snap(phys)
        return pd.DataFrame(phys, columns=self.names)

    def to_coded(self, physical: pd.DataFrame | np.ndarray) -> np.ndarray:
        """Physical values (DataFrame with the factor columns, or array) to coded units."""
        if isinstance(physical, pd.DataFrame):
            missing = [n for n in self.names if n not in physical.columns]
            if missing:
                raise PlanError(f"missing factor column(s): {', '.join(missing)}")
            x = physical[self.names].to_numpy(dtype=float)
        else:
            x = np.asarray(physical, dtype=float)
            if x.ndim != 2 or x.shape[1] != len(self):
                raise PlanError(f"values have shape {x.shape}, expected (n, {len(self)})")
        return 2.0 * (x - self.low) / (self.high - self.low) - 1.0

    def snap(self, physical: np.ndarray) -> np.ndarray:
        """Snap the discrete columns of a physical array to their allowed values."""
        x = np.array(physical, dtype=float, copy=True)
        for j, f in enumerate(self.factors):
            if f.discrete:
                x[:, j] = f.snap(x[:, j])
        return x

    def snap_coded(self, coded: np.ndarray) -> np.ndarray:
        """Snap the discrete columns of a coded array (returns coded values)."""
        if not self.discrete:
            return np.asarray(coded, dtype=float)
        phys = self.low + (np.clip(coded, -1, 1) + 1.0) * 0.5 * (self.high - self.low)
        return self.to_coded(self.snap(phys))

    def n_levels(self) -> list[int | None]:
        """Per factor: number of discrete levels, or None when continuous."""
        return [f.n_levels() for f in self.factors]
