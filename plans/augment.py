"""Staged DoE: augment an existing (partly measured) plan with new points.

The new points respect the plan's constraints, an optional feasibility model (e.g. a boundary
model fitted to the measurements so far) and the infeasible region learned so far: a candidate
whose nearest existing point (same operating point, coded units) was found infeasible is not
used. Existing points are kept unchanged; the new ones get ``stage = previous max + 1``, new
point ids, and run orders after the existing ones.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from plans.constraints import Constraint, FeasibilityConstraint, as_constraint
from plans.designs import Region, _max_degree
from plans.factors import FactorSpace
from plans.generate import OPERATING_VARIABLES, _local_space, _nearest_op, global_space
from plans.metrics import quality, summarise
from plans.optimal import exchange, maximin_select, min_dist_to, model_matrix, model_terms
from plans.ordering import order_points
from plans.plan import Plan
from plant.errors import ConfigError, PlanError

log = logging.getLogger(__name__)

METHODS = ("maximin", "d_optimal")


def _infeasible_table(plan: Plan, infeasible: pd.DataFrame | Sequence[int] | None) -> pd.DataFrame:
    """Infeasible points as a DataFrame with op_id (or NaN = all operating points),
    speed/torque when known, and the factor columns."""
    names = plan.factor_names
    if infeasible is None:
        return pd.DataFrame(columns=["op_id", *OPERATING_VARIABLES, *names])
    if isinstance(infeasible, pd.DataFrame):
        missing = [n for n in names if n not in infeasible.columns]
        if missing:
            raise ConfigError(f"infeasible points lack factor column(s) {', '.join(missing)}")
        df = infeasible.copy()
        if "op_id" not in df.columns:
            df["op_id"] = np.nan
        for v in OPERATING_VARIABLES:
            if v not in df.columns:
                df[v] = np.nan
        return df[["op_id", *OPERATING_VARIABLES, *names]]
    ids = [int(i) for i in infeasible]
    known = set(plan.points["point_id"].tolist())
    unknown = sorted(set(ids) - known)
    if unknown:
        raise ConfigError(f"infeasible point ids not in the plan: {unknown[:10]}")
    sel = plan.points[plan.points["point_id"].isin(ids)]
    return sel[["op_id", *OPERATING_VARIABLES, *names]].copy()


def _nn_exclusion(cand: np.ndarray, good: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """Mask of candidates whose nearest known point is feasible (True = usable)."""
    if len(bad) == 0:
        return np.ones(len(cand), dtype=bool)
    if len(good) == 0:
        return np.zeros(len(cand), dtype=bool)
    return min_dist_to(cand, good) < min_dist_to(cand, bad)


def augment(
    plan: Plan,
    n: int,
    *,
    method: str = "maximin",
    infeasible: pd.DataFrame | Sequence[int] | None = None,
    feasibility: Callable[[pd.DataFrame], np.ndarray] | None = None,
    constraints: Sequence[Constraint] | None = None,
    candidates: int = 5000,
    model_order: int | None = None,
    ops: Sequence[int] | None = None,
    seed: int = 0,
    local_bounds: Callable[[Mapping[str, float]], Mapping[str, tuple[float, float]]] | None = None,
) -> Plan:
    """Add ``n`` new points to ``plan`` (per operating point for a local plan, in total for
    a global one).

    Parameters
    ----------
    plan : Plan
        The existing plan; its points are kept unchanged.
    n : int
        New points per operating point (local plan) or in total (global plan).
    method : {"maximin", "d_optimal"}
        ``maximin``: maximise the minimum distance to the existing and the other new points;
        ``d_optimal``: maximise det(F'F) of the existing feasible points plus the new ones.
    infeasible : DataFrame or sequence of int, optional
        Points found infeasible so far: point ids of ``plan``, or a DataFrame with the factor
        columns (and optionally ``op_id``; without it a point applies to every operating
        point). Candidates nearer to an infeasible point than to any feasible one are not
        used, and infeasible points carry no information for ``d_optimal``.
    feasibility : callable, optional
        ``X_physical DataFrame -> boolean array`` feasibility model (True = feasible).
    constraints : sequence, optional
        Constraints (default: the plan's own).
    candidates : int
        Feasible candidate-set size per operating point.
    model_order : int, optional
        Model order for ``d_optimal`` and the metrics (default: the plan's).
    ops : sequence of int, optional
        Augment only these operating points (local plans).
    seed : int
        Randomness.
    local_bounds : callable, optional
        Local plans: ``local_bounds(context) -> {factor: (lo, hi)}`` narrows the factors at an
        operating point (the trust region the plan was made in, see
        :func:`plans.generate.make_plan`).

    Returns
    -------
    Plan
        A new plan: old points unchanged, new points with ``stage = max + 1``.

    Raises
    ------
    ConfigError, PlanError
        Bad method or count, unknown point ids, no feasible candidate left.
    """
    _check_request(method, n)
    cons = [as_constraint(c) for c in (plan.constraints if constraints is None else constraints)]
    if feasibility is not None:
        cons.append(FeasibilityConstraint(feasibility, name="feasibility model"))
    order = int(model_order or plan.meta.get("parameters", {}).get("model_order", 2))
    rng_root = np.random.SeedSequence(seed)
    pts = plan.points
    bad_tab = _infeasible_table(plan, infeasible)
    bad_ids = set()
    if infeasible is not None and not isinstance(infeasible, pd.DataFrame):
        bad_ids = {int(i) for i in infeasible}
    stage = int(pts["stage"].max()) + 1 if len(pts) else 0
    groups, tour_space = _groups(plan, cons, ops, local_bounds)
    seeds = rng_root.spawn(len(groups))
    new_rows = [
        _new_points(
            group,
            np.random.default_rng(ss),
            n,
            method=method,
            order=order,
            candidates=candidates,
            bad_tab=bad_tab,
            bad_ids=bad_ids,
            opsdf=plan.operating_points,
        )
        for group, ss in zip(groups, seeds, strict=True)
    ]
    new = pd.concat(new_rows, ignore_index=True)
    start_id = int(pts["point_id"].max()) + 1 if len(pts) else 0
    new.insert(0, "point_id", np.arange(start_id, start_id + len(new), dtype=int))
    new["stage"] = stage
    new["order"] = order_points(
        new,
        tour_space.to_coded(new),
        plan.operating_points,
        start_order=int(pts["order"].max()) + 1 if len(pts) else 0,
    )
    table = pd.concat([pts, new[pts.columns]], ignore_index=True)
    meta = _updated_meta(plan, table, tour_space, order, stage, method, n, seed)
    log.info("augmented plan with %d %s points (stage %d)", len(new), method, stage)
    return Plan(
        points=table,
        factors=list(plan.factors),
        meta=meta,
        operating_points=plan.operating_points,
        constraints=list(plan.constraints),
    )


def _check_request(method: str, n: int) -> None:
    """Raise :class:`ConfigError` for an unknown method or a count that is not positive."""
    if method not in METHODS:
        raise ConfigError(
            f"augmentation method {method!r} unknown; valid: {', '.join(METHODS)}", key="method"
        )
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"number of new points must be a positive integer, got {n!r}")


#: One place new points go: operating point id (None = global), region, the plan's points
#: there, the design variables.
_Group = tuple[int | None, Region, pd.DataFrame, FactorSpace]


def _groups(
    plan: Plan,
    cons: Sequence[Constraint],
    ops: Sequence[int] | None,
    local_bounds: Callable[[Mapping[str, float]], Mapping[str, tuple[float, float]]] | None,
) -> tuple[list[_Group], FactorSpace]:
    """Where the new points go (one group for a global plan, one per wanted operating point
    for a local one) and the space the run order is planned in."""
    space = plan.space
    pts = plan.points
    opsdf = plan.operating_points
    if plan.scope == "global":
        ranges = plan.meta.get("variables")
        gspace = global_space(space.factors, opsdf, ranges)
        return [(None, Region(gspace, cons, {}), pts, gspace)], gspace
    wanted = list(opsdf["op_id"]) if ops is None else [int(o) for o in ops]
    unknown = sorted(set(wanted) - set(opsdf["op_id"]))
    if unknown:
        raise ConfigError(f"operating point ids not in the plan: {unknown}")
    groups: list[_Group] = []
    for o in wanted:
        row = opsdf[opsdf["op_id"] == o].iloc[0]
        ctx = {"speed_rpm": float(row["speed_rpm"]), "torque_nm": float(row["torque_nm"])}
        lspace = _local_space(space, local_bounds(ctx)) if local_bounds else space
        groups.append((o, Region(lspace, cons, ctx), pts[pts["op_id"] == o], lspace))
    return groups, space


def _extra_infeasible(
    bad_tab: pd.DataFrame, bad_ids: set[int], o: int | None, region: Region
) -> pd.DataFrame:
    """The infeasible points given as a table (not as point ids) that apply to group ``o``,
    placed at its operating point."""
    extra_bad = bad_tab.iloc[0:0]
    if len(bad_tab) and not bad_ids:
        sel = (
            bad_tab["op_id"].isna() | (bad_tab["op_id"] == o)
            if o is not None
            else np.ones(len(bad_tab), dtype=bool)
        )
        extra_bad = bad_tab[sel].copy()
        if o is not None:
            extra_bad["speed_rpm"] = region.context["speed_rpm"]
            extra_bad["torque_nm"] = region.context["torque_nm"]
        elif extra_bad[list(OPERATING_VARIABLES)].isna().any().any():
            raise ConfigError("infeasible points of a global plan need speed_rpm and torque_nm")
    return extra_bad


def _new_points(
    group: _Group,
    rng: np.random.Generator,
    n: int,
    *,
    method: str,
    order: int,
    candidates: int,
    bad_tab: pd.DataFrame,
    bad_ids: set[int],
    opsdf: pd.DataFrame,
) -> pd.DataFrame:
    """The ``n`` new points of one group (physical units, with op_id and, local, speed and
    torque): feasible candidates outside the infeasible region, selected by ``method``."""
    o, region, existing, vspace = group
    cand = region.candidates(candidates, rng)
    ex_coded = vspace.to_coded(existing)
    is_bad = existing["point_id"].isin(bad_ids).to_numpy()
    extra_bad = _extra_infeasible(bad_tab, bad_ids, o, region)
    bad_coded = (
        np.vstack([ex_coded[is_bad], vspace.to_coded(extra_bad)])
        if len(extra_bad)
        else ex_coded[is_bad]
    )
    good_coded = ex_coded[~is_bad]
    usable = _nn_exclusion(cand, good_coded, bad_coded)
    cand = cand[usable]
    where = region.where or " (global)"
    if len(cand) < n:
        raise PlanError(
            f"only {len(cand)} feasible candidates left{where} after "
            f"excluding the infeasible region; {n} new points requested"
        )
    if method == "maximin":
        fixed = np.vstack([ex_coded, bad_coded]) if len(bad_coded) else ex_coded
        idx = maximin_select(cand, n, fixed=fixed, seed=rng)
    else:
        terms = model_terms(len(vspace), order, _max_degree(vspace))
        res = exchange(
            model_matrix(cand, terms),
            n,
            criterion="D",
            fixed=model_matrix(good_coded, terms),
            seed=rng,
        )
        idx = res.indices
    phys = vspace.to_physical(cand[idx])
    if o is not None:
        phys.insert(0, "torque_nm", region.context["torque_nm"])
        phys.insert(0, "speed_rpm", region.context["speed_rpm"])
        phys.insert(0, "op_id", int(o))
    else:
        phys.insert(
            0,
            "op_id",
            _nearest_op(phys["speed_rpm"].to_numpy(), phys["torque_nm"].to_numpy(), opsdf),
        )
    return phys


def _updated_meta(
    plan: Plan,
    table: pd.DataFrame,
    vspace: FactorSpace,
    order: int,
    stage: int,
    method: str,
    n: int,
    seed: int,
) -> dict:
    meta = dict(plan.meta)
    md = _max_degree(vspace)
    if plan.scope == "global":
        summary = quality(vspace.to_coded(table), order=order, max_degree=md)
        per_op: list[dict] = []
    else:
        per_op = []
        for o, grp in table.groupby("op_id", sort=True):
            q = quality(vspace.to_coded(grp), order=order, max_degree=md)
            q["op_id"] = int(o)
            per_op.append(q)
        summary = summarise(per_op)
    meta["quality"] = {"summary": summary, "per_op": per_op}
    meta["stages"] = [
        *list(plan.meta.get("stages", [])),
        {
            "stage": stage,
            "method": method,
            "points": int((table["stage"] == stage).sum()),
            "seed": int(seed),
            "per_op": plan.scope == "local",
            "requested": int(n),
        },
    ]
    return meta
