"""Benchmark: UDP round trip on loopback, and 1 kHz streaming without loss.

1. lockstep: a set-point out and the measurement that reflects it back, in one round trip
   (STEP carrying the SETPOINT, answered with the measurement after the step); p50 / p99.
   For reference the bare request/reply (HEARTBEAT) round trip: the link's own floor.
2. realtime 1 kHz: a set-point out, then the first streamed measurement whose input revision
   includes it (waits for the next 1 ms step, so it is bounded below by the step phase).
3. realtime 1 kHz streaming at 1 kHz for ``--seconds`` (default 60): frames lost.
Targets: round trip p50 <= 100 us, p99 <= 1 ms; 0 frames lost. Prints a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from plant.link.client import PlantClient
from tests.plant.serve import procs

RT: list[str] = []  # extra server arguments (--rt-priority N)
PIN: list[bool] = [False]  # client on CPU 0, server on CPU 1


def _pin(proc) -> None:
    if PIN[0] and os.cpu_count() and os.cpu_count() >= 2:
        os.sched_setaffinity(0, {0})
        os.sched_setaffinity(proc.pid, {1})


def _pct(a: list[float]) -> dict:
    x = np.asarray(a) * 1e6
    return {
        "n": len(x),
        "p50_us": round(float(np.percentile(x, 50)), 1),
        "p99_us": round(float(np.percentile(x, 99)), 1),
        "max_us": round(float(x.max()), 1),
    }


def lockstep_rtt(n: int) -> tuple[dict, dict]:
    with (
        procs.serve("--clock", "lockstep", *RT) as (addr, _p),
        PlantClient.connect(addr, timeout_s=2.0) as c,
    ):
        _pin(_p)
        c.arm()
        c.step(10)
        bare = []
        for _ in range(n):
            t0 = time.perf_counter()
            c.heartbeat()
            bare.append(time.perf_counter() - t0)
        out = []
        for k in range(n):
            t0 = time.perf_counter()
            m = c.step(1, torque_demand_nm=50.0 + (k % 50))
            out.append(time.perf_counter() - t0)
            if m.revision != k + 1:
                raise RuntimeError("measurement does not reflect the set-point")
    return _pct(out), _pct(bare)


def realtime_reflect(n: int) -> dict:
    with (
        procs.serve("--clock", "realtime", "--stream-hz", "1000", *RT) as (addr, _p),
        PlantClient.connect(addr, timeout_s=2.0) as c,
    ):
        c.arm()
        ev = threading.Event()
        want = [0]
        seen = [0.0]

        def cb(m):
            if m.revision >= want[0] and not ev.is_set():
                seen[0] = time.perf_counter()
                ev.set()

        c.subscribe(cb)
        out = []
        for k in range(n):
            ev.clear()
            want[0] = 1 << 40
            t0 = time.perf_counter()
            r = c.set(torque_demand_nm=50.0 + (k % 50))
            want[0] = r["revision"]
            if not ev.wait(1.0):
                raise RuntimeError("no measurement reflected the set-point")
            out.append(seen[0] - t0)
            time.sleep(0.003)
    return _pct(out)


def stream_loss(seconds: float) -> dict:
    with (
        procs.serve("--clock", "realtime", "--stream-hz", "1000", *RT) as (addr, _p),
        PlantClient.connect(addr, timeout_s=2.0) as c,
    ):
        c.arm()
        first = c.latest()
        time.sleep(seconds)
        last = c.latest()
        st = c.stats()
    sent = round((last.time_s - first.time_s) * 1000) + 1
    received = st["stream_sequence"].get("ok", 0) + st["stream_sequence"].get("lost_some", 0)
    return {
        "seconds": seconds,
        "frames_expected": sent,
        "frames_received": st["stream"],
        "lost": st["stream_lost"],
        "repeated": st["stream_sequence"].get("repeated", 0),
        "wrong_sequence": st["stream_sequence"].get("wrong_sequence", 0),
        "accepted": received,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument(
        "--pin",
        action="store_true",
        help="lockstep part: client threads on CPU 0, the server on CPU 1",
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="SCHED_FIFO priority for the server's executive and this process",
    )
    args = ap.parse_args(argv)
    RT[:] = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    PIN[0] = args.pin
    if args.rt_priority is not None:  # threads started later (the client's) inherit it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
    lock, bare = lockstep_rtt(args.trials)
    rt = realtime_reflect(min(args.trials, 1000))
    loss = stream_loss(args.seconds)
    result = {
        "benchmark": "udp_roundtrip",
        "rt_priority": args.rt_priority,
        "pin": args.pin,
        "lockstep_setpoint_to_measurement": lock,
        "heartbeat_request_reply": bare,
        "realtime_setpoint_to_stream": rt,
        "stream_1khz": loss,
        "target": {"p50_us": 100, "p99_us": 1000, "lost": 0},
        "met": {
            "lockstep_rtt": lock["p50_us"] <= 100 and lock["p99_us"] <= 1000,
            "realtime_reflect": rt["p50_us"] <= 100 and rt["p99_us"] <= 1000,
            "stream_lost": loss["lost"] == 0,
        },
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
