"""Benchmark: local design of 8 operating points x 40 points with maximin selection
(target <= 5 s).

Run ``python tests/perf/plans_local.py [--ops N] [--points N]``; prints a table on stderr and
one JSON line on stdout (the last line). Timed: :func:`plans.generate.make_plan` for a
4-factor maximin Latin hypercube per operating point inside the reference constraints (linear
EGR/VGT constraint plus a rail-pressure table over speed), 10^4 candidates per operating point,
run ordering (nearest neighbour + 2-opt) and quality metrics included.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from plans.constraints import LinearConstraint, TableConstraint, feasible
from plans.factors import Factor
from plans.generate import DesignSpec, make_plan
from plans.operating import grid_points
from plans.ordering import path_length


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ops", type=int, default=8)
    ap.add_argument("--points", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    factors = [
        Factor("soi_deg", -2, 10),
        Factor("rail_bar", 500, 1900, step=10),
        Factor("egr_pct", 0, 60),
        Factor("vgt_pct", 25, 90),
    ]
    cons = [
        LinearConstraint({"egr_pct": 1.0, "vgt_pct": 0.6}, upper=95.0, name="egr_vgt"),
        TableConstraint(
            "rail_bar",
            "speed_rpm",
            [1000, 3000],
            low=[500, 800],
            high=[1400, 1900],
            name="rail_over_speed",
        ),
    ]
    speeds = np.linspace(1250, 3000, max(1, args.ops // 2))
    ops = grid_points(speeds, [60.0, 200.0]).head(args.ops)
    spec = DesignSpec(type="lhs_maximin", points=args.points, candidates=10_000)
    times = []
    with threadpool_limits(limits=1, user_api="blas"):
        for r in range(args.repeats):
            t0 = time.perf_counter()
            plan = make_plan(
                factors, spec, operating_points=ops, constraints=cons, seed=args.seed + r
            )
            times.append(time.perf_counter() - t0)
    q = plan.meta["quality"]["summary"]
    coded = plan.coded()
    by_id = np.argsort(plan.points["point_id"].to_numpy())
    best = min(times)
    out = {
        "benchmark": "plans_local",
        "operating_points": len(ops),
        "points_per_op": args.points,
        "n_points": len(plan),
        "seconds_best": round(best, 3),
        "seconds_median": round(float(np.median(times)), 3),
        "target_s": 5.0,
        "met": best <= 5.0,
        "min_distance_worst_op": q["min_distance"],
        "d_efficiency_worst_op": q["d_efficiency"],
        "cl2_worst_op": q["cl2_discrepancy"],
        "tour_length_ordered": round(path_length(coded), 3),
        "tour_length_generation_order": round(path_length(coded[by_id]), 3),
        "feasible": bool(feasible(plan.points, cons).all()),
    }
    sys.stderr.write("".join(f"{k:>30}: {v}\n" for k, v in out.items()))
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
