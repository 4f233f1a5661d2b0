"""Worker of the crash-and-resume test: run (or resume) a small campaign on the synthetic
lockstep plant into a store, slowly enough to be killed mid-point.

Usage: python crash_worker.py STORE
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from bench_fixtures import SMALL_TOML, SyntheticPlant

from bench.runner import CampaignRunner
from bench.session import BenchSession
from bench.store import Store
from calibrate.benchspec import bench_settings, campaign_record
from calibrate.campaign import loads

TOML = (
    SMALL_TOML.split("[bench]")[0]
    + """
[bench]
settle_s = 0.3
window_s = 0.4
measure_s = 0.3
timeout_s = 5.0
dwell_s = 0.2
max_retries = 20
steady.torque_nm = { range = 5.0, slope_per_s = 4.0 }
steady.t_exh_c = { range = 4.0, slope_per_s = 3.0 }
"""
)


class SlowPlant(SyntheticPlant):
    def step(self, n=10):
        time.sleep(0.001)
        return super().step(n)


def plan():
    import pandas as pd

    return pd.DataFrame(
        [
            {
                "point_id": i,
                "op_id": i // 4,
                "speed_rpm": 1500.0 + 500 * (i // 4),
                "torque_nm": 80.0,
                "soi_deg": -2.0 + 3.0 * (i % 4),
                "egr_pct": 8.0 * (i % 4),
                "stage": 0,
                "order": i,
            }
            for i in range(8)
        ]
    )


def main(path: str) -> None:
    camp = loads(TOML)
    p = Path(path)
    store = Store.open(p) if p.exists() else Store.create(p, campaign_record(camp, TOML), plan())
    with store:
        store.check_campaign(campaign_record(camp), plan())
        with BenchSession(
            SlowPlant(seed=int(time.time() * 1e3) % 1000).connect, lockstep=True
        ) as session:
            summary = CampaignRunner(bench_settings(camp), store, session, progress=False).run()
    print("complete" if summary["complete"] else "incomplete", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
