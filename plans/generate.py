"""Make a :class:`~plans.plan.Plan`: design per operating point (local) or over operating
variables and factors together (global), inside the constraints, ordered, with metrics."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from plans import operating
from plans.constraints import Constraint, check_names
from plans.designs import CLASSICAL, DESIGN_TYPES, Region, check_options, make_design, n_parameters
from plans.factors import Factor, FactorSpace
from plans.metrics import quality, summarise
from plans.ordering import order_points
from plans.plan import Plan, package_version
from plant.errors import ConfigError, PlanError

log = logging.getLogger(__name__)

OPERATING_VARIABLES = ("speed_rpm", "torque_nm")


@dataclass(frozen=True)
class DesignSpec:
    """What design to make (mirrors the campaign's ``[design]`` section).

    Parameters
    ----------
    type : str
        One of :data:`plans.designs.DESIGN_TYPES`.
    points : int
        Points per operating point (local) or in total (global), for space-filling and
        optimal designs; classical designs have their own size.
    scope : {"local", "global"}
        Per operating point, or over speed, torque and the factors together.
    model_order : int
        Polynomial order the design supports (optimal criteria, metrics, point-count check).
    center_points : int
        Centre-point repeats (per operating point when local) for noise estimation.
    candidates : int
        Feasible candidate-set size for optimal designs and constrained selections.
    options : mapping
        Design-specific options.
    """

    type: str = "lhs_maximin"
    points: int = 30
    scope: str = "local"
    model_order: int = 2
    center_points: int = 0
    candidates: int = 10000
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_options(self.type, self.options)
        if self.scope not in ("local", "global"):
            raise ConfigError(
                f"design.scope must be 'local' or 'global', got {self.scope!r}", key="design.scope"
            )
        for name, lo in (
            ("points", 1),
            ("model_order", 1),
            ("center_points", 0),
            ("candidates", 10),
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ConfigError(
                    f"design.{name} must be an integer >= {lo}, got {v!r}", key=f"design.{name}"
                )
        object.__setattr__(self, "options", dict(self.options))


def global_space(
    factors: Sequence[Factor],
    ops: pd.DataFrame,
    ranges: Mapping[str, Sequence[float]] | None = None,
) -> FactorSpace:
    """Design variables of a global design: speed and torque (range of the operating points
    unless given) followed by the factors."""
    ranges = dict(ranges or {})
    out = []
    for v in OPERATING_VARIABLES:
        if v in ranges:
            lo, hi = (float(x) for x in ranges[v])
        else:
            lo, hi = float(ops[v].min()), float(ops[v].max())
        if not lo < hi:
            raise PlanError(
                f"a global design needs operating points that span a {v} range "
                f"(all at {lo:g}); use scope = 'local'"
            )
        out.append(Factor(v, lo, hi))
    return FactorSpace(out + list(factors))


def _nearest_op(speed: np.ndarray, torque: np.ndarray, ops: pd.DataFrame) -> np.ndarray:
    s, t = ops["speed_rpm"].to_numpy(float), ops["torque_nm"].to_numpy(float)
    ss = max(float(np.ptp(s)), 1e-12)
    ts = max(float(np.ptp(t)), 1e-12)
    d = ((speed[:, None] - s[None, :]) / ss) ** 2 + ((torque[:, None] - t[None, :]) / ts) ** 2
    return ops["op_id"].to_numpy(int)[np.argmin(d, axis=1)]


def validate_inputs(
    factors: Sequence[Factor], spec: DesignSpec, constraints: Sequence[Constraint]
) -> FactorSpace:
    """Every check that can be made before generating: names, model size vs points."""
    space = FactorSpace(factors)
    clash = [n for n in space.names if n in OPERATING_VARIABLES]
    if clash:
        raise ConfigError(
            f"{', '.join(clash)} is an operating variable, not a factor", key=clash[0]
        )
    check_names(constraints, list(space.names) + list(OPERATING_VARIABLES))
    if spec.type not in CLASSICAL:
        pspace = (
            space
            if spec.scope == "local"
            else FactorSpace(
                [Factor(v, 0.0, 1.0) for v in OPERATING_VARIABLES] + list(space.factors)
            )
        )
        p = n_parameters(pspace, spec.model_order)
        if spec.points + spec.center_points < p:
            raise PlanError(
                f"design.points = {spec.points} is too few: the order-"
                f"{spec.model_order} model over {len(pspace)} variables has {p} "
                f"parameters, so at least {p} points are needed",
                key="design.points",
            )
    return space


def _merge_notes(infos: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Notes of a local design: counts summed over operating points, per-point values as
    lists, the rest from the first operating point."""
    out: dict[str, Any] = dict(infos[0]) if infos else {}
    for key in ("replaced_infeasible",):
        if any(key in i for i in infos):
            out[key] = int(sum(i.get(key, 0) for i in infos))
    for key in ("exchange_iterations", "criterion", "candidates"):
        if key in out:
            out[key] = [i.get(key) for i in infos]
    if any(i.get("constrained") for i in infos):
        out["constrained"] = True
    return out


def _local_space(space: FactorSpace, bounds: Mapping[str, tuple[float, float]]) -> FactorSpace:
    """``space`` with the factors named in ``bounds`` narrowed to those ranges."""
    out = []
    for f in space.factors:
        if f.name not in bounds:
            out.append(f)
            continue
        lo, hi = (float(v) for v in bounds[f.name])
        lo, hi = max(lo, f.low), min(hi, f.high)
        levels = None
        if f.levels:
            levels = tuple(v for v in f.levels if lo <= v <= hi)
            if len(levels) < 2:
                raise PlanError(f"factor {f.name!r}: fewer than two levels in {lo:g}..{hi:g}")
        out.append(dataclasses.replace(f, low=lo, high=hi, levels=levels))
    return FactorSpace(out)


def _with_start(
    phys: pd.DataFrame, start: Mapping[str, float], region: Region, space: FactorSpace
) -> pd.DataFrame:
    row = {n: float(start[n]) for n in space.names}
    coded = space.to_coded(pd.DataFrame([row]))
    if not bool(region.feasible(coded)[0]):
        log.warning(
            "start settings %s at %s are outside the constraints; not measured",
            row,
            region.context,
        )
        return phys
    return pd.concat([pd.DataFrame([row]), phys], ignore_index=True)


def make_plan(
    factors: Sequence[Factor],
    spec: DesignSpec | None = None,
    *,
    operating_points: pd.DataFrame | None = None,
    constraints: Sequence[Constraint] = (),
    seed: int = 0,
    global_ranges: Mapping[str, Sequence[float]] | None = None,
    local_bounds: Callable[[Mapping[str, float]], Mapping[str, tuple[float, float]]] | None = None,
    start_point: Callable[[Mapping[str, float]], Mapping[str, float]] | None = None,
) -> Plan:
    """Generate a DoE plan.

    Parameters
    ----------
    factors : sequence of Factor
        The factors.
    spec : DesignSpec, optional
        The design (default: 30-point maximin LHS per operating point).
    operating_points : DataFrame
        ``speed_rpm, torque_nm[, weight, op_id]`` (see :mod:`plans.operating`).
    constraints : sequence
        Linear, table and feasibility constraints (physical units).
    seed : int
        Master seed; each operating point gets its own child seed.
    global_ranges : mapping, optional
        Speed / torque ranges of a global design (default: the operating points' range).
    local_bounds : callable, optional
        Local scope: ``local_bounds({"speed_rpm": s, "torque_nm": t}) -> {factor: (lo, hi)}``
        narrows factors at that operating point (a trust region); others keep their range.
    start_point : callable, optional
        Local scope: ``start_point(context) -> {factor: value}``, a point added to every
        operating point's design (the start calibration's settings) when it meets the constraints.

    Returns
    -------
    Plan
        Stage 0, ordered, with quality metrics in ``meta["quality"]``.

    Raises
    ------
    ConfigError, PlanError
        Bad input, before anything is generated where possible.
    """
    spec = spec or DesignSpec()
    constraints = list(constraints)
    space = validate_inputs(factors, spec, constraints)
    if operating_points is None or len(operating_points) == 0:
        raise ConfigError(
            "no operating points: give [[operating_points]], [operating_grid] or [operating_cycle]",
            key="operating_points",
        )
    ops = operating.normalise(operating_points)
    seeds = np.random.SeedSequence(seed).spawn(len(ops) if spec.scope == "local" else 1)
    gspace: FactorSpace | None = None
    if spec.scope == "local":
        table, coded, per_op, info = _local_design(
            space, spec, ops, constraints, seeds, local_bounds, start_point
        )
    else:
        gspace = global_space(space.factors, ops, global_ranges)
        table, coded, summary_global, info = _global_design(
            gspace, spec, ops, constraints, seeds[0]
        )
        per_op = []
    table.insert(0, "point_id", np.arange(len(table), dtype=int))
    table["stage"] = 0
    table["order"] = order_points(table, coded, ops)
    summary = summarise(per_op) if spec.scope == "local" else summary_global
    if summary.get("d_efficiency") == 0.0:
        log.warning(
            "the design cannot estimate the order-%d model (singular); lower design.model_order",
            spec.model_order,
        )
    meta = _plan_meta(spec, seed, len(table), info, summary, per_op, gspace)
    log.info("plan: %d points, %s %s", len(table), spec.scope, spec.type)
    return Plan(
        points=table,
        factors=list(space.factors),
        meta=meta,
        operating_points=ops,
        constraints=[c for c in constraints if c.to_dict() is not None],
    )


def _design_options(spec: DesignSpec) -> dict[str, Any]:
    """The keyword arguments of :func:`make_design` that come from the spec."""
    return dict(
        order=spec.model_order,
        center_points=spec.center_points,
        candidates=spec.candidates,
        options=spec.options,
    )


def _local_design(
    space: FactorSpace,
    spec: DesignSpec,
    ops: pd.DataFrame,
    constraints: Sequence[Constraint],
    seeds: Sequence[np.random.SeedSequence],
    local_bounds: Callable[[Mapping[str, float]], Mapping[str, tuple[float, float]]] | None,
    start_point: Callable[[Mapping[str, float]], Mapping[str, float]] | None,
) -> tuple[pd.DataFrame, np.ndarray, list[dict], dict[str, Any]]:
    """A design per operating point: the points table, its coded values (in ``space``), the
    quality per operating point and the merged design notes."""
    rows: list[pd.DataFrame] = []
    coded_all: list[np.ndarray] = []
    per_op: list[dict] = []
    infos: list[dict[str, Any]] = []
    for (_, op), ss in zip(ops.iterrows(), seeds, strict=True):
        ctx = {"speed_rpm": float(op["speed_rpm"]), "torque_nm": float(op["torque_nm"])}
        lspace = _local_space(space, local_bounds(ctx)) if local_bounds else space
        region = Region(lspace, constraints, ctx)
        res = make_design(
            region,
            spec.type,
            spec.points,
            seed=np.random.default_rng(ss),
            **_design_options(spec),
        )
        phys = lspace.to_physical(res.coded)
        if start_point is not None:
            phys = _with_start(phys, start_point(ctx), region, lspace)
        phys.insert(0, "torque_nm", ctx["torque_nm"])
        phys.insert(0, "speed_rpm", ctx["speed_rpm"])
        phys.insert(0, "op_id", int(op["op_id"]))
        rows.append(phys)
        coded_all.append(space.to_coded(phys))
        q = quality(
            lspace.to_coded(phys[list(lspace.names)]),
            order=spec.model_order,
            max_degree=[None if n is None else n - 1 for n in space.n_levels()],
        )
        q["op_id"] = int(op["op_id"])
        per_op.append(q)
        infos.append(res.info)
    return pd.concat(rows, ignore_index=True), np.vstack(coded_all), per_op, _merge_notes(infos)


def _global_design(
    gspace: FactorSpace,
    spec: DesignSpec,
    ops: pd.DataFrame,
    constraints: Sequence[Constraint],
    seed: np.random.SeedSequence,
) -> tuple[pd.DataFrame, np.ndarray, dict[str, Any], dict[str, Any]]:
    """One design over speed, torque and the factors: the points table (each point assigned
    to its nearest operating point), its coded values, its quality and the design notes."""
    region = Region(gspace, constraints, {})
    res = make_design(
        region, spec.type, spec.points, seed=np.random.default_rng(seed), **_design_options(spec)
    )
    phys = gspace.to_physical(res.coded)
    phys.insert(
        0, "op_id", _nearest_op(phys["speed_rpm"].to_numpy(), phys["torque_nm"].to_numpy(), ops)
    )
    coded = gspace.to_coded(phys)
    q = quality(
        coded,
        order=spec.model_order,
        max_degree=[None if n is None else n - 1 for n in gspace.n_levels()],
    )
    return phys, coded, q, res.info


def _plan_meta(
    spec: DesignSpec,
    seed: int,
    n_points: int,
    info: Mapping[str, Any],
    summary: dict[str, Any],
    per_op: list[dict],
    gspace: FactorSpace | None,
) -> dict[str, Any]:
    """The plan's ``meta``: generator, parameters, design notes, quality, stage 0 and (for a
    global design, ``gspace`` given) the operating variables' ranges."""
    meta: dict[str, Any] = {
        "generator": f"plans.designs.{spec.type}",
        "design": spec.type,
        "scope": spec.scope,
        "seed": int(seed),
        "version": package_version(),
        "parameters": {k: v for k, v in asdict(spec).items() if k != "type"},
        "notes": {k: v for k, v in info.items() if k not in ("type",)},
        "quality": {"summary": summary, "per_op": per_op},
        "stages": [{"stage": 0, "method": spec.type, "points": n_points, "seed": int(seed)}],
    }
    if gspace is not None:
        meta["variables"] = {
            v: [float(gspace.factors[i].low), float(gspace.factors[i].high)]
            for i, v in enumerate(OPERATING_VARIABLES)
        }
    return meta


__all__ = ["DESIGN_TYPES", "DesignSpec", "global_space", "make_plan", "validate_inputs"]
