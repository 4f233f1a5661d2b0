"""Benchmark: the fit stage (and the ground-truth dense search) serial vs on a 2-worker Dask
``LocalCluster``, the way ``calibrate run --workers 2`` runs them.

Data: the reference campaign's plan (8 operating points x 30 points, 4 factors) measured on
the noise-free ``steady_state`` with a seeded 0.5 % measurement noise added (a bench run of
240 points would take minutes; the fit does not care where the numbers came from). The fit
uses the campaign's ``[model]`` (``--type auto`` to fit gp, poly and rbf per response and
operating point instead) and its five responses: (responses x operating points) tasks.

Reports the serial and 2-worker wall time of ``fit_responses`` (cluster start-up reported
apart; the first call on fresh workers, which import the model code, reported apart as
``cold``), the speed-up, and that the models are identical; then the same for
``dense_cycle_search`` on the truth (``--dense-levels`` per factor, 0: skip; one refinement;
each run on a fresh truth, so nothing is memoised). Prints a final JSON line.

Usage: python tests/perf/fit_distributed.py [--type auto] [--dense-levels 4] [--repeat 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from calibrate import parallel  # noqa: E402
from calibrate.campaign import load_file  # noqa: E402
from calibrate.fitting import FitSettings, fit_responses  # noqa: E402
from calibrate.optimise.dense import SteadyStateTruth, dense_cycle_search  # noqa: E402
from calibrate.planning import plan_from_campaign  # noqa: E402


def measurements(camp, noise: float, seed: int = 5):
    """The plan's points measured on the noise-free truth, plus seeded relative noise."""
    plan = plan_from_campaign(camp)
    ops = plan.operating_points.reset_index(drop=True)
    truth = SteadyStateTruth(camp, camp.responses.signals, ops=ops)
    m = truth.measure(plan.points)
    rng = np.random.default_rng(seed)
    for r in camp.responses.signals:
        m[r] = m[r] * (1 + noise * rng.standard_normal(len(m)))
    return m, ops, truth


def _cpu(client) -> float:
    """CPU seconds so far of this process and of the cluster's worker processes."""
    own = time.process_time()
    if client is None:
        return own
    return own + sum(client.run(time.process_time).values())


def timed_fit(camp, data, ops, settings, repeat: int) -> tuple[float, object]:
    """Best wall time of ``repeat`` fits (and the CPU seconds of that fit, as ``.cpu_s``)."""
    best, fs, cpu = float("inf"), None, 0.0
    client = parallel.active_client()
    for _ in range(repeat):
        c0 = _cpu(client)
        t0 = time.perf_counter()
        fs = fit_responses(
            data,
            list(camp.factors),
            camp.responses.signals,
            settings,
            transforms=camp.responses.transform,
            operating_points=ops,
            seed=camp.campaign.seed,
        )
        wall = time.perf_counter() - t0
        if wall < best:
            best, cpu = wall, _cpu(client) - c0
    fs.cpu_s = cpu
    return best, fs


def same_models(a, b, data, factors) -> bool:
    q = data[data["status"] == "done"][["op_id", "speed_rpm", "torque_nm", *factors]]
    return bool(
        a.quality_table() == b.quality_table()
        and np.array_equal(a.predict(q).to_numpy(), b.predict(q).to_numpy())
    )


def dense(truth_factory, camp, ops, levels: int, client) -> tuple[float, object]:
    truth = truth_factory()
    lo = [camp.factors[f].low for f in truth.factors]
    hi = [camp.factors[f].high for f in truth.factors]
    t0 = time.perf_counter()
    r = dense_cycle_search(
        truth,
        ops["weight"].to_numpy(),
        lo,
        hi,
        objective="fuel_kg_h",
        limits={"soot_g_h": (None, 20.0)},
        levels=levels,
        refine=1,
        report=["nox_g_h"],
        client=client,
    )
    return time.perf_counter() - t0, r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default=str(ROOT / "calibrate" / "examples" / "reference.toml"))
    ap.add_argument("--type", default=None, help="model type (default: the campaign's)")
    ap.add_argument("--noise", type=float, default=0.005)
    ap.add_argument("--repeat", type=int, default=2, help="best of N fits each way")
    ap.add_argument("--dense-levels", type=int, default=4)
    args = ap.parse_args()
    logging.getLogger("distributed").setLevel(logging.ERROR)
    camp = load_file(args.campaign)
    t0 = time.perf_counter()
    data, ops, _ = measurements(camp, args.noise)
    t_data = time.perf_counter() - t0
    settings = FitSettings.from_section(camp.model)
    if args.type:
        settings = dataclasses.replace(settings, type=args.type)
    t_serial, fs_serial = timed_fit(camp, data, ops, settings, args.repeat)

    def truth_factory():
        return SteadyStateTruth(camp, camp.responses.signals, ops=ops)

    if args.dense_levels:
        t_dense_serial, d_serial = dense(truth_factory, camp, ops, args.dense_levels, None)
    from bench.distributed import connect_cluster

    t0 = time.perf_counter()
    with connect_cluster(2) as client, parallel.using(client):
        t_cluster = time.perf_counter() - t0
        t_cold, _ = timed_fit(camp, data, ops, settings, 1)
        t_dist, fs_dist = timed_fit(camp, data, ops, settings, args.repeat)
        if args.dense_levels:
            t_dense_cold, _ = dense(truth_factory, camp, ops, args.dense_levels, client)
            t_dense_dist, d_dist = dense(truth_factory, camp, ops, args.dense_levels, client)
    factors = list(camp.factors)
    n_tasks = len(camp.responses.signals) * (len(ops) if settings.scope == "local" else 1)
    result = {
        "benchmark": "fit_distributed",
        "points": int((data["status"] == "done").sum()),
        "model": settings.type,
        "scope": settings.scope,
        "fit_tasks": n_tasks,
        "data_s": round(t_data, 2),
        "cluster_start_s": round(t_cluster, 2),
        "fit_serial_s": round(t_serial, 3),
        "fit_2w_cold_s": round(t_cold, 3),
        "fit_2w_s": round(t_dist, 3),
        "fit_speedup_2": round(t_serial / t_dist, 2),
        # CPU seconds of the fit (serial: this process; 2 workers: client + workers): on a
        # busy machine the wall-time speed-up says more about the load than about the fit
        "fit_serial_cpu_s": round(fs_serial.cpu_s, 2),
        "fit_2w_cpu_s": round(fs_dist.cpu_s, 2),
        "fit_identical": same_models(fs_serial, fs_dist, data, factors),
        "models": [r["model"] for r in fs_serial.quality_table()],
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cores": os.cpu_count(),
    }
    if args.dense_levels:
        result.update(
            {
                "dense_levels": args.dense_levels,
                "dense_evaluations": d_serial.evaluations,
                "dense_serial_s": round(t_dense_serial, 2),
                "dense_2w_cold_s": round(t_dense_cold, 2),
                "dense_2w_s": round(t_dense_dist, 2),
                "dense_speedup_2": round(t_dense_serial / t_dense_dist, 2),
                "dense_identical": bool(
                    np.array_equal(d_serial.settings, d_dist.settings)
                    and d_serial.objective == d_dist.objective
                ),
            }
        )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
