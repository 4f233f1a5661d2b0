"""Benchmark: 4-factor D-optimal design, 40 points from 10^4 constrained candidates
(target <= 5 s).

Run ``python tests/perf/plans_doptimal.py [--points N] [--candidates N] [--repeats R]``;
prints a table on stderr and one JSON line on stdout (the last line). Timed: candidate
generation inside the constraints (grid + boundary points + scrambled Sobol, filtered) plus
the Fedorov exchange (2 starts), for a quadratic model with interactions (15 parameters).
The reported D-efficiency is compared with the best of 20 random selections of the same size
from the same candidates.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from plans.constraints import LinearConstraint
from plans.designs import Region, make_design
from plans.factors import Factor, FactorSpace
from plans.metrics import quality


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=40)
    ap.add_argument("--candidates", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    space = FactorSpace(
        [
            Factor("soi_deg", -2, 10),
            Factor("rail_bar", 500, 1900, step=10),
            Factor("egr_pct", 0, 60),
            Factor("vgt_pct", 25, 90),
        ]
    )
    cons = [
        LinearConstraint({"egr_pct": 1.0, "vgt_pct": 0.6}, upper=95.0, name="egr_vgt"),
        LinearConstraint({"soi_deg": 1.0, "egr_pct": -0.1}, lower=-2.0, name="soi_egr"),
    ]
    region = Region(space, cons, {"speed_rpm": 2000.0, "torque_nm": 120.0})
    times = []
    with threadpool_limits(limits=1, user_api="blas"):
        for r in range(args.repeats):
            t0 = time.perf_counter()
            res = make_design(
                region,
                "d_optimal",
                args.points,
                order=2,
                candidates=args.candidates,
                seed=args.seed + r,
            )
            times.append(time.perf_counter() - t0)
        cand = region.candidates(args.candidates, np.random.default_rng(args.seed))
        rng = np.random.default_rng(1)
        rand = max(
            quality(cand[rng.choice(len(cand), args.points, replace=False)], order=2)[
                "d_efficiency"
            ]
            for _ in range(20)
        )
    q = quality(res.coded, order=2)
    best = min(times)
    out = {
        "benchmark": "plans_doptimal",
        "factors": 4,
        "points": args.points,
        "candidates": res.info["candidates"],
        "model_parameters": q["n_parameters"],
        "seconds_best": round(best, 3),
        "seconds_median": round(float(np.median(times)), 3),
        "target_s": 5.0,
        "met": best <= 5.0,
        "d_efficiency": q["d_efficiency"],
        "d_efficiency_best_random": round(rand, 6),
        "exchange_iterations": res.info["exchange_iterations"],
        "feasible": bool(region.feasible(res.coded).all()),
    }
    sys.stderr.write("".join(f"{k:>26}: {v}\n" for k, v in out.items()))
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
