"""Benchmark: the plant's CAN stream over udp_multicast between two processes.

Run ``python tests/perf/can_stream.py [--seconds 60] [--rate-hz 100]``. A sender subprocess
publishes the 10 measurement messages of the plant database (plus ``PLANT_CYCLE`` and
``PLANT_TIME``, which close each cycle) at ``--rate-hz`` through
:class:`plant.link.transport_can.CanServerTransport`, paced against absolute deadlines; this process
receives them with :class:`plant.link.transport_can.CanClientTransport` (E2E checks, cycle
assembly). Targets (issue 3): <= 0.1 % frames lost, 0 decode errors.

Reported (last line, JSON): frames sent and received, frames lost (%) from the sender's count
and from the alive counters, decode errors (frames rejected by a check plus samples whose
values differ from what was sent), samples assembled, one-way latency p50/p99/max of the
closing frame (CLOCK_MONOTONIC is shared by the processes of one host), and the sender's
pacing lateness. The channel is an interface-local IPv6 group (ff11::) on a random port, sent
with hop limit 0: nothing leaves the host.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from plant import signals as sigdict  # noqa: E402
from plant.link import can as codec  # noqa: E402
from plant.link import protocol as P  # noqa: E402
from plant.link.transport_can import CanClientTransport, CanServerTransport  # noqa: E402

FRAMES_PER_CYCLE = len(codec.measurement_messages()) + 2  # + PLANT_CYCLE + PLANT_TIME


def pattern(cycle: int) -> dict[str, float]:
    """Values of cycle ``cycle``: exact multiples of each signal's resolution."""
    out = {}
    for i, s in enumerate(sigdict.SIGNALS):
        if s.kind == "setpoint":
            continue
        steps = round((s.high - s.low) / s.resolution)
        out[s.name] = s.low + ((cycle * 7919 + i * 104729) % (steps + 1)) * s.resolution
    return out


