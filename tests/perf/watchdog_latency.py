"""Benchmark: watchdog detection latency over 100 trials (realtime clock, 1 kHz).

Each trial: reset, arm, then silence (no heartbeat). The server records, per trip, how long
after the timeout expired it detected it (wall time); the client also measures from the arm
reply to the first streamed sample that shows the trip (1 kHz stream).
Target: every detection within timeout + 2 steps (server side: <= 2 ms after the timeout).
Prints a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from plant.link import protocol as P
from plant.link.client import PlantClient
from tests.plant.serve import procs

RT: list[str] = []  # extra server arguments (--rt-priority N)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--watchdog-ms", type=float, default=300.0)
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="SCHED_FIFO priority for the server's executive and this process",
    )
    args = ap.parse_args(argv)
    RT[:] = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    if args.rt_priority is not None:  # threads started later (the client's) inherit it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
    timeout = args.watchdog_ms / 1e3
    client_lat = []
    with (
        procs.serve(
            "--clock",
            "realtime",
            "--stream-hz",
            "1000",
            "--watchdog-ms",
            str(args.watchdog_ms),
            *RT,
        ) as (addr, _p),
        PlantClient.connect(addr, timeout_s=2.0, auto_heartbeat=False) as c,
    ):
        for _ in range(args.trials):
            st = c.status()
            if st["state"] == "tripped":
                c.reset()
            t0 = time.perf_counter()
            c.arm()
            t1 = time.perf_counter()
            m = c.wait_for(lambda m: m.state == P.State.TRIPPED, timeout + 2.0)
            t_seen = m.received_monotonic
            # arm was processed between t0 and t1 (perf_counter and monotonic share a clock
            # on Linux; use the midpoint)
            client_lat.append(t_seen - 0.5 * (t0 + t1) - timeout)
        wd = c.status()["watchdog"]
    late = wd["late_us"]
    steps_ms = 1.0
    result = {
        "benchmark": "watchdog_latency",
        "trials": args.trials,
        "rt_priority": args.rt_priority,
        "timeout_ms": args.watchdog_ms,
        "trips": wd["trips"],
        "server_detect_after_timeout_us": late,
        "client_seen_after_timeout_ms": {
            "p50": round(float(np.percentile(client_lat, 50)) * 1e3, 3),
            "max": round(float(np.max(client_lat)) * 1e3, 3),
        },
        "target_after_timeout_ms": 2 * steps_ms,
        "met": wd["trips"] == args.trials and late["max_us"] <= 2000 * steps_ms,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
