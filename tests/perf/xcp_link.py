"""Benchmark: the XCP on Ethernet slave of ``calibrate plant serve --xcp`` (realtime clock).

1. SHORT_UPLOAD round trip on loopback, p50 / p99 (target p99 <= 1 ms): measured with a raw
   UDP socket (the slave's own latency) and with pyxcp (what a Python master sees).
2. DAQ of 10 signals on the 1 ms event for ``--duration-s`` (default 60 s) through pyxcp:
   lost and duplicated samples (target 0, from the slave timestamps) and the jitter of the
   arrival times at the master.

Prints a final JSON line. Usage: python tests/perf/xcp_link.py [--duration-s 60] [--n 2000]
[--event 0|1|2] (DAQ event: 1 ms, 10 ms, 100 ms)
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SIGNALS = (
    "speed_rpm",
    "torque_nm",
    "fuel_mg",
    "soi_deg",
    "rail_bar",
    "egr_pct",
    "vgt_pct",
    "nox_g_h",
    "p_boost_bar",
    "lambda",
)


def start_server(duration_s: float) -> tuple[subprocess.Popen, int]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "calibrate", "plant", "serve", "--udp", "127.0.0.1:0"]
    cmd += ["--xcp", "127.0.0.1:0", "--no-noise", "--duration-s", str(duration_s), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("listening xcp://"):
            return proc, int(line.strip().rsplit(":", 1)[1])
    raise RuntimeError("server did not start")


def pct(a: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(a), q))


def raw_round_trips(port: int, n: int) -> list[float]:
    from plant.ecu.memory import MEAS_BASE
    from plant.link.xcp import codec as C

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(10.0)  # the first answer may wait for the server's warm-up (JIT)
    peer = ("127.0.0.1", port)
    s.sendto(C.frame(0, b"\xff\x00"), peer)
    s.recv(100)
    req = C.frame(1, b"\xf4\x04\x00\x00" + struct.pack("<I", MEAS_BASE))
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        s.sendto(req, peer)
        s.recv(100)
        out.append(time.perf_counter() - t0)
    s.sendto(C.frame(2, b"\xfe"), peer)
    s.recv(100)
    s.close()
    return out


def handle_times(n: int) -> list[float]:
    """The command processor alone (no socket, no plant thread): SHORT_UPLOAD of 4 bytes."""
    from plant.ecu.ecu import baseline_calibration
    from plant.ecu.memory import MEAS_BASE, EcuMemory
    from plant.link.xcp.slave import XcpSlave

    slave = XcpSlave(EcuMemory(baseline_calibration("pc-2.0")), lambda: 0.0, ident="x")
    slave.handle(b"\xff\x00")
    req = b"\xf4\x04\x00\x00" + struct.pack("<I", MEAS_BASE)
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        slave.handle(req)
        out.append(time.perf_counter() - t0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument(
        "--event", type=int, choices=(0, 1, 2), default=0, help="0=1 ms, 1=10 ms, 2=100 ms"
    )
    args = ap.parse_args()
    sys.argv = sys.argv[:1]  # pyxcp's application parses the command line too
    sys.path.insert(0, str(ROOT))
    from pyxcp import Master
    from pyxcp.config import create_application_from_config, set_application
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy

    from plant.ecu.ecu import baseline_calibration
    from plant.ecu.memory import MemoryLayout

    lay = MemoryLayout.for_calibration(baseline_calibration("pc-2.0"))
    alone = handle_times(args.n)
    proc, port = start_server(args.duration_s + 60.0)
    try:
        raw = raw_round_trips(port, args.n)

        class Collect(DaqOnlinePolicy):
            def initialize(self):
                self.ts0, self.ts1 = [], []

            def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
                self.ts0.append(timestamp0)
                self.ts1.append(timestamp1)

            def finalize(self):
                pass

        meas = [(n, lay.by_name[n].address, 0, "F32") for n in SIGNALS]
        policy = Collect([DaqList("fast", args.event, False, True, meas, 0, 1)])
        app = create_application_from_config(
            {"Transport": {"Eth": {"host": "127.0.0.1", "port": port, "protocol": "UDP"}}},
            log_level=logging.WARNING,
        )
        set_application(app)
        with Master("eth", config=app, policy=policy) as x:
            x.connect()
            x.getCommModeInfo()
            rt = []
            addr = lay.by_name["speed_rpm"].address
            for _ in range(args.n):
                t0 = time.perf_counter()
                x.shortUpload(4, addr)
                rt.append(time.perf_counter() - t0)
            policy.setup()
            policy.start()
            time.sleep(args.duration_s)
            policy.stop()
            x.disconnect()
    finally:
        proc.terminate()
        proc.wait(30)
    ts = np.asarray(policy.ts1, dtype=np.int64) // 1000  # us
    d = np.diff(ts)
    step_us = (1000, 10_000, 100_000)[args.event]
    lost = int(np.sum(np.maximum(d // step_us - 1, 0)))
    dup = int(np.sum(d == 0))
    arrival = np.diff(np.asarray(policy.ts0, dtype=np.int64)) / 1e3  # us
    out = {
        "bench": "xcp_link",
        "short_upload_slave_only_us": {"p50": pct(alone, 50) * 1e6, "p99": pct(alone, 99) * 1e6},
        "load_average_1min": os.getloadavg()[0],
        "short_upload_raw_us": {"p50": pct(raw, 50) * 1e6, "p99": pct(raw, 99) * 1e6},
        "short_upload_pyxcp_us": {"p50": pct(rt, 50) * 1e6, "p99": pct(rt, 99) * 1e6},
        "target_p99_us": 1000.0,
        "daq": {
            "duration_s": args.duration_s,
            "signals": len(SIGNALS),
            "event_ms": step_us // 1000,
            "samples": len(ts),
            "lost": lost,
            "duplicated": dup,
            "timestamp_step_us": sorted({int(v) for v in np.unique(d)})[:5] if d.size else [],
            "arrival_jitter_us": {
                "p50": pct(np.abs(arrival - step_us), 50) if arrival.size else None,
                "p99": pct(np.abs(arrival - step_us), 99) if arrival.size else None,
            },
        },
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
