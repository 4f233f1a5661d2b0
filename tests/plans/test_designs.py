"""Designs: every type inside bounds and constraints, seeded, and better than the baselines."""

from __future__ import annotations

import numpy as np
import pyDOE3
import pytest

from plans.constraints import LinearConstraint, feasible
from plans.designs import DESIGN_TYPES, Region, make_design
from plans.factors import Factor, FactorSpace
from plans.generate import DesignSpec, make_plan
from plans.metrics import quality
from plans.optimal import min_distance, model_matrix, model_terms
from plant.errors import ConfigError, PlanError

ORDER = {"plackett_burman": 1, "fractional_factorial": 1}


def _spec(t: str, **kw) -> DesignSpec:
    return DesignSpec(
        type=t, points=kw.pop("points", 20), model_order=ORDER.get(t, 2), candidates=2000, **kw
    )


GLOBAL_SUBSET = ("lhs_maximin", "d_optimal", "ccf", "sobol", "box_behnken")


@pytest.mark.parametrize(
    "design_type, scope",
    [(t, "local") for t in DESIGN_TYPES] + [(t, "global") for t in GLOBAL_SUBSET],
)
def test_every_point_inside_bounds_and_constraints(design_type, scope, factors, constraints, ops):
    points = 30 if scope == "global" else 20
    plan = make_plan(
        factors,
        _spec(design_type, points=points, scope=scope),
        operating_points=ops,
        constraints=constraints,
        seed=5,
    )
    pts = plan.points
    for f in factors:
        assert pts[f.name].between(f.low, f.high).all(), f.name
    assert (pts["rail_bar"] % 50 == 0).all()  # discrete factor snapped
    assert feasible(pts, constraints).all()
    assert pts["point_id"].is_unique
    assert sorted(pts["order"]) == list(range(len(pts)))
    assert (pts["stage"] == 0).all()
    if scope == "local":
        assert set(pts["op_id"]) == set(ops["op_id"])
        for _, op in ops.iterrows():
            sub = pts[pts["op_id"] == op["op_id"]]
            assert (sub["speed_rpm"] == op["speed_rpm"]).all()
    q = plan.meta["quality"]["summary"]
    assert q["n_points"] == len(pts)
    for key in ("d_efficiency", "min_distance", "cl2_discrepancy", "points_per_parameter"):
        assert key in q


@pytest.mark.parametrize(
    "design_type",
    ["lhs", "lhs_maximin", "sobol", "halton", "random", "d_optimal", "i_optimal", "full_factorial"],
)
def test_seeded_reproducibility(design_type, factors, constraints, ops):
    a = make_plan(
        factors, _spec(design_type), operating_points=ops, constraints=constraints, seed=11
    )
    b = make_plan(
        factors, _spec(design_type), operating_points=ops, constraints=constraints, seed=11
    )
    assert a.points.equals(b.points)
    if design_type in ("lhs", "lhs_maximin", "sobol", "halton", "random"):
        c = make_plan(
            factors, _spec(design_type), operating_points=ops, constraints=constraints, seed=12
        )
        assert not np.allclose(
            a.points[a.factor_names].to_numpy(), c.points[c.factor_names].to_numpy()
        )


def _box(k=4):
    return FactorSpace([Factor(f"x{i}", 0.0, 1.0) for i in range(k)])


def test_d_optimal_beats_random_selection():
    space = _box()
    cons = [LinearConstraint({"x0": 1.0, "x1": 1.0}, upper=1.5)]
    region = Region(space, cons)
    rng = np.random.default_rng(0)
    cand = region.candidates(3000, rng)
    d_opt = make_design(region, "d_optimal", 25, order=2, candidates=3000, seed=1).coded
    d_eff = quality(d_opt, order=2)["d_efficiency"]
    rand = [
        quality(cand[rng.choice(len(cand), 25, replace=False)], order=2)["d_efficiency"]
        for _ in range(20)
    ]
    assert d_eff > max(rand)
    assert d_eff > 2 * np.median(rand)


def test_i_optimal_beats_random_on_average_variance():
    space = _box(3)
    region = Region(space)
    cand = region.candidates(2000, np.random.default_rng(0))
    terms = model_terms(3, 2)
    fc = model_matrix(cand, terms)
    w = fc.T @ fc / len(fc)

    def avg_var(x):
        f = model_matrix(x, terms)
        return float(np.trace(np.linalg.solve(f.T @ f, w)))

    i_opt = make_design(region, "i_optimal", 16, order=2, candidates=2000, seed=2).coded
    rng = np.random.default_rng(3)
    rand = [avg_var(cand[rng.choice(len(cand), 16, replace=False)]) for _ in range(20)]
    assert avg_var(i_opt) < min(rand)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_maximin_lhs_beats_plain_lhs(seed):
    region = Region(_box())
    mm = make_design(region, "lhs_maximin", 30, order=1, seed=seed).coded
    plain = make_design(region, "lhs", 30, order=1, seed=seed).coded
    assert min_distance(mm) > 1.3 * min_distance(plain)
    # still a Latin hypercube: one point per stratum in every column
    u = (mm + 1) / 2
    for j in range(4):
        assert len(np.unique(np.floor(u[:, j] * 30).clip(0, 29))) == 30


