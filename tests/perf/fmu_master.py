"""Benchmark: co-simulation master overhead per FMU step, and the exported diesel FMU's speed.

Overhead = (master wall time per communication step - the same FMUs driven by a bare FMPy loop
of setReal / doStep / getReal) / number of FMUs, with one and with three Reference FMUs
(Dahlquist, VanDerPol, BouncingBall from ../shared/data/fmus). Target <= 20 us per FMU step.
Then the pc-2.0 diesel exported with pythonfmu, run by FMPy at a 10 ms communication step:
real-time factor = simulated time / wall time. Then the seed loop's HIL link: the EEC process
stepping the served plant side over loopback UDP (native blocks), round trip per 5 ms frame
and the EEC loop's wall time per frame. Prints a final JSON line.

    python tests/perf/fmu_master.py [--steps N] [--diesel-s S] [--hil-s S]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

REF = Path("/work/shared/data/fmus")
NAMES = ("Dahlquist", "VanDerPol", "BouncingBall")
OUT = {"Dahlquist": "x", "VanDerPol": "x0", "BouncingBall": "h"}


def _bare(models: list, steps: int, h: float) -> float:
    from plant.fmu.instance import FmuInstance

    insts = [FmuInstance(m, step_size_s=h).start() for m in models]
    fmus = [
        (i.fmu, [i.model.variable(OUT[n]).value_reference])
        for i, n in zip(insts, NAMES, strict=False)
    ]
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * h
        for fmu, vr in fmus:
            fmu.doStep(t, h)
            fmu.getReal(vr)
    wall = time.perf_counter() - t0
    for i in insts:
        i.close()
    return wall / steps


def _master(models: list, steps: int, h: float) -> float:
    from plant.fmu.catalog import make_block
    from plant.fmu.master import Connection, FmuComponent, Master

    comps = {n: FmuComponent(m, n) for n, m in zip(NAMES, models, strict=False)}
    comps["sink"] = make_block("gain", "sink")
    conns = [Connection(f"{NAMES[0]}.{OUT[NAMES[0]]}", "sink.u")]
    with Master(comps, conns, h) as m:
        m.start()
        t0 = time.perf_counter()
        for _ in range(steps):
            m.step()
        wall = time.perf_counter() - t0
        # the sink block's own cost is not FMU overhead: measure it alone
    with Master({"sink": make_block("gain", "sink")}, [], h) as s:
        s.start()
        t1 = time.perf_counter()
        for _ in range(steps):
            s.step()
        sink = time.perf_counter() - t1
    return (wall - sink) / steps


def _diesel(sim_s: float) -> dict[str, float]:
    from plant.fmu.description import open_fmu
    from plant.fmu.export import export_plant
    from plant.fmu.instance import FmuInstance

    with tempfile.TemporaryDirectory() as d:
        path = export_plant("pc-2.0", Path(d) / "pc20.fmu")
        with open_fmu(path) as m, FmuInstance(m, step_size_s=0.01) as inst:
            inst.start(inputs={"speed_demand_rpm": 2000.0, "torque_demand_nm": 150.0})
            n = round(sim_s / 0.01)
            t0 = time.perf_counter()
            for _ in range(n):
                inst.set({"speed_demand_rpm": 2000.0, "torque_demand_nm": 150.0})
                inst.do_step()
                inst.get(["torque_nm", "nox_g_h", "fuel_kg_h"])
            wall = time.perf_counter() - t0
    return {"sim_s": sim_s, "wall_s": round(wall, 3), "realtime_factor": round(sim_s / wall, 1)}


def _hil_link(sim_s: float) -> dict[str, float]:
    from plant.fmu.hil import simulate_link

    _, link = simulate_link(sim_s, fmus=False)
    rt = link["round_trip"]
    return {
        "sim_s": sim_s,
        "frames": link["frames"],
        "round_trip_mean_us": round(rt["mean_us"], 1),
        "round_trip_p50_us": round(rt["p50_us"], 1),
        "round_trip_p99_us": round(rt["p99_us"], 1),
        "loop_ms_per_frame": round(link["loop_s"] / link["frames"] * 1e3, 3),
        "process_wall_s": round(link["wall_s"], 2),
    }


def main() -> int:
    from plant.fmu.description import open_fmu

    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--diesel-s", type=float, default=20.0)
    ap.add_argument("--hil-s", type=float, default=10.0)
    args = ap.parse_args()
    h = 1e-3
    result: dict[str, object] = {"machine": "this box", "steps": args.steps, "h_s": h}
    for count in (1, 3):
        models = [open_fmu(REF / f"{n}.fmu") for n in NAMES[:count]]
        bare = min(_bare(models, args.steps, h) for _ in range(3))
        master = min(_master(models, args.steps, h) for _ in range(3))
        result[f"fmus_{count}"] = {
            "bare_fmpy_us_per_step": round(bare * 1e6, 2),
            "master_us_per_step": round(master * 1e6, 2),
            "overhead_us_per_fmu_step": round((master - bare) / count * 1e6, 2),
        }
        for m in models:
            m.close()
    result["diesel_fmu"] = _diesel(args.diesel_s)
    result["hil_link"] = _hil_link(args.hil_s)
    result["target_overhead_us"] = 20.0
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
