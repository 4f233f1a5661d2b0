"""Cycle optimisation: the weighted sum over operating points, solved jointly.

Minimise ``sum_i w_i * objective_i(x_i)`` subject to weighted budgets
``sum_i w_i * (r_i(x_i) + margin_sigma * sd_i) <= B_r`` (e.g. a NOx budget; with weights that
sum to one this is a cycle-average limit), every point's own limits and boundaries, and a
smoothness penalty between neighbouring operating points.

The smoothness penalty is ``smoothness * mean over neighbour pairs of ||u_i - u_j||^2``,
where ``u`` are the settings scaled to [0, 1] by the factor bounds and the objective is
normalised by its weighted value at the start; so ``smoothness = 0.01`` trades a mean squared
scaled step of 1 against 1 % of the objective. Neighbours are the edges of the Delaunay
triangulation of the operating points in scaled speed/torque (or consecutive points when they
are collinear).

Method: (1) Lagrangian decomposition for a good start: each point minimises
``objective + mu * budget_response`` independently (multi-start SLSQP), ``mu`` found by
bracketing and bisection so the first budget is just met; (2) one joint SLSQP over all
points' settings from that start with the budgets, the per-point constraints and the
smoothness penalty. The better feasible of the two is returned. An unreachable budget raises
:class:`~plant.errors.OptimisationError` naming it, with the least achievable value.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize
from scipy.spatial import Delaunay, QhullError

from calibrate.optimise.point import (
    ACTIVE_TOL,
    FEAS_TOL,
    PointEvaluator,
    PointProblem,
    PointResult,
    optimise_point,
)
from plant.errors import ConfigError, OptimisationError

log = logging.getLogger(__name__)


def neighbour_pairs(positions: np.ndarray) -> list[tuple[int, int]]:
    """Edges between neighbouring operating points (Delaunay in scaled coordinates)."""
    P = np.asarray(positions, dtype=float)
    n = P.shape[0]
    if n < 2:
        return []
    span = np.ptp(P, axis=0)
    S = (P - P.min(axis=0)) / np.where(span > 0, span, 1.0)
    edges: set[tuple[int, int]] = set()
    if n >= 3:
        try:
            tri = Delaunay(S)
            for simplex in tri.simplices:
                for a in range(3):
                    i, j = sorted((int(simplex[a]), int(simplex[(a + 1) % 3])))
                    edges.add((i, j))
        except QhullError:
            edges.clear()
    if not edges:
        order = np.lexsort(S.T[::-1])
        edges = {tuple(sorted((int(a), int(b)))) for a, b in itertools.pairwise(order)}
    return sorted(edges)


@dataclass
class CycleProblem:
    """The joint problem over operating points.

    Parameters
    ----------
    points : sequence of PointProblem
        One per operating point, all with the same factors; their ``limits``,
        ``boundaries``, ``linear`` and ``margin_sigma`` apply per point (their ``objective``
        is replaced by ``objective``).
    weights : sequence of float
        Weight of each point (time share of the cycle, campaign weight).
    objective : str
        Response whose weighted sum is minimised.
    budget : mapping
        ``{response: B}``: ``sum_i w_i * response_i <= B``.
    smoothness : float
        Penalty weight (see the module notes).
    positions : array (n, 2), optional
        Speed/torque of each point, for the neighbour pairs.
    neighbours : sequence of (i, j), optional
        Explicit neighbour pairs (default from ``positions``).
    margin_sigma : float
        Budget back-off: the budget applies to ``mean + margin_sigma * sd``.
    """

    points: Sequence[PointProblem]
    weights: Sequence[float]
    objective: str = "fuel_kg_h"
    budget: Mapping[str, float] = field(default_factory=dict)
    smoothness: float = 0.0
    positions: Any = None
    neighbours: Sequence[tuple[int, int]] | None = None
    margin_sigma: float = 0.0

    def __post_init__(self) -> None:
        self.points = list(self.points)
        self.weights = np.asarray(self.weights, dtype=float).reshape(-1)
        n = len(self.points)
        if n == 0:
            raise ConfigError("a cycle problem needs at least one operating point")
        if self.weights.shape != (n,) or np.any(self.weights < 0):
            raise ConfigError(f"cycle weights must be {n} non-negative values")
        factors = self.points[0].factors
        for p in self.points:
            if p.factors != factors:
                raise ConfigError(f"{p.label}: factors {p.factors} differ from {factors}")
        if self.neighbours is None:
            self.neighbours = (
                neighbour_pairs(self.positions)
                if self.positions is not None
                else [(i, i + 1) for i in range(n - 1)]
            )
        self.neighbours = [tuple(e) for e in self.neighbours]
        if self.smoothness < 0:
            raise ConfigError(f"smoothness must be >= 0, got {self.smoothness}")


@dataclass
class CycleResult:
    """Result of :func:`optimise_cycle`.

    Attributes
    ----------
    settings : list of dict
        Factor settings per operating point.
    responses, sd : list of dict
        Predicted means / standard deviations per point.
    totals : dict
        Weighted sum of every response over the points.
    objective : float
        Weighted objective sum.
    budget : dict
        ``{response: {"used": value incl. margin, "limit": B}}``.
    binding : list of str
        Active constraints (budgets, per-point limits and bounds, prefixed by point label).
    smoothness_penalty : float
        Value of the smoothness term at the solution.
    multiplier : float
        Lagrange multiplier of the first budget found by the decomposition (0 if inactive).
    method : str
        ``joint-slsqp`` or ``lagrangian``.
    """

    settings: list[dict[str, float]]
    responses: list[dict[str, float]]
    sd: list[dict[str, float]]
    totals: dict[str, float]
    objective: float
    budget: dict[str, dict[str, float]]
    binding: list[str]
    smoothness_penalty: float
    multiplier: float
    method: str
    U: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))


class _Joint:
    def __init__(self, prob: CycleProblem) -> None:
        self.prob = prob
        resp = [prob.objective, *prob.budget]
        for p in prob.points:  # every point evaluates every response any point uses
            resp += [r for r in p.limits if r not in resp]
        self.points: list[PointProblem] = []
        for p in prob.points:
            lim = dict(p.limits)
            for r in resp:
                lim.setdefault(r, (None, None))
            self.points.append(dataclasses.replace(p, objective={prob.objective: 1.0}, limits=lim))
        self.evs = [PointEvaluator(p) for p in self.points]
        self.n = len(self.points)
        self.d = len(self.points[0].factors)
        self.w = np.asarray(prob.weights, dtype=float)
        self.edges = np.asarray(prob.neighbours, dtype=int).reshape(-1, 2)
        self.f0 = 1.0

    def split(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, dtype=float).reshape(self.n, self.d)

    def penalty(self, U: np.ndarray) -> tuple[float, np.ndarray]:
        if self.prob.smoothness == 0 or self.edges.size == 0:
            return 0.0, np.zeros_like(U)
        diff = U[self.edges[:, 0]] - U[self.edges[:, 1]]
        k = self.prob.smoothness / self.edges.shape[0]
        g = np.zeros_like(U)
        np.add.at(g, self.edges[:, 0], 2 * k * diff)
        np.add.at(g, self.edges[:, 1], -2 * k * diff)
        return float(k * np.sum(diff**2)), g

    def weighted(self, U: np.ndarray, name: str, margin: float = 0.0) -> tuple[float, np.ndarray]:
        tot, grad = 0.0, np.zeros_like(U)
        for i, ev in enumerate(self.evs):
            ev.evaluate(U[i])
            tot += self.w[i] * (ev.mean[name] + margin * ev.sd[name])
            grad[i] = self.w[i] * (ev.gmean[name] + margin * ev.gsd[name])
        return tot, grad

    def fun(self, v: np.ndarray) -> float:
        U = self.split(v)
        f, _ = self.weighted(U, self.prob.objective)
        return f / self.f0 + self.penalty(U)[0]

    def jac(self, v: np.ndarray) -> np.ndarray:
        U = self.split(v)
        _, g = self.weighted(U, self.prob.objective)
        return (g / self.f0 + self.penalty(U)[1]).ravel()

    def cons(self, v: np.ndarray) -> np.ndarray:
        U = self.split(v)
        out = [self._budget_vals(U)]
        for i, ev in enumerate(self.evs):
            out.append(ev.nonlinear(U[i]))
            out.append(ev.linear_values(U[i]))
        return np.concatenate(out)

    def cons_jac(self, v: np.ndarray) -> np.ndarray:
        U = self.split(v)
        rows = [self._budget_jac(U)]
        for i, ev in enumerate(self.evs):
            for block in (ev.nonlinear_jac(U[i]), ev.linear_jac()):
                J = np.zeros((block.shape[0], self.n * self.d))
                J[:, i * self.d : (i + 1) * self.d] = block
                rows.append(J)
        return np.vstack(rows)

    def _budget_vals(self, U: np.ndarray) -> np.ndarray:
        vals = []
        for name, B in self.prob.budget.items():
            tot, _ = self.weighted(U, name, self.prob.margin_sigma)
            vals.append((B - tot) / max(abs(B), 1e-9))
        return np.asarray(vals, dtype=float)

    def _budget_jac(self, U: np.ndarray) -> np.ndarray:
        rows = []
        for name, B in self.prob.budget.items():
            _, g = self.weighted(U, name, self.prob.margin_sigma)
            rows.append(-g.ravel() / max(abs(B), 1e-9))
        return np.asarray(rows, dtype=float).reshape(-1, self.n * self.d)

    def names(self) -> list[str]:
        out = [f"budget {k} <= {b:g}" for k, b in self.prob.budget.items()]
        for p, ev in zip(self.points, self.evs, strict=True):
            out += [f"{p.label}: {c}" for c in ev.constraint_names()]
            out += [f"{p.label}: {c}" for c in ev._lin_names]
        return out


def _solve_points(
    joint: _Joint,
    mu: float,
    prev: list[PointResult | None],
    starts: int,
    seed: int,
    resp: str | None,
) -> list[PointResult]:
    out = []
    for i, p in enumerate(joint.points):
        obj = {joint.prob.objective: 1.0}
        if resp is not None and mu > 0:
            obj[resp] = obj.get(resp, 0.0) + mu
        sub = dataclasses.replace(p, objective=obj)
        x0 = [prev[i].x] if prev[i] is not None else []
        out.append(optimise_point(sub, starts=starts, seed=seed + i, x0=x0))
    return out


def optimise_cycle(
    problem: CycleProblem,
    *,
    starts: int = 4,
    seed: int = 0,
    bisection_steps: int = 8,
    maxiter: int = 300,
) -> CycleResult:
    """Solve a :class:`CycleProblem` (see the module notes for the method).

    Raises
    ------
    OptimisationError
        When a point has no feasible settings (naming the point and constraint) or a budget
        cannot be met (naming it and the least achievable value).
    """
    joint = _Joint(problem)
    resp = next(iter(problem.budget), None)
    margin = problem.margin_sigma

    def budget_used(sol: list[PointResult], name: str) -> float:
        return float(
            sum(
                w * (r.responses[name] + margin * r.sd[name])
                for w, r in zip(joint.w, sol, strict=True)
            )
        )

    prev: list[PointResult | None] = [None] * joint.n
    sol = _solve_points(joint, 0.0, prev, starts, seed, resp)
    mu_used = 0.0
    if resp is not None and budget_used(sol, resp) > problem.budget[resp]:
        # bracket the multiplier: scale by the ratio of objective to budget response
        f_tot = sum(w * r.objective for w, r in zip(joint.w, sol, strict=True))
        mu_lo, mu_hi = 0.0, max(f_tot / max(budget_used(sol, resp), 1e-12), 1e-9)
        lo_sol, hi_sol = sol, None
        for _ in range(40):
            cand = _solve_points(joint, mu_hi, lo_sol, starts, seed, resp)
            if budget_used(cand, resp) <= problem.budget[resp]:
                hi_sol = cand
                break
            lo_sol, mu_lo, mu_hi = cand, mu_hi, mu_hi * 4.0
        if hi_sol is None:
            least = budget_used(cand, resp)
            raise OptimisationError(
                f"budget {resp} <= {problem.budget[resp]:g} cannot be met: the least "
                f"achievable weighted {resp} is {least:.4g}",
                binding=[f"budget {resp}"],
                least={resp: float(least)},
            )
        for _ in range(bisection_steps):
            mid = 0.5 * (mu_lo + mu_hi)
            cand = _solve_points(joint, mid, hi_sol, max(2, starts // 2), seed, resp)
            if budget_used(cand, resp) <= problem.budget[resp]:
                hi_sol, mu_hi = cand, mid
            else:
                mu_lo = mid
        sol, mu_used = hi_sol, mu_hi
    U0 = np.vstack([r.u for r in sol])
    joint.f0 = max(
        abs(sum(w * r.responses[problem.objective] for w, r in zip(joint.w, sol, strict=True))),
        1e-9,
    )

    def feasible(U: np.ndarray) -> float:
        return float(np.maximum(-joint.cons(U.ravel()), 0.0).max(initial=0.0))

    candidates: list[tuple[float, np.ndarray, str]] = []
    if feasible(U0) <= FEAS_TOL:
        candidates.append((joint.fun(U0.ravel()), U0, "lagrangian"))
    res = optimize.minimize(
        joint.fun,
        U0.ravel(),
        jac=joint.jac,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * (joint.n * joint.d),
        constraints=[{"type": "ineq", "fun": joint.cons, "jac": joint.cons_jac}],
        options={"maxiter": maxiter, "ftol": 1e-11},
    )
    U1 = np.clip(res.x, 0.0, 1.0).reshape(joint.n, joint.d)
    if feasible(U1) <= FEAS_TOL:
        candidates.append((joint.fun(U1.ravel()), U1, "joint-slsqp"))
    if not candidates:
        vals = joint.cons(U1.ravel())
        bad = [n for n, v in zip(joint.names(), vals, strict=True) if v < -FEAS_TOL]
        raise OptimisationError(
            "cycle optimisation found no feasible settings; cannot meet " + ", ".join(bad),
            binding=bad,
        )
    _, U, method = min(candidates, key=lambda c: c[0])
    return _result(joint, U, method, mu_used)


def _result(joint: _Joint, U: np.ndarray, method: str, mu: float) -> CycleResult:
    prob = joint.prob
    settings, responses, sds, binding = [], [], [], []
    names_all = set()
    for p, ev, u in zip(joint.points, joint.evs, U, strict=True):
        ev.evaluate(u)
        x = p.to_x(u)
        settings.append({f: float(v) for f, v in zip(p.factors, x, strict=True)})
        responses.append(dict(ev.mean))
        sds.append(dict(ev.sd))
        names_all.update(ev.mean)
        vals, names = ev.all_constraints(u)
        binding += [f"{p.label}: {n}" for n, v in zip(names, vals, strict=True) if v <= ACTIVE_TOL]
        for f, ui in zip(p.factors, u, strict=True):
            if ui <= ACTIVE_TOL:
                binding.append(f"{p.label}: {f} lower bound")
            elif ui >= 1 - ACTIVE_TOL:
                binding.append(f"{p.label}: {f} upper bound")
    totals = {
        n: float(sum(w * r[n] for w, r in zip(joint.w, responses, strict=True)))
        for n in sorted(names_all)
    }
    budget = {}
    for name, B in prob.budget.items():
        used, _ = joint.weighted(U, name, prob.margin_sigma)
        budget[name] = {"used": float(used), "limit": float(B)}
        if (B - used) / max(abs(B), 1e-9) <= ACTIVE_TOL:
            binding.insert(0, f"budget {name} <= {B:g}")
    pen, _ = joint.penalty(U)
    return CycleResult(
        settings=settings,
        responses=responses,
        sd=sds,
        totals=totals,
        objective=totals[prob.objective],
        budget=budget,
        binding=binding,
        smoothness_penalty=pen,
        multiplier=float(mu),
        method=method,
        U=U,
    )
