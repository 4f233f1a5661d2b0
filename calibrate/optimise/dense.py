"""Dense reference search of a cycle problem on an expensive "truth" (MIL verification).

To judge the toolkit's model-based optimum, the same cycle problem (weighted objective, one
weighted budget, per-point limits, factor bounds, linear constraints) is solved by brute
force on the truth itself, e.g. the plant's noise-free ``steady_state``:

1. every operating point is evaluated on a full grid of ``levels`` values per factor (points
   outside the linear constraints skipped; evaluations that fail count as infeasible);
2. the budget is handled by Lagrangian decomposition over the evaluated candidates: each
   point takes the candidate minimising ``objective + mu * budget_response`` among those
   meeting its limits, ``mu`` found by bisection so that the weighted budget is met;
3. ``refine`` rounds then evaluate a 3^d grid of half the previous spacing around each
   point's chosen candidate and repeat step 2.

The result is feasible by construction (every chosen candidate was evaluated on the truth).
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrate.optimise.point import Linear
from calibrate.parallel import active_client, run_tasks, share, worker_count
from plant.errors import ConfigError, OptimisationError

log = logging.getLogger(__name__)

#: ``evaluate(point_index, X) -> {response: values}`` (NaN where the truth failed)
Truth = Callable[[int, np.ndarray], Mapping[str, np.ndarray]]


@dataclass
class DenseResult:
    """Result of :func:`dense_cycle_search`.

    Attributes
    ----------
    settings : ndarray (n_points, d)
        Chosen settings per operating point.
    responses : list of dict
        Truth values at the chosen settings.
    objective : float
        Weighted objective.
    budget_used : float
        Weighted budget response (NaN without a budget).
    multiplier : float
        Final Lagrange multiplier.
    evaluations : int
        Truth evaluations used.
    """

    settings: np.ndarray
    responses: list[dict[str, float]]
    objective: float
    budget_used: float
    multiplier: float
    evaluations: int


def _inside(X: np.ndarray, linear: Sequence[Linear]) -> np.ndarray:
    ok = np.ones(len(X), dtype=bool)
    for lin in linear:
        ok &= (lin.b + 1e-9 >= X @ lin.A.T).all(axis=1)
    return ok


def _evaluate_task(truth: Truth, i: int, X: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
    """Task: ``truth`` at settings ``X`` of point ``i`` (the responses in ``names``)."""
    V = truth(i, X)
    return {n: np.asarray(V[n], dtype=float) for n in names}


class _Candidates:
    """Every point's evaluated candidates, and the Lagrangian choice among them."""

    def __init__(
        self,
        w: np.ndarray,
        d: int,
        objective: str,
        limits: Mapping[str, tuple[float | None, float | None]],
        budget: tuple[str, float] | None,
        names: list[str],
    ) -> None:
        self.w, self.objective, self.limits, self.budget = w, objective, limits, budget
        self.names = names
        self.X = [np.empty((0, d)) for _ in range(w.size)]
        self.V = [{n: np.empty(0) for n in names} for _ in range(w.size)]
        self.evaluations = 0

    def add(self, truth: Any, batches: list[tuple[int, np.ndarray]], client: Any) -> None:
        """Evaluate each ``(point, X)`` on the truth (tasks on ``client`` when there is one:
        split so every worker has some) and append them to the point's candidates."""
        batches = [(i, X) for i, X in batches if len(X)]
        per = -(-2 * worker_count(client) // max(1, len(batches))) if client is not None else 1
        chunks = [(i, c) for i, X in batches for c in np.array_split(X, min(per, len(X)))]
        results = run_tasks(_evaluate_task, [(truth, i, c, self.names) for i, c in chunks], client)
        for (i, c), vals in zip(chunks, results, strict=True):
            self.X[i] = np.vstack([self.X[i], c])
            for n in self.names:
                self.V[i][n] = np.r_[self.V[i][n], vals[n]]
            self.evaluations += len(c)

    def feasible_mask(self, i: int) -> np.ndarray:
        V = self.V[i]
        ok = np.isfinite(np.column_stack([V[n] for n in self.names])).all(axis=1)
        for n, (a, b) in self.limits.items():
            if a is not None:
                ok &= V[n] >= a
            if b is not None:
                ok &= V[n] <= b
        return ok

    def choose(self, mu: float) -> list[int]:
        """Each point's candidate minimising ``objective + mu * budget`` within its limits."""
        picks = []
        for i in range(self.w.size):
            ok = self.feasible_mask(i)
            if not ok.any():
                raise OptimisationError(
                    f"dense search: no candidate of point {i} meets the limits",
                    binding=list(self.limits),
                )
            score = self.V[i][self.objective].copy()
            if self.budget is not None and mu > 0:
                score = score + mu * self.V[i][self.budget[0]]
            score[~ok] = np.inf
            picks.append(int(np.argmin(score)))
        return picks

    def used(self, picks: list[int]) -> float:
        if self.budget is None:
            return float("nan")
        name = self.budget[0]
        return float(sum(self.w[i] * self.V[i][name][k] for i, k in enumerate(picks)))

    def solve(self) -> tuple[list[int], float]:
        """The picks meeting the budget and the multiplier (bisection on ``mu``)."""
        picks = self.choose(0.0)
        budget = self.budget
        if budget is None or self.used(picks) <= budget[1]:
            return picks, 0.0
        mu_lo, mu_hi = 0.0, 1e-3
        for _ in range(60):
            if self.used(self.choose(mu_hi)) <= budget[1]:
                break
            mu_lo, mu_hi = mu_hi, mu_hi * 4
        else:
            raise OptimisationError(
                f"dense search: budget {budget[0]} <= {budget[1]:g} not met by any candidate",
                binding=[f"budget {budget[0]}"],
            )
        for _ in range(60):
            mid = 0.5 * (mu_lo + mu_hi)
            if self.used(self.choose(mid)) <= budget[1]:
                mu_hi = mid
            else:
                mu_lo = mid
        return self.choose(mu_hi), mu_hi


def dense_cycle_search(
    truth: Truth,
    weights: Sequence[float],
    lower: Sequence[float],
    upper: Sequence[float],
    *,
    objective: str,
    limits: Mapping[str, tuple[float | None, float | None]] | None = None,
    budget: tuple[str, float] | None = None,
    levels: int = 6,
    refine: int = 2,
    linear: Sequence[Linear] = (),
    report: Sequence[str] = (),
    client: Any = None,
) -> DenseResult:
    """Brute-force the cycle problem on ``truth`` (see the module notes).

    ``report`` names further responses to return at the chosen settings. ``client``: a Dask
    client to evaluate the candidates on (default the run's, :mod:`calibrate.parallel`;
    none: here); ``truth`` is then sent to every worker once, and the result is the same.

    Raises
    ------
    OptimisationError
        A point with no candidate meeting its limits, or a budget no candidate set meets.
    """
    w = np.asarray(weights, dtype=float)
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    d = lo.size
    if levels < 2:
        raise ConfigError(f"levels must be >= 2, got {levels}")
    limits = dict(limits or {})
    names = sorted({objective, *limits, *report, *([budget[0]] if budget else [])})
    client = client if client is not None else active_client()
    truth_arg = share(truth, client)
    grid = np.array(
        list(itertools.product(*[np.linspace(a, b, levels) for a, b in zip(lo, hi, strict=True)]))
    )
    grid = grid[_inside(grid, linear)]
    cands = _Candidates(w, d, objective, limits, budget, names)
    cands.add(truth_arg, [(i, grid) for i in range(w.size)], client)
    picks, mu = cands.solve()
    step = (hi - lo) / (levels - 1)
    offsets = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=d)))
    for _ in range(refine):
        step = step / 2
        around = []
        for i, k in enumerate(picks):
            X = np.unique(np.clip(cands.X[i][k] + offsets * step, lo, hi), axis=0)
            around.append((i, X[_inside(X, linear)]))
        cands.add(truth_arg, around, client)
        picks, mu = cands.solve()
    settings = np.array([cands.X[i][k] for i, k in enumerate(picks)])
    responses = [{n: float(cands.V[i][n][k]) for n in names} for i, k in enumerate(picks)]
    obj = float(sum(w[i] * r[objective] for i, r in enumerate(responses)))
    log.info("dense search: %d evaluations, weighted %s %.6g", cands.evaluations, objective, obj)
    return DenseResult(
        settings=settings,
        responses=responses,
        objective=obj,
        budget_used=cands.used(picks),
        multiplier=mu,
        evaluations=cands.evaluations,
    )


