"""Ground truth on the plant: the toolkit's maps vs a dense search on steady_state.

The reference campaign on *other* operating points than the cycle clusters it is tuned on (8
hand-picked weighted points, up to 3000 rpm / 250 Nm), without its trust region so that the
dense search and the toolkit search the same box: the plan points are measured noise-free with
``plant.steady_state``, models are fitted and the weighted cycle optimised (NOx budget,
per-point soot / exhaust temperature / peak pressure limits), with the validation rounds of
``calibrate run`` (each round's optimum is measured; if it violates a limit or the budget the
measurements are added, the violated constraints backed off and the models refitted). The maps
are then filled as ``calibrate run`` fills them and read back at the operating points as the
ECU reads them (bilinear). Those map settings, evaluated with ``steady_state``, must violate
no limit and come within 0.5 % of the weighted fuel of a dense grid search on
``steady_state`` itself at the same weighted NOx.

The budget is placed halfway between the least weighted NOx the limits allow and the weighted
NOx of the unconstrained fuel optimum (both from the dense search), so it binds whatever the
plant's exact calibration. The dense reference is built once per test session.
"""

from __future__ import annotations

import tomllib

import pandas as pd
import pytest

from calibrate import campaign as cmp
from calibrate import cyclecal, startcal
from calibrate.optimise.campaign import optimise_with_validation
from calibrate.optimise.dense import SteadyStateTruth, dense_cycle_search
from calibrate.optimise.point import Linear
from calibrate.planning import plan_from_campaign

pytestmark = pytest.mark.slow

RESPONSES = ["fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c", "pcp_bar"]
LIMITS = {"soot_g_h": 20.0, "t_exh_c": 750.0, "pcp_bar": 150.0}
BUDGET_FRACTION = 0.5
VALIDATION_ROUNDS = 4


#: other operating points than the WLTC clusters the reference campaign is tuned on
OTHER_POINTS = [
    {"speed_rpm": 1250.0, "torque_nm": 30.0, "weight": 0.18},
    {"speed_rpm": 1250.0, "torque_nm": 110.0, "weight": 0.14},
    {"speed_rpm": 1750.0, "torque_nm": 60.0, "weight": 0.16},
    {"speed_rpm": 1750.0, "torque_nm": 180.0, "weight": 0.12},
    {"speed_rpm": 2250.0, "torque_nm": 100.0, "weight": 0.14},
    {"speed_rpm": 2250.0, "torque_nm": 250.0, "weight": 0.08},
    {"speed_rpm": 3000.0, "torque_nm": 90.0, "weight": 0.10},
    {"speed_rpm": 3000.0, "torque_nm": 200.0, "weight": 0.08},
]
GAP_PCT = 0.5


def Truth(campaign: cmp.Campaign) -> SteadyStateTruth:
    """Noise-free steady_state at the campaign's operating points (memoised)."""
    return SteadyStateTruth(campaign, RESPONSES)


def _reference_on_other_points() -> dict:
    data = tomllib.loads(cmp.example_path("reference").read_text())
    for key in ("operating_cycle", "targets"):
        data.pop(key, None)
    data["design"] = {
        k: v for k, v in data["design"].items() if k not in ("trust_region", "start_point")
    }
    data["operating_points"] = OTHER_POINTS
    return data


@pytest.fixture(scope="session")
def reference():
    """The reference campaign on other points, its truth and the dense optimum (built once)."""
    data = _reference_on_other_points()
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
    return {
        "campaign": campaign,
        "truth": truth,
        "dense": dense,
        "budget": budget,
        "weights": w,
        "search": (lo, hi, common),
    }


def test_dense_reference_is_feasible_and_binding(reference):
    dense, budget = reference["dense"], reference["budget"]
    assert dense.budget_used <= budget
    for r in dense.responses:
        for k, v in LIMITS.items():
            assert r[k] <= v
    assert dense.multiplier > 0  # the budget binds


def _map_settings(camp: cmp.Campaign, settings: pd.DataFrame) -> pd.DataFrame:
    """The filled maps read back at the operating points, as the ECU reads them."""
    from plant.executive import Plant

    fills = cyclecal.fill_cycle_maps(camp, settings)
    ecu = Plant(model=camp.plant.model, calibration=cyclecal._calibration(fills, camp)).calibration
    rows = []
    for r in settings.itertuples(index=False):
        row = {"op_id": r.op_id, "speed_rpm": r.speed_rpm, "torque_nm": r.torque_nm}
        for f in camp.factors:
            row[f] = float(getattr(ecu, startcal.FACTOR_LABELS[f])(r.speed_rpm, r.torque_nm))
        rows.append(row)
    return pd.DataFrame(rows)


def test_toolkit_maps_within_half_a_percent_of_dense_search(reference, record_property):
    camp, truth = reference["campaign"], reference["truth"]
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
    assert len(history) <= VALIDATION_ROUNDS + 1
    done = int((measured["status"] == "done").sum())  # the wide factor box has a few infeasible
    assert history[-1].points_used == done + (len(history) - 1) * len(w)
    assert len(data) == len(plan.points) + (len(history) - 1) * len(w)
    assert history[-1].validated, history[-1].violations
    # the settings respect the factor bounds and the campaign's linear constraint
    for f in factors:
        assert (opt.settings[f] >= camp.factors[f].low - 1e-9).all()
        assert (opt.settings[f] <= camp.factors[f].high + 1e-9).all()
    assert (opt.settings["egr_pct"] + 0.6 * opt.settings["vgt_pct"] <= 95.0 + 1e-6).all()
    # the exported maps, read at the points, on the truth
    mapped = _map_settings(camp, opt.settings)
    X = mapped[factors].to_numpy()
    true = [truth(i, X[i : i + 1]) for i in range(len(w))]
    for i, t in enumerate(true):
        for k, v in LIMITS.items():
            assert t[k][0] <= v, f"op {i}: {k} = {t[k][0]:.4g} > {v}"
    fuel = float(sum(wi * t["fuel_kg_h"][0] for wi, t in zip(w, true, strict=True)))
    nox = float(sum(wi * t["nox_g_h"][0] for wi, t in zip(w, true, strict=True)))
    assert nox <= budget * 1.01, f"weighted NOx {nox:.4g} exceeds the budget {budget:.4g}"
    # the dense search at the same weighted NOx as the maps reach
    lo, hi, common = reference["search"]
    same = dense_cycle_search(
        truth, w, lo, hi, objective="fuel_kg_h", refine=2, budget=("nox_g_h", nox), **common
    )
    gap = 100.0 * (fuel / same.objective - 1.0)
    record_property("ground_truth_gap_pct", gap)
    record_property("points_used", history[-1].points_used)
    assert gap <= GAP_PCT, (
        f"maps' weighted fuel {fuel:.5g} is {gap:.2f} % above the dense optimum "
        f"{same.objective:.5g} at the same weighted NOx {nox:.4g}"
    )
