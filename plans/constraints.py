"""Constraints on the design region, in physical units.

Three kinds, all with ``satisfied(points) -> bool array`` over a DataFrame whose columns are
factor names (and, for constraints over operating variables, ``speed_rpm`` / ``torque_nm``):

* :class:`LinearConstraint` -- ``lower <= sum(coef * variable) <= upper``;
* :class:`TableConstraint` -- a 1-D table: ``factor`` lies between a low and/or a high curve
  of another variable ``over`` (linear interpolation, held constant beyond the breakpoints);
* :class:`FeasibilityConstraint` -- a pluggable callable, e.g. a boundary model learned from
  earlier measurements (``X_physical DataFrame -> boolean array``).
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from plant.errors import ConfigError, PlanError

log = logging.getLogger(__name__)

#: Relative tolerance used when checking constraints (rounding in files and snapping).
TOL = 1e-9


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class LinearConstraint:
    """``lower <= sum(coefficients[v] * v) <= upper`` in physical units.

    Parameters
    ----------
    coefficients : mapping of str to float
        Variable name -> coefficient (at least one, all finite).
    upper, lower : float, optional
        At least one bound.
    name : str, optional
        Label used in messages; by default the inequality itself.
    """

    coefficients: Mapping[str, float]
    upper: float | None = None
    lower: float | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        coefs = {str(k): float(v) for k, v in dict(self.coefficients).items()}
        if not coefs:
            raise ConfigError("a linear constraint needs at least one coefficient")
        if not all(math.isfinite(v) for v in coefs.values()):
            raise ConfigError(f"linear constraint {self.name or ''}: coefficients must be finite")
        if self.upper is None and self.lower is None:
            raise ConfigError(
                f"linear constraint {self.label_for(coefs)}: needs 'upper' and/or 'lower'"
            )
        for b in (self.upper, self.lower):
            if b is not None and not math.isfinite(b):
                raise ConfigError("linear constraint bounds must be finite")
        if self.upper is not None and self.lower is not None and self.lower > self.upper:
            raise ConfigError(
                f"linear constraint {self.label_for(coefs)}: lower "
                f"{_fmt(self.lower)} above upper {_fmt(self.upper)}"
            )
        object.__setattr__(self, "coefficients", coefs)

    def label_for(self, coefs: Mapping[str, float]) -> str:
        terms = []
        for k, v in coefs.items():
            terms.append(k if v == 1 else f"{_fmt(v)}*{k}")
        expr = " + ".join(terms).replace("+ -", "- ")
        if self.lower is not None and self.upper is not None:
            return f"{_fmt(self.lower)} <= {expr} <= {_fmt(self.upper)}"
        if self.upper is not None:
            return f"{expr} <= {_fmt(self.upper)}"
        if self.lower is not None:
            return f"{expr} >= {_fmt(self.lower)}"
        return expr

    @property
    def label(self) -> str:
        """The name, or the inequality written out."""
        return self.name or self.label_for(self.coefficients)

    @property
    def variables(self) -> tuple[str, ...]:
        """Names this constraint reads."""
        return tuple(self.coefficients)

    def value(self, points: pd.DataFrame) -> np.ndarray:
        """The linear form ``sum(coef * variable)`` for every row."""
        v = np.zeros(len(points))
        for k, c in self.coefficients.items():
            v = v + c * points[k].to_numpy(dtype=float)
        return v

    def satisfied(self, points: pd.DataFrame) -> np.ndarray:
        """Boolean mask of the rows that satisfy the constraint."""
        v = self.value(points)
        scale = max(1.0, abs(self.upper or 0.0), abs(self.lower or 0.0))
        ok = np.ones(len(points), dtype=bool)
        if self.upper is not None:
            ok &= v <= self.upper + TOL * scale
        if self.lower is not None:
            ok &= v >= self.lower - TOL * scale
        return ok

    def to_dict(self) -> dict:
        """Plain dict (plan files, campaign-like)."""
        d: dict = {"kind": "linear", "coefficients": dict(self.coefficients)}
        for k in ("upper", "lower", "name"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return d


@dataclass(frozen=True)
class TableConstraint:
    """``factor`` between curves of ``over``: ``low(over) <= factor <= high(over)``.

    Parameters
    ----------
    factor : str
        The constrained variable.
    over : str
        The variable the curves are tabulated over (another factor or an operating variable).
    breakpoints : sequence of float
        At least two strictly increasing values of ``over``.
    low, high : sequence of float, optional
        Curve values at the breakpoints (at least one of the two).
    name : str, optional
        Label used in messages.
    """

    factor: str
    over: str
    breakpoints: Sequence[float]
    low: Sequence[float] | None = None
    high: Sequence[float] | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        bp = tuple(float(x) for x in self.breakpoints)
        where = f"table constraint {self.name or self.factor + ' over ' + self.over}"
        if self.factor == self.over:
            raise ConfigError(f"{where}: factor and over must differ")
        if len(bp) < 2 or any(not a < b for a, b in itertools.pairwise(bp)):
            raise ConfigError(
                f"{where}: breakpoints must be at least two strictly increasing values"
            )
        if not all(math.isfinite(x) for x in bp):
            raise ConfigError(f"{where}: breakpoints must be finite")
        if self.low is None and self.high is None:
            raise ConfigError(f"{where}: needs 'low' and/or 'high'")
        for side in ("low", "high"):
            vals = getattr(self, side)
            if vals is None:
                continue
            vals = tuple(float(x) for x in vals)
            if len(vals) != len(bp):
                raise ConfigError(
                    f"{where}: '{side}' has {len(vals)} values, breakpoints has {len(bp)}"
                )
            if not all(math.isfinite(x) for x in vals):
                raise ConfigError(f"{where}: '{side}' values must be finite")
            object.__setattr__(self, side, vals)
        if self.low is not None and self.high is not None:
            bad = [b for b, lo, hi in zip(bp, self.low, self.high, strict=True) if lo > hi]
            if bad:
                raise ConfigError(
                    f"{where}: low curve above high curve at {self.over}="
                    f"{', '.join(_fmt(b) for b in bad)}"
                )
        object.__setattr__(self, "breakpoints", bp)

    @property
    def label(self) -> str:
        """The name, or a description of the table."""
        if self.name:
            return self.name
        sides = " and ".join(s for s in ("low", "high") if getattr(self, s) is not None)
        return f"{self.factor} within {sides} curve over {self.over}"

    @property
    def variables(self) -> tuple[str, ...]:
        """Names this constraint reads."""
        return (self.factor, self.over)

    def bounds_at(self, over_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Low and high limits of ``factor`` at the given ``over`` values (+-inf if absent)."""
        x = np.asarray(over_values, dtype=float)
        lo = (
            np.interp(x, self.breakpoints, self.low)
            if self.low is not None
            else np.full(x.shape, -np.inf)
        )
        hi = (
            np.interp(x, self.breakpoints, self.high)
            if self.high is not None
            else np.full(x.shape, np.inf)
        )
        return lo, hi

    def satisfied(self, points: pd.DataFrame) -> np.ndarray:
        """Boolean mask of the rows that satisfy the constraint."""
        lo, hi = self.bounds_at(points[self.over].to_numpy(dtype=float))
        v = points[self.factor].to_numpy(dtype=float)
        span = np.maximum(1.0, np.abs(v))
        return (v >= lo - TOL * span) & (v <= hi + TOL * span)

    def to_dict(self) -> dict:
        """Plain dict (plan files, campaign-like)."""
        d: dict = {
            "kind": "table",
            "factor": self.factor,
            "over": self.over,
            "breakpoints": list(self.breakpoints),
        }
        for k in ("low", "high"):
            if getattr(self, k) is not None:
                d[k] = list(getattr(self, k))
        if self.name is not None:
            d["name"] = self.name
        return d


