"""Benchmark: the aviation diesel's step cost and real-time factor (target >= 500x real time).

Runs the ``aero-diesel`` loop (engine, shaft, propeller, governor, thermal at 1 kHz, the test
ECU at 100 Hz) through the seed experiment in blocks of 0.5 s of simulated time (idle,
governed full power, shutdown all included), and reports the median cost per 1 ms step, the
real-time factor, the cost of ``step(1 ms)`` + ``get()`` (what a 1 kHz server pays per step),
and the wall time of the whole ``start-run-stop`` scenario through the runner.

Then (``--realtime-s``, default 20 s; 0 skips it) it serves the aviation diesel in real time
(``calibrate plant serve --model aero-diesel --clock realtime``, 1 kHz, stream 100 Hz) with
a client attached that heartbeats, starts the engine, runs it at idle, at full lever
(governed) and back, and sets the lever every 100 ms; at the end the server is stopped with
SIGINT and its shutdown statistics are read: overruns (a step starting more than one period
late: a missed deadline), lateness p50 / p99 / max, the step cost p50 / p99 / max. Targets:
0 overruns, lateness p99 <= 100 us (as ``serve_jitter.py`` for the car diesel).

Run ``python tests/perf/aero_step.py [--realtime-s 20] [--rt-priority N]``; the last line is
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from plant.family import get_plant
from plant.scenario import find_scenario, load_file, run_scenario

TARGET_X_REALTIME = 500.0


def bare_clock(seconds: float) -> dict[str, object]:
    """The 1 kHz clock alone in this process (no plant, no I/O): the machine's own stalls."""
    from plant.link.pacing import RealtimeClock

    clk = RealtimeClock(1e-3)
    clk.start()
    for _ in range(int(seconds * 1000)):
        clk.wait()
    st = clk.stats()
    return {"seconds": seconds, "overruns": st["overruns"], **st["lateness"]}


def realtime(seconds: float, rt_priority: int | None = None) -> dict[str, object]:
    """Serve the aviation diesel in real time for ``seconds`` with a client attached; the
    server's pacing and step-cost statistics (``rt_priority``: the server's executive with
    SCHED_FIFO at that priority)."""
    from plant.link.client import PlantClient
    from tests.plant.serve import procs

    extra = [] if rt_priority is None else ["--rt-priority", str(rt_priority)]
    with procs.serve(
        "--model", "aero-diesel", "--clock", "realtime", "--stream-hz", "100", "--json", *extra
    ) as (addr, proc):
        with PlantClient.connect(addr, timeout_s=2.0) as c:
            c.arm()
            t0 = time.monotonic()
            n_set = 0
            while (t := time.monotonic() - t0) < seconds:
                lever = 100.0 if 0.4 * seconds <= t < 0.7 * seconds else 0.0
                c.set_values({"engine_on": 1.0 if t >= 0.5 else 0.0, "fuel_cmd_pct": lever})
                n_set += 1
                time.sleep(0.1)
            last = c.latest(max_age_s=1.0).values
            client = c.stats()
        procs.stop(proc, signal.SIGINT)
        out = json.loads(proc.stdout.read().strip().splitlines()[-1])
    st = out["statistics"]
    pace, cost = st["pacing"], st["step_cost_us"]
    return {
        "seconds": seconds,
        "rt_priority": rt_priority,
        "steps": st["steps"],
        "sim_s": st["time_s"],
        "overruns": pace["overruns"],
        "resyncs": pace["resyncs"],
        "lateness_p50_us": pace["lateness"]["p50_us"],
        "lateness_p99_us": pace["lateness"]["p99_us"],
        "lateness_max_us": pace["lateness"]["max_us"],
        "step_cost_p50_us": cost["p50_us"],
        "step_cost_p99_us": cost["p99_us"],
        "step_cost_max_us": cost["max_us"],
        "watchdog_trips": st["watchdog_trips"],
        "setpoints_sent": n_set,
        "stream_received": client.get("stream"),
        "stream_lost": client.get("stream_lost"),
        "speed_rpm_at_end": round(float(last.get("speed_rpm", float("nan"))), 1),
        "target": {"overruns": 0, "lateness_p99_us": 100},
        "met": pace["overruns"] == 0 and pace["lateness"]["p99_us"] <= 100,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "bare_clock_baseline": bare_clock(min(10.0, seconds)),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--realtime-s", type=float, default=20.0, help="0: skip the served run")
    ap.add_argument(
        "--rt-priority", type=int, default=None, help="serve with --rt-priority N (SCHED_FIFO)"
    )
    args = ap.parse_args(argv)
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
    if args.realtime_s > 0:
        results["realtime"] = realtime(args.realtime_s, args.rt_priority)
        for k in ("overruns", "lateness_p99_us", "step_cost_p99_us"):
            results[f"realtime_{k}"] = results["realtime"][k]  # type: ignore[index]
    print(json.dumps(results))


if __name__ == "__main__":
    main()
