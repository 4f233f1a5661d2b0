"""Benchmark: plant.steady_state per call (target <= 5 ms) and the engine kernel per 1 ms step.

Run ``python tests/perf/steady_state.py``; the last line is one JSON object.
"""

from __future__ import annotations

import json
import time

import numpy as np
from numba import njit

from plant.ecu.baseline import baseline_tables
from plant.models import engine as E
from plant.models.airpath import init_state
from plant.models.steady import steady_state


@njit(cache=True)
def _run(x, u, n, p, dt, method, y, steps):
    for _ in range(steps):
        E.engine_step(x, u, n, p, dt, method, y)


def bench_steady(model: str, n_calls: int, seed: int = 0) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    t = baseline_tables(model)
    pts = []
    for _ in range(n_calls):
        i = rng.uniform(0, t.speed_rpm.size - 1)
        n = float(np.interp(i, np.arange(t.speed_rpm.size), t.speed_rpm))
        tmax = float(np.interp(n, t.speed_rpm, t.full_load_torque_nm))
        pts.append((n, float(rng.uniform(0.0, 0.95)) * tmax))
    steady_state(model, speed_rpm=pts[0][0], torque_nm=pts[0][1])  # warm-up (numba cache)
    times = []
    for n, tq in pts:
        t0 = time.perf_counter()
        steady_state(model, speed_rpm=n, torque_nm=tq)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "mean_ms": float(ms.mean()),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
    }


def bench_step(model: str, method: int, steps: int = 200_000) -> float:
    p = E.preset(model)
    x = init_state(p, 2000.0, 30.0, 20.0, 50.0)
    u = np.array([30.0, 4.0, 1200.0, 20.0, 50.0])
    y = np.empty(E.N_Y)
    _run(x, u, 2000.0, p, 1e-3, method, y, 10)
    best = np.inf
    for _ in range(3):  # CPU time of this process: robust against a shared, loaded machine
        t0 = time.process_time()
        _run(x, u, 2000.0, p, 1e-3, method, y, steps)
        best = min(best, (time.process_time() - t0) / steps * 1e6)
    return float(best)


def main() -> None:
    out: dict[str, object] = {"benchmark": "steady_state", "target_ms": 5.0}
    for model in ("pc-2.0", "hd-12.7"):
        out[f"steady_{model}"] = bench_steady(model, 200)
        out[f"step_us_euler_{model}"] = bench_step(model, 0)
        out[f"step_us_rk4_{model}"] = bench_step(model, 1)
    out["ms_per_call"] = out["steady_pc-2.0"]["mean_ms"]  # type: ignore[index]
    out["meets_target"] = bool(out["ms_per_call"] <= 5.0)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