@dataclass(frozen=True)
class FeasibilityConstraint:
    """A pluggable feasibility model: ``func(X_physical DataFrame) -> boolean array``.

    Parameters
    ----------
    func : callable
        Receives a DataFrame with the factor columns (and operating variables when known) in
        physical units and returns one boolean per row (True = feasible).
    name : str
        Label used in messages.
    variables : sequence of str
        Names the model reads (empty: not checked against the factors).
    """

    func: Callable[[pd.DataFrame], np.ndarray]
    name: str = "feasibility model"
    variables: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if not callable(self.func):
            raise ConfigError(f"{self.name}: the feasibility model must be callable")
        object.__setattr__(self, "variables", tuple(self.variables))

    @property
    def label(self) -> str:
        """The name."""
        return self.name

    def satisfied(self, points: pd.DataFrame) -> np.ndarray:
        """Boolean mask from the model; checks the shape of its answer."""
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        ok = np.asarray(self.func(points))
        if ok.shape != (len(points),):
            raise PlanError(
                f"{self.name}: returned shape {ok.shape} for {len(points)} points "
                "(expected one boolean per point)"
            )
        if ok.dtype != bool and (
            not np.issubdtype(ok.dtype, np.number) or not np.isin(ok, (0, 1)).all()
        ):
            raise PlanError(
                f"{self.name}: must return booleans (True = feasible), got "
                f"{ok.dtype} values such as {ok[:3].tolist()}"
            )
        return ok.astype(bool)

    def to_dict(self) -> dict | None:
        """Not serialisable: a callable."""
        return None