def codec_cost_us(n: int = 3000) -> tuple[float, float]:
    """Mean encode and check+decode time of one measurement frame (microseconds)."""
    values = pattern(1)
    pairs = codec.measurement_frames(values)
    t0 = time.perf_counter()
    frames = [
        (codec.message(name).frame_id, codec.encode(name, fields, counter=k % codec.COUNTER_MODULO))
        for k in range(n // len(pairs))
        for name, fields in pairs
    ]
    t1 = time.perf_counter()
    for fid, data in frames:
        codec.decode(fid, data)
    t2 = time.perf_counter()
    return (t1 - t0) / len(frames) * 1e6, (t2 - t1) / len(frames) * 1e6


def sender(group: str, port: int, seconds: float, rate_hz: float) -> None:
    """Publish ``seconds * rate_hz`` cycles, then print the frame count as JSON."""
    t = CanServerTransport("udp_multicast", group, bus_kwargs={"port": port})
    t.start()
    period = 1.0 / rate_hz
    n = round(seconds * rate_hz)
    lateness = []
    try:
        start = time.monotonic() + 0.2
        for k in range(n):
            deadline = start + k * period
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                time.sleep(left - 2e-4 if left > 4e-4 else 0)
            now = time.monotonic()
            lateness.append(now - deadline)
            # all 10 measurement messages every cycle; time_s carries the send time
            # (monotonic clock) for the latency figure
            t.publish_all(P.Measurement(now, k, k & 0xFFFF, P.State.ARMED, False, pattern(k)))
        time.sleep(0.3)
    finally:
        stats = t.stats()
        t.close()
    lat = np.asarray(lateness) * 1e6
    sys.stdout.write(
        json.dumps(
            {
                "cycles": n,
                "frames_sent": stats.get("tx_frames", 0),
                "tx_error": stats.get("tx_error", 0),
                "lateness_p99_us": float(np.percentile(lat, 99)) if n else 0.0,
                "lateness_max_us": float(lat.max()) if n else 0.0,
            }
        )
        + "\n"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument(
        "--role", choices=("main", "sender"), default="main", help=argparse.SUPPRESS
    )
    parser.add_argument("--group", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "sender":
        sender(args.group, args.port, args.seconds, args.rate_hz)
        return 0

    enc_us, dec_us = codec_cost_us()
    rnd = random.Random(os.getpid() ^ time.monotonic_ns())
    group = f"ff11::be:{rnd.randrange(1, 0xFFFF):x}:{os.getpid() & 0xFFFF:x}"
    port = rnd.randrange(45000, 46000)
    samples: list[P.Measurement] = []
    lock = threading.Lock()

    def on_measurement(m: P.Measurement) -> None:
        with lock:
            samples.append(m)

    rx = CanClientTransport("udp_multicast", group, bus_kwargs={"port": port})
    rx.on_measurement = on_measurement
    rx.start()
    try:
        proc = subprocess.run(
            [
                sys.executable,
                __file__,
                "--role",
                "sender",
                "--group",
                group,
                "--port",
                str(port),
                "--seconds",
                str(args.seconds),
                "--rate-hz",
                str(args.rate_hz),
            ],
            capture_output=True,
            text=True,
            timeout=args.seconds + 120,
            check=False,
        )
        time.sleep(0.3)
    finally:
        rx.close()
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        return 1
    sent = json.loads(proc.stdout.strip().splitlines()[-1])
    e2e = rx.stats()["e2e"]
    received_ok = e2e.get("initial", 0) + e2e.get("ok", 0) + e2e.get("resync", 0)
    rejected = sum(e2e.get(r, 0) for r in codec.E2EReceiver.REJECTIONS)
    value_errors = 0
    latency = []
    for m in samples:
        expect = pattern(m.step)
        for name, v in expect.items():
            got = m.values.get(name, math.nan)
            if not abs(got - v) <= 1e-6 * max(1.0, abs(v)):
                value_errors += 1
                break
        latency.append(m.received_monotonic - m.time_s)
    lat_us = np.asarray(latency) * 1e6 if latency else np.zeros(1)
    frames_sent = int(sent["frames_sent"])
    lost = max(0, frames_sent - received_ok)
    result = {
        "benchmark": "can_stream",
        "interface": "udp_multicast",
        "group": group,
        "seconds": args.seconds,
        "rate_hz": args.rate_hz,
        "messages_per_cycle": len(codec.measurement_messages()),
        "frames_per_cycle": FRAMES_PER_CYCLE,
        "frames_sent": frames_sent,
        "frames_received": received_ok,
        "frames_lost": lost,
        "frames_lost_pct": round(100.0 * lost / max(1, frames_sent), 4),
        "frames_lost_by_counter": e2e.get("lost", 0),
        "decode_errors": rejected + value_errors,
        "rejected": rejected,
        "value_errors": value_errors,
        "samples": len(samples),
        "cycles_sent": sent["cycles"],
        "latency_p50_us": round(float(np.percentile(lat_us, 50)), 1),
        "latency_p99_us": round(float(np.percentile(lat_us, 99)), 1),
        "latency_max_us": round(float(lat_us.max()), 1),
        "sender_lateness_p99_us": round(sent["lateness_p99_us"], 1),
        "encode_us_per_frame": round(enc_us, 1),
        "decode_us_per_frame": round(dec_us, 1),
        "target_lost_pct": 0.1,
        "target_decode_errors": 0,
    }
    result["meets_target"] = bool(result["frames_lost_pct"] <= 0.1 and result["decode_errors"] == 0)
    sys.stderr.write(
        f"CAN stream {args.seconds:g} s at {args.rate_hz:g} Hz: {frames_sent} frames sent, "
        f"{lost} lost ({result['frames_lost_pct']} %), {result['decode_errors']} decode errors, "
        f"latency p50 {result['latency_p50_us']} us p99 {result['latency_p99_us']} us\n"
    )
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
