"""The :class:`Plan`: a table of DoE points with its factors, operating points and metadata."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np
import pandas as pd

from plans.constraints import Constraint
from plans.factors import Factor, FactorSpace
from plant.errors import PlanError

log = logging.getLogger(__name__)

#: Columns every plan has besides the factor columns, in file order.
LEAD_COLUMNS = ["point_id", "op_id", "speed_rpm", "torque_nm"]
TAIL_COLUMNS = ["stage", "order"]


def package_version() -> str:
    """Version of the installed toolkit distribution (``0+unknown`` when not installed)."""
    try:
        return metadata.version("hil-calibrate")
    except metadata.PackageNotFoundError:
        return "0+unknown"


@dataclass
class Plan:
    """A DoE test plan.

    Attributes
    ----------
    points : DataFrame
        ``point_id`` (unique int), ``op_id`` (operating point index), ``speed_rpm``,
        ``torque_nm``, one column per factor (physical units), ``stage`` (0 initial, 1..
        augmentation) and ``order`` (run order); rows sorted by ``order``.
    factors : list of Factor
        The factors, in column order.
    meta : dict
        ``generator``, ``design``, ``parameters``, ``seed``, ``version``, ``scope``,
        ``quality`` (``summary`` and ``per_op`` metrics), ``stages``.
    operating_points : DataFrame
        ``op_id, speed_rpm, torque_nm, weight`` (weights sum to one).
    constraints : list
        The constraints the plan was made in (linear / table; callables are not kept in
        files).
    """

    points: pd.DataFrame
    factors: list[Factor]
    meta: dict[str, Any] = field(default_factory=dict)
    operating_points: pd.DataFrame = field(
        default_factory=lambda: pd.DataFrame(columns=["op_id", "speed_rpm", "torque_nm", "weight"])
    )
    constraints: list[Constraint] = field(default_factory=list)

    def __post_init__(self) -> None:
        names = [f.name for f in self.factors]
        want = LEAD_COLUMNS + names + TAIL_COLUMNS
        missing = [c for c in want if c not in self.points.columns]
        if missing:
            raise PlanError(f"plan points lack column(s) {', '.join(missing)}")
        if self.points["point_id"].duplicated().any():
            dup = self.points.loc[self.points["point_id"].duplicated(), "point_id"].tolist()
            raise PlanError(f"plan point_id values repeat: {dup[:10]}")
        self.points = self.points[want].sort_values("order", kind="stable").reset_index(drop=True)

    @property
    def factor_names(self) -> list[str]:
        """Factor names in column order."""
        return [f.name for f in self.factors]

    @property
    def space(self) -> FactorSpace:
        """The factors as a :class:`FactorSpace`."""
        return FactorSpace(self.factors)

    @property
    def scope(self) -> str:
        """``local`` or ``global``."""
        return str(self.meta.get("scope", "local"))

    def __len__(self) -> int:
        return len(self.points)

    def coded(self) -> np.ndarray:
        """Factor values in coded units (-1..+1)."""
        return self.space.to_coded(self.points)

    def stage(self, s: int) -> pd.DataFrame:
        """The points of one stage."""
        return self.points[self.points["stage"] == s]
