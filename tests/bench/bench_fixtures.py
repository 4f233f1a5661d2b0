"""Shared helpers of the bench tests: a small campaign and plan."""

from __future__ import annotations

import pandas as pd

SMALL_TOML = """
[campaign]
name = "bench-small"
seed = 3

[plant]
address = "inproc"

[factors.soi_deg]
low = -2.0
high = 10.0

[factors.egr_pct]
low = 0.0
high = 40.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 80.0

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 120.0

[bench]
settle_s = 0.5
window_s = 0.6
measure_s = 0.4
timeout_s = 8.0
"""


def small_plan(n_per_op: int = 3) -> pd.DataFrame:
    """A hand-made plan over the small campaign (two operating points)."""
    rows = []
    pid = 0
    for op, (n, tq) in enumerate([(1500.0, 80.0), (2000.0, 120.0)]):
        for k in range(n_per_op):
            rows.append({"point_id": pid, "op_id": op, "speed_rpm": n, "torque_nm": tq,
                         "soi_deg": -2.0 + 4.0 * k, "egr_pct": 10.0 * k, "stage": 0,
                         "order": pid})
            pid += 1
    return pd.DataFrame(rows)