Constraint = LinearConstraint | TableConstraint | FeasibilityConstraint


def from_dict(d: Mapping) -> LinearConstraint | TableConstraint:
    """Build a linear or table constraint from a plain dict (``kind`` selects)."""
    kind = d.get("kind", "linear")
    args = {k: v for k, v in d.items() if k != "kind"}
    try:
        if kind == "linear":
            return LinearConstraint(**args)
        if kind == "table":
            return TableConstraint(**args)
    except TypeError as exc:
        raise ConfigError(f"constraint {d.get('name') or ''}: {exc}") from None
    raise ConfigError(f"unknown constraint kind {kind!r}; valid: linear, table")


def as_constraint(obj: object) -> Constraint:
    """Coerce ``obj`` to a plans constraint.

    Accepts plans constraints, plain dicts (``kind`` = linear / table), objects with the same
    attributes (e.g. the campaign's pydantic sections) and bare callables (feasibility
    models).
    """
    if isinstance(obj, LinearConstraint | TableConstraint | FeasibilityConstraint):
        return obj
    if isinstance(obj, Mapping):
        return from_dict(obj)
    if hasattr(obj, "coefficients"):
        return LinearConstraint(
            dict(obj.coefficients),
            upper=getattr(obj, "upper", None),
            lower=getattr(obj, "lower", None),
            name=getattr(obj, "name", None),
        )
    if hasattr(obj, "breakpoints"):
        return TableConstraint(
            obj.factor,
            obj.over,
            list(obj.breakpoints),
            low=getattr(obj, "low", None),
            high=getattr(obj, "high", None),
            name=getattr(obj, "name", None),
        )
    if callable(obj):
        return FeasibilityConstraint(obj)
    raise ConfigError(f"not a constraint: {obj!r}")


def check_names(constraints: Iterable[Constraint], known: Iterable[str]) -> None:
    """Raise :class:`ConfigError` listing every constraint that uses an unknown name."""
    known = set(known)
    problems = []
    for i, c in enumerate(constraints):
        for v in c.variables:
            if v not in known:
                problems.append(
                    f"constraint {i} ({c.label}): unknown factor {v!r} "
                    f"(known: {', '.join(sorted(known))})"
                )
    if problems:
        raise ConfigError(
            problems[0]
            if len(problems) == 1
            else f"{len(problems)} constraints use unknown factors",
            problems=problems,
        )


def feasible(points: pd.DataFrame, constraints: Iterable[Constraint]) -> np.ndarray:
    """Rows of ``points`` satisfying every constraint."""
    ok = np.ones(len(points), dtype=bool)
    for c in constraints:
        if not ok.any():
            break
        ok &= c.satisfied(points)
    return ok


def violations(points: pd.DataFrame, constraints: Iterable[Constraint]) -> list[tuple[int, str]]:
    """Every (row position, constraint label) pair that is violated."""
    out = []
    for c in constraints:
        bad = np.nonzero(~c.satisfied(points))[0]
        out.extend((int(i), c.label) for i in bad)
    return sorted(out)


def explain_empty(points: pd.DataFrame, constraints: Sequence[Constraint]) -> list[str]:
    """Labels of a minimal set of constraints that together leave none of ``points``.

    Constraints that empty the region on their own are returned alone; otherwise a deletion
    filter finds a minimal jointly-infeasible subset.
    """
    masks = [c.satisfied(points) for c in constraints]
    alone = [c.label for c, m in zip(constraints, masks, strict=True) if not m.any()]
    if alone:
        return alone
    chosen: list[int] = []
    ok = np.ones(len(points), dtype=bool)
    for i, m in enumerate(masks):
        chosen.append(i)
        ok &= m
        if not ok.any():
            break
    else:
        return []
    for i in list(chosen):
        rest = [j for j in chosen if j != i]
        if rest and not np.logical_and.reduce([masks[j] for j in rest]).any():
            chosen = rest
    return [constraints[j].label for j in chosen]
