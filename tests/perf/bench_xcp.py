"""Benchmark: the bench through XCP against the override commands (embedded plant, fast clock).

Runs the first ``--points`` points of calibrate/examples/small.toml twice on a fresh embedded
plant each, ``calibration = "overrides"`` and ``calibration = "xcp"``, and reports wall time,
points per minute, samples and dropped samples, label writes, whether the ECU image was
restored, and per response the largest difference of the stored means in units of the
measured spread (the fast clock never repeats: agreement within noise, not exactly).

Prints a final JSON line. Usage: python tests/perf/bench_xcp.py [--points 6]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from bench.runner import run_campaign  # noqa: E402
from bench.store import Store  # noqa: E402
from calibrate.benchspec import bench_spec  # noqa: E402
from calibrate.campaign import loads  # noqa: E402
from calibrate.planning import plan_from_campaign  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=6)
    args = ap.parse_args()
    text0 = (ROOT / "calibrate/examples/small.toml").read_text(encoding="utf-8")
    out: dict = {"points": args.points}
    means = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("overrides", "xcp"):
            text = text0.replace('clock = "fast"', f'clock = "fast"\ncalibration = "{mode}"')
            camp = loads(text, source=f"{mode}.toml")
            plan = plan_from_campaign(camp)
            t0 = time.monotonic()
            s = run_campaign(
                bench_spec(camp, text),
                plan,
                Path(tmp) / f"{mode}.db",
                limit_points=args.points,
                progress=False,
            )
            total = time.monotonic() - t0
            out[mode] = {
                "command_wall_s": round(total, 2),
                "run_wall_s": s["wall_s"],
                "sim_s": s["sim_s"],
                "points_per_min": s["points_per_min"],
                "ran_by_status": s["ran_by_status"],
                "samples": s["samples"],
                "dropped_samples": s["dropped_samples"],
            }
            if mode == "xcp":
                x = s["xcp"]
                out[mode].update(
                    label_writes=x["label_writes"],
                    daq_samples=x["daq_samples"],
                    dto_dropped=x["dto_dropped"],
                    restored=x["restored"],
                )
            with Store.open(Path(tmp) / f"{mode}.db", readonly=True) as st:
                means[mode] = st.measurements().set_index("point_id").iloc[: args.points]
    a, b = means["overrides"], means["xcp"]
    both = (a["status"] == "done") & (b["status"] == "done")
    out["max_diff_in_sd"] = {
        r: round(float(((a[r] - b[r]).abs() / a[f"{r}_sd"].clip(lower=1e-9))[both].max()), 2)
        for r in camp.responses.signals
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
