"""Staged DoE: augmentation keeps old points and adds only feasible new ones."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from plans.augment import augment
from plans.constraints import feasible
from plans.generate import DesignSpec, make_plan
from plans.metrics import quality
from plans.optimal import min_distance
from plant.errors import ConfigError, PlanError


@pytest.fixture
def plan(factors, constraints, ops):
    return make_plan(
        factors,
        DesignSpec(points=16, candidates=2000),
        operating_points=ops,
        constraints=constraints,
        seed=2,
    )


def _cols(p):
    return p.points.set_index("point_id").sort_index()


@pytest.mark.parametrize("method", ["maximin", "d_optimal"])
def test_augmentation_keeps_old_points_and_adds_feasible_ones(plan, constraints, method):
    new = augment(plan, 6, method=method, candidates=2000, seed=1)
    old, now = _cols(plan), _cols(new)
    pd.testing.assert_frame_equal(now.loc[old.index], old)  # unchanged, incl. order & stage
    added = now.drop(index=old.index)
    assert len(added) == 6 * 3
    assert (added["stage"] == 1).all()
    assert added.index.min() == old.index.max() + 1
    assert added["order"].min() > old["order"].max()
    assert feasible(added, constraints).all()
    for f in plan.factors:
        assert added[f.name].between(f.low, f.high).all()
    assert (added["rail_bar"] % 50 == 0).all()
    assert [s["stage"] for s in new.meta["stages"]] == [0, 1]
    # a second stage continues the numbering
    again = augment(new, 2, method=method, candidates=2000, seed=2)
    assert set(again.points["stage"]) == {0, 1, 2}


def test_maximin_augmentation_fills_space(plan):
    new = augment(plan, 8, candidates=2000, seed=3)
    space = plan.space
    for o in plan.operating_points["op_id"]:
        old = space.to_coded(plan.points[plan.points["op_id"] == o])
        added = space.to_coded(new.points[(new.points["op_id"] == o) & (new.points["stage"] == 1)])
        d = np.sqrt(((added[:, None, :] - old[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
        # every new point is at least as far from the old design as its own spacing
        rng = np.random.default_rng(int(o))
        rand = rng.uniform(-1, 1, size=(200, 4))
        d_rand = np.sqrt(((rand[:, None, :] - old[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
        assert d.min() > np.median(d_rand)
        assert min_distance(added) > 0


def test_d_optimal_augmentation_beats_random_augmentation(plan):
    new = augment(plan, 10, method="d_optimal", candidates=2000, seed=4)
    o = 0
    space = plan.space
    both = space.to_coded(new.points[new.points["op_id"] == o])
    d_aug = quality(both, order=2)["d_efficiency"]
    old = space.to_coded(plan.points[plan.points["op_id"] == o])
    rng = np.random.default_rng(0)
    rand = [
        quality(np.vstack([old, rng.uniform(-1, 1, (10, 4))]), order=2)["d_efficiency"]
        for _ in range(10)
    ]
    assert d_aug > max(rand)


def test_infeasible_region_and_feasibility_model_respected(plan):
    pts = plan.points
    # mark the high-EGR half of operating point 0 as infeasible (measured so)
    bad_ids = pts[(pts["op_id"] == 0) & (pts["egr_pct"] > 30)]["point_id"].tolist()
    assert bad_ids
    new = augment(plan, 6, infeasible=bad_ids, candidates=2000, seed=5)
    added0 = new.points[(new.points["stage"] == 1) & (new.points["op_id"] == 0)]
    space = plan.space
    ex = space.to_coded(pts[pts["op_id"] == 0])
    is_bad = pts[pts["op_id"] == 0]["point_id"].isin(bad_ids).to_numpy()
    for x in space.to_coded(added0):
        nearest = np.argmin(((ex - x) ** 2).sum(axis=1))
        assert not is_bad[nearest]
    # a learned feasibility model: only late injection is feasible
    model_new = augment(
        plan, 5, feasibility=lambda X: X["soi_deg"].to_numpy() < 3.0, candidates=2000, seed=6
    )
    assert (model_new.points[model_new.points["stage"] == 1]["soi_deg"] < 3.0).all()


def test_infeasible_points_as_dataframe(plan):
    bad = pd.DataFrame(
        {"soi_deg": [10.0], "rail_bar": [1900.0], "egr_pct": [60.0], "vgt_pct": [25.0]}
    )
    new = augment(plan, 4, infeasible=bad, candidates=2000, seed=7)
    added = new.points[new.points["stage"] == 1]
    assert len(added) == 12
    space = plan.space
    b = space.to_coded(bad)[0]
    for o, grp in added.groupby("op_id"):
        ex = space.to_coded(plan.points[plan.points["op_id"] == o])
        for x in space.to_coded(grp):
            assert ((ex - x) ** 2).sum(axis=1).min() < ((b - x) ** 2).sum()
    # without the infeasible point, augmentation does go next to it
    free = augment(plan, 4, candidates=2000, seed=7).points
    near = [
        ((space.to_coded(g) - b) ** 2).sum(axis=1).min()
        for _, g in free[free["stage"] == 1].groupby("op_id")
    ]
    far = [((space.to_coded(g) - b) ** 2).sum(axis=1).min() for _, g in added.groupby("op_id")]
    assert min(far) > min(near)


def test_augmentation_bad_input(plan):
    with pytest.raises(ConfigError, match="method 'sobol' unknown"):
        augment(plan, 3, method="sobol")
    with pytest.raises(ConfigError, match="positive integer"):
        augment(plan, 0)
    with pytest.raises(ConfigError, match="not in the plan"):
        augment(plan, 3, infeasible=[99999])
    with pytest.raises(PlanError, match="'feasibility model' leave the design region empty"):
        augment(plan, 3, feasibility=lambda X: np.zeros(len(X), dtype=bool))


def test_global_plan_augmentation(factors, constraints, ops):
    plan = make_plan(
        factors,
        DesignSpec(points=30, scope="global", candidates=1500),
        operating_points=ops,
        constraints=constraints,
        seed=1,
    )
    new = augment(plan, 8, candidates=1500, seed=2)
    added = new.points[new.points["stage"] == 1]
    assert len(added) == 8  # in total for a global plan
    assert added["speed_rpm"].between(ops["speed_rpm"].min(), ops["speed_rpm"].max()).all()
    assert feasible(added, constraints).all()
    assert set(added["op_id"]) <= set(ops["op_id"])


def test_augment_selected_operating_points_only(plan):
    new = augment(plan, 4, ops=[2], candidates=1000, seed=3)
    added = new.points[new.points["stage"] == 1]
    assert len(added) == 4 and set(added["op_id"]) == {2}
    with pytest.raises(ConfigError, match=r"not in the plan: \[9\]"):
        augment(plan, 4, ops=[9])
