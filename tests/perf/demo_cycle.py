"""Benchmark: ``calibrate demo`` end to end, judged on the plant.

Runs the shipped reference campaign in a fresh directory (wall time, per-stage times, points
measured, validation and gate rounds), then loads the exported ``calibration.dcm`` into the
plant's ECU and drives the WLTC and the NEDC with it and with the shipped baseline, independent
of the run's own figures. Targets (issue 10): demo <= 300 s on a 2-core machine; WLTC NOx <=
0.75 x baseline, soot <= baseline, fuel <= +1.5 %; NEDC NOx <= 0.9 x, soot <= 1.05 x, fuel <=
+2 %. Prints one JSON line last.

    python tests/perf/demo_cycle.py [--dir DIR] [--keep]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LIMITS = {
    "wltc3b": {"nox_mg_km": 0.75, "soot_mg_km": 1.0, "fuel_l_100km": 1.015},
    "nedc": {"nox_mg_km": 0.90, "soot_mg_km": 1.05, "fuel_l_100km": 1.02},
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=None, help="run directory (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the run directory")
    args = ap.parse_args()
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="demo-bench-"))
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "calibrate", "demo", str(root), "--json", "--no-progress"],
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    sys.stderr.write(proc.stderr[-4000:])
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    summary = json.loads(lines[-1]) if lines else {}
    out: dict = {
        "benchmark": "demo_cycle",
        "exit_code": proc.returncode,
        "wall_s": round(wall, 1),
        "target_wall_s": 300,
        "stages_s": summary.get("stages"),
        "points": summary.get("bench", {}).get("counts"),
        "gate_rounds": summary.get("cycle", {}).get("gate_rounds"),
        "validation_rounds": [
            len(r.get("validation", [])) for r in summary.get("cycle", {}).get("rounds", [])
        ],
    }
    dcm = root / "run" / "calibration.dcm"
    if dcm.is_file():
        from plant.simulation import simulate_cycle

        cycles = {}
        ok = True
        for cyc, lim in LIMITS.items():
            new = simulate_cycle(cyc, "pc-2.0", calibration=str(dcm)).summary
            base = simulate_cycle(cyc, "pc-2.0").summary
            ratios = {k: new[k] / base[k] for k in lim}
            met = {k: ratios[k] <= lim[k] for k in lim}
            ok = ok and all(met.values())
            cycles[cyc] = {
                "baseline": {k: round(base[k], 4) for k in lim},
                "new": {k: round(new[k], 4) for k in lim},
                "ratio": {k: round(v, 4) for k, v in ratios.items()},
                "limit": lim,
                "met": met,
            }
        out["cycles"] = cycles
        out["acceptance_met"] = ok
    else:
        out["cycles"] = None
        out["acceptance_met"] = False
    if not args.keep and not args.dir:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
