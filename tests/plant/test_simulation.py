"""Drive-cycle simulation: WLTC class 3b (run once per session) and NEDC."""

from __future__ import annotations

import numpy as np
import pytest

from plant.cycles import load_cycle, tolerance_band
from plant.errors import ConfigError, UnknownNameError
from plant.simulation import CO2_PER_FUEL, FUEL_DENSITY_KG_L, simulate_cycle


@pytest.fixture(scope="session")
def wltc():
    return simulate_cycle("wltc3b", "pc-2.0", seed=0)


@pytest.mark.slow
def test_wltc_tracking_within_regulation_band(wltc):
    sm = wltc.summary
    assert sm["tracking"] >= 0.98
    tr = wltc.trace
    lo, hi = tolerance_band(load_cycle("wltc3b"), tr["time_s"].to_numpy())
    inside = (tr["vehicle_kmh"] >= lo) & (tr["vehicle_kmh"] <= hi)
    assert inside.mean() == pytest.approx(sm["tracking"])
    assert sm["distance_km"] == pytest.approx(23.27, rel=0.01)


@pytest.mark.slow
def test_wltc_fuel_and_emissions_plausible(wltc):
    sm = wltc.summary
    assert 4.5 <= sm["fuel_l_100km"] <= 6.5
    # CO2 is tied to the fuel by the documented constants
    assert sm["co2_g_km"] == pytest.approx(
        sm["fuel_l_100km"] / 100 * FUEL_DENSITY_KG_L * CO2_PER_FUEL * 1000, rel=1e-9
    )
    assert 0 < sm["nox_mg_km"] < 3000
    assert 0 < sm["soot_mg_km"] < 300
    assert 400 < sm["t_exh_max_c"] < 820
    assert sm["wall_s"] > 0


@pytest.mark.slow
def test_wltc_trace_columns_and_driving(wltc):
    tr = wltc.trace
    for col in (
        "time_s",
        "vehicle_kmh",
        "speed_demand_kmh",
        "speed_rpm",
        "torque_nm",
        "gear",
        "clutch",
        "fuel_kg_h",
        "nox_g_h",
        "t_exh_c",
        "pedal_pct",
        "brake_pct",
    ):
        assert col in tr.columns, col
    assert len(tr) == 18000  # 10 Hz
    assert np.allclose(np.diff(tr["time_s"]), 0.1)
    # the engine never stalls and never over-revs; all six gears are used
    assert tr["speed_rpm"].min() > 700
    assert tr["speed_rpm"].max() < 4500
    assert set(np.unique(tr["gear"])) == {0, 1, 2, 3, 4, 5, 6}
    assert tr["clutch"].between(0, 1).all()
    # engine braking on overrun: fuel cut while decelerating at speed
    decel = (tr["speed_demand_kmh"].diff() < -0.05) & (tr["vehicle_kmh"] > 50)
    assert (tr.loc[decel, "fuel_kg_h"] == 0).mean() > 0.5


@pytest.mark.slow
def test_nedc_tracking_and_fuel():
    r = simulate_cycle("nedc", record_hz=5.0)
    assert r.summary["tracking"] >= 0.98
    assert r.summary["distance_km"] == pytest.approx(11.01, rel=0.01)
    assert 3.5 <= r.summary["fuel_l_100km"] <= 6.5
    assert len(r.trace) == 1179 * 5


def test_bad_arguments():
    with pytest.raises(UnknownNameError, match="wltc3b"):
        simulate_cycle("artemis")
    with pytest.raises(UnknownNameError, match=r"pc-2\.0"):
        simulate_cycle("nedc", model="v6")
    with pytest.raises(ConfigError, match="record_hz"):
        simulate_cycle("nedc", record_hz=3.0)
