"""Benchmark: the shipped reference campaign (8 operating points x 30 points, 4 factors) run by
``calibrate bench run`` over UDP with the embedded plant server in fast clock.

Target: <= 120 s wall on the 2-core reference machine. Reports points per minute and the
bench's overhead against a pure in-process simulation of the same sim time (``Plant.step``
without server, link or bench). Prints a final JSON line.

Usage: python tests/perf/bench_campaign.py [--limit-points N] [--max-speedup X]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TARGET_S = 120.0


def pure_simulation(sim_s: float) -> float:
    """Wall seconds to simulate ``sim_s`` of the pc-2.0 plant at an operating point."""
    from plant.executive import Plant

    p = Plant("pc-2.0", seed=0)
    p.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=120.0)
    p.step(1000)
    steps = round(sim_s / float(getattr(p, "dt_s", 1e-3)))
    t0 = time.perf_counter()
    chunk = 1000
    done = 0
    while done < steps:
        n = min(chunk, steps - done)
        p.step(n)
        done += n
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit-points", type=int, default=None)
    ap.add_argument("--campaign", default=str(ROOT / "calibrate" / "examples" / "reference.toml"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "reference.db"
        cmd = [
            sys.executable,
            "-m",
            "calibrate",
            "bench",
            "run",
            args.campaign,
            "--store",
            str(store),
            "--json",
            "--no-progress",
        ]
        if args.limit_points:
            cmd += ["--limit-points", str(args.limit_points)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr[-3000:])
            print(
                json.dumps(
                    {"benchmark": "bench_campaign", "ok": False, "returncode": proc.returncode}
                )
            )
            return 1
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
    sim_s = float(summary["sim_s"])
    pure = pure_simulation(sim_s)
    n = int(summary["ran"])
    result = {
        "benchmark": "bench_campaign",
        "points": n,
        "by_status": summary["ran_by_status"],
        "wall_s": round(wall, 2),
        "runner_wall_s": summary["wall_s"],
        "target_wall_s": TARGET_S,
        "within_target": wall <= TARGET_S if n >= 240 else None,
        "points_per_min": round(60.0 * n / wall, 1),
        "sim_s": round(sim_s, 1),
        "sim_s_per_point": round(sim_s / n, 2) if n else None,
        "speedup_vs_realtime": round(sim_s / summary["wall_s"], 1),
        "pure_sim_wall_s": round(pure, 2),
        "overhead_vs_pure_sim": round(wall / pure, 2) if pure > 0 else None,
        "reconnects": summary["reconnects"],
        "dropped_samples": summary["dropped_samples"],
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
