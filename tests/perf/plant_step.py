"""Benchmark: cost of one 1 ms step of engine + ECU + driveline (target median <= 10 us).

Runs the executive's numba loop on a driving plant (the driver follows a steady 50 km/h with
gear changes and the ECU at 100 Hz, the engine and driveline at 1 kHz), in blocks of 1 s of
simulated time, and reports the median cost per step over the blocks, the speed-up over real
time, and the per-call cost of ``Plant.step(1)`` (the Python overhead a 1 kHz server pays).

Run ``python tests/perf/plant_step.py``; the last line is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import time

from plant.executive import Plant


def main() -> None:
    results: dict[str, object] = {"benchmark": "plant_step", "target_us": 10.0}
    for method in ("euler", "rk4"):
        pl = Plant("pc-2.0", method=method, noise=True)
        pl.set_inputs(vehicle_speed_demand_kmh=0.0)
        pl.step(1000)  # warm-up (compiled / cached already)
        per_step = []
        for k in range(60):
            # a speed profile that makes the driver launch, shift and brake
            pl.set_inputs(vehicle_speed_demand_kmh=float(min(5.0 * k, 70.0) if k < 45 else 0.0))
            t0 = time.perf_counter()
            pl.step(1000)
            per_step.append((time.perf_counter() - t0) / 1000.0 * 1e6)
        med = statistics.median(per_step)
        results[f"{method}_median_us_per_step"] = round(med, 3)
        results[f"{method}_p90_us_per_step"] = round(sorted(per_step)[int(0.9 * len(per_step))], 3)
        results[f"{method}_speedup_vs_realtime"] = round(1000.0 / med, 1)
    pl = Plant("pc-2.0", noise=True)
    pl.set_inputs(dyno_mode="speed", dyno_value=2000.0, torque_demand_nm=100.0)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        pl.step(1)
    results["step1_call_us"] = round((time.perf_counter() - t0) / n * 1e6, 2)
    results["meets_target"] = bool(results["euler_median_us_per_step"] <= 10.0)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
