"""Benchmark: write and read 50 000 calibration labels in DCM and CDFX (target <= 10 s each way).

Run ``python tests/perf/caldata_io.py [--labels N] [--seed S]``; prints a table on stderr and
one JSON line on stdout (the last line) with the seconds per format and direction, the file
sizes and whether the round trip was exact.

The label mix is that of a real engine data set: mostly scalars, plus value blocks, curves,
maps (8 x 8 up to 16 x 16) and shared axes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from plant.ecu.caldata import Axis, CalibrationData
from plant.ecu.formats import dump_file, load_file


def make_calibration(n: int, seed: int = 0) -> CalibrationData:
    """``n`` labels: 60 % values, 10 % texts, 10 % value blocks, 2 % shared axes (each used by
    a curve and a map), 10 % curves, 8 % maps."""
    rng = np.random.default_rng(seed)
    cal = CalibrationData(
        functions={f"Fn{i}": (f"{i}.0", f"function {i}") for i in range(20)},
        provenance={"tool": "hil-calibrate perf", "campaign": "perf", "model_hash": "0" * 64},
    )
    shared: str | None = None
    for i in range(n):
        r = i % 50
        name = f"L{i:06d}"
        fn = {"function": f"Fn{i % 20}", "long_name": f"label number {i}"}
        if r < 30:
            cal.add(
                CalibrationData.value_label(
                    name, float(rng.normal()) * 10.0 ** int(rng.integers(-3, 4)), "bar", **fn
                )
            )
        elif r < 35:
            cal.add(CalibrationData.text_label(name, f"text {i}", **fn))
        elif r < 40:
            cal.add(
                CalibrationData.block_label(name, rng.normal(size=rng.integers(2, 13)), "-", **fn)
            )
        elif r == 40:
            shared = name
            cal.add(CalibrationData.axis_label(shared, np.arange(12) * 250.0 + 750.0, "rpm"))
        elif r == 41 and shared is not None:
            xa = Axis(np.arange(12) * 250.0 + 750.0, "rpm", shared)
            cal.add(CalibrationData.curve_label(name, xa, rng.normal(size=12), unit="Nm", **fn))
        elif r < 46:
            nx = int(rng.integers(4, 17))
            x = np.cumsum(rng.uniform(0.1, 10.0, size=nx))
            cal.add(
                CalibrationData.curve_label(
                    name, x, rng.normal(size=nx), unit="Nm", x_unit="rpm", **fn
                )
            )
        else:
            nx, ny = int(rng.integers(8, 17)), int(rng.integers(8, 17))
            x = np.cumsum(rng.uniform(10, 500, size=nx))
            y = np.cumsum(rng.uniform(5, 50, size=ny))
            if r == 49 and shared is not None:
                xa = Axis(np.arange(12) * 250.0 + 750.0, "rpm", shared)
                cal.add(
                    CalibrationData.map_label(
                        name, xa, y, rng.normal(size=(ny, 12)), unit="degCA", y_unit="Nm", **fn
                    )
                )
            else:
                cal.add(
                    CalibrationData.map_label(
                        name,
                        x,
                        y,
                        rng.normal(size=(ny, nx)),
                        unit="degCA",
                        x_unit="rpm",
                        y_unit="Nm",
                        **fn,
                    )
                )
    return cal


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", type=int, default=50_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cal = make_calibration(args.labels, args.seed)
    out: dict[str, object] = {
        "benchmark": "caldata_io",
        "labels": len(cal),
        "kinds": cal.kinds(),
        "target_s": 10.0,
    }
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("dcm", "cdfx"):
            path = Path(tmp) / f"perf.{fmt}"
            t0 = time.perf_counter()
            dump_file(cal, path)
            t1 = time.perf_counter()
            back = load_file(path)
            t2 = time.perf_counter()
            out[f"{fmt}_write_s"] = round(t1 - t0, 3)
            out[f"{fmt}_read_s"] = round(t2 - t1, 3)
            out[f"{fmt}_mb"] = round(path.stat().st_size / 1e6, 2)
            out[f"{fmt}_exact"] = back.equals(cal)
            sys.stderr.write(
                f"{fmt:5s} write {t1 - t0:6.2f} s  read {t2 - t1:6.2f} s  "
                f"{path.stat().st_size / 1e6:6.1f} MB  exact={back.equals(cal)}\n"
            )
    times = [v for k, v in out.items() if k.endswith("_s") and k != "target_s"]
    out["meets_target"] = all(t <= 10.0 for t in times) and all(
        out[f"{f}_exact"] for f in ("dcm", "cdfx")
    )
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