def test_maximin_beats_plain_under_constraints(factors, constraints):
    region = Region(FactorSpace(factors), constraints, {"speed_rpm": 2000, "torque_nm": 100})
    mm = make_design(region, "lhs_maximin", 30, order=1, candidates=3000, seed=4).coded
    plain = make_design(region, "lhs", 30, order=1, seed=4).coded
    assert region.feasible(mm).all() and region.feasible(plain).all()
    assert min_distance(mm) > min_distance(plain)


def test_empty_region_names_the_constraints(factors, ops):
    cons = [
        LinearConstraint({"soi_deg": 1.0}, upper=20.0, name="loose"),
        LinearConstraint({"egr_pct": 1.0}, lower=50.0, name="egr_high"),
        LinearConstraint({"egr_pct": 1.0, "vgt_pct": 1.0}, upper=70.0, name="egr_vgt"),
    ]
    with pytest.raises(PlanError, match="'egr_high'; 'egr_vgt'") as ei:
        make_plan(factors, _spec("lhs_maximin"), operating_points=ops, constraints=cons)
    assert "loose" not in str(ei.value)


def test_too_few_points_states_the_minimum(factors, ops):
    with pytest.raises(PlanError, match="at least 15 points"):
        make_plan(factors, DesignSpec(type="d_optimal", points=10), operating_points=ops)
    with pytest.raises(PlanError, match="at least 35 points"):
        make_plan(factors, DesignSpec(type="lhs", points=30, model_order=3), operating_points=ops)
    with pytest.raises(PlanError, match="at least 15 points"):
        make_plan(factors, DesignSpec(type="plackett_burman"), operating_points=ops)


def test_bad_design_input(factors, ops):
    with pytest.raises(ConfigError, match="unknown design 'latin'"):
        DesignSpec(type="latin")
    with pytest.raises(ConfigError, match="not understood by 'sobol'"):
        DesignSpec(type="sobol", options={"levels": 3})
    with pytest.raises(ConfigError, match="unknown factor 'rpm'"):
        make_plan(
            factors,
            DesignSpec(),
            operating_points=ops,
            constraints=[LinearConstraint({"rpm": 1.0}, upper=1.0)],
        )
    with pytest.raises(ConfigError, match="no operating points"):
        make_plan(factors, DesignSpec())


def test_classical_designs_match_pydoe3_when_unconstrained():
    space = _box(3)
    region = Region(space)
    ff = make_design(region, "full_factorial", 0, order=1, options={"levels": 2}).coded
    np.testing.assert_allclose(ff, 2 * pyDOE3.fullfact([2, 2, 2]) - 1)
    bb = make_design(region, "box_behnken", 0, order=2).coded
    assert len(bb) == len(pyDOE3.bbdesign(3, center=1))
    frac = make_design(
        _region4(), "fractional_factorial", 0, order=1, options={"resolution": 4}
    ).coded
    assert frac.shape == (8, 4)
    assert np.allclose(frac[:, 3], frac[:, 0] * frac[:, 1] * frac[:, 2])  # D = ABC
    for t, levels in (("ccf", {-1.0, 0.0, 1.0}), ("cci", None)):
        x = make_design(_region4(), t, 0, order=2).coded
        assert np.abs(x).max() <= 1.0 + 1e-12
        if levels:
            assert set(np.round(x.ravel(), 9)) == levels


def _region4():
    return Region(_box(4))


def test_center_points_repeat_the_feasible_centre(factors, ops):
    cons = [LinearConstraint({"egr_pct": 1.0}, lower=35.0, name="egr_min")]  # centre cut off
    plan = make_plan(
        factors,
        DesignSpec(type="sobol", points=20, center_points=3, candidates=2000),
        operating_points=ops,
        constraints=cons,
        seed=0,
    )
    sub = plan.points[plan.points["op_id"] == 0]
    dup = sub[plan.factor_names].round(9).duplicated(keep=False)
    assert dup.sum() == 3
    assert (sub.loc[dup, "egr_pct"] >= 35.0).all()
    assert plan.meta["quality"]["per_op"][0]["replicates"] == 2


