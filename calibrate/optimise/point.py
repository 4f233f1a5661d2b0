"""Single-point optimisation: minimise an objective subject to response limits and boundaries.

The problem lives in physical factor units but is solved in coordinates scaled to [0, 1].
Method: multi-start SLSQP (Latin-hypercube starts plus any given ones), gradients by one
batched forward-difference evaluation of all responses per iterate; when no start ends
feasible, a global search by differential evolution (scipy, with the same constraints) and an
SLSQP polish. When even that finds no feasible point, :class:`~plant.errors.OptimisationError`
names the constraint(s) that could not be met at the least-violating point.

Constraints:

- response limits ``min <= mean -/+ margin_sigma * sd <= max`` (the margin is the optional
  confidence back-off for uncertain models);
- linear inequalities ``A x <= b`` (convex-hull facets of the measured points, the campaign's
  linear constraints);
- nonlinear boundary callables ``g(X) >= 0`` (e.g. a feasibility classifier's
  ``P(feasible) - threshold``);
- the factor bounds.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize
from scipy.stats import qmc

from plant.errors import ConfigError, OptimisationError

log = logging.getLogger(__name__)

#: ``predict(X) -> {response: (mean, sd)}`` with ``X`` of shape (m, d), physical units.
Predictor = Callable[[np.ndarray], Mapping[str, tuple[np.ndarray, np.ndarray]]]

FEAS_TOL = 1e-6  # constraint violation tolerance (scaled constraint units)
ACTIVE_TOL = 1e-4  # slack below which a constraint is reported as binding
FD_STEP = 1e-6  # forward-difference step in scaled factor units


@dataclass
class Linear:
    """Linear inequality block ``A @ x <= b`` (physical units) with a name per row."""

    A: np.ndarray
    b: np.ndarray
    name: str = "linear"

    def __post_init__(self) -> None:
        self.A = np.atleast_2d(np.asarray(self.A, dtype=float))
        self.b = np.atleast_1d(np.asarray(self.b, dtype=float))
        if self.A.shape[0] != self.b.shape[0]:
            raise ConfigError(
                f"linear constraint {self.name!r}: A has {self.A.shape[0]} rows, "
                f"b has {self.b.shape[0]}"
            )


@dataclass
class PointProblem:
    """One operating point's optimisation problem.

    Parameters
    ----------
    factors : sequence of str
        Factor names (columns of ``X``).
    lower, upper : array-like (d,)
        Factor bounds.
    predict : Predictor
        Surrogate predictions ``X -> {response: (mean, sd)}``.
    objective : str or mapping
        Response to minimise, or ``{response: coefficient}`` for a weighted sum.
    limits : mapping
        ``{response: (min or None, max or None)}``.
    margin_sigma : float
        Limits apply to ``mean + margin_sigma * sd`` (max) / ``mean - margin_sigma * sd`` (min).
    linear : sequence of Linear
        Linear inequality blocks (hull facets, campaign constraints).
    boundaries : mapping
        ``{name: g}`` with ``g(X) -> array`` that must be >= 0 (e.g. feasibility).
    label : str
        Name of the point, for messages.
    """

    factors: Sequence[str]
    lower: Any
    upper: Any
    predict: Predictor
    objective: str | Mapping[str, float] = "fuel_kg_h"
    limits: Mapping[str, tuple[float | None, float | None]] = field(default_factory=dict)
    margin_sigma: float = 0.0
    linear: Sequence[Linear] = ()
    boundaries: Mapping[str, Callable[[np.ndarray], np.ndarray]] = field(default_factory=dict)
    label: str = "point"

    def __post_init__(self) -> None:
        self.factors = list(self.factors)
        self.lower = np.asarray(self.lower, dtype=float).reshape(-1)
        self.upper = np.asarray(self.upper, dtype=float).reshape(-1)
        d = len(self.factors)
        if self.lower.shape != (d,) or self.upper.shape != (d,):
            raise ConfigError(f"{self.label}: bounds must have {d} values each")
        if np.any(~(self.lower < self.upper)):
            bad = [
                f
                for f, lo, hi in zip(self.factors, self.lower, self.upper, strict=True)
                if not lo < hi
            ]
            raise ConfigError(f"{self.label}: empty factor range for {', '.join(bad)}")
        if isinstance(self.objective, str):
            self.objective = {self.objective: 1.0}
        self.objective = dict(self.objective)
        for lin in self.linear:
            if lin.A.shape[1] != d:
                raise ConfigError(
                    f"{self.label}: linear constraint {lin.name!r} has "
                    f"{lin.A.shape[1]} columns, expected {d}"
                )

    @property
    def span(self) -> np.ndarray:
        return self.upper - self.lower

    def to_x(self, u: np.ndarray) -> np.ndarray:
        return self.lower + np.asarray(u) * self.span

    def to_u(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=float) - self.lower) / self.span

    def responses(self) -> list[str]:
        return sorted(set(self.objective) | set(self.limits))


class PointEvaluator:
    """Values and forward-difference gradients of a :class:`PointProblem`, cached per iterate.

    All gradients are with respect to the scaled coordinates ``u``.
    """

    def __init__(self, problem: PointProblem) -> None:
        self.p = problem
        self._key: bytes | None = None
        self.nfev = 0
        self._lin_A = (
            np.vstack([lin.A for lin in problem.linear]) * problem.span
            if problem.linear
            else np.zeros((0, len(problem.factors)))
        )
        self._lin_b = (
            np.concatenate([lin.b for lin in problem.linear]) if problem.linear else np.zeros(0)
        )
        self._lin_names = [
            f"{lin.name}[{i}]" for lin in problem.linear for i in range(lin.A.shape[0])
        ]
        self._lin_scale = np.maximum(np.abs(self._lin_A).sum(axis=1), 1e-12)
        # normalisation of response constraints: by the limit's magnitude (or 1)
        self._cscale: dict[tuple[str, str], float] = {}
        for name, (lo, hi) in problem.limits.items():
            if lo is not None:
                self._cscale[(name, "min")] = max(abs(lo), 1e-9)
            if hi is not None:
                self._cscale[(name, "max")] = max(abs(hi), 1e-9)

    def evaluate(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float)
        key = u.tobytes()
        if key == self._key:
            return
        d = u.size
        U = np.vstack([u, u + FD_STEP * np.eye(d)])
        X = self.p.to_x(U)
        pred = self.p.predict(X)
        self.nfev += 1
        self.mean: dict[str, float] = {}
        self.sd: dict[str, float] = {}
        self.gmean: dict[str, np.ndarray] = {}
        self.gsd: dict[str, np.ndarray] = {}
        for name in self.p.responses():
            if name not in pred:
                raise ConfigError(f"{self.p.label}: no model for response {name!r}")
            m, s = (np.asarray(v, dtype=float) for v in pred[name])
            self.mean[name], self.sd[name] = float(m[0]), float(s[0])
            self.gmean[name] = (m[1:] - m[0]) / FD_STEP
            self.gsd[name] = (s[1:] - s[0]) / FD_STEP
        self.bvals: dict[str, float] = {}
        self.bgrads: dict[str, np.ndarray] = {}
        for bname, g in self.p.boundaries.items():
            vals = np.asarray(g(X), dtype=float).reshape(-1)
            self.bvals[bname] = float(vals[0])
            self.bgrads[bname] = (vals[1:] - vals[0]) / FD_STEP
        self._key = key

    # objective -------------------------------------------------------------------------
    def objective(self, u: np.ndarray) -> float:
        self.evaluate(u)
        return sum(c * self.mean[n] for n, c in self.p.objective.items())

    def objective_grad(self, u: np.ndarray) -> np.ndarray:
        self.evaluate(u)
        return sum(c * self.gmean[n] for n, c in self.p.objective.items())

    # constraints (>= 0 feasible, normalised) -------------------------------------------
    def constraint_names(self) -> list[str]:
        names = []
        for name, (lo, hi) in self.p.limits.items():
            if lo is not None:
                names.append(f"{name} >= {lo:g}")
            if hi is not None:
                names.append(f"{name} <= {hi:g}")
        names += [f"boundary {b}" for b in self.p.boundaries]
        return names

    def nonlinear(self, u: np.ndarray) -> np.ndarray:
        self.evaluate(u)
        c = self.p.margin_sigma
        out = []
        for name, (lo, hi) in self.p.limits.items():
            m, s = self.mean[name], self.sd[name]
            if lo is not None:
                out.append((m - c * s - lo) / self._cscale[(name, "min")])
            if hi is not None:
                out.append((hi - m - c * s) / self._cscale[(name, "max")])
        out += [self.bvals[b] for b in self.p.boundaries]
        return np.asarray(out, dtype=float)

    def nonlinear_jac(self, u: np.ndarray) -> np.ndarray:
        self.evaluate(u)
        c = self.p.margin_sigma
        rows = []
        for name, (lo, hi) in self.p.limits.items():
            gm, gs = self.gmean[name], self.gsd[name]
            if lo is not None:
                rows.append((gm - c * gs) / self._cscale[(name, "min")])
            if hi is not None:
                rows.append((-gm - c * gs) / self._cscale[(name, "max")])
        rows += [self.bgrads[b] for b in self.p.boundaries]
        return np.asarray(rows, dtype=float).reshape(-1, len(self.p.factors))

    def linear_values(self, u: np.ndarray) -> np.ndarray:
        x = self.p.to_x(u)
        A = self._lin_A / self.p.span  # back to physical
        return (self._lin_b - A @ x) / self._lin_scale

    def linear_jac(self) -> np.ndarray:
        return -self._lin_A / self._lin_scale[:, None]

    def all_constraints(self, u: np.ndarray) -> tuple[np.ndarray, list[str]]:
        vals = np.concatenate([self.nonlinear(u), self.linear_values(u)])
        return vals, self.constraint_names() + self._lin_names


@dataclass
class PointResult:
    """Result of :func:`optimise_point`.

    Attributes
    ----------
    x : dict
        Optimal factor settings.
    objective : float
        Objective value (weighted sum of the objective responses).
    responses : dict
        Predicted mean of every response in the problem.
    sd : dict
        Their predicted standard deviations.
    binding : list of str
        Constraints active at the optimum (including factor bounds).
    method : str
        ``slsqp`` or ``differential_evolution``.
    nfev : int
        Number of batched model evaluations.
    """

    x: dict[str, float]
    objective: float
    responses: dict[str, float]
    sd: dict[str, float]
    binding: list[str]
    method: str
    nfev: int
    u: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))


def _violation(vals: np.ndarray) -> float:
    return float(np.maximum(-vals, 0.0).max()) if vals.size else 0.0


def _bound_binding(problem: PointProblem, u: np.ndarray) -> list[str]:
    out = []
    for f, ui in zip(problem.factors, u, strict=True):
        if ui <= ACTIVE_TOL:
            out.append(f"{f} lower bound")
        elif ui >= 1.0 - ACTIVE_TOL:
            out.append(f"{f} upper bound")
    return out


def start_points(d: int, n: int, seed: int, extra: Sequence[np.ndarray] = ()) -> np.ndarray:
    """Multi-start points in [0, 1]^d: the given ones, the centre, then a Latin hypercube."""
    pts = [np.clip(np.asarray(e, dtype=float), 0.0, 1.0) for e in extra]
    pts.append(np.full(d, 0.5))
    k = max(n - len(pts), 0)
    if k:
        pts.extend(qmc.LatinHypercube(d=d, seed=seed).random(k))
    return np.asarray(pts[: max(n, len(extra))])


def _slsqp(ev: PointEvaluator, u0: np.ndarray, maxiter: int) -> np.ndarray:
    cons: list[dict[str, Any]] = []
    if ev.constraint_names():
        cons.append({"type": "ineq", "fun": ev.nonlinear, "jac": ev.nonlinear_jac})
    if ev._lin_A.shape[0]:
        J = ev.linear_jac()
        cons.append({"type": "ineq", "fun": ev.linear_values, "jac": lambda u, J=J: J})
    d = u0.size
    scale = max(abs(ev.objective(u0)), 1e-9)
    res = optimize.minimize(
        lambda u: ev.objective(u) / scale,
        u0,
        jac=lambda u: ev.objective_grad(u) / scale,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * d,
        constraints=cons,
        options={"maxiter": maxiter, "ftol": 1e-10},
    )
    return np.clip(res.x, 0.0, 1.0)


def _de(ev: PointEvaluator, seed: int, maxiter: int) -> np.ndarray:
    d = len(ev.p.factors)
    cons = []
    if ev.constraint_names():
        cons.append(optimize.NonlinearConstraint(ev.nonlinear, 0.0, np.inf))
    if ev._lin_A.shape[0]:
        cons.append(optimize.NonlinearConstraint(ev.linear_values, 0.0, np.inf))
    res = optimize.differential_evolution(
        ev.objective,
        [(0.0, 1.0)] * d,
        constraints=cons,
        seed=seed,
        maxiter=maxiter,
        polish=False,
        tol=1e-8,
        popsize=15,
    )
    return np.clip(res.x, 0.0, 1.0)


def optimise_point(
    problem: PointProblem,
    *,
    starts: int = 8,
    seed: int = 0,
    x0: Sequence[Mapping[str, float] | np.ndarray] = (),
    global_fallback: bool = True,
    maxiter: int = 200,
) -> PointResult:
    """Minimise ``problem.objective`` subject to its constraints.

    Parameters
    ----------
    problem : PointProblem
        The problem.
    starts : int
        Number of SLSQP starts (given starts first, then the centre, then a Latin hypercube).
    seed : int
        Seed of the start points and of the global fallback.
    x0 : sequence
        Extra start points (dicts by factor name or arrays, physical units).
    global_fallback : bool
        Run differential evolution when no SLSQP start ends feasible.

    Raises
    ------
    OptimisationError
        When no feasible point is found; ``binding`` lists the violated constraints.
    """
    ev = PointEvaluator(problem)
    extra = [
        problem.to_u([s[f] for f in problem.factors]) if isinstance(s, Mapping) else problem.to_u(s)
        for s in x0
    ]
    best: tuple[float, np.ndarray, str] | None = None
    least: tuple[float, np.ndarray] | None = None
    for u0 in start_points(len(problem.factors), starts, seed, extra):
        u = _slsqp(ev, u0, maxiter)
        vals, _ = ev.all_constraints(u)
        viol = _violation(vals)
        f = ev.objective(u)
        if viol <= FEAS_TOL:
            if best is None or f < best[0]:
                best = (f, u, "slsqp")
        elif least is None or viol < least[0]:
            least = (viol, u)
    if best is None and global_fallback:
        log.info("%s: no feasible SLSQP start, trying differential evolution", problem.label)
        u = _de(ev, seed, maxiter)
        u2 = _slsqp(ev, u, maxiter)
        for cand in (u2, u):
            vals, _ = ev.all_constraints(cand)
            viol = _violation(vals)
            if viol <= FEAS_TOL:
                best = (ev.objective(cand), cand, "differential_evolution")
                break
            if least is None or viol < least[0]:
                least = (viol, cand)
    if best is None:
        if least is None:  # only when starts == 0 and no fallback
            raise OptimisationError(f"{problem.label}: no start point was tried")
        vals, names = ev.all_constraints(least[1])
        bad = [n for n, v in zip(names, vals, strict=True) if v < -FEAS_TOL]
        ev.evaluate(least[1])
        detail = ", ".join(
            f"{n} (predicted {ev.mean[n.split()[0]]:.4g})" if n.split()[0] in ev.mean else n
            for n in bad
        )
        raise OptimisationError(
            f"{problem.label}: no feasible settings; cannot meet {detail}", binding=bad
        )
    f, u, method = best
    ev.evaluate(u)
    vals, names = ev.all_constraints(u)
    binding = [n for n, v in zip(names, vals, strict=True) if v <= ACTIVE_TOL]
    binding += _bound_binding(problem, u)
    x = problem.to_x(u)
    return PointResult(
        x={k: float(v) for k, v in zip(problem.factors, x, strict=True)},
        objective=float(f),
        responses=dict(ev.mean),
        sd=dict(ev.sd),
        binding=binding,
        method=method,
        nfev=ev.nfev,
        u=u,
    )
