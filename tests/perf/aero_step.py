"""Benchmark: the aviation diesel's step cost and real-time factor (target >= 500x real time).

Runs the ``aero-diesel`` loop (engine, shaft, propeller, governor, thermal at 1 kHz, the test
ECU at 100 Hz) through the seed experiment in blocks of 0.5 s of simulated time (idle,
governed full power, shutdown all included), and reports the median cost per 1 ms step, the
real-time factor, the cost of ``step(1 ms)`` + ``get()`` (what a 1 kHz server pays per step),
and the wall time of the whole ``start-run-stop`` scenario through the runner.

Run ``python tests/perf/aero_step.py``; the last line is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import time

from plant.family import get_plant
from plant.scenario import find_scenario, load_file, run_scenario

TARGET_X_REALTIME = 500.0


def main() -> None:
    results: dict[str, object] = {"benchmark": "aero_step", "target_x_realtime": TARGET_X_REALTIME}
    p = get_plant("aero-diesel")
    p.step(0.1)  # warm-up (compiled / cached already)
    p.reset()
    per_step = []
    for k in range(36):  # 18 s: start, idle, full fuel, governed, idle, shutdown
        t = 0.5 * k
        lever = 100.0 if 3.0 <= t < 6.0 else 0.0
        p.set({"engine_on": 1.0 if 0.5 <= t < 12.0 else 0.0, "fuel_cmd_pct": lever})
        t0 = time.perf_counter()
        p.step(0.5)
        per_step.append((time.perf_counter() - t0) / 500.0 * 1e6)
    med = statistics.median(per_step)
    results["median_us_per_step"] = round(med, 3)
    results["max_us_per_step"] = round(max(per_step), 3)
    results["x_realtime"] = round(1000.0 / med, 1)
    p.reset(engine_running=1)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        p.step(0.001)
        p.get()
    results["step_get_call_us"] = round((time.perf_counter() - t0) / n * 1e6, 2)
    sc = load_file(find_scenario("start-run-stop", "aero-diesel"))
    res = run_scenario(sc, p)
    results["scenario_wall_s"] = round(res.wall_s, 3)
    results["scenario_passed"] = res.passed
    results["meets_target"] = bool(results["x_realtime"] >= TARGET_X_REALTIME)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