def test_infeasible_classical_points_are_replaced(factors, ops):
    cons = [LinearConstraint({"egr_pct": 1.0, "vgt_pct": 0.6}, upper=95.0)]
    plan = make_plan(
        factors,
        DesignSpec(type="full_factorial", options={"levels": 2}, model_order=1, candidates=2000),
        operating_points=ops,
        constraints=cons,
    )
    assert len(plan.points) == 3 * 16
    assert feasible(plan.points, cons).all()
    # the egr=60 & vgt=90 corners (4 of 16) at each of the 3 operating points
    assert plan.meta["notes"]["replaced_infeasible"] == 12


def test_global_design_inside_a_full_load_curve(factors):
    """Global scope: torque between 0 and a full-load curve over speed (table constraint)."""
    from plans.constraints import TableConstraint
    from plans.operating import explicit_points

    ops = explicit_points(
        [
            {"speed_rpm": s, "torque_nm": t}
            for s, t in ((1000, 20), (1000, 250), (3500, 20), (3500, 300))
        ]
    )
    full_load = TableConstraint(
        "torque_nm",
        "speed_rpm",
        [1000, 1750, 2500, 3500],
        high=[180, 320, 320, 240],
        name="full_load",
    )
    for t in ("lhs_maximin", "d_optimal", "sobol"):
        plan = make_plan(
            factors,
            DesignSpec(type=t, points=40, scope="global", candidates=2000),
            operating_points=ops,
            constraints=[full_load],
            seed=3,
        )
        pts = plan.points
        assert full_load.satisfied(pts).all()
        assert pts["speed_rpm"].between(1000, 3500).all()
        assert pts["torque_nm"].nunique() > (2 if t == "d_optimal" else 20)
        # the corner (1000 rpm, 250 Nm) is above full load: nothing goes there
        assert not ((pts["speed_rpm"] < 1100) & (pts["torque_nm"] > 200)).any()


def test_discrete_levels_factor_in_every_family(ops):
    fs = [
        Factor("soi_deg", -2.0, 10.0),
        Factor("egr_pct", 0.0, 60.0, levels=(0, 20, 40, 60)),
        Factor("vgt_pct", 25.0, 90.0),
    ]
    for t in ("full_factorial", "box_behnken", "ccf", "lhs_maximin", "d_optimal", "halton"):
        plan = make_plan(
            fs, DesignSpec(type=t, points=20, candidates=1000), operating_points=ops, seed=1
        )
        assert set(plan.points["egr_pct"]) <= {0.0, 20.0, 40.0, 60.0}, t
    ff = make_plan(
        fs,
        DesignSpec(type="full_factorial", options={"levels": {"egr_pct": 4}}),
        operating_points=ops.head(1),
    )
    assert sorted(set(ff.points["egr_pct"])) == [0.0, 20.0, 40.0, 60.0]
    assert len(ff.points) == 3 * 4 * 3


def test_table_constraint_between_two_factors(factors, ops):
    from plans.constraints import TableConstraint

    tc = TableConstraint("vgt_pct", "egr_pct", [0, 60], low=[25, 25], high=[90, 50])
    plan = make_plan(
        factors,
        DesignSpec(type="d_optimal", points=20, candidates=2000),
        operating_points=ops,
        constraints=[tc],
        seed=0,
    )
    assert tc.satisfied(plan.points).all()
    # the optimal design uses the constraint boundary (the repaired grid points)
    hi = np.interp(plan.points["egr_pct"], [0, 60], [90, 50])
    assert np.isclose(plan.points["vgt_pct"], hi, atol=1e-6).sum() >= 3


@pytest.mark.parametrize(
    "design_type, options, match",
    [
        ("d_optimal", {"starts": "two"}, "starts must be an integer"),
        ("i_optimal", {"replicates": "no"}, "replicates must be true or false"),
        ("lhs_maximin", {"iterations": -1}, "iterations must be an integer"),
        ("fractional_factorial", {"resolution": 2}, "resolution must be an integer >= 3"),
        ("fractional_factorial", {"generators": "a b"}, "2 words for 4 factors"),
        ("full_factorial", {"levels": 1}, "needs an integer >= 2"),
        ("ccd", {"face": "round"}, "is not one of circumscribed"),
        ("ccd", {"alpha": 2}, "is not one of orthogonal"),
    ],
)
def test_bad_design_options(design_type, options, match):
    with pytest.raises(ConfigError, match=match):
        make_design(_region4(), design_type, 20, order=1, candidates=200, options=options)


def test_d_optimal_without_replicates_has_distinct_points():
    x = make_design(
        _region4(), "d_optimal", 30, order=2, candidates=1500, options={"replicates": False}, seed=0
    ).coded
    assert len(np.unique(np.round(x, 9), axis=0)) == 30
