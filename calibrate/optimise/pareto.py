"""Pareto fronts of objective vs a second response per operating point (epsilon-constraint).

The front of e.g. fuel vs NOx is traced by minimising the objective with an upper limit
``eps`` on the trade-off response, ``eps`` swept from the response's minimum (a separate
minimisation of the response itself) to its value at the unconstrained objective optimum.
Each step warm-starts from the previous solution.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pandas as pd

from calibrate.optimise.point import PointProblem, optimise_point
from plant.errors import OptimisationError

log = logging.getLogger(__name__)


def pareto_front(
    problem: PointProblem,
    trade: str = "nox_g_h",
    *,
    points: int = 8,
    starts: int = 6,
    seed: int = 0,
) -> pd.DataFrame:
    """Trace the trade-off between ``problem.objective`` and response ``trade``.

    Parameters
    ----------
    problem : PointProblem
        The point problem (its own limits stay in force; a limit on ``trade`` is tightened).
    trade : str
        The response traded against the objective.
    points : int
        Number of epsilon levels (>= 2).

    Returns
    -------
    DataFrame
        One row per front point: ``eps``, ``objective``, each response's prediction, each
        factor's setting, ``binding`` (``;``-joined). Levels without a feasible solution are
        left out. Sorted by ``trade``.

    Raises
    ------
    OptimisationError
        When the problem has no feasible point at all.
    """
    if points < 2:
        raise OptimisationError(f"a Pareto front needs at least 2 points, got {points}")
    best = optimise_point(problem, starts=starts, seed=seed)
    low_problem = dataclasses.replace(problem, objective={trade: 1.0})
    low = optimise_point(low_problem, starts=starts, seed=seed + 1, x0=[best.x])
    hi_eps = best.responses.get(trade)
    if hi_eps is None:
        hi_eps = float(
            problem.predict(np.asarray([[best.x[f] for f in problem.factors]]))[trade][0][0]
        )
    lo_eps = low.responses[trade]
    rows = []
    prev = low.x
    for eps in np.linspace(lo_eps, hi_eps, points):
        lim = dict(problem.limits)
        lo, hi = lim.get(trade, (None, None))
        lim[trade] = (lo, eps if hi is None else min(hi, eps))
        sub = dataclasses.replace(problem, limits=lim, label=f"{problem.label} {trade}<={eps:g}")
        # guard the tightest level against rounding of the minimum itself
        if eps == lo_eps:
            lim[trade] = (lo, lim[trade][1] * (1 + 1e-6) + 1e-9)
            sub = dataclasses.replace(sub, limits=lim)
        try:
            r = optimise_point(
                sub, starts=max(2, starts // 2), seed=seed, x0=[prev, best.x], global_fallback=False
            )
        except OptimisationError as exc:
            log.debug("pareto level %g infeasible: %s", eps, exc)
            continue
        prev = r.x
        row = {
            "eps": float(eps),
            "objective": r.objective,
            **r.responses,
            **r.x,
            "binding": ";".join(r.binding),
        }
        if trade not in r.responses:
            row[trade] = float(
                problem.predict(np.asarray([[r.x[f] for f in problem.factors]]))[trade][0][0]
            )
        rows.append(row)
    frame = pd.DataFrame(rows)
    if not frame.empty:
        frame = frame.sort_values(trade, kind="stable").reset_index(drop=True)
    return frame
