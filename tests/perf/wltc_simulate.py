"""Benchmark: WLTC class 3b at 1 kHz through ``calibrate plant simulate`` (target <= 30 s).

Runs the CLI as a subprocess (``python -m calibrate plant simulate --cycle wltc3b --json``),
measures the wall time of the whole command (start-up, cached numba kernels, idle settle,
1.8 million steps, summary) and reports it with the simulation's own wall time.

Run ``python tests/perf/wltc_simulate.py``; the last line is one JSON object.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time


def run_once() -> tuple[float, dict[str, object]]:
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "calibrate", "plant", "simulate", "--cycle", "wltc3b", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"calibrate plant simulate failed ({r.returncode}): {r.stderr}")
    return wall, json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    first, _ = run_once()  # may include numba compilation into the cache
    wall, summary = run_once()
    out = {
        "benchmark": "wltc_simulate",
        "target_s": 30.0,
        "wall_s": round(wall, 2),
        "first_run_wall_s": round(first, 2),
        "simulation_wall_s": round(float(summary["wall_s"]), 2),
        "speedup_vs_realtime": round(1800.0 / wall, 1),
        "fuel_l_100km": round(float(summary["fuel_l_100km"]), 3),
        "tracking": round(float(summary["tracking"]), 4),
        "meets_target": wall <= 30.0,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
