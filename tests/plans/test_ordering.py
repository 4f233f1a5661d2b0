"""Run order: by operating point, then a short tour (nearest neighbour + 2-opt)."""

from __future__ import annotations

import numpy as np
import pytest

from plans.generate import DesignSpec, make_plan
from plans.ordering import path_length, tour


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tour_is_a_permutation_and_shorter(seed):
    x = np.random.default_rng(seed).uniform(-1, 1, (40, 4))
    p = tour(x)
    assert sorted(p.tolist()) == list(range(40))
    assert path_length(x, p) < 0.6 * path_length(x)


def test_two_opt_removes_crossings():
    # points on a circle: the optimal open path walks round it
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    x = np.column_stack([np.cos(a), np.sin(a)])
    rng = np.random.default_rng(0)
    perm = rng.permutation(24)
    p = tour(x[perm], start=0)
    chord = 2 * np.sin(np.pi / 24)
    assert path_length(x[perm], p) == pytest.approx(23 * chord, rel=1e-9)


def test_plan_order_groups_operating_points_and_shortens_the_tour(factors, ops):
    plan = make_plan(factors, DesignSpec(points=30, candidates=2000), operating_points=ops, seed=1)
    pts = plan.points  # sorted by run order
    runs = (pts["op_id"] != pts["op_id"].shift()).sum()
    assert runs == len(ops)  # each operating point visited once
    coded = plan.coded()
    by_id = np.argsort(pts["point_id"].to_numpy())
    for o in ops["op_id"]:
        m = (pts["op_id"] == o).to_numpy()
        ordered = path_length(coded[m])
        gen_order = path_length(coded[by_id][m[by_id]])
        assert ordered < 0.7 * gen_order
