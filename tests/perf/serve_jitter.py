"""Benchmark: real-time jitter of ``calibrate plant serve`` at 1 kHz with a client attached.

Runs the server as a subprocess in the realtime clock (default 60 s; ``--seconds`` for quick
runs) while a client is subscribed to the stream (100 Hz), heartbeats and sends a set-point
every 100 ms; then stops it with SIGINT and reads its shutdown statistics.
Targets: overruns (a step starting more than one period late) 0, lateness p99 <= 100 us.
``--rt-priority N`` runs the server's executive with SCHED_FIFO. For comparison the same
1 kHz clock is also run bare (no plant, no I/O) in this process for up to 10 s: stalls it
shows come from the machine, not from the server.
Prints a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from plant.link.client import PlantClient
from tests.plant.serve import procs


def baseline(seconds: float, rt_priority: int | None) -> dict:
    """The bare clock on this machine (no plant, no I/O): the platform's own stalls."""
    import os

    from plant.link.pacing import RealtimeClock

    if rt_priority is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
    try:
        clk = RealtimeClock(1e-3)
        clk.start()
        for _ in range(int(seconds * 1000)):
            clk.wait()
    finally:
        if rt_priority is not None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    st = clk.stats()
    return {"seconds": seconds, "overruns": st["overruns"], **st["lateness"]}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--stream-hz", type=float, default=100.0)
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="pass --rt-priority N to the server (SCHED_FIFO)",
    )
    args = ap.parse_args(argv)
    extra = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    with procs.serve(
        "--clock",
        "realtime",
        "--rate-hz",
        str(args.rate_hz),
        "--stream-hz",
        str(args.stream_hz),
        "--json",
        *extra,
    ) as (addr, proc):
        with PlantClient.connect(addr, timeout_s=2.0) as c:
            c.arm()
            c.set(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=80.0)
            end = time.monotonic() + args.seconds
            k = 0
            while time.monotonic() < end:
                time.sleep(0.1)
                k += 1
                c.set(torque_demand_nm=80.0 + 20.0 * (k % 2))
            client_stats = c.stats()
        procs.stop(proc, signal.SIGINT)
        out = json.loads(proc.stdout.read().strip().splitlines()[-1])
    st = out["statistics"]
    pace = st["pacing"]
    lat = pace["lateness"]
    result = {
        "benchmark": "serve_jitter",
        "seconds": args.seconds,
        "rate_hz": args.rate_hz,
        "rt_priority": args.rt_priority,
        "steps": st["steps"],
        "overruns": pace["overruns"],
        "resyncs": pace["resyncs"],
        "lateness_p50_us": lat["p50_us"],
        "lateness_p99_us": lat["p99_us"],
        "lateness_max_us": lat["max_us"],
        "stream_received": client_stats.get("stream"),
        "stream_lost": client_stats.get("stream_lost"),
        "bare_clock_baseline": baseline(min(10.0, args.seconds), args.rt_priority),
        "target": {"overruns": 0, "lateness_p99_us": 100},
        "met": pace["overruns"] == 0 and lat["p99_us"] <= 100,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
