"""Ground truth on the plant: the toolkit's cycle optimum vs a dense search on steady_state.

For the reference campaign (8 weighted operating points x 30-point local LHS over soi, rail,
EGR and VGT) the plan points are measured noise-free with ``plant.steady_state``, models are
fitted and the weighted cycle optimised (NOx budget, per-point soot / exhaust temperature /
peak pressure limits), with validation rounds as on a real bench (each round's optimum is
measured; if it violates a limit or the budget the measurements are added to the data, the
violated constraints backed off and the models refitted, up to four rounds). The chosen
settings, evaluated with ``steady_state``, must come within 1 % of the weighted fuel of a
dense grid search's optimum on ``steady_state`` itself at the same NOx budget, with no limit
violated.

The budget is placed halfway between the least weighted NOx the limits allow and the weighted
NOx of the unconstrained fuel optimum (both from the dense search), so it binds whatever the
plant's exact calibration. The dense reference is built once per test session.
"""

from __future__ import annotations

import tomllib

import pytest

from calibrate import campaign as cmp
from calibrate.optimise.campaign import optimise_with_validation
from calibrate.optimise.dense import SteadyStateTruth, dense_cycle_search
from calibrate.optimise.point import Linear
from calibrate.planning import plan_from_campaign

pytestmark = pytest.mark.slow

RESPONSES = ["fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c", "pcp_bar"]
LIMITS = {"soot_g_h": 20.0, "t_exh_c": 750.0, "pcp_bar": 150.0}
BUDGET_FRACTION = 0.5
VALIDATION_ROUNDS = 4


def Truth(campaign: cmp.Campaign) -> SteadyStateTruth:
    """Noise-free steady_state at the reference campaign's operating points (memoised)."""
    return SteadyStateTruth(campaign, RESPONSES)


@pytest.fixture(scope="session")
def reference():
    """The reference campaign, its truth and the dense-search optimum (built once)."""
    data = tomllib.loads(cmp.example_path("reference").read_text())
    base = cmp.Campaign.model_validate(data)
    truth = Truth(base)
    factors = truth.factors
    lo = [base.factors[f].low for f in factors]
    hi = [base.factors[f].high for f in factors]
    linear = []
    for c in base.constraints:
        if c.kind == "linear":
            a = [c.coefficients.get(f, 0.0) for f in factors]
            if c.upper is not None:
                linear.append(Linear([a], [c.upper], c.name or "linear"))
            if c.lower is not None:
                linear.append(Linear([[-v for v in a]], [-c.lower], c.name or "linear"))
    w = truth.ops["weight"].to_numpy()
    limits = {k: (None, v) for k, v in LIMITS.items()}
    common = dict(limits=limits, levels=6, linear=linear)
    fuel_only = dense_cycle_search(
        truth, w, lo, hi, objective="fuel_kg_h", refine=1, report=["nox_g_h"], **common
    )
    nox_hi = sum(wi * r["nox_g_h"] for wi, r in zip(w, fuel_only.responses, strict=True))
    nox_min = dense_cycle_search(truth, w, lo, hi, objective="nox_g_h", refine=1, **common)
    budget = nox_min.objective + BUDGET_FRACTION * (nox_hi - nox_min.objective)
    dense = dense_cycle_search(
        truth, w, lo, hi, objective="fuel_kg_h", refine=2, budget=("nox_g_h", budget), **common
    )
    data = dict(data)
    data["responses"] = {"signals": RESPONSES, "transform": {"nox_g_h": "log", "soot_g_h": "log"}}
    data["model"] = {"type": "gp", "scope": "local"}
    data["optimisation"] = {
        "objective": "fuel_kg_h",
        "constraints": {k: {"max": v} for k, v in LIMITS.items()},
        "budget": {"nox_g_h": budget},
        "starts": 4,
        "smoothness": 0.0,
    }
    campaign = cmp.Campaign.model_validate(data)
    return {"campaign": campaign, "truth": truth, "dense": dense, "budget": budget, "weights": w}


def test_dense_reference_is_feasible_and_binding(reference):
    dense, budget = reference["dense"], reference["budget"]
    assert dense.budget_used <= budget
    for r in dense.responses:
        for k, v in LIMITS.items():
            assert r[k] <= v
    assert dense.multiplier > 0  # the budget binds


def test_toolkit_cycle_optimum_within_1pct_of_dense_search(reference, record_property):
    camp, truth, dense = reference["campaign"], reference["truth"], reference["dense"]
    budget, w = reference["budget"], reference["weights"]
    plan = plan_from_campaign(camp)
    measured = truth.measure(plan.points)
    assert (measured["status"] == "done").sum() >= 0.9 * len(measured)
    opt, data, history = optimise_with_validation(
        measured,
        camp,
        truth.measure,
        rounds=VALIDATION_ROUNDS,
        maps=False,
        operating_points=truth.ops,
    )
    factors = truth.factors
    settings = opt.settings[factors].to_numpy()
    true = [truth(i, settings[i : i + 1]) for i in range(len(w))]
    fuel = float(sum(wi * t["fuel_kg_h"][0] for wi, t in zip(w, true, strict=True)))
    nox = float(sum(wi * t["nox_g_h"][0] for wi, t in zip(w, true, strict=True)))
    gap = 100.0 * (fuel / dense.objective - 1.0)
    record_property("ground_truth_gap_pct", gap)
    record_property("points_used", history[-1].points_used)
    assert len(history) <= VALIDATION_ROUNDS + 1
    assert history[-1].points_used == len(plan.points) + (len(history) - 1) * len(w)
    assert len(data) == history[-1].points_used
    assert history[-1].validated, history[-1].violations
    # the settings respect the factor bounds and the campaign's linear constraint
    for f in factors:
        assert (opt.settings[f] >= camp.factors[f].low - 1e-9).all()
        assert (opt.settings[f] <= camp.factors[f].high + 1e-9).all()
    assert (opt.settings["egr_pct"] + 0.6 * opt.settings["vgt_pct"] <= 95.0 + 1e-6).all()
    # no limit violated on the truth, budget met on the truth
    for i, t in enumerate(true):
        for k, v in LIMITS.items():
            assert t[k][0] <= v, f"op {i}: {k} = {t[k][0]:.4g} > {v}"
    assert nox <= budget, f"weighted NOx {nox:.4g} exceeds the budget {budget:.4g}"
    # and within 1 % of the dense search's weighted fuel
    assert gap <= 1.0, (
        f"toolkit weighted fuel {fuel:.5g} is {gap:.2f} % above the dense "
        f"optimum {dense.objective:.5g}"
    )
