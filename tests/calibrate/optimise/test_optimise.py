"""Point, Pareto and cycle optimisation on synthetic problems with known optima."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calibrate.optimise import (
    CycleProblem,
    Linear,
    PointProblem,
    neighbour_pairs,
    optimise_cycle,
    optimise_point,
    pareto_front,
)
from plant.errors import OptimisationError


def bowl(cx: float = 0.3, cy: float = 0.6, sd: float = 0.0):
    def predict(X):
        x, y = X[:, 0], X[:, 1]
        s = np.full(len(X), sd)
        return {"fuel_kg_h": ((x - cx) ** 2 + (y - cy) ** 2 + 1.0, s), "nox_g_h": (2.0 + x + y, s)}

    return predict


def test_point_optimum_with_active_constraint():
    p = PointProblem(["a", "b"], [0, 0], [1, 1], bowl(), limits={"nox_g_h": (None, 2.5)})
    r = optimise_point(p)
    # projection of (0.3, 0.6) on a + b = 0.5
    assert r.x["a"] == pytest.approx(0.1, abs=1e-5)
    assert r.x["b"] == pytest.approx(0.4, abs=1e-5)
    assert r.responses["nox_g_h"] == pytest.approx(2.5, abs=1e-6)
    assert "nox_g_h <= 2.5" in r.binding


def test_unconstrained_optimum_and_physical_units():
    p = PointProblem(
        ["a", "b"],
        [-10, 100],
        [10, 300],
        lambda X: {
            "fuel_kg_h": ((X[:, 0] - 3) ** 2 + ((X[:, 1] - 250) / 50) ** 2, np.zeros(len(X)))
        },
    )
    r = optimise_point(p)
    assert r.x["a"] == pytest.approx(3.0, abs=1e-3)
    assert r.x["b"] == pytest.approx(250.0, abs=1e-2)
    assert r.binding == []


def test_margin_sigma_backs_off_the_limit():
    p = PointProblem(
        ["a", "b"], [0, 0], [1, 1], bowl(sd=0.1), limits={"nox_g_h": (None, 2.5)}, margin_sigma=2.0
    )
    r = optimise_point(p)
    # effective limit a + b <= 0.3: projection (0.3,0.6) - t(1,1) with 0.9 - 2t = 0.3
    assert r.x["a"] == pytest.approx(0.0, abs=1e-5)
    assert r.x["b"] == pytest.approx(0.3, abs=1e-5)


def test_linear_boundary_and_lower_limit():
    # boundary a <= 0.2 (like a hull facet) and a lower limit nox >= 2.7
    p = PointProblem(
        ["a", "b"],
        [0, 0],
        [1, 1],
        bowl(),
        limits={"nox_g_h": (2.7, None)},
        linear=[Linear([[1.0, 0.0]], [0.2], "hull")],
    )
    r = optimise_point(p)
    assert r.x["a"] == pytest.approx(0.2, abs=1e-5)
    assert r.x["b"] == pytest.approx(0.6, abs=1e-5)
    assert any(b.startswith("hull") for b in r.binding)


def test_nonlinear_boundary_callable():
    # feasible only inside a disc of radius 0.1 around (0.8, 0.2)
    p = PointProblem(
        ["a", "b"],
        [0, 0],
        [1, 1],
        bowl(),
        boundaries={"disc": lambda X: 0.01 - ((X[:, 0] - 0.8) ** 2 + (X[:, 1] - 0.2) ** 2)},
    )
    r = optimise_point(p, starts=4)
    d = np.array([0.3 - 0.8, 0.6 - 0.2])
    expect = np.array([0.8, 0.2]) + 0.1 * d / np.linalg.norm(d)
    assert [r.x["a"], r.x["b"]] == pytest.approx(expect.tolist(), abs=1e-4)


def test_infeasible_names_binding_constraint():
    p = PointProblem(
        ["a", "b"], [0, 0], [1, 1], bowl(), limits={"nox_g_h": (None, 1.5)}, label="op 3"
    )
    with pytest.raises(OptimisationError) as err:
        optimise_point(p, starts=3)
    assert err.value.binding == ["nox_g_h <= 1.5"]
    assert "op 3" in str(err.value) and "nox_g_h" in str(err.value)


def test_global_fallback_finds_isolated_region():
    # a tiny feasible island far from every SLSQP start; DE must find it
    def island(X):
        return 1e-4 - ((X[:, 0] - 0.93) ** 2 + (X[:, 1] - 0.07) ** 2)

    def predict(X):
        z = np.zeros(len(X))
        return {"fuel_kg_h": (X[:, 0] + X[:, 1], z)}

    # flat (no gradient) away from the island: local starts cannot see it
    p = PointProblem(
        ["a", "b"],
        [0, 0],
        [1, 1],
        predict,
        boundaries={"island": lambda X: np.where(island(X) > -0.01, island(X), -1.0)},
    )
    r = optimise_point(p, starts=1)
    assert r.method == "differential_evolution"
    assert island(np.array([[r.x["a"], r.x["b"]]]))[0] >= -1e-6


def test_pareto_front_is_monotone_and_spans_the_trade_off():
    p = PointProblem(["a", "b"], [0, 0], [1, 1], bowl())
    front = pareto_front(p, "nox_g_h", points=6)
    assert len(front) == 6
    nox = front["nox_g_h"].to_numpy()
    fuel = front["fuel_kg_h"].to_numpy()
    assert nox[0] == pytest.approx(2.0, abs=1e-4)  # min NOx at (0, 0)
    assert nox[-1] == pytest.approx(2.9, abs=1e-4)  # NOx at the fuel optimum
    assert np.all(np.diff(nox) > 0) and np.all(np.diff(fuel) < 1e-9)
    # each point is the analytic epsilon-constrained optimum
    for n, f in zip(nox[1:], fuel[1:], strict=True):
        s = n - 2.0
        t = max(0.0, (0.9 - s) / 2)
        expect = 1 + 2 * t * t if t <= 0.3 else 1 + 0.09 + (s - 0.6) ** 2  # a at its bound
        assert f == pytest.approx(expect, abs=1e-5)


def cycle_points(centres):
    return [
        PointProblem(["a", "b"], [0, 0], [1, 1], bowl(cx=c), label=f"op{i}")
        for i, c in enumerate(centres)
    ]


def test_cycle_budget_binding_matches_analytic_optimum():
    cp = CycleProblem(
        cycle_points([0.2, 0.5, 0.8]),
        [1, 1, 1],
        budget={"nox_g_h": 9.0},
        positions=np.array([[1000, 50], [2000, 50], [3000, 50]]),
    )
    r = optimise_cycle(cp)
    for s, c in zip(r.settings, [0.2, 0.5, 0.8], strict=True):
        assert s["a"] == pytest.approx(c - 0.05, abs=1e-4)
        assert s["b"] == pytest.approx(0.55, abs=1e-4)
    assert r.totals["nox_g_h"] == pytest.approx(9.0, abs=1e-6)
    assert r.binding[0] == "budget nox_g_h <= 9"
    assert r.multiplier > 0


def test_cycle_weights_shift_the_burden():
    # a heavy point keeps its optimum; the light one pays for the budget
    cp = CycleProblem(cycle_points([0.3, 0.3]), [10.0, 1.0], budget={"nox_g_h": 10 * 2.9 + 2.4})
    r = optimise_cycle(cp)
    nox = [x["nox_g_h"] for x in r.responses]
    assert nox[1] < nox[0]
    assert r.budget["nox_g_h"]["used"] <= 31.4 + 1e-6


def test_cycle_smoothness_pulls_neighbours_together():
    base = dict(
        points=cycle_points([0.1, 0.5, 0.9]),
        weights=[1, 1, 1],
        budget={"nox_g_h": 9.0},
        positions=np.array([[1, 1], [2, 1], [3, 1.0]]),
    )
    free = optimise_cycle(CycleProblem(**base))
    smooth = optimise_cycle(CycleProblem(**base, smoothness=1.0))
    spread = lambda r: np.ptp([s["a"] for s in r.settings])  # noqa: E731
    assert spread(smooth) < 0.8 * spread(free)
    assert smooth.objective > free.objective
    assert smooth.smoothness_penalty > 0
    assert smooth.totals["nox_g_h"] <= 9.0 + 1e-6


def test_cycle_inactive_budget_gives_point_optima():
    cp = CycleProblem(cycle_points([0.2, 0.4]), [1, 1], budget={"nox_g_h": 100.0})
    r = optimise_cycle(cp)
    assert r.multiplier == 0.0
    assert r.settings[0]["a"] == pytest.approx(0.2, abs=1e-4)
    assert not any(b.startswith("budget") for b in r.binding)


def test_cycle_unreachable_budget_is_named():
    cp = CycleProblem(cycle_points([0.2, 0.4]), [1, 1], budget={"nox_g_h": 3.0})
    with pytest.raises(OptimisationError, match="least achievable") as err:
        optimise_cycle(cp)
    assert err.value.binding == ["budget nox_g_h"]


def test_cycle_per_point_limit_enforced():
    pts = cycle_points([0.3, 0.3])
    pts[1] = dataclasses.replace(pts[1], limits={"nox_g_h": (None, 2.4)})
    r = optimise_cycle(CycleProblem(pts, [1, 1]))
    assert r.responses[1]["nox_g_h"] <= 2.4 + 1e-6
    assert r.responses[0]["nox_g_h"] == pytest.approx(2.9, abs=1e-4)


def test_neighbour_pairs_grid():
    P = np.array([[1000, 50], [2000, 50], [1000, 150], [2000, 150]], dtype=float)
    edges = neighbour_pairs(P)
    assert (0, 1) in edges and (0, 2) in edges and len(edges) == 5
    line = neighbour_pairs(np.array([[1, 0], [3, 0], [2, 0.0]]))
    assert line == [(0, 2), (1, 2)]


def test_dense_search_matches_analytic_cycle_optimum():
    from calibrate.optimise.dense import dense_cycle_search

    centres = [0.2, 0.5, 0.8]

    def truth(i, X):
        x, y = X[:, 0], X[:, 1]
        return {"fuel_kg_h": (x - centres[i]) ** 2 + (y - 0.6) ** 2 + 1.0, "nox_g_h": 2.0 + x + y}

    r = dense_cycle_search(
        truth,
        [1, 1, 1],
        [0, 0],
        [1, 1],
        objective="fuel_kg_h",
        budget=("nox_g_h", 9.0),
        levels=11,
        refine=3,
    )
    assert r.budget_used <= 9.0
    # analytic optimum 3.015 (see test_cycle_budget_binding_matches_analytic_optimum)
    assert 3.015 - 1e-9 <= r.objective <= 3.015 + 0.01
    assert r.multiplier > 0
    with pytest.raises(OptimisationError, match="budget"):
        dense_cycle_search(
            truth,
            [1, 1, 1],
            [0, 0],
            [1, 1],
            objective="fuel_kg_h",
            budget=("nox_g_h", 5.0),
            levels=3,
            refine=0,
        )
    lim = dense_cycle_search(
        truth,
        [1, 1, 1],
        [0, 0],
        [1, 1],
        objective="fuel_kg_h",
        limits={"nox_g_h": (None, 2.5)},
        levels=11,
        refine=1,
        linear=[Linear([[1.0, 0.0]], [0.15])],
    )
    assert all(x[0] <= 0.15 + 1e-12 for x in lim.settings)
    assert all(v["nox_g_h"] <= 2.5 for v in lim.responses)
