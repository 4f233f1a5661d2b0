"""pc-2.0 against the plausibility table of a modern 2.0 L passenger-car diesel.

Idle speed control and WLTC fuel need the ECU and the vehicle (tested by the plant-system
tests); here the engine's own rows, with the shipped baseline calibration.
"""

from __future__ import annotations

import numpy as np
import pytest

from plant.ecu.baseline import baseline_tables, settings
from plant.models import engine as E
from plant.models.steady import full_load, steady_state

MODEL = "pc-2.0"


@pytest.fixture(scope="module")
def curve():
    speeds = np.arange(1000.0, 4801.0, 250.0)
    return speeds, [full_load(MODEL, n) for n in speeds]


def test_max_torque_320_420_at_1750_2750(curve):
    speeds, res = curve
    tq = np.array([r["torque_nm"] for r in res])
    k = int(tq.argmax())
    assert 320.0 <= tq[k] <= 420.0
    assert 1750.0 <= speeds[k] <= 2750.0


def test_rated_power_100_140_kw_at_3500_4000(curve):
    speeds, res = curve
    pw = np.array([r["power_kw"] for r in res])
    k = int(pw.argmax())
    assert 100.0 <= pw[k] <= 140.0
    assert 3500.0 <= speeds[k] <= 4000.0


def test_exhaust_temperature_at_rated_power_700_800(curve):
    _speeds, res = curve
    rated = max(res, key=lambda r: r["power_kw"])
    assert 700.0 <= rated["t_exh_c"] <= 800.0


def test_min_bsfc_195_215_mid_speed_60_80_load(curve):
    speeds, res = curve
    tmax = dict(zip(speeds, (r["torque_nm"] for r in res), strict=True))
    best = []
    for n in (1500.0, 2000.0, 2500.0, 3000.0):
        for frac in (0.6, 0.7, 0.8):
            best.append(steady_state(MODEL, speed_rpm=n, torque_nm=frac * tmax[n])["bsfc_g_kwh"])
    assert 195.0 <= min(best) <= 215.0
    # and nothing on the map is implausibly better
    for n in (1250.0, 2000.0, 3500.0):
        for frac in (0.3, 0.5, 0.9):
            assert steady_state(MODEL, speed_rpm=n, torque_nm=frac * tmax[n])["bsfc_g_kwh"] >= 195.0


def test_bsfc_at_1500rpm_2bar_bmep_300_400():
    tq = 2.0e5 * 0.0020 / (4.0 * np.pi)  # BMEP 2 bar on 2.0 L
    r = steady_state(MODEL, speed_rpm=1500.0, torque_nm=tq)
    assert 300.0 <= r["bsfc_g_kwh"] <= 400.0


def test_peak_pressure_and_turbo_limits_and_full_load_within_them(curve):
    p = E.preset(MODEL)
    pcp_max = p[E.PARAM_INDEX["pcp_max"]]
    turbo_max = p[E.PARAM_INDEX["turbo_krpm_max"]]
    assert 180.0 <= pcp_max <= 200.0
    assert 200.0 <= turbo_max <= 250.0
    _speeds, res = curve
    assert max(r["pcp_bar"] for r in res) <= pcp_max
    assert max(r["turbo_krpm"] for r in res) <= turbo_max


def test_idle_set_point_750_850():
    assert 750.0 <= baseline_tables(MODEL).idle_rpm <= 850.0
    assert 750.0 <= E.preset(MODEL)[E.PARAM_INDEX["idle_rpm"]] <= 850.0


@pytest.mark.parametrize("model", E.PRESET_NAMES)
def test_baseline_map_within_engine_limits_everywhere(model):
    """Every breakpoint of the shipped baseline (fuel from its torque-to-fuel table) keeps
    peak pressure, turbo speed and exhaust temperature within the preset's limits and lambda
    above the smoke limit."""
    t = baseline_tables(model)
    p = E.preset(model)
    ix = E.PARAM_INDEX
    for i, n in enumerate(t.speed_rpm):
        for j in range(t.torque_nm.size):
            r = steady_state(
                model,
                speed_rpm=n,
                fuel_mg=t.fuel_mg[i, j],
                soi_deg=t.soi_deg[i, j],
                rail_bar=t.rail_bar[i, j],
                egr_pct=t.egr_pct[i, j],
                vgt_pct=t.vgt_pct[i, j],
            )
            where = f"{model} {n} rpm / {t.torque_nm[j]} Nm"
            assert r["pcp_bar"] <= p[ix["pcp_max"]], where
            assert r["turbo_krpm"] <= p[ix["turbo_krpm_max"]], where
            assert r["t_exh_c"] <= p[ix["t_exh_max_c"]], where
            assert r["lambda"] >= t.lambda_min, where


@pytest.mark.parametrize("model", E.PRESET_NAMES)
def test_torque_to_fuel_table_gives_the_torque(model):
    t = baseline_tables(model)
    rng = np.random.default_rng(3)
    for _ in range(6):
        i = int(rng.integers(0, t.speed_rpm.size))
        j = int(rng.integers(1, t.torque_nm.size))
        n, tq = float(t.speed_rpm[i]), float(t.torque_nm[j])
        if tq >= t.full_load_torque_nm[i]:
            continue
        r = steady_state(model, speed_rpm=n, fuel_mg=t.fuel_mg[i, j], **settings(model, n, tq))
        assert r["torque_nm"] == pytest.approx(tq, abs=0.5)