class SteadyStateTruth:
    """Noise-free :func:`plant.steady_state` at a campaign's operating points (memoised).

    The ground truth that the toolkit's optimum is checked against (tests, benchmarks):
    ``truth(i, X)`` evaluates factor settings ``X`` (rows, campaign factor order) at operating
    point ``i`` and returns ``{response: values}`` (NaN where the plant cannot run them);
    ``truth.measure(settings)`` answers like a bench: the settings frame with ``status`` and
    the responses added.

    Parameters
    ----------
    campaign : Campaign
        Supplies the factors, the explicit operating points and the plant model.
    responses : sequence of str
        Responses to return, plant signal names.
    ops : DataFrame, optional
        ``op_id, speed_rpm, torque_nm, weight`` instead of the campaign's explicit points.
    """

    def __init__(self, campaign: Any, responses: Sequence[str], ops: Any = None) -> None:
        import pandas as pd

        self.factors = list(campaign.factors)
        self.responses = list(responses)
        if ops is None:
            ops = pd.DataFrame(
                [
                    {
                        "op_id": i,
                        "speed_rpm": o.speed_rpm,
                        "torque_nm": o.torque_nm,
                        "weight": o.weight,
                    }
                    for i, o in enumerate(campaign.operating_points)
                ]
            )
        self.ops = ops.reset_index(drop=True)
        self.cache: dict[tuple[float, ...], list[float]] = {}
        self.model = campaign.plant.model

    def one(self, speed: float, torque: float, x: Sequence[float]) -> list[float]:
        """Responses at one setting (memoised)."""
        from plant.errors import PlantError
        from plant.models.steady import steady_state

        key = (float(speed), float(torque), *map(float, x))
        if key not in self.cache:
            try:
                out = steady_state(
                    self.model,
                    speed_rpm=key[0],
                    torque_nm=key[1],
                    **dict(zip(self.factors, key[2:], strict=True)),
                )
                self.cache[key] = [out[r] for r in self.responses]
            except PlantError:
                self.cache[key] = [float("nan")] * len(self.responses)
        return self.cache[key]

    def __call__(self, i: int, X: np.ndarray) -> dict[str, np.ndarray]:
        row = self.ops.iloc[i]
        V = np.array([self.one(row.speed_rpm, row.torque_nm, x) for x in X])
        return {r: V[:, k] for k, r in enumerate(self.responses)}

    def measure(self, settings: Any) -> Any:
        """Bench-like measurement of a settings frame (``speed_rpm``, ``torque_nm``, factors)."""
        import pandas as pd

        rows = []
        for r in settings.to_dict("records"):
            v = self.one(r["speed_rpm"], r["torque_nm"], [r[f] for f in self.factors])
            rows.append(
                {
                    **r,
                    "status": "done" if np.isfinite(v).all() else "infeasible",
                    **dict(zip(self.responses, v, strict=True)),
                }
            )
        return pd.DataFrame(rows)
