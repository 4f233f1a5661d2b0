"""Benchmark: the reference campaign's bench stage on 1 and 2 Dask workers (``calibrate bench
run --workers N``, embedded plant per worker, fast clock), with a projection to 16 workers.

Reports per worker count the wall time (the whole command, and the measuring part after the
workers started their plants), points per minute and the speed-up over one worker (target
>= 1.7x for 2 workers on the 2-core machine);
then the measured per-point cost on a worker and the client's commit cost per point, and the
speed-up they project at 16 workers: ``min(16, groups, t_point / t_commit)`` - a run cannot
use more workers than it has operating-point groups, and the single writer (the client)
commits at most ``1 / t_commit`` points per second. Prints a final JSON line.

Usage: python tests/perf/bench_distributed.py [--limit-points N] [--workers 1,2]

``--limit-points 120`` (the default) runs the first four operating points (4 x 30 points,
balanced over 2 workers); ``--limit-points 0`` runs all 240.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TARGET_SPEEDUP_2 = 1.7


def bench_run(campaign: str, store: Path, workers: int, limit: int | None) -> dict:
    """One ``calibrate bench run`` (``workers`` 0: serial, no cluster); its summary."""
    cmd = [sys.executable, "-m", "calibrate", "bench", "run", campaign, "--store", str(store)]
    cmd += ["--json", "--no-progress"]
    if workers:
        cmd += ["--workers", str(workers)]
    if limit:
        cmd += ["--limit-points", str(limit)]
    t0 = time.perf_counter()
    cpu0 = _children_cpu()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=store.parent)
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - cpu0
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-3000:])
        raise SystemExit(f"bench run with {workers} workers exited {proc.returncode}")
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    summary["total_wall_s"] = wall
    summary["cpu_s"] = cpu
    return summary


def _children_cpu() -> float:
    """CPU seconds (user + system) of every finished descendant process so far (the CLI, the
    cluster's nannies and workers, the plant servers)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def commit_cost(store_path: Path, campaign: str, n: int = 60) -> float:
    """Seconds per point for the client's commit (one transaction with means, evidence,
    events and trace), measured on copies of a real measured point."""
    from bench.store import PointRecord, Store
    from calibrate.benchspec import campaign_record
    from calibrate.campaign import load_file
    from calibrate.planning import plan_from_campaign

    with Store.open(store_path, readonly=True) as st:
        m = st.measurements()
        pid = int(m.loc[m["status"] == "done", "point_id"].iloc[0])
        row = m.set_index("point_id").loc[pid]
        signals = [c[:-3] for c in m.columns if c.endswith("_sd")]
        means = {s: float(row[s if s in row.index else f"{s}_meas"]) for s in signals}
        spreads = {s: float(row[f"{s}_sd"]) for s in signals}
        trace = {c: st.trace(pid)[c].to_numpy() for c in st.trace(pid).columns}
        evidence = st.evidence(pid)
    camp = load_file(campaign)
    plan = plan_from_campaign(camp)
    with tempfile.TemporaryDirectory() as tmp:
        target = Store.create(Path(tmp) / "commit.db", campaign_record(camp), plan)
        with target:
            ids = list(plan.points["point_id"])[:n]
            t0 = time.perf_counter()
            for i in ids:
                rec = PointRecord(
                    int(i), "done", means=means, spreads=spreads, evidence=evidence, trace=trace
                )
                target.commit_point(rec, attempt=1, claim=True)
            return (time.perf_counter() - t0) / len(ids)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit-points", type=int, default=120)
    ap.add_argument("--workers", default="1,2", help="worker counts (0: serial, no cluster)")
    ap.add_argument("--campaign", default=str(ROOT / "calibrate" / "examples" / "reference.toml"))
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    runs: dict[int, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for w in counts:
            runs[w] = bench_run(args.campaign, Path(tmp) / f"w{w}.db", w, args.limit_points)
        t_commit = commit_cost(Path(tmp) / f"w{counts[0]}.db", args.campaign)
        load = _load()
    base = runs[counts[0]]
    n = int(base["ran"])
    one = runs.get(1, base)
    t_point = float(one.get("worker_wall_s") or one["wall_s"]) / n  # one worker, warm plant
    result: dict = {"benchmark": "bench_distributed", "points": n, "runs": {}}
    for w, s in runs.items():
        result["runs"][str(w)] = {
            "workers": s.get("workers", 0),
            "sim_s": s["sim_s"],
            "worker_wall_s": s.get("worker_wall_s"),
            "total_wall_s": round(s["total_wall_s"], 2),
            "runner_wall_s": s["wall_s"],
            # CLI start, plan, cluster start and stop, the workers' plant start
            "outside_runner_s": round(s["total_wall_s"] - s["wall_s"], 2),
            "plant_startup_s": s.get("startup_s"),
            "cpu_s": round(s["cpu_s"], 1),
            "cpu_s_per_point": round(s["cpu_s"] / max(1, int(s["ran"])), 3),
            "points_per_min": s["points_per_min"],
            "points_by_worker": s.get("points_by_worker"),
            "by_status": s["ran_by_status"],
            "speedup": round(base["wall_s"] / s["wall_s"], 2) if s["wall_s"] else None,
            "speedup_total": round(base["total_wall_s"] / s["total_wall_s"], 2),
        }
    n_groups = _groups(args.campaign, n)
    result.update(
        {
            "t_point_s": round(t_point, 4),
            "t_commit_s": round(t_commit, 5),
            "writer_limit_workers": round(t_point / t_commit, 1),
            "groups": n_groups,
            "projected_speedup_16": round(min(16.0, n_groups, t_point / t_commit), 1),
            "target_speedup_2": TARGET_SPEEDUP_2,
            "load_average_1min": load,
            "cores": os.cpu_count(),
            # cores / (cores one worker's run keeps busy): the most an otherwise idle machine
            # could gain by running such runs side by side
            "cpu_limit_speedup": round(os.cpu_count() * one["total_wall_s"] / one["cpu_s"], 2)
            if one["cpu_s"] > 0
            else None,
        }
    )
    if 2 in runs:
        result["speedup_2"] = round(
            runs[1 if 1 in runs else counts[0]]["wall_s"] / runs[2]["wall_s"], 2
        )
        result["within_target"] = result["speedup_2"] >= TARGET_SPEEDUP_2
    print(json.dumps(result))
    return 0


def _load() -> float | None:
    """The machine's 1-minute load average (the figures mean little on a busy machine)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _groups(campaign: str, n: int) -> int:
    """Operating-point groups among the first ``n`` plan points."""
    from calibrate.campaign import load_file
    from calibrate.planning import plan_from_campaign

    pts = plan_from_campaign(load_file(campaign)).points
    order = pts.sort_values("order") if "order" in pts.columns else pts
    return int(order["op_id"].iloc[:n].nunique())


if __name__ == "__main__":
    sys.exit(main())
