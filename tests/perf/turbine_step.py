"""Benchmark: step cost and real-time factor of the turbojet and the two-shaft gas turbine.

Target: >= 1000x real time at their fixed steps (1 ms RK4) on the 2-core reference machine.
Measures the compiled kernels alone (``advance`` over many base steps, the batch-sweep path)
and the closed loops with the Python ECU (the reference scenarios, ``run_loop``). Prints a
final JSON line.

Usage: python tests/perf/turbine_step.py [--sim-s 120]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

TARGET_RTF = 1000.0


def kernel_rtf(name: str, sim_s: float) -> dict[str, float]:
    """Real-time factor and per-step cost of the compiled kernel (1 ms RK4)."""
    if name == "turbojet":
        from plant.turbojet import model as m
        from plant.turbojet.plant import TurbojetPlant

        p = TurbojetPlant()
        p.reset(p.trim(cpr=3.0))
        x, u, par = p.x, p.u, p.p
    else:
        from plant.gasturbine import model as m
        from plant.gasturbine.plant import GasTurbinePlant

        p = GasTurbinePlant()
        p.reset()
        x, u, par = p.x, p.u, p.p
    h = 1e-3
    m.advance(x, u, par, h, 10)  # warm (compiled functions load from the numba cache)
    n = round(sim_s / h)
    t0, c0 = time.perf_counter(), time.process_time()
    bad = m.advance(x, u, par, h, n)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if bad:
        raise SystemExit(f"{name}: kernel went unstable at substep {bad}")
    # CPU time as well: on a shared machine the wall clock counts the other users' work
    return {"rtf": sim_s / wall, "step_us": 1e6 * wall / n, "rtf_cpu": sim_s / cpu}


def loop_rtf(name: str) -> dict[str, float]:
    """Real-time factor of the reference scenario's closed loop (ECU in Python)."""
    if name == "turbojet":
        from plant.turbojet.experiments import FLIGHT_MANOEUVRE, run_loop

        prof = FLIGHT_MANOEUVRE
    else:
        from plant.gasturbine.experiments import LOAD_STEPS, run_loop

        prof = LOAD_STEPS
    run_loop(prof)  # warm
    t0 = time.perf_counter()
    run_loop(prof)
    wall = time.perf_counter() - t0
    return {"loop_rtf": prof.t_end_s / wall, "loop_wall_s": wall}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sim-s", type=float, default=120.0, help="kernel run length (sim s)")
    a = ap.parse_args()
    out: dict[str, object] = {"benchmark": "turbine_step", "target_rtf": TARGET_RTF}
    ok = True
    for name in ("turbojet", "gt-2shaft"):
        k = kernel_rtf(name, a.sim_s)
        lp = loop_rtf(name)
        key = name.replace("-", "_")
        out[key] = {**{n: round(v, 3) for n, v in k.items()}, **lp}
        # judged per CPU second: on the shared 2-core box the wall clock also counts the other
        # users' work (both are reported)
        ok = ok and k["rtf_cpu"] >= TARGET_RTF
        print(
            f"{name:10s} kernel {k['rtf']:8.0f}x real time ({k['step_us']:.2f} us/step; "
            f"{k['rtf_cpu']:.0f}x per CPU second), "
            f"closed loop with ECU {lp['loop_rtf']:6.0f}x",
            file=sys.stderr,
        )
    out["ok"] = ok
    print(json.dumps(out))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
