"""Benchmark: cycle optimisation of 8 operating points x 4 factors with smoothness, and the
ground-truth gap on the plant.

The reference campaign's plan (8 weighted operating points x 30 points, soi / rail / EGR /
VGT) is measured noise-free with ``plant.steady_state``, local GP models are fitted, and:

1. the joint cycle optimisation (NOx budget, per-point soot / exhaust temperature / peak
   pressure limits, smoothness penalty) is timed (target <= 60 s);
2. the chosen settings are evaluated with ``steady_state`` and compared with a dense grid
   search on ``steady_state`` at the same budget: the gap in percent of weighted fuel,
   without and with validation rounds (the optimum measured and added to the data), with
   the number of measured points used and whether any limit / the budget is violated.

Prints a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import pandas as pd

RESPONSES = ["fuel_kg_h", "nox_g_h", "soot_g_h", "t_exh_c", "pcp_bar"]
LIMITS = {"soot_g_h": 20.0, "t_exh_c": 750.0, "pcp_bar": 150.0}


def Truth(campaign):
    from calibrate.optimise.dense import SteadyStateTruth

    return SteadyStateTruth(campaign, RESPONSES)


def evaluate(truth, settings, w):
    X = settings[truth.factors].to_numpy()
    true = [truth(i, X[i : i + 1]) for i in range(len(w))]
    fuel = float(sum(wi * t["fuel_kg_h"][0] for wi, t in zip(w, true, strict=True)))
    nox = float(sum(wi * t["nox_g_h"][0] for wi, t in zip(w, true, strict=True)))
    viol = [f"op {i}: {k}" for i, t in enumerate(true) for k, v in LIMITS.items() if t[k][0] > v]
    return fuel, nox, viol


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--smoothness", type=float, default=0.01)
    ap.add_argument("--rounds", type=int, default=3, help="validation rounds")
    ap.add_argument("--levels", type=int, default=6, help="dense grid levels per factor")
    args = ap.parse_args()

    # the reference campaign on explicit points, without its trust region (the dense search
    # covers the whole factor box), as in tests/calibrate/test_ground_truth.py
    from pathlib import Path

    from calibrate import campaign as cmp
    from calibrate.fitting import fit_responses
    from calibrate.optimise.campaign import build_problems, optimise_with_validation
    from calibrate.optimise.cycle import CycleProblem, optimise_cycle
    from calibrate.optimise.dense import dense_cycle_search
    from calibrate.optimise.point import Linear
    from calibrate.planning import plan_from_campaign

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "calibrate"))
    from test_ground_truth import _reference_on_other_points

    data = _reference_on_other_points()
    base = cmp.Campaign.model_validate(data)
    truth = Truth(base)
    factors = truth.factors
    w = truth.ops["weight"].to_numpy()
    lo = [base.factors[f].low for f in factors]
    hi = [base.factors[f].high for f in factors]
    linear = [
        Linear([[c.coefficients.get(f, 0.0) for f in factors]], [c.upper], "linear")
        for c in base.constraints
        if c.kind == "linear" and c.upper is not None
    ]
    limits = {k: (None, v) for k, v in LIMITS.items()}
    t0 = time.perf_counter()
    common = dict(limits=limits, levels=args.levels, linear=linear)
    f_only = dense_cycle_search(
        truth, w, lo, hi, objective="fuel_kg_h", refine=1, report=["nox_g_h"], **common
    )
    nox_hi = sum(wi * r["nox_g_h"] for wi, r in zip(w, f_only.responses, strict=True))
    n_min = dense_cycle_search(truth, w, lo, hi, objective="nox_g_h", refine=1, **common)
    budget = n_min.objective + 0.5 * (nox_hi - n_min.objective)
    dense = dense_cycle_search(
        truth, w, lo, hi, objective="fuel_kg_h", refine=2, budget=("nox_g_h", budget), **common
    )
    dense_s = time.perf_counter() - t0

    data["responses"] = {"signals": RESPONSES, "transform": {"nox_g_h": "log", "soot_g_h": "log"}}
    data["model"] = {"type": "gp", "scope": "local"}
    data["optimisation"] = {
        "objective": "fuel_kg_h",
        "constraints": {k: {"max": v} for k, v in LIMITS.items()},
        "budget": {"nox_g_h": budget},
        "starts": 4,
        "smoothness": args.smoothness,
    }
    camp = cmp.Campaign.model_validate(data)
    plan = plan_from_campaign(camp)
    measured = truth.measure(plan.points)
    t0 = time.perf_counter()
    fitted = fit_responses(
        measured,
        factors,
        RESPONSES,
        camp.model,
        transforms=camp.responses.transform,
        operating_points=truth.ops,
        factor_bounds={f: (camp.factors[f].low, camp.factors[f].high) for f in factors},
        seed=camp.campaign.seed,
        kfold=False,
    )
    fit_s = time.perf_counter() - t0
    problems = build_problems(fitted, camp)
    cp = CycleProblem(
        points=problems,
        weights=w,
        objective="fuel_kg_h",
        budget={"nox_g_h": budget},
        smoothness=args.smoothness,
        positions=truth.ops[["speed_rpm", "torque_nm"]].to_numpy(float),
    )
    t0 = time.perf_counter()
    cyc = optimise_cycle(cp, starts=4, seed=camp.campaign.seed)
    cycle_s = time.perf_counter() - t0
    single = pd.DataFrame(cyc.settings).assign(
        op_id=truth.ops["op_id"], speed_rpm=truth.ops["speed_rpm"], torque_nm=truth.ops["torque_nm"]
    )
    fuel1, nox1, viol1 = evaluate(truth, single, w)

    t0 = time.perf_counter()
    opt, _, history = optimise_with_validation(
        measured, camp, truth.measure, rounds=args.rounds, maps=False, operating_points=truth.ops
    )
    loop_s = time.perf_counter() - t0
    fuel2, nox2, viol2 = evaluate(truth, opt.settings, w)
    out = {
        "benchmark": "cycle_opt",
        "operating_points": len(w),
        "factors": len(factors),
        "smoothness": args.smoothness,
        "cycle_opt_s": round(cycle_s, 2),
        "cycle_target_s": 60.0,
        "cycle_met": cycle_s <= 60.0,
        "method": cyc.method,
        "fit_s": round(fit_s, 2),
        "nox_budget": round(budget, 3),
        "dense_weighted_fuel": round(dense.objective, 5),
        "dense_evaluations": dense.evaluations,
        "dense_s": round(dense_s, 1),
        "single_pass_points": int((measured["status"] == "done").sum()),
        "single_pass_gap_pct": round(100 * (fuel1 / dense.objective - 1), 3),
        "single_pass_nox": round(nox1, 3),
        "single_pass_budget_met": bool(nox1 <= budget),
        "single_pass_limit_violations": viol1,
        "validated_model_points": history[-1].points_used,
        "max_rounds": args.rounds,
        "validation_measurements": sum(1 for h in history if h.measured),
        "measured_points_total": int((measured["status"] == "done").sum())
        + len(w) * sum(1 for h in history if h.measured),
        "validated_gap_pct": round(100 * (fuel2 / dense.objective - 1), 3),
        "validated_nox": round(nox2, 3),
        "validated_budget_met": bool(nox2 <= budget),
        "validated_limit_violations": viol2,
        "validation_loop_s": round(loop_s, 1),
    }
    sys.stderr.write("".join(f"{k:>30}: {v}\n" for k, v in out.items()))
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
