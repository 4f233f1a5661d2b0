"""A DoE end to end on an FMU plant: the exported pc-2.0 FMU served by the embedded server."""

from __future__ import annotations

import json

import pytest

from bench.store import Store
from calibrate.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.timeout(300)]

CAMPAIGN = """
[campaign]
name = "fmu-small"
seed = 3

[plant]
address = "embedded"
clock = "fast"
fmu = "{fmu}"
fmu_start = {{ soi_deg_override = 1, egr_pct_override = 1, soi_deg_cmd = 4.0, egr_pct_cmd = 10.0 }}

[plant.signals]
speed_rpm = {{ input = "speed_demand_rpm", output = "speed_rpm" }}
torque_nm = {{ input = "torque_demand_nm", output = "torque_nm" }}
soi_deg = {{ input = "soi_deg_cmd", output = "soi_deg" }}
egr_pct = {{ input = "egr_pct_cmd", output = "egr_pct" }}
fuel_kg_h = "fuel_kg_h"
nox_g_h = "nox_g_h"
t_exh_c = "t_exh_c"

[factors.soi_deg]
low = 0.0
high = 8.0

[factors.egr_pct]
low = 0.0
high = 20.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 60.0

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 100.0

[design]
type = "lhs_maximin"
points = 3
model_order = 1

[bench]
settle_s = 1.0
window_s = 1.5
measure_s = 1.0
timeout_s = 30.0
dwell_s = 0.5
steady.speed_rpm = {{ range = 20.0, slope_per_s = 5.0 }}
steady.torque_nm = {{ range = 8.0, slope_per_s = 3.0 }}
steady.t_exh_c = {{ range = 8.0, slope_per_s = 3.0 }}

[responses]
signals = ["fuel_kg_h", "nox_g_h", "t_exh_c"]
"""


def test_doe_on_the_exported_diesel_fmu(pc20_fmu, tmp_path, capsys):
    camp = tmp_path / "fmu.toml"
    camp.write_text(CAMPAIGN.format(fmu=pc20_fmu.as_posix()), encoding="utf-8")
    store = tmp_path / "fmu.db"
    assert main(["bench", "run", str(camp), "--store", str(store), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["counts"]["done"] == 6 and out["complete"]
    with Store.open(store, readonly=True) as st:
        m = st.measurements()
    # the FMU applied the factors and held the torque; NOx follows SOI and EGR as it should
    assert (m["soi_deg_meas"] - m["soi_deg"]).abs().max() < 1e-6
    assert (m["torque_nm_meas"] - m["torque_nm"]).abs().max() < 1.0
    for _, g in m.groupby("op_id"):
        lo_egr = g.loc[g["egr_pct"].idxmin()]
        hi_egr = g.loc[g["egr_pct"].idxmax()]
        assert lo_egr["nox_g_h"] > hi_egr["nox_g_h"]
    assert m["nox_g_h"].notna().all() and m["fuel_kg_h"].gt(1.0).all()


def test_campaign_fmu_keys_are_validated(tmp_path):
    from calibrate.campaign import loads
    from plant.errors import ConfigError

    with pytest.raises(ConfigError, match=r"fmu needs \[plant.signals\]"):
        loads(
            '[campaign]\nname = "x"\n[plant]\nfmu = "a.fmu"\n[factors.soi_deg]\nlow = 0\nhigh = 1\n'
        )
